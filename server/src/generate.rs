//! `POST /v1/generate`: motion for a whole audio file, as JSON, NDJSON, a BEAT2 `.npz` or a
//! BVH (normative description: `docs/PROTOCOL.md`, section "HTTP: `POST /v1/generate`").
//!
//! A request is handled in four steps:
//!
//! 1. **Checks before the body** (origin, token, shutdown, `Content-Length`, query
//!    parameters). A refusal drains the unread body first (bounded), so the client reads the
//!    JSON error instead of a connection reset.
//! 2. **Body**: read up to `max_body_bytes`; either the raw audio file (parameters in the
//!    query) or `multipart/form-data` with the parts `audio`, `words` or `textgrid`, and any
//!    parameter as a text part.
//! 3. **Decode** (symphonia, on tokio's blocking pool, inside a job slot: `max_jobs`, else
//!    429): any sample rate and channel count, downmixed to mono with the protocol's
//!    [`downmix`] and resampled with the websocket's [`StreamResampler`], so the 16 kHz audio
//!    and hence the frames equal what a websocket session streaming the same samples gets.
//! 4. **Inference** (blocking pool): one [`StreamSession`] fed the whole file (words first),
//!    then `finish()`, truncated to the protocol's `frame_count(samples, sample_rate)`; then
//!    the frames are encoded in the requested format ([`crate::export`] for npz and BVH).
//!    With NDJSON, batches and progress lines are sent while the session runs.

use std::convert::Infallible;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use axum::Router;
use axum::body::{Body, Bytes};
use axum::extract::{DefaultBodyLimit, Extension, FromRequest, Multipart, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use futures_util::StreamExt;
use mambatalk_model::data::textgrid::{TextGrid, TierKind};
use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::stream::session::{
    Frame, SessionConfig, StreamModel, StreamSession, Word as ModelWord,
};
use mambatalk_protocol::{
    ChannelGroup, ChannelSet, ClientMessage, FrameBatch, FrameLayout, MAX_INTENSITY,
    MAX_SPEAKER_ID, MotionFrame, QUATERNION_ORDER, RotationFormat, Word, downmix, frame_count,
};
use serde::Serialize;
use serde_json::json;
use symphonia::core::codecs::CodecParameters;
use symphonia::core::codecs::audio::AudioDecoderOptions;
use symphonia::core::errors::Error as SymphoniaError;
use symphonia::core::formats::probe::Hint;
use symphonia::core::formats::{FormatOptions, TrackType};
use symphonia::core::io::{MediaSourceStream, MediaSourceStreamOptions};
use symphonia::core::meta::MetadataOptions;
use thiserror::Error;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tracing::{Instrument, Span, info, info_span, warn};

use crate::AppState;
use crate::export;
use crate::http::{bearer_token, check_token, origin_allowed};
use crate::metrics as m;
use crate::resample::{MODEL_RATE, StreamResampler};

/// Path of the endpoint.
pub const GENERATE_PATH: &str = "/v1/generate";
/// Lowest accepted input sample rate, Hz.
pub const MIN_INPUT_RATE: u32 = 4_000;
/// Highest accepted input sample rate, Hz.
pub const MAX_INPUT_RATE: u32 = 384_000;
/// Media type of the streamed (NDJSON) response.
pub const NDJSON: &str = "application/x-ndjson";
/// 16 kHz samples fed to the session between two NDJSON progress lines (1 s of audio).
const CHUNK_SAMPLES: usize = MODEL_RATE as usize;
/// Most frames per NDJSON `frames` line (as the websocket's batches).
const MAX_BATCH: usize = 300;
/// Most bytes of an unread body drained before a refusal is sent.
const DRAIN_MAX_BYTES: u64 = 256 << 20;
/// Longest time spent draining an unread body before a refusal is sent.
const DRAIN_MAX_TIME: Duration = Duration::from_secs(10);
/// Consecutive undecodable packets tolerated before the file counts as undecodable.
const MAX_BAD_PACKETS: usize = 16;

/// The job slots (`max_jobs`), shared by the requests of one server.
#[derive(Clone)]
struct Jobs(Arc<Semaphore>);

/// The route `POST /v1/generate` with its job slots (merged into [`crate::http::router`]).
///
/// axum's own body limit is off on this route: [`generate`] enforces `max_body_bytes` itself
/// so that every refusal is a JSON 413.
pub fn routes(state: &AppState) -> Router<AppState> {
    m::describe_generate();
    let jobs = Jobs(Arc::new(Semaphore::new(state.config.max_jobs.max(1))));
    Router::new()
        .route(GENERATE_PATH, post(generate).fallback(wrong_method))
        .layer(Extension(jobs))
        .layer(DefaultBodyLimit::disable())
}

/// Any method but POST on the generate path: 405 with a JSON body and `Allow: POST`.
async fn wrong_method(method: axum::http::Method) -> ApiError {
    record("method_not_allowed");
    ApiError::MethodNotAllowed(format!(
        "{method} is not allowed on {GENERATE_PATH}: use POST"
    ))
}

/// A refusal or failure of a request: an HTTP status and a JSON body
/// `{"error":{"code":..,"message":..}}`.
#[derive(Debug, Error)]
pub enum ApiError {
    /// An unknown, repeated or invalid parameter (400 `bad_parameter`).
    #[error("{0}")]
    BadParameter(String),
    /// A body that is not valid `multipart/form-data`, or an unknown or repeated part (400 `bad_multipart`).
    #[error("{0}")]
    BadMultipart(String),
    /// A `words` part that does not parse or has invalid timings (400 `bad_words`).
    #[error("{0}")]
    BadWords(String),
    /// A `textgrid` part that does not parse or has no words tier (400 `bad_textgrid`).
    #[error("{0}")]
    BadTextGrid(String),
    /// `model` names a model this server does not serve (400 `unknown_model`).
    #[error("{0}")]
    UnknownModel(String),
    /// No audio, or a file without samples (400 `empty_audio`).
    #[error("{0}")]
    EmptyAudio(String),
    /// NaN or infinite samples in a float file (400 `non_finite_audio`).
    #[error("{0}")]
    NonFiniteAudio(String),
    /// Missing or wrong bearer token (401 `unauthorized`).
    #[error("{0}")]
    Unauthorized(String),
    /// `Origin` not in the allow-list (403 `forbidden_origin`).
    #[error("{0}")]
    ForbiddenOrigin(String),
    /// Body larger than `max_body_bytes` (413 `body_too_large`).
    #[error("{0}")]
    BodyTooLarge(String),
    /// Audio longer than `max_audio_seconds` (413 `audio_too_long`).
    #[error("{0}")]
    AudioTooLong(String),
    /// Not a decodable WAV, FLAC, MP3 or OGG/Vorbis file, or an unsupported rate (415 `unsupported_media`).
    #[error("{0}")]
    UnsupportedMedia(String),
    /// Every job slot is taken (429 `busy`).
    #[error("{0}")]
    Busy(String),
    /// The server is shutting down (503 `shutting_down`).
    #[error("{0}")]
    ShuttingDown(String),
    /// A server-side failure (500 `internal`).
    #[error("{0}")]
    Internal(String),
    /// A method other than POST (405 `method_not_allowed`, `Allow: POST`).
    #[error("{0}")]
    MethodNotAllowed(String),
}

impl ApiError {
    /// The error code of the JSON body (and of the metrics).
    pub fn code(&self) -> &'static str {
        match self {
            ApiError::BadParameter(_) => "bad_parameter",
            ApiError::BadMultipart(_) => "bad_multipart",
            ApiError::BadWords(_) => "bad_words",
            ApiError::BadTextGrid(_) => "bad_textgrid",
            ApiError::UnknownModel(_) => "unknown_model",
            ApiError::EmptyAudio(_) => "empty_audio",
            ApiError::NonFiniteAudio(_) => "non_finite_audio",
            ApiError::Unauthorized(_) => "unauthorized",
            ApiError::ForbiddenOrigin(_) => "forbidden_origin",
            ApiError::BodyTooLarge(_) => "body_too_large",
            ApiError::AudioTooLong(_) => "audio_too_long",
            ApiError::UnsupportedMedia(_) => "unsupported_media",
            ApiError::Busy(_) => "busy",
            ApiError::ShuttingDown(_) => "shutting_down",
            ApiError::Internal(_) => "internal",
            ApiError::MethodNotAllowed(_) => "method_not_allowed",
        }
    }

    /// The HTTP status.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadParameter(_)
            | ApiError::BadMultipart(_)
            | ApiError::BadWords(_)
            | ApiError::BadTextGrid(_)
            | ApiError::UnknownModel(_)
            | ApiError::EmptyAudio(_)
            | ApiError::NonFiniteAudio(_) => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized(_) => StatusCode::UNAUTHORIZED,
            ApiError::ForbiddenOrigin(_) => StatusCode::FORBIDDEN,
            ApiError::BodyTooLarge(_) | ApiError::AudioTooLong(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMedia(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Busy(_) => StatusCode::TOO_MANY_REQUESTS,
            ApiError::ShuttingDown(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
            ApiError::MethodNotAllowed(_) => StatusCode::METHOD_NOT_ALLOWED,
        }
    }

    /// The JSON error object `{"error":{"code":..,"message":..}}`.
    pub fn to_json(&self) -> serde_json::Value {
        json!({"error": {"code": self.code(), "message": self.to_string()}})
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut response = (self.status(), axum::Json(self.to_json())).into_response();
        let headers = response.headers_mut();
        match self {
            ApiError::Unauthorized(_) => {
                headers.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            ApiError::Busy(_) | ApiError::ShuttingDown(_) => {
                headers.insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
            }
            ApiError::BodyTooLarge(_) => {
                headers.insert(header::CONNECTION, HeaderValue::from_static("close"));
            }
            ApiError::MethodNotAllowed(_) => {
                headers.insert(header::ALLOW, HeaderValue::from_static("POST"));
            }
            _ => {}
        }
        response
    }
}

/// Counts a request's outcome (`ok`, `cancelled` or an error code).
fn record(outcome: &'static str) {
    metrics::counter!(m::GENERATE_REQUESTS, "outcome" => outcome).increment(1);
    if outcome != "ok" {
        m::rejected(outcome);
    }
}

/// The file format of the response.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ExportFormat {
    /// One JSON object (or NDJSON lines) with the frames as websocket `frames` batches.
    #[default]
    Json,
    /// BEAT2-layout `.npz`.
    Npz,
    /// BVH of the SMPL-X skeleton.
    Bvh,
}

impl ExportFormat {
    fn parse(value: &str) -> Result<Self, ApiError> {
        match value {
            "json" => Ok(ExportFormat::Json),
            "npz" => Ok(ExportFormat::Npz),
            "bvh" => Ok(ExportFormat::Bvh),
            other => Err(ApiError::BadParameter(format!(
                "invalid parameter `format`: {other:?} (expected \"json\", \"npz\" or \"bvh\")"
            ))),
        }
    }

    fn as_str(self) -> &'static str {
        match self {
            ExportFormat::Json => "json",
            ExportFormat::Npz => "npz",
            ExportFormat::Bvh => "bvh",
        }
    }
}

/// Every parameter name, in documentation order.
const PARAMETERS: [&str; 13] = [
    "format",
    "stream",
    "speaker",
    "intensity",
    "model",
    "rotation",
    "quaternion_order",
    "body",
    "hands",
    "face",
    "trans",
    "contacts",
    "joint_positions",
];

/// The parameters of a request (query string, and text parts of a multipart body).
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    /// Response format.
    pub format: ExportFormat,
    /// NDJSON streaming (`stream=true` or `Accept: application/x-ndjson`); json only.
    pub stream: Option<bool>,
    /// Speaker id.
    pub speaker: u32,
    /// Motion intensity.
    pub intensity: f32,
    /// Requested model id, if any.
    pub model: Option<String>,
    /// Rotation encoding of the JSON frames.
    pub rotation: RotationFormat,
    /// Channel groups of the JSON frames.
    pub channels: ChannelSet,
    /// Whether a JSON-only option (rotation, channel groups) was given.
    json_options: bool,
}

impl Default for Params {
    fn default() -> Self {
        Params {
            format: ExportFormat::Json,
            stream: None,
            speaker: 0,
            intensity: 1.0,
            model: None,
            rotation: RotationFormat::default(),
            channels: ChannelSet::default(),
            json_options: false,
        }
    }
}

fn parse_bool(key: &str, value: &str) -> Result<bool, ApiError> {
    match value {
        "true" | "1" => Ok(true),
        "false" | "0" => Ok(false),
        other => Err(ApiError::BadParameter(format!(
            "invalid parameter `{key}`: {other:?} (expected true or false)"
        ))),
    }
}

impl Params {
    /// Parses `(name, value)` pairs; every name at most once, unknown names refused.
    pub fn parse(pairs: &[(String, String)]) -> Result<Self, ApiError> {
        let mut p = Params::default();
        let mut seen: Vec<&str> = Vec::new();
        for (key, value) in pairs {
            let Some(&name) = PARAMETERS.iter().find(|n| **n == key.as_str()) else {
                return Err(ApiError::BadParameter(format!(
                    "unknown parameter `{key}` (known: {})",
                    PARAMETERS.join(", ")
                )));
            };
            if seen.contains(&name) {
                return Err(ApiError::BadParameter(format!(
                    "parameter `{name}` given more than once"
                )));
            }
            seen.push(name);
            let value = value.trim();
            let bad = |reason: String| {
                ApiError::BadParameter(format!("invalid parameter `{name}`: {reason}"))
            };
            match name {
                "format" => p.format = ExportFormat::parse(value)?,
                "stream" => p.stream = Some(parse_bool(name, value)?),
                "speaker" => {
                    p.speaker = value
                        .parse::<u32>()
                        .ok()
                        .filter(|s| *s <= MAX_SPEAKER_ID)
                        .ok_or_else(|| bad(format!("{value:?} is not a speaker id 0..={MAX_SPEAKER_ID} (this server knows no speaker names)")))?;
                }
                "intensity" => {
                    p.intensity = value
                        .parse::<f32>()
                        .ok()
                        .filter(|v| v.is_finite() && (0.0..=MAX_INTENSITY).contains(v))
                        .ok_or_else(|| {
                            bad(format!(
                                "{value:?} is not a number in 0.0..={MAX_INTENSITY}"
                            ))
                        })?;
                }
                "model" => {
                    if value.is_empty() {
                        return Err(bad("empty model id".into()));
                    }
                    p.model = Some(value.to_owned());
                }
                "rotation" => {
                    p.rotation = value
                        .parse::<RotationFormat>()
                        .map_err(|e| bad(e.to_string()))?;
                    p.json_options = true;
                }
                "quaternion_order" => {
                    if value != QUATERNION_ORDER {
                        return Err(bad(format!(
                            "only {QUATERNION_ORDER:?} is supported, got {value:?}"
                        )));
                    }
                    p.json_options = true;
                }
                group => {
                    let g = ChannelGroup::from_name(group).ok_or_else(|| {
                        ApiError::Internal(format!("unhandled parameter {group}"))
                    })?;
                    p.channels.set(g, parse_bool(name, value)?);
                    p.json_options = true;
                }
            }
        }
        if p.channels.is_empty() {
            return Err(ApiError::BadParameter("at least one channel group (body, hands, face, trans, contacts, joint_positions) must be enabled".into()));
        }
        if p.format != ExportFormat::Json {
            if p.json_options {
                return Err(ApiError::BadParameter(format!(
                    "rotation, quaternion_order and the channel groups apply to format=json only (format={})",
                    p.format.as_str()
                )));
            }
            if p.stream == Some(true) {
                return Err(ApiError::BadParameter(format!(
                    "stream=true applies to format=json only (format={})",
                    p.format.as_str()
                )));
            }
        }
        Ok(p)
    }

    /// The frame layout of the JSON frames.
    pub fn layout(&self) -> FrameLayout {
        FrameLayout::new(self.channels, self.rotation)
    }
}

/// Normalises a `words` part into words: our `[{word,start,end}]` array, any object shape of a
/// websocket `words` message (`words`, `alignment`, `speech_marks`, `word_boundaries`, with
/// `offset` / `end_time`), or raw JSON-lines speech marks.
pub fn parse_words_part(text: &str) -> Result<Vec<Word>, ApiError> {
    let bad = |e: &dyn std::fmt::Display| ApiError::BadWords(format!("invalid `words`: {e}"));
    let message = match serde_json::from_str::<serde_json::Value>(text) {
        Ok(serde_json::Value::Array(words)) => json!({"type": "words", "words": words}),
        Ok(serde_json::Value::Object(mut object)) => {
            object.insert("type".into(), json!("words"));
            serde_json::Value::Object(object)
        }
        Ok(_) => {
            return Err(bad(
                &"expected a JSON array of words, a JSON object or JSON-lines speech marks",
            ));
        }
        // Several JSON objects, one per line: speech marks as TTS engines write them.
        Err(e) if text.lines().filter(|l| !l.trim().is_empty()).count() > 1 => {
            let lines_ok = text
                .lines()
                .filter(|l| !l.trim().is_empty())
                .all(|l| serde_json::from_str::<serde_json::Value>(l).is_ok());
            if !lines_ok {
                return Err(bad(&e));
            }
            json!({"type": "words", "speech_marks": text})
        }
        Err(e) => return Err(bad(&e)),
    };
    match ClientMessage::from_json(&message.to_string()) {
        Ok(ClientMessage::Words(words)) => Ok(words),
        Ok(other) => Err(ApiError::Internal(format!(
            "words normalised to a `{}` message",
            other.type_name()
        ))),
        Err(e) => Err(bad(&e)),
    }
}

/// Words of a Praat TextGrid: the interval tier named `words` (or `word`, any case), else the
/// first interval tier; empty (silence) intervals are skipped.
pub fn parse_textgrid_part(bytes: &[u8]) -> Result<Vec<Word>, ApiError> {
    let grid = TextGrid::parse_bytes(bytes)
        .map_err(|e| ApiError::BadTextGrid(format!("invalid `textgrid`: {e}")))?;
    let intervals = |t: &&mambatalk_model::data::textgrid::Tier| t.kind == TierKind::Interval;
    let tier = grid
        .tiers
        .iter()
        .filter(intervals)
        .find(|t| {
            t.name.trim().eq_ignore_ascii_case("words")
                || t.name.trim().eq_ignore_ascii_case("word")
        })
        .or_else(|| grid.tiers.iter().find(intervals))
        .ok_or_else(|| ApiError::BadTextGrid("invalid `textgrid`: no interval tier".into()))?;
    tier.intervals
        .iter()
        .enumerate()
        .filter(|(_, iv)| !iv.text.trim().is_empty())
        .map(|(i, iv)| {
            let w = Word {
                word: iv.text.trim().to_owned(),
                start: iv.xmin,
                end: iv.xmax,
            };
            w.validate(&format!("tier {:?} interval {}", tier.name, i + 1))
                .map(|()| w)
                .map_err(|e| ApiError::BadTextGrid(format!("invalid `textgrid`: {e}")))
        })
        .collect()
}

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

fn decode_inner(bytes: Bytes, hints: &[&str], max_seconds: u32) -> Result<DecodedAudio, ApiError> {
    if bytes.is_empty() {
        return Err(ApiError::EmptyAudio("the request has no audio".into()));
    }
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
    let mut format = symphonia::default::get_probe()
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
    let track_id = track.id;
    let Some(CodecParameters::Audio(params)) = track.codec_params.clone() else {
        return Err(ApiError::UnsupportedMedia(
            "the audio track has no codec parameters".into(),
        ));
    };
    // A sample rate outside the accepted range is unsupported media, whatever the length.
    if let Some(rate) = params.sample_rate
        && !(MIN_INPUT_RATE..=MAX_INPUT_RATE).contains(&rate)
    {
        return Err(ApiError::UnsupportedMedia(format!(
            "unsupported sample rate {rate} Hz (accepted: {MIN_INPUT_RATE}..={MAX_INPUT_RATE})"
        )));
    }
    // Refuse an over-long file before decoding it when the container states its length.
    if let (Some(frames), Some(rate)) = (track.num_frames, params.sample_rate)
        && rate > 0
        && frames > u64::from(max_seconds) * u64::from(rate)
    {
        return Err(too_long(frames, rate, max_seconds));
    }
    let mut decoder = symphonia::default::get_codecs()
        .make_audio_decoder(&params, &AudioDecoderOptions::default())
        .map_err(|e| media_error(&e))?;
    let codec = decoder.codec_info().short_name.to_owned();

    let mut spec: Option<(u32, usize)> = None;
    let mut resampler: Option<StreamResampler> = None;
    let mut pcm_16k = Vec::new();
    let mut samples: u64 = 0;
    let mut interleaved: Vec<f32> = Vec::new();
    let mut bad_packets = 0usize;
    loop {
        let packet = match format.next_packet() {
            Ok(Some(p)) => p,
            Ok(None) | Err(SymphoniaError::ResetRequired) => break,
            Err(SymphoniaError::IoError(e)) if e.kind() == std::io::ErrorKind::UnexpectedEof => {
                break;
            }
            Err(e) => return Err(media_error(&e)),
        };
        if packet.track_id != track_id {
            continue;
        }
        let buffer = match decoder.decode(&packet) {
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
        match spec {
            None => {
                if !(MIN_INPUT_RATE..=MAX_INPUT_RATE).contains(&rate) {
                    return Err(ApiError::UnsupportedMedia(format!(
                        "unsupported sample rate {rate} Hz (accepted: {MIN_INPUT_RATE}..={MAX_INPUT_RATE})"
                    )));
                }
                if channels == 0 || u16::try_from(channels).is_err() {
                    return Err(ApiError::UnsupportedMedia(format!(
                        "unsupported channel count {channels}"
                    )));
                }
                spec = Some((rate, channels));
                resampler = Some(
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
        buffer.copy_to_vec_interleaved(&mut interleaved);
        let mono = downmix(&interleaved, u16::try_from(channels).unwrap_or(1));
        if let Some(i) = mono.iter().position(|v| !v.is_finite()) {
            return Err(ApiError::NonFiniteAudio(format!(
                "sample {} of the file is not finite",
                samples + i as u64
            )));
        }
        samples += mono.len() as u64;
        if samples > u64::from(max_seconds) * u64::from(rate) {
            return Err(too_long(samples, rate, max_seconds));
        }
        if let Some(r) = resampler.as_mut() {
            pcm_16k.extend(
                r.process(&mono)
                    .map_err(|e| ApiError::Internal(e.to_string()))?,
            );
        }
    }
    let (Some((sample_rate, channels)), Some(mut resampler)) = (spec, resampler) else {
        return Err(ApiError::EmptyAudio("the file has no audio samples".into()));
    };
    pcm_16k.extend(
        resampler
            .flush()
            .map_err(|e| ApiError::Internal(e.to_string()))?,
    );
    Ok(DecodedAudio {
        sample_rate,
        channels: u16::try_from(channels).unwrap_or(u16::MAX),
        samples,
        codec,
        pcm_16k,
    })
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

/// Encodes frames `first..` as one websocket `frames` batch.
fn encode_batch(
    first: u64,
    frames: &[Frame],
    layout: FrameLayout,
    rate: u32,
    skeleton: Option<&Skeleton>,
) -> Result<FrameBatch, ApiError> {
    let motion: Vec<MotionFrame> = frames
        .iter()
        .map(|f| crate::ws::motion_frame(f, skeleton))
        .collect();
    FrameBatch::from_motion(first, layout, rate, &motion)
        .map_err(|e| ApiError::Internal(format!("frame encoding: {e}")))
}

/// An NDJSON line: `{"type": kind, ..fields of body}`.
#[derive(Serialize)]
struct Line<'a, T: Serialize> {
    #[serde(rename = "type")]
    kind: &'a str,
    #[serde(flatten)]
    body: T,
}

#[derive(Serialize)]
struct Progress {
    frames: u64,
    total: u64,
}

#[derive(Serialize)]
struct DoneLine {
    total_frames: u64,
    total_samples: u64,
    elapsed_ms: u64,
}

/// Facts about the result, in the JSON body and the first NDJSON line.
#[derive(Debug, Serialize)]
struct Metadata {
    model: String,
    trained: bool,
    fps: u32,
    sample_rate: u32,
    channels: u16,
    codec: String,
    total_samples: u64,
    total_frames: u64,
    duration_seconds: f64,
    speaker: u32,
    intensity: f32,
    words: usize,
    uses_words: bool,
    rotation: RotationFormat,
    quaternion_order: &'static str,
    layout: mambatalk_protocol::LayoutWire,
    joint_names: Vec<String>,
    expression_names: Vec<String>,
    contact_names: Vec<String>,
}

/// Everything the inference job needs.
struct Job {
    model: Arc<StreamModel>,
    audio: DecodedAudio,
    words: Vec<ModelWord>,
    session: SessionConfig,
    total_frames: u64,
    cancel: Arc<AtomicBool>,
}

/// Why a job stopped early.
#[derive(Debug, Error)]
enum JobError {
    /// The client went away.
    #[error("cancelled: the client disconnected")]
    Cancelled,
    /// The model failed.
    #[error("{0}")]
    Failed(String),
}

impl Job {
    /// Runs the session over the whole file; `emit(frames, done)` receives every new run of
    /// frames (indices contiguous from 0, never beyond `total_frames`) and returns false to
    /// stop.
    fn run(&self, mut emit: impl FnMut(Vec<Frame>, u64) -> bool) -> Result<(), JobError> {
        let fail = |e: mambatalk_model::ModelError| JobError::Failed(format!("model failure: {e}"));
        let mut session = StreamSession::new(&self.model, self.session.clone()).map_err(fail)?;
        let total = self.total_frames;
        let mut next: u64 = 0;
        let mut deliver = |frames: Vec<Frame>| -> Result<(), JobError> {
            let frames: Vec<Frame> = frames.into_iter().take_while(|f| f.index < total).collect();
            if let Some(f) = frames.first()
                && f.index != next
            {
                return Err(JobError::Failed(format!(
                    "frame {} out of order (expected {next})",
                    f.index
                )));
            }
            next += frames.len() as u64;
            if frames.is_empty() || emit(frames, next) {
                Ok(())
            } else {
                Err(JobError::Cancelled)
            }
        };
        if !self.words.is_empty() {
            deliver(session.push_words(&self.words).map_err(fail)?)?;
        }
        for chunk in self.audio.pcm_16k.chunks(CHUNK_SAMPLES) {
            if self.cancel.load(Ordering::Relaxed) {
                return Err(JobError::Cancelled);
            }
            deliver(session.push_pcm(chunk).map_err(fail)?)?;
        }
        deliver(session.finish().map_err(fail)?)?;
        if next != total {
            return Err(JobError::Failed(format!(
                "the model produced {next} of {total} frames"
            )));
        }
        Ok(())
    }
}

/// Sets the flag when the request's future is dropped (the client went away).
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

/// Keeps the active-jobs gauge right however a job ends.
struct JobGauge;

impl JobGauge {
    fn new() -> Self {
        metrics::gauge!(m::GENERATE_JOBS).increment(1.0);
        JobGauge
    }
}

impl Drop for JobGauge {
    fn drop(&mut self) {
        metrics::gauge!(m::GENERATE_JOBS).decrement(1.0);
    }
}

/// The handler: runs the request in its span and counts its outcome.
async fn generate(
    State(state): State<AppState>,
    Extension(jobs): Extension<Jobs>,
    request: Request,
) -> Response {
    let id = uuid::Uuid::new_v4().simple().to_string();
    let span = info_span!(
        "generate",
        id = &id[..12],
        format = tracing::field::Empty,
        frames = tracing::field::Empty
    );
    let started = Instant::now();
    match handle(state, jobs, request, started)
        .instrument(span.clone())
        .await
    {
        Ok(response) => response,
        Err(e) => {
            let _enter = span.enter();
            info!(
                code = e.code(),
                status = e.status().as_u16(),
                "refused: {e}"
            );
            record(e.code());
            e.into_response()
        }
    }
}

/// Input of a request once its body is read.
struct Input {
    audio: Bytes,
    hints: Vec<String>,
    file_stem: Option<String>,
    params: Params,
    words: Vec<Word>,
}

async fn handle(
    state: AppState,
    jobs: Jobs,
    request: Request,
    started: Instant,
) -> Result<Response, ApiError> {
    let (parts, body) = request.into_parts();
    let headers = parts.headers.clone();
    let expect_continue = headers
        .get(header::EXPECT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.trim().eq_ignore_ascii_case("100-continue"));
    let config = state.config.clone();

    // 1. Checks before the body (all parameters, for a raw body).
    let multipart = is_multipart(&headers);
    let early = early_checks(&state, &parts.headers, parts.uri.query()).and_then(|pairs| {
        if multipart {
            Ok((pairs, None))
        } else {
            Params::parse(&pairs).map(|p| (Vec::new(), Some(p)))
        }
    });
    let (pairs, raw_params) = match early {
        Ok(x) => x,
        Err(e) => return refuse(body, expect_continue, e).await,
    };

    // 2. The body.
    let bytes = read_limited(body, config.max_body_bytes).await?;
    let input = match raw_params {
        None => read_multipart(Request::from_parts(parts, Body::from(bytes)), pairs).await?,
        Some(params) => {
            let mut hints: Vec<String> = Vec::new();
            if let Some(ct) = headers
                .get(header::CONTENT_TYPE)
                .and_then(|v| v.to_str().ok())
            {
                hints.push(media_type(ct));
            }
            Input {
                audio: bytes,
                hints,
                file_stem: None,
                params,
                words: Vec::new(),
            }
        }
    };
    let params = input.params.clone();
    if let Some(requested) = params.model.as_deref()
        && requested != state.model_info.id
        && requested != "default"
    {
        return Err(ApiError::UnknownModel(format!(
            "unknown model {requested:?} (this server serves {:?}; see GET /v1/models)",
            state.model_info.id
        )));
    }
    let accept_ndjson = headers
        .get_all(header::ACCEPT)
        .iter()
        .filter_map(|v| v.to_str().ok())
        .any(|v| {
            v.split(',').any(|t| {
                t.split(';')
                    .next()
                    .is_some_and(|t| t.trim().eq_ignore_ascii_case(NDJSON))
            })
        });
    let stream = match params.stream {
        Some(s) => s,
        None => accept_ndjson && params.format == ExportFormat::Json,
    };
    Span::current().record(
        "format",
        if stream {
            "ndjson"
        } else {
            params.format.as_str()
        },
    );

    // 3. A job slot, then decoding.
    let permit = jobs.0.clone().try_acquire_owned().map_err(|_| {
        ApiError::Busy(format!(
            "all {} generate job slots are in use; retry later",
            config.max_jobs.max(1)
        ))
    })?;
    let gauge = JobGauge::new();
    let span = Span::current();
    let max_seconds = config.max_audio_seconds;
    let Input {
        audio,
        hints,
        file_stem,
        words,
        ..
    } = input;
    let decoded = tokio::task::spawn_blocking(move || {
        let _enter = span.enter();
        let hints: Vec<&str> = hints.iter().map(String::as_str).collect();
        decode_audio(audio, &hints, max_seconds)
    })
    .await
    .map_err(|e| ApiError::Internal(format!("decoder task failed: {e}")))??;
    let total_frames = frame_count(decoded.samples, decoded.sample_rate);
    Span::current().record("frames", total_frames);
    info!(
        rate = decoded.sample_rate,
        channels = decoded.channels,
        codec = %decoded.codec,
        seconds = decoded.samples as f64 / f64::from(decoded.sample_rate),
        words = words.len(),
        "decoded"
    );

    // 4. Inference.
    let metadata = Metadata {
        model: state.model_info.id.clone(),
        trained: state.model_info.trained,
        fps: mambatalk_protocol::FPS,
        sample_rate: decoded.sample_rate,
        channels: decoded.channels,
        codec: decoded.codec.clone(),
        total_samples: decoded.samples,
        total_frames,
        duration_seconds: decoded.samples as f64 / f64::from(decoded.sample_rate),
        speaker: params.speaker,
        intensity: params.intensity,
        words: words.len(),
        uses_words: state.model_info.uses_words(),
        rotation: params.rotation,
        quaternion_order: QUATERNION_ORDER,
        layout: mambatalk_protocol::LayoutWire::describe(&params.layout()),
        joint_names: mambatalk_protocol::skeleton::joint_names(),
        expression_names: mambatalk_protocol::expression_names(),
        contact_names: mambatalk_protocol::skeleton::contact_names(),
    };
    let job = Job {
        model: state.pool.model().clone(),
        audio: decoded,
        words: words
            .into_iter()
            .map(|w| ModelWord {
                word: w.word,
                start: w.start,
                end: w.end,
            })
            .collect(),
        session: SessionConfig {
            speaker: params.speaker,
            intensity: params.intensity,
            vocab: (*state.model_info.vocab).clone(),
            ..SessionConfig::default()
        },
        total_frames,
        cancel: Arc::new(AtomicBool::new(false)),
    };
    if stream {
        return Ok(stream_ndjson(job, metadata, params, permit, gauge, started));
    }
    let cancel = CancelOnDrop(job.cancel.clone());
    let span = Span::current();
    let format = params.format;
    let rate = metadata.sample_rate;
    let result = tokio::task::spawn_blocking(move || {
        let _enter = span.enter();
        let _permit = permit;
        let _gauge = gauge;
        let mut frames: Vec<Frame> =
            Vec::with_capacity(usize::try_from(job.total_frames).unwrap_or(0));
        job.run(|new, _| {
            frames.extend(new);
            true
        })
        .map_err(|e| match e {
            JobError::Cancelled => {
                info!("cancelled: the client disconnected");
                record("cancelled");
                ApiError::Internal(e.to_string())
            }
            JobError::Failed(m) => ApiError::Internal(m),
        })?;
        encode_body(format, &frames, &metadata, &params)
    })
    .await
    .map_err(|e| ApiError::Internal(format!("inference task failed: {e}")))?;
    drop(cancel);
    let (content_type, body) = result?;
    let elapsed = started.elapsed().as_secs_f64();
    metrics::histogram!(m::GENERATE_SECONDS).record(elapsed);
    record("ok");
    info!(frames = total_frames, seconds = elapsed, "generated");
    let mut response = Response::new(Body::from(body));
    let h = response.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    if format != ExportFormat::Json {
        let stem = file_stem.unwrap_or_else(|| "motion".to_owned());
        if let Ok(v) = HeaderValue::from_str(&format!(
            "attachment; filename=\"{stem}.{}\"",
            format.as_str()
        )) {
            h.insert(header::CONTENT_DISPOSITION, v);
        }
    }
    for (name, value) in [
        ("x-mambatalk-model", state.model_info.id.clone()),
        ("x-mambatalk-frames", total_frames.to_string()),
        ("x-mambatalk-sample-rate", rate.to_string()),
    ] {
        if let Ok(v) = HeaderValue::from_str(&value) {
            h.insert(name, v);
        }
    }
    Ok(response)
}

/// Origin, token, shutdown, declared length and the query string; returns the query pairs.
fn early_checks(
    state: &AppState,
    headers: &HeaderMap,
    query: Option<&str>,
) -> Result<Vec<(String, String)>, ApiError> {
    let config = &state.config;
    if !origin_allowed(&config.allowed_origins, headers) {
        return Err(ApiError::ForbiddenOrigin("origin not allowed".into()));
    }
    let presented = bearer_token(headers);
    check_token(config.token.as_deref(), presented.as_deref())
        .map_err(|e| ApiError::Unauthorized(e.to_string()))?;
    if state.shutdown.is_cancelled() {
        return Err(ApiError::ShuttingDown("the server is shutting down".into()));
    }
    if let Some(len) = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.trim().parse::<u64>().ok())
        && len > config.max_body_bytes as u64
    {
        return Err(body_too_large(config.max_body_bytes, Some(len)));
    }
    parse_query(query.unwrap_or(""))
}

fn body_too_large(limit: usize, len: Option<u64>) -> ApiError {
    ApiError::BodyTooLarge(match len {
        Some(len) => format!("request body of {len} bytes exceeds the limit of {limit} bytes"),
        None => format!("request body exceeds the limit of {limit} bytes"),
    })
}

/// `a=1&b=x%20y` -> pairs (percent-decoded, `+` = space).
fn parse_query(query: &str) -> Result<Vec<(String, String)>, ApiError> {
    query
        .split('&')
        .filter(|p| !p.is_empty())
        .map(|pair| {
            let (k, v) = pair.split_once('=').unwrap_or((pair, ""));
            Ok((percent_decode(k)?, percent_decode(v)?))
        })
        .collect()
}

fn percent_decode(s: &str) -> Result<String, ApiError> {
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b'+' => out.push(b' '),
            b'%' => {
                let hex = bytes
                    .get(i + 1..i + 3)
                    .and_then(|h| std::str::from_utf8(h).ok())
                    .and_then(|h| u8::from_str_radix(h, 16).ok());
                let Some(b) = hex else {
                    return Err(ApiError::BadParameter(format!(
                        "malformed percent-encoding in the query: {s:?}"
                    )));
                };
                out.push(b);
                i += 2;
            }
            b => out.push(b),
        }
        i += 1;
    }
    String::from_utf8(out).map_err(|_| ApiError::BadParameter("the query is not UTF-8".into()))
}

/// Refuses a request whose body has not been read: drains it (bounded) unless the client
/// waits for `100 Continue`, so that the refusal is read rather than reset.
async fn refuse(body: Body, expect_continue: bool, error: ApiError) -> Result<Response, ApiError> {
    if !expect_continue {
        drain(body, 0).await;
    }
    Err(error)
}

/// Reads and discards a body, up to [`DRAIN_MAX_BYTES`] (after `already` bytes) and
/// [`DRAIN_MAX_TIME`].
async fn drain(body: Body, already: u64) {
    let mut stream = body.into_data_stream();
    let mut total = already;
    let _ = tokio::time::timeout(DRAIN_MAX_TIME, async {
        while let Some(Ok(chunk)) = stream.next().await {
            total += chunk.len() as u64;
            if total > DRAIN_MAX_BYTES {
                break;
            }
        }
    })
    .await;
}

/// Reads the whole body, refusing more than `limit` bytes (after draining the rest).
async fn read_limited(body: Body, limit: usize) -> Result<Bytes, ApiError> {
    let mut stream = body.into_data_stream();
    let mut buf: Vec<u8> = Vec::new();
    while let Some(chunk) = stream.next().await {
        let chunk = chunk
            .map_err(|e| ApiError::BadMultipart(format!("could not read the request body: {e}")))?;
        if buf.len() + chunk.len() > limit {
            let read = (buf.len() + chunk.len()) as u64;
            drop(buf);
            let rest = Body::from_stream(stream);
            drain(rest, read).await;
            return Err(body_too_large(limit, None));
        }
        buf.extend_from_slice(&chunk);
    }
    Ok(Bytes::from(buf))
}

fn is_multipart(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| media_type(v) == "multipart/form-data")
}

/// The lower-case media type of a `Content-Type` value, without parameters.
fn media_type(content_type: &str) -> String {
    content_type
        .split(';')
        .next()
        .unwrap_or("")
        .trim()
        .to_ascii_lowercase()
}

/// A file stem safe for `Content-Disposition` (`[A-Za-z0-9._-]`, at most 64 characters).
fn safe_stem(file_name: &str) -> Option<String> {
    let base = file_name.rsplit(['/', '\\']).next().unwrap_or(file_name);
    let stem = base.rsplit_once('.').map_or(base, |(s, _)| s);
    let clean: String = stem
        .chars()
        .filter(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
        .take(64)
        .collect();
    let clean = clean.trim_start_matches('.');
    (!clean.is_empty()).then(|| clean.to_owned())
}

/// Reads the parts of a `multipart/form-data` body (`audio`, `words`, `textgrid`, parameters).
async fn read_multipart(
    request: Request,
    mut pairs: Vec<(String, String)>,
) -> Result<Input, ApiError> {
    let bad =
        |e: &dyn std::fmt::Display| ApiError::BadMultipart(format!("invalid multipart body: {e}"));
    let mut multipart = Multipart::from_request(request, &())
        .await
        .map_err(|e| bad(&e))?;
    let mut audio: Option<(Bytes, Vec<String>, Option<String>)> = None;
    // Raw `words` / `textgrid` parts: parsed once the whole body is read, so that both
    // together are `bad_multipart` whatever their content.
    let mut words: Option<Bytes> = None;
    let mut textgrid: Option<Bytes> = None;
    while let Some(field) = multipart.next_field().await.map_err(|e| bad(&e))? {
        let name = field.name().unwrap_or("").to_owned();
        let file_name = field.file_name().map(str::to_owned);
        let content_type = field.content_type().map(media_type);
        let data = field.bytes().await.map_err(|e| bad(&e))?;
        let repeated = || ApiError::BadMultipart(format!("part `{name}` given more than once"));
        match name.as_str() {
            "audio" => {
                if audio.is_some() {
                    return Err(repeated());
                }
                let mut hints = Vec::new();
                if let Some(ext) = file_name
                    .as_deref()
                    .and_then(|f| f.rsplit_once('.'))
                    .map(|(_, e)| e.to_ascii_lowercase())
                {
                    hints.push(ext);
                }
                if let Some(ct) = content_type.filter(|c| c != "application/octet-stream") {
                    hints.push(ct);
                }
                audio = Some((data, hints, file_name.as_deref().and_then(safe_stem)));
            }
            "words" => {
                if words.is_some() {
                    return Err(repeated());
                }
                words = Some(data);
            }
            "textgrid" => {
                if textgrid.is_some() {
                    return Err(repeated());
                }
                textgrid = Some(data);
            }
            param if PARAMETERS.contains(&param) => {
                let value = String::from_utf8(data.to_vec()).map_err(|_| {
                    ApiError::BadParameter(format!("parameter `{param}` is not UTF-8"))
                })?;
                pairs.push((param.to_owned(), value));
            }
            other => {
                return Err(ApiError::BadMultipart(format!(
                    "unknown part `{other}` (expected `audio`, `words`, `textgrid` or a parameter: {})",
                    PARAMETERS.join(", ")
                )));
            }
        }
    }
    let params = Params::parse(&pairs)?;
    let (audio, hints, file_stem) = audio
        .ok_or_else(|| ApiError::EmptyAudio("the multipart body has no `audio` part".into()))?;
    let words = match (words, textgrid) {
        (Some(_), Some(_)) => {
            return Err(ApiError::BadMultipart(
                "give `words` or `textgrid`, not both".into(),
            ));
        }
        (Some(w), None) => parse_words_part(
            std::str::from_utf8(&w)
                .map_err(|_| ApiError::BadWords("invalid `words`: not UTF-8".into()))?,
        )?,
        (None, Some(t)) => parse_textgrid_part(&t)?,
        (None, None) => Vec::new(),
    };
    check_word_count(&words)?;
    Ok(Input {
        audio,
        hints,
        file_stem,
        params,
        words,
    })
}

/// At most [`MAX_PENDING_WORDS`] words per request (a live session holds no more either).
fn check_word_count(words: &[Word]) -> Result<(), ApiError> {
    use mambatalk_model::stream::session::MAX_PENDING_WORDS;
    if words.len() > MAX_PENDING_WORDS {
        return Err(ApiError::BadWords(format!(
            "{} words: at most {MAX_PENDING_WORDS} per request",
            words.len()
        )));
    }
    Ok(())
}

/// The JSON body: the metadata with the frames as one websocket `frames` batch under `batch`.
fn json_body(frames: &[Frame], metadata: &Metadata, params: &Params) -> Result<Vec<u8>, ApiError> {
    let skeleton = params
        .channels
        .joint_positions
        .then(Skeleton::default_smplx);
    let head = serde_json::to_string(metadata).map_err(|e| ApiError::Internal(e.to_string()))?;
    let batch = if frames.is_empty() {
        "null".to_owned()
    } else {
        encode_batch(
            0,
            frames,
            params.layout(),
            metadata.sample_rate,
            skeleton.as_ref(),
        )?
        .to_json()
    };
    // `head` is a non-empty JSON object: splice the batch in before its closing brace.
    let mut out = head.into_bytes();
    if out.pop() != Some(b'}') {
        return Err(ApiError::Internal("metadata is not a JSON object".into()));
    }
    out.extend_from_slice(b",\"batch\":");
    out.extend_from_slice(batch.as_bytes());
    out.push(b'}');
    Ok(out)
}

/// The response body of a non-streamed request and its content type.
fn encode_body(
    format: ExportFormat,
    frames: &[Frame],
    metadata: &Metadata,
    params: &Params,
) -> Result<(&'static str, Vec<u8>), ApiError> {
    let export = |e: export::ExportError| ApiError::Internal(format!("export: {e}"));
    match format {
        ExportFormat::Json => Ok(("application/json", json_body(frames, metadata, params)?)),
        ExportFormat::Npz => Ok((
            "application/octet-stream",
            export::npz_beat2(frames).map_err(export)?,
        )),
        ExportFormat::Bvh => Ok((
            "text/plain; charset=utf-8",
            export::bvh_smplx(frames, &Skeleton::default_smplx())
                .map_err(export)?
                .into_bytes(),
        )),
    }
}

/// One NDJSON line `{"type": kind, ..body}`.
fn line(kind: &str, body: impl Serialize) -> Bytes {
    let value = Line { kind, body };
    let mut text = serde_json::to_string(&value).unwrap_or_else(|e| {
        format!(
            r#"{{"type":"error","error":{{"code":"internal","message":{}}}}}"#,
            json!(e.to_string())
        )
    });
    text.push('\n');
    Bytes::from(text)
}

/// The NDJSON response: a `metadata` line, then `frames` batches and `progress` lines as the
/// session produces them, then `done` (or `error`).
fn stream_ndjson(
    job: Job,
    metadata: Metadata,
    params: Params,
    permit: OwnedSemaphorePermit,
    gauge: JobGauge,
    started: Instant,
) -> Response {
    let (tx, rx) = mpsc::channel::<Bytes>(16);
    let span = Span::current();
    tokio::task::spawn_blocking(move || {
        let _enter = span.enter();
        let _permit = permit;
        let _gauge = gauge;
        let total = job.total_frames;
        let samples = metadata.total_samples;
        let rate = metadata.sample_rate;
        if tx.blocking_send(line("metadata", &metadata)).is_err() {
            record("cancelled");
            return;
        }
        let skeleton = params
            .channels
            .joint_positions
            .then(Skeleton::default_smplx);
        let layout = params.layout();
        let mut failure: Option<ApiError> = None;
        let result = job.run(|frames, done| {
            let first = done - frames.len() as u64;
            for (k, chunk) in frames.chunks(MAX_BATCH).enumerate() {
                let batch = match encode_batch(
                    first + (k * MAX_BATCH) as u64,
                    chunk,
                    layout,
                    rate,
                    skeleton.as_ref(),
                ) {
                    Ok(b) => b,
                    Err(e) => {
                        failure = Some(e);
                        return false;
                    }
                };
                let mut text = batch.to_json();
                text.push('\n');
                if tx.blocking_send(Bytes::from(text)).is_err() {
                    return false;
                }
            }
            tx.blocking_send(line(
                "progress",
                Progress {
                    frames: done,
                    total,
                },
            ))
            .is_ok()
        });
        let error = match (result, failure) {
            (_, Some(e)) => Some(e),
            (Ok(()), None) => None,
            (Err(JobError::Cancelled), None) => {
                info!("cancelled: the client disconnected");
                record("cancelled");
                return;
            }
            (Err(JobError::Failed(m)), None) => Some(ApiError::Internal(m)),
        };
        match error {
            None => {
                let elapsed = started.elapsed();
                metrics::histogram!(m::GENERATE_SECONDS).record(elapsed.as_secs_f64());
                record("ok");
                info!(
                    frames = total,
                    seconds = elapsed.as_secs_f64(),
                    "generated (ndjson)"
                );
                let done = DoneLine {
                    total_frames: total,
                    total_samples: samples,
                    elapsed_ms: elapsed.as_millis() as u64,
                };
                let _ = tx.blocking_send(line("done", done));
            }
            Some(e) => {
                warn!(code = e.code(), "failed while streaming: {e}");
                record(e.code());
                let _ = tx.blocking_send(line("error", e.to_json()));
            }
        }
    });
    let stream = futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|b| (Ok::<Bytes, Infallible>(b), rx))
    });
    let mut response = Response::new(Body::from_stream(stream));
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(NDJSON));
    response
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    fn pairs(q: &str) -> Vec<(String, String)> {
        parse_query(q).unwrap()
    }

    /// A WAV file of interleaved samples (written with hound): PCM16 quantised as the
    /// protocol's `pcm_s16le` encoder does, or 32-bit float when `float`.
    fn wav(samples: &[f32], rate: u32, channels: u16, float: bool) -> Bytes {
        let format = if float {
            hound::SampleFormat::Float
        } else {
            hound::SampleFormat::Int
        };
        let spec = hound::WavSpec {
            channels,
            sample_rate: rate,
            bits_per_sample: if float { 32 } else { 16 },
            sample_format: format,
        };
        let mut out = std::io::Cursor::new(Vec::new());
        let mut w = hound::WavWriter::new(&mut out, spec).unwrap();
        if float {
            samples.iter().for_each(|&s| w.write_sample(s).unwrap());
        } else {
            let pcm = mambatalk_protocol::encode_pcm(
                samples,
                mambatalk_protocol::AudioEncoding::PcmS16le,
            );
            pcm.chunks_exact(2)
                .for_each(|b| w.write_sample(i16::from_le_bytes([b[0], b[1]])).unwrap());
        }
        w.finalize().unwrap();
        Bytes::from(out.into_inner())
    }

    fn tone(n: usize, rate: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (i as f32 * 440.0 * std::f32::consts::TAU / rate as f32).sin() * 0.3)
            .collect()
    }

    #[test]
    fn parameters_parse_and_refuse() {
        let p = Params::parse(&pairs("format=npz&speaker=3&intensity=1.5&model=x")).unwrap();
        assert_eq!(
            (p.format, p.speaker, p.intensity, p.model.as_deref()),
            (ExportFormat::Npz, 3, 1.5, Some("x"))
        );
        let p = Params::parse(&pairs(
            "rotation=quaternion&contacts=true&face=0&quaternion_order=wxyz",
        ))
        .unwrap();
        assert_eq!(p.rotation, RotationFormat::Quaternion);
        assert!(p.channels.contacts && !p.channels.face);
        assert_eq!(Params::parse(&[]).unwrap(), Params::default());
        for bad in [
            "format=wav",
            "formt=npz",
            "speaker=25",
            "speaker=alice",
            "intensity=3",
            "intensity=nan",
            "stream=maybe",
            "format=npz&stream=true",
            "format=bvh&rotation=matrix",
            "format=json&format=npz",
            "quaternion_order=xyzw",
            "body=false&hands=false&face=false&trans=false",
            "model=",
        ] {
            let e = Params::parse(&pairs(bad)).unwrap_err();
            assert_eq!(e.code(), "bad_parameter", "{bad}");
            assert_eq!(e.status(), StatusCode::BAD_REQUEST);
        }
        assert_eq!(
            pairs("a=x%20y+z&b=%C3%A9"),
            [("a".into(), "x y z".into()), ("b".into(), "é".into())]
        );
        assert!(parse_query("a=%zz").is_err());
        assert!(parse_query("a=%C3").is_err());
    }

    #[test]
    fn words_parts_in_every_shape() {
        let w = parse_words_part(r#"[{"word":"hi","start":0.1,"end":0.4}]"#).unwrap();
        assert_eq!(
            w,
            [Word {
                word: "hi".into(),
                start: 0.1,
                end: 0.4
            }]
        );
        let w = parse_words_part(r#"{"alignment":{"chars":["h","i"," ","y","o"],"charStartTimesMs":[0,100,200,300,400],"charDurationsMs":[100,100,100,100,100]}}"#).unwrap();
        assert_eq!(w.len(), 2);
        let w = parse_words_part("{\"time\":6,\"type\":\"word\",\"value\":\"Hello\"}\n{\"time\":732,\"type\":\"word\",\"value\":\"world\"}\n").unwrap();
        assert_eq!(w.len(), 2);
        assert!((w[0].end - 0.732).abs() < 1e-9);
        let w = parse_words_part(
            r#"{"word_boundaries":[{"text":"hi","audio_offset":1000000,"duration":2000000}]}"#,
        )
        .unwrap();
        assert!((w[0].start - 0.1).abs() < 1e-9);
        for bad in [
            r#"[{"word":"x","start":0.5,"end":0.1}]"#,
            r#"[{"word":"x","start":-1,"end":0.1}]"#,
            "not json",
            "42",
            r#"{"nothing":1}"#,
        ] {
            assert_eq!(
                parse_words_part(bad).unwrap_err().code(),
                "bad_words",
                "{bad}"
            );
        }
    }

    #[test]
    fn textgrid_words_tier() {
        let tg = "File type = \"ooTextFile\"\nObject class = \"TextGrid\"\n\nxmin = 0\nxmax = 2\ntiers? <exists>\nsize = 2\nitem []:\n\
            item [1]:\n class = \"IntervalTier\"\n name = \"phones\"\n xmin = 0\n xmax = 2\n intervals: size = 1\n intervals [1]:\n xmin = 0\n xmax = 2\n text = \"a\"\n\
            item [2]:\n class = \"IntervalTier\"\n name = \"words\"\n xmin = 0\n xmax = 2\n intervals: size = 3\n\
            intervals [1]:\n xmin = 0\n xmax = 0.5\n text = \"\"\n intervals [2]:\n xmin = 0.5\n xmax = 1.2\n text = \"hello\"\n\
            intervals [3]:\n xmin = 1.2\n xmax = 2\n text = \"world\"\n";
        let w = parse_textgrid_part(tg.as_bytes()).unwrap();
        assert_eq!(
            w,
            [
                Word {
                    word: "hello".into(),
                    start: 0.5,
                    end: 1.2
                },
                Word {
                    word: "world".into(),
                    start: 1.2,
                    end: 2.0
                }
            ]
        );
        assert_eq!(
            parse_textgrid_part(b"garbage").unwrap_err().code(),
            "bad_textgrid"
        );
    }

    #[test]
    fn wav_decodes_like_the_websocket_path() {
        // 48 kHz stereo PCM16: the same samples as protocol decoding + downmix + resampler.
        let mono = tone(4800 * 3 + 17, 48_000);
        let stereo: Vec<f32> = mono.iter().flat_map(|&s| [s, s * 0.5]).collect();
        let file = wav(&stereo, 48_000, 2, false);
        let d = decode_audio(file, &["wav"], 60).unwrap();
        assert_eq!(
            (d.sample_rate, d.channels, d.samples),
            (48_000, 2, mono.len() as u64)
        );
        let format = mambatalk_protocol::AudioFormat {
            sample_rate: 48_000,
            channels: 2,
            encoding: mambatalk_protocol::AudioEncoding::PcmS16le,
        };
        let bytes = format.encode(&stereo);
        let mut rs = StreamResampler::new(48_000).unwrap();
        let mut expected = Vec::new();
        for chunk in bytes.chunks(960 * 4) {
            expected.extend(rs.process(&format.decode_mono(chunk).unwrap()).unwrap());
        }
        expected.extend(rs.flush().unwrap());
        assert_eq!(d.pcm_16k, expected);
    }

    #[test]
    fn float_wav_at_extreme_rates() {
        for rate in [
            MIN_INPUT_RATE,
            11_025,
            16_000,
            44_099,
            192_000,
            383_999,
            MAX_INPUT_RATE,
        ] {
            let x = tone(rate as usize / 2, rate);
            let d = decode_audio(wav(&x, rate, 1, true), &[], 60).unwrap();
            assert_eq!(d.samples, x.len() as u64, "{rate}");
            assert_eq!(
                d.pcm_16k.len() as u64,
                crate::resample::resampled_len(x.len() as u64, rate),
                "{rate}"
            );
        }
        let e = decode_audio(wav(&tone(100, 2_000), 2_000, 1, true), &[], 60).unwrap_err();
        assert_eq!(e.code(), "unsupported_media");
    }

    #[test]
    fn bad_audio_is_refused_with_the_right_code() {
        assert_eq!(
            decode_audio(Bytes::new(), &[], 60).unwrap_err().code(),
            "empty_audio"
        );
        let garbage = Bytes::from("this is not audio at all. ".repeat(400));
        assert_eq!(
            decode_audio(garbage, &["wav"], 60).unwrap_err().code(),
            "unsupported_media"
        );
        let mut truncated = wav(&tone(16_000, 16_000), 16_000, 1, false).to_vec();
        truncated.truncate(30);
        assert_eq!(
            decode_audio(Bytes::from(truncated), &[], 60)
                .unwrap_err()
                .code(),
            "unsupported_media"
        );
        let long = wav(&tone(16_000 * 3, 16_000), 16_000, 1, false);
        let e = decode_audio(long, &[], 2).unwrap_err();
        assert_eq!(
            (e.code(), e.status()),
            ("audio_too_long", StatusCode::PAYLOAD_TOO_LARGE)
        );
        let mut x = tone(1000, 16_000);
        x[500] = f32::NAN;
        assert_eq!(
            decode_audio(wav(&x, 16_000, 1, true), &[], 60)
                .unwrap_err()
                .code(),
            "non_finite_audio"
        );
        let empty = wav(&[], 16_000, 1, false);
        assert_eq!(
            decode_audio(empty, &[], 60).unwrap_err().code(),
            "empty_audio"
        );
        // Random bytes behind a valid RIFF header: no panic, a clean refusal or a decode.
        let mut noisy = wav(&tone(1000, 16_000), 16_000, 1, false).to_vec();
        for (i, b) in noisy.iter_mut().enumerate().skip(20).take(30) {
            *b = (i * 37 % 251) as u8;
        }
        let _ = decode_audio(Bytes::from(noisy), &[], 60);
    }

    #[test]
    fn error_bodies_are_json() {
        let e = ApiError::BodyTooLarge("too big".into());
        assert_eq!(
            e.to_json(),
            json!({"error": {"code": "body_too_large", "message": "too big"}})
        );
        let r = e.into_response();
        assert_eq!(r.status(), StatusCode::PAYLOAD_TOO_LARGE);
        assert_eq!(
            r.headers().get(header::CONTENT_TYPE).unwrap(),
            "application/json"
        );
        assert_eq!(
            safe_stem("../dir/My File (1).wav").as_deref(),
            Some("MyFile1")
        );
        assert_eq!(safe_stem("...").as_deref(), None);
        assert_eq!(safe_stem("take.2.flac").as_deref(), Some("take.2"));
        assert_eq!(safe_stem("").as_deref(), None);
    }
}
