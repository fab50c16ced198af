//! The stage-2 MambaTalk generator (`models/mambatalk.py`): text and audio encoders, their
//! gated fusion, speaker embeddings, [`GlobalScan`] and [`LocalScan`], producing per-frame
//! latents and code logits for the four body parts.
//!
//! Weight names are the official `state_dict` keys, so official checkpoints load unchanged.
//! Layer counts are fixed by the architecture (1-layer global scans, 4-layer face scan,
//! 1-layer MambaModels, 8-layer cross-attention decoder); the widths come from [`GeneratorConfig`].

use std::collections::BTreeMap;

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::audio::{FrameEncoder, FrameEncoderState, WavEncoder};
use crate::mamba::MambaState;
use crate::mamba::{MambaModel, MambaScan};
use crate::nn::{Embedding, Linear, softmax_last};
use crate::skeleton::MOTION_DIMS;
use crate::stream::frontend::FrontEndConfig;
use crate::transformer::AttentionSpan;
use crate::transformer::KvCache;
use crate::transformer::{
    Mlp, PeriodicPositionalEncoding, TransformerDecoderLayer, TransformerEncoderLayer,
};
use crate::vq::ConvStackState;
use crate::vq::VqEncoder;

/// Number of speaker ids of BEAT2 (after the reference's id mapping).
pub const NUM_SPEAKERS: usize = 25;

/// Widths of the generator (`configs/mambatalk.yaml` names).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeneratorConfig {
    /// Transformer / scan width (768).
    pub hidden_size: usize,
    /// Audio and text feature width (512).
    pub audio_f: usize,
    /// Motion feature width (256).
    pub motion_f: usize,
    /// Codebook size of the part VQ-VAEs, also the latent width they predict (256).
    pub vae_codebook_size: usize,
    /// Frames per window (64); also the period of the positional encoding.
    pub pose_length: usize,
    /// Seed frames at the start of each window (4).
    pub pre_frames: usize,
    /// 6D pose width (330).
    pub pose_dims: usize,
    /// Vocabulary size of the word embeddings (11195).
    pub word_index_num: usize,
    /// Word embedding width (300, fastText).
    pub word_dims: usize,
    /// Present for the causal `stream` configuration; absent for the official model.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stream: Option<StreamOptions>,
}

/// What makes a generator the causal, streamable `stream` variant.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StreamOptions {
    /// The 30 fps audio front-end feeding the audio encoders.
    pub front_end: FrontEndConfig,
    /// Sliding window (frames) of every causal attention layer.
    pub window: usize,
    /// Conv layers of each audio encoder.
    pub audio_layers: usize,
    /// Future frames the audio encoders see (their only right context).
    pub audio_lookahead: usize,
    /// How the body parts' codes are chosen at inference (the face always takes the nearest
    /// code of its regressed latent).
    #[serde(default)]
    pub body_codes: CodeChoice,
    /// Output smoothing: each frame's decoded part vectors (6D rotations, expressions) are
    /// `s = smoothing * s_prev + (1 - smoothing) * x`, a causal one-pole low-pass carried in
    /// the session (0 = off; 0.5 lags the motion by about one frame).
    #[serde(default)]
    pub smoothing: f32,
    /// How the face latent is chosen at inference ([`FaceChoice`]).
    #[serde(default)]
    pub face_codes: FaceChoice,
    /// [`CodeChoice::Soft`]: temperature of the softmax over the classifier's logits.
    #[serde(default = "one")]
    pub temperature: f32,
    /// [`CodeChoice::Soft`]: standard deviation of the seeded, slowly varying noise added to
    /// the logits before the softmax (0 = the deterministic expected code).
    #[serde(default)]
    pub noise: f32,
    /// [`CodeChoice::Soft`]: frames between the noise's independent values (it is smoothly
    /// interpolated in between).
    #[serde(default = "eight")]
    pub noise_frames: u32,
    /// Whether the face branch's text encoder sees the words (the reference's) or always PAD:
    /// then words drive the body only and the face follows the audio alone.
    #[serde(default = "yes")]
    pub face_words: bool,
}

fn yes() -> bool {
    true
}

fn one() -> f32 {
    1.0
}

fn eight() -> u32 {
    8
}

/// How a streaming session turns the generator's face output into a latent.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FaceChoice {
    /// The nearest code of the regressed latent (the reference's inference).
    #[default]
    Nearest,
    /// The regressed latent itself, unquantised.
    Continuous,
}

/// How a streaming session turns the generator's outputs into body-part codes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CodeChoice {
    /// The classifier's argmax (the reference's inference).
    #[default]
    Classifier,
    /// The nearest code of the regressed latent (`rec_*`), as the reference does for the
    /// face: steadier when the classifier is unsure (small training sets).
    Latent,
    /// The regressed latent itself, unquantised: a continuous function of the input.
    Continuous,
    /// The classifier's expected code: `softmax((logits + noise) / temperature)` weights the
    /// codebook rows ([`StreamOptions::temperature`], [`StreamOptions::noise`]): continuous in
    /// the input, and with noise a seeded, reproducible sample of the classifier's choices.
    Soft,
}

impl GeneratorConfig {
    /// The official configuration (199,366,553 parameters).
    pub fn official() -> Self {
        Self {
            hidden_size: 768,
            audio_f: 512,
            motion_f: 256,
            vae_codebook_size: 256,
            pose_length: 64,
            pre_frames: 4,
            pose_dims: 330,
            word_index_num: 11195,
            word_dims: 300,
            stream: None,
        }
    }

    /// The default `stream` configuration: the official block structure at widths sized for
    /// dozens of real-time sessions per core pair, causal everywhere, 3 frames of audio
    /// look-ahead and a 32-frame attention window (see docs/MODEL.md).
    pub fn stream_default() -> Self {
        Self {
            hidden_size: 128,
            audio_f: 128,
            motion_f: 64,
            vae_codebook_size: 128,
            pose_length: 64,
            pre_frames: 4,
            pose_dims: 330,
            word_index_num: 4,
            word_dims: 64,
            stream: Some(StreamOptions {
                front_end: FrontEndConfig {
                    level: Some(crate::stream::frontend::LevelConfig::default()),
                    ..FrontEndConfig::default()
                },
                window: 32,
                audio_layers: 3,
                audio_lookahead: 3,
                body_codes: CodeChoice::Continuous,
                smoothing: 0.0,
                face_codes: FaceChoice::Continuous,
                temperature: 1.0,
                noise: 0.0,
                noise_frames: 8,
                face_words: true,
            }),
        }
    }

    /// The attention span of every attention layer.
    pub fn span(&self) -> AttentionSpan {
        match &self.stream {
            Some(o) => AttentionSpan::Causal { window: o.window },
            None => AttentionSpan::Full,
        }
    }

    /// Width of the motion input (`pose_dims + 3 + 4`).
    pub fn motion_dims(&self) -> usize {
        self.pose_dims + 7
    }

    /// Checks the widths the architecture needs (divisibility by the head counts, ...).
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.hidden_size == 0 || !self.hidden_size.is_multiple_of(8) {
            return Err(format!(
                "hidden_size {} must be a positive multiple of 8",
                self.hidden_size
            ));
        }
        if self.audio_f == 0 || !self.audio_f.is_multiple_of(4) {
            return Err(format!(
                "audio_f {} must be a positive multiple of 4",
                self.audio_f
            ));
        }
        if self.motion_f == 0
            || self.vae_codebook_size == 0
            || self.word_index_num == 0
            || self.word_dims == 0
        {
            return Err(
                "motion_f, vae_codebook_size, word_index_num and word_dims must be positive".into(),
            );
        }
        if self.pose_length == 0 || self.pre_frames >= self.pose_length {
            return Err(format!(
                "pre_frames {} must be smaller than pose_length {}",
                self.pre_frames, self.pose_length
            ));
        }
        if let Some(o) = &self.stream
            && (o.window == 0 || o.audio_layers == 0)
        {
            return Err("stream window and audio_layers must be positive".into());
        }
        if self.motion_dims() != MOTION_DIMS {
            return Err(format!(
                "pose_dims {} gives a motion input of {} channels, the skeleton has {MOTION_DIMS}",
                self.pose_dims,
                self.motion_dims()
            ));
        }
        Ok(())
    }
}

/// Inputs of one generator call (a batch of windows).
#[derive(Clone, Debug)]
pub struct GeneratorInput<'a> {
    /// Official: `[batch, samples, 3]` 16 kHz features (envelope, CTC id, normalised wave).
    /// Stream: `[batch, frames, features]` front-end features, one row per motion frame.
    pub audio: &'a Tensor,
    /// `[batch, frames]` word ids (u32 or i64), `< word_index_num`.
    pub words: &'a Tensor,
    /// `[batch, frames]` (or `[batch, frames, 1]`) speaker ids, `< 25`.
    pub speakers: &'a Tensor,
    /// `[batch, frames, 337]` motion: 6D pose, translation, contacts.
    pub motion: &'a Tensor,
    /// `[batch, frames, 337]`: 1 where the learnable query replaces the motion.
    pub mask: &'a Tensor,
}

/// Per-part outputs, each `[batch, frames, vae_codebook_size]`.
#[derive(Clone, Debug)]
pub struct GeneratorOutput {
    pub rec_face: Tensor,
    pub rec_upper: Tensor,
    pub rec_lower: Tensor,
    pub rec_hands: Tensor,
    pub cls_face: Tensor,
    pub cls_upper: Tensor,
    pub cls_lower: Tensor,
    pub cls_hands: Tensor,
}

/// Optional record of intermediate tensors, keyed by the reference module path.
type Trace<'a> = Option<&'a mut BTreeMap<String, Tensor>>;

fn record(trace: &mut Trace, name: &str, t: &Tensor) {
    if let Some(map) = trace.as_deref_mut() {
        map.insert(name.to_owned(), t.clone());
    }
}

/// Gated audio/text fusion: `g = softmax over pairs (2k, 2k+1) of at_attn([w | a])`,
/// `fusion = w * g[.., 1] + a * g[.., 0]`. `w, a [b, t, c]` -> `[b, t, c]`.
fn fuse(at_attn: &Linear, w: &Tensor, a: &Tensor, trace: &mut Trace, name: &str) -> Result<Tensor> {
    let (b, t, c) = w.dims3()?;
    let logits = at_attn.forward(&Tensor::cat(&[w, a], 2)?)?;
    record(trace, name, &logits);
    let g = softmax_last(&logits.reshape((b, t, c, 2))?)?;
    let g_audio = g.narrow(3, 0, 1)?.squeeze(3)?;
    let g_word = g.narrow(3, 1, 1)?.squeeze(3)?;
    (w * g_word)? + (a * g_audio)?
}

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

    /// Returns `(global_motion, global_features)`, both `[b, t, hidden]`, from `motion, mask
    /// [b, t, 337]`, `speaker_body [b, t, hidden]` and `fusion_face [b, t, audio_f]`.
    fn forward(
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
}

/// The official encoding (position inside the window, at most the table's length) or, for
/// the causal model, that of the absolute frame index from 0.
fn positional(
    pe: &PeriodicPositionalEncoding,
    x: &Tensor,
    span: AttentionSpan,
    period: usize,
) -> Result<Tensor> {
    match span {
        AttentionSpan::Full => pe.forward(x),
        AttentionSpan::Causal { .. } => pe.forward_from(x, 0, period),
    }
}

/// `rayon::join` when `parallel`, else the two calls in order (used while tracing, so that
/// recorded intermediates come from one thread).
fn join<A: Send, B: Send>(
    parallel: bool,
    a: impl FnOnce() -> A + Send,
    b: impl FnOnce() -> B + Send,
) -> (A, B) {
    if parallel {
        rayon::join(a, b)
    } else {
        (a(), b())
    }
}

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
            span: cfg.span(),
            period: cfg.pose_length,
        })
    }

    fn forward(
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

        let (rec_face, cls_face) = self.face.forward(&face)?;
        let (rec_upper, cls_upper) = self.upper.forward(&(mu + upper)?)?;
        let (rec_hands, cls_hands) = self.hands.forward(&(mh + hands)?)?;
        let (rec_lower, cls_lower) = self.lower.forward(&(ml + lower)?)?;
        Ok(GeneratorOutput {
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

/// The audio encoder of a generator: the official sample-rate `WavEncoder`, or the stream
/// model's frame-rate [`FrameEncoder`].
#[derive(Clone, Debug)]
pub enum AudioEncoder {
    Wav(WavEncoder),
    Frames(FrameEncoder),
}

impl AudioEncoder {
    fn forward(&self, audio: &Tensor) -> Result<Tensor> {
        match self {
            AudioEncoder::Wav(w) => w.forward(audio),
            AudioEncoder::Frames(f) => f.forward(audio),
        }
    }
}

/// The MambaTalk generator.
#[derive(Clone, Debug)]
pub struct Generator {
    cfg: GeneratorConfig,
    text_pre_encoder_face: Embedding,
    text_encoder_face: Linear,
    text_pre_encoder_body: Embedding,
    text_encoder_body: Linear,
    audio_pre_encoder_face: AudioEncoder,
    audio_pre_encoder_body: AudioEncoder,
    at_attn_face: Linear,
    at_attn_body: Linear,
    global_scan: GlobalScan,
    local_scan: LocalScan,
    speaker_encoder_face: Embedding,
    speaker_encoder_body: Embedding,
}

impl Generator {
    /// Loads the generator (official `state_dict` names at the root of `vb`).
    pub fn new(cfg: GeneratorConfig, vb: VarBuilder) -> Result<Self> {
        cfg.validate().map_err(candle_core::Error::Msg)?;
        let (h, af) = (cfg.hidden_size, cfg.audio_f);
        let audio = |name: &str, channels: usize| -> Result<AudioEncoder> {
            Ok(match &cfg.stream {
                None => AudioEncoder::Wav(WavEncoder::new(af, channels, vb.pp(name))?),
                Some(o) => AudioEncoder::Frames(FrameEncoder::new(
                    o.front_end.dims(),
                    af,
                    o.audio_layers,
                    o.audio_lookahead,
                    vb.pp(name),
                )?),
            })
        };
        Ok(Self {
            text_pre_encoder_face: Embedding::new(
                cfg.word_index_num,
                cfg.word_dims,
                vb.pp("text_pre_encoder_face"),
            )?,
            text_encoder_face: Linear::new(cfg.word_dims, af, true, vb.pp("text_encoder_face"))?,
            text_pre_encoder_body: Embedding::new(
                cfg.word_index_num,
                cfg.word_dims,
                vb.pp("text_pre_encoder_body"),
            )?,
            text_encoder_body: Linear::new(cfg.word_dims, af, true, vb.pp("text_encoder_body"))?,
            audio_pre_encoder_face: audio("audio_pre_encoder_face", 3)?,
            audio_pre_encoder_body: audio("audio_pre_encoder_body", 2)?,
            at_attn_face: Linear::new(2 * af, 2 * af, true, vb.pp("at_attn_face"))?,
            at_attn_body: Linear::new(2 * af, 2 * af, true, vb.pp("at_attn_body"))?,
            global_scan: GlobalScan::new(&cfg, vb.pp("global_scan"))?,
            local_scan: LocalScan::new(&cfg, vb.pp("local_scan"))?,
            speaker_encoder_face: Embedding::new(NUM_SPEAKERS, h, vb.pp("speaker_encoder_face"))?,
            speaker_encoder_body: Embedding::new(NUM_SPEAKERS, h, vb.pp("speaker_encoder_body"))?,
            cfg,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &GeneratorConfig {
        &self.cfg
    }

    /// The face and body text encodings of `words [batch, frames]`; the face branch sees PAD
    /// only when [`StreamOptions::face_words`] is off (the official model always sees words).
    fn encode_words(&self, words: &Tensor) -> Result<(Tensor, Tensor)> {
        let face_words = if self.cfg.stream.as_ref().is_none_or(|s| s.face_words) {
            words.clone()
        } else {
            words.zeros_like()?
        };
        let face = self
            .text_encoder_face
            .forward(&self.text_pre_encoder_face.forward(&face_words)?)?;
        let body = self
            .text_encoder_body
            .forward(&self.text_pre_encoder_body.forward(words)?)?;
        Ok((face, body))
    }

    /// One forward pass (eval mode). See [`GeneratorInput`] for shapes.
    pub fn forward(&self, input: &GeneratorInput) -> Result<GeneratorOutput> {
        self.forward_traced(input, None)
    }

    /// [`Self::forward`] that also records intermediate tensors under the reference's module
    /// paths (`"global_scan.face_scan.output"`, ...) when `trace` is given.
    pub fn forward_traced(
        &self,
        input: &GeneratorInput,
        mut trace: Trace,
    ) -> Result<GeneratorOutput> {
        let (b, t, _) = input.motion.dims3()?;
        let speech =
            self.encode_speech_traced(input.audio, &input.words.reshape((b, t))?, &mut trace)?;
        self.forward_speech_traced(
            &speech,
            input.speakers,
            input.motion,
            input.mask,
            &mut trace,
        )
    }

    /// The part of a forward pass that depends only on audio and words (both audio
    /// encoders, text encoders, gated fusion): `audio` as in [`GeneratorInput`], `words
    /// [batch, frames]`. Windows can be encoded ahead of, or beside, the motion-dependent rest.
    pub fn encode_speech(&self, audio: &Tensor, words: &Tensor) -> Result<Speech> {
        self.encode_speech_traced(audio, words, &mut None)
    }

    /// The rest of the forward pass, from encoded speech: `speakers [batch, frames(, 1)]`,
    /// `motion, mask [batch, frames, 337]`.
    pub fn forward_speech(
        &self,
        speech: &Speech,
        speakers: &Tensor,
        motion: &Tensor,
        mask: &Tensor,
    ) -> Result<GeneratorOutput> {
        self.forward_speech_traced(speech, speakers, motion, mask, &mut None)
    }

    fn encode_speech_traced(
        &self,
        audio: &Tensor,
        words: &Tensor,
        trace: &mut Trace,
    ) -> Result<Speech> {
        let t = words.dim(1)?;
        let (word_face, word_body) = self.encode_words(words)?;
        record(trace, "text_encoder_face.output", &word_face);
        record(trace, "text_encoder_body.output", &word_body);

        let audio = audio.to_dtype(DType::F32)?;
        // The official body encoder reads the envelope and CTC channels; the stream encoders
        // both read all front-end features.
        let body_audio = match &self.audio_pre_encoder_body {
            AudioEncoder::Wav(_) => audio.narrow(2, 0, 2)?,
            AudioEncoder::Frames(_) => audio.clone(),
        };
        let (audio_face, audio_body) = join(
            trace.is_none(),
            || self.audio_pre_encoder_face.forward(&audio),
            || self.audio_pre_encoder_body.forward(&body_audio),
        );
        let (audio_face, audio_body) = (audio_face?, audio_body?);
        record(trace, "audio_pre_encoder_face.output", &audio_face);
        record(trace, "audio_pre_encoder_body.output", &audio_body);
        let audio_face = match_length(&audio_face, t)?;
        let audio_body = match_length(&audio_body, t)?;

        let fusion_face = fuse(
            &self.at_attn_face,
            &word_face,
            &audio_face,
            trace,
            "at_attn_face.output",
        )?;
        let fusion_body = fuse(
            &self.at_attn_body,
            &word_body,
            &audio_body,
            trace,
            "at_attn_body.output",
        )?;
        Ok(Speech {
            fusion_face,
            fusion_body,
        })
    }

    fn forward_speech_traced(
        &self,
        speech: &Speech,
        speakers: &Tensor,
        motion: &Tensor,
        mask: &Tensor,
        trace: &mut Trace,
    ) -> Result<GeneratorOutput> {
        let (b, t, _) = motion.dims3()?;
        let speakers = speakers.reshape((b, t))?;
        let speaker_face = self.speaker_encoder_face.forward(&speakers)?;
        let speaker_body = self.speaker_encoder_body.forward(&speakers)?;
        record(
            trace,
            "speaker_encoder_face.output",
            &speaker_face.unsqueeze(2)?,
        );
        record(
            trace,
            "speaker_encoder_body.output",
            &speaker_body.unsqueeze(2)?,
        );

        let (global_motion, global_features) = self.global_scan.forward(
            motion,
            mask,
            &speaker_face,
            &speaker_body,
            &speech.fusion_face,
            trace,
        )?;
        self.local_scan.forward(
            &global_motion,
            &global_features,
            &speaker_face,
            &speaker_body,
            &speech.fusion_body,
            trace,
        )
    }
}

/// Encoded speech of a batch of windows (see [`Generator::encode_speech`]).
#[derive(Clone, Debug)]
pub struct Speech {
    /// `[batch, frames, audio_f]` fused audio/text features for the face path.
    pub fusion_face: Tensor,
    /// `[batch, frames, audio_f]` for the body path.
    pub fusion_body: Tensor,
}

/// The reference's audio/motion length matching: crop `a [b, t', c]` to `t` frames, or
/// append its last `t - t'` frames.
fn match_length(a: &Tensor, t: usize) -> Result<Tensor> {
    let ta = a.dim(1)?;
    if ta == t {
        return Ok(a.clone());
    }
    if ta > t {
        return a.narrow(1, 0, t);
    }
    let diff = t - ta;
    let tail = a.narrow(1, ta.saturating_sub(diff), diff.min(ta))?;
    let out = Tensor::cat(&[a, &tail], 1)?;
    if out.dim(1)? != t {
        candle_core::bail!("audio features have {ta} frames, too few to pad to {t} motion frames");
    }
    Ok(out)
}

/// Streaming state of one session of a `stream` generator: every conv buffer, KV window and
/// Mamba state of the network, and the frame counter. Its size is fixed by the config.
#[derive(Clone, Debug)]
pub struct GeneratorState {
    frame: usize,
    audio_face: FrameEncoderState,
    audio_body: FrameEncoderState,
    motion_encoder: ConvStackState,
    body_q: KvCache,
    motion_self: KvCache,
    global_face: Vec<MambaState>,
    global_body: Vec<MambaState>,
    cross_self: Vec<KvCache>,
    cross_memory: Vec<KvCache>,
    local_face: Vec<MambaState>,
    /// upper, hands, lower: attention window and Mamba states.
    parts: [(KvCache, Vec<MambaState>); 3],
}

impl GeneratorState {
    /// Frames stepped so far.
    pub fn frame(&self) -> usize {
        self.frame
    }

    /// Bytes held (independent of the stream length).
    pub fn size_bytes(&self) -> usize {
        let m = |v: &[MambaState]| v.iter().map(MambaState::size_bytes).sum::<usize>();
        let k = |v: &[KvCache]| v.iter().map(KvCache::size_bytes).sum::<usize>();
        self.audio_face.size_bytes()
            + self.audio_body.size_bytes()
            + self.motion_encoder.size_bytes()
            + self.body_q.size_bytes()
            + self.motion_self.size_bytes()
            + m(&self.global_face)
            + m(&self.global_body)
            + k(&self.cross_self)
            + k(&self.cross_memory)
            + m(&self.local_face)
            + self
                .parts
                .iter()
                .map(|(c, s)| c.size_bytes() + m(s))
                .sum::<usize>()
    }
}

/// One frame of one session for [`Generator::step`].
#[derive(Clone, Copy, Debug)]
pub struct StepInput<'a> {
    /// This frame's face audio encoding `[audio_f]` (from [`Generator::step_audio`]).
    pub audio_face: &'a [f32],
    /// This frame's body audio encoding `[audio_f]`.
    pub audio_body: &'a [f32],
    /// Word id (PAD = 0).
    pub word: u32,
    /// Speaker id.
    pub speaker: u32,
    /// Seed motion `[337]`, or None for the learnable query (every frame after the seeds).
    pub motion: Option<&'a [f32]>,
}

impl Generator {
    fn frame_encoders(&self) -> Result<(&FrameEncoder, &FrameEncoder)> {
        match (&self.audio_pre_encoder_face, &self.audio_pre_encoder_body) {
            (AudioEncoder::Frames(f), AudioEncoder::Frames(b)) => Ok((f, b)),
            _ => candle_core::bail!("only a `stream` generator can step"),
        }
    }

    /// Frames the audio encoders look ahead (0 for the official model, which cannot step).
    pub fn audio_lookahead(&self) -> usize {
        self.cfg.stream.as_ref().map_or(0, |o| o.audio_lookahead)
    }

    /// A fresh streaming state for one session (`stream` generators only).
    pub fn stream_state(&self) -> Result<GeneratorState> {
        let (fe, be) = self.frame_encoders()?;
        let AttentionSpan::Causal { window } = self.cfg.span() else {
            candle_core::bail!("only a `stream` generator can step")
        };
        let h = self.cfg.hidden_size;
        let g = &self.global_scan;
        let l = &self.local_scan;
        let part = |m: &MambaModel| (KvCache::new(window, h), m.zero_states());
        Ok(GeneratorState {
            frame: 0,
            audio_face: fe.stream_state()?,
            audio_body: be.stream_state()?,
            motion_encoder: g.motion_encoder.stream_state()?,
            body_q: KvCache::new(window, h),
            motion_self: KvCache::new(window, h),
            global_face: g.face_scan.zero_states(1),
            global_body: g.body_scan.zero_states(1),
            cross_self: (0..l.motion_cross_attn.len())
                .map(|_| KvCache::new(window, h))
                .collect(),
            cross_memory: (0..l.motion_cross_attn.len())
                .map(|_| KvCache::new(window, h))
                .collect(),
            local_face: l.face_scan.zero_states(1),
            parts: [
                part(&l.upper_scan),
                part(&l.hands_scan),
                part(&l.lower_scan),
            ],
        })
    }

    /// One front-end frame for each of `n` sessions (`features [n, dims]`, or None for the
    /// zero frames that flush the look-ahead at the end): returns the face and body audio
    /// encodings `[m, audio_f]` of the sessions whose encoded frame became ready (the frame
    /// `audio_lookahead()` back), and those sessions' indices.
    pub fn step_audio(
        &self,
        features: Option<&[f32]>,
        states: &mut [&mut GeneratorState],
    ) -> Result<(Tensor, Tensor, Vec<usize>)> {
        let (fe, be) = self.frame_encoders()?;
        let dev = self.global_scan.learnable_query.device().clone();
        let mut fs: Vec<&mut FrameEncoderState> =
            states.iter_mut().map(|s| &mut s.audio_face).collect();
        let (face, idx) = fe.step_multi(features, &mut fs, &dev)?;
        let mut bs: Vec<&mut FrameEncoderState> =
            states.iter_mut().map(|s| &mut s.audio_body).collect();
        let (body, idx_b) = be.step_multi(features, &mut bs, &dev)?;
        if idx != idx_b {
            candle_core::bail!("face and body audio encoders disagree on readiness");
        }
        Ok((face, body, idx))
    }

    /// Advances `n` sessions by one frame each (batched: every projection is one GEMM over
    /// the sessions). Returns the per-part outputs as `[n, 1, codebook]` tensors.
    pub fn step(
        &self,
        inputs: &[StepInput],
        states: &mut [&mut GeneratorState],
    ) -> Result<GeneratorOutput> {
        let n = inputs.len();
        let cfg = &self.cfg;
        let (h, af) = (cfg.hidden_size, cfg.audio_f);
        if states.len() != n || n == 0 {
            candle_core::bail!(
                "step needs one state per input ({} inputs, {} states)",
                n,
                states.len()
            );
        }
        let dev = self.global_scan.learnable_query.device().clone();
        let ids = |f: &dyn Fn(&StepInput) -> u32| {
            Tensor::from_vec(inputs.iter().map(f).collect::<Vec<u32>>(), (n, 1), &dev)
        };
        let words = ids(&|i| i.word)?;
        let speakers = ids(&|i| i.speaker)?;
        let rows = |audio_face: bool, w: usize| -> Result<Tensor> {
            let mut v = Vec::with_capacity(n * w);
            for i in inputs {
                let r = if audio_face {
                    i.audio_face
                } else {
                    i.audio_body
                };
                if r.len() != w {
                    candle_core::bail!("step input row of {} values, expected {w}", r.len());
                }
                v.extend_from_slice(r);
            }
            Tensor::from_vec(v, (n, 1, w), &dev)
        };
        let audio_face = rows(true, af)?;
        let audio_body = rows(false, af)?;
        let (word_face, word_body) = self.encode_words(&words)?;
        let mut no_trace: Trace = None;
        let fusion_face = fuse(
            &self.at_attn_face,
            &word_face,
            &audio_face,
            &mut no_trace,
            "",
        )?;
        let fusion_body = fuse(
            &self.at_attn_body,
            &word_body,
            &audio_body,
            &mut no_trace,
            "",
        )?;
        let speaker_face = self.speaker_encoder_face.forward(&speakers)?; // [n, 1, h]
        let speaker_body = self.speaker_encoder_body.forward(&speakers)?;
        let positions: Vec<usize> = states.iter().map(|s| s.frame).collect();

        // ---- GlobalScan
        let g = &self.global_scan;
        let md = cfg.motion_dims();
        let query = g.learnable_query.flatten_all()?.to_vec1::<f32>()?;
        let mut motion = Vec::with_capacity(n * md);
        for i in inputs {
            match i.motion {
                Some(m) if m.len() == md => motion.extend_from_slice(m),
                Some(m) => {
                    candle_core::bail!("seed motion row of {} values, expected {md}", m.len())
                }
                None => motion.extend_from_slice(&query),
            }
        }
        let mut me: Vec<&mut ConvStackState> =
            states.iter_mut().map(|s| &mut s.motion_encoder).collect();
        let body_features = g.motion_encoder.step_multi(&motion, &mut me)?;
        let body_features = Tensor::from_vec(body_features, (n, 1, cfg.motion_f), &dev)?;
        let motion_features = g
            .motion_proj2
            .forward(&g.motion_proj1.forward(&body_features)?)?;
        let mut caches: Vec<&mut KvCache> = states.iter_mut().map(|s| &mut s.body_q).collect();
        let speaker_body_att = g
            .body_q_self_attn
            .step(&speaker_body.reshape((n, h))?, &mut caches)?;
        let pe_g = g.position_embeddings.rows(&positions, g.period)?;
        let pe_in = ((speaker_body_att + motion_features.reshape((n, h))?)? + &pe_g)?;
        let mut caches: Vec<&mut KvCache> = states.iter_mut().map(|s| &mut s.motion_self).collect();
        let global_motion = g
            .motion_self_encoder
            .step(&pe_in, &mut caches)?
            .reshape((n, 1, h))?;
        let mut fs: Vec<&mut [MambaState]> = states
            .iter_mut()
            .map(|s| s.global_face.as_mut_slice())
            .collect();
        let face = g.face_scan.step_multi(&fusion_face, &mut fs)?;
        let mut bs: Vec<&mut [MambaState]> = states
            .iter_mut()
            .map(|s| s.global_body.as_mut_slice())
            .collect();
        let body = g.body_scan.step_multi(&body_features, &mut bs)?;
        let global_features = g.out.forward(&Tensor::cat(&[face, body], 2)?)?;

        // ---- LocalScan
        let l = &self.local_scan;
        let pe_l = l
            .position_embeddings
            .rows(&positions, l.period)?
            .reshape((n, 1, h))?;
        let memory = l.body_proj.forward(&fusion_body)?.reshape((n, h))?;
        let mut q = global_motion
            .reshape((n, h))?
            .broadcast_add(&pe_l.reshape((n, h))?)?;
        for (li, layer) in l.motion_cross_attn.iter().enumerate() {
            let mut sc: Vec<&mut KvCache> = Vec::with_capacity(n);
            let mut cc: Vec<&mut KvCache> = Vec::with_capacity(n);
            for s in states.iter_mut() {
                let s: &mut GeneratorState = s;
                let (a, b) = (&mut s.cross_self[li], &mut s.cross_memory[li]);
                sc.push(a);
                cc.push(b);
            }
            q = layer.step(&q, &memory, &mut sc, &mut cc)?;
        }
        let gm = (&global_motion + q.reshape((n, 1, h))?)?;
        let upper = l.motion2latent_upper.forward(&gm)?;
        let hands = l.motion2latent_hands.forward(&gm)?;
        let lower = l.motion2latent_lower.forward(&gm)?;
        let face_in = (&speaker_face + &pe_l)?;
        let mut fs: Vec<&mut [MambaState]> = states
            .iter_mut()
            .map(|s| s.local_face.as_mut_slice())
            .collect();
        let face = l.face_scan.step_multi(
            &l.face_proj
                .forward(&Tensor::cat(&[&face_in, &global_features], 2)?)?,
            &mut fs,
        )?;
        let mut part = |k: usize,
                        model: &MambaModel,
                        proj: &Linear,
                        own: &Tensor,
                        a: &Tensor,
                        b: &Tensor|
         -> Result<Tensor> {
            let own_in = (own.broadcast_add(&speaker_body)? + &pe_l)?;
            let x = proj.forward(&Tensor::cat(&[&own_in, &(a + b)?], 2)?)?;
            let mut caches: Vec<&mut KvCache> = Vec::with_capacity(n);
            let mut ms: Vec<&mut [MambaState]> = Vec::with_capacity(n);
            for s in states.iter_mut() {
                let s: &mut GeneratorState = s;
                let (c, m) = &mut s.parts[k];
                caches.push(c);
                ms.push(m.as_mut_slice());
            }
            model.step_multi(&x, &mut caches, &mut ms)
        };
        let mu = part(0, &l.upper_scan, &l.upper_proj, &upper, &hands, &lower)?;
        let mh = part(1, &l.hands_scan, &l.hands_proj, &hands, &upper, &lower)?;
        let ml = part(2, &l.lower_scan, &l.lower_proj, &lower, &upper, &hands)?;
        for s in states.iter_mut() {
            s.frame += 1;
        }
        let (rec_face, cls_face) = l.face.forward(&face)?;
        let (rec_upper, cls_upper) = l.upper.forward(&(mu + upper)?)?;
        let (rec_hands, cls_hands) = l.hands.forward(&(mh + hands)?)?;
        let (rec_lower, cls_lower) = l.lower.forward(&(ml + lower)?)?;
        Ok(GeneratorOutput {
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
