//! [`StreamModel`] (the causal generator, its VQ decoders and the global-motion VAE) and
//! [`StreamSession`], the per-client incremental engine (docs/MODEL.md, "Streaming session").
//!
//! A session turns 16 kHz PCM (and optional word timings) into 30 fps frames as soon as each
//! frame's look-ahead has arrived. Weights are shared (`&StreamModel`); the session owns every
//! piece of mutable state, and its size does not grow with the stream. Many sessions advance
//! together with [`advance_sessions`], which stacks their next frames into one batch per step
//! (each frame equals what the session would compute alone, up to the accumulation order of
//! the batched products).
//!
//! Per frame: front-end features -> audio encoders (3 frames of look-ahead) -> generator step
//! -> per-part codes (classifier argmax; nearest code of the face latent) -> causal VQ
//! decoders -> axis-angle pose, expressions, contacts; translation from the causal
//! global-motion autoencoder, integrated from the seed's position.

use std::collections::VecDeque;

use candle_core::{D, DType, Device, Tensor};

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::generator::{
    CodeChoice, FaceChoice, Generator, GeneratorConfig, GeneratorState, NUM_SPEAKERS, StepInput,
};
pub use crate::motion::Frame;
use crate::motion::{Integrator, Motion, global_input_row, seed_motion, six};
pub use crate::networks::NETWORKS;
use crate::networks::Networks;
use crate::rotation as rot;
use crate::skeleton::{
    HAND_JOINTS, JAW, LOWER_JOINTS, MOTION_DIMS, NUM_EXPRESSIONS, POSE_AA_DIMS, UPPER_JOINTS,
    scatter_joints,
};
use crate::stream::frontend::{FPS, FrontEnd, FrontEndState, SAMPLE_RATE, frame_centre};
use crate::vq::{ConvStackState, VqVae};
use crate::weights::Weights;

mod advance;
mod config;
mod model;
mod motion_state;

pub use config::{SessionConfig, Word};

pub use advance::advance_sessions;
use advance::core_step;
use model::SamplerNoise;
pub use model::StreamModel;
use motion_state::{Decoded, MotionState, select};

/// Most words a session holds that can still affect a frame (ending at or after the next
/// frame's instant); a `push_words` beyond it is [`ModelError::TooManyWords`].
pub const MAX_PENDING_WORDS: usize = 10_000;

/// Frames an [`StreamSession::interrupt`] takes to reach the rest pose (and, afterwards, to
/// blend back into live motion): 10 frames = 333 ms.
pub const INTERRUPT_FRAMES: usize = 10;

#[derive(Clone, Debug, PartialEq)]
struct Interrupt {
    /// Frames since the interrupt (or since the blend back started).
    step: usize,
    /// First frame index whose audio arrived after the interrupt.
    resume_at: u64,
    /// Blending back to live motion.
    returning: bool,
}

/// The per-client streaming engine. See the module docs.
#[derive(Debug)]
pub struct StreamSession<'m> {
    model: &'m StreamModel,
    cfg: SessionConfig,
    front: FrontEndState,
    /// Front-end frames not yet through the audio encoders.
    features: VecDeque<Vec<f32>>,
    /// Look-ahead flush steps still to run (after `finish`).
    flush: usize,
    /// Audio encodings `(face, body)` awaiting their generator step, in frame order.
    encoded: VecDeque<(Vec<f32>, Vec<f32>)>,
    generator: GeneratorState,
    decoders: [ConvStackState; 4],
    global_encoder: ConvStackState,
    global_decoder: ConvStackState,
    seed_rows: Vec<f32>,
    /// Words `(id, start, end)` that can still affect a frame, sorted by start (ties in
    /// arrival order); words that ended before the next frame are dropped as frames pass.
    words: VecDeque<(u32, f64, f64)>,
    /// Words are known up to this time (seconds), once any arrived.
    words_until: Option<f64>,
    words_released: bool,
    next_frame: u64,
    motion: MotionState,
    noise: SamplerNoise,
    finished: bool,
}

impl<'m> StreamSession<'m> {
    /// A new session at the start of a stream.
    pub fn new(model: &'m StreamModel, cfg: SessionConfig) -> Result<Self> {
        if cfg.speaker as usize >= NUM_SPEAKERS {
            return Err(ModelError::Input(format!(
                "speaker id {} is out of range (0..{NUM_SPEAKERS})",
                cfg.speaker
            )));
        }
        if !cfg.intensity.is_finite() || !(0.0..=2.0).contains(&cfg.intensity) {
            return Err(ModelError::Input(format!(
                "intensity {} must be within 0..=2",
                cfg.intensity
            )));
        }
        let vocab_size = model.nets.cfg.generator.word_index_num;
        if let Some((w, id)) = cfg.vocab.iter().find(|(_, id)| **id as usize >= vocab_size) {
            return Err(ModelError::Input(format!(
                "vocabulary maps `{w}` to {id}, outside the model's {vocab_size} words"
            )));
        }
        let pre = model.nets.cfg.generator.pre_frames;
        let seed = cfg.seed.clone().unwrap_or_else(|| Motion::rest(pre));
        seed.check_seed(pre)?;
        let seed_rows = seed_motion(&seed, pre);
        Ok(Self {
            model,
            front: FrontEndState::default(),
            features: VecDeque::new(),
            flush: 0,
            encoded: VecDeque::new(),
            generator: model.nets.generator.stream_state()?,
            decoders: [
                model.nets.face.decoder().stream_state()?,
                model.nets.upper.decoder().stream_state()?,
                model.nets.hands.decoder().stream_state()?,
                model.nets.lower.decoder().stream_state()?,
            ],
            global_encoder: model.nets.global.encoder().stream_state()?,
            global_decoder: model.nets.global.decoder().stream_state()?,
            seed_rows,
            words: VecDeque::new(),
            words_until: None,
            words_released: false,
            next_frame: 0,
            motion: MotionState::new(seed.origin(), model.smoothing()),
            noise: SamplerNoise::default(),
            finished: false,
            cfg,
        })
    }

    /// Index of the next frame to be emitted.
    pub fn next_frame(&self) -> u64 {
        self.next_frame
    }

    /// 16 kHz samples received.
    pub fn received_samples(&self) -> u64 {
        self.front.received()
    }

    /// True after [`Self::finish`] once every frame has been emitted.
    pub fn is_done(&self) -> bool {
        self.finished && self.features.is_empty() && self.flush == 0 && self.encoded.is_empty()
    }

    /// Words held that can still affect a frame (at most [`MAX_PENDING_WORDS`]).
    pub fn pending_words(&self) -> usize {
        self.words.len()
    }

    /// Bytes of mutable state held (bounded; independent of the stream length).
    pub fn state_bytes(&self) -> usize {
        let queued: usize = self.features.iter().map(|f| f.len()).sum::<usize>()
            + self
                .encoded
                .iter()
                .map(|(a, b)| a.len() + b.len())
                .sum::<usize>();
        self.front.size_bytes()
            + self.generator.size_bytes()
            + self
                .decoders
                .iter()
                .map(ConvStackState::size_bytes)
                .sum::<usize>()
            + self.global_encoder.size_bytes()
            + self.global_decoder.size_bytes()
            + (queued + self.seed_rows.len()) * std::mem::size_of::<f32>()
            + self.words.len() * std::mem::size_of::<(u32, f64, f64)>()
            + self.noise.values.len() * std::mem::size_of::<f32>()
    }

    /// Feeds 16 kHz mono PCM without computing anything (for [`advance_sessions`]).
    /// Non-finite samples are an error and nothing is consumed.
    pub fn feed_pcm(&mut self, pcm: &[f32]) -> Result<()> {
        if self.finished {
            return Err(ModelError::Input("audio after finish".into()));
        }
        if let Some(i) = pcm.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!(
                "sample {i} of the chunk is not finite"
            )));
        }
        let mut out = Vec::new();
        let n = self.front.push(&self.model.front_end, pcm, &mut out);
        let dims = self.model.front_end.config().dims();
        for f in out.chunks_exact(dims).take(n) {
            self.features.push_back(f.to_vec());
        }
        Ok(())
    }

    /// Adds PCM and returns the frames that became ready.
    pub fn push_pcm(&mut self, pcm: &[f32]) -> Result<Vec<Frame>> {
        self.feed_pcm(pcm)?;
        self.advance()
    }

    /// Adds word timings (seconds on the audio clock). Frames already emitted keep theirs; a
    /// word identical to one held (same id, start and end) is ignored, and so is one that ends
    /// before the next frame's instant. More than [`MAX_PENDING_WORDS`] held words is
    /// [`ModelError::TooManyWords`], and then none of `words` is taken.
    pub fn push_words(&mut self, words: &[Word]) -> Result<Vec<Frame>> {
        for w in words {
            if !(w.start.is_finite() && w.end.is_finite()) || w.start < 0.0 || w.end < w.start {
                return Err(ModelError::Input(format!(
                    "word `{}` has invalid times {}..{}",
                    w.word, w.start, w.end
                )));
            }
        }
        // UNK (3) only exists in vocabularies of more than the special tokens.
        let unk = if self.model.nets.cfg.generator.word_index_num > 3 {
            3
        } else {
            0
        };
        let now = self.next_frame as f64 / FPS as f64;
        let id = |w: &Word| {
            if w.word == " " {
                0
            } else {
                self.cfg.vocab.get(&w.word).copied().unwrap_or(unk)
            }
        };
        // The words that can still matter, by start (arrival order among equal starts),
        // without those already held or repeated in the message.
        let mut fresh: Vec<(u32, f64, f64)> = words
            .iter()
            .filter(|w| w.end >= now)
            .map(|w| (id(w), w.start, w.end))
            .collect();
        fresh.sort_by(|a, b| a.1.total_cmp(&b.1));
        let held = &self.words;
        let is_held = |w: &(u32, f64, f64)| {
            let at = held.partition_point(|h| h.1 < w.1);
            held.range(at..).take_while(|h| h.1 == w.1).any(|h| h == w)
        };
        let mut kept: Vec<(u32, f64, f64)> = Vec::with_capacity(fresh.len());
        for w in fresh {
            let repeated = kept
                .iter()
                .rev()
                .take_while(|k| k.1 == w.1)
                .any(|k| *k == w);
            if !repeated && !is_held(&w) {
                kept.push(w);
            }
        }
        if self.words.len() + kept.len() > MAX_PENDING_WORDS {
            return Err(ModelError::TooManyWords {
                limit: MAX_PENDING_WORDS,
            });
        }
        for w in kept {
            let at = self.words.partition_point(|h| h.1 <= w.1);
            self.words.insert(at, w);
        }
        if let Some(end) = words.iter().map(|w| w.end).reduce(f64::max) {
            self.words_until = Some(self.words_until.map_or(end, |u| u.max(end)));
        }
        self.advance()
    }

    /// Changes speaker and/or intensity from the next frame on.
    pub fn set_control(&mut self, speaker: Option<u32>, intensity: Option<f32>) -> Result<()> {
        if let Some(s) = speaker {
            if s as usize >= NUM_SPEAKERS {
                return Err(ModelError::Input(format!(
                    "speaker id {s} is out of range (0..{NUM_SPEAKERS})"
                )));
            }
            self.cfg.speaker = s;
        }
        if let Some(i) = intensity {
            if !i.is_finite() || !(0.0..=2.0).contains(&i) {
                return Err(ModelError::Input(format!(
                    "intensity {i} must be within 0..=2"
                )));
            }
            self.cfg.intensity = i;
        }
        Ok(())
    }

    /// End of an utterance: frames stop waiting for words.
    pub fn end_utterance(&mut self) -> Result<Vec<Frame>> {
        self.words_released = true;
        self.advance()
    }

    /// Returns smoothly to the rest pose: the next [`INTERRUPT_FRAMES`] frames blend to rest,
    /// frames of audio received before the interrupt stay at rest, and live motion blends back
    /// in over [`INTERRUPT_FRAMES`] frames from the first frame of newer audio.
    pub fn interrupt(&mut self) -> Result<Vec<Frame>> {
        let resume_at = crate::stream::frontend::frames_for_samples(self.front.received());
        self.motion.interrupt = Some(Interrupt {
            step: 0,
            resume_at,
            returning: false,
        });
        self.advance()
    }

    /// Ends the stream: every remaining frame (up to `ceil(samples * 30 / 16000)`) is
    /// computed and returned.
    pub fn finish(&mut self) -> Result<Vec<Frame>> {
        if !self.finished {
            let mut out = Vec::new();
            let n = self.front.finish(&self.model.front_end, &mut out);
            let dims = self.model.front_end.config().dims();
            for f in out.chunks_exact(dims).take(n) {
                self.features.push_back(f.to_vec());
            }
            self.finished = true;
            self.words_released = true;
            self.flush = self.model.nets.generator.audio_lookahead();
        }
        self.advance()
    }

    fn advance(&mut self) -> Result<Vec<Frame>> {
        let model = self.model;
        let mut out = advance_sessions(model, &mut [self])?;
        Ok(out.pop().unwrap_or_default())
    }

    /// Front-end frames received but not yet emitted as output frames (waiting for the audio
    /// encoders or the generator).
    pub fn pending_frames(&self) -> usize {
        self.features.len() + self.encoded.len()
    }

    /// Advances this session alone by up to `max_frames` output frames, running many frames
    /// through each network call (the way a whole known clip goes fastest): at most
    /// `max_frames` front-end frames through the audio encoders, then at most `max_frames`
    /// encoded frames through the generator and decoders. Call it again while
    /// [`Self::pending_frames`] is not zero. The frames equal those of [`advance_sessions`]
    /// up to the accumulation order of the products (docs/MODEL.md). A session that waits
    /// for words (`word_wait_ms > 0`) steps frame by frame instead, with no bound.
    pub fn advance_frames(&mut self, max_frames: usize) -> Result<Vec<Frame>> {
        if self.cfg.word_wait_ms > 0 && !self.words_released {
            return self.advance();
        }
        let model = self.model;
        let max = max_frames.max(1);
        let take = self.features.len().min(max);
        if take > 0 {
            let rows: Vec<f32> = self.features.drain(..take).flatten().collect();
            self.encode_audio(Some(&rows), take)?;
        }
        if self.features.is_empty() && self.flush > 0 {
            let n = std::mem::take(&mut self.flush);
            self.encode_audio(None, n)?;
        }
        let t = self.encoded.len().min(max);
        if t == 0 {
            return Ok(Vec::new());
        }
        core_step(model, &mut [self], &[0], t)
    }

    /// `frames` front-end frames of this session alone through the audio encoders (`None`:
    /// the zero frames of the end-of-stream flush); the encodings that became ready join
    /// [`Self::encoded`].
    fn encode_audio(&mut self, rows: Option<&[f32]>, frames: usize) -> Result<()> {
        let (face, body, ready) =
            self.model
                .nets
                .generator
                .step_audio(rows, frames, &mut [&mut self.generator])?;
        let face = face.to_vec2::<f32>()?;
        let body = body.to_vec2::<f32>()?;
        for (f, b) in face.into_iter().zip(body).take(ready.len()) {
            self.encoded.push_back((f, b));
        }
        Ok(())
    }

    /// True when the next encoded frame may run: its word timings are known or waited for.
    fn words_ready(&self) -> bool {
        if self.cfg.word_wait_ms == 0 || self.words_released {
            return true;
        }
        let t = self.next_frame as f64 / FPS as f64;
        if self.words_until.is_some_and(|u| u >= t) {
            return true;
        }
        let (la, extra) = self.model.latency();
        let needed = frame_centre(self.next_frame + la as u64)
            + extra as u64
            + self.cfg.word_wait_ms as u64 * SAMPLE_RATE / 1000;
        self.front.received() >= needed
    }

    /// The word id of `frame` (frames come in increasing order): the first held word, in
    /// start order, with `start <= t <= end` at `t = frame / 30`, PAD if none. Words that end
    /// before `t` are dropped first, so the scan only passes words that overlap `t`.
    fn word_at(&mut self, frame: u64) -> u32 {
        let t = frame as f64 / FPS as f64;
        while self.words.front().is_some_and(|w| w.2 < t) {
            self.words.pop_front();
        }
        self.words
            .iter()
            .take_while(|(_, s, _)| *s <= t)
            .find(|(_, _, e)| t <= *e)
            .map_or(0, |w| w.0)
    }
}
