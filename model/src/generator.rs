//! The stage-2 MambaTalk generator (`models/mambatalk.py`): text and audio encoders, their
//! gated fusion, speaker embeddings, [`GlobalScan`] and [`LocalScan`], producing per-frame
//! latents and code logits for the four body parts.
//!
//! Weight names are the official `state_dict` keys, so official checkpoints load unchanged.
//! Layer counts are fixed by the architecture (1-layer global scans, 4-layer face scan,
//! 1-layer MambaModels, 8-layer cross-attention decoder); the widths come from [`GeneratorConfig`].

use std::collections::BTreeMap;

use candle_core::{DType, Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::audio::{FrameEncoder, WavEncoder};
use crate::nn::{Embedding, Linear, softmax_last};
use crate::transformer::{AttentionSpan, PeriodicPositionalEncoding};

mod config;
mod global;
mod local;
mod step;

pub use config::{CodeChoice, FaceChoice, GeneratorConfig, StreamOptions};
pub use global::GlobalScan;
pub use local::LocalScan;
pub use step::{GeneratorState, StepInput};

/// Number of speaker ids of BEAT2 (after the reference's id mapping).
pub const NUM_SPEAKERS: usize = 25;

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

/// Per-part outputs, each `[batch, frames, vae_codebook_size]`, and the jaw head's.
#[derive(Clone, Debug)]
pub struct GeneratorOutput {
    /// `[batch, frames, 6]` the jaw's 6D rotation from the jaw head
    /// ([`StreamOptions::jaw_head`]); `None` without one.
    pub jaw: Option<Tensor>,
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
/// `fusion = w * g[.., 1] + a * g[.., 0]`. `w, a [batch, frames, c]` -> `[batch, frames, c]`.
fn fuse(at_attn: &Linear, w: &Tensor, a: &Tensor, trace: &mut Trace, name: &str) -> Result<Tensor> {
    let (b, t, c) = w.dims3()?;
    let logits = at_attn.forward(&Tensor::cat(&[w, a], 2)?)?;
    record(trace, name, &logits);
    let g = softmax_last(&logits.reshape((b, t, c, 2))?)?;
    let g_audio = g.narrow(3, 0, 1)?.squeeze(3)?;
    let g_word = g.narrow(3, 1, 1)?.squeeze(3)?;
    (w * g_word)? + (a * g_audio)?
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

    /// The jaw head's bias `[6]` (its output for a zero input; the centre of
    /// [`StreamOptions::jaw_gain`]); `None` without a jaw head.
    pub fn jaw_bias(&self) -> Option<&Tensor> {
        self.local_scan.jaw_bias()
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
