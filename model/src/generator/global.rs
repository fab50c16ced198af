//! MambaTalk's `GlobalScan`: the masked motion encoder, the speaker and motion attention
//! layers and the face and body scans, as a whole-sequence [`GlobalScan::forward`] and the
//! streaming [`GlobalScan::step`] beside it (same sub-layers, one frame per session).

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::{GeneratorConfig, Trace, join, positional, record};
use crate::mamba::{MambaScan, MambaState};
use crate::nn::Linear;
use crate::transformer::{
    AttentionSpan, KvCache, Mlp, PeriodicPositionalEncoding, TransformerEncoderLayer,
};
use crate::vq::{ConvStackState, VqEncoder};

/// MambaTalk's `GlobalScan`.
#[derive(Clone, Debug)]
pub struct GlobalScan {
    learnable_query: Tensor,
    motion_encoder: VqEncoder,
    motion_proj1: Mlp,
    motion_proj2: Linear,
    position_embeddings: PeriodicPositionalEncoding,
    /// Loaded for checkpoint compatibility; its output is unused by the reference.
    face_q_self_attn: TransformerEncoderLayer,
    body_q_self_attn: TransformerEncoderLayer,
    motion_self_encoder: TransformerEncoderLayer,
    face_scan: MambaScan,
    body_scan: MambaScan,
    out: Linear,
    span: AttentionSpan,
    period: usize,
}

impl GlobalScan {
    /// Loads every submodule under `vb` (`global_scan.*`).
    pub fn new(cfg: &GeneratorConfig, vb: VarBuilder) -> Result<Self> {
        let (h, af, mf) = (cfg.hidden_size, cfg.audio_f, cfg.motion_f);
        Ok(Self {
            learnable_query: vb.get_with_hints(
                (1, 1, cfg.motion_dims()),
                "learnable_query",
                Init::Const(0.0),
            )?,
            motion_encoder: VqEncoder::new(
                3,
                cfg.motion_dims(),
                mf,
                cfg.stream.is_some(),
                vb.pp("motion_encoder"),
            )?,
            motion_proj1: Mlp::new(mf, h, mf, vb.pp("motion_proj1"))?,
            motion_proj2: Linear::new(mf, h, true, vb.pp("motion_proj2"))?,
            position_embeddings: PeriodicPositionalEncoding::new(
                h,
                cfg.pose_length,
                cfg.pose_length,
                vb.pp("position_embeddings"),
            )?,
            face_q_self_attn: TransformerEncoderLayer::new(
                h,
                4,
                h,
                vb.pp("face_q_self_attn.layers.0"),
            )?,
            body_q_self_attn: TransformerEncoderLayer::new(
                h,
                4,
                h,
                vb.pp("body_q_self_attn.layers.0"),
            )?,
            motion_self_encoder: TransformerEncoderLayer::new(
                h,
                4,
                h,
                vb.pp("motion_self_encoder.layers.0"),
            )?,
            face_scan: MambaScan::new(af, af, 1, 2 * af, vb.pp("face_scan"))?,
            body_scan: MambaScan::new(mf, mf, 1, h, vb.pp("body_scan"))?,
            out: Linear::new(af + mf, h, true, vb.pp("out"))?,
            span: cfg.span(),
            period: cfg.pose_length,
        })
    }

    /// Returns `(global_motion, global_features)`, both `[batch, frames, hidden]`, from `motion, mask
    /// [batch, frames, 337]`, `speaker_body [batch, frames, hidden]` and `fusion_face [batch, frames, audio_f]`.
    pub(super) fn forward(
        &self,
        motion: &Tensor,
        mask: &Tensor,
        speaker_face: &Tensor,
        speaker_body: &Tensor,
        fusion_face: &Tensor,
        trace: &mut Trace,
    ) -> Result<(Tensor, Tensor)> {
        // Two independent branches: the motion path, and the face scan over the fused audio.
        let motion_branch = || -> Result<[Tensor; 5]> {
            let query = self.learnable_query.broadcast_as(motion.shape())?;
            let masked = mask.eq(1.0)?.where_cond(&query, motion)?;
            let body_features = self.motion_encoder.forward(&masked)?;
            let motion_features = self
                .motion_proj2
                .forward(&self.motion_proj1.forward(&body_features)?)?;
            let speaker_body = self
                .body_q_self_attn
                .forward_span(speaker_body, self.span)?;
            let pe_in = positional(
                &self.position_embeddings,
                &(&speaker_body + &motion_features)?,
                self.span,
                self.period,
            )?;
            let global_motion = self.motion_self_encoder.forward_span(&pe_in, self.span)?;
            let body = self.body_scan.forward(&body_features)?;
            Ok([
                body_features,
                motion_features,
                speaker_body,
                global_motion,
                body,
            ])
        };
        let face_branch = || self.face_scan.forward(fusion_face);
        let (m, face) = join(trace.is_none(), motion_branch, face_branch);
        let [
            body_features,
            motion_features,
            speaker_body,
            global_motion,
            body,
        ] = m?;
        let face = face?;
        record(trace, "global_scan.motion_encoder.output", &body_features);
        record(trace, "global_scan.motion_proj2.output", &motion_features);
        if trace.is_some() {
            let dead = self.face_q_self_attn.forward(speaker_face)?;
            record(trace, "global_scan.face_q_self_attn.output", &dead);
        }
        record(trace, "global_scan.body_q_self_attn.output", &speaker_body);
        record(
            trace,
            "global_scan.motion_self_encoder.output",
            &global_motion,
        );
        record(trace, "global_scan.face_scan.output", &face);
        record(trace, "global_scan.body_scan.output", &body);
        let global_features = self.out.forward(&Tensor::cat(&[face, body], 2)?)?;
        record(trace, "global_scan.output0", &global_motion);
        record(trace, "global_scan.output1", &global_features);
        Ok((global_motion, global_features))
    }

    /// The device of the weights.
    pub(super) fn device(&self) -> &candle_core::Device {
        self.learnable_query.device()
    }

    /// A fresh streaming state with attention windows of `window` frames.
    pub(super) fn stream_state(&self, window: usize, hidden: usize) -> Result<GlobalScanState> {
        Ok(GlobalScanState {
            motion_encoder: self.motion_encoder.stream_state()?,
            body_q: KvCache::new(window, hidden),
            motion_self: KvCache::new(window, hidden),
            face: self.face_scan.zero_states(1),
            body: self.body_scan.zero_states(1),
        })
    }

    /// Streaming steps of [`Self::forward`] for `n` sessions, `frames` frames each (`n` = the
    /// states): `motion [n * frames]` is each frame's seed row `[337]` (None: the learnable
    /// query), `speaker_body [n, frames, hidden]`, `fusion_face [n, frames, audio_f]`, `positions
    /// [n * frames]` each frame's index (session-major throughout). Returns `(global_motion,
    /// global_features)`, both `[n, frames, hidden]`.
    pub(super) fn step(
        &self,
        motion: &[Option<&[f32]>],
        speaker_body: &Tensor,
        fusion_face: &Tensor,
        positions: &[usize],
        states: &mut [&mut GlobalScanState],
    ) -> Result<(Tensor, Tensor)> {
        let (n, t, h) = speaker_body.dims3()?;
        let rows_n = n * t;
        if motion.len() != rows_n || states.len() != n {
            candle_core::bail!(
                "global scan step: {} motion rows and {} states for [{n}, {t}] inputs",
                motion.len(),
                states.len()
            );
        }
        let dev = self.device().clone();
        let md = self.learnable_query.elem_count();
        let query = self.learnable_query.flatten_all()?.to_vec1::<f32>()?;
        let mut rows = Vec::with_capacity(rows_n * md);
        for m in motion {
            match m {
                Some(m) if m.len() == md => rows.extend_from_slice(m),
                Some(m) => {
                    candle_core::bail!("seed motion row of {} values, expected {md}", m.len())
                }
                None => rows.extend_from_slice(&query),
            }
        }
        let mut me: Vec<&mut ConvStackState> =
            states.iter_mut().map(|s| &mut s.motion_encoder).collect();
        let body_features = self.motion_encoder.step_multi(&rows, &mut me)?;
        let mf = body_features.len() / rows_n.max(1);
        let body_features = Tensor::from_vec(body_features, (n, t, mf), &dev)?;
        let motion_features = self
            .motion_proj2
            .forward(&self.motion_proj1.forward(&body_features)?)?;
        let mut caches: Vec<&mut KvCache> = states.iter_mut().map(|s| &mut s.body_q).collect();
        let speaker_body_att = self
            .body_q_self_attn
            .step(&speaker_body.reshape((rows_n, h))?, &mut caches)?;
        let pe_g = self.position_embeddings.rows(positions, self.period)?;
        let pe_in = ((speaker_body_att + motion_features.reshape((rows_n, h))?)? + &pe_g)?;
        let mut caches: Vec<&mut KvCache> = states.iter_mut().map(|s| &mut s.motion_self).collect();
        let global_motion = self
            .motion_self_encoder
            .step(&pe_in, &mut caches)?
            .reshape((n, t, h))?;
        let mut fs: Vec<&mut [MambaState]> =
            states.iter_mut().map(|s| s.face.as_mut_slice()).collect();
        let face = self.face_scan.step_multi(fusion_face, &mut fs)?;
        let mut bs: Vec<&mut [MambaState]> =
            states.iter_mut().map(|s| s.body.as_mut_slice()).collect();
        let body = self.body_scan.step_multi(&body_features, &mut bs)?;
        let global_features = self.out.forward(&Tensor::cat(&[face, body], 2)?)?;
        Ok((global_motion, global_features))
    }
}

/// Streaming state of a [`GlobalScan`] for one session: the motion encoder's conv buffers,
/// the two attention windows and the two scans' Mamba states.
#[derive(Clone, Debug)]
pub(super) struct GlobalScanState {
    motion_encoder: ConvStackState,
    body_q: KvCache,
    motion_self: KvCache,
    face: Vec<MambaState>,
    body: Vec<MambaState>,
}

impl GlobalScanState {
    pub(super) fn size_bytes(&self) -> usize {
        let m = |v: &[MambaState]| v.iter().map(MambaState::size_bytes).sum::<usize>();
        self.motion_encoder.size_bytes()
            + self.body_q.size_bytes()
            + self.motion_self.size_bytes()
            + m(&self.face)
            + m(&self.body)
    }
}
