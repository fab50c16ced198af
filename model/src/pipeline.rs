//! Official windowed inference (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:mambatalk_trainer.py#L351-L588, `_g_test`): audio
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
pub use crate::motion::{FPS, Motion, SAMPLE_RATE};
use crate::motion::{
    Frame, Integrator, assemble_pose, global_input_row, pose_to_6d, seed_motion, six,
};
use crate::networks::Networks;
use crate::rotation as rot;
use crate::skeleton::{JAW, MOTION_DIMS, NUM_CONTACTS, NUM_EXPRESSIONS, POSE_AA_DIMS};
use crate::weights::Weights;

mod session;

pub use session::OfficialSession;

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
    pub seed: &'a Motion,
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

    /// Validates `input`: returns the word ids of the frames the windows read (PAD without
    /// words) and the number of output frames.
    fn check_input(&self, input: &OfficialInput) -> Result<(Vec<u32>, usize)> {
        let g = &self.nets.cfg.generator;
        let (len, pre) = (g.pose_length, g.pre_frames);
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
        input.seed.check_seed(pre)?;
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
        Ok((words, total))
    }

    /// Runs the official windowed inference.
    pub fn infer(&self, input: &OfficialInput) -> Result<Motion> {
        let g = &self.nets.cfg.generator;
        let (len, pre) = (g.pose_length, g.pre_frames);
        let hop = len - pre;
        let dev = &self.nets.device;
        let samples = input.audio.len() / 3;
        let (words, total) = self.check_input(input)?;
        let rounds = (total - pre) / hop;
        let audio = Tensor::from_slice(input.audio, (1, samples, 3), dev)?;
        let init_trans = input.seed.origin();

        let (mask, speakers) = self.window_constants(input.speaker)?;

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
            let [up, hd, lo, fz] = self.window_codes(&out)?;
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

    /// The seed mask `[1, len, 337]` (0 on the seed frames) and the speaker ids `[1, len]` of
    /// every window.
    fn window_constants(&self, speaker: u32) -> Result<(Tensor, Tensor)> {
        let g = &self.nets.cfg.generator;
        let (len, pre, dev) = (g.pose_length, g.pre_frames, &self.nets.device);
        let mut mask = vec![1f32; len * MOTION_DIMS];
        mask[..pre * MOTION_DIMS].fill(0.0);
        let mask = Tensor::from_vec(mask, (1, len, MOTION_DIMS), dev)?;
        Ok((mask, Tensor::full(speaker, (1, len), dev)?))
    }

    /// A window's kept codes: the upper, hands and lower classifier argmaxes `[1, len]` and
    /// the face latents nearest to the regressed ones `[1, len, codebook]`.
    fn window_codes(&self, out: &crate::generator::GeneratorOutput) -> Result<[Tensor; 4]> {
        Ok([
            out.cls_upper.argmax(D::Minus1)?,
            out.cls_hands.argmax(D::Minus1)?,
            out.cls_lower.argmax(D::Minus1)?,
            self.nets.face.quantizer().forward(&out.rec_face)?.z_q,
        ])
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
