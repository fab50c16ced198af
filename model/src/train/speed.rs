//! Speed perturbation of a training span, audio and motion together: the span played
//! `factor` times faster, as a tape played fast (pitch and formants rise by `factor`, the
//! syllables and the gestures come `factor` times sooner). One speaker's recording at 0.9x
//! and 1.1x sounds like two more voices speaking at other rates, with motion that still
//! matches them frame for frame.
//!
//! New frame `j` shows the source at frame `j · factor`: rotations are slerped between the
//! two neighbouring source frames, expressions and translation interpolated linearly, foot
//! contacts and words taken from the nearest frame. The audio is resampled band-limited
//! (through one FFT of the whole span), so new sample `k` is the source at `k · factor`.

use std::ops::Range;

use realfft::RealFftPlanner;

use crate::data::beat2::Sequence;
use crate::rotation::{axis_angle_to_quaternion, quaternion_to_axis_angle};
use crate::skeleton::NUM_CONTACTS;

/// Errors of [`speed_sequence`].
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum SpeedError {
    #[error("speed factor {0} is not in 0.5..=2")]
    Factor(f64),
    #[error("frames {start}..{end} are not a span of at least 2 of the take's {frames} frames")]
    Span {
        start: usize,
        end: usize,
        frames: usize,
    },
}

/// Frames of the output for `frames` source frames at `factor`: every `j` with
/// `j · factor ≤ frames - 1`.
pub fn sped_frames(frames: usize, factor: f64) -> usize {
    if frames == 0 {
        return 0;
    }
    ((frames - 1) as f64 / factor).floor() as usize + 1
}

/// Frames `span` of `seq` played `factor` times faster (see the module docs), as a new
/// sequence named `<id>@<factor>x` with the same speaker and shape. The audio covers the
/// span's samples `[floor(start · 1600/3), floor(end · 1600/3))`, resampled to
/// `round(len / factor)` samples.
pub fn speed_sequence(
    seq: &Sequence,
    span: Range<usize>,
    factor: f64,
) -> Result<Sequence, SpeedError> {
    if !(0.5..=2.0).contains(&factor) {
        return Err(SpeedError::Factor(factor));
    }
    let frames = seq.frames();
    if span.end > frames || span.len() < 2 {
        return Err(SpeedError::Span {
            start: span.start,
            end: span.end,
            frames,
        });
    }
    let n = sped_frames(span.len(), factor);
    let pose_dims = seq.poses_aa.len() / frames;
    let expr_dims = seq.expressions.len() / frames;
    let mut out = Sequence {
        id: format!("{}@{factor}x", seq.id),
        speaker_id: seq.speaker_id,
        poses_aa: Vec::with_capacity(n * pose_dims),
        expressions: Vec::with_capacity(n * expr_dims),
        trans: Vec::with_capacity(n * 3),
        betas: seq.betas.clone(),
        contacts: Vec::with_capacity(n * NUM_CONTACTS),
        audio: Vec::new(),
        words: Vec::with_capacity(n),
    };
    let last = span.end - 1;
    for j in 0..n {
        let p = span.start as f64 + j as f64 * factor;
        let a = (p.floor() as usize).min(last);
        let b = (a + 1).min(last);
        let w = (p - a as f64) as f32;
        let near = if w < 0.5 { a } else { b };
        for joint in 0..pose_dims / 3 {
            let at = |f: usize| {
                let k = f * pose_dims + 3 * joint;
                [seq.poses_aa[k], seq.poses_aa[k + 1], seq.poses_aa[k + 2]]
            };
            out.poses_aa.extend(slerp_axis_angle(at(a), at(b), w));
        }
        let lerp = |v: &[f32], dims: usize, out: &mut Vec<f32>| {
            for d in 0..dims {
                out.push(v[a * dims + d] * (1.0 - w) + v[b * dims + d] * w);
            }
        };
        lerp(&seq.expressions, expr_dims, &mut out.expressions);
        lerp(&seq.trans, 3, &mut out.trans);
        out.contacts
            .extend_from_slice(&seq.contacts[near * NUM_CONTACTS..(near + 1) * NUM_CONTACTS]);
        out.words.push(seq.words.get(near).copied().unwrap_or(0));
    }
    let sample = |f: usize| (f as u64 * 1600 / 3) as usize;
    let audio =
        &seq.audio[sample(span.start).min(seq.audio.len())..sample(span.end).min(seq.audio.len())];
    out.audio = resample(audio, (audio.len() as f64 / factor).round() as usize);
    Ok(out)
}

/// Rotation `w` of the way from `a` to `b` (axis-angle, shortest arc), as axis-angle with an
/// angle in `[0, π]`.
fn slerp_axis_angle(a: [f32; 3], b: [f32; 3], w: f32) -> [f32; 3] {
    let qa = axis_angle_to_quaternion(a);
    let mut qb = axis_angle_to_quaternion(b);
    let mut dot: f32 = qa.iter().zip(&qb).map(|(x, y)| x * y).sum();
    if dot < 0.0 {
        qb = qb.map(|v| -v);
        dot = -dot;
    }
    let (ka, kb) = if dot > 0.9995 {
        (1.0 - w, w)
    } else {
        let theta = dot.min(1.0).acos();
        let s = theta.sin();
        (((1.0 - w) * theta).sin() / s, (w * theta).sin() / s)
    };
    let mut q = [0f32; 4];
    for i in 0..4 {
        q[i] = ka * qa[i] + kb * qb[i];
    }
    let norm = q.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
    let sign = if q[0] < 0.0 { -1.0 } else { 1.0 };
    quaternion_to_axis_angle(q.map(|v| sign * v / norm))
}

/// `x` resampled to `len` samples, band-limited: its spectrum cut (or zero-padded) to the new
/// length's band and transformed back, scaled to keep the amplitude.
fn resample(x: &[f32], len: usize) -> Vec<f32> {
    if x.is_empty() || len == 0 {
        return vec![0.0; len];
    }
    let mut planner = RealFftPlanner::<f64>::new();
    let forward = planner.plan_fft_forward(x.len());
    let inverse = planner.plan_fft_inverse(len);
    let mut input: Vec<f64> = x.iter().map(|&v| v as f64).collect();
    let mut spectrum = forward.make_output_vec();
    let mut out_spec = inverse.make_input_vec();
    // Lengths match the plans, so neither transform can fail.
    if forward.process(&mut input, &mut spectrum).is_err() {
        return vec![0.0; len];
    }
    let keep = spectrum.len().min(out_spec.len());
    out_spec[..keep].copy_from_slice(&spectrum[..keep]);
    // The inverse needs real DC and (for an even length) a real Nyquist bin.
    out_spec[0].im = 0.0;
    if len.is_multiple_of(2)
        && let Some(last) = out_spec.last_mut()
    {
        last.im = 0.0;
    }
    let mut output = inverse.make_output_vec();
    if inverse.process(&mut out_spec, &mut output).is_err() {
        return vec![0.0; len];
    }
    let scale = 1.0 / x.len() as f64;
    output.iter().map(|&v| (v * scale) as f32).collect()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn take(frames: usize) -> Sequence {
        let samples = frames * 1600 / 3 + 1;
        Sequence {
            id: "t".into(),
            speaker_id: 1,
            poses_aa: (0..frames * 165)
                .map(|k| 0.01 * (k / 165) as f32 * if k % 3 == 0 { 1.0 } else { 0.0 })
                .collect(),
            expressions: (0..frames * 100).map(|k| (k / 100) as f32).collect(),
            trans: (0..frames * 3).map(|k| (k / 3) as f32).collect(),
            betas: vec![0.5; 10],
            contacts: (0..frames * 4).map(|k| ((k / 4) % 2) as f32).collect(),
            audio: (0..samples)
                .map(|k| (2.0 * std::f32::consts::PI * 200.0 * k as f32 / 16000.0).sin())
                .collect(),
            words: (0..frames as u32).collect(),
        }
    }

    #[test]
    fn a_sped_span_shows_the_source_at_factor_times_the_frame() {
        let seq = take(100);
        let out = speed_sequence(&seq, 10..90, 1.25).unwrap();
        assert_eq!(out.frames(), sped_frames(80, 1.25));
        assert_eq!(out.frames(), 64);
        // Frame 3 shows source frame 10 + 3.75: linear values interpolate...
        assert!((out.expressions[3 * 100] - 13.75).abs() < 1e-4);
        assert!((out.trans[3 * 3] - 13.75).abs() < 1e-4);
        // ...a rotation about one axis slerps to the same angle...
        assert!((out.poses_aa[3 * 165] - 0.1375).abs() < 1e-5);
        // ...and words and contacts come from the nearest frame (14).
        assert_eq!(out.words[3], 14);
        assert_eq!(out.contacts[3 * 4], 0.0);
        assert_eq!(out.id, "t@1.25x");
    }

    #[test]
    fn the_audio_is_the_span_resampled_and_its_pitch_rises_by_the_factor() {
        let seq = take(120);
        let out = speed_sequence(&seq, 30..90, 1.1).unwrap();
        let span_samples = 90 * 1600 / 3 - 30 * 1600 / 3;
        assert_eq!(
            out.audio.len(),
            (span_samples as f64 / 1.1).round() as usize
        );
        // A 200 Hz tone becomes 220 Hz: count its rising zero crossings away from the edges.
        let a = &out.audio[2000..out.audio.len() - 2000];
        let rising = a.windows(2).filter(|w| w[0] < 0.0 && w[1] >= 0.0).count();
        let hz = rising as f64 / (a.len() as f64 / 16000.0);
        assert!((hz - 220.0).abs() < 2.0, "{hz} Hz");
        let peak = a.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!((peak - 1.0).abs() < 0.02, "peak {peak}");
    }

    #[test]
    fn factor_one_keeps_the_span() {
        let seq = take(50);
        let out = speed_sequence(&seq, 0..50, 1.0).unwrap();
        assert_eq!(out.frames(), 50);
        for (x, y) in out.poses_aa.iter().zip(&seq.poses_aa) {
            assert!((x - y).abs() < 1e-6);
        }
        assert_eq!(out.expressions, seq.expressions);
        let n = out.audio.len();
        assert_eq!(n, 50 * 1600 / 3);
        for (x, y) in out.audio.iter().zip(&seq.audio[..n]) {
            assert!((x - y).abs() < 1e-4);
        }
    }

    #[test]
    fn bad_factors_and_spans_are_errors() {
        let seq = take(20);
        assert_eq!(
            speed_sequence(&seq, 0..20, 3.0).unwrap_err(),
            SpeedError::Factor(3.0)
        );
        assert!(matches!(
            speed_sequence(&seq, 5..30, 1.1),
            Err(SpeedError::Span { .. })
        ));
        assert!(matches!(
            speed_sequence(&seq, 5..6, 1.1),
            Err(SpeedError::Span { .. })
        ));
    }
}
