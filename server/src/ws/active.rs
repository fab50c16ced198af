//! A started session ([`Active`]): opening or resuming it, and what it does with worker
//! frames, client messages and audio. What a dropped connection parks for a resume.

use std::collections::VecDeque;
use std::time::Duration;

use axum::extract::ws::Message;
use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::stream::session::{Frame, SessionConfig, Word as ModelWord};
use mambatalk_protocol::{
    ClientMessage, Done, ErrorCode, FrameLayout, Ready, ServerMessage, Speaker, Start, WsMessage,
    frame_count,
};
use tokio::sync::OwnedSemaphorePermit;
use tokio::time::Instant;
use tracing::info;

use super::Socket;
use super::close::{send, send_text};
use super::frames::{MAX_BATCH, frame_batch};
use crate::AppState;
use crate::error::SessionError as Failure;
use crate::http::check_token;
use crate::infer::SessionHandle;
use crate::metrics as m;
use crate::resample::StreamResampler;
use crate::resume::Take;

/// How long a resume waits for the session's old connection to hand it over.
const TAKEOVER_WAIT: Duration = Duration::from_secs(3);

/// A started session (what a dropped connection parks for a resume).
pub struct Active {
    /// The id announced in `ready` (the resume capability).
    pub(super) session_id: String,
    pub(super) start: Start,
    pub(super) handle: SessionHandle,
    pub(super) resampler: StreamResampler,
    layout: FrameLayout,
    skeleton: Option<Skeleton>,
    /// Client sample frames received.
    pub(super) received: u64,
    /// Index of the next frame to send.
    pub(super) next_index: u64,
    /// Frames generated but not yet existing on the client's clock (held back).
    pending: Vec<Frame>,
    /// `end` was received (or the server is draining).
    pub(super) ended: bool,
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

/// Maps a protocol speaker to a model speaker id. This server knows no speaker names.
pub(super) fn speaker_id(speaker: &Speaker, field: &str) -> Result<u32, Failure> {
    match speaker {
        Speaker::Id(id) => Ok(*id),
        Speaker::Name(name) => Err(Failure::new(
            ErrorCode::BadField,
            format!("invalid field `{field}`: unknown speaker name {name:?}"),
        )),
    }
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
pub(super) async fn resume(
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
pub(super) async fn open(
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
        noise_seed: start.seed.unwrap_or(0),
        ..SessionConfig::default()
    };
    let resampler = StreamResampler::new(start.audio.sample_rate)?;
    let handle = state.pool.open(config, crate::infer::Pace::Live).await?;
    let layout = start.output.layout();
    let skeleton = crate::ws::frames::skeleton_for(start.output.channels);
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
    pub(super) fn ready(&self, state: &AppState) -> Ready {
        let session_id = self.session_id.clone();
        tracing::Span::current().record("id", session_id.as_str());
        let info = &state.model_info;
        let latency_samples = self.resampler.session_latency(info.latency_samples);
        info!(
            rate = self.start.audio.sample_rate,
            format = self.start.output.format.as_str(),
            "session started"
        );
        let mut ready = Ready::new(
            session_id,
            info.id.clone(),
            &self.start,
            latency_samples,
            state.config.limits(),
        );
        ready.uses_words = info.uses_words();
        ready
    }

    /// `end` (or a shutdown): flush the resampler and ask the worker for the rest.
    pub(super) async fn end(&mut self) -> Result<(), Failure> {
        self.ended = true;
        let tail = self.resampler.flush()?;
        self.handle.pcm(tail).await?;
        Ok(self.handle.end().await?)
    }

    /// Frames from the worker: send those that exist on the client's clock, hold the rest.
    pub(super) async fn on_frames<S: Socket>(
        &mut self,
        frames: Vec<Frame>,
        socket: &mut S,
    ) -> Result<(), Failure> {
        let n = frames.len();
        self.pending.extend(frames);
        let result = self.release(socket, false).await;
        // The frames have left the worker's queue (sent, or held here).
        self.handle.sent(n);
        result
    }

    /// After the worker finished: send every frame of the stream, then `done`.
    pub(super) async fn flush_final<S: Socket>(&mut self, socket: &mut S) -> Result<(), Failure> {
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
    pub(super) async fn release<S: Socket>(
        &mut self,
        socket: &mut S,
        last: bool,
    ) -> Result<(), Failure> {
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
    pub(super) async fn replay<S: Socket>(
        &mut self,
        next: u64,
        socket: &mut S,
    ) -> Result<(), Failure> {
        let first = self.next_index - self.sent.len() as u64;
        let skip = usize::try_from(next.saturating_sub(first)).unwrap_or(usize::MAX);
        let frames: Vec<Frame> = self.sent.iter().skip(skip).cloned().collect();
        for chunk in frames.chunks(MAX_BATCH) {
            self.send_batch(chunk, socket).await?;
        }
        Ok(())
    }

    /// One `frames` message of consecutive frames.
    async fn send_batch<S: Socket>(&self, chunk: &[Frame], socket: &mut S) -> Result<(), Failure> {
        let Some(first) = chunk.first() else {
            return Ok(());
        };
        let batch = frame_batch(
            first.index,
            chunk,
            self.layout,
            self.start.audio.sample_rate,
            self.skeleton.as_ref(),
        )
        .map_err(|e| Failure::new(ErrorCode::Internal, e.to_string()))?;
        let msg = match batch.encode(self.start.output.format) {
            WsMessage::Text(t) => Message::Text(t.into()),
            WsMessage::Binary(b) => Message::Binary(b.into()),
        };
        send(socket, msg, self.write_timeout).await
    }
}

impl Active {
    /// A client text message of a started session (`ping` and size checks are the caller's):
    /// `words`, `control`, `interrupt`, `end` (a repeated one is ignored); a second `start`
    /// is `unexpected_message`.
    pub(super) async fn on_client(&mut self, msg: ClientMessage) -> Result<(), Failure> {
        match msg {
            ClientMessage::Start(_) => Err(Failure::new(
                ErrorCode::UnexpectedMessage,
                "a second `start`",
            )),
            ClientMessage::Ping { .. } => Ok(()),
            ClientMessage::Words(words) => {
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
                Ok(self.handle.words(words).await?)
            }
            ClientMessage::Control(c) => {
                let speaker = c
                    .speaker
                    .as_ref()
                    .map(|s| speaker_id(s, "speaker"))
                    .transpose()?;
                Ok(self.handle.control(speaker, c.intensity).await?)
            }
            ClientMessage::Interrupt => Ok(self.handle.interrupt().await?),
            ClientMessage::End if self.ended => Ok(()),
            ClientMessage::End => self.end().await,
        }
    }

    /// A client binary (audio) message of a started session (size checked by the caller):
    /// decoded with the session's audio format, counted against `max_session_seconds`,
    /// resampled to 16 kHz and sent to the worker; then the frames that the new audio makes
    /// exist on the client's clock are sent.
    pub(super) async fn on_audio<S: Socket>(
        &mut self,
        bytes: &[u8],
        max_session_seconds: u32,
        socket: &mut S,
    ) -> Result<(), Failure> {
        if self.ended {
            return Err(Failure::new(
                ErrorCode::BinaryAfterEnd,
                "binary audio after `end`",
            ));
        }
        let mono = self.start.audio.decode_mono(bytes)?;
        let rate = self.start.audio.sample_rate;
        self.received += mono.len() as u64;
        let max = u64::from(max_session_seconds) * u64::from(rate);
        if self.received > max {
            return Err(Failure::new(
                ErrorCode::SessionTooLong,
                format!("more than {max_session_seconds} s of audio"),
            ));
        }
        let pcm = self.resampler.process(&mono)?;
        self.handle.pcm(pcm).await?;
        // Frames held back for lack of client audio may exist now.
        self.release(socket, false).await
    }
}
