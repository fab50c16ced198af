//! Wire types and codecs of the mambatalk streaming protocol, version 1.
//!
//! A client opens a websocket on [`STREAM_PATH`] (`GET /v1/stream`), sends a `start`
//! text message, then streams raw PCM audio as binary messages (plus optional `words`,
//! `control`, `interrupt`, `ping`) and finally `end`. The server answers `ready`, then
//! streams SMPL-X motion frames at 30 fps on the audio clock (as JSON `frames` messages
//! or binary `MTF1` batches), and finishes with `done` and `status`.
//!
//! This crate is pure encoding and decoding: no I/O, no async, no model. The normative
//! description, with byte layouts and examples, is `docs/PROTOCOL.md` in the
//! repository.
//!
//! | module          | content                                                        |
//! |-----------------|----------------------------------------------------------------|
//! | [`client`]      | [`ClientMessage`], [`Start`], [`Control`], [`Resume`]           |
//! | [`server`]      | [`ServerMessage`], [`Ready`], [`Limits`], [`Done`], [`Status`]  |
//! | [`audio`]       | [`AudioEncoding`], [`decode_pcm`], [`downmix`]                  |
//! | [`words`]       | [`Word`] and the normalisation of TTS timing shapes            |
//! | [`frames`]      | [`ChannelSet`], [`FrameLayout`], [`FrameBatch`] (JSON + binary) |
//! | [`rotation`]    | [`RotationFormat`] and axis-angle conversions                  |
//! | [`clock`]       | frame ↔ sample time codes, end-of-stream frame count           |
//! | [`skeleton`]    | SMPL-X joint / expression / contact names, [`MotionFrame`]     |
//! | [`vrm`]         | VRM 1.0 bone mapping, the `vrm` group, `aa` from the jaw       |
//! | [`error`]       | [`ProtocolError`], [`ErrorCode`], [`CloseCode`]                |
//!
//! ```
//! use mambatalk_protocol::{ClientMessage, ProtocolError, ErrorCode};
//!
//! let msg = ClientMessage::from_json(r#"{"type":"start","version":1,"sample_rate":16000}"#)?;
//! let ClientMessage::Start(start) = msg else { unreachable!() };
//! assert_eq!(start.audio.sample_rate, 16000);
//!
//! let err = ClientMessage::from_json(r#"{"type":"start","version":2,"sample_rate":16000}"#)
//!     .unwrap_err();
//! assert_eq!(err.code(), ErrorCode::UnsupportedVersion);
//! assert_eq!(err.close_code().as_u16(), 4400);
//! # Ok::<(), ProtocolError>(())
//! ```

#![warn(missing_docs)]

pub mod audio;
pub mod client;
pub mod clock;
pub mod error;
pub mod frames;
mod json;
pub mod rotation;
pub mod server;
pub mod skeleton;
pub mod vrm;
pub mod words;

pub use audio::{AudioEncoding, AudioFormat, decode_pcm, downmix, encode_pcm};
pub use client::{
    ClientMessage, Control, OutputFormat, OutputOptions, Resume, Speaker, Start, validate_intensity,
};
pub use clock::{FPS, frame_count, latency_frames, latency_ms, time_code};
pub use error::{CloseCode, ErrorCode, ProtocolError};
pub use frames::{ChannelGroup, ChannelSet, FRAME_MAGIC, FrameBatch, FrameLayout};
pub use rotation::{QUATERNION_ORDER, RotationFormat};
pub use server::{Done, ErrorMessage, LayoutWire, Limits, Ready, ServerMessage, Status};
pub use skeleton::{
    CONTACT_NAMES, JOINT_NAMES, JOINT_PARENTS, MotionFrame, NUM_EXPRESSIONS, NUM_JOINTS,
    VRM_BONE_NAMES, expression_names,
};
pub use words::{Word, parse_words};

/// Version of the protocol spoken by this crate (`start.version`, `ready.version`).
pub const PROTOCOL_VERSION: u32 = 1;
/// Path of the websocket endpoint.
pub const STREAM_PATH: &str = "/v1/stream";
/// Lowest accepted `start.sample_rate`, Hz.
pub const MIN_SAMPLE_RATE: u32 = 8_000;
/// Highest accepted `start.sample_rate`, Hz.
pub const MAX_SAMPLE_RATE: u32 = 48_000;
/// Highest accepted `start.channels`.
pub const MAX_CHANNELS: u16 = 2;
/// Highest speaker id.
pub const MAX_SPEAKER_ID: u32 = 24;
/// Longest speaker name, bytes.
pub const MAX_SPEAKER_NAME_BYTES: usize = 64;
/// Highest intensity (`start.intensity`, `control.intensity`).
pub const MAX_INTENSITY: f32 = 2.0;
/// Highest `start.word_wait_ms`.
pub const MAX_WORD_WAIT_MS: u32 = 5_000;
/// Highest `start.seed` (and the HTTP `seed` parameter): `2^53 − 1`, the largest integer
/// every JSON implementation reads exactly.
pub const MAX_SEED: u64 = (1 << 53) - 1;

/// A websocket message ready to send: text (JSON) or binary.
#[derive(Debug, Clone, PartialEq)]
pub enum WsMessage {
    /// A text message.
    Text(String),
    /// A binary message.
    Binary(Vec<u8>),
}

impl FrameBatch {
    /// Encodes the batch as the session's `format` asks: a JSON `frames` text message
    /// or a binary `MTF1` message.
    pub fn encode(&self, format: OutputFormat) -> WsMessage {
        match format {
            OutputFormat::Json => WsMessage::Text(self.to_json()),
            OutputFormat::Binary => WsMessage::Binary(self.to_binary()),
        }
    }
}

/// Serialises a value whose `Serialize` implementation cannot fail.
///
/// `serde_json` only fails for failing `Serialize` impls or non-string map keys, neither
/// of which this crate has; should it ever happen, a JSON `error` message is returned
/// instead of panicking.
pub(crate) fn json_string<T: serde::Serialize>(value: &T) -> String {
    match serde_json::to_string(value) {
        Ok(text) => text,
        Err(e) => format!(
            r#"{{"type":"error","code":"internal","message":{}}}"#,
            serde_json::Value::String(e.to_string())
        ),
    }
}
