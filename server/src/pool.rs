//! Inference workers.
//!
//! Each worker is a dedicated `std::thread` running inside its own 1-thread rayon pool. It
//! owns an `Arc<StreamModel>` and every [`StreamSession`] assigned to it (a session borrows the
//! model, so sessions live in a map inside the worker function). It receives [`Command`]s over a
//! bounded channel; after draining its inbox it calls [`advance_sessions`] **once** over all its
//! sessions that received audio, so concurrent sessions are stepped as one batch, and sends each
//! session's new frames over that session's bounded [`Event`] channel.
//!
//! Flow control: every session has an output budget (`output_queue_frames`). The worker adds
//! the frames it sends, the websocket task subtracts the frames it has written to the socket.
//! Audio waits in a per-session backlog and is fed to the model only as far as the budget
//! allows (about 533 samples per frame), and at most 4 frames' worth per round, so a client may send a whole utterance at once and
//! still never has more than the budget queued. When the backlog exceeds the budget's worth of
//! audio the websocket task stops reading the client (TCP back-pressure) until the worker
//! catches up. A client that does not read at all fills the socket and hits the write timeout
//! (`slow_consumer`); the hard cap ([`SessionShared::hard_limit`]) cancels the session's
//! `overflow` token as a last resort. Nothing here blocks the async runtime: the async side
//! only awaits channel capacity.

use std::collections::{HashMap, HashSet};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::time::Instant;

use mambatalk_model::stream::session::{
    Frame, SessionConfig, StreamModel, StreamSession, Word, advance_sessions,
};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use tracing::{debug, warn};

use crate::config::ModelSource;
use crate::error::ServerError;
use crate::metrics as m;

/// Capacity of each worker's command channel.
const COMMAND_QUEUE: usize = 1024;

/// What a session task asks of its worker.
#[derive(Debug)]
pub enum Command {
    /// Create the session.
    Open {
        /// Session key.
        id: u64,
        /// Model settings.
        config: SessionConfig,
        /// Where its frames go.
        events: mpsc::Sender<Event>,
        /// Budget and flags shared with the session task.
        shared: Arc<SessionShared>,
    },
    /// 16 kHz mono audio.
    Pcm(u64, Vec<f32>),
    /// Word timings (seconds on the audio clock).
    Words(u64, Vec<Word>),
    /// New speaker and/or intensity.
    Control(u64, Option<u32>, Option<f32>),
    /// Blend to rest.
    Interrupt(u64),
    /// End of stream: emit every remaining frame, then [`Event::Finished`].
    End(u64),
    /// Forget the session.
    Close(u64),
    /// Output budget was freed (wakes a worker waiting for it).
    Credit(u64),
}

/// What a worker sends back to a session task.
#[derive(Debug)]
pub enum Event {
    /// New frames, in index order, contiguous with the previous ones.
    Frames(Vec<Frame>),
    /// Every frame has been sent (after [`Command::End`]).
    Finished,
    /// The session failed inside the model (the worker has dropped it).
    Failed(String),
    /// The client's words were refused (more than the model's pending-word limit); the
    /// worker has dropped the session.
    WordsRefused(String),
}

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

/// Static facts about the served model.
#[derive(Debug, Clone)]
pub struct ModelInfo {
    /// Identifier (`ready.model`).
    pub id: String,
    /// Whether the weights are trained.
    pub trained: bool,
    /// Audio look-ahead in frames and extra samples (16 kHz).
    pub latency: (usize, usize),
    /// Declared algorithmic latency, ms.
    pub latency_ms: f64,
    /// The model configuration, as JSON.
    pub config: serde_json::Value,
    /// Word -> id of the model's vocabulary, for every session.
    pub vocab: Arc<std::collections::HashMap<String, u32>>,
}

impl ModelInfo {
    /// Whether the model was trained with words (its vocabulary is not empty).
    pub fn uses_words(&self) -> bool {
        !self.vocab.is_empty()
    }
}

struct Worker {
    tx: mpsc::Sender<Command>,
    load: Arc<AtomicUsize>,
}

/// The inference workers.
pub struct Pool {
    workers: Vec<Worker>,
    next_id: AtomicU64,
    model: Arc<StreamModel>,
    queue_frames: usize,
}

impl Pool {
    /// Starts `workers` threads serving `model`.
    pub fn start(
        model: Arc<StreamModel>,
        workers: usize,
        queue_frames: usize,
        batch_window: std::time::Duration,
    ) -> Result<Self, ServerError> {
        let mut list = Vec::with_capacity(workers);
        for index in 0..workers.max(1) {
            let (tx, rx) = mpsc::channel(COMMAND_QUEUE);
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(1)
                .thread_name(move |_| format!("mambatalk-rayon-{index}"))
                .build()
                .map_err(|e| ServerError::Worker(e.to_string()))?;
            let model = model.clone();
            std::thread::Builder::new()
                .name(format!("mambatalk-infer-{index}"))
                .spawn(move || pool.install(move || worker_loop(&model, rx, index, batch_window)))
                .map_err(|e| ServerError::Worker(e.to_string()))?;
            list.push(Worker {
                tx,
                load: Arc::new(AtomicUsize::new(0)),
            });
        }
        Ok(Pool {
            workers: list,
            next_id: AtomicU64::new(1),
            model,
            queue_frames: queue_frames.max(1),
        })
    }

    /// Number of workers.
    pub fn workers(&self) -> usize {
        self.workers.len()
    }

    /// The served model.
    pub fn model(&self) -> &Arc<StreamModel> {
        &self.model
    }

    /// Facts about the model for `/v1/models` and `ready`.
    pub fn model_info(&self, source: &ModelSource) -> ModelInfo {
        ModelInfo {
            id: source.id(),
            trained: source.trained(),
            latency: self.model.latency(),
            latency_ms: self.model.latency_ms(),
            config: serde_json::to_value(self.model.config()).unwrap_or(serde_json::Value::Null),
            vocab: Arc::new(self.model.config().vocab_map()),
        }
    }

    /// Opens a session on the least loaded worker.
    pub async fn open(&self, config: SessionConfig) -> Result<SessionHandle, ServerError> {
        let worker = self
            .workers
            .iter()
            .min_by_key(|w| w.load.load(Ordering::Relaxed))
            .ok_or_else(|| ServerError::Worker("no inference worker".into()))?;
        let id = self.next_id.fetch_add(1, Ordering::Relaxed);
        // One message per frame at worst, up to the hard cap.
        let (events_tx, events) =
            mpsc::channel(self.queue_frames.saturating_mul(2).saturating_add(72));
        let shared = Arc::new(SessionShared {
            queued: AtomicUsize::new(0),
            overflow: CancellationToken::new(),
            closed: AtomicBool::new(false),
            limit: self.queue_frames,
            backlog: AtomicUsize::new(0),
            progress: tokio::sync::Notify::new(),
        });
        worker
            .tx
            .send(Command::Open {
                id,
                config,
                events: events_tx,
                shared: shared.clone(),
            })
            .await
            .map_err(|_| ServerError::Worker("inference worker stopped".into()))?;
        worker.load.fetch_add(1, Ordering::Relaxed);
        Ok(SessionHandle {
            id,
            tx: worker.tx.clone(),
            events: Some(events),
            shared,
            load: worker.load.clone(),
        })
    }
}

/// A session task's end of its worker session. Dropping it closes the session.
#[derive(Debug)]
pub struct SessionHandle {
    id: u64,
    tx: mpsc::Sender<Command>,
    /// Frames and completion from the worker.
    pub events: Option<mpsc::Receiver<Event>>,
    /// Budget and flags shared with the worker.
    pub shared: Arc<SessionShared>,
    load: Arc<AtomicUsize>,
}

impl SessionHandle {
    /// The worker's session key.
    pub fn id(&self) -> u64 {
        self.id
    }

    async fn send(&self, cmd: Command) -> Result<(), ServerError> {
        self.tx
            .send(cmd)
            .await
            .map_err(|_| ServerError::Worker("inference worker stopped".into()))
    }

    /// Sends 16 kHz audio (waits for room in the worker's inbox).
    pub async fn pcm(&self, samples: Vec<f32>) -> Result<(), ServerError> {
        if samples.is_empty() {
            return Ok(());
        }
        self.shared
            .backlog
            .fetch_add(samples.len(), Ordering::AcqRel);
        self.send(Command::Pcm(self.id, samples)).await
    }

    /// Sends word timings.
    pub async fn words(&self, words: Vec<Word>) -> Result<(), ServerError> {
        self.send(Command::Words(self.id, words)).await
    }

    /// Changes speaker and/or intensity.
    pub async fn control(
        &self,
        speaker: Option<u32>,
        intensity: Option<f32>,
    ) -> Result<(), ServerError> {
        self.send(Command::Control(self.id, speaker, intensity))
            .await
    }

    /// Interrupts (blend to rest).
    pub async fn interrupt(&self) -> Result<(), ServerError> {
        self.send(Command::Interrupt(self.id)).await
    }

    /// Ends the stream.
    pub async fn end(&self) -> Result<(), ServerError> {
        self.send(Command::End(self.id)).await
    }

    /// Records that `frames` frames have left the output queue (written to the socket).
    pub fn sent(&self, frames: usize) {
        let before = self
            .shared
            .queued
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |q| {
                Some(q.saturating_sub(frames))
            })
            .unwrap_or(0);
        metrics::gauge!(m::QUEUE_DEPTH).decrement(frames as f64);
        // A worker may be waiting for budget to feed this session's backlog.
        if before >= self.shared.limit && self.shared.backlog.load(Ordering::Acquire) > 0 {
            let _ = self.tx.try_send(Command::Credit(self.id));
        }
    }
}

impl Drop for SessionHandle {
    fn drop(&mut self) {
        self.shared.closed.store(true, Ordering::Release);
        // Frames still queued leave the depth gauge with the session.
        let left = self.shared.queued.swap(0, Ordering::AcqRel);
        metrics::gauge!(m::QUEUE_DEPTH).decrement(left as f64);
        // Wake the worker; if its inbox is full it sees `closed` on its next round.
        let _ = self.tx.try_send(Command::Close(self.id));
        self.load.fetch_sub(1, Ordering::Relaxed);
    }
}

/// A session inside a worker.
struct Slot<'m> {
    session: StreamSession<'m>,
    events: mpsc::Sender<Event>,
    shared: Arc<SessionShared>,
    /// 16 kHz audio received but not yet fed (waiting for output budget).
    backlog: Vec<f32>,
    /// `end` received: finish once the backlog is fed.
    ending: bool,
}

impl Slot<'_> {
    /// Frames of output budget left.
    fn room(&self) -> usize {
        self.shared
            .limit
            .saturating_sub(self.shared.queued.load(Ordering::Acquire))
    }

    /// Sends frames; false when the session must be dropped (its task is gone, or it is
    /// beyond the hard cap, which throttled generation only reaches if the client never reads).
    fn deliver(&self, frames: Vec<Frame>) -> bool {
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

    fn fail(&self, message: String) {
        let _ = self.events.try_send(Event::Failed(message));
    }

    /// Feeds up to `max` backlog samples to the session.
    fn feed(&mut self, max: usize) -> Result<bool, String> {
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
    fn runnable(&self) -> bool {
        !self.backlog.is_empty() && self.room() > 0
    }
}

/// 16 kHz samples per output frame, rounded down.
const SAMPLES_PER_FRAME: usize = 533;

/// Most 16 kHz samples fed to one session per worker round: 4 frames.
const FEED_PER_ROUND: usize = 4 * SAMPLES_PER_FRAME;

/// The body of one worker thread.
fn worker_loop(
    model: &StreamModel,
    mut rx: mpsc::Receiver<Command>,
    index: usize,
    batch_window: std::time::Duration,
) {
    let mut slots: HashMap<u64, Slot<'_>> = HashMap::new();
    let mut dirty: HashSet<u64> = HashSet::new();
    let mut last_round = Instant::now();
    debug!(worker = index, "inference worker started");
    loop {
        // Block for commands only when no session can make progress by itself.
        let first = if slots.values().any(Slot::runnable) {
            match rx.try_recv() {
                Ok(cmd) => Some(cmd),
                Err(mpsc::error::TryRecvError::Empty) => None,
                Err(mpsc::error::TryRecvError::Disconnected) => break,
            }
        } else {
            match rx.blocking_recv() {
                Some(cmd) => Some(cmd),
                None => break,
            }
        };
        if let Some(cmd) = first {
            // With several sessions, rounds start at most every `batch_window`: input that
            // arrives sooner waits for the rest of the window, so that one batched step
            // serves many sessions (a lone session costs almost as much per step as dozens
            // batched). Under load a step outlasts the window and the next round starts at
            // once with everything that arrived meanwhile.
            let now = Instant::now();
            let window_end = if slots.len() > 1 {
                (last_round + batch_window).max(now)
            } else {
                now
            };
            handle(model, &mut slots, &mut dirty, cmd);
            loop {
                while let Ok(cmd) = rx.try_recv() {
                    handle(model, &mut slots, &mut dirty, cmd);
                }
                let now = Instant::now();
                if now >= window_end {
                    break;
                }
                std::thread::sleep((window_end - now).min(std::time::Duration::from_micros(500)));
            }
        }
        last_round = Instant::now();
        slots.retain(|_, s| !s.shared.closed.load(Ordering::Acquire));
        // Feed each session as much audio as its output budget allows, at most a few frames'
        // worth per round: frames leave after every round, so a client that sends a whole
        // utterance at once gets its first frames after one round, not after all of them.
        let mut failed = Vec::new();
        for (id, slot) in slots.iter_mut() {
            let budget = slot
                .room()
                .saturating_mul(SAMPLES_PER_FRAME)
                .max(if slot.room() > 0 { 1 } else { 0 })
                .min(FEED_PER_ROUND);
            match slot.feed(budget) {
                Ok(true) => {
                    dirty.insert(*id);
                }
                Ok(false) => {}
                Err(e) => {
                    slot.fail(e);
                    failed.push(*id);
                }
            }
        }
        for id in failed {
            slots.remove(&id);
            dirty.remove(&id);
        }
        advance(model, &mut slots, &mut dirty);
        // Sessions whose stream has ended and whose audio is all in: the final frames.
        let ended: Vec<u64> = slots
            .iter()
            .filter(|(_, s)| s.ending && s.backlog.is_empty())
            .map(|(id, _)| *id)
            .collect();
        for id in ended {
            if let Some(mut slot) = slots.remove(&id) {
                match slot.session.finish() {
                    Ok(frames) => {
                        if !slot.deliver(frames) {
                            continue;
                        }
                        if slot.session.is_done() {
                            let _ = slot.events.try_send(Event::Finished);
                        } else {
                            slot.fail("the session did not finish".into());
                        }
                    }
                    Err(e) => slot.fail(e.to_string()),
                }
            }
        }
    }
    debug!(worker = index, "inference worker stopped");
}

/// Applies one command. Words and interrupts compute the frames they make ready right away;
/// audio goes to the session's backlog, fed by the worker loop within the output budget.
fn handle<'m>(
    model: &'m StreamModel,
    slots: &mut HashMap<u64, Slot<'m>>,
    dirty: &mut HashSet<u64>,
    cmd: Command,
) {
    let (id, result) = match cmd {
        Command::Open {
            id,
            config,
            events,
            shared,
        } => {
            match StreamSession::new(model, config) {
                Ok(session) => {
                    slots.insert(
                        id,
                        Slot {
                            session,
                            events,
                            shared,
                            backlog: Vec::new(),
                            ending: false,
                        },
                    );
                }
                Err(e) => {
                    let _ = events.try_send(Event::Failed(e.to_string()));
                }
            }
            return;
        }
        Command::Close(id) => {
            slots.remove(&id);
            dirty.remove(&id);
            return;
        }
        Command::Credit(_) => return,
        Command::Pcm(id, pcm) => {
            let Some(slot) = slots.get_mut(&id) else {
                return;
            };
            if slot.ending {
                let n = pcm.len();
                let _ =
                    slot.shared
                        .backlog
                        .fetch_update(Ordering::AcqRel, Ordering::Acquire, |b| {
                            Some(b.saturating_sub(n))
                        });
                return;
            }
            slot.backlog.extend_from_slice(&pcm);
            return;
        }
        Command::Words(id, words) => {
            let Some(slot) = slots.get_mut(&id) else {
                return;
            };
            match slot.session.push_words(&words) {
                Err(e @ mambatalk_model::ModelError::TooManyWords { .. }) => {
                    let _ = slot.events.try_send(Event::WordsRefused(e.to_string()));
                    slots.remove(&id);
                    dirty.remove(&id);
                    return;
                }
                result => (id, result),
            }
        }
        Command::Control(id, speaker, intensity) => {
            let Some(slot) = slots.get_mut(&id) else {
                return;
            };
            (
                id,
                slot.session
                    .set_control(speaker, intensity)
                    .map(|()| Vec::new()),
            )
        }
        Command::Interrupt(id) => {
            let Some(slot) = slots.get_mut(&id) else {
                return;
            };
            // The interrupt refers to all audio received so far: feed the whole backlog.
            let all = slot.backlog.len();
            if let Err(e) = slot.feed(all) {
                slot.fail(e);
                slots.remove(&id);
                dirty.remove(&id);
                return;
            }
            dirty.remove(&id);
            (id, slot.session.interrupt())
        }
        Command::End(id) => {
            if let Some(slot) = slots.get_mut(&id) {
                slot.ending = true;
            }
            return;
        }
    };
    let keep = match (slots.get(&id), result) {
        (Some(slot), Ok(frames)) => slot.deliver(frames),
        (Some(slot), Err(e)) => {
            slot.fail(e.to_string());
            false
        }
        (None, _) => false,
    };
    if !keep {
        slots.remove(&id);
        dirty.remove(&id);
    }
}

/// One batched step over every session that received audio since the last step.
fn advance<'m>(
    model: &'m StreamModel,
    slots: &mut HashMap<u64, Slot<'m>>,
    dirty: &mut HashSet<u64>,
) {
    if dirty.is_empty() {
        return;
    }
    let mut ids = Vec::with_capacity(dirty.len());
    let mut sessions: Vec<&mut StreamSession<'m>> = Vec::with_capacity(dirty.len());
    for (id, slot) in slots.iter_mut() {
        if dirty.contains(id) {
            ids.push(*id);
            sessions.push(&mut slot.session);
        }
    }
    dirty.clear();
    if sessions.is_empty() {
        return;
    }
    let started = Instant::now();
    let result = advance_sessions(model, &mut sessions);
    metrics::histogram!(m::STEP_SECONDS).record(started.elapsed().as_secs_f64());
    metrics::histogram!(m::STEP_BATCH).record(sessions.len() as f64);
    drop(sessions);
    let outputs: Vec<(u64, Result<Vec<Frame>, String>)> = match result {
        Ok(frames) => ids.into_iter().zip(frames.into_iter().map(Ok)).collect(),
        Err(e) => {
            // Isolate the failure: step each session alone so one bad session cannot
            // take the others down.
            warn!("batched step failed ({e}); retrying sessions one by one");
            ids.into_iter()
                .map(|id| {
                    let r = match slots.get_mut(&id) {
                        Some(slot) => advance_sessions(model, &mut [&mut slot.session])
                            .map(|mut v| v.pop().unwrap_or_default())
                            .map_err(|e| e.to_string()),
                        None => Ok(Vec::new()),
                    };
                    (id, r)
                })
                .collect()
        }
    };
    for (id, out) in outputs {
        let keep = match (slots.get(&id), out) {
            (Some(slot), Ok(frames)) => slot.deliver(frames),
            (Some(slot), Err(e)) => {
                slot.fail(e);
                false
            }
            (None, _) => true,
        };
        if !keep {
            slots.remove(&id);
        }
    }
}
