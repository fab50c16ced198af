//! The HTTP router: `/v1/stream` (websocket), `POST /v1/generate` (whole files, see
//! [`crate::generate`]), `/health`, `/ready`, `/metrics`, `/v1/models` and the web client at
//! `/`; and the request checks shared by the endpoints (bearer token, `Origin` allow-list).

use axum::Router;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode, header};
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
        .route("/v1/models", get(models))
        .merge(crate::generate::routes(&state));
    if let Some(dir) = web_root {
        let guard =
            // The root is resolved once; a file must resolve inside it.
            axum::middleware::from_fn_with_state(std::sync::Arc::new(dir.canonicalize().unwrap_or_else(|_| dir.clone())), static_guard);
        router = router.fallback_service(
            Router::new()
                .fallback_service(ServeDir::new(dir))
                .layer(guard),
        );
    }
    router.layer(TraceLayer::new_for_http()).with_state(state)
}

/// Static files: only regular files inside the web root. A path with a segment starting
/// with `.` (dotfiles, `..`), one that resolves outside the root (a symlink out of it) or to
/// anything but a regular file (a FIFO, a device) is a 404; directories serve their
/// `index.html` under the same rule.
async fn static_guard(
    State(root): State<std::sync::Arc<std::path::PathBuf>>,
    request: axum::extract::Request,
    next: axum::middleware::Next,
) -> Response {
    if static_file(&root, request.uri().path()).is_some() {
        next.run(request).await
    } else {
        (StatusCode::NOT_FOUND, "not found").into_response()
    }
}

/// The regular file inside the canonical `root` that the URL path `path` names, if any
/// ([`static_guard`]).
fn static_file(root: &std::path::Path, path: &str) -> Option<std::path::PathBuf> {
    let decoded = percent_encoding::percent_decode_str(path)
        .decode_utf8()
        .ok()?;
    let mut file = root.to_path_buf();
    for segment in decoded.split('/').filter(|s| !s.is_empty()) {
        if segment.starts_with('.') || segment.contains('\\') {
            return None;
        }
        file.push(segment);
    }
    let mut real = file.canonicalize().ok()?;
    if real.is_dir() {
        real = real.join("index.html").canonicalize().ok()?;
    }
    (real.starts_with(root) && std::fs::metadata(&real).ok()?.is_file()).then_some(real)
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
    (
        [(header::CONTENT_TYPE, "text/plain; version=0.0.4")],
        state.metrics.render(),
    )
        .into_response()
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

/// Whether the request's `Origin` passes the allow-list (an empty list, or no `Origin` header:
/// allowed; `*` in the list allows any origin).
pub fn origin_allowed(allowed: &[String], headers: &HeaderMap) -> bool {
    if allowed.is_empty() {
        return true;
    }
    match headers.get(header::ORIGIN) {
        None => true,
        Some(o) => o
            .to_str()
            .is_ok_and(|o| allowed.iter().any(|a| a == o || a == "*")),
    }
}

/// The token of an `Authorization` header; a header that is not `Bearer <token>` yields an
/// empty (never valid) token.
pub fn bearer_token(headers: &HeaderMap) -> Option<String> {
    let value = headers.get(header::AUTHORIZATION)?;
    let text = value.to_str().unwrap_or("");
    let token = text
        .strip_prefix("Bearer ")
        .or_else(|| text.strip_prefix("bearer "))
        .unwrap_or("");
    Some(token.trim().to_owned())
}

/// Why a request's token was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum TokenError {
    /// The server requires a token and none was presented.
    #[error("missing token")]
    Missing,
    /// The presented token is not the server's.
    #[error("invalid token")]
    Invalid,
}

/// Checks a presented token against the server's (`None`: no token required).
pub fn check_token(expected: Option<&str>, presented: Option<&str>) -> Result<(), TokenError> {
    let Some(expected) = expected else {
        return Ok(());
    };
    match presented {
        None => Err(TokenError::Missing),
        Some(t) if constant_time_eq(t.as_bytes(), expected.as_bytes()) => Ok(()),
        Some(_) => Err(TokenError::Invalid),
    }
}

/// Byte equality whose time does not depend on where the inputs differ.
pub fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::HeaderValue;

    #[test]
    fn tokens() {
        assert_eq!(check_token(None, None), Ok(()));
        assert_eq!(check_token(Some("s3cret"), None), Err(TokenError::Missing));
        assert_eq!(
            check_token(Some("s3cret"), Some("nope")),
            Err(TokenError::Invalid)
        );
        assert_eq!(
            check_token(Some("s3cret"), Some("")),
            Err(TokenError::Invalid)
        );
        assert_eq!(check_token(Some("s3cret"), Some("s3cret")), Ok(()));
        let mut h = HeaderMap::new();
        assert_eq!(bearer_token(&h), None);
        h.insert(
            header::AUTHORIZATION,
            HeaderValue::from_static("Bearer s3cret"),
        );
        assert_eq!(bearer_token(&h).as_deref(), Some("s3cret"));
        h.insert(header::AUTHORIZATION, HeaderValue::from_static("Basic abc"));
        assert_eq!(bearer_token(&h).as_deref(), Some(""));
    }

    #[test]
    fn origins() {
        let mut h = HeaderMap::new();
        let allowed = vec!["https://a.example".to_owned()];
        assert!(origin_allowed(&[], &h));
        assert!(origin_allowed(&allowed, &h));
        h.insert(
            header::ORIGIN,
            HeaderValue::from_static("https://b.example"),
        );
        assert!(!origin_allowed(&allowed, &h));
        assert!(origin_allowed(&["*".to_owned()], &h));
        h.insert(
            header::ORIGIN,
            HeaderValue::from_static("https://a.example"),
        );
        assert!(origin_allowed(&allowed, &h));
    }
}
