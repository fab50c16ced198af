//! The inference job of a request: one session on an inference worker ([`crate::infer`]),
//! the same workers and output budget as the live websocket sessions, stepped as a known
//! clip ([`Pace::Clip`]: many frames per network call, in time slices between live rounds).
//! The session gets the words first, then the whole file's 16 kHz audio and the end of the
//! stream; its frames are read run by run ([`Running::next`]) and truncated to the protocol's
//! `frame_count(samples, sample_rate)`. Requests hold a job slot while they decode and run
//! (`max_jobs`; more requests get `busy`, 429). A request that goes away drops its
//! [`Running`] job, which closes the worker's session.

use std::sync::Arc;

use mambatalk_model::stream::session::{Frame, SessionConfig, Word as ModelWord};
use mambatalk_protocol::{Word, frame_count};
use thiserror::Error;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};

use super::Params;
use super::decode::DecodedAudio;
use crate::AppState;
use crate::error::ApiError;
use crate::infer::{Event, Pace, Pool, SessionHandle};
use crate::metrics as m;

/// The job slots (`max_jobs`), shared by the requests of one server.
#[derive(Clone)]
pub(super) struct Jobs(Arc<Semaphore>);

impl Jobs {
    /// `max` slots (at least one).
    pub(super) fn new(max: usize) -> Self {
        Jobs(Arc::new(Semaphore::new(max.max(1))))
    }

    /// A free slot, or `busy` (429).
    pub(super) fn acquire(&self, max: usize) -> Result<OwnedSemaphorePermit, ApiError> {
        self.0.clone().try_acquire_owned().map_err(|_| {
            ApiError::Busy(format!(
                "all {} generate job slots are in use; retry later",
                max.max(1)
            ))
        })
    }
}

/// Everything the inference job needs.
pub(super) struct Job {
    pool: Arc<Pool>,
    audio: DecodedAudio,
    words: Vec<ModelWord>,
    session: SessionConfig,
    /// Frames of the result: `frame_count(samples, sample_rate)` of the file.
    pub(super) total_frames: u64,
}

/// Why a job failed: the model or its worker.
#[derive(Debug, Error)]
#[error("{0}")]
pub(super) struct JobError(String);

impl From<JobError> for ApiError {
    fn from(e: JobError) -> Self {
        ApiError::Internal(e.to_string())
    }
}

impl Job {
    /// The job of a request: the served model with the request's speaker and intensity, the
    /// decoded audio and the words.
    pub(super) fn new(
        state: &AppState,
        audio: DecodedAudio,
        words: Vec<Word>,
        params: &Params,
    ) -> Self {
        let total_frames = frame_count(audio.samples, audio.sample_rate);
        Job {
            pool: state.pool.clone(),
            audio,
            words: words
                .into_iter()
                .map(|w| ModelWord {
                    word: w.word,
                    start: w.start,
                    end: w.end,
                })
                .collect(),
            session: SessionConfig {
                speaker: params.speaker,
                intensity: params.intensity,
                vocab: (*state.model_info.vocab).clone(),
                noise_seed: params.seed,
                ..SessionConfig::default()
            },
            total_frames,
        }
    }

    /// Opens the job's session on the least loaded worker and sends it the words, the whole
    /// audio and the end of the stream.
    pub(super) async fn start(self) -> Result<Running, JobError> {
        let failed = |e: crate::ServerError| JobError(e.to_string());
        let mut handle = self
            .pool
            .open(self.session, Pace::Clip)
            .await
            .map_err(failed)?;
        let events = handle
            .events
            .take()
            .ok_or_else(|| JobError("the session has no event channel".into()))?;
        if !self.words.is_empty() {
            handle.words(self.words).await.map_err(failed)?;
        }
        handle.pcm(self.audio.pcm_16k).await.map_err(failed)?;
        handle.end().await.map_err(failed)?;
        Ok(Running {
            handle,
            events,
            total: self.total_frames,
            next: 0,
            finished: false,
        })
    }

    /// Runs the whole job and collects its frames.
    pub(super) async fn collect(self) -> Result<Vec<Frame>, JobError> {
        let mut frames: Vec<Frame> =
            Vec::with_capacity(usize::try_from(self.total_frames).unwrap_or(0));
        let mut running = self.start().await?;
        while let Some(new) = running.next().await? {
            frames.extend(new);
        }
        Ok(frames)
    }
}

/// A job whose session runs on a worker. Dropping it closes the session.
pub(super) struct Running {
    handle: SessionHandle,
    events: mpsc::Receiver<Event>,
    /// Frames of the result.
    total: u64,
    /// Index of the next frame to deliver.
    next: u64,
    /// The worker has sent every frame.
    finished: bool,
}

impl Running {
    /// The next run of frames (indices contiguous from 0, never beyond the total), or `None`
    /// once every frame has been delivered.
    pub(super) async fn next(&mut self) -> Result<Option<Vec<Frame>>, JobError> {
        while !self.finished {
            match self.events.recv().await {
                Some(Event::Frames(frames)) => {
                    // The frames have left the worker's output budget.
                    self.handle.sent(frames.len());
                    let frames: Vec<Frame> = frames
                        .into_iter()
                        .take_while(|f| f.index < self.total)
                        .collect();
                    if let Some(f) = frames.first()
                        && f.index != self.next
                    {
                        return Err(JobError(format!(
                            "frame {} out of order (expected {})",
                            f.index, self.next
                        )));
                    }
                    self.next += frames.len() as u64;
                    if !frames.is_empty() {
                        return Ok(Some(frames));
                    }
                }
                Some(Event::Finished) => self.finished = true,
                Some(Event::Failed(message) | Event::WordsRefused(message)) => {
                    return Err(JobError(format!("model failure: {message}")));
                }
                None => return Err(JobError("the inference worker stopped".into())),
            }
        }
        if self.next != self.total {
            return Err(JobError(format!(
                "the model produced {} of {} frames",
                self.next, self.total
            )));
        }
        Ok(None)
    }

    /// Frames delivered so far.
    pub(super) fn done(&self) -> u64 {
        self.next
    }

    /// Frames of the result.
    pub(super) fn total(&self) -> u64 {
        self.total
    }
}

/// Keeps the active-jobs gauge right however a job ends.
pub(super) struct JobGauge;

impl JobGauge {
    pub(super) fn new() -> Self {
        metrics::gauge!(m::GENERATE_JOBS).increment(1.0);
        JobGauge
    }
}

impl Drop for JobGauge {
    fn drop(&mut self) {
        metrics::gauge!(m::GENERATE_JOBS).decrement(1.0);
    }
}
