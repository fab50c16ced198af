//! The HTTP side of the server: the router (`/v1/stream` upgrades to the websocket session of
//! [`crate::ws`]; `POST /v1/generate`, [`generate`]; `/health`, `/ready`, `/metrics`,
//! `/v1/models`; the web client at `/`) and the request checks shared by every endpoint
//! ([`auth`]: bearer token, `Origin` allow-list).

pub mod auth;
pub mod generate;
pub(crate) mod health;
mod models;
mod static_files;

use axum::Router;
use axum::routing::{any, get};
use tower_http::services::ServeDir;
use tower_http::trace::TraceLayer;

use crate::AppState;
use crate::ws::stream_handler;

pub use auth::{TokenError, bearer_token, check_token, constant_time_eq, origin_allowed};

/// Builds the router of a running server.
pub fn router(state: AppState) -> Router {
    let web_root = state.config.web_root.clone();
    let mut router = Router::new()
        .route(mambatalk_protocol::STREAM_PATH, any(stream_handler))
        .route("/health", get(health::health))
        .route("/ready", get(health::ready))
        .route("/metrics", get(health::metrics))
        .route("/v1/models", get(models::models))
        .merge(generate::routes(&state));
    if let Some(dir) = web_root {
        let guard =
            // The root is resolved once; a file must resolve inside it.
            axum::middleware::from_fn_with_state(std::sync::Arc::new(dir.canonicalize().unwrap_or_else(|_| dir.clone())), static_files::static_guard);
        router = router.fallback_service(
            Router::new()
                .fallback_service(ServeDir::new(dir))
                .layer(guard),
        );
    }
    router.layer(TraceLayer::new_for_http()).with_state(state)
}
