//! Training data in tensors: a seeded RNG (candle's CPU RNG cannot be seeded), takes prepared
//! for training ([`Clip`]: the sequence and its front-end features), windows over frame
//! ranges, batch assembly and the stage-2 masks.
//!
//! Everything random in training draws from [`Rng`] streams derived from one seed and a few
//! labels (stage, epoch, step), never from a shared sequential state, so a run resumed at any
//! step draws exactly what an uninterrupted run draws.

use std::ops::Range;

use candle_core::{Device, Result, Tensor};

use crate::data::beat2::Sequence;
use crate::skeleton::{MOTION_DIMS, NUM_CONTACTS, Part};
use crate::stream::frontend::FrontEnd;

pub use crate::rng::Rng;

/// FNV-1a of a string, to derive streams from names.
pub fn hash_str(s: &str) -> u64 {
    s.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3)
    })
}

/// A take prepared for training: the sequence, its stream front-end features (one row per
/// 30 fps frame) and the number of frames that have both motion and audio.
#[derive(Clone, Debug)]
pub struct Clip {
    pub seq: Sequence,
    /// `[feature_frames, dims]` raw front-end features of the whole take.
    pub features: Vec<f32>,
    /// Features per frame.
    pub dims: usize,
    /// Frames usable for training: `min(motion frames, frames with audio)`, optionally capped.
    pub frames: usize,
}

impl Clip {
    /// Computes the front-end features of `seq`; `max_frames` caps the usable frames (e.g.
    /// to train on the first seconds of each take).
    pub fn new(seq: Sequence, front_end: &FrontEnd, max_frames: Option<usize>) -> Self {
        let features = front_end.clip_features(&seq.audio);
        let dims = front_end.config().dims();
        let audio_frames = seq.audio.len() * crate::motion::FPS / crate::motion::SAMPLE_RATE;
        let frames = seq
            .frames()
            .min(audio_frames)
            .min(max_frames.unwrap_or(usize::MAX));
        Self {
            seq,
            features,
            dims,
            frames,
        }
    }

    /// Number of feature rows.
    pub fn feature_frames(&self) -> usize {
        self.features.len() / self.dims.max(1)
    }

    /// Feature rows `[start, start + len)`, rows past the end filled with `pad`.
    fn feature_rows(&self, start: usize, len: usize, pad: &[f32], out: &mut Vec<f32>) {
        let have = self.feature_frames();
        for t in start..start + len {
            if t < have {
                out.extend_from_slice(&self.features[t * self.dims..(t + 1) * self.dims]);
            } else {
                out.extend_from_slice(pad);
            }
        }
    }
}

/// One training window: `length` frames of clip `clip` from `start`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct WindowRef {
    pub clip: usize,
    pub start: usize,
}

/// Window starts over `frames`: `start, start + stride, ...` while the window fits.
pub fn window_starts(frames: Range<usize>, length: usize, stride: usize) -> Vec<usize> {
    if length == 0 || stride == 0 || frames.len() < length {
        return Vec::new();
    }
    (frames.start..=frames.end - length)
        .step_by(stride)
        .collect()
}

/// Per-dimension mean and standard deviation of the features of `ranges` (clip index, frame
/// range), for the audio encoders' fixed `norm.{mean,std}`. A dimension without spread gets
/// std 1.
pub fn feature_stats(clips: &[Clip], ranges: &[(usize, Range<usize>)]) -> (Vec<f32>, Vec<f32>) {
    let dims = clips.first().map_or(0, |c| c.dims);
    let mut sum = vec![0f64; dims];
    let mut sq = vec![0f64; dims];
    let mut n = 0usize;
    for (c, r) in ranges {
        let clip = &clips[*c];
        for t in r.clone().filter(|&t| t < clip.feature_frames()) {
            for (d, &v) in clip.features[t * dims..(t + 1) * dims].iter().enumerate() {
                sum[d] += v as f64;
                sq[d] += v as f64 * v as f64;
            }
            n += 1;
        }
    }
    if n == 0 {
        return (vec![0.0; dims], vec![1.0; dims]);
    }
    let mean: Vec<f64> = sum.iter().map(|s| s / n as f64).collect();
    let std = sq
        .iter()
        .zip(&mean)
        .map(|(s, m)| ((s / n as f64 - m * m).max(0.0)).sqrt())
        .map(|s| if s > 1e-6 { s as f32 } else { 1.0 })
        .collect();
    (mean.into_iter().map(|m| m as f32).collect(), std)
}

/// A batch of `B` windows of `T` frames, everything both stages read.
#[derive(Clone, Debug)]
pub struct Batch {
    /// Per part (order of [`Part::ALL`]: face, upper, hands, lower) the VQ input vectors
    /// `[B, T, part.vq_dims()]` of the ground truth.
    pub parts: [Tensor; 4],
    /// `[B, T, 337]` generator motion input (6D pose, absolute translation, contacts).
    pub motion: Tensor,
    /// `[B, T, 3]` absolute translation (m).
    pub trans: Tensor,
    /// `[B, T, 4]` foot contacts.
    pub contacts: Tensor,
    /// `[B, T + lookahead, F]` raw front-end features (the audio encoders crop to `T` after
    /// using the look-ahead rows).
    pub audio: Tensor,
    /// `[B, T]` word ids (u32).
    pub words: Tensor,
    /// `[B, T]` speaker ids (u32).
    pub speakers: Tensor,
}

impl Batch {
    /// Assembles `windows` (each `length` frames) of `clips`. `lookahead` extra feature rows
    /// follow each window; rows past a take's end are `pad` (the features' mean, i.e. zeros
    /// once normalised, as the audio encoders pad).
    pub fn new(
        clips: &[Clip],
        windows: &[WindowRef],
        length: usize,
        lookahead: usize,
        pad: &[f32],
        dev: &Device,
    ) -> Result<Self> {
        let b = windows.len();
        if b == 0 || length == 0 {
            candle_core::bail!("an empty batch");
        }
        let dims = clips[windows[0].clip].dims;
        if pad.len() != dims {
            candle_core::bail!(
                "feature padding has {} values, features have {dims}",
                pad.len()
            );
        }
        let mut parts: [Vec<f32>; 4] = Default::default();
        let (mut motion, mut trans, mut contacts, mut audio, mut words, mut speakers) =
            (vec![], vec![], vec![], vec![], vec![], vec![]);
        for w in windows {
            let clip = &clips[w.clip];
            let r = w.start..w.start + length;
            if r.end > clip.seq.frames() {
                candle_core::bail!(
                    "window {:?} of clip {} reaches past its {} frames",
                    r,
                    clip.seq.id,
                    clip.seq.frames()
                );
            }
            for (k, p) in Part::ALL.iter().enumerate() {
                parts[k].extend(clip.seq.part(*p, r.clone()));
            }
            motion.extend(clip.seq.motion(r.clone()));
            trans.extend_from_slice(&clip.seq.trans[3 * r.start..3 * r.end]);
            contacts.extend_from_slice(
                &clip.seq.contacts[NUM_CONTACTS * r.start..NUM_CONTACTS * r.end],
            );
            clip.feature_rows(r.start, length + lookahead, pad, &mut audio);
            words.extend_from_slice(&clip.seq.words[r.clone()]);
            speakers.extend(std::iter::repeat_n(clip.seq.speaker_id, length));
        }
        let [pf, pu, ph, pl] = parts;
        let part = |v: Vec<f32>, p: Part| Tensor::from_vec(v, (b, length, p.vq_dims()), dev);
        Ok(Self {
            parts: [
                part(pf, Part::Face)?,
                part(pu, Part::Upper)?,
                part(ph, Part::Hands)?,
                part(pl, Part::Lower)?,
            ],
            motion: Tensor::from_vec(motion, (b, length, MOTION_DIMS), dev)?,
            trans: Tensor::from_vec(trans, (b, length, 3), dev)?,
            contacts: Tensor::from_vec(contacts, (b, length, NUM_CONTACTS), dev)?,
            audio: Tensor::from_vec(audio, (b, length + lookahead, dims), dev)?,
            words: Tensor::from_vec(words, (b, length), dev)?,
            speakers: Tensor::from_vec(speakers, (b, length), dev)?,
        })
    }

    /// Windows in the batch.
    pub fn len(&self) -> usize {
        self.motion.dims()[0]
    }

    /// True for an empty batch (never built).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Frames per window.
    pub fn frames(&self) -> usize {
        self.motion.dims()[1]
    }

    /// The ground-truth vector of `part`.
    pub fn part(&self, part: Part) -> &Tensor {
        &self.parts[Part::ALL.iter().position(|p| *p == part).unwrap_or(0)]
    }
}

/// The seeded pass's mask `[batch, frames, 337]`: 1 (learnable query) everywhere except the first
/// `pre` frames (0: ground-truth seed motion).
pub fn seed_mask(b: usize, t: usize, pre: usize, dev: &Device) -> Result<Tensor> {
    let mut m = vec![1f32; b * t * MOTION_DIMS];
    for bi in 0..b {
        let row = bi * t * MOTION_DIMS;
        m[row..row + pre.min(t) * MOTION_DIMS].fill(0.0);
    }
    Tensor::from_vec(m, (b, t, MOTION_DIMS), dev)
}

/// The masked pass's mask `[batch, frames, 337]`: each element 1 with probability `ratio` (per
/// element, not per frame, as the reference).
pub fn random_mask(b: usize, t: usize, ratio: f64, rng: &mut Rng, dev: &Device) -> Result<Tensor> {
    let m: Vec<f32> = (0..b * t * MOTION_DIMS)
        .map(|_| {
            if (rng.uniform() as f64) < ratio {
                1.0
            } else {
                0.0
            }
        })
        .collect();
    Tensor::from_vec(m, (b, t, MOTION_DIMS), dev)
}

/// The reference's mask-ratio schedule `0.05 + 0.95 * epoch / ramp_epochs`, capped at 1.
pub fn mask_ratio(epoch: usize, ramp_epochs: usize) -> f64 {
    (0.05 + 0.95 * epoch as f64 / ramp_epochs.max(1) as f64).min(1.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn windows_and_masks() {
        assert_eq!(window_starts(10..100, 64, 20), vec![10, 30]);
        assert!(window_starts(0..63, 64, 20).is_empty());
        let dev = Device::Cpu;
        let m = seed_mask(2, 6, 4, &dev).unwrap_or_else(|e| panic!("{e}"));
        let v = m
            .sum((0, 2))
            .and_then(|s| s.to_vec1::<f32>())
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(v, vec![0.0, 0.0, 0.0, 0.0, 2.0 * 337.0, 2.0 * 337.0]);
        let r = random_mask(4, 64, 0.3, &mut Rng::new(1), &dev).unwrap_or_else(|e| panic!("{e}"));
        let frac = r
            .mean_all()
            .and_then(|s| s.to_scalar::<f32>())
            .unwrap_or_else(|e| panic!("{e}"));
        assert!((frac - 0.3).abs() < 0.01, "{frac}");
        assert!((mask_ratio(0, 200) - 0.05).abs() < 1e-12 && mask_ratio(400, 200) == 1.0);
    }
}
