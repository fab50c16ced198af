//! Flow control between a session task and its worker.
//!
//! Every session has an output budget (`output_queue_frames`). The worker adds the frames it
//! sends, the websocket task subtracts the frames it has written to the socket. Audio waits
//! in a per-session backlog and is fed to the model only as far as the budget allows (about
//! 533 samples per frame), and at most 4 frames' worth per round, so a client may send a
//! whole utterance at once and still never has more than the budget queued. When the backlog exceeds the budget's worth of
//! audio the websocket task stops reading the client (TCP back-pressure) until the worker
//! catches up. A client that does not read at all fills the socket and hits the write timeout
//! (`slow_consumer`); the hard cap ([`SessionShared::hard_limit`]) cancels the session's
//! `overflow` token as a last resort. Nothing here blocks the async runtime: the async side
//! only awaits channel capacity.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};

use mambatalk_model::stream::session::{Frame, StreamSession};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::{Event, Pace};
use crate::metrics as m;

/// State shared between a session task and its worker.
#[derive(Debug)]
pub struct SessionShared {
    /// Frames sent by the worker and not yet written to the socket.
    pub queued: AtomicUsize,
    /// Cancelled by the worker when the output budget is exceeded.
    pub overflow: CancellationToken,
    /// Set when the session task has gone; the worker drops the session.
    pub closed: AtomicBool,
    /// The output budget in frames.
    pub limit: usize,
    /// 16 kHz samples sent to the worker and not yet fed to the model.
    pub backlog: AtomicUsize,
    /// Notified when the worker consumed backlog.
    pub progress: tokio::sync::Notify,
}

impl SessionShared {
    /// Most frames ever queued: the budget plus one backlog's worth fed at once by an
    /// interrupt plus the final flush. Only a client that never reads gets here.
    pub fn hard_limit(&self) -> usize {
        self.limit.saturating_mul(2).saturating_add(64)
    }

    /// Backlog (16 kHz samples) above which the session task stops reading client audio.
    pub fn max_backlog(&self) -> usize {
        self.limit.saturating_mul(SAMPLES_PER_FRAME)
    }
}

/// 16 kHz samples per output frame, rounded down.
pub(super) const SAMPLES_PER_FRAME: usize = 533;

/// Most 16 kHz samples fed to one session per worker round: 4 frames.
pub(super) const FEED_PER_ROUND: usize = 4 * SAMPLES_PER_FRAME;

/// A session inside a worker.
pub(super) struct Slot<'m> {
    pub(super) session: StreamSession<'m>,
    pub(super) pace: Pace,
    pub(super) events: mpsc::Sender<Event>,
    pub(super) shared: Arc<SessionShared>,
    /// 16 kHz audio received but not yet fed (waiting for output budget).
    pub(super) backlog: Vec<f32>,
    /// `end` received: finish once the backlog is fed.
    pub(super) ending: bool,
}

impl Slot<'_> {
    /// Frames of output budget left.
    pub(super) fn room(&self) -> usize {
        self.shared
            .limit
            .saturating_sub(self.shared.queued.load(Ordering::Acquire))
    }

    /// Sends frames; false when the session must be dropped (its task is gone, or it is
    /// beyond the hard cap, which throttled generation only reaches if the client never reads).
    pub(super) fn deliver(&self, frames: Vec<Frame>) -> bool {
        if frames.is_empty() {
            return true;
        }
        let n = frames.len();
        let queued = self.shared.queued.load(Ordering::Acquire);
        if queued + n > self.shared.hard_limit() {
            self.shared.overflow.cancel();
            return false;
        }
        self.shared.queued.fetch_add(n, Ordering::AcqRel);
        metrics::gauge!(m::QUEUE_DEPTH).increment(n as f64);
        match self.events.try_send(Event::Frames(frames)) {
            Ok(()) => true,
            Err(mpsc::error::TrySendError::Full(_)) => {
                self.shared.overflow.cancel();
                false
            }
            Err(mpsc::error::TrySendError::Closed(_)) => false,
        }
    }

    pub(super) fn fail(&self, message: String) {
        let _ = self.events.try_send(Event::Failed(message));
    }

    /// Feeds up to `max` backlog samples to the session.
    pub(super) fn feed(&mut self, max: usize) -> Result<bool, String> {
        let n = self.backlog.len().min(max);
        if n == 0 {
            return Ok(false);
        }
        self.session
            .feed_pcm(&self.backlog[..n])
            .map_err(|e| e.to_string())?;
        self.backlog.drain(..n);
        let _ = self
            .shared
            .backlog
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |b| {
                Some(b.saturating_sub(n))
            });
        self.shared.progress.notify_one();
        Ok(true)
    }

    /// Whether the worker has work for this session without new commands.
    pub(super) fn runnable(&self) -> bool {
        let work = match self.pace {
            Pace::Live => !self.backlog.is_empty(),
            Pace::Clip => !self.backlog.is_empty() || self.session.pending_frames() > 0,
        };
        work && self.room() > 0
    }

    /// Whether the stream has ended and everything but the final flush has been computed.
    pub(super) fn ready_to_finish(&self) -> bool {
        self.ending
            && self.backlog.is_empty()
            && (self.pace == Pace::Live || self.session.pending_frames() == 0)
    }
}
