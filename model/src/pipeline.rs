//! Official windowed inference (REFERENCE §6, `mambatalk_trainer.py: _g_test`): audio
//! features, per-frame words, a speaker and seed frames in; SMPL-X axis-angle poses, FLAME
//! expressions, global translation and foot contacts out.
//!
//! The generator runs on 64-frame windows with a hop of 60: window `i` covers frames
//! `[60i, 60i+64)` and audio samples `[31980 i, 31980 i + 34112)` (533 samples per frame, as
//! the reference); its first 4 frames are seeds (the caller's for window 0, the previous
//! window's decoded frames 60..63 after that). Upper, hands and lower codes are classifier
//! argmaxes; the face uses the nearest code of the regressed latent. All kept codes are
//! decoded once over the whole sequence, and translation comes from the global-motion VAE,
//! integrated from the seed's first frame.
//!
//! What the caller supplies (see [`OfficialInput`]): 16 kHz audio features `[samples, 3]`
//! (amplitude envelope, wav2vec2-CTC id, whole-file-normalised waveform:
//! [`crate::audio::official_features`]; this crate does not run wav2vec2, so the CTC channel is
//! an input — zeros when unknown), one word id per frame (PAD = 0 for none), the speaker id,
//! and 4 seed frames of motion (the rest pose when nothing better is known).

use std::path::Path;

use candle_core::{D, DType, Device, Tensor};

use crate::config::ModelConfig;
use crate::error::{ModelError, Result};
use crate::generator::{Generator, NUM_SPEAKERS};
pub use crate::motion::{FPS, Motion, SAMPLE_RATE, Seed};
use crate::motion::{
    Frame, Integrator, assemble_pose, global_input_row, pose_to_6d, seed_motion, six,
};
use crate::networks::Networks;
use crate::rotation as rot;
use crate::skeleton::{JAW, MOTION_DIMS, NUM_CONTACTS, NUM_EXPRESSIONS, POSE_AA_DIMS};
use crate::weights::Weights;

/// Audio samples per frame in the official windowing (integer `16000 / 30`).
pub const OFFICIAL_SAMPLES_PER_FRAME: usize = SAMPLE_RATE / FPS;

/// The checkpoint files of the official pipeline.
#[derive(Clone, Debug)]
pub struct OfficialFiles<'a> {
    pub generator: &'a Path,
    pub face: &'a Path,
    pub upper: &'a Path,
    pub hands: &'a Path,
    pub lower: &'a Path,
    pub global: &'a Path,
}

/// Inputs of [`OfficialModel::infer`].
#[derive(Clone, Debug)]
pub struct OfficialInput<'a> {
    /// `[samples, 3]` row-major 16 kHz features (see the module docs).
    pub audio: &'a [f32],
    /// Number of motion frames `N` the audio covers (30 per second).
    pub frames: usize,
    /// One word id per frame (`>= frames` entries); `None` = PAD everywhere (audio only).
    pub words: Option<&'a [u32]>,
    /// Speaker id, `< 25` (BEAT2 mapping: speaker 2 "scott" -> 1).
    pub speaker: u32,
    /// Seed frames for window 0.
    pub seed: &'a Seed,
}

/// Frames the official inference outputs for `n` input frames: `60 floor((n8 - 4) / 60) + 4`
/// with `n8 = n - n % 8` (0 when that is below one window).
pub fn official_output_frames(n: usize, pose_length: usize, pre_frames: usize) -> usize {
    let n8 = n - n % 8;
    let hop = pose_length - pre_frames;
    if n8 < pose_length {
        0
    } else {
        hop * ((n8 - pre_frames) / hop) + pre_frames
    }
}

/// The official model: the [`Networks`] of an official (non-causal) configuration.
#[derive(Debug)]
pub struct OfficialModel {
    nets: Networks,
}

impl OfficialModel {
    /// Loads the six checkpoints (safetensors or official `.bin`), strictly.
    pub fn load(cfg: ModelConfig, files: &OfficialFiles, device: &Device) -> Result<Self> {
        let read = |p: &Path| Weights::from_file(p, device);
        Self::from_weights(
            cfg,
            [
                &read(files.generator)?,
                &read(files.face)?,
                &read(files.upper)?,
                &read(files.hands)?,
                &read(files.lower)?,
                &read(files.global)?,
            ],
            device,
        )
    }

    /// Builds from weights in the order generator, face, upper, hands, lower, global.
    pub fn from_weights(cfg: ModelConfig, w: [&Weights; 6], device: &Device) -> Result<Self> {
        Self::check(&cfg)?;
        Ok(Self {
            nets: Networks::from_weights(cfg, w, device)?,
        })
    }

    /// Builds from one [`candle_nn::VarBuilder`] per network (e.g. seeded random weights).
    pub fn from_var_builders(cfg: ModelConfig, vbs: [candle_nn::VarBuilder; 6]) -> Result<Self> {
        Self::check(&cfg)?;
        Ok(Self {
            nets: Networks::new(cfg, vbs)?,
        })
    }

    fn check(cfg: &ModelConfig) -> Result<()> {
        cfg.validate()?;
        if cfg.is_stream() {
            return Err(ModelError::Config("the official pipeline runs the official (non-causal) generator; use StreamModel for `stream` configs".into()));
        }
        Ok(())
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.nets.cfg
    }

    /// The generator.
    pub fn generator(&self) -> &Generator {
        &self.nets.generator
    }

    /// Runs the official windowed inference.
    pub fn infer(&self, input: &OfficialInput) -> Result<Motion> {
        let g = &self.nets.cfg.generator;
        let (len, pre) = (g.pose_length, g.pre_frames);
        let hop = len - pre;
        let dev = &self.nets.device;
        let samples = input.audio.len() / 3;
        if !input.audio.len().is_multiple_of(3) {
            return Err(ModelError::Input(format!(
                "audio features have {} values, not a multiple of 3 channels",
                input.audio.len()
            )));
        }
        if let Some(bad) = input.audio.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!(
                "audio feature {bad} is not finite"
            )));
        }
        if input.speaker as usize >= NUM_SPEAKERS {
            return Err(ModelError::Input(format!(
                "speaker id {} is out of range (0..{NUM_SPEAKERS})",
                input.speaker
            )));
        }
        input.seed.check(pre)?;
        let n = input.frames - input.frames % 8;
        let total = official_output_frames(input.frames, len, pre);
        if total == 0 {
            return Err(ModelError::Input(format!(
                "{} frames is shorter than one window of {len} frames",
                input.frames
            )));
        }
        let words: Vec<u32> = match input.words {
            Some(w) if w.len() < n => {
                return Err(ModelError::Input(format!(
                    "{} word ids for {n} frames",
                    w.len()
                )));
            }
            Some(w) => {
                if let Some(bad) = w[..n].iter().find(|&&id| id as usize >= g.word_index_num) {
                    return Err(ModelError::Input(format!(
                        "word id {bad} is outside the vocabulary of {}",
                        g.word_index_num
                    )));
                }
                w[..n].to_vec()
            }
            None => vec![0; n],
        };
        let rounds = (total - pre) / hop;
        let audio = Tensor::from_slice(input.audio, (1, samples, 3), dev)?;
        let init_trans = input.seed.origin();

        let mut mask = vec![1f32; len * MOTION_DIMS];
        mask[..pre * MOTION_DIMS].fill(0.0);
        let mask = Tensor::from_vec(mask, (1, len, MOTION_DIMS), dev)?;
        let speakers = Tensor::full(input.speaker, (1, len), dev)?;

        // Seed rows [pre, 337]: 6D pose, translation, contacts.
        let mut seed_rows = seed_motion(input.seed, pre);
        let (mut face_z, mut up_idx, mut hand_idx, mut low_idx) = (vec![], vec![], vec![], vec![]);
        // Speech of window i+1 is encoded while window i runs (it does not depend on seeds).
        let encode = |i: usize| -> Result<crate::generator::Speech> {
            let f0 = i * hop;
            let a0 = (f0 * OFFICIAL_SAMPLES_PER_FRAME).min(samples);
            let a1 = (a0 + len * OFFICIAL_SAMPLES_PER_FRAME).min(samples);
            if a1 <= a0 {
                return Err(ModelError::Input(format!(
                    "audio ends before window {i} (frame {f0})"
                )));
            }
            let w = Tensor::from_slice(&words[f0..f0 + len], (1, len), dev)?;
            Ok(self
                .nets
                .generator
                .encode_speech(&audio.narrow(1, a0, a1 - a0)?, &w)?)
        };
        let mut next = Some(encode(0)?);
        for i in 0..rounds {
            let speech = next
                .take()
                .ok_or_else(|| ModelError::Input("internal: missing window encoding".into()))?;
            let mut motion = vec![0f32; len * MOTION_DIMS];
            motion[..pre * MOTION_DIMS].copy_from_slice(&seed_rows);
            let motion = Tensor::from_vec(motion, (1, len, MOTION_DIMS), dev)?;
            let (out, upcoming) = rayon::join(
                || {
                    self.nets
                        .generator
                        .forward_speech(&speech, &speakers, &motion, &mask)
                },
                || {
                    if i + 1 < rounds {
                        encode(i + 1).map(Some)
                    } else {
                        Ok(None)
                    }
                },
            );
            let out = out?;
            next = upcoming?;
            let up = out.cls_upper.argmax(D::Minus1)?;
            let hd = out.cls_hands.argmax(D::Minus1)?;
            let lo = out.cls_lower.argmax(D::Minus1)?;
            let fz = self.nets.face.quantizer().forward(&out.rec_face)?.z_q;
            let keep = if i == 0 { 0 } else { pre };
            face_z.push(fz.narrow(1, keep, len - keep)?);
            up_idx.push(up.narrow(1, keep, len - keep)?);
            hand_idx.push(hd.narrow(1, keep, len - keep)?);
            low_idx.push(lo.narrow(1, keep, len - keep)?);
            if i + 1 < rounds {
                seed_rows = self.next_seed(&up, &hd, &lo, init_trans, pre)?;
            }
        }
        let codes = Codes {
            start: 0,
            up: Tensor::cat(&up_idx, 1)?.flatten_all()?.to_vec1::<u32>()?,
            hd: Tensor::cat(&hand_idx, 1)?.flatten_all()?.to_vec1::<u32>()?,
            lo: Tensor::cat(&low_idx, 1)?.flatten_all()?.to_vec1::<u32>()?,
            face: Tensor::cat(&face_z, 1)?.flatten_all()?.to_vec1::<f32>()?,
        };
        let mut integrator = Integrator::new(init_trans);
        self.decode_frames(&codes, 0, total, 0, total, &mut integrator)
    }

    /// Decodes the codes of frames `[s, e)` (absolute indices, inside `codes`) as one
    /// sequence and returns the motion of frames `[from, to)`; `integrator` must stand at
    /// frame `from`. Frames at least [`DECODE_CONTEXT`] from both ends of `[s, e)` (or at the
    /// sequence's real ends) equal a decode of the whole sequence.
    fn decode_frames(
        &self,
        codes: &Codes,
        s: usize,
        e: usize,
        from: usize,
        to: usize,
        integrator: &mut Integrator,
    ) -> Result<Motion> {
        let dev = &self.nets.device;
        let k = self.nets.cfg.generator.vae_codebook_size;
        let span = e - s;
        let (i0, i1) = (s - codes.start, e - codes.start);
        let idx = |v: &[u32]| Tensor::from_slice(&v[i0..i1], (1, span), dev);
        let up = self
            .nets
            .upper
            .decode(&idx(&codes.up)?)?
            .squeeze(0)?
            .to_vec2::<f32>()?;
        let hd = self
            .nets
            .hands
            .decode(&idx(&codes.hd)?)?
            .squeeze(0)?
            .to_vec2::<f32>()?;
        let lo = self
            .nets
            .lower
            .decode(&idx(&codes.lo)?)?
            .squeeze(0)?
            .to_vec2::<f32>()?;
        let face = self
            .nets
            .face
            .decode_latent(&Tensor::from_slice(
                &codes.face[i0 * k..i1 * k],
                (1, span, k),
                dev,
            )?)?
            .squeeze(0)?
            .to_vec2::<f32>()?;
        let mut to_global = Vec::with_capacity(span * 61);
        for row in &lo {
            global_input_row(row, &mut to_global);
        }
        let g_out = self
            .nets
            .global
            .forward(&Tensor::from_vec(to_global, (1, span, 61), dev)?)?
            .squeeze(0)?
            .to_vec2::<f32>()?;
        let frames = to - from;
        let mut poses = Vec::with_capacity(frames * POSE_AA_DIMS);
        let mut expressions = Vec::with_capacity(frames * NUM_EXPRESSIONS);
        let mut contacts = Vec::with_capacity(frames * NUM_CONTACTS);
        let mut trans = Vec::with_capacity(frames * 3);
        for t in from - s..to - s {
            let mut frame = assemble_pose(&up[t], &hd[t], &lo[t]);
            let jaw = rot::rot6d_to_axis_angle(six(&face[t][0..6]));
            frame[3 * JAW..3 * JAW + 3].copy_from_slice(&jaw);
            // The reference saves poses after one more 6D round trip.
            for j in 0..POSE_AA_DIMS / 3 {
                let aa = [frame[3 * j], frame[3 * j + 1], frame[3 * j + 2]];
                let back = rot::rot6d_to_axis_angle(rot::axis_angle_to_rot6d(aa));
                frame[3 * j..3 * j + 3].copy_from_slice(&back);
            }
            poses.extend_from_slice(&frame);
            expressions.extend_from_slice(&face[t][6..6 + NUM_EXPRESSIONS]);
            contacts.extend_from_slice(&lo[t][57..61]);
            trans.extend_from_slice(&integrator.next(&g_out[t]));
        }
        Ok(Motion {
            frames,
            poses,
            expressions,
            trans,
            contacts,
        })
    }

    /// Seed rows for the next window from this window's codes: frames `len-pre..len` of the
    /// decoded parts as `[6D pose | translation | contacts]`.
    fn next_seed(
        &self,
        up: &Tensor,
        hd: &Tensor,
        lo: &Tensor,
        init_trans: [f32; 3],
        pre: usize,
    ) -> Result<Vec<f32>> {
        let up = self.nets.upper.decode(up)?.squeeze(0)?.to_vec2::<f32>()?;
        let hd = self.nets.hands.decode(hd)?.squeeze(0)?.to_vec2::<f32>()?;
        let lo = self.nets.lower.decode(lo)?.squeeze(0)?.to_vec2::<f32>()?;
        let len = lo.len();
        // The lower VQ's (unsupervised) channels 54..57, integrated like the final translation.
        let mut integrator = Integrator::new(init_trans);
        let trans: Vec<[f32; 3]> = lo.iter().map(|row| integrator.next(row)).collect();
        let mut rows = Vec::with_capacity(pre * MOTION_DIMS);
        for t in len - pre..len {
            let frame = assemble_pose(&up[t], &hd[t], &lo[t]);
            rows.extend_from_slice(&pose_to_6d(&frame));
            rows.extend_from_slice(&trans[t]);
            rows.extend_from_slice(&lo[t][57..61]);
        }
        Ok(rows)
    }
}

/// Frames of context each side that make a decode of a sub-sequence equal the whole-sequence
/// decode: the lower VQ decoder sees ±9 frames and the global-motion VAE ±21 on top of it.
pub const DECODE_CONTEXT: usize = 30;

/// Kept codes of a run of frames from `start`: per-part indices and the face latents.
#[derive(Clone, Debug, Default)]
struct Codes {
    start: usize,
    up: Vec<u32>,
    hd: Vec<u32>,
    lo: Vec<u32>,
    /// `[frames, codebook]`
    face: Vec<f32>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_length_follows_the_reference_formula() {
        assert_eq!(
            official_output_frames(1906, 64, 4),
            60 * ((1904 - 4) / 60) + 4
        );
        assert_eq!(official_output_frames(63, 64, 4), 0);
        assert_eq!(official_output_frames(64, 64, 4), 64);
        assert_eq!(official_output_frames(130, 64, 4), 124);
    }
}

/// The official model served live: the windowed inference of [`OfficialModel::infer`] run as
/// audio arrives. Window `i` runs once its 34112 feature samples (from `31980 i`) are in;
/// a frame is emitted once the codes [`DECODE_CONTEXT`] frames past it are known and it is
/// certain to be inside the official output length. Given the same features, the frames are
/// those of `infer` (the windows, seeds and decoding are the same computation).
///
/// Declared latency: see [`OfficialSession::latency_samples`] (about 2.8 s of audio).
#[derive(Debug)]
pub struct OfficialSession<'m> {
    model: &'m OfficialModel,
    speaker: u32,
    init_trans: [f32; 3],
    seed_rows: Vec<f32>,
    /// Feature rows `[n, 3]` from sample `f_start` on.
    features: Vec<f32>,
    f_start: usize,
    samples: usize,
    next_window: usize,
    codes: Codes,
    emitted: usize,
    integrator: Integrator,
    finished: bool,
}

impl<'m> OfficialSession<'m> {
    /// Starts a stream for `speaker` from `seed`.
    pub fn new(model: &'m OfficialModel, speaker: u32, seed: &Seed) -> Result<Self> {
        let pre = model.nets.cfg.generator.pre_frames;
        if speaker as usize >= NUM_SPEAKERS {
            return Err(ModelError::Input(format!(
                "speaker id {speaker} is out of range (0..{NUM_SPEAKERS})"
            )));
        }
        seed.check(pre)?;
        let init_trans = seed.origin();
        Ok(Self {
            model,
            speaker,
            init_trans,
            seed_rows: seed_motion(seed, pre),
            features: Vec::new(),
            f_start: 0,
            samples: 0,
            next_window: 0,
            codes: Codes::default(),
            emitted: 0,
            integrator: Integrator::new(init_trans),
            finished: false,
        })
    }

    /// Samples of audio past a frame's instant needed before it is emitted (worst case over
    /// the frames of a window): the next window's audio plus the decoding context.
    pub fn latency_samples(&self) -> usize {
        let g = &self.model.nets.cfg.generator;
        let (len, pre) = (g.pose_length, g.pre_frames);
        let hop = len - pre;
        // Frame f needs the codes of f + DECODE_CONTEXT, kept by window w; the earliest frame
        // that waits for window w is the one DECODE_CONTEXT before its first new code.
        (0..4)
            .map(|w: usize| {
                let first_new = if w == 0 { 0 } else { hop * w + pre };
                let frame = first_new.saturating_sub(DECODE_CONTEXT);
                let audio_end =
                    w * hop * OFFICIAL_SAMPLES_PER_FRAME + len * OFFICIAL_SAMPLES_PER_FRAME;
                audio_end.saturating_sub(frame * SAMPLE_RATE / FPS)
            })
            .max()
            .unwrap_or(0)
    }

    /// Adds official feature rows (`[n, 3]`: envelope, CTC id, normalised wave, 16 kHz) and
    /// returns the frames that became ready.
    pub fn push_features(&mut self, rows: &[f32]) -> Result<Vec<Frame>> {
        if self.finished {
            return Err(ModelError::Input("features after finish".into()));
        }
        if !rows.len().is_multiple_of(3) {
            return Err(ModelError::Input(format!(
                "{} feature values are not rows of 3",
                rows.len()
            )));
        }
        if let Some(bad) = rows.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!("feature {bad} is not finite")));
        }
        self.features.extend_from_slice(rows);
        self.samples += rows.len() / 3;
        self.run()
    }

    /// Ends the stream: runs the remaining windows (clamped audio, as the reference) and
    /// returns every remaining frame of the official output length.
    pub fn finish(&mut self) -> Result<Vec<Frame>> {
        self.finished = true;
        self.run()
    }

    /// Output frames for the samples received so far.
    fn total_frames(&self) -> usize {
        let g = &self.model.nets.cfg.generator;
        official_output_frames(
            self.samples * FPS / SAMPLE_RATE,
            g.pose_length,
            g.pre_frames,
        )
    }

    fn run(&mut self) -> Result<Vec<Frame>> {
        let model = self.model;
        let g = &model.nets.cfg.generator;
        let (len, pre) = (g.pose_length, g.pre_frames);
        let hop = len - pre;
        let dev = &model.nets.device;
        let total = self.total_frames();
        let rounds = if total == 0 { 0 } else { (total - pre) / hop };
        let mut mask = vec![1f32; len * MOTION_DIMS];
        mask[..pre * MOTION_DIMS].fill(0.0);
        let mask = Tensor::from_vec(mask, (1, len, MOTION_DIMS), dev)?;
        let speakers = Tensor::full(self.speaker, (1, len), dev)?;
        let words = Tensor::zeros((1, len), DType::U32, dev)?;
        while self.next_window < rounds {
            let i = self.next_window;
            let a0 = i * hop * OFFICIAL_SAMPLES_PER_FRAME;
            let a1 = (a0 + len * OFFICIAL_SAMPLES_PER_FRAME).min(self.samples);
            if a0 + len * OFFICIAL_SAMPLES_PER_FRAME > self.samples && !self.finished {
                break;
            }
            let audio = Tensor::from_slice(
                &self.features[(a0 - self.f_start) * 3..(a1 - self.f_start) * 3],
                (1, a1 - a0, 3),
                dev,
            )?;
            let speech = model.nets.generator.encode_speech(&audio, &words)?;
            let mut motion = vec![0f32; len * MOTION_DIMS];
            motion[..pre * MOTION_DIMS].copy_from_slice(&self.seed_rows);
            let motion = Tensor::from_vec(motion, (1, len, MOTION_DIMS), dev)?;
            let out = model
                .nets
                .generator
                .forward_speech(&speech, &speakers, &motion, &mask)?;
            let up = out.cls_upper.argmax(D::Minus1)?;
            let hd = out.cls_hands.argmax(D::Minus1)?;
            let lo = out.cls_lower.argmax(D::Minus1)?;
            let fz = model.nets.face.quantizer().forward(&out.rec_face)?.z_q;
            let keep = if i == 0 { 0 } else { pre };
            let take = |t: &Tensor| -> Result<Vec<u32>> {
                Ok(t.narrow(1, keep, len - keep)?
                    .flatten_all()?
                    .to_vec1::<u32>()?)
            };
            self.codes.up.extend(take(&up)?);
            self.codes.hd.extend(take(&hd)?);
            self.codes.lo.extend(take(&lo)?);
            self.codes.face.extend(
                fz.narrow(1, keep, len - keep)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
            self.seed_rows = model.next_seed(&up, &hd, &lo, self.init_trans, pre)?;
            self.next_window += 1;
            // Audio before the next window is no longer needed.
            let drop_to = (self.next_window * hop * OFFICIAL_SAMPLES_PER_FRAME).min(self.samples);
            self.features.drain(..(drop_to - self.f_start) * 3);
            self.f_start = drop_to;
        }
        let known = self.codes.start + self.codes.up.len();
        let all_done = self.finished && self.next_window >= rounds;
        let limit = if all_done {
            total.min(known)
        } else {
            known.saturating_sub(DECODE_CONTEXT).min(total)
        };
        if limit <= self.emitted {
            return Ok(vec![]);
        }
        let s = self
            .emitted
            .saturating_sub(DECODE_CONTEXT)
            .max(self.codes.start);
        let m = model.decode_frames(
            &self.codes,
            s,
            known,
            self.emitted,
            limit,
            &mut self.integrator,
        )?;
        let first = self.emitted;
        self.emitted = limit;
        // Codes older than the left decoding context are no longer needed.
        let keep_from = self
            .emitted
            .saturating_sub(DECODE_CONTEXT)
            .max(self.codes.start);
        let k = model.nets.cfg.generator.vae_codebook_size;
        let cut = keep_from - self.codes.start;
        self.codes.up.drain(..cut);
        self.codes.hd.drain(..cut);
        self.codes.lo.drain(..cut);
        self.codes.face.drain(..cut * k);
        self.codes.start = keep_from;
        Ok((0..m.frames)
            .map(|t| m.frame(t, (first + t) as u64))
            .collect())
    }
}
