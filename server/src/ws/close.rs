//! How a session ends: its [`Outcome`], and the closing messages and close handshake of each.
//! Also the socket writes with their time limits.

use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message};
use futures_util::{SinkExt, StreamExt};
use mambatalk_protocol::{ErrorCode, ErrorMessage, ServerMessage, Status};
use tokio::time::timeout;
use tracing::{debug, info};

use super::Socket;
use crate::error::SessionError as Failure;
use crate::metrics as m;

/// Shortest time the closing messages (`error`/`status`/close) may take to be written: a
/// slow consumer gets this long to read them.
const FINAL_WRITE_TIMEOUT: Duration = Duration::from_secs(5);
/// How long the server waits for the client's close reply after closing.
const CLOSE_LINGER: Duration = Duration::from_secs(2);

/// How the session loop ended.
pub(super) enum Outcome {
    /// Every frame was sent: `done`, `status`, close.
    Completed,
    /// A fatal error: `error`, `status`, close with its code.
    Failed(Failure),
    /// The connection is gone; nothing can be sent. The session is resumable.
    Gone,
    /// The client closed with 1000 before the end: the session is abandoned.
    Abandoned,
    /// A resume on another connection claimed the session: `error`/`status`
    /// `session_taken_over`, close 4409.
    TakenOver,
    /// Shutdown ended the stream before the client's `end`: every frame of the received
    /// audio and `done` were sent; `error`/`status` `shutting_down`, close 1001.
    Drained,
}

/// Sends `error` and `status` (`ok: false`) with `code`; returns the close code and reason.
async fn send_failure<S: Socket>(
    socket: &mut S,
    code: ErrorCode,
    message: impl Into<String>,
    write_timeout: Duration,
) -> (u16, &'static str) {
    let error = ServerMessage::Error(ErrorMessage::new(code, message));
    let _ = send_text(socket, error.to_json(), write_timeout).await;
    let status = ServerMessage::Status(Status::failed(code));
    let _ = send_text(socket, status.to_json(), write_timeout).await;
    (code.close_code().as_u16(), code.as_str())
}

/// Sends the closing messages of an outcome and closes the socket.
pub(super) async fn finish<S: Socket>(mut socket: S, outcome: Outcome, write_timeout: Duration) {
    let write_timeout = write_timeout.max(FINAL_WRITE_TIMEOUT);
    let (code, reason) = match outcome {
        Outcome::Gone => {
            debug!("connection lost");
            return;
        }
        Outcome::Abandoned => (1000, "abandoned"),
        Outcome::TakenOver => {
            let message =
                "a resume on another connection took this session over; it continues there";
            send_failure(
                &mut socket,
                ErrorCode::SessionTakenOver,
                message,
                write_timeout,
            )
            .await
        }
        Outcome::Completed => {
            let _ = send_text(
                &mut socket,
                ServerMessage::Status(Status::completed()).to_json(),
                write_timeout,
            )
            .await;
            (1000, "completed")
        }
        Outcome::Drained => {
            let code = ErrorCode::ShuttingDown;
            m::rejected(code.as_str());
            let message = "the server is shutting down: every frame of the audio received was sent, the session cannot continue";
            send_failure(&mut socket, code, message, write_timeout).await
        }
        Outcome::Failed(f) => {
            m::rejected(f.code.as_str());
            info!(code = f.code.as_str(), "session failed: {}", f.message);
            send_failure(&mut socket, f.code, f.message, write_timeout).await
        }
    };
    let frame = CloseFrame {
        code,
        reason: reason.into(),
    };
    if timeout(write_timeout, socket.send(Message::Close(Some(frame))))
        .await
        .is_err()
    {
        return;
    }
    // Linger until the client answers the close, so that nothing we sent is lost to a reset.
    let _ = timeout(CLOSE_LINGER, async {
        while let Some(Ok(msg)) = socket.next().await {
            if matches!(msg, Message::Close(_)) {
                break;
            }
        }
    })
    .await;
}

/// Sends a text message within `limit` (see [`send`]).
pub(super) async fn send_text<S: Socket>(
    socket: &mut S,
    text: String,
    limit: Duration,
) -> Result<(), Failure> {
    send(socket, Message::Text(text.into()), limit).await
}

/// Sends a message within `limit`: a write that fails makes the socket gone, one that takes
/// longer is a slow consumer.
pub(super) async fn send<S: Socket>(
    socket: &mut S,
    msg: Message,
    limit: Duration,
) -> Result<(), Failure> {
    match timeout(limit, socket.send(msg)).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => Err(Failure {
            gone: true,
            ..Failure::new(ErrorCode::Internal, format!("socket write failed: {e}"))
        }),
        Err(_) => Err(Failure::new(
            ErrorCode::SlowConsumer,
            "the client does not read",
        )),
    }
}
