//! Per-session streaming resampler: any client rate `8000..=48000` Hz to the model's 16 kHz.
//!
//! [`StreamResampler`] wraps one rubato `Fft` resampler (`FixedSync::Input`, ~10 ms chunks)
//! behind a FIFO, so its output depends only on the concatenated input, never on how the
//! client split it into messages. The resampler's delay is trimmed, and [`StreamResampler::flush`]
//! pads with silence so that a stream of `n` input frames yields exactly
//! [`resampled_len`]`(n, rate)` output samples. 16 kHz input passes through untouched.

use rubato::audioadapter_buffers::direct::InterleavedSlice;
use rubato::{Fft, FixedSync, Indexing, Resampler};

use crate::error::ServerError;

/// The model's sample rate.
pub const MODEL_RATE: u32 = 16_000;

/// Output samples of a stream of `input_frames` frames at `rate`: `ceil(n × 16000 / rate)`.
///
/// Rounding up guarantees that the model, which emits `ceil(m × 30 / 16000)` frames for `m`
/// samples, produces at least the protocol's `frame_count(n, rate)` frames.
pub fn resampled_len(input_frames: u64, rate: u32) -> u64 {
    if rate == 0 {
        return 0;
    }
    (input_frames * u64::from(MODEL_RATE)).div_ceil(u64::from(rate))
}

/// Input frames per resampler call at `rate`: about 10 ms, rounded up to a whole number of
/// the FFT resampler's blocks (`rate / gcd(rate, 16000)` frames), so that every call turns
/// its input into the same number of output samples and none is held back between calls.
/// 80 at 8 kHz, 441 at 22.05 and 44.1 kHz, 480 at 48 kHz; a rate sharing no factor with
/// 16000 gets one-second blocks.
pub fn chunk_frames(rate: u32) -> usize {
    let (mut a, mut b) = (rate as usize, MODEL_RATE as usize);
    while b != 0 {
        (a, b) = (b, a % b);
    }
    let block = (rate as usize / a.max(1)).max(1);
    (rate as usize / 100).max(1).div_ceil(block) * block
}

/// A streaming mono resampler to 16 kHz.
pub struct StreamResampler {
    rate: u32,
    inner: Option<Box<Fft<f32>>>,
    fifo: Vec<f32>,
    scratch: Vec<f32>,
    fed: u64,
    emitted: u64,
    skip: usize,
    flushed: bool,
}

impl std::fmt::Debug for StreamResampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StreamResampler")
            .field("rate", &self.rate)
            .field("fed", &self.fed)
            .field("emitted", &self.emitted)
            .finish()
    }
}

impl StreamResampler {
    /// A resampler from `rate` Hz (passthrough at 16 kHz).
    pub fn new(rate: u32) -> Result<Self, ServerError> {
        let inner = if rate == MODEL_RATE {
            None
        } else {
            let chunk = chunk_frames(rate);
            let fft = Fft::<f32>::new(
                rate as usize,
                MODEL_RATE as usize,
                chunk,
                1,
                FixedSync::Input,
            )
            .map_err(|e| ServerError::Resampler(format!("{rate} Hz: {e}")))?;
            Some(Box::new(fft))
        };
        let skip = inner.as_ref().map_or(0, |r| r.output_delay());
        Ok(StreamResampler {
            rate,
            inner,
            fifo: Vec::new(),
            scratch: Vec::new(),
            fed: 0,
            emitted: 0,
            skip,
            flushed: false,
        })
    }

    /// The input rate.
    pub fn rate(&self) -> u32 {
        self.rate
    }

    /// Output samples (16 kHz) by which the resampler delays audio: its filter delay plus
    /// one call's output (0 at 16 kHz).
    pub fn latency_samples(&self) -> u64 {
        self.inner
            .as_ref()
            .map_or(0, |r| (r.output_delay() + r.output_frames_next()) as u64)
    }

    /// The look-ahead of a session at this resampler's input rate, in input samples, for a
    /// model that needs `model_samples` 16 kHz samples past a frame's instant
    /// (PROTOCOL §8.3): frame `i` is emitted at the latest once
    /// `time_code(i) + session_latency(model_samples)` input samples have arrived. At 16 kHz
    /// this is `model_samples` itself, and exact.
    ///
    /// Otherwise the resampler hands on its output a whole call at a time, `delay` samples
    /// late: after `n` inputs it has emitted at least `(n / C − 1)·C_out − delay` samples
    /// (`C` = [`chunk_frames`] inputs and `C_out = C·16000/rate` outputs per call). The frame needs
    /// `frame_centre(i) + model_samples`, and `time_code(i)·16000/rate` falls short of
    /// `frame_centre(i)` by less than `16000/rate`, so
    /// `ceil((model_samples + delay + C_out)·rate/16000) + 1` inputs past the time code
    /// are enough.
    pub fn session_latency(&self, model_samples: u64) -> u64 {
        if self.inner.is_none() {
            return model_samples;
        }
        let rate = u64::from(self.rate);
        ((model_samples + self.latency_samples()) * rate).div_ceil(u64::from(MODEL_RATE)) + 1
    }

    /// Input frames received.
    pub fn fed(&self) -> u64 {
        self.fed
    }

    /// Output samples returned so far.
    pub fn emitted(&self) -> u64 {
        self.emitted
    }

    /// Resamples a chunk of mono input; returns the 16 kHz samples that became available.
    pub fn process(&mut self, input: &[f32]) -> Result<Vec<f32>, ServerError> {
        if self.flushed {
            return Err(ServerError::Resampler("audio after flush".into()));
        }
        self.fed += input.len() as u64;
        if self.inner.is_none() {
            self.emitted += input.len() as u64;
            return Ok(input.to_vec());
        }
        self.fifo.extend_from_slice(input);
        let mut out = Vec::new();
        let mut consumed = 0;
        while let Some(r) = self.inner.as_deref_mut() {
            let need = r.input_frames_next();
            if self.fifo.len() - consumed < need {
                break;
            }
            let chunk = &self.fifo[consumed..consumed + need];
            let (nin, produced) = run(r, chunk, need, &mut self.scratch)?;
            let produced = produced.len();
            consumed += nin.max(1).min(need);
            self.push(produced, &mut out);
        }
        self.fifo.drain(..consumed);
        Ok(out)
    }

    /// Ends the stream: flushes the resampler with silence so that exactly
    /// [`resampled_len`]`(fed, rate)` samples have been returned in total.
    pub fn flush(&mut self) -> Result<Vec<f32>, ServerError> {
        if self.flushed {
            return Ok(Vec::new());
        }
        self.flushed = true;
        let target = resampled_len(self.fed, self.rate);
        let mut out = Vec::new();
        let mut rounds = 0;
        while self.emitted + (out.len() as u64) < target {
            let Some(r) = self.inner.as_deref_mut() else {
                break;
            };
            let need = r.input_frames_next();
            let avail = self.fifo.len().min(need);
            let mut chunk = self.fifo[..avail].to_vec();
            chunk.resize(need, 0.0);
            self.fifo.drain(..avail);
            let (_, produced) = run(r, &chunk, avail, &mut self.scratch)?;
            let produced = produced.to_vec();
            self.push_vec(&produced, &mut out);
            rounds += 1;
            if rounds > 1000 {
                return Err(ServerError::Resampler("flush did not converge".into()));
            }
        }
        let have = self.emitted + out.len() as u64;
        if have > target {
            let excess = (have - target) as usize;
            out.truncate(out.len().saturating_sub(excess));
        }
        self.emitted += out.len() as u64;
        Ok(out)
    }

    /// Appends resampler output (dropping the initial delay) during streaming.
    fn push(&mut self, produced: usize, out: &mut Vec<f32>) {
        let data = &self.scratch[..produced];
        let s = self.skip.min(data.len());
        self.skip -= s;
        out.extend_from_slice(&data[s..]);
        self.emitted += (data.len() - s) as u64;
    }

    /// Appends flush output (dropping the initial delay); `emitted` is updated by the caller.
    fn push_vec(&mut self, data: &[f32], out: &mut Vec<f32>) {
        let s = self.skip.min(data.len());
        self.skip -= s;
        out.extend_from_slice(&data[s..]);
    }
}

/// One resampler call on `chunk` (`valid` frames of it are real input, the rest silence).
/// Returns the frames consumed and a view of the produced frames in `scratch`.
fn run<'s>(
    r: &mut Fft<f32>,
    chunk: &[f32],
    valid: usize,
    scratch: &'s mut Vec<f32>,
) -> Result<(usize, &'s [f32]), ServerError> {
    let err = |e: &dyn std::fmt::Display| ServerError::Resampler(e.to_string());
    let frames = chunk.len();
    let max = r.output_frames_max();
    scratch.resize(max, 0.0);
    let input = InterleavedSlice::new(chunk, 1, frames).map_err(|e| err(&e))?;
    let mut output =
        InterleavedSlice::new_mut(scratch.as_mut_slice(), 1, max).map_err(|e| err(&e))?;
    let indexing = Indexing::new().partial_len(valid);
    let (nin, nout) = r
        .process_into_buffer(
            &input,
            &mut output,
            if valid < frames {
                Some(&indexing)
            } else {
                None
            },
        )
        .map_err(|e| err(&e))?;
    Ok((nin, &scratch[..nout]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lengths_are_exact_for_any_chunking() -> Result<(), ServerError> {
        for rate in [
            8_000u32, 8_001, 11_025, 22_050, 44_099, 44_100, 48_000, 16_000,
        ] {
            let n = rate as usize + 123;
            let input: Vec<f32> = (0..n).map(|i| (i as f32 * 0.01).sin() * 0.5).collect();
            let mut whole = StreamResampler::new(rate)?;
            let mut a = whole.process(&input)?;
            a.extend(whole.flush()?);
            let mut pieces = StreamResampler::new(rate)?;
            let mut b = Vec::new();
            for c in input.chunks(997) {
                b.extend(pieces.process(c)?);
            }
            b.extend(pieces.flush()?);
            assert_eq!(a.len() as u64, resampled_len(n as u64, rate), "rate {rate}");
            assert_eq!(a, b, "rate {rate}");
        }
        Ok(())
    }
}
