//! MambaTalk's `LocalScan`: the cross-attention decoder, the per-part latents and scans and
//! the part heads, as a whole-sequence [`LocalScan::forward`] and the streaming
//! [`LocalScan::step`] beside it (same sub-layers, one frame per session).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::{GeneratorConfig, GeneratorOutput, Trace, join, positional, record};
use crate::mamba::{MambaModel, MambaScan, MambaState};
use crate::nn::Linear;
use crate::transformer::{
    AttentionSpan, KvCache, Mlp, PeriodicPositionalEncoding, TransformerDecoderLayer,
};

/// One body part's head of [`LocalScan`]: down-projection to the latent and code classifier.
#[derive(Clone, Debug)]
struct PartHead {
    down: Linear,
    classifier: Mlp,
}

impl PartHead {
    fn new(cfg: &GeneratorConfig, vb: &VarBuilder, part: &str) -> Result<Self> {
        let (h, k) = (cfg.hidden_size, cfg.vae_codebook_size);
        Ok(Self {
            down: Linear::new(h, k, true, vb.pp(format!("motion_down_{part}")))?,
            classifier: Mlp::new(k, h, k, vb.pp(format!("{part}_classifier")))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let rec = self.down.forward(x)?;
        let cls = self.classifier.forward(&rec)?;
        Ok((rec, cls))
    }
}

/// MambaTalk's `LocalScan`.
#[derive(Clone, Debug)]
pub struct LocalScan {
    position_embeddings: PeriodicPositionalEncoding,
    motion_cross_attn: Vec<TransformerDecoderLayer>,
    motion2latent_upper: Mlp,
    motion2latent_hands: Mlp,
    motion2latent_lower: Mlp,
    face_proj: Linear,
    upper_proj: Linear,
    hands_proj: Linear,
    lower_proj: Linear,
    body_proj: Linear,
    face_scan: MambaScan,
    upper_scan: MambaModel,
    hands_scan: MambaModel,
    lower_scan: MambaModel,
    face: PartHead,
    upper: PartHead,
    hands: PartHead,
    lower: PartHead,
    /// [`crate::generator::StreamOptions::jaw_head`]: face scan output -> jaw 6D.
    face_jaw: Option<Linear>,
    span: AttentionSpan,
    period: usize,
}

impl LocalScan {
    /// Loads every submodule under `vb` (`local_scan.*`).
    pub fn new(cfg: &GeneratorConfig, vb: VarBuilder) -> Result<Self> {
        let h = cfg.hidden_size;
        let motion_cross_attn = (0..8)
            .map(|i| {
                TransformerDecoderLayer::new(
                    h,
                    4,
                    h,
                    vb.pp(format!("motion_cross_attn.layers.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self {
            position_embeddings: PeriodicPositionalEncoding::new(
                h,
                cfg.pose_length,
                cfg.pose_length,
                vb.pp("position_embeddings"),
            )?,
            motion_cross_attn,
            motion2latent_upper: Mlp::new(h, h, h, vb.pp("motion2latent_upper"))?,
            motion2latent_hands: Mlp::new(h, h, h, vb.pp("motion2latent_hands"))?,
            motion2latent_lower: Mlp::new(h, h, h, vb.pp("motion2latent_lower"))?,
            face_proj: Linear::new(2 * h, h, true, vb.pp("face_proj"))?,
            upper_proj: Linear::new(2 * h, h, true, vb.pp("upper_proj"))?,
            hands_proj: Linear::new(2 * h, h, true, vb.pp("hands_proj"))?,
            lower_proj: Linear::new(2 * h, h, true, vb.pp("lower_proj"))?,
            body_proj: Linear::new(cfg.audio_f, h, true, vb.pp("body_proj"))?,
            face_scan: MambaScan::new(h, h, 4, h, vb.pp("face_scan"))?,
            upper_scan: MambaModel::new(h, 1, h, vb.pp("upper_scan"))?,
            hands_scan: MambaModel::new(h, 1, h, vb.pp("hands_scan"))?,
            lower_scan: MambaModel::new(h, 1, h, vb.pp("lower_scan"))?,
            face: PartHead::new(cfg, &vb, "face")?,
            upper: PartHead::new(cfg, &vb, "upper")?,
            hands: PartHead::new(cfg, &vb, "hands")?,
            lower: PartHead::new(cfg, &vb, "lower")?,
            face_jaw: if cfg.stream.as_ref().is_some_and(|s| s.jaw_head) {
                Some(Linear::new(h, 6, true, vb.pp("face_jaw"))?)
            } else {
                None
            },
            span: cfg.span(),
            period: cfg.pose_length,
        })
    }

    pub(super) fn forward(
        &self,
        global_motion: &Tensor,
        global_features: &Tensor,
        speaker_face: &Tensor,
        speaker_body: &Tensor,
        fusion_body: &Tensor,
        trace: &mut Trace,
    ) -> Result<GeneratorOutput> {
        let pe = |x: &Tensor| positional(&self.position_embeddings, x, self.span, self.period);
        let span = self.span;
        let parallel = trace.is_none();
        // The face scan needs only the speaker and the global features: it runs beside the
        // cross-attention decoder and the three body-part scans.
        let face_branch = || -> Result<Tensor> {
            let face_in = pe(speaker_face)?;
            self.face_scan.forward(
                &self
                    .face_proj
                    .forward(&Tensor::cat(&[&face_in, global_features], 2)?)?,
            )
        };
        let body_branch = || -> Result<[Tensor; 8]> {
            let memory = self.body_proj.forward(fusion_body)?;
            let mut q = pe(global_motion)?;
            for layer in &self.motion_cross_attn {
                q = layer.forward_span(&q, &memory, span)?;
            }
            let gm = (global_motion + &q)?;
            let upper = self.motion2latent_upper.forward(&gm)?;
            let hands = self.motion2latent_hands.forward(&gm)?;
            let lower = self.motion2latent_lower.forward(&gm)?;
            let scan = |model: &MambaModel,
                        proj: &Linear,
                        own: &Tensor,
                        a: &Tensor,
                        b: &Tensor|
             -> Result<Tensor> {
                let own_in = pe(&own.broadcast_add(speaker_body)?)?;
                model.forward_span(
                    &proj.forward(&Tensor::cat(&[&own_in, &(a + b)?], 2)?)?,
                    span,
                )
            };
            let (mu, (mh, ml)) = join(
                parallel,
                || scan(&self.upper_scan, &self.upper_proj, &upper, &hands, &lower),
                || {
                    join(
                        parallel,
                        || scan(&self.hands_scan, &self.hands_proj, &hands, &upper, &lower),
                        || scan(&self.lower_scan, &self.lower_proj, &lower, &upper, &hands),
                    )
                },
            );
            Ok([memory, q, upper, hands, lower, mu?, mh?, ml?])
        };
        let (face, body) = join(parallel, face_branch, body_branch);
        let (face, [memory, q, upper, hands, lower, mu, mh, ml]) = (face?, body?);
        record(trace, "local_scan.body_proj.output", &memory);
        record(trace, "local_scan.motion_cross_attn.output", &q);
        record(trace, "local_scan.motion2latent_upper.output", &upper);
        record(trace, "local_scan.motion2latent_hands.output", &hands);
        record(trace, "local_scan.motion2latent_lower.output", &lower);
        record(trace, "local_scan.face_scan.output", &face);
        record(trace, "local_scan.upper_scan.output", &mu);
        record(trace, "local_scan.hands_scan.output", &mh);
        record(trace, "local_scan.lower_scan.output", &ml);

        self.heads(&face, [(mu, upper), (mh, hands), (ml, lower)])
    }

    /// A fresh streaming state with attention windows of `window` frames.
    pub(super) fn stream_state(&self, window: usize, hidden: usize) -> LocalScanState {
        let part = |m: &MambaModel| (KvCache::new(window, hidden), m.zero_states());
        let caches = || {
            (0..self.motion_cross_attn.len())
                .map(|_| KvCache::new(window, hidden))
                .collect()
        };
        LocalScanState {
            cross_self: caches(),
            cross_memory: caches(),
            face: self.face_scan.zero_states(1),
            parts: [
                part(&self.upper_scan),
                part(&self.hands_scan),
                part(&self.lower_scan),
            ],
        }
    }

    /// Streaming steps of [`Self::forward`] for `n` sessions, `frames` frames each: `global_motion,
    /// global_features, speaker_face, speaker_body [n, frames, hidden]`, `fusion_body [n, frames,
    /// audio_f]`, `positions [n * frames]` the frame index of every row (session-major).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn step(
        &self,
        global_motion: &Tensor,
        global_features: &Tensor,
        speaker_face: &Tensor,
        speaker_body: &Tensor,
        fusion_body: &Tensor,
        positions: &[usize],
        states: &mut [&mut LocalScanState],
    ) -> Result<GeneratorOutput> {
        let (n, t, h) = global_motion.dims3()?;
        let pe_l = self
            .position_embeddings
            .rows(positions, self.period)?
            .reshape((n, t, h))?;
        let memory = self.body_proj.forward(fusion_body)?.reshape((n * t, h))?;
        let q = global_motion
            .reshape((n * t, h))?
            .broadcast_add(&pe_l.reshape((n * t, h))?)?;
        let q = self.step_cross_attention(q, &memory, states)?;
        let gm = (global_motion + q.reshape((n, t, h))?)?;
        let upper = self.motion2latent_upper.forward(&gm)?;
        let hands = self.motion2latent_hands.forward(&gm)?;
        let lower = self.motion2latent_lower.forward(&gm)?;
        let face_in = (speaker_face + &pe_l)?;
        let mut fs: Vec<&mut [MambaState]> =
            states.iter_mut().map(|s| s.face.as_mut_slice()).collect();
        let face = self.face_scan.step_multi(
            &self
                .face_proj
                .forward(&Tensor::cat(&[&face_in, global_features], 2)?)?,
            &mut fs,
        )?;
        let mut part = |k: usize,
                        model: &MambaModel,
                        proj: &Linear,
                        own: &Tensor,
                        a: &Tensor,
                        b: &Tensor|
         -> Result<Tensor> {
            let own_in = (own.broadcast_add(speaker_body)? + &pe_l)?;
            let x = proj.forward(&Tensor::cat(&[&own_in, &(a + b)?], 2)?)?;
            let mut caches: Vec<&mut KvCache> = Vec::with_capacity(n);
            let mut ms: Vec<&mut [MambaState]> = Vec::with_capacity(n);
            for s in states.iter_mut() {
                let s: &mut LocalScanState = s;
                let (c, m) = &mut s.parts[k];
                caches.push(c);
                ms.push(m.as_mut_slice());
            }
            model.step_multi(&x, &mut caches, &mut ms)
        };
        let mu = part(
            0,
            &self.upper_scan,
            &self.upper_proj,
            &upper,
            &hands,
            &lower,
        )?;
        let mh = part(
            1,
            &self.hands_scan,
            &self.hands_proj,
            &hands,
            &upper,
            &lower,
        )?;
        let ml = part(
            2,
            &self.lower_scan,
            &self.lower_proj,
            &lower,
            &upper,
            &hands,
        )?;
        self.heads(&face, [(mu, upper), (mh, hands), (ml, lower)])
    }

    /// The jaw head's bias, if there is a jaw head.
    pub(super) fn jaw_bias(&self) -> Option<&Tensor> {
        self.face_jaw.as_ref().and_then(Linear::bias)
    }

    /// The cross-attention decoder's step: `q, memory [n * frames, hidden]` (session-major), every
    /// layer's self and memory windows in `states`.
    fn step_cross_attention(
        &self,
        mut q: Tensor,
        memory: &Tensor,
        states: &mut [&mut LocalScanState],
    ) -> Result<Tensor> {
        let n = states.len();
        for (li, layer) in self.motion_cross_attn.iter().enumerate() {
            let mut sc: Vec<&mut KvCache> = Vec::with_capacity(n);
            let mut cc: Vec<&mut KvCache> = Vec::with_capacity(n);
            for s in states.iter_mut() {
                let s: &mut LocalScanState = s;
                let (a, b) = (&mut s.cross_self[li], &mut s.cross_memory[li]);
                sc.push(a);
                cc.push(b);
            }
            q = layer.step(&q, memory, &mut sc, &mut cc)?;
        }
        Ok(q)
    }

    /// The four part heads on the face scan's output and each body part's `(scan, latent)`
    /// (upper, hands, lower), summed.
    fn heads(&self, face: &Tensor, body: [(Tensor, Tensor); 3]) -> Result<GeneratorOutput> {
        let [(mu, upper), (mh, hands), (ml, lower)] = body;
        let (rec_face, cls_face) = self.face.forward(face)?;
        let jaw = self
            .face_jaw
            .as_ref()
            .map(|l| l.forward(face))
            .transpose()?;
        let (rec_upper, cls_upper) = self.upper.forward(&(mu + upper)?)?;
        let (rec_hands, cls_hands) = self.hands.forward(&(mh + hands)?)?;
        let (rec_lower, cls_lower) = self.lower.forward(&(ml + lower)?)?;
        Ok(GeneratorOutput {
            jaw,
            rec_face,
            rec_upper,
            rec_lower,
            rec_hands,
            cls_face,
            cls_upper,
            cls_lower,
            cls_hands,
        })
    }
}

/// Streaming state of a [`LocalScan`] for one session: the cross-attention decoder's self
/// and memory windows, the face scan's Mamba states, and each body part's attention window
/// and Mamba states (upper, hands, lower).
#[derive(Clone, Debug)]
pub(super) struct LocalScanState {
    cross_self: Vec<KvCache>,
    cross_memory: Vec<KvCache>,
    face: Vec<MambaState>,
    parts: [(KvCache, Vec<MambaState>); 3],
}

impl LocalScanState {
    pub(super) fn size_bytes(&self) -> usize {
        let m = |v: &[MambaState]| v.iter().map(MambaState::size_bytes).sum::<usize>();
        let k = |v: &[KvCache]| v.iter().map(KvCache::size_bytes).sum::<usize>();
        k(&self.cross_self)
            + k(&self.cross_memory)
            + m(&self.face)
            + self
                .parts
                .iter()
                .map(|(c, s)| c.size_bytes() + m(s))
                .sum::<usize>()
    }
}
