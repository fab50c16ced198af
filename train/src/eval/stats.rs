//! Small measures of the evaluation: rotation angles, means, percentiles, correlation,
//! speech frames, the amplitude envelope and joint speeds by forward kinematics.

use anyhow::{Context, Result};
use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::rotation::Mat3;
use mambatalk_model::skeleton::{NUM_JOINTS, POSE_AA_DIMS};
use mambatalk_model::stream::session::{Frame, SessionConfig};

use crate::checkpoint::Nets;

/// A fresh session over `audio` (16 kHz), finished: every frame.
pub(super) fn generate(nets: &Nets, audio: &[f32]) -> Result<Vec<Frame>> {
    Ok(nets
        .model
        .stream_clip(SessionConfig::default(), audio, &[])?)
}

pub(super) fn six(v: &[f32]) -> [f32; 6] {
    [v[0], v[1], v[2], v[3], v[4], v[5]]
}

pub(super) fn geodesic_deg(a: &Mat3, b: &Mat3) -> f64 {
    let mut tr = 0f64;
    for i in 0..3 {
        for k in 0..3 {
            tr += a[i][k] as f64 * b[i][k] as f64;
        }
    }
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

pub(super) fn norm3(v: &[f32]) -> f64 {
    v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt()
}

pub(super) fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

pub(super) fn percentile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s.get(((s.len() as f64 - 1.0) * q).round() as usize)
        .copied()
        .unwrap_or(0.0)
}

pub(super) fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (ma, mb) = (mean(&a[..n]), mean(&b[..n]));
    let (mut sab, mut saa, mut sbb) = (0f64, 0f64, 0f64);
    for i in 0..n {
        let (x, y) = (a[i] - ma, b[i] - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    if saa <= 0.0 || sbb <= 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}

/// Speech per frame: silence is a run of at least [`MIN_SILENCE_FRAMES`] frames whose
/// envelope stays at or below `threshold` (shorter gaps between words count as speech).
pub(super) fn sustained_speech(env: &[f64], threshold: f64) -> Vec<bool> {
    let mut speech = vec![true; env.len()];
    let mut i = 0;
    while i < env.len() {
        if env[i] > threshold {
            i += 1;
            continue;
        }
        let start = i;
        while i < env.len() && env[i] <= threshold {
            i += 1;
        }
        if i - start >= MIN_SILENCE_FRAMES {
            speech[start..i].iter_mut().for_each(|s| *s = false);
        }
    }
    speech
}

/// Shortest silence (frames): 0.5 s.
const MIN_SILENCE_FRAMES: usize = 15;

/// Per-frame mean joint speed (m/s) of axis-angle `poses [frames, 165]` over `range`, with the
/// root fixed at the origin: the mean over `joints` (all 55 when `None`) of the distance a
/// joint moved since the previous frame times 30. Frame 0 gets 0.
pub(super) fn joint_speeds(
    skeleton: &Skeleton,
    poses: &[f32],
    range: std::ops::Range<usize>,
    joints: Option<&[usize]>,
) -> Result<Vec<f64>> {
    let all: Vec<usize> = (0..NUM_JOINTS).collect();
    let joints = joints.unwrap_or(&all);
    let mut prev: Option<Vec<[f32; 3]>> = None;
    let mut out = Vec::with_capacity(range.len());
    for t in range {
        let p = poses
            .get(t * POSE_AA_DIMS..(t + 1) * POSE_AA_DIMS)
            .context("pose frame out of range")?;
        let pos = skeleton.forward(p, [0.0; 3]);
        out.push(match &prev {
            None => 0.0,
            Some(q) => {
                joints
                    .iter()
                    .map(|&j| {
                        (0..3)
                            .map(|k| ((pos[j][k] - q[j][k]) as f64).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .sum::<f64>()
                    / joints.len() as f64
                    * 30.0
            }
        });
        prev = Some(pos);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use mambatalk_model::rotation::axis_angle_to_matrix;

    use super::*;

    #[test]
    fn pearson_of_a_line_and_of_noise() {
        let a: Vec<f64> = (0..100).map(|i| i as f64).collect();
        let b: Vec<f64> = a.iter().map(|x| 2.0 * x + 1.0).collect();
        assert!((pearson(&a, &b) - 1.0).abs() < 1e-9);
        let c: Vec<f64> = a.iter().map(|x| -x).collect();
        assert!((pearson(&a, &c) + 1.0).abs() < 1e-9);
        assert_eq!(pearson(&a, &vec![3.0; 100]), 0.0);
    }

    #[test]
    fn geodesic_of_a_known_rotation() {
        let a = axis_angle_to_matrix([0.0, 0.0, 0.5]);
        let b = axis_angle_to_matrix([0.0, 0.0, 0.0]);
        assert!((geodesic_deg(&a, &b) - 0.5f64.to_degrees()).abs() < 1e-3);
    }

    #[test]
    fn only_long_quiet_runs_are_silence() {
        let mut env = vec![1.0; 60];
        env[10..14].iter_mut().for_each(|e| *e = 0.0); // 4 frames: a pause between words
        env[30..50].iter_mut().for_each(|e| *e = 0.0); // 20 frames: silence
        let s = sustained_speech(&env, 0.5);
        assert!(s[..30].iter().all(|&x| x));
        assert!(s[30..50].iter().all(|&x| !x));
        assert!(s[50..].iter().all(|&x| x));
    }

    #[test]
    fn envelope_follows_amplitude() {
        let mut audio = vec![0f32; 16000];
        for x in &mut audio[8000..] {
            *x = 0.5;
        }
        let e = mambatalk_model::quality::frame_rms(&audio, 30);
        assert_eq!(e[0], 0.0);
        assert!((e[29] - 0.5).abs() < 1e-6);
    }
}
