//! The frame clock: how output frames map onto the client's audio samples.
//!
//! Frames are produced at [`FPS`] frames per second on the *audio* clock, not the wall
//! clock. Frame `i` shows the avatar at instant `i / 30` s of the received audio, whose
//! sample index (at the client's `sample_rate`) is its *time code*:
//!
//! ```text
//! time_code(i) = floor(i × sample_rate / 30)
//! ```
//!
//! A stream of `n` received sample frames has a duration of `n / sample_rate` seconds
//! and yields one frame for every instant `i / 30 < n / sample_rate`, i.e.
//!
//! ```text
//! frame_count(n) = ceil(n × 30 / sample_rate) = (n × 30 + sample_rate − 1) div sample_rate
//! ```
//!
//! Equivalently, frame `i` exists iff `time_code(i) < n`. All arithmetic is exact
//! integer arithmetic (done here in `u128`, so it cannot overflow).

/// Output frames per second.
pub const FPS: u32 = 30;

/// The time code (input sample index) of frame `frame` at `sample_rate`:
/// `floor(frame × sample_rate / 30)`.
///
/// Saturates at `u64::MAX` (unreachable for real sessions). A `sample_rate` of 0 gives 0.
pub fn time_code(frame: u64, sample_rate: u32) -> u64 {
    let v = u128::from(frame) * u128::from(sample_rate) / u128::from(FPS);
    u64::try_from(v).unwrap_or(u64::MAX)
}

/// Number of frames of a stream of `samples` sample frames at `sample_rate`:
/// `ceil(samples × 30 / sample_rate)`.
///
/// This is the `total_frames` the server reports in `done`. A `sample_rate` of 0 gives 0.
pub fn frame_count(samples: u64, sample_rate: u32) -> u64 {
    if sample_rate == 0 {
        return 0;
    }
    let rate = u128::from(sample_rate);
    let v = (u128::from(samples) * u128::from(FPS)).div_ceil(rate);
    u64::try_from(v).unwrap_or(u64::MAX)
}

/// The first frame whose time code is `>= sample`: `ceil(sample × 30 / sample_rate)`.
///
/// Frames `frame_at_or_after(a)..frame_at_or_after(b)` are exactly those whose time
/// codes fall in the sample range `a..b`. Identical to [`frame_count`].
pub fn frame_at_or_after(sample: u64, sample_rate: u32) -> u64 {
    frame_count(sample, sample_rate)
}

/// The declared latency in whole milliseconds: `ceil(latency_samples × 1000 / sample_rate)`
/// plus `word_wait_ms` (PROTOCOL §8.3). `latency_samples` is the look-ahead of
/// [`crate::Ready::latency_samples`]: frame `i` is emitted once `time_code(i) + latency_samples`
/// samples have been received. A `sample_rate` of 0 gives `word_wait_ms`; saturates at
/// `u32::MAX`.
pub fn latency_ms(latency_samples: u64, sample_rate: u32, word_wait_ms: u32) -> u32 {
    let audio = if sample_rate == 0 {
        0
    } else {
        (u128::from(latency_samples) * 1000).div_ceil(u128::from(sample_rate))
    };
    u32::try_from(audio + u128::from(word_wait_ms)).unwrap_or(u32::MAX)
}

/// The declared look-ahead in whole frames: `frame_count(latency_samples, sample_rate)`, the
/// smallest `L` with `time_code(i + L) ≥ time_code(i) + latency_samples` for every `i`, so
/// frame `i` is emitted at the latest once `frame_count(n) > i + L` (PROTOCOL §8.3).
/// Saturates at `u32::MAX`.
pub fn latency_frames(latency_samples: u64, sample_rate: u32) -> u32 {
    u32::try_from(frame_count(latency_samples, sample_rate)).unwrap_or(u32::MAX)
}

/// Seconds of audio in `samples` sample frames at `sample_rate` (0 if the rate is 0).
pub fn samples_to_seconds(samples: u64, sample_rate: u32) -> f64 {
    if sample_rate == 0 {
        0.0
    } else {
        samples as f64 / f64::from(sample_rate)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latency_in_ms_and_frames_rounds_up() {
        assert_eq!(latency_ms(1856, 16_000, 0), 116);
        assert_eq!(latency_ms(1856, 16_000, 100), 216);
        assert_eq!(latency_ms(1600, 16_000, 0), 100);
        assert_eq!(latency_ms(5117, 44_100, 0), 117);
        assert_eq!(latency_ms(7, 0, 5), 5);
        assert_eq!(latency_frames(1856, 16_000), 4);
        assert_eq!(latency_frames(1600, 16_000), 3);
        assert_eq!(latency_frames(0, 16_000), 0);
        // The whole-frame form never asks for less audio than the sample form.
        for rate in [8_000, 11_025, 16_000, 22_050, 44_100, 48_000] {
            for samples in [0, 1, 255, 1856, 5117, 9999] {
                let l = u64::from(latency_frames(samples, rate));
                for i in 0..200 {
                    assert!(time_code(i + l, rate) >= time_code(i, rate) + samples);
                }
            }
        }
    }

    #[test]
    fn time_codes_round_down() {
        assert_eq!(time_code(0, 16000), 0);
        assert_eq!(time_code(1, 16000), 533);
        assert_eq!(time_code(3, 16000), 1600);
        assert_eq!(time_code(1, 44100), 1470);
        assert_eq!(time_code(1, 8000), 266);
        assert_eq!(time_code(2, 8000), 533);
    }

    #[test]
    fn frame_count_is_ceiling() {
        assert_eq!(frame_count(0, 16000), 0);
        assert_eq!(frame_count(1, 16000), 1);
        assert_eq!(frame_count(533, 16000), 1);
        assert_eq!(frame_count(534, 16000), 2);
        assert_eq!(frame_count(16000, 16000), 30);
        assert_eq!(frame_count(16001, 16000), 31);
        // No overflow for huge inputs.
        assert!(frame_count(u64::MAX, 8000) > u64::MAX / 8000);
        assert_eq!(time_code(u64::MAX, 48000), u64::MAX);
    }

    #[test]
    fn frame_exists_iff_time_code_below_sample_count() {
        for rate in [8000u32, 11025, 16000, 22050, 44100, 48000] {
            for n in 0..3000u64 {
                let count = frame_count(n, rate);
                if count > 0 {
                    assert!(time_code(count - 1, rate) < n);
                }
                assert!(time_code(count, rate) >= n);
            }
        }
    }
}
