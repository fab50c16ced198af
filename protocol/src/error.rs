//! Errors: the Rust-side [`ProtocolError`], the wire-level [`ErrorCode`] and the
//! websocket [`CloseCode`] each code maps to.
//!
//! Every decoding function of this crate returns a [`ProtocolError`]. A server turns
//! it into an `error` message with [`ProtocolError::code`] and closes the socket with
//! [`ErrorCode::close_code`]. Conditions that only the server can detect (a message
//! arriving in the wrong state, too many sessions, a slow consumer, ...) have an
//! [`ErrorCode`] but no [`ProtocolError`] variant: the server builds the `error`
//! message directly from the code.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};
use thiserror::Error;

use crate::audio::AudioEncoding;
use crate::{MAX_SAMPLE_RATE, MIN_SAMPLE_RATE, PROTOCOL_VERSION};

/// Everything that can go wrong while decoding or validating a protocol message.
///
/// The `Display` text is meant for humans (it becomes the `message` of an `error`
/// message); machines should match on the variant or on [`ProtocolError::code`].
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum ProtocolError {
    // ----- envelope of text messages -------------------------------------------------
    /// The text is not valid JSON.
    #[error("malformed JSON: {0}")]
    BadJson(String),
    /// The text is valid JSON but not an object.
    #[error("a text message must be a JSON object")]
    NotAnObject,
    /// The object has no string `"type"` field.
    #[error("missing or non-string \"type\" field")]
    MissingType,
    /// The `"type"` is not one this side of the protocol accepts.
    #[error("unknown message type {0:?}")]
    UnknownType(String),

    // ----- fields --------------------------------------------------------------------
    /// A required field is absent (or `null`).
    #[error("missing required field `{field}`")]
    MissingField {
        /// Path of the field, e.g. `sample_rate` or `resume.session_id`.
        field: String,
    },
    /// A field has the wrong JSON type or an out-of-range value.
    #[error("invalid field `{field}`: {reason}")]
    BadField {
        /// Path of the field, e.g. `intensity`.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// `start.version` is an integer other than [`PROTOCOL_VERSION`].
    #[error(
        "unsupported protocol version {found} (this implementation speaks version {PROTOCOL_VERSION})"
    )]
    UnsupportedVersion {
        /// The version the peer asked for.
        found: u64,
    },
    /// `start.sample_rate` is outside [`MIN_SAMPLE_RATE`]`..=`[`MAX_SAMPLE_RATE`].
    #[error("unsupported sample_rate {found} Hz (must be {MIN_SAMPLE_RATE}..={MAX_SAMPLE_RATE})")]
    UnsupportedSampleRate {
        /// The rate the client asked for.
        found: u64,
    },
    /// `start.encoding` is not one of the [`AudioEncoding`] names.
    #[error("unsupported encoding {found:?} (expected \"pcm_s16le\" or \"pcm_f32le\")")]
    UnsupportedEncoding {
        /// The encoding the client asked for.
        found: String,
    },
    /// `start.channels` is not 1 or 2.
    #[error("unsupported channel count {found} (must be 1 or 2)")]
    BadChannels {
        /// The channel count the client asked for.
        found: u64,
    },

    // ----- audio ---------------------------------------------------------------------
    /// A binary audio message has no bytes.
    #[error("empty audio message")]
    EmptyAudio,
    /// The byte length of an audio message is not a whole number of sample frames.
    #[error(
        "audio message of {len} bytes is not a multiple of {block} bytes ({encoding} × channels)"
    )]
    MisalignedAudio {
        /// Byte length of the message.
        len: usize,
        /// Bytes per sample frame (bytes per sample × channels).
        block: usize,
        /// The negotiated encoding.
        encoding: AudioEncoding,
    },
    /// A `pcm_f32le` sample is NaN or infinite.
    #[error("non-finite f32 sample at index {index}")]
    NonFiniteAudio {
        /// Index of the offending sample (counting interleaved samples).
        index: usize,
    },

    // ----- words ---------------------------------------------------------------------
    /// A `words` message has a structural problem (no or several shapes, wrong JSON
    /// types, missing fields).
    #[error("invalid words message at `{field}`: {reason}")]
    BadWords {
        /// Path of the offending field.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// A word (or character) ends before it starts.
    #[error("{location}: end {end} s is before start {start} s")]
    WordEndBeforeStart {
        /// Which word or character.
        location: String,
        /// Its start, seconds.
        start: f64,
        /// Its end, seconds.
        end: f64,
    },
    /// A time (or duration, or offset) is negative.
    #[error("{location}: negative time {value}")]
    NegativeWordTime {
        /// Which time.
        location: String,
        /// The value found.
        value: f64,
    },
    /// A time is NaN or infinite.
    #[error("{location}: time is not a finite number")]
    NonFiniteWordTime {
        /// Which time.
        location: String,
    },
    /// Parallel arrays of a per-character alignment have different lengths.
    #[error("`{field}` has {found} entries but the character array has {expected}")]
    WordArrayLengthMismatch {
        /// The array that disagrees with the character array.
        field: String,
        /// Length of the character array.
        expected: usize,
        /// Length of `field`.
        found: usize,
    },
    /// A word's text is empty or only whitespace.
    #[error("{location}: empty word text")]
    EmptyWord {
        /// Which word.
        location: String,
    },
    /// A line of `speech_marks` is not a valid speech-mark object.
    #[error("speech_marks line {line}: {reason}")]
    BadSpeechMark {
        /// 1-based line (or array element) number.
        line: usize,
        /// What is wrong with it.
        reason: String,
    },

    // ----- limits --------------------------------------------------------------------
    /// A client message exceeds `limits.max_message_bytes`.
    #[error("message of {size} bytes exceeds the limit of {limit} bytes")]
    MessageTooLarge {
        /// Size of the message.
        size: u64,
        /// The limit.
        limit: u64,
    },

    // ----- frame batches (server output) ----------------------------------------------
    /// A binary frame batch does not start with `MTF1`.
    #[error("bad frame batch magic {found:?} (expected \"MTF1\")")]
    BadMagic {
        /// The first four bytes found.
        found: [u8; 4],
    },
    /// A binary frame batch is shorter than its header says.
    #[error("truncated frame batch: need {needed} bytes, got {found}")]
    TruncatedFrames {
        /// Bytes required.
        needed: usize,
        /// Bytes present.
        found: usize,
    },
    /// A binary frame batch is longer than its header says.
    #[error("frame batch has {found} bytes but its header describes {expected}")]
    TrailingBytes {
        /// Bytes described by the header.
        expected: usize,
        /// Bytes present.
        found: usize,
    },
    /// The binary frame format version is not supported.
    #[error("unsupported frame format version {found}")]
    UnsupportedFrameVersion {
        /// The version found.
        found: u16,
    },
    /// The flags select no channel group, or set reserved bits.
    #[error("invalid frame flags {flags:#06x}")]
    BadFrameFlags {
        /// The flags found.
        flags: u16,
    },
    /// The declared floats per frame disagree with the channel groups selected.
    #[error("floats per frame is {found} but the channel groups need {expected}")]
    FloatsPerFrameMismatch {
        /// Floats implied by the flags.
        expected: usize,
        /// Floats declared.
        found: usize,
    },
    /// A frame batch has no frames.
    #[error("a frame batch must contain at least one frame")]
    EmptyBatch,
    /// A frame batch has more frames than its `u32` count can hold.
    #[error("a frame batch cannot hold {count} frames")]
    BatchTooLarge {
        /// Frames requested.
        count: usize,
    },
    /// Sizes inside a frame batch disagree (time codes, values, JSON arrays).
    #[error("frame batch `{field}`: expected {expected} entries, found {found}")]
    FrameShapeMismatch {
        /// What has the wrong size.
        field: String,
        /// Entries expected.
        expected: usize,
        /// Entries found.
        found: usize,
    },
    /// Time codes are not strictly increasing.
    #[error("time code of frame {index} is not greater than the previous one")]
    TimeCodesNotIncreasing {
        /// Index (within the batch) of the offending frame.
        index: usize,
    },
    /// A frame value is NaN or infinite.
    #[error("non-finite value in frame {frame} at float {offset}")]
    NonFiniteFrameValue {
        /// Index (within the batch) of the frame.
        frame: usize,
        /// Float offset within the frame.
        offset: usize,
    },
    /// A JSON frame batch is malformed (wrong types, inconsistent groups).
    #[error("invalid frames message at `{field}`: {reason}")]
    BadFrames {
        /// Path of the offending field.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
}

impl ProtocolError {
    /// The wire error code a server reports for this error.
    ///
    /// Frame-batch errors only arise when decoding *server* output; they map to
    /// [`ErrorCode::Internal`] because a malformed batch is a server bug.
    pub fn code(&self) -> ErrorCode {
        use ProtocolError as E;
        match self {
            E::BadJson(_) | E::NotAnObject | E::MissingType => ErrorCode::BadJson,
            E::UnknownType(_) => ErrorCode::UnknownType,
            E::MissingField { .. } | E::BadField { .. } => ErrorCode::BadField,
            E::UnsupportedVersion { .. } => ErrorCode::UnsupportedVersion,
            E::UnsupportedSampleRate { .. } => ErrorCode::UnsupportedRate,
            E::UnsupportedEncoding { .. } => ErrorCode::UnsupportedEncoding,
            E::BadChannels { .. } => ErrorCode::BadChannels,
            E::EmptyAudio => ErrorCode::EmptyAudio,
            E::MisalignedAudio { .. } => ErrorCode::OddByteCount,
            E::NonFiniteAudio { .. } => ErrorCode::NonFiniteAudio,
            E::BadWords { .. }
            | E::WordEndBeforeStart { .. }
            | E::NegativeWordTime { .. }
            | E::NonFiniteWordTime { .. }
            | E::WordArrayLengthMismatch { .. }
            | E::EmptyWord { .. }
            | E::BadSpeechMark { .. } => ErrorCode::BadWords,
            E::MessageTooLarge { .. } => ErrorCode::MessageTooLarge,
            E::BadMagic { .. }
            | E::TruncatedFrames { .. }
            | E::TrailingBytes { .. }
            | E::UnsupportedFrameVersion { .. }
            | E::BadFrameFlags { .. }
            | E::FloatsPerFrameMismatch { .. }
            | E::EmptyBatch
            | E::BatchTooLarge { .. }
            | E::FrameShapeMismatch { .. }
            | E::TimeCodesNotIncreasing { .. }
            | E::NonFiniteFrameValue { .. }
            | E::BadFrames { .. } => ErrorCode::Internal,
        }
    }

    /// The websocket close code that follows the `error` message for this error.
    pub fn close_code(&self) -> CloseCode {
        self.code().close_code()
    }
}

/// Machine-readable error code of an `error` message (`"code"` field), in
/// `snake_case` on the wire.
///
/// Every error is fatal: the server sends `error`, then `status` with `ok: false`,
/// then closes the websocket with [`ErrorCode::close_code`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum ErrorCode {
    /// A text message is not a JSON object with a string `type`.
    BadJson,
    /// The `type` of a text message is unknown.
    UnknownType,
    /// A field is missing, has the wrong type, or is out of range.
    BadField,
    /// A known message arrived in a state where it is not allowed (e.g. a second
    /// `start`, or `words` before `start`).
    UnexpectedMessage,
    /// A binary message arrived before `start`.
    AudioBeforeStart,
    /// `start.version` is not supported.
    UnsupportedVersion,
    /// `start.sample_rate` is out of range.
    UnsupportedRate,
    /// `start.encoding` is unknown.
    UnsupportedEncoding,
    /// `start.channels` is not 1 or 2.
    BadChannels,
    /// An audio message is not a whole number of sample frames.
    OddByteCount,
    /// A `pcm_f32le` sample is NaN or infinite.
    NonFiniteAudio,
    /// A binary audio message is empty.
    EmptyAudio,
    /// A client message is larger than `limits.max_message_bytes`.
    MessageTooLarge,
    /// The session's audio exceeds `limits.max_session_seconds`.
    SessionTooLong,
    /// A `words` message is invalid.
    BadWords,
    /// A binary message arrived after `end`.
    BinaryAfterEnd,
    /// The server has no free session slot.
    TooManySessions,
    /// The token is missing or invalid.
    Unauthorized,
    /// No client data message for `limits.idle_timeout_seconds`.
    IdleTimeout,
    /// The client does not read frames fast enough (`limits.output_queue_frames`).
    SlowConsumer,
    /// `start.resume.session_id` names no resumable session.
    UnknownSession,
    /// A resume request cannot be honoured (parameters differ from the original
    /// session, or the requested frames are no longer retained).
    BadResume,
    /// The server is shutting down.
    ShuttingDown,
    /// A resume on another connection took the session over: it goes on there, not here.
    SessionTakenOver,
    /// A server-side failure.
    Internal,
}

impl ErrorCode {
    /// Every code, in documentation order.
    pub const ALL: [ErrorCode; 25] = [
        ErrorCode::BadJson,
        ErrorCode::UnknownType,
        ErrorCode::BadField,
        ErrorCode::UnexpectedMessage,
        ErrorCode::AudioBeforeStart,
        ErrorCode::UnsupportedVersion,
        ErrorCode::UnsupportedRate,
        ErrorCode::UnsupportedEncoding,
        ErrorCode::BadChannels,
        ErrorCode::OddByteCount,
        ErrorCode::NonFiniteAudio,
        ErrorCode::EmptyAudio,
        ErrorCode::MessageTooLarge,
        ErrorCode::SessionTooLong,
        ErrorCode::BadWords,
        ErrorCode::BinaryAfterEnd,
        ErrorCode::TooManySessions,
        ErrorCode::Unauthorized,
        ErrorCode::IdleTimeout,
        ErrorCode::SlowConsumer,
        ErrorCode::UnknownSession,
        ErrorCode::BadResume,
        ErrorCode::ShuttingDown,
        ErrorCode::SessionTakenOver,
        ErrorCode::Internal,
    ];

    /// The `snake_case` wire name.
    pub const fn as_str(self) -> &'static str {
        match self {
            ErrorCode::BadJson => "bad_json",
            ErrorCode::UnknownType => "unknown_type",
            ErrorCode::BadField => "bad_field",
            ErrorCode::UnexpectedMessage => "unexpected_message",
            ErrorCode::AudioBeforeStart => "audio_before_start",
            ErrorCode::UnsupportedVersion => "unsupported_version",
            ErrorCode::UnsupportedRate => "unsupported_rate",
            ErrorCode::UnsupportedEncoding => "unsupported_encoding",
            ErrorCode::BadChannels => "bad_channels",
            ErrorCode::OddByteCount => "odd_byte_count",
            ErrorCode::NonFiniteAudio => "non_finite_audio",
            ErrorCode::EmptyAudio => "empty_audio",
            ErrorCode::MessageTooLarge => "message_too_large",
            ErrorCode::SessionTooLong => "session_too_long",
            ErrorCode::BadWords => "bad_words",
            ErrorCode::BinaryAfterEnd => "binary_after_end",
            ErrorCode::TooManySessions => "too_many_sessions",
            ErrorCode::Unauthorized => "unauthorized",
            ErrorCode::IdleTimeout => "idle_timeout",
            ErrorCode::SlowConsumer => "slow_consumer",
            ErrorCode::UnknownSession => "unknown_session",
            ErrorCode::BadResume => "bad_resume",
            ErrorCode::ShuttingDown => "shutting_down",
            ErrorCode::SessionTakenOver => "session_taken_over",
            ErrorCode::Internal => "internal",
        }
    }

    /// The websocket close code the server uses after reporting this error.
    pub const fn close_code(self) -> CloseCode {
        match self {
            ErrorCode::BadJson
            | ErrorCode::UnknownType
            | ErrorCode::BadField
            | ErrorCode::UnexpectedMessage
            | ErrorCode::AudioBeforeStart
            | ErrorCode::UnsupportedVersion
            | ErrorCode::UnsupportedRate
            | ErrorCode::UnsupportedEncoding
            | ErrorCode::BadChannels
            | ErrorCode::OddByteCount
            | ErrorCode::NonFiniteAudio
            | ErrorCode::EmptyAudio
            | ErrorCode::BadWords
            | ErrorCode::BinaryAfterEnd
            | ErrorCode::UnknownSession
            | ErrorCode::BadResume => CloseCode::BadInput,
            ErrorCode::Unauthorized => CloseCode::Unauthorized,
            ErrorCode::IdleTimeout => CloseCode::IdleTimeout,
            ErrorCode::MessageTooLarge | ErrorCode::SessionTooLong => CloseCode::TooLarge,
            ErrorCode::TooManySessions | ErrorCode::SlowConsumer => CloseCode::Busy,
            ErrorCode::ShuttingDown => CloseCode::GoingAway,
            ErrorCode::SessionTakenOver => CloseCode::TakenOver,
            ErrorCode::Internal => CloseCode::Internal,
        }
    }
}

impl fmt::Display for ErrorCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Error returned when parsing an unknown [`ErrorCode`] name.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
#[error("unknown error code {0:?}")]
pub struct UnknownErrorCode(pub String);

impl FromStr for ErrorCode {
    type Err = UnknownErrorCode;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        ErrorCode::ALL
            .into_iter()
            .find(|code| code.as_str() == s)
            .ok_or_else(|| UnknownErrorCode(s.to_owned()))
    }
}

impl Serialize for ErrorCode {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        serializer.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for ErrorCode {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        let name = String::deserialize(deserializer)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

/// Websocket close codes used by the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CloseCode {
    /// 1000: the session finished (`done` + `status ok`).
    Normal,
    /// 1001: the server is shutting down.
    GoingAway,
    /// 4400: bad input (malformed, invalid or out-of-order client message).
    BadInput,
    /// 4401: authentication failed.
    Unauthorized,
    /// 4408: the client was idle too long.
    IdleTimeout,
    /// 4409: the session was taken over by a resume on another connection.
    TakenOver,
    /// 4413: a message or the session is too large.
    TooLarge,
    /// 4429: the server is busy, or the client does not keep up.
    Busy,
    /// 4500: internal server error.
    Internal,
}

impl CloseCode {
    /// Every close code, in numeric order.
    pub const ALL: [CloseCode; 9] = [
        CloseCode::Normal,
        CloseCode::GoingAway,
        CloseCode::BadInput,
        CloseCode::Unauthorized,
        CloseCode::IdleTimeout,
        CloseCode::TakenOver,
        CloseCode::TooLarge,
        CloseCode::Busy,
        CloseCode::Internal,
    ];

    /// The numeric websocket close code.
    pub const fn as_u16(self) -> u16 {
        match self {
            CloseCode::Normal => 1000,
            CloseCode::GoingAway => 1001,
            CloseCode::BadInput => 4400,
            CloseCode::Unauthorized => 4401,
            CloseCode::IdleTimeout => 4408,
            CloseCode::TakenOver => 4409,
            CloseCode::TooLarge => 4413,
            CloseCode::Busy => 4429,
            CloseCode::Internal => 4500,
        }
    }

    /// The close code with this number, if it is one of ours.
    pub fn from_u16(code: u16) -> Option<Self> {
        CloseCode::ALL.into_iter().find(|c| c.as_u16() == code)
    }
}

impl From<CloseCode> for u16 {
    fn from(code: CloseCode) -> u16 {
        code.as_u16()
    }
}

impl fmt::Display for CloseCode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.as_u16())
    }
}
