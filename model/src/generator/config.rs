//! [`GeneratorConfig`]: the widths of the generator, and the [`StreamOptions`] that make it
//! the causal, streamable variant.

use serde::{Deserialize, Serialize};

use crate::skeleton::MOTION_DIMS;
use crate::stream::frontend::FrontEndConfig;
use crate::transformer::AttentionSpan;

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
    /// How the body parts' codes are chosen at inference (the face: [`Self::face_codes`]).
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
    /// [`CodeChoice::Soft`] and [`FaceChoice::Soft`]: temperature of the softmax over the
    /// classifier's logits.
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
    /// Spread of the face latent: the regressed face latent `z` becomes `c + spread (z - c)`,
    /// `c` the mean of the face codebook's rows, before [`FaceChoice::Nearest`] /
    /// [`FaceChoice::Continuous`] take it (1 = as regressed). A latent regressed under an MSE
    /// loss is pulled towards the centre of what it cannot predict; this undoes part of that
    /// pull, a fixed decoding setting like the temperature (it reads no audio, adds no noise).
    #[serde(default = "one")]
    pub face_spread: f32,
    /// Whether the face branch's text encoder sees the words (the reference's) or always PAD:
    /// then words drive the body only and the face follows the audio alone.
    #[serde(default = "yes")]
    pub face_words: bool,
    /// A jaw head (not in the reference): a linear map of the face scan's output to the jaw's
    /// 6D rotation, trained on the jaw alone (`mambatalk-train stage2 --jaw-weight`), which
    /// replaces the jaw the face decoder gives. The face code carries the jaw together with
    /// 100 expression coefficients; a head of its own lets the jaw follow the syllables of
    /// any voice while the codes carry the expressions.
    #[serde(default)]
    pub jaw_head: bool,
    /// Gain of the jaw head's output about its bias `b`: the jaw becomes `b + gain (j - b)`
    /// (1 = as regressed). Like [`Self::face_spread`], it undoes the shrinking an MSE-trained
    /// regression has towards the mean; a fixed decoding setting (no audio read, no noise).
    #[serde(default = "one")]
    pub jaw_gain: f32,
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
    /// The face classifier's expected code under the session's seeded sampler noise, as
    /// [`CodeChoice::Soft`] does for the body (same temperature, noise and period; the face
    /// draws its own noise stream). Needs a model whose face classifier was trained
    /// (`mambatalk-train stage2 --face-nll`).
    Soft,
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
                face_spread: 1.0,
                face_words: true,
                jaw_head: false,
                jaw_gain: 1.0,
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
