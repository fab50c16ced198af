//! [`StreamModel`] (the causal generator, its VQ decoders and the global-motion VAE) and
//! [`StreamSession`], the per-client incremental engine (DESIGN §4).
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
use crate::motion::{Integrator, Seed, global_input_row, seed_motion, six};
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

/// Most words a session holds that can still affect a frame (ending at or after the next
/// frame's instant); a `push_words` beyond it is [`ModelError::TooManyWords`].
pub const MAX_PENDING_WORDS: usize = 10_000;

/// Frames an [`StreamSession::interrupt`] takes to reach the rest pose (and, afterwards, to
/// blend back into live motion): 10 frames = 333 ms.
pub const INTERRUPT_FRAMES: usize = 10;

/// The shared, immutable part of streaming: the [`Networks`] of a `stream` configuration
/// and the front-end plan.
#[derive(Debug)]
pub struct StreamModel {
    nets: Networks,
    front_end: FrontEnd,
    /// The upper, hands and lower codebooks as `[codes * width]` rows, read once for
    /// [`CodeChoice::Soft`] (which weights every row at every step).
    books: [Vec<f32>; 3],
}

impl StreamModel {
    /// Builds from one [`candle_nn::VarBuilder`] whose tensors are prefixed by the network
    /// names of [`NETWORKS`] (a `VarMap` for training, seeded weights for tests).
    pub fn from_var_builder(cfg: ModelConfig, vb: candle_nn::VarBuilder) -> Result<Self> {
        cfg.validate()?;
        if !cfg.is_stream() {
            return Err(ModelError::Config(
                "a stream model needs a generator with `stream` options".into(),
            ));
        }
        let front_end = FrontEnd::new(
            cfg.generator
                .stream
                .as_ref()
                .map(|s| s.front_end.clone())
                .unwrap_or_default(),
        )?;
        let nets = Networks::from_prefixed(cfg, &vb)?;
        let book = |vq: &VqVae| -> Result<Vec<f32>> {
            Ok(vq
                .quantizer()
                .codebook()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?)
        };
        Ok(Self {
            books: [book(&nets.upper)?, book(&nets.hands)?, book(&nets.lower)?],
            nets,
            front_end,
        })
    }

    /// Loads a checkpoint strictly (every tensor used, every tensor present).
    pub fn from_weights(cfg: ModelConfig, weights: &Weights, device: &Device) -> Result<Self> {
        weights.build(DType::F32, device, |vb| {
            Self::from_var_builder(cfg, vb).map_err(|e| candle_core::Error::Msg(e.to_string()))
        })
    }

    /// Loads a checkpoint file (safetensors or PyTorch) strictly, with its configuration
    /// from the JSON sidecar beside it ([`ModelConfig::sidecar_path`]).
    pub fn from_checkpoint(path: &std::path::Path, device: &Device) -> Result<Self> {
        // A missing weights file is reported as such, not as its missing sidecar.
        if let Err(e) = std::fs::metadata(path) {
            return Err(ModelError::file(path, e));
        }
        let cfg = ModelConfig::read_sidecar(path)?;
        Self::from_weights(cfg, &Weights::from_file(path, device)?, device)
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.nets.cfg
    }

    /// The generator.
    pub fn generator(&self) -> &Generator {
        &self.nets.generator
    }

    /// The front-end.
    pub fn front_end(&self) -> &FrontEnd {
        &self.front_end
    }

    /// Declared algorithmic latency: `(frames of audio look-ahead, extra samples)`. Frame `i`
    /// can be emitted once samples up to `frame_centre(i + frames) + samples` have arrived.
    pub fn latency(&self) -> (usize, usize) {
        (
            self.nets.generator.audio_lookahead(),
            self.front_end.config().lookahead_samples(),
        )
    }

    /// Output smoothing ([`crate::generator::StreamOptions::smoothing`]).
    pub fn smoothing(&self) -> f32 {
        self.nets
            .cfg
            .generator
            .stream
            .as_ref()
            .map_or(0.0, |s| s.smoothing.clamp(0.0, 0.99))
    }

    /// How body-part codes are chosen ([`CodeChoice`]).
    pub fn body_codes(&self) -> CodeChoice {
        self.nets
            .cfg
            .generator
            .stream
            .as_ref()
            .map_or_else(CodeChoice::default, |s| s.body_codes)
    }

    /// The declared latency in milliseconds.
    pub fn latency_ms(&self) -> f64 {
        let (f, s) = self.latency();
        f as f64 * 1000.0 / FPS as f64 + s as f64 * 1000.0 / SAMPLE_RATE as f64
    }
}

/// A word with its timing on the audio clock (seconds from the stream start).
#[derive(Clone, Debug, PartialEq)]
pub struct Word {
    pub word: String,
    pub start: f64,
    pub end: f64,
}

impl Word {
    /// The spoken words of a TextGrid's first tier (BEAT2: `words`) that overlap
    /// `[start, end)` seconds, lower-cased, with times relative to `start` and clipped to
    /// the span (silence intervals left out).
    pub fn from_textgrid(
        grid: &crate::data::textgrid::TextGrid,
        start: f64,
        end: f64,
    ) -> Vec<Word> {
        let Some(tier) = grid.tiers.first() else {
            return Vec::new();
        };
        tier.intervals
            .iter()
            .filter(|i| !i.text.trim().is_empty() && i.xmax > start && i.xmin < end)
            .map(|i| Word {
                word: i.text.trim().to_lowercase(),
                start: (i.xmin - start).max(0.0),
                end: (i.xmax - start).min(end - start),
            })
            .collect()
    }
}

/// Per-session settings.
#[derive(Clone, Debug, PartialEq)]
pub struct SessionConfig {
    /// Speaker id (`< 25`).
    pub speaker: u32,
    /// Motion intensity: scales every joint rotation except the pelvis, and the expressions.
    pub intensity: f32,
    /// How long a frame waits for word timings, in milliseconds of audio received past the
    /// frame's own look-ahead; 0 = never wait. A frame proceeds as soon as words up to its
    /// instant are known, or after this wait, or at `end_utterance` / `finish`.
    pub word_wait_ms: u32,
    /// Word -> id of the model's vocabulary (PAD = 0, UNK = 3); empty for audio-only models.
    pub vocab: std::collections::HashMap<String, u32>,
    /// Motion of the first frames (rest pose by default).
    pub seed: Option<Seed>,
    /// Seed of the code sampler's noise ([`CodeChoice::Soft`] with noise); the same seed and
    /// input give the same motion.
    pub noise_seed: u64,
}

impl Default for SessionConfig {
    fn default() -> Self {
        Self {
            speaker: 0,
            intensity: 1.0,
            word_wait_ms: 0,
            vocab: Default::default(),
            seed: None,
            noise_seed: 0,
        }
    }
}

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
        let seed = cfg.seed.clone().unwrap_or_else(|| Seed::rest(pre));
        seed.check(pre)?;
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

/// Advances every session as far as its input allows, batching their steps: each round runs
/// one audio-encoder step for every session with pending features, then one generator step
/// for every session with an encoded frame ready. Returns the new frames of each session.
pub fn advance_sessions(
    model: &StreamModel,
    sessions: &mut [&mut StreamSession],
) -> Result<Vec<Vec<Frame>>> {
    if sessions.iter().any(|s| !std::ptr::eq(s.model, model)) {
        return Err(ModelError::Input(
            "all sessions must belong to the model".into(),
        ));
    }
    let mut frames: Vec<Vec<Frame>> = vec![Vec::new(); sessions.len()];
    loop {
        let mut progressed = false;
        // Audio encoders: sessions with features, then sessions flushing the look-ahead.
        for flush in [false, true] {
            let idx: Vec<usize> = (0..sessions.len())
                .filter(|&i| {
                    if flush {
                        sessions[i].features.is_empty() && sessions[i].flush > 0
                    } else {
                        !sessions[i].features.is_empty()
                    }
                })
                .collect();
            if idx.is_empty() {
                continue;
            }
            progressed = true;
            let mut rows = Vec::new();
            if !flush {
                for &i in &idx {
                    if let Some(f) = sessions[i].features.pop_front() {
                        rows.extend(f);
                    }
                }
            } else {
                for &i in &idx {
                    sessions[i].flush -= 1;
                }
            }
            let mut states = select(sessions, &idx, |s| &mut s.generator);
            let (face, body, ready) = model
                .nets
                .generator
                .step_audio(if flush { None } else { Some(&rows) }, &mut states)?;
            let face = face.to_vec2::<f32>()?;
            let body = body.to_vec2::<f32>()?;
            for (k, &r) in ready.iter().enumerate() {
                sessions[idx[r]]
                    .encoded
                    .push_back((face[k].clone(), body[k].clone()));
            }
        }
        // Generator + decoders for every session with a frame ready.
        let idx: Vec<usize> = (0..sessions.len())
            .filter(|&i| !sessions[i].encoded.is_empty() && sessions[i].words_ready())
            .collect();
        if !idx.is_empty() {
            progressed = true;
            let new = core_step(model, sessions, &idx)?;
            for (k, f) in new.into_iter().enumerate() {
                frames[idx[k]].push(f);
            }
        }
        if !progressed {
            return Ok(frames);
        }
    }
}

/// One generator + decoder step for the sessions `idx`.
fn core_step(
    model: &StreamModel,
    sessions: &mut [&mut StreamSession],
    idx: &[usize],
) -> Result<Vec<Frame>> {
    let pre = model.nets.cfg.generator.pre_frames as u64;
    let encoded: Vec<(Vec<f32>, Vec<f32>)> = idx
        .iter()
        .map(|&i| sessions[i].encoded.pop_front().unwrap_or_default())
        .collect();
    let words: Vec<u32> = idx
        .iter()
        .map(|&i| {
            let s = &mut *sessions[i];
            s.word_at(s.next_frame)
        })
        .collect();
    // Copies of what the step reads from the sessions, so their states can be borrowed.
    let seeds: Vec<Option<Vec<f32>>> = idx
        .iter()
        .map(|&i| {
            let (s, f) = (&sessions[i], sessions[i].next_frame);
            (f < pre).then(|| {
                s.seed_rows[f as usize * MOTION_DIMS..(f as usize + 1) * MOTION_DIMS].to_vec()
            })
        })
        .collect();
    let speakers: Vec<u32> = idx.iter().map(|&i| sessions[i].cfg.speaker).collect();
    let inputs: Vec<StepInput> = (0..idx.len())
        .map(|k| StepInput {
            audio_face: &encoded[k].0,
            audio_body: &encoded[k].1,
            word: words[k],
            speaker: speakers[k],
            motion: seeds[k].as_deref(),
        })
        .collect();
    let mut states = select(sessions, idx, |s| &mut s.generator);
    let out = model.nets.generator.step(&inputs, &mut states)?;
    let n = idx.len();

    // Codes -> latents (StreamOptions: face and body code choice, the sampler's noise).
    let noise: Vec<Vec<f32>> = idx
        .iter()
        .map(|&i| {
            let s = &mut *sessions[i];
            s.noise.at(model, s.cfg.noise_seed, s.next_frame)
        })
        .collect();
    let [face_z, up_z, hd_z, lo_z] = model.part_latents(&out, &noise)?;
    let decode = |vq: &VqVae,
                  z: &[f32],
                  part: usize,
                  sessions: &mut [&mut StreamSession]|
     -> Result<Vec<f32>> {
        let mut st = select(sessions, idx, |s| &mut s.decoders[part]);
        Ok(vq.decoder().step_multi(z, &mut st)?)
    };
    let face = decode(&model.nets.face, &face_z, 0, sessions)?;
    let up = decode(&model.nets.upper, &up_z, 1, sessions)?;
    let hd = decode(&model.nets.hands, &hd_z, 2, sessions)?;
    let lo = decode(&model.nets.lower, &lo_z, 3, sessions)?;

    // Global motion: re-orthonormalised leg 6D, zero translation, decoded contacts.
    let mut g_in = Vec::with_capacity(n * 61);
    for k in 0..n {
        global_input_row(&lo[k * 61..(k + 1) * 61], &mut g_in);
    }
    let mut ge = select(sessions, idx, |s| &mut s.global_encoder);
    let g_lat = model.nets.global.encoder().step_multi(&g_in, &mut ge)?;
    let mut gd = select(sessions, idx, |s| &mut s.global_decoder);
    let g_out = model.nets.global.decoder().step_multi(&g_lat, &mut gd)?;

    let mut frames = Vec::with_capacity(n);
    for (k, &i) in idx.iter().enumerate() {
        let s = &mut *sessions[i];
        let index = s.next_frame;
        s.next_frame += 1;
        let parts = Decoded {
            upper: &up[k * 78..(k + 1) * 78],
            hands: &hd[k * 180..(k + 1) * 180],
            lower: &lo[k * 61..(k + 1) * 61],
            face: &face[k * 106..(k + 1) * 106],
            global: &g_out[k * 61..(k + 1) * 61],
        };
        let intensity = s.cfg.intensity;
        frames.push(s.motion.frame(index, &parts, intensity));
    }
    Ok(frames)
}

/// One frame's decoded part vectors.
struct Decoded<'a> {
    upper: &'a [f32],
    hands: &'a [f32],
    lower: &'a [f32],
    face: &'a [f32],
    global: &'a [f32],
}

/// Turns decoded parts into output frames: axis-angle assembly, translation integration,
/// intensity and interrupt blending. Shared by the session and the offline reference.
#[derive(Clone, Debug)]
struct MotionState {
    integrator: Integrator,
    interrupt: Option<Interrupt>,
    /// [`crate::generator::StreamOptions::smoothing`] and its state: the low-passed upper,
    /// hands, leg 6D and face vectors (empty before the first frame).
    smoothing: f32,
    smoothed: Vec<f32>,
}

impl StreamModel {
    /// Latents `[rows * width]` of the face, upper body, hands and lower body from the
    /// generator's outputs (`[.., codes]` / `[.., width]` tensors with `rows` rows in all),
    /// chosen as the [`crate::generator::StreamOptions`] say. `noise` gives each row's
    /// sampler noise ([`SamplerNoise::at`]: `[3 * codes]`, or empty without noise); it is a
    /// function of the row's noise seed and frame index alone, so a row's latent does not
    /// depend on the batch or the chunking.
    fn part_latents(
        &self,
        out: &crate::generator::GeneratorOutput,
        noise: &[Vec<f32>],
    ) -> Result<[Vec<f32>; 4]> {
        let opts = self.stream_options();
        let flat = |t: &Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_vec1::<f32>()?) };
        let nearest = |vq: &VqVae, rec: &Tensor| -> Result<Vec<f32>> {
            flat(
                &vq.quantizer()
                    .get_codebook_entry(&vq.quantizer().map2index(rec)?)?,
            )
        };
        let face = match opts.face_codes {
            FaceChoice::Nearest => nearest(&self.nets.face, &out.rec_face)?,
            FaceChoice::Continuous => flat(&out.rec_face)?,
        };
        let body = |part: usize, vq: &VqVae, cls: &Tensor, rec: &Tensor| -> Result<Vec<f32>> {
            match opts.body_codes {
                CodeChoice::Classifier => {
                    flat(&vq.quantizer().get_codebook_entry(&cls.argmax(D::Minus1)?)?)
                }
                CodeChoice::Latent => nearest(vq, rec),
                CodeChoice::Continuous => flat(rec),
                CodeChoice::Soft => Ok(soft_latents(
                    &self.books[part],
                    &flat(cls)?,
                    noise,
                    part,
                    opts.temperature,
                )),
            }
        };
        Ok([
            face,
            body(0, &self.nets.upper, &out.cls_upper, &out.rec_upper)?,
            body(1, &self.nets.hands, &out.cls_hands, &out.rec_hands)?,
            body(2, &self.nets.lower, &out.cls_lower, &out.rec_lower)?,
        ])
    }

    /// The stream options (the default configuration's for a model without them).
    fn stream_options(&self) -> std::borrow::Cow<'_, crate::generator::StreamOptions> {
        match &self.nets.cfg.generator.stream {
            Some(o) => std::borrow::Cow::Borrowed(o),
            None => std::borrow::Cow::Owned(
                GeneratorConfig::stream_default()
                    .stream
                    .unwrap_or_else(|| unreachable!("the default is a stream config")),
            ),
        }
    }
}

/// [`CodeChoice::Soft`]: per row, `softmax((logits + noise) / temperature)` times `book`
/// (`[codes * width]`, the codebook of body part `part`: 0 upper, 1 hands, 2 lower).
/// `logits` is `[rows, codes]` row-major; `noise[row]` is `[3 * codes]` (empty: none).
fn soft_latents(
    book: &[f32],
    logits: &[f32],
    noise: &[Vec<f32>],
    part: usize,
    temperature: f32,
) -> Vec<f32> {
    let k = logits.len() / noise.len().max(1);
    let w = book.len() / k.max(1);
    let temp = temperature.max(1e-3);
    let mut out = vec![0f32; noise.len() * w];
    let mut p = vec![0f32; k];
    for (r, n) in noise.iter().enumerate() {
        let l = &logits[r * k..(r + 1) * k];
        let n = n.get(part * k..(part + 1) * k);
        for (c, pc) in p.iter_mut().enumerate() {
            *pc = (l[c] + n.map_or(0.0, |n| n[c])) / temp;
        }
        let m = p.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for pc in p.iter_mut() {
            *pc = (*pc - m).exp();
            sum += *pc;
        }
        let z = &mut out[r * w..(r + 1) * w];
        for (pc, row) in p.iter().zip(book.chunks_exact(w)) {
            let a = pc / sum;
            if a > 1e-6 {
                for (zi, e) in z.iter_mut().zip(row) {
                    *zi += a * e;
                }
            }
        }
    }
    out
}

/// The sampler noise of one session ([`CodeChoice::Soft`]): for every body part and code, a
/// smooth random function of the frame index with unit variance at its knots — independent
/// normal values every `noise_frames` frames (each a function of `(seed, part, code, knot)`
/// only), joined by smoothstep interpolation — times `noise`. The knot values in use are kept
/// so that each is drawn once; the result depends on nothing but the seed and the frame.
#[derive(Clone, Debug, Default)]
struct SamplerNoise {
    /// The knot `j` whose values (and `j + 1`'s) `values` holds.
    knot: Option<u64>,
    /// `[2][3 * codes]`: knot `j`, then knot `j + 1`.
    values: Vec<f32>,
}

impl SamplerNoise {
    /// The noise of frame `frame` (`[3 * codes]`, empty when the model has no sampler noise).
    fn at(&mut self, model: &StreamModel, seed: u64, frame: u64) -> Vec<f32> {
        let opts = model.stream_options();
        if opts.body_codes != CodeChoice::Soft || opts.noise <= 0.0 {
            return Vec::new();
        }
        let codes = model.nets.cfg.generator.vae_codebook_size;
        let period = u64::from(opts.noise_frames.max(1));
        let (knot, off) = (frame / period, frame % period);
        let draw = |j: u64, out: &mut [f32]| {
            for (i, v) in out.iter_mut().enumerate() {
                let (part, code) = ((i / codes) as u64, (i % codes) as u64);
                *v = crate::rng::Rng::derive(seed, &[part + 1, code, j]).normal() as f32;
            }
        };
        let n = 3 * codes;
        if self.knot != Some(knot) {
            let mut values = vec![0f32; 2 * n];
            if self.knot == Some(knot.wrapping_sub(1)) && self.values.len() == 2 * n {
                values[..n].copy_from_slice(&self.values[n..]);
            } else {
                draw(knot, &mut values[..n]);
            }
            draw(knot + 1, &mut values[n..]);
            self.values = values;
            self.knot = Some(knot);
        }
        let s = off as f32 / period as f32;
        let s = s * s * (3.0 - 2.0 * s);
        let (a, b) = self.values.split_at(n);
        a.iter()
            .zip(b)
            .map(|(a, b)| opts.noise * (a + (b - a) * s))
            .collect()
    }
}

impl MotionState {
    fn new(init: [f32; 3], smoothing: f32) -> Self {
        Self {
            integrator: Integrator::new(init),
            interrupt: None,
            smoothing,
            smoothed: Vec::new(),
        }
    }

    /// Low-passes `p`'s rotation and face vectors into `self.smoothed` (upper, hands, leg 6D,
    /// face; a plain copy when smoothing is off or on the first frame).
    fn smooth(&mut self, p: &Decoded) {
        let x = p
            .upper
            .iter()
            .chain(p.hands)
            .chain(&p.lower[..54])
            .chain(p.face);
        let a = self.smoothing;
        if a > 0.0 && !self.smoothed.is_empty() {
            for (s, v) in self.smoothed.iter_mut().zip(x) {
                *s = a * *s + (1.0 - a) * v;
            }
        } else {
            self.smoothed.clear();
            self.smoothed.extend(x);
        }
    }

    fn frame(&mut self, index: u64, raw: &Decoded, intensity: f32) -> Frame {
        self.smooth(raw);
        let (upper, rest) = self.smoothed.split_at(78);
        let (hands, rest) = rest.split_at(180);
        let (legs, face) = rest.split_at(54);
        let mut poses = [0f32; POSE_AA_DIMS];
        for (joints, six6) in [
            (&UPPER_JOINTS[..], upper),
            (&HAND_JOINTS[..], hands),
            (&LOWER_JOINTS[..], legs),
        ] {
            let aa: Vec<f32> = six6
                .chunks_exact(6)
                .flat_map(|d| rot::rot6d_to_axis_angle_stable(six(d)))
                .collect();
            scatter_joints(&mut poses, joints, 3, &aa);
        }
        poses[3 * JAW..3 * JAW + 3]
            .copy_from_slice(&rot::rot6d_to_axis_angle_stable(six(&face[0..6])));
        let mut expressions = face[6..6 + NUM_EXPRESSIONS].to_vec();
        // Contacts are probabilities: the regressed values are clamped to 0..=1.
        let contacts = [raw.lower[57], raw.lower[58], raw.lower[59], raw.lower[60]]
            .map(|c| if c.is_nan() { c } else { c.clamp(0.0, 1.0) });
        // Translation: forward Euler with the previous frame's velocity (x, z), height as is.
        let trans = self.integrator.next(raw.global);
        // Intensity and interrupt blending scale rotations (towards identity along the
        // geodesic: axis-angle scaled) and expressions.
        let scale = intensity * (1.0 - self.interrupt_weight(index));
        if scale != 1.0 {
            for v in poses[3..].iter_mut() {
                *v *= scale;
            }
            for v in expressions.iter_mut() {
                *v *= scale;
            }
        }
        Frame {
            index,
            time_code: frame_centre(index),
            poses,
            expressions,
            trans,
            contacts,
        }
    }

    /// Rest weight of frame `index` (0 = live motion, 1 = rest), advancing the interrupt.
    fn interrupt_weight(&mut self, index: u64) -> f32 {
        let Some(int) = &mut self.interrupt else {
            return 0.0;
        };
        let ramp = INTERRUPT_FRAMES as f32;
        if !int.returning {
            int.step += 1;
            let w = (int.step as f32 / ramp).min(1.0);
            if int.step >= INTERRUPT_FRAMES && index + 1 >= int.resume_at {
                int.returning = true;
                int.step = 0;
            }
            w
        } else {
            int.step += 1;
            let w = 1.0 - (int.step as f32 / ramp).min(1.0);
            if int.step >= INTERRUPT_FRAMES {
                self.interrupt = None;
            }
            w
        }
    }
}

impl StreamModel {
    /// A fresh session with `cfg` over a whole clip of 16 kHz `pcm`, `words` sent first, fed
    /// in 0.1 s chunks and finished: every frame, as a live client streaming the clip gets
    /// them (with its words, unlike [`Self::offline`]).
    pub fn stream_clip(
        &self,
        cfg: SessionConfig,
        pcm: &[f32],
        words: &[Word],
    ) -> Result<Vec<Frame>> {
        let mut session = StreamSession::new(self, cfg)?;
        let mut frames = session.push_words(words)?;
        for chunk in pcm.chunks(SAMPLE_RATE as usize / 10) {
            frames.extend(session.push_pcm(chunk)?);
        }
        frames.extend(session.finish()?);
        Ok(frames)
    }

    /// The same causal model run on a whole clip at once (no state carried, every network
    /// over the full sequence): the reference a session of any chunking must equal.
    /// `pcm` is 16 kHz mono; words are PAD (no timings).
    pub fn offline(&self, pcm: &[f32], cfg: &SessionConfig) -> Result<Vec<Frame>> {
        let dev = &self.nets.device;
        let session = StreamSession::new(self, cfg.clone())?;
        let feats = self.front_end.clip_features(pcm);
        let dims = self.front_end.config().dims();
        let t = feats.len() / dims;
        if t == 0 {
            return Ok(vec![]);
        }
        let pre = self.nets.cfg.generator.pre_frames.min(t);
        let mut motion = vec![0f32; t * MOTION_DIMS];
        motion[..pre * MOTION_DIMS].copy_from_slice(&session.seed_rows[..pre * MOTION_DIMS]);
        let mut mask = vec![1f32; t * MOTION_DIMS];
        mask[..pre * MOTION_DIMS].fill(0.0);
        let audio = Tensor::from_vec(feats, (1, t, dims), dev)?;
        let words = Tensor::zeros((1, t), DType::U32, dev)?;
        let speakers = Tensor::full(cfg.speaker, (1, t), dev)?;
        let motion = Tensor::from_vec(motion, (1, t, MOTION_DIMS), dev)?;
        let mask = Tensor::from_vec(mask, (1, t, MOTION_DIMS), dev)?;
        let out = self
            .nets
            .generator
            .forward(&crate::generator::GeneratorInput {
                audio: &audio,
                words: &words,
                speakers: &speakers,
                motion: &motion,
                mask: &mask,
            })?;
        let mut cache = SamplerNoise::default();
        let noise: Vec<Vec<f32>> = (0..t as u64)
            .map(|k| cache.at(self, cfg.noise_seed, k))
            .collect();
        let [face_z, up_z, hd_z, lo_z] = self.part_latents(&out, &noise)?;
        let dec = |vq: &VqVae, z: Vec<f32>| -> Result<Vec<f32>> {
            let w = vq.quantizer().codebook().dim(1)?;
            Ok(vq
                .decode_latent(&Tensor::from_vec(z, (1, t, w), dev)?)?
                .flatten_all()?
                .to_vec1::<f32>()?)
        };
        let face = dec(&self.nets.face, face_z)?;
        let up = dec(&self.nets.upper, up_z)?;
        let hd = dec(&self.nets.hands, hd_z)?;
        let lo = dec(&self.nets.lower, lo_z)?;
        let mut g_in = Vec::with_capacity(t * 61);
        for k in 0..t {
            global_input_row(&lo[k * 61..(k + 1) * 61], &mut g_in);
        }
        let g = self
            .nets
            .global
            .forward(&Tensor::from_vec(g_in, (1, t, 61), dev)?)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let mut state = session.motion.clone();
        Ok((0..t)
            .map(|k| {
                let parts = Decoded {
                    upper: &up[k * 78..(k + 1) * 78],
                    hands: &hd[k * 180..(k + 1) * 180],
                    lower: &lo[k * 61..(k + 1) * 61],
                    face: &face[k * 106..(k + 1) * 106],
                    global: &g[k * 61..(k + 1) * 61],
                };
                state.frame(k as u64, &parts, cfg.intensity)
            })
            .collect())
    }
}

/// Mutable references to one part of the state of the sessions `idx` (ascending), in order.
fn select<'a, 'm: 'a, T: 'a>(
    sessions: &'a mut [&mut StreamSession<'m>],
    idx: &[usize],
    part: impl Fn(&'a mut StreamSession<'m>) -> &'a mut T,
) -> Vec<&'a mut T> {
    sessions
        .iter_mut()
        .enumerate()
        .filter(|(i, _)| idx.contains(i))
        .map(|(_, s)| part(s))
        .collect()
}
