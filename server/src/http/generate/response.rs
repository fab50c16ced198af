//! The result of a request: its [`Metadata`], the frames as websocket `frames` batches, and
//! the non-streamed response body (JSON, BEAT2 `.npz` via [`crate::export`], or BVH).

use axum::body::Body;
use axum::http::{HeaderValue, header};
use axum::response::Response;
use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::stream::session::Frame;
use mambatalk_protocol::{FrameBatch, FrameLayout, QUATERNION_ORDER, RotationFormat};
use serde::Serialize;

use super::decode::DecodedAudio;
use super::params::{ExportFormat, Params};
use crate::AppState;
use crate::error::ApiError;
use crate::export;

/// Most frames per NDJSON `frames` line (as the websocket's batches).
pub(super) use crate::ws::frames::MAX_BATCH;

/// Facts about the result, in the JSON body and the first NDJSON line.
#[derive(Debug, Serialize)]
pub(super) struct Metadata {
    pub(super) model: String,
    trained: bool,
    fps: u32,
    pub(super) sample_rate: u32,
    channels: u16,
    codec: String,
    pub(super) total_samples: u64,
    pub(super) total_frames: u64,
    duration_seconds: f64,
    speaker: u32,
    intensity: f32,
    seed: u64,
    words: usize,
    uses_words: bool,
    rotation: RotationFormat,
    quaternion_order: &'static str,
    layout: mambatalk_protocol::LayoutWire,
    joint_names: Vec<String>,
    expression_names: Vec<String>,
    contact_names: Vec<String>,
    vrm_bone_names: Vec<String>,
    vrm_expression_names: Vec<String>,
}

impl Metadata {
    /// The metadata of a request's result.
    pub(super) fn new(
        state: &AppState,
        decoded: &DecodedAudio,
        params: &Params,
        words: usize,
    ) -> Self {
        Metadata {
            model: state.model_info.id.clone(),
            trained: state.model_info.trained,
            fps: mambatalk_protocol::FPS,
            sample_rate: decoded.sample_rate,
            channels: decoded.channels,
            codec: decoded.codec.clone(),
            total_samples: decoded.samples,
            total_frames: mambatalk_protocol::frame_count(decoded.samples, decoded.sample_rate),
            duration_seconds: decoded.samples as f64 / f64::from(decoded.sample_rate),
            speaker: params.speaker,
            intensity: params.intensity,
            seed: params.seed,
            words,
            uses_words: state.model_info.uses_words(),
            rotation: params.rotation,
            quaternion_order: QUATERNION_ORDER,
            layout: mambatalk_protocol::LayoutWire::describe(&params.layout()),
            joint_names: mambatalk_protocol::skeleton::joint_names(),
            expression_names: mambatalk_protocol::expression_names(),
            contact_names: mambatalk_protocol::skeleton::contact_names(),
            vrm_bone_names: mambatalk_protocol::skeleton::vrm_bone_names(),
            vrm_expression_names: mambatalk_protocol::vrm::vrm_expression_names(),
        }
    }
}

/// The response of a non-streamed request: `body` with its content type, a
/// `Content-Disposition` file name for npz and BVH (`file_stem`, else `motion`), and the
/// `x-mambatalk-model`, `x-mambatalk-frames` and `x-mambatalk-sample-rate` headers.
pub(super) fn file_response(
    content_type: &'static str,
    body: Vec<u8>,
    format: ExportFormat,
    file_stem: Option<String>,
    metadata: &Metadata,
) -> Response {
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
        ("x-mambatalk-model", metadata.model.clone()),
        ("x-mambatalk-frames", metadata.total_frames.to_string()),
        ("x-mambatalk-sample-rate", metadata.sample_rate.to_string()),
    ] {
        if let Ok(v) = HeaderValue::from_str(&value) {
            h.insert(name, v);
        }
    }
    response
}

/// Encodes frames `first..` as one websocket `frames` batch.
pub(super) fn encode_batch(
    first: u64,
    frames: &[Frame],
    layout: FrameLayout,
    rate: u32,
    skeleton: Option<&Skeleton>,
) -> Result<FrameBatch, ApiError> {
    crate::ws::frames::frame_batch(first, frames, layout, rate, skeleton)
        .map_err(|e| ApiError::Internal(e.to_string()))
}

/// The JSON body: the metadata with the frames as one websocket `frames` batch under `batch`.
fn json_body(frames: &[Frame], metadata: &Metadata, params: &Params) -> Result<Vec<u8>, ApiError> {
    let skeleton = crate::ws::frames::skeleton_for(params.channels);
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

/// The media type of `format=glb` and `format=vrma` (a VRM Animation is a glTF binary).
const GLTF_BINARY: &str = "model/gltf-binary";

/// The response body of a non-streamed request and its content type.
pub(super) fn encode_body(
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
        ExportFormat::Glb => Ok((
            GLTF_BINARY,
            export::gltf::glb_smplx(frames, &Skeleton::default_smplx()).map_err(export)?,
        )),
        ExportFormat::Vrma => Ok((
            GLTF_BINARY,
            export::vrma::vrma(frames, &Skeleton::default_smplx()).map_err(export)?,
        )),
    }
}
