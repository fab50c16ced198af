//! Liveness, readiness and metrics: `/health`, `/ready`, `/metrics`.

use axum::extract::State;
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};

use crate::AppState;
use crate::error::ApiError;

/// 200 while the process runs.
pub(crate) async fn health() -> &'static str {
    "ok"
}

/// 200 once the model is loaded and the workers run (always, once the router exists); 503
/// with the JSON error body (`shutting_down`) during the drain after the shutdown signal.
pub(crate) async fn ready(State(state): State<AppState>) -> Response {
    if state.shutdown.is_cancelled() {
        ApiError::ShuttingDown("the server is draining; it takes no new work".into())
            .into_response()
    } else if state.pool.workers() == 0 {
        (StatusCode::SERVICE_UNAVAILABLE, "no inference workers").into_response()
    } else {
        "ready".into_response()
    }
}

/// Prometheus text exposition.
pub(super) async fn metrics(State(state): State<AppState>) -> Response {
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        state.metrics.render(),
    )
        .into_response()
}
