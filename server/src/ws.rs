//! `GET /v1/stream`: the websocket session task (protocol v1, `docs/PROTOCOL.md`).
//!
//! One task per connection runs the protocol state machine: it waits for `start`, answers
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

use std::collections::VecDeque;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::State;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::http::{HeaderMap, StatusCode};
use axum::response::{IntoResponse, Response};
use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::stream::session::{Frame, SessionConfig, Word as ModelWord};
use mambatalk_protocol::{
    ClientMessage, Done, ErrorCode, ErrorMessage, FrameBatch, FrameLayout, MotionFrame,
    NUM_EXPRESSIONS, NUM_JOINTS, Ready, ServerMessage, Speaker, Start, Status, WsMessage,
    frame_count,
};
use tokio::sync::OwnedSemaphorePermit;
use tokio::time::{Instant, sleep_until, timeout};
use tokio_util::sync::CancellationToken;
use tracing::{Instrument, debug, info, info_span, warn};

use crate::AppState;
use crate::http::{bearer_token, check_token, origin_allowed};
use crate::infer::{Event, SessionHandle};
use crate::metrics as m;
use crate::resample::{MODEL_RATE, StreamResampler};
use crate::resume::Take;

/// Extra bytes axum accepts above `max_message_bytes`, so that oversize messages reach us and
/// get a proper `message_too_large` close instead of a TCP reset.
pub const SIZE_SLACK: usize = 64 * 1024;
/// Shortest time the closing messages (`error`/`status`/close) may take to be written: a
/// slow consumer gets this long to read them.
const FINAL_WRITE_TIMEOUT: Duration = Duration::from_secs(5);
/// How long the server waits for the client's close reply after closing.
const CLOSE_LINGER: Duration = Duration::from_secs(2);
/// Most frames per batch message.
const MAX_BATCH: usize = 300;
/// Estimated compute time added to `ready.latency_ms`.
const COMPUTE_MARGIN_MS: f64 = 10.0;

/// The upgrade handler: origin check and connection cap before the upgrade, everything else
/// in-band.
pub async fn stream_handler(
    State(state): State<AppState>,
    headers: HeaderMap,
    ws: WebSocketUpgrade,
) -> Response {
    if !origin_allowed(&state.config.allowed_origins, &headers) {
        m::rejected("forbidden_origin");
        return (StatusCode::FORBIDDEN, "origin not allowed").into_response();
    }
    if state.shutdown.is_cancelled() {
        m::rejected("shutting_down");
        return (StatusCode::SERVICE_UNAVAILABLE, "server is shutting down").into_response();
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
        return (StatusCode::SERVICE_UNAVAILABLE, "too many connections").into_response();
    }
    let header_token = bearer_token(&headers);
    let max = state.config.max_message_bytes.saturating_add(SIZE_SLACK);
    let tasks = state.tasks.clone();
    ws.max_message_size(max)
        .max_frame_size(max)
        .on_upgrade(move |socket| {
            let span = info_span!("session", id = tracing::field::Empty);
            tasks.track_future(run(socket, state, header_token).instrument(span))
        })
}

/// How long a resume waits for the session's old connection to hand it over.
const TAKEOVER_WAIT: Duration = Duration::from_secs(3);

/// A fatal session error.
#[derive(Debug)]
struct Failure {
    code: ErrorCode,
    message: String,
    /// The socket itself failed: nothing more can be sent (the session may be resumed).
    gone: bool,
}

impl Failure {
    fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Failure {
            code,
            message: message.into(),
            gone: false,
        }
    }
}

impl From<mambatalk_protocol::ProtocolError> for Failure {
    fn from(e: mambatalk_protocol::ProtocolError) -> Self {
        Failure::new(e.code(), e.to_string())
    }
}

impl From<crate::ServerError> for Failure {
    fn from(e: crate::ServerError) -> Self {
        Failure::new(ErrorCode::Internal, e.to_string())
    }
}

/// How the session loop ended.
enum Outcome {
    /// Every frame was sent: `done`, `status`, close.
    Completed,
    /// A fatal error: `error`, `status`, close with its code.
    Failed(Failure),
    /// The connection is gone; nothing can be sent. The session is resumable.
    Gone,
    /// The client closed with 1000 before the end: the session is abandoned.
    Abandoned,
    /// A resume on another connection claimed the session: close this one with 1001.
    TakenOver,
    /// Shutdown ended the stream before the client's `end`: every frame of the received
    /// audio and `done` were sent; `error`/`status` `shutting_down`, close 1001.
    Drained,
}

/// Counts open connections and active sessions for the metrics and the connection cap.
struct ConnGuard(Arc<std::sync::atomic::AtomicUsize>);

impl Drop for ConnGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// A started session (what a dropped connection parks for a resume).
pub struct Active {
    /// The id announced in `ready` (the resume capability).
    session_id: String,
    start: Start,
    handle: SessionHandle,
    resampler: StreamResampler,
    layout: FrameLayout,
    skeleton: Option<Skeleton>,
    /// Client sample frames received.
    received: u64,
    /// Index of the next frame to send.
    next_index: u64,
    /// Frames generated but not yet existing on the client's clock (held back).
    pending: Vec<Frame>,
    /// `end` was received (or the server is draining).
    ended: bool,
    /// Longest socket write before `slow_consumer`.
    write_timeout: Duration,
    /// The last frames sent (at most `retain`), replayed to a resuming client.
    sent: VecDeque<Frame>,
    retain: usize,
    _permit: OwnedSemaphorePermit,
    _active: ActiveGauge,
}

/// Keeps `sessions_active` right however the session ends.
struct ActiveGauge;

impl ActiveGauge {
    fn new() -> Self {
        metrics::gauge!(m::SESSIONS_ACTIVE).increment(1.0);
        metrics::counter!(m::SESSIONS_TOTAL).increment(1);
        ActiveGauge
    }
}

impl Drop for ActiveGauge {
    fn drop(&mut self) {
        metrics::gauge!(m::SESSIONS_ACTIVE).decrement(1.0);
    }
}

/// The body of one connection.
async fn run(mut socket: WebSocket, state: AppState, header_token: Option<String>) {
    state.connections.fetch_add(1, Ordering::Relaxed);
    let _conn = ConnGuard(state.connections.clone());
    let idle = state.config.idle_timeout;
    let mut deadline = Instant::now() + idle;
    let mut active: Option<Active> = None;
    let mut events: Option<tokio::sync::mpsc::Receiver<Event>> = None;
    let mut overflow: Option<CancellationToken> = None;
    let mut shared: Option<Arc<crate::infer::SessionShared>> = None;
    let mut draining = false;
    // The server ended the stream (shutdown) before the client sent `end`.
    let mut forced_end = false;
    let shutdown = state.shutdown.clone();
    let takeover = CancellationToken::new();

    let outcome = loop {
        // Stop reading the client while the worker has more than the output budget's worth
        // of audio waiting (TCP back-pressure instead of unbounded memory).
        let reading = shared
            .as_ref()
            .is_none_or(|s| s.backlog.load(Ordering::Acquire) <= s.max_backlog());
        let idle_applies = reading && !draining && active.as_ref().is_none_or(|a| !a.ended);
        if !reading {
            deadline = Instant::now() + idle; // waiting for us is not idleness
        }
        tokio::select! {
            biased;
            () = shutdown.cancelled(), if !draining => {
                draining = true;
                match active.as_mut() {
                    None => break Outcome::Failed(Failure::new(ErrorCode::ShuttingDown, "the server is shutting down")),
                    Some(a) => {
                        info!("shutdown: finishing the session");
                        forced_end = !a.ended;
                        if let Err(f) = a.end().await {
                            break Outcome::Failed(f);
                        }
                    }
                }
            }
            () = takeover.cancelled() => break Outcome::TakenOver,
            () = cancelled(&overflow) => {
                break Outcome::Failed(Failure::new(ErrorCode::SlowConsumer, "too many frames are waiting to be sent to the client"));
            }
            ev = recv_event(&mut events) => {
                let Some(a) = active.as_mut() else { continue };
                match ev {
                    Some(Event::Frames(frames)) => {
                        if let Err(f) = a.on_frames(frames, &mut socket).await {
                            break Outcome::Failed(f);
                        }
                    }
                    Some(Event::Finished) => break match a.flush_final(&mut socket).await {
                        Ok(()) => Outcome::Completed,
                        Err(f) => Outcome::Failed(f),
                    },
                    Some(Event::WordsRefused(message)) => break Outcome::Failed(Failure::new(ErrorCode::BadWords, message)),
                    Some(Event::Failed(message)) => {
                        warn!("model failure: {message}");
                        break Outcome::Failed(Failure::new(ErrorCode::Internal, format!("model failure: {message}")));
                    }
                    None => break Outcome::Failed(Failure::new(ErrorCode::Internal, "the inference worker stopped")),
                }
            }
            () = progress(&shared), if !reading => {}
            msg = socket.recv(), if reading => {
                let msg = match msg {
                    Some(Ok(Message::Close(Some(frame)))) if frame.code == 1000 => break Outcome::Abandoned,
                    None | Some(Err(_)) | Some(Ok(Message::Close(_))) => break Outcome::Gone,
                    Some(Ok(Message::Ping(_) | Message::Pong(_))) => continue,
                    Some(Ok(msg)) => msg,
                };
                if draining {
                    continue;
                }
                deadline = Instant::now() + idle;
                let result = match msg {
                    Message::Text(text) => {
                        on_text(text.as_str(), &state, header_token.as_deref(), &mut active, &mut socket).await
                    }
                    Message::Binary(bytes) => on_binary(&bytes, &state, &mut active, &mut socket).await,
                    _ => Ok(()),
                };
                if let Err(f) = result {
                    break Outcome::Failed(f);
                }
                if events.is_none()
                    && let Some(a) = active.as_mut()
                {
                    events = a.handle.events.take();
                    overflow = Some(a.handle.shared.overflow.clone());
                    shared = Some(a.handle.shared.clone());
                    if !state.config.resume_grace.is_zero() {
                        state.resumable.attach(&a.session_id, takeover.clone());
                    }
                }
            }
            () = sleep_until(deadline), if idle_applies => {
                break Outcome::Failed(Failure::new(ErrorCode::IdleTimeout, format!("no data message for {} s", idle.as_secs_f64())));
            }
        }
    };
    let outcome = match outcome {
        Outcome::Failed(f) if f.gone => Outcome::Gone,
        other => other,
    };
    drop(shared);
    if let Some(mut a) = active {
        let resumable = matches!(outcome, Outcome::Gone | Outcome::TakenOver)
            && !draining
            && !state.config.resume_grace.is_zero();
        if resumable {
            // The worker's events wait in the parked session for the next connection.
            a.handle.events = events.take();
            info!(
                frames_sent = a.next_index,
                "connection lost: session parked for a resume"
            );
            metrics::counter!(m::SESSIONS_PARKED).increment(1);
            let id = a.session_id.clone();
            state.resumable.park(&id, a, state.config.resume_grace);
        } else {
            state.resumable.remove(&a.session_id);
            // Free the session slot and the worker's session before the (lingering) close.
            drop(a);
        }
    }
    drop(events);
    // A stream the server cut short is not a completed session (PROTOCOL §9).
    let outcome = match outcome {
        Outcome::Completed if forced_end => Outcome::Drained,
        other => other,
    };
    finish(socket, outcome, state.config.write_timeout).await;
}

/// Resolves when the token (if any) is cancelled.
async fn cancelled(token: &Option<CancellationToken>) {
    match token {
        Some(t) => t.cancelled().await,
        None => std::future::pending().await,
    }
}

/// Resolves when the worker consumed backlog audio.
async fn progress(shared: &Option<Arc<crate::infer::SessionShared>>) {
    match shared {
        Some(s) => s.progress.notified().await,
        None => std::future::pending().await,
    }
}

/// The next worker event (pending forever before the session starts).
async fn recv_event(events: &mut Option<tokio::sync::mpsc::Receiver<Event>>) -> Option<Event> {
    match events {
        Some(rx) => rx.recv().await,
        None => std::future::pending().await,
    }
}

/// Sends the closing messages of an outcome and closes the socket.
async fn finish(mut socket: WebSocket, outcome: Outcome, write_timeout: Duration) {
    let write_timeout = write_timeout.max(FINAL_WRITE_TIMEOUT);
    let (code, reason) = match outcome {
        Outcome::Gone => {
            debug!("connection lost");
            return;
        }
        Outcome::Abandoned => (1000, "abandoned"),
        Outcome::TakenOver => (1001, "session resumed on another connection"),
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
            let _ = send_text(
                &mut socket,
                ServerMessage::Error(ErrorMessage::new(code, message)).to_json(),
                write_timeout,
            )
            .await;
            let _ = send_text(
                &mut socket,
                ServerMessage::Status(Status::failed(code)).to_json(),
                write_timeout,
            )
            .await;
            (code.close_code().as_u16(), code.as_str())
        }
        Outcome::Failed(f) => {
            m::rejected(f.code.as_str());
            info!(code = f.code.as_str(), "session failed: {}", f.message);
            let close = f.code.close_code().as_u16();
            let _ = send_text(
                &mut socket,
                ServerMessage::Error(ErrorMessage::new(f.code, f.message)).to_json(),
                write_timeout,
            )
            .await;
            let _ = send_text(
                &mut socket,
                ServerMessage::Status(Status::failed(f.code)).to_json(),
                write_timeout,
            )
            .await;
            (close, f.code.as_str())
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
        while let Some(Ok(msg)) = socket.recv().await {
            if matches!(msg, Message::Close(_)) {
                break;
            }
        }
    })
    .await;
}

async fn send_text(socket: &mut WebSocket, text: String, limit: Duration) -> Result<(), Failure> {
    send(socket, Message::Text(text.into()), limit).await
}

async fn send(socket: &mut WebSocket, msg: Message, limit: Duration) -> Result<(), Failure> {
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

/// A client text message.
async fn on_text(
    text: &str,
    state: &AppState,
    header_token: Option<&str>,
    active: &mut Option<Active>,
    socket: &mut WebSocket,
) -> Result<(), Failure> {
    let limit = state.config.max_message_bytes;
    if text.len() > limit {
        return Err(Failure::new(
            ErrorCode::MessageTooLarge,
            format!("text message of {} bytes exceeds {limit} bytes", text.len()),
        ));
    }
    let msg = ClientMessage::from_json(text)?;
    match (active.as_mut(), msg) {
        (_, ClientMessage::Ping { id }) => {
            send_text(
                socket,
                ServerMessage::Pong { id }.to_json(),
                state.config.write_timeout,
            )
            .await
        }
        (None, ClientMessage::Start(start)) if start.resume.is_some() => {
            let (mut a, next) = resume(start, state, header_token).await?;
            let mut ready = a.ready(state);
            ready.resumed = true;
            ready.next_frame = next;
            ready.received_samples = a.received;
            let sent = send_text(
                socket,
                ServerMessage::Ready(Box::new(ready)).to_json(),
                state.config.write_timeout,
            )
            .await;
            let sent = match sent {
                Ok(()) => a.replay(next, socket).await,
                Err(f) => Err(f),
            };
            // From here on the session is this connection's, whatever happens next.
            *active = Some(a);
            metrics::counter!(m::SESSIONS_RESUMED).increment(1);
            sent
        }
        (None, ClientMessage::Start(start)) => {
            let a = open(start, state, header_token).await?;
            let ready = a.ready(state);
            send_text(
                socket,
                ServerMessage::Ready(Box::new(ready)).to_json(),
                state.config.write_timeout,
            )
            .await?;
            *active = Some(a);
            Ok(())
        }
        (None, other) => Err(Failure::new(
            ErrorCode::UnexpectedMessage,
            format!("`{}` before `start`", other.type_name()),
        )),
        (Some(_), ClientMessage::Start(_)) => Err(Failure::new(
            ErrorCode::UnexpectedMessage,
            "a second `start`",
        )),
        (Some(a), ClientMessage::Words(words)) => {
            let words: Vec<ModelWord> = words
                .into_iter()
                .map(|w| ModelWord {
                    word: w.word,
                    start: w.start,
                    end: w.end,
                })
                .collect();
            if words.is_empty() {
                return Ok(());
            }
            Ok(a.handle.words(words).await?)
        }
        (Some(a), ClientMessage::Control(c)) => {
            let speaker = c
                .speaker
                .as_ref()
                .map(|s| speaker_id(s, "speaker"))
                .transpose()?;
            Ok(a.handle.control(speaker, c.intensity).await?)
        }
        (Some(a), ClientMessage::Interrupt) => Ok(a.handle.interrupt().await?),
        (Some(a), ClientMessage::End) => {
            if a.ended {
                return Ok(()); // a repeated `end` is ignored
            }
            a.end().await
        }
    }
}

/// Maps a protocol speaker to a model speaker id. This server knows no speaker names.
fn speaker_id(speaker: &Speaker, field: &str) -> Result<u32, Failure> {
    match speaker {
        Speaker::Id(id) => Ok(*id),
        Speaker::Name(name) => Err(Failure::new(
            ErrorCode::BadField,
            format!("invalid field `{field}`: unknown speaker name {name:?}"),
        )),
    }
}

/// A client binary (audio) message.
async fn on_binary(
    bytes: &[u8],
    state: &AppState,
    active: &mut Option<Active>,
    socket: &mut WebSocket,
) -> Result<(), Failure> {
    let limit = state.config.max_message_bytes;
    if bytes.len() > limit {
        return Err(Failure::new(
            ErrorCode::MessageTooLarge,
            format!(
                "binary message of {} bytes exceeds {limit} bytes",
                bytes.len()
            ),
        ));
    }
    let Some(a) = active.as_mut() else {
        return Err(Failure::new(
            ErrorCode::AudioBeforeStart,
            "binary audio before `start`",
        ));
    };
    if a.ended {
        return Err(Failure::new(
            ErrorCode::BinaryAfterEnd,
            "binary audio after `end`",
        ));
    }
    let mono = a.start.audio.decode_mono(bytes)?;
    let rate = a.start.audio.sample_rate;
    a.received += mono.len() as u64;
    let max = u64::from(state.config.max_session_seconds) * u64::from(rate);
    if a.received > max {
        return Err(Failure::new(
            ErrorCode::SessionTooLong,
            format!("more than {} s of audio", state.config.max_session_seconds),
        ));
    }
    let pcm = a.resampler.process(&mono)?;
    a.handle.pcm(pcm).await?;
    // Frames held back for lack of client audio may exist now.
    a.release(socket, false).await
}

/// The bearer-token check of a `start` (header first, then `start.token`).
fn authorize(start: &Start, state: &AppState, header_token: Option<&str>) -> Result<(), Failure> {
    check_token(
        state.config.token.as_deref(),
        header_token.or(start.token.as_deref()),
    )
    .map_err(|e| Failure::new(ErrorCode::Unauthorized, e.to_string()))
}

/// Claims a parked session for a `start` with `resume`: returns it and the first frame to
/// send. A session still attached to an older connection is taken over (that connection is
/// closed with 1001). A request that does not match the session leaves it parked.
async fn resume(
    start: Start,
    state: &AppState,
    header_token: Option<&str>,
) -> Result<(Active, u64), Failure> {
    authorize(&start, state, header_token)?;
    let Some(request) = start.resume.clone() else {
        return Err(Failure::new(ErrorCode::Internal, "resume without `resume`"));
    };
    let unknown = || {
        Failure::new(
            ErrorCode::UnknownSession,
            "unknown, expired or finished session",
        )
    };
    if state.config.resume_grace.is_zero() || state.shutdown.is_cancelled() {
        return Err(unknown());
    }
    let give_up = Instant::now() + TAKEOVER_WAIT;
    let (a, deadline) = loop {
        match state.resumable.take(&request.session_id) {
            Take::Parked(a, deadline) => break (*a, deadline),
            Take::Unknown => return Err(unknown()),
            Take::Attached if Instant::now() < give_up => {
                tokio::time::sleep(Duration::from_millis(20)).await
            }
            Take::Attached => {
                return Err(Failure::new(
                    ErrorCode::BadResume,
                    "the session is still attached to another connection",
                ));
            }
        }
    };
    let next = request.next_frame();
    let problem = if a.start.audio != start.audio || a.start.output != start.output {
        Some("the resume parameters differ from the session's (sample_rate, channels, encoding, rotation, format and channel groups must match)".to_owned())
    } else if next > a.next_index {
        Some(format!(
            "last_frame {} was never sent (frames sent: {})",
            next.saturating_sub(1),
            a.next_index
        ))
    } else if next < a.next_index.saturating_sub(a.sent.len() as u64) {
        Some(format!(
            "frame {next} is no longer retained (oldest retained: {})",
            a.next_index - a.sent.len() as u64
        ))
    } else {
        None
    };
    if let Some(message) = problem {
        // Back to waiting, until the end of the grace period that began at the disconnect.
        let id = a.session_id.clone();
        state.resumable.park_until(&id, a, deadline);
        return Err(Failure::new(ErrorCode::BadResume, message));
    }
    tracing::Span::current().record("id", a.session_id.as_str());
    info!(next_frame = next, received = a.received, "session resumed");
    Ok((a, next))
}

/// Validates a `start` and opens the session.
async fn open(
    start: Start,
    state: &AppState,
    header_token: Option<&str>,
) -> Result<Active, Failure> {
    authorize(&start, state, header_token)?;
    let speaker = start
        .speaker
        .as_ref()
        .map(|s| speaker_id(s, "speaker"))
        .transpose()?
        .unwrap_or(0);
    let permit = state.slots.clone().try_acquire_owned().map_err(|_| {
        Failure::new(
            ErrorCode::TooManySessions,
            format!("all {} session slots are in use", state.config.max_sessions),
        )
    })?;
    let config = SessionConfig {
        speaker,
        intensity: start.intensity.unwrap_or(1.0),
        word_wait_ms: start.word_wait_ms.unwrap_or(0),
        vocab: (*state.model_info.vocab).clone(),
        ..SessionConfig::default()
    };
    let resampler = StreamResampler::new(start.audio.sample_rate)?;
    let handle = state.pool.open(config).await?;
    let layout = start.output.layout();
    let skeleton = start
        .output
        .channels
        .joint_positions
        .then(Skeleton::default_smplx);
    Ok(Active {
        session_id: uuid::Uuid::new_v4().to_string(),
        start,
        handle,
        resampler,
        layout,
        skeleton,
        received: 0,
        next_index: 0,
        pending: Vec::new(),
        ended: false,
        write_timeout: state.config.write_timeout,
        sent: VecDeque::new(),
        retain: state.config.output_queue_frames.max(1),
        _permit: permit,
        _active: ActiveGauge::new(),
    })
}

impl Active {
    /// The `ready` answer.
    fn ready(&self, state: &AppState) -> Ready {
        let session_id = self.session_id.clone();
        tracing::Span::current().record("id", session_id.as_str());
        let info = &state.model_info;
        let (frames, samples) = info.latency;
        // Look-ahead in 16 kHz samples past the frame's own look-ahead frames: the front-end's
        // window plus the resampler's delay and chunk.
        let extra = samples as u64 + self.resampler.latency_samples();
        let latency_frames = frames as u64 + (extra * 30).div_ceil(u64::from(MODEL_RATE));
        let latency_ms = latency_frames as f64 * 1000.0 / 30.0
            + f64::from(self.start.word_wait_ms.unwrap_or(0))
            + COMPUTE_MARGIN_MS;
        info!(
            rate = self.start.audio.sample_rate,
            format = self.start.output.format.as_str(),
            "session started"
        );
        let mut ready = Ready::new(
            session_id,
            info.id.clone(),
            &self.start,
            u32::try_from(latency_frames).unwrap_or(u32::MAX),
            latency_ms.ceil() as u32,
            state.config.limits(),
        );
        ready.uses_words = info.uses_words();
        ready
    }

    /// `end` (or a shutdown): flush the resampler and ask the worker for the rest.
    async fn end(&mut self) -> Result<(), Failure> {
        self.ended = true;
        let tail = self.resampler.flush()?;
        self.handle.pcm(tail).await?;
        Ok(self.handle.end().await?)
    }

    /// Frames from the worker: send those that exist on the client's clock, hold the rest.
    async fn on_frames(
        &mut self,
        frames: Vec<Frame>,
        socket: &mut WebSocket,
    ) -> Result<(), Failure> {
        let n = frames.len();
        self.pending.extend(frames);
        let result = self.release(socket, false).await;
        // The frames have left the worker's queue (sent, or held here).
        self.handle.sent(n);
        result
    }

    /// After the worker finished: send every frame of the stream, then `done`.
    async fn flush_final(&mut self, socket: &mut WebSocket) -> Result<(), Failure> {
        self.release(socket, true).await?;
        let rate = self.start.audio.sample_rate;
        let total = frame_count(self.received, rate);
        if self.next_index != total {
            return Err(Failure::new(
                ErrorCode::Internal,
                format!("the model produced {} of {total} frames", self.next_index),
            ));
        }
        let done = ServerMessage::Done(Done {
            total_frames: total,
            total_samples: self.received,
        });
        send_text(socket, done.to_json(), self.write_timeout).await
    }

    /// Sends the held frames whose index is below `frame_count(received)`; at the end of
    /// the stream, drops the ones beyond it (the model's 16 kHz clock can round one over).
    async fn release(&mut self, socket: &mut WebSocket, last: bool) -> Result<(), Failure> {
        let limit = frame_count(self.received, self.start.audio.sample_rate);
        let ready = self.pending.iter().take_while(|f| f.index < limit).count();
        let frames: Vec<Frame> = self.pending.drain(..ready).collect();
        if last {
            self.pending.clear();
        }
        for chunk in frames.chunks(MAX_BATCH) {
            if chunk[0].index != self.next_index {
                return Err(Failure::new(
                    ErrorCode::Internal,
                    format!(
                        "frame {} out of order (expected {})",
                        chunk[0].index, self.next_index
                    ),
                ));
            }
            // Retained before the write: a frame lost with the connection is replayed.
            self.sent.extend(chunk.iter().cloned());
            while self.sent.len() > self.retain {
                self.sent.pop_front();
            }
            self.next_index += chunk.len() as u64;
            self.send_batch(chunk, socket).await?;
            metrics::counter!(m::FRAMES_EMITTED).increment(chunk.len() as u64);
        }
        Ok(())
    }

    /// Resume: sends the retained frames from index `next` on (those the client missed).
    async fn replay(&mut self, next: u64, socket: &mut WebSocket) -> Result<(), Failure> {
        let first = self.next_index - self.sent.len() as u64;
        let skip = usize::try_from(next.saturating_sub(first)).unwrap_or(usize::MAX);
        let frames: Vec<Frame> = self.sent.iter().skip(skip).cloned().collect();
        for chunk in frames.chunks(MAX_BATCH) {
            self.send_batch(chunk, socket).await?;
        }
        Ok(())
    }

    /// One `frames` message of consecutive frames.
    async fn send_batch(&self, chunk: &[Frame], socket: &mut WebSocket) -> Result<(), Failure> {
        let Some(first) = chunk.first() else {
            return Ok(());
        };
        let motion: Vec<MotionFrame> = chunk
            .iter()
            .map(|f| motion_frame(f, self.skeleton.as_ref()))
            .collect();
        let batch = FrameBatch::from_motion(
            first.index,
            self.layout,
            self.start.audio.sample_rate,
            &motion,
        )
        .map_err(|e| Failure::new(ErrorCode::Internal, format!("frame encoding: {e}")))?;
        let msg = match batch.encode(self.start.output.format) {
            WsMessage::Text(t) => Message::Text(t.into()),
            WsMessage::Binary(b) => Message::Binary(b.into()),
        };
        send(socket, msg, self.write_timeout).await
    }
}

/// A model frame as the protocol's [`MotionFrame`] (joint positions only when asked for);
/// the websocket and `POST /v1/generate` share it.
pub(crate) fn motion_frame(f: &Frame, skeleton: Option<&Skeleton>) -> MotionFrame {
    let mut out = MotionFrame::default();
    if f.poses.len() == 3 * NUM_JOINTS {
        for (j, aa) in f.poses.chunks_exact(3).enumerate() {
            out.pose[j] = [aa[0], aa[1], aa[2]];
        }
        if let Some(s) = skeleton {
            for (dst, p) in out
                .joint_positions
                .iter_mut()
                .zip(s.forward(&f.poses, f.trans))
            {
                *dst = p;
            }
        }
    }
    let n = f.expressions.len().min(NUM_EXPRESSIONS);
    out.expression[..n].copy_from_slice(&f.expressions[..n]);
    out.trans = f.trans;
    out.contacts = f.contacts;
    out
}
