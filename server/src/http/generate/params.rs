//! The parameters of a `POST /v1/generate` request: the query string, or the text parts of a
//! multipart body. Every parameter is optional; unknown or repeated names are refused
//! (`bad_parameter`, 400).

use axum::http::{HeaderMap, header};
use mambatalk_protocol::{
    ChannelGroup, ChannelSet, FrameLayout, MAX_INTENSITY, MAX_SEED, MAX_SPEAKER_ID, ProtocolError,
    QUATERNION_ORDER, RotationFormat, Speaker, validate_intensity,
};

use super::NDJSON;
use crate::error::ApiError;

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
    /// glTF binary skeleton animation of the 55 SMPL-X joints.
    Glb,
    /// VRM Animation 1.0 (glTF binary with `VRMC_vrm_animation`).
    Vrma,
}

impl ExportFormat {
    fn parse(value: &str) -> Result<Self, ApiError> {
        match value {
            "json" => Ok(ExportFormat::Json),
            "npz" => Ok(ExportFormat::Npz),
            "bvh" => Ok(ExportFormat::Bvh),
            "glb" => Ok(ExportFormat::Glb),
            "vrma" => Ok(ExportFormat::Vrma),
            other => Err(ApiError::BadParameter(format!(
                "invalid parameter `format`: {other:?} (expected \"json\", \"npz\", \"bvh\", \"glb\" or \"vrma\")"
            ))),
        }
    }

    pub(super) fn as_str(self) -> &'static str {
        match self {
            ExportFormat::Json => "json",
            ExportFormat::Npz => "npz",
            ExportFormat::Bvh => "bvh",
            ExportFormat::Glb => "glb",
            ExportFormat::Vrma => "vrma",
        }
    }
}

/// Every parameter name, in documentation order.
pub(super) const PARAMETERS: [&str; 15] = [
    "format",
    "stream",
    "speaker",
    "intensity",
    "seed",
    "model",
    "rotation",
    "quaternion_order",
    "body",
    "hands",
    "face",
    "trans",
    "contacts",
    "joint_positions",
    "vrm",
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
    /// Seed of the model's sampler (`start.seed`).
    pub seed: u64,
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
            seed: 0,
            model: None,
            rotation: RotationFormat::default(),
            channels: ChannelSet::default(),
            json_options: false,
        }
    }
}

/// A protocol validation error as the `bad_parameter` refusal (400) of parameter `name`: the
/// one place where this endpoint maps a protocol error to an HTTP one.
fn protocol_error(name: &str, e: ProtocolError) -> ApiError {
    let reason = match e {
        ProtocolError::BadField { reason, .. } => reason,
        other => other.to_string(),
    };
    ApiError::BadParameter(format!("invalid parameter `{name}`: {reason}"))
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
            p.set(name, value.trim())?;
        }
        p.check()?;
        Ok(p)
    }

    /// Sets the known parameter `name` from its (trimmed) text value.
    fn set(&mut self, name: &'static str, value: &str) -> Result<(), ApiError> {
        let p = self;
        let bad = |reason: String| {
            ApiError::BadParameter(format!("invalid parameter `{name}`: {reason}"))
        };
        match name {
            "format" => p.format = ExportFormat::parse(value)?,
            "stream" => p.stream = Some(parse_bool(name, value)?),
            "speaker" => {
                let id = value.parse::<u32>().map_err(|_| {
                    bad(format!("{value:?} is not a speaker id 0..={MAX_SPEAKER_ID} (this server knows no speaker names)"))
                })?;
                Speaker::Id(id)
                    .validate(name)
                    .map_err(|e| protocol_error(name, e))?;
                p.speaker = id;
            }
            "intensity" => {
                let v = value.parse::<f32>().map_err(|_| {
                    bad(format!(
                        "{value:?} is not a number in 0.0..={MAX_INTENSITY}"
                    ))
                })?;
                validate_intensity(v, name).map_err(|e| protocol_error(name, e))?;
                p.intensity = v;
            }
            "seed" => {
                p.seed = value
                    .parse::<u64>()
                    .ok()
                    .filter(|&v| v <= MAX_SEED)
                    .ok_or_else(|| bad(format!("{value:?} is not an integer 0..={MAX_SEED}")))?;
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
                let g = ChannelGroup::from_name(group)
                    .ok_or_else(|| ApiError::Internal(format!("unhandled parameter {group}")))?;
                p.channels.set(g, parse_bool(name, value)?);
                p.json_options = true;
            }
        }
        Ok(())
    }

    /// The checks across parameters: one channel group at least, JSON-only options with
    /// `format=json` only.
    fn check(&self) -> Result<(), ApiError> {
        let p = self;
        if p.channels.is_empty() {
            return Err(ApiError::BadParameter("at least one channel group (body, hands, face, trans, contacts, joint_positions, vrm) must be enabled".into()));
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
        Ok(())
    }

    /// The frame layout of the JSON frames.
    pub fn layout(&self) -> FrameLayout {
        FrameLayout::new(self.channels, self.rotation)
    }

    /// Whether the response is NDJSON: `stream` if given, else `Accept: application/x-ndjson`
    /// with `format=json`.
    pub fn streams(&self, headers: &HeaderMap) -> bool {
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
        match self.stream {
            Some(s) => s,
            None => accept_ndjson && self.format == ExportFormat::Json,
        }
    }
}

/// `a=1&b=x%20y` -> pairs (percent-decoded, `+` = space).
pub(super) fn parse_query(query: &str) -> Result<Vec<(String, String)>, ApiError> {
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
