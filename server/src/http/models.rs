//! `GET /v1/models`: the served model and its facts.

use axum::extract::State;
use axum::response::Json;
use mambatalk_protocol::{latency_frames, latency_ms};
use serde_json::json;

use crate::AppState;
use crate::resample::MODEL_RATE;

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
            // The `ready` of a 16 kHz session without a word wait (PROTOCOL §8.3).
            "latency_samples": info.latency_samples,
            "latency_frames": latency_frames(info.latency_samples, MODEL_RATE),
            "latency_ms": latency_ms(info.latency_samples, MODEL_RATE, 0),
            "uses_words": info.uses_words(),
            "vocabulary_size": info.vocab.len(),
            "fps": mambatalk_protocol::FPS,
            "sample_rate": MODEL_RATE,
            "summary": {
                "pre_frames": g.get("pre_frames"),
                "vae_codebook_size": g.get("vae_codebook_size"),
                "stream": g.get("stream"),
            },
            "config": info.config,
        }]
    }))
}
