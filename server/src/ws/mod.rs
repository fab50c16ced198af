//! `GET /v1/stream`: the websocket session task (protocol v1, `docs/PROTOCOL.md`).
//!
//! One task per connection runs the protocol state machine ([`session`], an explicit
//! [`session::Phase`] per state, generic over any [`Socket`] so that it is unit-tested over
//! channels): it waits for `start`, answers
//! `ready`, decodes and resamples audio (cheap, on the async runtime) and hands 16 kHz PCM to
//! its inference worker ([`crate::infer`]), and writes the frames the worker sends back as
//! JSON or binary batches. Every failure becomes `error` + `status` + the documented close
//! code. On server shutdown a streaming session is ended as if the client had sent `end`:
//! its remaining frames and `done` are sent, then `error` and `status` `shutting_down` and
//! close 1001 (a session whose client had sent `end` completes as usual: `status` completed,
//! 1000).
//!
//! Resume (PROTOCOL §11): when a connection drops before `status` (and the client did not
//! close with 1000), the task parks its [`Active`] session in the [`crate::resume::Registry`]
//! instead of dropping it. The worker keeps generating into the session's event channel (up
//! to the output budget); a `start` with `resume` on a new connection claims the session,
//! gets `ready` with `next_frame` / `received_samples`, the frames it missed from the
//! session's replay ring, and then everything else as if nothing had happened.

mod active;
mod close;
pub mod frames;
pub mod session;

#[cfg(test)]
mod tests;

use std::sync::atomic::Ordering;

use axum::extract::ws::{Message, WebSocketUpgrade};
use axum::extract::{Extension, State};
use axum::http::HeaderMap;
use axum::response::{IntoResponse, Response};
use futures_util::{Sink, Stream};
use tracing::{Instrument, info_span};

use crate::AppState;
use crate::error::ApiError;
use crate::http::{bearer_token, origin_allowed};
use crate::listen::ConnectionSlot;
use crate::metrics as m;

pub use active::Active;
pub use frames::{FrameError, motion_frame};

/// Extra bytes axum accepts above `max_message_bytes`, so that oversize messages reach us and
/// get a proper `message_too_large` close instead of a TCP reset.
pub const SIZE_SLACK: usize = 64 * 1024;

/// Both directions of a websocket connection: axum's `WebSocket`, or (in tests) a pair of
/// channels. Every `Sink` + `Stream` of [`Message`]s with axum's error type is one.
pub trait Socket:
    Sink<Message, Error = axum::Error> + Stream<Item = Result<Message, axum::Error>> + Unpin + Send
{
}

impl<T> Socket for T where
    T: Sink<Message, Error = axum::Error>
        + Stream<Item = Result<Message, axum::Error>>
        + Unpin
        + Send
{
}

/// The upgrade handler: origin check, shutdown and connection cap before the upgrade (HTTP
/// 403 / 503 with the JSON error body of PROTOCOL §14.5), everything else in-band.
///
/// The session keeps its connection's slot of `max_connections` ([`ConnectionSlot`]) and is
/// dropped at the drain deadline ([`AppState::abort`]).
pub async fn stream_handler(
    State(state): State<AppState>,
    slot: Option<Extension<ConnectionSlot>>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    if !origin_allowed(&state.config.allowed_origins, &headers) {
        m::rejected("forbidden_origin");
        return ApiError::ForbiddenOrigin(
            "the Origin header is not in the server's allow-list".into(),
        )
        .into_response();
    }
    if state.shutdown.is_cancelled() {
        m::rejected("shutting_down");
        return ApiError::ShuttingDown("the server is shutting down".into()).into_response();
    }
    // Connections that have not (yet) got a session slot are capped too, so idle sockets cannot
    // pile up; the in-band `too_many_sessions` stays the normal answer.
    let cap = state
        .config
        .max_sessions
        .saturating_mul(2)
        .saturating_add(16);
    if state.connections.load(Ordering::Relaxed) >= cap {
        m::rejected("too_many_connections");
        return ApiError::TooManyConnections(format!("{cap} connections are open")).into_response();
    }
    let header_token = bearer_token(&headers);
    let max = state.config.max_message_bytes.saturating_add(SIZE_SLACK);
    let tasks = state.tasks.clone();
    ws.max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| {
            let span = info_span!("session", id = tracing::field::Empty);
            let abort = state.abort.clone();
            let session = session::run(socket, state, header_token).instrument(span);
            tasks.track_future(async move {
                let _slot = slot;
                tokio::select! {
                    _ = session => {},
                    _ = abort.cancelled() => tracing::warn!("drain deadline: session dropped"),
                }
            })
        })
}
