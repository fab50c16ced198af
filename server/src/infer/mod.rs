//! Inference workers ([`Pool`]) and the flow control between them and the session tasks
//! ([`flow`]).
//!
//! Each worker is a dedicated `std::thread` running inside its own 1-thread rayon pool. It
//! owns an `Arc<StreamModel>` and every `StreamSession` assigned to it (a session borrows the
//! model, so sessions live in a map inside the worker function, [`worker`]). It receives
//! [`Command`]s over a bounded channel; after draining its inbox it calls `advance_sessions`
//! **once** over all its sessions that received audio, so concurrent sessions are stepped as
//! one batch, and sends each session's new frames over that session's bounded [`Event`]
//! channel.
//!
//! A session is a websocket session ([`crate::ws`]) or a `POST /v1/generate` job
//! ([`crate::http::generate::job`]): both are placed, batched and flow-controlled alike.

pub mod flow;
mod worker;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};

use mambatalk_model::stream::session::{Frame, SessionConfig, StreamModel, Word};
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::config::ModelSource;
use crate::error::ServerError;
use crate::metrics as m;
pub use flow::SessionShared;

/// Capacity of each worker's command channel.
const COMMAND_QUEUE: usize = 1024;

/// How a worker steps a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pace {
    /// A live stream: each round, the frames its new audio made ready, batched with every
    /// other live session of the worker (one frame of every session per network call).
    Live,
    /// A whole known clip (`POST /v1/generate`): many frames of this session per network
    /// call, in bounded time slices after each round's live step, so live sessions keep
    /// their latency while clips run at batch speed.
    Clip,
}

/// What a session task asks of its worker.
#[derive(Debug)]
pub enum Command {
    /// Create the session.
    Open {
        /// Session key.
        id: u64,
        /// Model settings.
        config: SessionConfig,
        /// How it is stepped.
        pace: Pace,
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

/// Static facts about the served model.
#[derive(Debug, Clone)]
pub struct ModelInfo {
    /// Identifier (`ready.model`).
    pub id: String,
    /// Whether the weights are trained.
    pub trained: bool,
    /// The model's look-ahead in 16 kHz samples
    /// ([`mambatalk_model::stream::session::StreamModel::latency_samples`]).
    pub latency_samples: u64,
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
                .spawn(move || {
                    pool.install(move || worker::worker_loop(&model, rx, index, batch_window))
                })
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
            latency_samples: self.model.latency_samples(),
            config: serde_json::to_value(self.model.config()).unwrap_or(serde_json::Value::Null),
            vocab: Arc::new(self.model.config().vocab_map()),
        }
    }

    /// Opens a session on the least loaded worker.
    pub async fn open(
        &self,
        config: SessionConfig,
        pace: Pace,
    ) -> Result<SessionHandle, ServerError> {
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
                pace,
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
