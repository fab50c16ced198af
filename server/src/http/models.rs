//! `GET /v1/models`: the served model and its facts.

use axum::extract::State;
use axum::response::Json;
use serde_json::json;

use crate::AppState;

/// The served model(s).
pub(super) async fn models(State(state): State<AppState>) -> Json<serde_json::Value> {
    let info = &state.model_info;
    let g = &info.config["generator"];
    Json(json!({
        "models": [{
            "id": info.id,
            "default": true,
            "trained": info.trained,
            "weights": if info.trained { "trained" } else { "random (seeded, untrained): motion is not meaningful" },
            "latency_ms": info.latency_ms,
            "latency_frames": info.latency.0,
            "latency_extra_samples_16k": info.latency.1,
            "uses_words": info.uses_words(),
            "vocabulary_size": info.vocab.len(),
            "fps": mambatalk_protocol::FPS,
            "sample_rate": crate::resample::MODEL_RATE,
            "summary": {
                "pre_frames": g.get("pre_frames"),
                "vae_codebook_size": g.get("vae_codebook_size"),
                "stream": g.get("stream"),
            },
            "config": info.config,
        }]
    }))
}
