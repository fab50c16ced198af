//! Whole-file audio decoding with symphonia: WAV (PCM or float), FLAC, MP3 and OGG/Vorbis at
//! any accepted rate and channel count, downmixed with the protocol's [`downmix`] and
//! resampled to 16 kHz with the websocket's [`StreamResampler`], so that the 16 kHz audio
//! (and hence the frames) equals what a websocket session streaming the same samples gets.

use std::panic::AssertUnwindSafe;

use axum::body::Bytes;
use mambatalk_protocol::downmix;
use symphonia::core::codecs::CodecParameters;
use symphonia::core::codecs::audio::AudioDecoderOptions;
use symphonia::core::errors::Error as SymphoniaError;
use symphonia::core::formats::probe::Hint;
use symphonia::core::formats::{FormatOptions, TrackType};
use symphonia::core::io::{MediaSourceStream, MediaSourceStreamOptions};
use symphonia::core::meta::MetadataOptions;

use crate::error::ApiError;
use crate::resample::StreamResampler;

/// Lowest accepted input sample rate, Hz.
pub const MIN_INPUT_RATE: u32 = 4_000;
/// Highest accepted input sample rate, Hz.
pub const MAX_INPUT_RATE: u32 = 384_000;
/// Consecutive undecodable packets tolerated before the file counts as undecodable.
const MAX_BAD_PACKETS: usize = 16;

/// Audio decoded to the model's input.
#[derive(Debug, Clone)]
pub struct DecodedAudio {
    /// The file's sample rate (the unit of time codes).
    pub sample_rate: u32,
    /// The file's channel count.
    pub channels: u16,
    /// Sample frames in the file.
    pub samples: u64,
    /// The codec's short name.
    pub codec: String,
    /// Mono 16 kHz audio: `resampled_len(samples, sample_rate)` samples.
    pub pcm_16k: Vec<f32>,
}

/// Decodes a whole audio file (WAV, FLAC, MP3, OGG/Vorbis) to mono 16 kHz, refusing files
/// longer than `max_seconds`. `hint` is a file extension or media type, if known.
///
/// Never panics: a decoder panic on a malformed file is reported as `unsupported_media`.
pub fn decode_audio(
    bytes: Bytes,
    hints: &[&str],
    max_seconds: u32,
) -> Result<DecodedAudio, ApiError> {
    match std::panic::catch_unwind(AssertUnwindSafe(|| decode_inner(bytes, hints, max_seconds))) {
        Ok(result) => result,
        Err(_) => Err(ApiError::UnsupportedMedia(
            "the audio decoder failed on this file".into(),
        )),
    }
}

fn media_error(e: &SymphoniaError) -> ApiError {
    ApiError::UnsupportedMedia(format!(
        "undecodable audio: {e} (accepted: WAV PCM 8/16/24/32-bit or float, FLAC, MP3, OGG/Vorbis)"
    ))
}

/// The opened audio track of a file: its demuxer, its decoder and the decoder's codec name.
struct Track {
    format: Box<dyn symphonia::core::formats::FormatReader>,
    decoder: Box<dyn symphonia::core::codecs::audio::AudioDecoder>,
    id: u32,
    codec: String,
}

fn decode_inner(bytes: Bytes, hints: &[&str], max_seconds: u32) -> Result<DecodedAudio, ApiError> {
    if bytes.is_empty() {
        return Err(ApiError::EmptyAudio("the request has no audio".into()));
    }
    let mut track = open_track(bytes, hints, max_seconds)?;
    let mut out = Accumulator::new(max_seconds);
    let mut bad_packets = 0usize;
    loop {
        let packet = match track.format.next_packet() {
            Ok(Some(p)) => p,
            Ok(None) | Err(SymphoniaError::ResetRequired) => break,
            Err(SymphoniaError::IoError(e)) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                break;
            }
            Err(e) => return Err(media_error(&e)),
        };
        if packet.track_id != track.id {
            continue;
        }
        let buffer = match track.decoder.decode(&packet) {
            Ok(b) => {
                bad_packets = 0;
                b
            }
            Err(SymphoniaError::DecodeError(_)) if bad_packets < MAX_BAD_PACKETS => {
                bad_packets += 1;
                continue;
            }
            Err(e) => return Err(media_error(&e)),
        };
        if buffer.frames() == 0 {
            continue;
        }
        let rate = buffer.spec().rate();
        let channels = buffer.spec().channels().count();
        buffer.copy_to_vec_interleaved(&mut out.interleaved);
        out.push(rate, channels)?;
    }
    out.finish(track.codec)
}

/// Probes the container, finds its default audio track and builds its decoder; refuses an
/// unsupported rate, and an over-long file whose container states its length.
fn open_track(bytes: Bytes, hints: &[&str], max_seconds: u32) -> Result<Track, ApiError> {
    let mut hint = Hint::new();
    for h in hints {
        if h.contains('/') {
            hint.mime_type(h);
        } else {
            hint.with_extension(h);
        }
    }
    let source = MediaSourceStream::new(
        Box::new(std::io::Cursor::new(bytes)),
        MediaSourceStreamOptions::default(),
    );
    let format = symphonia::default::get_probe()
        .probe(
            &hint,
            source,
            FormatOptions::default(),
            MetadataOptions::default(),
        )
        .map_err(|e| media_error(&e))?;
    let track = format
        .default_track(TrackType::Audio)
        .ok_or_else(|| ApiError::UnsupportedMedia("the file has no audio track".into()))?;
    let id = track.id;
    let Some(CodecParameters::Audio(params)) = track.codec_params.clone() else {
        return Err(ApiError::UnsupportedMedia(
            "the audio track has no codec parameters".into(),
        ));
    };
    // A sample rate outside the accepted range is unsupported media, whatever the length.
    if let Some(rate) = params.sample_rate {
        check_rate(rate)?;
    }
    // Refuse an over-long file before decoding it when the container states its length.
    if let (Some(frames), Some(rate)) = (track.num_frames, params.sample_rate)
        && rate > 0
        && frames > u64::from(max_seconds) * u64::from(rate)
    {
        return Err(too_long(frames, rate, max_seconds));
    }
    let decoder = symphonia::default::get_codecs()
        .make_audio_decoder(&params, &AudioDecoderOptions::default())
        .map_err(|e| media_error(&e))?;
    let codec = decoder.codec_info().short_name.to_owned();
    Ok(Track {
        format,
        decoder,
        id,
        codec,
    })
}

/// `unsupported_media` for a rate outside [`MIN_INPUT_RATE`]`..=`[`MAX_INPUT_RATE`].
fn check_rate(rate: u32) -> Result<(), ApiError> {
    if (MIN_INPUT_RATE..=MAX_INPUT_RATE).contains(&rate) {
        Ok(())
    } else {
        Err(ApiError::UnsupportedMedia(format!(
            "unsupported sample rate {rate} Hz (accepted: {MIN_INPUT_RATE}..={MAX_INPUT_RATE})"
        )))
    }
}

/// Decoded buffers turned into mono 16 kHz audio, with the checks on the way: one rate and
/// channel count for the whole stream, finite samples, at most `max_seconds`.
struct Accumulator {
    max_seconds: u32,
    /// The stream's rate (Hz) and channel count, from its first non-empty buffer.
    spec: Option<(u32, usize)>,
    resampler: Option<StreamResampler>,
    /// The current buffer, interleaved (filled by the caller before [`Accumulator::push`]).
    interleaved: Vec<f32>,
    /// Sample frames so far, at the file's rate.
    samples: u64,
    pcm_16k: Vec<f32>,
}

impl Accumulator {
    fn new(max_seconds: u32) -> Self {
        Accumulator {
            max_seconds,
            spec: None,
            resampler: None,
            interleaved: Vec::new(),
            samples: 0,
            pcm_16k: Vec::new(),
        }
    }

    /// Adds the buffer in `interleaved` (`channels` channels at `rate` Hz).
    fn push(&mut self, rate: u32, channels: usize) -> Result<(), ApiError> {
        match self.spec {
            None => {
                check_rate(rate)?;
                if channels == 0 || u16::try_from(channels).is_err() {
                    return Err(ApiError::UnsupportedMedia(format!(
                        "unsupported channel count {channels}"
                    )));
                }
                self.spec = Some((rate, channels));
                self.resampler = Some(
                    StreamResampler::new(rate)
                        .map_err(|e| ApiError::UnsupportedMedia(e.to_string()))?,
                );
            }
            Some((r, c)) if r != rate || c != channels => {
                return Err(ApiError::UnsupportedMedia(format!(
                    "the stream changes from {r} Hz × {c} channels to {rate} Hz × {channels} channels"
                )));
            }
            Some(_) => {}
        }
        let mono = downmix(&self.interleaved, u16::try_from(channels).unwrap_or(1));
        if let Some(i) = mono.iter().position(|v| !v.is_finite()) {
            return Err(ApiError::NonFiniteAudio(format!(
                "sample {} of the file is not finite",
                self.samples + i as u64
            )));
        }
        self.samples += mono.len() as u64;
        if self.samples > u64::from(self.max_seconds) * u64::from(rate) {
            return Err(too_long(self.samples, rate, self.max_seconds));
        }
        if let Some(r) = self.resampler.as_mut() {
            self.pcm_16k.extend(
                r.process(&mono)
                    .map_err(|e| ApiError::Internal(e.to_string()))?,
            );
        }
        Ok(())
    }

    /// Flushes the resampler; `empty_audio` if no buffer had samples.
    fn finish(mut self, codec: String) -> Result<DecodedAudio, ApiError> {
        let (Some((sample_rate, channels)), Some(mut resampler)) = (self.spec, self.resampler)
        else {
            return Err(ApiError::EmptyAudio("the file has no audio samples".into()));
        };
        self.pcm_16k.extend(
            resampler
                .flush()
                .map_err(|e| ApiError::Internal(e.to_string()))?,
        );
        Ok(DecodedAudio {
            sample_rate,
            channels: u16::try_from(channels).unwrap_or(u16::MAX),
            samples: self.samples,
            codec,
            pcm_16k: self.pcm_16k,
        })
    }
}

fn too_long(samples: u64, rate: u32, max_seconds: u32) -> ApiError {
    ApiError::AudioTooLong(format!(
        "the audio is longer than the limit of {max_seconds} s ({}{:.1} s)",
        if samples > u64::from(max_seconds) * u64::from(rate) {
            "at least "
        } else {
            ""
        },
        samples as f64 / f64::from(rate)
    ))
}
