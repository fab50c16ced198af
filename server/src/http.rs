//! The HTTP router: `/v1/stream` (websocket), `/health`, `/ready`, `/metrics`, `/v1/models`
//! and the web client at `/`.

use axum::Router;
use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Json, Response};
use axum::routing::{any, get};
use serde_json::json;
use tower_http::services::ServeDir;
use tower_http::trace::TraceLayer;

use crate::AppState;
use crate::ws::stream_handler;

/// Builds the router of a running server.
pub fn router(state: AppState) -> Router {
    let web_root = state.config.web_root.clone();
    let mut router = Router::new()
        .route(mambatalk_protocol::STREAM_PATH, any(stream_handler))
        .route("/health", get(health))
        .route("/ready", get(ready))
        .route("/metrics", get(metrics))
        .route("/v1/models", get(models));
    if let Some(dir) = web_root {
        router = router.fallback_service(ServeDir::new(dir));
    }
    router.layer(TraceLayer::new_for_http()).with_state(state)
}

/// 200 while the process runs.
async fn health() -> &'static str {
    "ok"
}

/// 200 once the model is loaded and the workers run (always, once the router exists), 503
/// while shutting down.
async fn ready(State(state): State<AppState>) -> Response {
    if state.shutdown.is_cancelled() {
        (StatusCode::SERVICE_UNAVAILABLE, "shutting down").into_response()
    } else if state.pool.workers() == 0 {
        (StatusCode::SERVICE_UNAVAILABLE, "no inference workers").into_response()
    } else {
        "ready".into_response()
    }
}

/// Prometheus text exposition.
async fn metrics(State(state): State<AppState>) -> Response {
    ([(header::CONTENT_TYPE, "text/plain; version=0.0.4")], state.metrics.render()).into_response()
}

/// The served model(s).
async fn models(State(state): State<AppState>) -> Json<serde_json::Value> {
    let info = &state.model_info;
    let g = &info.config["generator"];
    Json(json!({
        "models": [{
            "id": info.id,
            "default": true,
            "trained": info.trained,
            "weights": if info.trained { "checkpoint" } else { "random (seeded, untrained): motion is not meaningful" },
            "latency_ms": info.latency_ms,
            "latency_frames": info.latency.0,
            "latency_extra_samples_16k": info.latency.1,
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
