//! 16 kHz mono WAV files (BEAT2 `wave16k/`), decoded with hound.
//!
//! Integer PCM of 8 to 32 bits is scaled by `2^-(bits-1)` into `[-1, 1)`; 32-bit float is
//! taken as is (64-bit float WAV is not supported by hound). No resampling happens here: the
//! official code's librosa round trip 16 kHz -> 22.05 kHz -> 16 kHz (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py#L385-L386) is
//! not reproduced.

use std::path::Path;

use super::{DataError, Result};
use crate::motion::SAMPLE_RATE;

/// Reads a 16 kHz mono WAV file into `[samples]` floats in `[-1, 1]`.
///
/// # Errors
/// [`DataError::Read`] if the file is missing, [`DataError::SampleRate`] /
/// [`DataError::Channels`] for a wrong format, [`DataError::Wav`] for a malformed or
/// truncated file or a non-finite float sample.
pub fn read_wav_16k_mono(path: impl AsRef<Path>) -> Result<Vec<f32>> {
    let path = path.as_ref();
    let file = std::fs::File::open(path).map_err(|e| DataError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let wav_err = |e: hound::Error| DataError::Wav {
        path: path.to_path_buf(),
        reason: e.to_string(),
    };
    let mut reader = hound::WavReader::new(std::io::BufReader::new(file)).map_err(wav_err)?;
    let spec = reader.spec();
    if spec.sample_rate as usize != SAMPLE_RATE {
        return Err(DataError::SampleRate {
            path: path.to_path_buf(),
            found: spec.sample_rate,
        });
    }
    if spec.channels != 1 {
        return Err(DataError::Channels {
            path: path.to_path_buf(),
            found: spec.channels,
        });
    }
    let samples: Vec<f32> = match (spec.sample_format, spec.bits_per_sample) {
        (hound::SampleFormat::Float, 32) => reader
            .samples::<f32>()
            .collect::<std::result::Result<_, _>>()
            .map_err(wav_err)?,
        (hound::SampleFormat::Int, bits @ 1..=32) => {
            let scale = 1.0 / (1u64 << (bits - 1)) as f64;
            reader
                .samples::<i32>()
                .map(|s| s.map(|s| (s as f64 * scale) as f32))
                .collect::<std::result::Result<_, _>>()
                .map_err(wav_err)?
        }
        (format, bits) => {
            return Err(DataError::Wav {
                path: path.to_path_buf(),
                reason: format!("unsupported sample format {format:?} with {bits} bits"),
            });
        }
    };
    if let Some(i) = samples.iter().position(|s| !s.is_finite()) {
        return Err(DataError::Wav {
            path: path.to_path_buf(),
            reason: format!("non-finite sample at index {i}"),
        });
    }
    Ok(samples)
}
