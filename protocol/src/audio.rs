//! Client audio: the PCM encodings a client may send and their decoder.
//!
//! A binary client message is raw little-endian PCM in the encoding negotiated by
//! `start`, interleaved when stereo (`L R L R ...`). Every message must hold a whole
//! number of *sample frames* (one sample per channel). Sample counts in this protocol
//! (`received_samples`, `total_samples`, time codes) always count sample frames at the
//! client's `sample_rate`, never individual interleaved samples.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::ProtocolError;
use crate::{MAX_CHANNELS, MAX_SAMPLE_RATE, MIN_SAMPLE_RATE};

/// Sample encoding of client audio (`start.encoding`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AudioEncoding {
    /// Signed 16-bit little-endian integers; sample value `s / 32768`.
    #[default]
    PcmS16le,
    /// IEEE-754 32-bit little-endian floats, nominally in `[-1, 1]`; must be finite.
    PcmF32le,
}

impl AudioEncoding {
    /// The wire name (`"pcm_s16le"` or `"pcm_f32le"`).
    pub const fn as_str(self) -> &'static str {
        match self {
            AudioEncoding::PcmS16le => "pcm_s16le",
            AudioEncoding::PcmF32le => "pcm_f32le",
        }
    }

    /// Bytes per sample of one channel.
    pub const fn bytes_per_sample(self) -> usize {
        match self {
            AudioEncoding::PcmS16le => 2,
            AudioEncoding::PcmF32le => 4,
        }
    }
}

impl fmt::Display for AudioEncoding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl FromStr for AudioEncoding {
    type Err = ProtocolError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "pcm_s16le" => Ok(AudioEncoding::PcmS16le),
            "pcm_f32le" => Ok(AudioEncoding::PcmF32le),
            other => Err(ProtocolError::UnsupportedEncoding {
                found: other.to_owned(),
            }),
        }
    }
}

/// The audio parameters negotiated by `start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct AudioFormat {
    /// Sample frames per second, [`MIN_SAMPLE_RATE`]`..=`[`MAX_SAMPLE_RATE`].
    pub sample_rate: u32,
    /// 1 (mono) or 2 (interleaved stereo; the server downmixes).
    pub channels: u16,
    /// Sample encoding.
    pub encoding: AudioEncoding,
}

impl AudioFormat {
    /// Mono `pcm_s16le` at `sample_rate`.
    pub const fn mono_s16(sample_rate: u32) -> Self {
        AudioFormat {
            sample_rate,
            channels: 1,
            encoding: AudioEncoding::PcmS16le,
        }
    }

    /// Checks the ranges of the sample rate and channel count.
    pub fn validate(&self) -> Result<(), ProtocolError> {
        if !(MIN_SAMPLE_RATE..=MAX_SAMPLE_RATE).contains(&self.sample_rate) {
            return Err(ProtocolError::UnsupportedSampleRate {
                found: u64::from(self.sample_rate),
            });
        }
        if !(1..=MAX_CHANNELS).contains(&self.channels) {
            return Err(ProtocolError::BadChannels {
                found: u64::from(self.channels),
            });
        }
        Ok(())
    }

    /// Bytes of one sample frame (bytes per sample × channels).
    pub const fn block_bytes(&self) -> usize {
        self.encoding.bytes_per_sample() * self.channels as usize
    }

    /// Decodes one binary message to interleaved `f32` samples (see [`decode_pcm`]).
    pub fn decode(&self, bytes: &[u8]) -> Result<Vec<f32>, ProtocolError> {
        decode_pcm(bytes, self.encoding, self.channels)
    }

    /// Decodes one binary message and downmixes it to mono.
    pub fn decode_mono(&self, bytes: &[u8]) -> Result<Vec<f32>, ProtocolError> {
        let samples = self.decode(bytes)?;
        Ok(if self.channels == 1 {
            samples
        } else {
            downmix(&samples, self.channels)
        })
    }

    /// Encodes interleaved samples in this format (the inverse of [`AudioFormat::decode`];
    /// `f32` → `s16` conversion clamps to `[-1, 1]` and rounds).
    pub fn encode(&self, samples: &[f32]) -> Vec<u8> {
        encode_pcm(samples, self.encoding)
    }
}

/// Decodes a binary audio message into interleaved `f32` samples.
///
/// * `pcm_s16le`: each sample `s` becomes `s as f32 / 32768.0` (range `[-1, 1)`).
/// * `pcm_f32le`: samples are taken as is and must be finite.
///
/// Errors: [`ProtocolError::EmptyAudio`] for an empty message,
/// [`ProtocolError::MisalignedAudio`] when the length is not a multiple of
/// `bytes_per_sample × channels`, [`ProtocolError::NonFiniteAudio`] for NaN or ±∞, and
/// [`ProtocolError::BadChannels`] for a channel count outside `1..=2`.
pub fn decode_pcm(
    bytes: &[u8],
    encoding: AudioEncoding,
    channels: u16,
) -> Result<Vec<f32>, ProtocolError> {
    if !(1..=MAX_CHANNELS).contains(&channels) {
        return Err(ProtocolError::BadChannels {
            found: u64::from(channels),
        });
    }
    if bytes.is_empty() {
        return Err(ProtocolError::EmptyAudio);
    }
    let block = encoding.bytes_per_sample() * usize::from(channels);
    if !bytes.len().is_multiple_of(block) {
        return Err(ProtocolError::MisalignedAudio {
            len: bytes.len(),
            block,
            encoding,
        });
    }
    match encoding {
        AudioEncoding::PcmS16le => Ok(bytes
            .chunks_exact(2)
            .map(|b| f32::from(i16::from_le_bytes([b[0], b[1]])) / 32768.0)
            .collect()),
        AudioEncoding::PcmF32le => bytes
            .chunks_exact(4)
            .enumerate()
            .map(|(index, b)| {
                let v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                if v.is_finite() {
                    Ok(v)
                } else {
                    Err(ProtocolError::NonFiniteAudio { index })
                }
            })
            .collect(),
    }
}

/// Encodes interleaved samples as little-endian PCM (for clients and tests).
///
/// For `pcm_s16le` each sample is clamped to `[-1, 1]`, scaled by 32767 and rounded;
/// NaN becomes 0.
pub fn encode_pcm(samples: &[f32], encoding: AudioEncoding) -> Vec<u8> {
    let mut out = Vec::with_capacity(samples.len() * encoding.bytes_per_sample());
    match encoding {
        AudioEncoding::PcmS16le => {
            for &s in samples {
                let v = if s.is_nan() {
                    0
                } else {
                    // In range after the clamp, so the cast cannot saturate unexpectedly.
                    (s.clamp(-1.0, 1.0) * 32767.0).round() as i16
                };
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        AudioEncoding::PcmF32le => {
            for &s in samples {
                out.extend_from_slice(&s.to_le_bytes());
            }
        }
    }
    out
}

/// Averages interleaved multi-channel samples into mono.
///
/// Output sample `i` is the mean of the `channels` samples of frame `i`. An incomplete
/// trailing frame is ignored; `channels == 0` yields an empty vector and
/// `channels == 1` a copy.
pub fn downmix(interleaved: &[f32], channels: u16) -> Vec<f32> {
    match channels {
        0 => Vec::new(),
        1 => interleaved.to_vec(),
        n => {
            let n = usize::from(n);
            let scale = 1.0 / n as f32;
            interleaved
                .chunks_exact(n)
                .map(|frame| frame.iter().sum::<f32>() * scale)
                .collect()
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn s16_extremes_decode_to_unit_range() {
        let bytes = [0x00, 0x80, 0xff, 0x7f, 0x00, 0x00];
        let s = decode_pcm(&bytes, AudioEncoding::PcmS16le, 1).unwrap();
        assert_eq!(s, vec![-1.0, 32767.0 / 32768.0, 0.0]);
    }

    #[test]
    fn downmix_averages_pairs() {
        assert_eq!(downmix(&[1.0, 0.0, -1.0, -0.5, 9.0], 2), vec![0.5, -0.75]);
        assert!(downmix(&[1.0], 0).is_empty());
    }
}
