//! Motion-quality figures of generated SMPL-X/FLAME motion against its audio: what a user
//! sees (does the body move, does the jaw follow the voice, does the face move), defined
//! exactly as in issue 11 so `mambatalk-train eval`, the tests and the docs report the same
//! numbers.
//!
//! Per frame `i` (30 fps) the audio RMS is taken over the 16 kHz samples
//! `[frame_centre(i), frame_centre(i + 1))` (at least one sample; 0 past the end). Jaw
//! opening is the angle of joint 22 (norm of its axis-angle). Upper-body speed of frame `i`
//! (`i >= 1`) is the mean over [`UPPER_JOINTS`] of the angle of `R_i R_{i-1}^T`, times 30
//! (rad/s).
//!
//! * `jaw_r`: Pearson r of jaw opening vs RMS, best over lags 0..=3 frames (jaw after audio),
//!   each over the frames `[k, T - 3 + k)` against RMS `[0, T - 3)`;
//! * `frozen` / `snap`: fractions of speeds below 0.02 rad/s / above 4 rad/s;
//! * `upper_speed`: mean speed; `jaw_std`: std of the jaw opening; `expr_std`: mean over the
//!   100 coefficients of each one's std (population std, as numpy's default);
//! * `spread`: mean absolute deviation of the upper-body axis-angle values from their mean;
//! * `speech_ratio`: mean speed over frames whose RMS exceeds 10 % of the clip's 95th
//!   percentile RMS, over the mean of the others (NaN without quiet frames).
//!
//! Shapes: `poses [frames, 165]` axis-angle, `expressions [T, 100]`, both row-major.

use serde::{Deserialize, Serialize};

use crate::rotation::axis_angle_to_quaternion;
use crate::skeleton::{JAW, NUM_EXPRESSIONS, POSE_AA_DIMS, UPPER_JOINTS};
use crate::stream::frontend::{FPS, frame_centre};

/// Below this upper-body speed (rad/s) a frame counts as frozen.
pub const FROZEN_SPEED: f64 = 0.02;
/// Above this upper-body speed (rad/s) a frame counts as a snap.
pub const SNAP_SPEED: f64 = 4.0;
/// Lags (frames, jaw after audio) searched for `jaw_r`.
pub const JAW_LAGS: usize = 3;

/// The figures of one clip (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Figures {
    pub frames: usize,
    pub jaw_r: f64,
    pub frozen: f64,
    pub upper_speed: f64,
    pub snap: f64,
    pub jaw_std: f64,
    pub expr_std: f64,
    pub spread: f64,
    pub speech_ratio: f64,
    pub finite: bool,
}

/// Per-frame RMS of 16 kHz `audio` over each frame's samples (`frames` values).
pub fn frame_rms(audio: &[f32], frames: usize) -> Vec<f64> {
    (0..frames as u64)
        .map(|i| {
            let a = frame_centre(i) as usize;
            if a >= audio.len() {
                return 0.0;
            }
            let b = (frame_centre(i + 1) as usize).max(a + 1).min(audio.len());
            let s: f64 = audio[a..b].iter().map(|&x| (x as f64) * (x as f64)).sum();
            (s / (b - a) as f64).sqrt()
        })
        .collect()
}

/// Jaw opening angle per frame of `poses [frames, 165]`.
pub fn jaw_opening(poses: &[f32]) -> Vec<f64> {
    poses
        .chunks_exact(POSE_AA_DIMS)
        .map(|p| {
            p[3 * JAW..3 * JAW + 3]
                .iter()
                .map(|&v| (v as f64).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .collect()
}

fn quat(aa: &[f32]) -> [f64; 4] {
    axis_angle_to_quaternion([aa[0], aa[1], aa[2]]).map(|v| v as f64)
}

/// Angle (rad) between two unit quaternions.
fn quat_angle(a: [f64; 4], b: [f64; 4]) -> f64 {
    // q_rel = a * conj(b); its angle is 2 atan2(|vec|, |w|).
    let w = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
    let x = -a[0] * b[1] + a[1] * b[0] - a[2] * b[3] + a[3] * b[2];
    let y = -a[0] * b[2] + a[1] * b[3] + a[2] * b[0] - a[3] * b[1];
    let z = -a[0] * b[3] - a[1] * b[2] + a[2] * b[1] + a[3] * b[0];
    2.0 * (x * x + y * y + z * z).sqrt().atan2(w.abs())
}

/// Upper-body angular speed (rad/s) of frames `1..T` of `poses [frames, 165]` (`T - 1` values).
pub fn upper_speeds(poses: &[f32]) -> Vec<f64> {
    let frames: Vec<&[f32]> = poses.chunks_exact(POSE_AA_DIMS).collect();
    frames
        .windows(2)
        .map(|w| {
            let s: f64 = UPPER_JOINTS
                .iter()
                .map(|&j| quat_angle(quat(&w[1][3 * j..]), quat(&w[0][3 * j..])))
                .sum();
            s / UPPER_JOINTS.len() as f64 * FPS as f64
        })
        .collect()
}

/// Per-joint angle (rad) between two pose sequences, for the upper-body joints:
/// `[T][13]` flattened (robustness comparisons).
pub fn upper_angle_differences(a: &[f32], b: &[f32]) -> Vec<f64> {
    a.chunks_exact(POSE_AA_DIMS)
        .zip(b.chunks_exact(POSE_AA_DIMS))
        .flat_map(|(p, q)| {
            UPPER_JOINTS
                .iter()
                .map(move |&j| quat_angle(quat(&p[3 * j..]), quat(&q[3 * j..])))
        })
        .collect()
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        f64::NAN
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

/// Pearson correlation (NaN when either side is constant).
pub fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let (ma, mb) = (mean(a), mean(b));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    sab / (saa * sbb).sqrt()
}

/// Percentile `q` (0..=100) with linear interpolation between order statistics (numpy's
/// default).
pub fn percentile(v: &[f64], q: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = q / 100.0 * (s.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    s[lo] + (s[hi] - s[lo]) * (pos - lo as f64)
}

/// Pearson r of jaw opening vs `rms`, best over lags `0..=JAW_LAGS`.
pub fn jaw_r(jaw: &[f64], rms: &[f64]) -> f64 {
    let t = jaw.len().min(rms.len());
    if t <= JAW_LAGS + 1 {
        return f64::NAN;
    }
    (0..=JAW_LAGS)
        .map(|k| pearson(&jaw[k..t - JAW_LAGS + k], &rms[..t - JAW_LAGS]))
        .fold(f64::NAN, f64::max)
}

/// The figures of stream frames against the 16 kHz mono `audio` they were made from.
pub fn frame_figures(frames: &[crate::stream::session::Frame], audio: &[f32]) -> Figures {
    let poses: Vec<f32> = frames
        .iter()
        .flat_map(|f| f.poses.iter().copied())
        .collect();
    let expressions: Vec<f32> = frames
        .iter()
        .flat_map(|f| f.expressions.iter().copied())
        .collect();
    figures(&poses, &expressions, audio)
}

/// The figures of `poses [frames, 165]`, `expressions [T, 100]` against 16 kHz mono `audio`.
pub fn figures(poses: &[f32], expressions: &[f32], audio: &[f32]) -> Figures {
    let t = (poses.len() / POSE_AA_DIMS).min(expressions.len() / NUM_EXPRESSIONS);
    let poses = &poses[..t * POSE_AA_DIMS];
    let expressions = &expressions[..t * NUM_EXPRESSIONS];
    let rms = frame_rms(audio, t);
    let jaw = jaw_opening(poses);
    let spd = upper_speeds(poses);
    let frac = |f: &dyn Fn(f64) -> bool| {
        spd.iter().filter(|&&s| f(s)).count() as f64 / spd.len().max(1) as f64
    };
    let expr_std = mean(
        &(0..NUM_EXPRESSIONS)
            .map(|c| {
                std(&expressions
                    .iter()
                    .skip(c)
                    .step_by(NUM_EXPRESSIONS)
                    .map(|&v| v as f64)
                    .collect::<Vec<_>>())
            })
            .collect::<Vec<_>>(),
    );
    let upper: Vec<Vec<f64>> = poses
        .chunks_exact(POSE_AA_DIMS)
        .map(|p| {
            UPPER_JOINTS
                .iter()
                .flat_map(|&j| p[3 * j..3 * j + 3].iter().map(|&v| v as f64))
                .collect()
        })
        .collect();
    let dims = 3 * UPPER_JOINTS.len();
    let means: Vec<f64> = (0..dims)
        .map(|d| mean(&upper.iter().map(|r| r[d]).collect::<Vec<_>>()))
        .collect();
    let spread = mean(
        &upper
            .iter()
            .flat_map(|r| r.iter().zip(&means).map(|(v, m)| (v - m).abs()))
            .collect::<Vec<_>>(),
    );
    let thr = percentile(&rms, 95.0) * 0.1;
    let (mut loud, mut quiet) = (Vec::new(), Vec::new());
    for (i, &s) in spd.iter().enumerate() {
        if rms[i + 1] > thr {
            loud.push(s)
        } else {
            quiet.push(s)
        }
    }
    let speech_ratio = if quiet.is_empty() {
        f64::NAN
    } else {
        mean(&loud) / mean(&quiet).max(1e-9)
    };
    Figures {
        frames: t,
        jaw_r: jaw_r(&jaw, &rms),
        frozen: frac(&|s| s < FROZEN_SPEED),
        upper_speed: mean(&spd),
        snap: frac(&|s| s > SNAP_SPEED),
        jaw_std: std(&jaw),
        expr_std,
        spread,
        speech_ratio,
        finite: poses.iter().chain(expressions).all(|v| v.is_finite()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rms_windows_follow_the_frame_clock() {
        let audio: Vec<f32> = (0..1600).map(|i| if i < 533 { 1.0 } else { 0.5 }).collect();
        let r = frame_rms(&audio, 4);
        assert_eq!(r[0], 1.0);
        assert!((r[1] - 0.5).abs() < 1e-12 && (r[2] - 0.5).abs() < 1e-12);
        assert_eq!(r[3], 0.0, "past the end");
    }

    #[test]
    fn speeds_of_a_constant_rotation_rate() {
        // Every upper joint turns 0.01 rad per frame about x: 0.3 rad/s.
        let t = 10;
        let mut poses = vec![0f32; t * POSE_AA_DIMS];
        for i in 0..t {
            for &j in &UPPER_JOINTS {
                poses[i * POSE_AA_DIMS + 3 * j] = 0.01 * i as f32;
            }
        }
        let s = upper_speeds(&poses);
        assert_eq!(s.len(), t - 1);
        assert!(s.iter().all(|v| (v - 0.3).abs() < 1e-5), "{s:?}");
        let f = figures(
            &poses,
            &vec![0f32; t * NUM_EXPRESSIONS],
            &vec![0.1f32; 16000],
        );
        assert_eq!(f.frozen, 0.0);
        assert_eq!(f.snap, 0.0);
        assert!(f.finite);
    }

    #[test]
    fn jaw_r_finds_the_lag() {
        let rms: Vec<f64> = (0..100).map(|i| ((i as f64) * 0.3).sin() + 1.0).collect();
        let jaw: Vec<f64> = (0..100)
            .map(|i| if i >= 2 { rms[i - 2] } else { 0.0 })
            .collect();
        assert!((jaw_r(&jaw, &rms) - 1.0).abs() < 1e-9);
    }

    #[test]
    fn percentile_interpolates_like_numpy() {
        assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0], 50.0), 2.5);
        assert!((percentile(&[0.0, 10.0], 95.0) - 9.5).abs() < 1e-12);
    }
}
