//! The JSON form of a frame batch (PROTOCOL §5.2): encoding through serde, decoding with
//! the field-path errors of the protocol's JSON reader.

use serde::ser::{Serialize, SerializeMap, SerializeSeq, Serializer};
use serde_json::Value;

use super::{ChannelGroup, ChannelSet, FrameBatch, FrameLayout};
use crate::error::ProtocolError;
use crate::json::Fields;
use crate::rotation::RotationFormat;

impl FrameBatch {
    /// The JSON `frames` message (same as `ServerMessage::Frames(..).to_json()`).
    pub fn to_json(&self) -> String {
        crate::json_string(&FramesJson(self))
    }

    /// Decodes a JSON `frames` message (its `"type"` must be `"frames"`).
    pub fn from_json(text: &str) -> Result<Self, ProtocolError> {
        let map = crate::json::parse_object(text)?;
        match crate::json::message_type(&map)? {
            "frames" => FrameBatch::from_json_fields(&Fields::new(&map)),
            other => Err(ProtocolError::UnknownType(other.to_owned())),
        }
    }

    /// Decodes the fields of a JSON `frames` message.
    pub(crate) fn from_json_fields(f: &Fields<'_>) -> Result<Self, ProtocolError> {
        let first = f.req_u64("first").map_err(frames_error)?;
        let count = f.req_u64("count").map_err(frames_error)?;
        let rotation_name = f.req_str("rotation").map_err(frames_error)?;
        let rotation: RotationFormat =
            rotation_name
                .parse()
                .map_err(|e| ProtocolError::BadFrames {
                    field: f.path("rotation"),
                    reason: format!("{e}"),
                })?;
        let time_codes_json = f.req_array("time_codes").map_err(frames_error)?;
        let frames_json = f.req_array("frames").map_err(frames_error)?;
        let count = usize::try_from(count)
            .map_err(|_| ProtocolError::BatchTooLarge { count: usize::MAX })?;
        for (field, len) in [
            ("time_codes", time_codes_json.len()),
            ("frames", frames_json.len()),
        ] {
            if len != count {
                return Err(ProtocolError::FrameShapeMismatch {
                    field: field.into(),
                    expected: count,
                    found: len,
                });
            }
        }
        let time_codes = time_codes_json
            .iter()
            .enumerate()
            .map(|(i, v)| {
                v.as_u64().ok_or_else(|| ProtocolError::BadFrames {
                    field: format!("time_codes[{i}]"),
                    reason: "expected a non-negative integer".into(),
                })
            })
            .collect::<Result<Vec<_>, _>>()?;

        let Some(first_frame) = frames_json.first() else {
            return Err(ProtocolError::EmptyBatch);
        };
        let channels = frame_channels(first_frame, 0)?;
        if channels.is_empty() {
            return Err(ProtocolError::BadFrames {
                field: "frames[0]".into(),
                reason: "no channel group".into(),
            });
        }
        let layout = FrameLayout { channels, rotation };
        let values = frame_values(frames_json, layout)?;
        FrameBatch::new(first, layout, time_codes, values)
    }
}

/// The values of every JSON frame object, in `layout` (each frame must have exactly the
/// layout's channel groups, each of its length).
fn frame_values(frames_json: &[Value], layout: FrameLayout) -> Result<Vec<f32>, ProtocolError> {
    let FrameLayout { channels, rotation } = layout;
    let mut values = Vec::with_capacity(frames_json.len() * layout.floats_per_frame());
    for (i, frame) in frames_json.iter().enumerate() {
        if frame_channels(frame, i)? != channels {
            return Err(ProtocolError::BadFrames {
                field: format!("frames[{i}]"),
                reason: "channel groups differ from frames[0]".into(),
            });
        }
        for group in channels.groups() {
            let field = format!("frames[{i}].{}", group.name());
            let array = frame
                .get(group.name())
                .and_then(Value::as_array)
                .ok_or_else(|| ProtocolError::BadFrames {
                    field: field.clone(),
                    reason: "expected an array of numbers".into(),
                })?;
            let expected = group.len(rotation);
            if array.len() != expected {
                return Err(ProtocolError::FrameShapeMismatch {
                    field,
                    expected,
                    found: array.len(),
                });
            }
            for (j, v) in array.iter().enumerate() {
                let x = v.as_f64().ok_or_else(|| ProtocolError::BadFrames {
                    field: format!("{field}[{j}]"),
                    reason: "expected a number".into(),
                })?;
                values.push(x as f32);
            }
        }
    }
    Ok(values)
}

/// Maps a field error of a frames message to [`ProtocolError::BadFrames`].
fn frames_error(e: ProtocolError) -> ProtocolError {
    match e {
        ProtocolError::MissingField { field } => ProtocolError::BadFrames {
            field,
            reason: "missing".into(),
        },
        ProtocolError::BadField { field, reason } => ProtocolError::BadFrames { field, reason },
        other => other,
    }
}

/// The channel groups present (non-null) in one JSON frame object.
fn frame_channels(frame: &Value, index: usize) -> Result<ChannelSet, ProtocolError> {
    let object = frame.as_object().ok_or_else(|| ProtocolError::BadFrames {
        field: format!("frames[{index}]"),
        reason: "expected an object".into(),
    })?;
    let mut set = ChannelSet::NONE;
    for g in ChannelGroup::ALL {
        set.set(g, object.get(g.name()).is_some_and(|v| !v.is_null()));
    }
    Ok(set)
}

/// Serialises a batch as a JSON `frames` message.
pub(crate) struct FramesJson<'a>(pub(crate) &'a FrameBatch);

impl Serialize for FramesJson<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let b = self.0;
        let mut map = serializer.serialize_map(Some(6))?;
        map.serialize_entry("type", "frames")?;
        map.serialize_entry("first", &b.first)?;
        map.serialize_entry("count", &b.count())?;
        map.serialize_entry("rotation", &b.layout.rotation)?;
        map.serialize_entry("time_codes", &b.time_codes)?;
        map.serialize_entry("frames", &FrameList(b))?;
        map.end()
    }
}

struct FrameList<'a>(&'a FrameBatch);

impl Serialize for FrameList<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let b = self.0;
        let mut seq = serializer.serialize_seq(Some(b.count()))?;
        for i in 0..b.count() {
            seq.serialize_element(&FrameObject(b, i))?;
        }
        seq.end()
    }
}

struct FrameObject<'a>(&'a FrameBatch, usize);

impl Serialize for FrameObject<'_> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let (b, i) = (self.0, self.1);
        let mut map = serializer.serialize_map(None)?;
        for group in b.layout.channels.groups() {
            map.serialize_entry(group.name(), b.group(i, group).unwrap_or(&[]))?;
        }
        map.end()
    }
}
