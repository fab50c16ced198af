//! The session loop of one connection, written as an explicit state machine.
//!
//! | phase                  | reads from the client                  | leaves on                               |
//! |------------------------|----------------------------------------|-----------------------------------------|
//! | [`Phase::AwaitingStart`] | `start`, `ping`                      | `ready` sent → `Streaming`; else failure |
//! | [`Phase::Streaming`]   | audio, `words`, `control`, `interrupt`, `ping`, `end` | `done` sent, failure, shutdown → `Draining` |
//! | [`Phase::Draining`]    | nothing (data is ignored)              | `done` sent, failure                     |
//!
//! Every phase also ends on a dropped connection, a close from the client, or (once started)
//! a resume of the session on another connection. How it ends is an [`Outcome`], turned into
//! the closing messages and close code by `close::finish`.
//!
//! The loop is generic over [`Socket`], so that its transitions are tested over channels.

use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use axum::extract::ws::Message;
use futures_util::StreamExt;
use mambatalk_protocol::{ClientMessage, ErrorCode, ServerMessage, Start};
use tokio::sync::mpsc;
use tokio::time::{Instant, sleep_until};
use tokio_util::sync::CancellationToken;
use tracing::{info, warn};

use super::Socket;
use super::active::{Active, open, resume};
use super::close::{Outcome, finish, send_text};
use crate::AppState;
use crate::error::SessionError as Failure;
use crate::infer::{Event, SessionShared};
use crate::metrics as m;

/// Where a connection is in the protocol.
pub enum Phase {
    /// No session yet: only `start` and `ping` are valid.
    AwaitingStart,
    /// A session is open and the client's messages are read.
    Streaming(Live),
    /// The server is shutting down: the session finishes the audio it has received, client
    /// data is ignored. `forced_end`: the client had not sent `end`, so the session ends as
    /// `shutting_down` rather than completed.
    Draining {
        /// The session.
        live: Live,
        /// Whether the server ended the stream before the client's `end`.
        forced_end: bool,
    },
}

/// An open session with its worker's channels.
pub struct Live {
    active: Active,
    /// Frames and completion from the worker.
    events: mpsc::Receiver<Event>,
    /// Budget, backlog and overflow shared with the worker.
    shared: Arc<SessionShared>,
}

impl Live {
    /// Takes the worker's event channel out of the session.
    fn new(mut active: Active) -> Result<Self, Failure> {
        let events =
            active.handle.events.take().ok_or_else(|| {
                Failure::new(ErrorCode::Internal, "the session has no event channel")
            })?;
        let shared = active.handle.shared.clone();
        Ok(Live {
            active,
            events,
            shared,
        })
    }

    /// The session, with its event channel put back (to be parked for a resume).
    fn into_active(self) -> Active {
        let mut active = self.active;
        active.handle.events = Some(self.events);
        active
    }
}

/// What one turn of the loop decided.
enum Step {
    /// Same phase, next turn.
    Stay,
    /// A session was opened or resumed; `Err` if sending `ready` (or the replay) then failed.
    Started(Box<Live>, Result<(), Failure>),
    /// Shutdown: finish the session's audio.
    Drain {
        /// The client had not sent `end`.
        forced_end: bool,
    },
    /// The session is over.
    Stop(Outcome),
}

/// A connection's socket and what every phase needs.
struct Connection<'a, S> {
    socket: S,
    state: &'a AppState,
    /// The bearer token of the upgrade request, if any.
    header_token: Option<String>,
    /// When the client counts as idle (no data message).
    deadline: Instant,
    /// Cancelled when a resume on another connection claims the session.
    takeover: CancellationToken,
}

/// Counts open connections for the metrics and the connection cap.
struct ConnGuard(Arc<std::sync::atomic::AtomicUsize>);

impl Drop for ConnGuard {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// The body of one connection: runs the phases until the session is over, parks or drops
/// the session, then sends the closing messages and closes the socket.
pub async fn run<S: Socket>(socket: S, state: AppState, header_token: Option<String>) {
    state.connections.fetch_add(1, Ordering::Relaxed);
    let _conn = ConnGuard(state.connections.clone());
    let mut conn = Connection {
        socket,
        state: &state,
        header_token,
        deadline: Instant::now() + state.config.idle_timeout,
        takeover: CancellationToken::new(),
    };
    let mut phase = Phase::AwaitingStart;
    let outcome = loop {
        let step = match &mut phase {
            Phase::AwaitingStart => conn.awaiting_start().await,
            Phase::Streaming(live) => conn.streaming(live, false).await,
            Phase::Draining { live, .. } => conn.streaming(live, true).await,
        };
        match step {
            Step::Stay => {}
            Step::Started(live, result) => {
                if result.is_ok() && !state.config.resume_grace.is_zero() {
                    state
                        .resumable
                        .attach(&live.active.session_id, conn.takeover.clone());
                }
                phase = Phase::Streaming(*live);
                if let Err(f) = result {
                    break Outcome::Failed(f);
                }
            }
            Step::Drain { forced_end } => {
                if let Phase::Streaming(live) = phase {
                    phase = Phase::Draining { live, forced_end };
                }
            }
            Step::Stop(outcome) => break outcome,
        }
    };
    let outcome = settle(&state, phase, outcome);
    finish(conn.socket, outcome, state.config.write_timeout).await;
}

/// Parks the session for a resume (connection lost or taken over, not draining, resume on)
/// or drops it, and gives the outcome whose closing messages are sent.
fn settle(state: &AppState, phase: Phase, outcome: Outcome) -> Outcome {
    let outcome = match outcome {
        Outcome::Failed(f) if f.gone => Outcome::Gone,
        other => other,
    };
    let (live, draining, forced_end) = match phase {
        Phase::AwaitingStart => return outcome,
        Phase::Streaming(live) => (live, false, false),
        Phase::Draining { live, forced_end } => (live, true, forced_end),
    };
    let resumable = matches!(outcome, Outcome::Gone | Outcome::TakenOver)
        && !draining
        && !state.config.resume_grace.is_zero();
    if resumable {
        // The worker's events wait in the parked session for the next connection.
        let active = live.into_active();
        info!(
            frames_sent = active.next_index,
            "connection lost: session parked for a resume"
        );
        metrics::counter!(m::SESSIONS_PARKED).increment(1);
        let id = active.session_id.clone();
        state.resumable.park(&id, active, state.config.resume_grace);
    } else {
        state.resumable.remove(&live.active.session_id);
        // Free the session slot and the worker's session before the (lingering) close.
        drop(live);
    }
    // A stream the server cut short is not a completed session (PROTOCOL §9).
    match outcome {
        Outcome::Completed if forced_end => Outcome::Drained,
        other => other,
    }
}

/// A received websocket message, sorted: the data messages, or how the session ends.
enum Received {
    /// A text or binary message.
    Data(Message),
    /// Ping and pong frames (answered by the websocket layer).
    Control,
    /// The client closed or the connection dropped.
    End(Outcome),
}

/// Sorts what the socket gave. A message the websocket layer refused for its size (beyond
/// the slack, or a frame header declaring more) ends the session with `message_too_large`
/// in band, like one within the slack, not as a lost connection.
fn classify(msg: Option<Result<Message, axum::Error>>) -> Received {
    match msg {
        Some(Ok(Message::Close(Some(frame)))) if frame.code == 1000 => {
            Received::End(Outcome::Abandoned)
        }
        Some(Err(e)) if too_large(&e) => Received::End(Outcome::Failed(Failure::new(
            ErrorCode::MessageTooLarge,
            format!("a client message exceeds the limit of the connection ({e})"),
        ))),
        None | Some(Err(_)) | Some(Ok(Message::Close(_))) => Received::End(Outcome::Gone),
        Some(Ok(Message::Ping(_) | Message::Pong(_))) => Received::Control,
        Some(Ok(msg)) => Received::Data(msg),
    }
}

/// Whether a socket error is the websocket layer's refusal of a message or frame too large.
fn too_large(e: &axum::Error) -> bool {
    std::error::Error::source(e)
        .and_then(|inner| inner.downcast_ref::<tungstenite::Error>())
        .is_some_and(|inner| matches!(inner, tungstenite::Error::Capacity(_)))
}

/// The turn's result of a message handler.
fn stop_on_error(result: Result<(), Failure>) -> Step {
    match result {
        Ok(()) => Step::Stay,
        Err(f) => Step::Stop(Outcome::Failed(f)),
    }
}

impl<S: Socket> Connection<'_, S> {
    fn idle(&self) -> Duration {
        self.state.config.idle_timeout
    }

    fn write_timeout(&self) -> Duration {
        self.state.config.write_timeout
    }

    /// `message_too_large` for a client message above `max_message_bytes`.
    fn check_size(&self, kind: &str, len: usize) -> Result<(), Failure> {
        let limit = self.state.config.max_message_bytes;
        if len > limit {
            return Err(Failure::new(
                ErrorCode::MessageTooLarge,
                format!("{kind} message of {len} bytes exceeds {limit} bytes"),
            ));
        }
        Ok(())
    }

    /// One turn before `start`: shutdown, a client message, or the idle timeout.
    async fn awaiting_start(&mut self) -> Step {
        let shutdown = self.state.shutdown.clone();
        tokio::select! {
            biased;
            () = shutdown.cancelled() => Step::Stop(Outcome::Failed(Failure::new(
                ErrorCode::ShuttingDown,
                "the server is shutting down",
            ))),
            msg = self.socket.next() => match classify(msg) {
                Received::End(outcome) => Step::Stop(outcome),
                Received::Control => Step::Stay,
                Received::Data(msg) => {
                    self.deadline = Instant::now() + self.idle();
                    self.before_start(msg).await
                }
            },
            () = sleep_until(self.deadline) => self.idle_timeout(),
        }
    }

    fn idle_timeout(&self) -> Step {
        Step::Stop(Outcome::Failed(Failure::new(
            ErrorCode::IdleTimeout,
            format!("no data message for {} s", self.idle().as_secs_f64()),
        )))
    }

    /// A data message before `start`: `start` opens (or resumes) the session, `ping` is
    /// answered, anything else ends the connection.
    async fn before_start(&mut self, msg: Message) -> Step {
        let text = match msg {
            Message::Text(text) => text,
            Message::Binary(bytes) => {
                return Step::Stop(Outcome::Failed(
                    self.check_size("binary", bytes.len())
                        .err()
                        .unwrap_or_else(|| {
                            Failure::new(ErrorCode::AudioBeforeStart, "binary audio before `start`")
                        }),
                ));
            }
            _ => return Step::Stay,
        };
        let parsed = self
            .check_size("text", text.len())
            .and_then(|()| Ok(ClientMessage::from_json(text.as_str())?));
        match parsed {
            Err(f) => Step::Stop(Outcome::Failed(f)),
            Ok(ClientMessage::Ping { id }) => stop_on_error(self.pong(id).await),
            Ok(ClientMessage::Start(start)) if start.resume.is_some() => self.resume(start).await,
            Ok(ClientMessage::Start(start)) => self.start(start).await,
            Ok(other) => Step::Stop(Outcome::Failed(Failure::new(
                ErrorCode::UnexpectedMessage,
                format!("`{}` before `start`", other.type_name()),
            ))),
        }
    }

    async fn pong(&mut self, id: Option<u64>) -> Result<(), Failure> {
        let limit = self.write_timeout();
        send_text(
            &mut self.socket,
            ServerMessage::Pong { id }.to_json(),
            limit,
        )
        .await
    }

    /// A new session: open it, answer `ready`. A session whose `ready` could not be sent
    /// is dropped.
    async fn start(&mut self, start: Start) -> Step {
        let active = match open(start, self.state, self.header_token.as_deref()).await {
            Ok(a) => a,
            Err(f) => return Step::Stop(Outcome::Failed(f)),
        };
        let ready = active.ready(self.state);
        let limit = self.write_timeout();
        let json = ServerMessage::Ready(Box::new(ready)).to_json();
        if let Err(f) = send_text(&mut self.socket, json, limit).await {
            return Step::Stop(Outcome::Failed(f));
        }
        match Live::new(active) {
            Ok(live) => Step::Started(Box::new(live), Ok(())),
            Err(f) => Step::Stop(Outcome::Failed(f)),
        }
    }

    /// A resume: claim the parked session, answer `ready` (resumed) and replay the frames the
    /// client missed. From the claim on the session is this connection's, whatever happens.
    async fn resume(&mut self, start: Start) -> Step {
        let (mut active, next) = match resume(start, self.state, self.header_token.as_deref()).await
        {
            Ok(x) => x,
            Err(f) => return Step::Stop(Outcome::Failed(f)),
        };
        let mut ready = active.ready(self.state);
        ready.resumed = true;
        ready.next_frame = next;
        ready.received_samples = active.received;
        let limit = self.write_timeout();
        let json = ServerMessage::Ready(Box::new(ready)).to_json();
        let sent = match send_text(&mut self.socket, json, limit).await {
            Ok(()) => active.replay(next, &mut self.socket).await,
            Err(f) => Err(f),
        };
        metrics::counter!(m::SESSIONS_RESUMED).increment(1);
        match Live::new(active) {
            Ok(live) => Step::Started(Box::new(live), sent),
            Err(f) => Step::Stop(Outcome::Failed(f)),
        }
    }

    /// One turn of a started session: shutdown, takeover, overflow, a worker event, backlog
    /// progress, a client message, or the idle timeout (in this priority order).
    async fn streaming(&mut self, live: &mut Live, draining: bool) -> Step {
        // Stop reading the client while the worker has more than the output budget's worth
        // of audio waiting (TCP back-pressure instead of unbounded memory).
        let reading = live.shared.backlog.load(Ordering::Acquire) <= live.shared.max_backlog();
        let idle_applies = reading && !draining && !live.active.ended;
        if !reading {
            self.deadline = Instant::now() + self.idle(); // waiting for us is not idleness
        }
        let shutdown = self.state.shutdown.clone();
        let takeover = self.takeover.clone();
        let overflow = live.shared.overflow.clone();
        let shared = live.shared.clone();
        tokio::select! {
            biased;
            () = shutdown.cancelled(), if !draining => {
                info!("shutdown: finishing the session");
                let forced_end = !live.active.ended;
                match live.active.end().await {
                    Ok(()) => Step::Drain { forced_end },
                    Err(f) => Step::Stop(Outcome::Failed(f)),
                }
            }
            () = takeover.cancelled() => Step::Stop(Outcome::TakenOver),
            () = overflow.cancelled() => Step::Stop(Outcome::Failed(Failure::new(
                ErrorCode::SlowConsumer,
                "too many frames are waiting to be sent to the client",
            ))),
            ev = live.events.recv() => self.on_event(&mut live.active, ev).await,
            () = shared.progress.notified(), if !reading => Step::Stay,
            msg = self.socket.next(), if reading => match classify(msg) {
                Received::End(outcome) => Step::Stop(outcome),
                Received::Control => Step::Stay,
                Received::Data(_) if draining => Step::Stay,
                Received::Data(msg) => {
                    self.deadline = Instant::now() + self.idle();
                    stop_on_error(self.after_start(&mut live.active, msg).await)
                }
            },
            () = sleep_until(self.deadline), if idle_applies => self.idle_timeout(),
        }
    }

    /// A worker event: frames are sent (as far as they exist on the client's clock), the end
    /// of the stream sends the rest and `done`.
    async fn on_event(&mut self, active: &mut Active, ev: Option<Event>) -> Step {
        match ev {
            Some(Event::Frames(frames)) => {
                stop_on_error(active.on_frames(frames, &mut self.socket).await)
            }
            Some(Event::Finished) => match active.flush_final(&mut self.socket).await {
                Ok(()) => Step::Stop(Outcome::Completed),
                Err(f) => Step::Stop(Outcome::Failed(f)),
            },
            Some(Event::WordsRefused(message)) => {
                Step::Stop(Outcome::Failed(Failure::new(ErrorCode::BadWords, message)))
            }
            Some(Event::Failed(message)) => {
                warn!("model failure: {message}");
                Step::Stop(Outcome::Failed(Failure::new(
                    ErrorCode::Internal,
                    format!("model failure: {message}"),
                )))
            }
            None => Step::Stop(Outcome::Failed(Failure::new(
                ErrorCode::Internal,
                "the inference worker stopped",
            ))),
        }
    }

    /// A data message of a started session.
    async fn after_start(&mut self, active: &mut Active, msg: Message) -> Result<(), Failure> {
        match msg {
            Message::Text(text) => {
                self.check_size("text", text.len())?;
                match ClientMessage::from_json(text.as_str())? {
                    ClientMessage::Ping { id } => self.pong(id).await,
                    other => active.on_client(other).await,
                }
            }
            Message::Binary(bytes) => {
                self.check_size("binary", bytes.len())?;
                let max_seconds = self.state.config.max_session_seconds;
                active.on_audio(&bytes, max_seconds, &mut self.socket).await
            }
            _ => Ok(()),
        }
    }
}
