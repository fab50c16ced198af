//! Server → client text messages: [`ServerMessage`] and its parts.
//!
//! Servers encode with [`ServerMessage::to_json`]; clients written in Rust decode with
//! [`ServerMessage::from_json`] (and binary frame batches with
//! [`FrameBatch::from_binary`]).

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::PROTOCOL_VERSION;
use crate::client::{OutputFormat, Start};
use crate::clock::FPS;
use crate::error::{CloseCode, ErrorCode, ProtocolError};
use crate::frames::{ChannelGroup, ChannelSet, FrameBatch, FrameLayout, FramesJson};
use crate::json::{Fields, message_type, parse_object};
use crate::rotation::{QUATERNION_ORDER, RotationFormat};
use crate::skeleton::{contact_names, expression_names, joint_names, vrm_bone_names};
use crate::vrm::vrm_expression_names;

/// Server limits, announced in `ready.limits`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Limits {
    /// Largest client message (text or binary) in bytes; larger ones fail with
    /// `message_too_large`.
    pub max_message_bytes: u64,
    /// Longest audio a session may carry, seconds of received audio; more fails with
    /// `session_too_long`.
    pub max_session_seconds: u32,
    /// Longest gap between client data messages before `idle_timeout`.
    pub idle_timeout_seconds: u32,
    /// Most frames the server buffers for a client that does not read; more fails with
    /// `slow_consumer`. The server also retains this many sent frames for resumption.
    pub output_queue_frames: u32,
    /// How long a session survives a dropped connection, waiting for a resume.
    pub resume_grace_seconds: u32,
}

impl Default for Limits {
    /// The reference server's defaults (PROTOCOL §10): 1 MiB messages, 1 h sessions, 30 s
    /// idle timeout, 300 queued frames (10 s), 30 s resume grace period.
    fn default() -> Self {
        Limits {
            max_message_bytes: 1 << 20,
            max_session_seconds: 3600,
            idle_timeout_seconds: 30,
            output_queue_frames: 10 * FPS,
            resume_grace_seconds: 30,
        }
    }
}

/// The `ready` message: the session is open.
#[derive(Debug, Clone, PartialEq)]
pub struct Ready {
    /// Session id (use it in `start.resume.session_id`).
    pub session_id: String,
    /// Model identifier.
    pub model: String,
    /// Frames per second (always [`FPS`] in version 1).
    pub fps: u32,
    /// The client's input sample rate (echo of `start.sample_rate`), the unit of time codes.
    pub sample_rate: u32,
    /// The declared latency, ms: [`crate::clock::latency_ms`] of `latency_samples` plus
    /// `start.word_wait_ms` (computation and network come on top).
    pub latency_ms: u32,
    /// The look-ahead in whole frames ([`crate::clock::latency_frames`]): frame `i` is
    /// emitted at the latest once `frame_count(n) > i + latency_frames`.
    pub latency_frames: u32,
    /// The look-ahead in samples at `sample_rate`: frame `i` is emitted once
    /// `time_code(i) + latency_samples` samples have been received (PROTOCOL §8.3; 0 when
    /// decoded from a server that does not send it).
    pub latency_samples: u64,
    /// How frame batches are sent (echo of `start.format`).
    pub format: OutputFormat,
    /// Channel groups and rotation encoding of every frame.
    pub layout: FrameLayout,
    /// The 55 SMPL-X joint names, in pose order.
    pub joint_names: Vec<String>,
    /// The 100 expression names.
    pub expression_names: Vec<String>,
    /// The 4 contact names.
    pub contact_names: Vec<String>,
    /// The 55 VRM 1.0 humanoid bone names, in the order of the `vrm` group (empty when
    /// decoded from a server that does not send them).
    pub vrm_bone_names: Vec<String>,
    /// The VRM expression presets of the `vrm` group, in order (`["aa"]`).
    pub vrm_expression_names: Vec<String>,
    /// Server limits.
    pub limits: Limits,
    /// Whether this `ready` continues an earlier session.
    pub resumed: bool,
    /// Index of the next frame the server will send (0 for a new session).
    pub next_frame: u64,
    /// Sample frames of audio the server has received in this session; a resuming
    /// client continues sending audio from this sample (0 for a new session).
    pub received_samples: u64,
    /// Whether the served model was trained with words: `words` messages change its motion
    /// (false: an audio-only model, which ignores them).
    pub uses_words: bool,
}

impl Ready {
    /// A `ready` for a new session opened by `start`, with the standard names, whose frames
    /// need `latency_samples` samples (at `start.audio.sample_rate`) past their time codes;
    /// `latency_ms` and `latency_frames` follow from it and `start.word_wait_ms`.
    pub fn new(
        session_id: impl Into<String>,
        model: impl Into<String>,
        start: &Start,
        latency_samples: u64,
        limits: Limits,
    ) -> Self {
        let rate = start.audio.sample_rate;
        Ready {
            session_id: session_id.into(),
            model: model.into(),
            fps: FPS,
            sample_rate: rate,
            latency_ms: crate::clock::latency_ms(
                latency_samples,
                rate,
                start.word_wait_ms.unwrap_or(0),
            ),
            latency_frames: crate::clock::latency_frames(latency_samples, rate),
            latency_samples,
            format: start.output.format,
            layout: start.output.layout(),
            joint_names: joint_names(),
            expression_names: expression_names(),
            contact_names: contact_names(),
            vrm_bone_names: vrm_bone_names(),
            vrm_expression_names: vrm_expression_names(),
            limits,
            resumed: false,
            next_frame: 0,
            received_samples: 0,
            uses_words: false,
        }
    }

    fn to_wire(&self) -> ReadyWire {
        ReadyWire {
            version: PROTOCOL_VERSION,
            session_id: self.session_id.clone(),
            model: self.model.clone(),
            fps: self.fps,
            sample_rate: self.sample_rate,
            latency_ms: self.latency_ms,
            latency_frames: self.latency_frames,
            latency_samples: self.latency_samples,
            format: self.format,
            rotation: self.layout.rotation,
            quaternion_order: QUATERNION_ORDER.to_owned(),
            layout: LayoutWire::describe(&self.layout),
            joint_names: self.joint_names.clone(),
            expression_names: self.expression_names.clone(),
            contact_names: self.contact_names.clone(),
            vrm_bone_names: self.vrm_bone_names.clone(),
            vrm_expression_names: self.vrm_expression_names.clone(),
            limits: self.limits,
            resumed: self.resumed,
            next_frame: self.next_frame,
            received_samples: self.received_samples,
            uses_words: self.uses_words,
        }
    }

    fn from_wire(w: ReadyWire) -> Result<Self, ProtocolError> {
        if w.version != PROTOCOL_VERSION {
            return Err(ProtocolError::UnsupportedVersion {
                found: u64::from(w.version),
            });
        }
        if w.quaternion_order != QUATERNION_ORDER {
            return Err(ProtocolError::BadField {
                field: "quaternion_order".into(),
                reason: format!("expected {QUATERNION_ORDER:?}"),
            });
        }
        let layout = w.layout.to_layout(w.rotation)?;
        Ok(Ready {
            session_id: w.session_id,
            model: w.model,
            fps: w.fps,
            sample_rate: w.sample_rate,
            latency_ms: w.latency_ms,
            latency_frames: w.latency_frames,
            latency_samples: w.latency_samples,
            format: w.format,
            layout,
            joint_names: w.joint_names,
            expression_names: w.expression_names,
            contact_names: w.contact_names,
            vrm_bone_names: w.vrm_bone_names,
            vrm_expression_names: w.vrm_expression_names,
            limits: w.limits,
            resumed: w.resumed,
            next_frame: w.next_frame,
            received_samples: w.received_samples,
            uses_words: w.uses_words,
        })
    }
}

#[derive(Serialize, Deserialize)]
struct ReadyWire {
    version: u32,
    session_id: String,
    model: String,
    fps: u32,
    sample_rate: u32,
    latency_ms: u32,
    latency_frames: u32,
    #[serde(default)]
    latency_samples: u64,
    format: OutputFormat,
    rotation: RotationFormat,
    quaternion_order: String,
    layout: LayoutWire,
    joint_names: Vec<String>,
    expression_names: Vec<String>,
    contact_names: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    vrm_bone_names: Vec<String>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    vrm_expression_names: Vec<String>,
    limits: Limits,
    resumed: bool,
    next_frame: u64,
    received_samples: u64,
    #[serde(default)]
    uses_words: bool,
}

/// `ready.layout` (and the `layout` of `POST /v1/generate`'s metadata): where each channel
/// group sits in a frame.
#[derive(Debug, PartialEq, Serialize, Deserialize)]
pub struct LayoutWire {
    floats_per_frame: usize,
    groups: Vec<GroupWire>,
}

#[derive(Debug, PartialEq, Serialize, Deserialize)]
struct GroupWire {
    name: String,
    offset: usize,
    len: usize,
    items: usize,
    components: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    first_joint: Option<usize>,
}

impl LayoutWire {
    /// The description of `layout`.
    pub fn describe(layout: &FrameLayout) -> Self {
        let groups = layout
            .channels
            .groups()
            .map(|g| GroupWire {
                name: g.name().to_owned(),
                offset: layout.range(g).map_or(0, |r| r.start),
                len: g.len(layout.rotation),
                items: g.items(),
                components: g.components(layout.rotation),
                first_joint: g.first_joint(),
            })
            .collect();
        LayoutWire {
            floats_per_frame: layout.floats_per_frame(),
            groups,
        }
    }

    fn to_layout(&self, rotation: RotationFormat) -> Result<FrameLayout, ProtocolError> {
        let mut channels = ChannelSet::NONE;
        for (i, g) in self.groups.iter().enumerate() {
            let group =
                ChannelGroup::from_name(&g.name).ok_or_else(|| ProtocolError::BadField {
                    field: format!("layout.groups[{i}].name"),
                    reason: format!("unknown channel group {:?}", g.name),
                })?;
            channels.set(group, true);
        }
        let layout = FrameLayout::new(channels, rotation);
        if channels.is_empty() || LayoutWire::describe(&layout) != *self {
            return Err(ProtocolError::BadField {
                field: "layout".into(),
                reason: "groups, offsets or sizes disagree with the rotation format and the \
                         canonical group order"
                    .into(),
            });
        }
        Ok(layout)
    }
}

/// The `done` message: every frame has been sent.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Done {
    /// Frames emitted in the session: `frame_count(total_samples, sample_rate)`.
    pub total_frames: u64,
    /// Sample frames of audio received in the session.
    pub total_samples: u64,
}

/// The `status` message: the last text message of every session.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Status {
    /// `true` after `done`, `false` after `error`.
    pub ok: bool,
    /// `"completed"` when `ok`, else the error code (e.g. `"idle_timeout"`).
    pub reason: String,
}

impl Status {
    /// Reason of a successful session.
    pub const COMPLETED: &str = "completed";

    /// `{"ok": true, "reason": "completed"}`.
    pub fn completed() -> Self {
        Status {
            ok: true,
            reason: Status::COMPLETED.to_owned(),
        }
    }

    /// `{"ok": false, "reason": code}`.
    pub fn failed(code: ErrorCode) -> Self {
        Status {
            ok: false,
            reason: code.as_str().to_owned(),
        }
    }

    /// The close code that follows this status: 1000 if ok, else the code's close
    /// code (`None` if `reason` is not a known error code).
    pub fn close_code(&self) -> Option<CloseCode> {
        if self.ok {
            Some(CloseCode::Normal)
        } else {
            self.reason
                .parse::<ErrorCode>()
                .ok()
                .map(ErrorCode::close_code)
        }
    }
}

/// The `error` message. Always fatal: `status` and the close follow.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct ErrorMessage {
    /// Machine-readable code.
    pub code: ErrorCode,
    /// Human-readable detail (not part of the contract).
    pub message: String,
}

impl ErrorMessage {
    /// An error message with `code` and `message`.
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        ErrorMessage {
            code,
            message: message.into(),
        }
    }

    /// The websocket close code that follows.
    pub fn close_code(&self) -> CloseCode {
        self.code.close_code()
    }
}

impl From<&ProtocolError> for ErrorMessage {
    fn from(e: &ProtocolError) -> Self {
        ErrorMessage::new(e.code(), e.to_string())
    }
}

impl From<ProtocolError> for ErrorMessage {
    fn from(e: ProtocolError) -> Self {
        ErrorMessage::from(&e)
    }
}

/// A server → client text message.
#[derive(Debug, Clone, PartialEq)]
pub enum ServerMessage {
    /// `ready`: answer to `start`.
    Ready(Box<Ready>),
    /// `frames`: a frame batch in JSON (binary batches are [`FrameBatch::to_binary`]).
    Frames(FrameBatch),
    /// `done`: every frame has been sent.
    Done(Done),
    /// `status`: final outcome; the socket closes next.
    Status(Status),
    /// `error`: fatal error.
    Error(ErrorMessage),
    /// `pong`: answer to `ping`.
    Pong {
        /// The `ping`'s id.
        id: Option<u64>,
    },
}

impl ServerMessage {
    /// The `"type"` of the message.
    pub const fn type_name(&self) -> &'static str {
        match self {
            ServerMessage::Ready(_) => "ready",
            ServerMessage::Frames(_) => "frames",
            ServerMessage::Done(_) => "done",
            ServerMessage::Status(_) => "status",
            ServerMessage::Error(_) => "error",
            ServerMessage::Pong { .. } => "pong",
        }
    }

    /// Encodes the message as JSON.
    pub fn to_json(&self) -> String {
        match self {
            ServerMessage::Ready(r) => crate::json_string(&ServerWire::Ready(r.to_wire())),
            ServerMessage::Frames(b) => crate::json_string(&FramesJson(b)),
            ServerMessage::Done(d) => crate::json_string(&ServerWire::Done(d)),
            ServerMessage::Status(s) => crate::json_string(&ServerWire::Status(s)),
            ServerMessage::Error(e) => crate::json_string(&ServerWire::Error(e)),
            ServerMessage::Pong { id } => crate::json_string(&ServerWire::Pong { id: *id }),
        }
    }

    /// Decodes a server text message.
    pub fn from_json(text: &str) -> Result<Self, ProtocolError> {
        let map = parse_object(text)?;
        let kind = message_type(&map)?.to_owned();
        let f = Fields::new(&map);
        match kind.as_str() {
            "frames" => return Ok(ServerMessage::Frames(FrameBatch::from_json_fields(&f)?)),
            "pong" => {
                return Ok(ServerMessage::Pong {
                    id: f.opt_u64("id")?,
                });
            }
            "ready" | "done" | "status" | "error" => {}
            other => return Err(ProtocolError::UnknownType(other.to_owned())),
        }
        let value = Value::Object(map);
        let field_error = |e: serde_json::Error| ProtocolError::BadField {
            field: kind.clone(),
            reason: e.to_string(),
        };
        Ok(match kind.as_str() {
            "ready" => ServerMessage::Ready(Box::new(Ready::from_wire(
                serde_json::from_value(value).map_err(field_error)?,
            )?)),
            "done" => ServerMessage::Done(serde_json::from_value(value).map_err(field_error)?),
            "status" => ServerMessage::Status(serde_json::from_value(value).map_err(field_error)?),
            _ => ServerMessage::Error(serde_json::from_value(value).map_err(field_error)?),
        })
    }
}

impl From<Ready> for ServerMessage {
    fn from(r: Ready) -> Self {
        ServerMessage::Ready(Box::new(r))
    }
}

impl From<FrameBatch> for ServerMessage {
    fn from(b: FrameBatch) -> Self {
        ServerMessage::Frames(b)
    }
}

impl From<ErrorMessage> for ServerMessage {
    fn from(e: ErrorMessage) -> Self {
        ServerMessage::Error(e)
    }
}

#[derive(Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
#[allow(clippy::large_enum_variant)] // built and dropped within `to_json`
enum ServerWire<'a> {
    Ready(ReadyWire),
    Done(&'a Done),
    Status(&'a Status),
    Error(&'a ErrorMessage),
    Pong {
        #[serde(skip_serializing_if = "Option::is_none")]
        id: Option<u64>,
    },
}
