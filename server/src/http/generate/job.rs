//! The inference job of a request: one [`StreamSession`] fed the whole file (words first, then
//! the audio in 1 s chunks), then `finish()`, truncated to the protocol's
//! `frame_count(samples, sample_rate)`. It runs on tokio's blocking pool inside a job slot
//! (`max_jobs`; more requests get `busy`, 429).

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use mambatalk_model::stream::session::{
    Frame, SessionConfig, StreamModel, StreamSession, Word as ModelWord,
};
use mambatalk_protocol::{Word, frame_count};
use thiserror::Error;
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use super::Params;
use super::decode::DecodedAudio;
use crate::AppState;
use crate::error::ApiError;
use crate::metrics as m;
use crate::resample::MODEL_RATE;

/// 16 kHz samples fed to the session between two NDJSON progress lines (1 s of audio).
const CHUNK_SAMPLES: usize = MODEL_RATE as usize;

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
    model: Arc<StreamModel>,
    audio: DecodedAudio,
    words: Vec<ModelWord>,
    session: SessionConfig,
    /// Frames of the result: `frame_count(samples, sample_rate)` of the file.
    pub(super) total_frames: u64,
    /// Set when the client went away.
    pub(super) cancel: Arc<AtomicBool>,
}

/// Why a job stopped early.
#[derive(Debug, Error)]
pub(super) enum JobError {
    /// The client went away.
    #[error("cancelled: the client disconnected")]
    Cancelled,
    /// The model failed.
    #[error("{0}")]
    Failed(String),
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
            model: state.pool.model().clone(),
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
                ..SessionConfig::default()
            },
            total_frames,
            cancel: Arc::new(AtomicBool::new(false)),
        }
    }

    /// Runs the whole job and collects its frames (blocking).
    pub(super) fn collect(&self) -> Result<Vec<Frame>, JobError> {
        let mut frames: Vec<Frame> =
            Vec::with_capacity(usize::try_from(self.total_frames).unwrap_or(0));
        self.run(|new, _| {
            frames.extend(new);
            true
        })?;
        Ok(frames)
    }

    /// Runs the session over the whole file; `emit(frames, done)` receives every new run of
    /// frames (indices contiguous from 0, never beyond `total_frames`) and returns false to
    /// stop.
    pub(super) fn run(
        &self,
        mut emit: impl FnMut(Vec<Frame>, u64) -> bool,
    ) -> Result<(), JobError> {
        let fail = |e: mambatalk_model::ModelError| JobError::Failed(format!("model failure: {e}"));
        let mut session = StreamSession::new(&self.model, self.session.clone()).map_err(fail)?;
        let total = self.total_frames;
        let mut next: u64 = 0;
        let mut deliver = |frames: Vec<Frame>| -> Result<(), JobError> {
            let frames: Vec<Frame> = frames.into_iter().take_while(|f| f.index < total).collect();
            if let Some(f) = frames.first()
                && f.index != next
            {
                return Err(JobError::Failed(format!(
                    "frame {} out of order (expected {next})",
                    f.index
                )));
            }
            next += frames.len() as u64;
            if frames.is_empty() || emit(frames, next) {
                Ok(())
            } else {
                Err(JobError::Cancelled)
            }
        };
        if !self.words.is_empty() {
            deliver(session.push_words(&self.words).map_err(fail)?)?;
        }
        for chunk in self.audio.pcm_16k.chunks(CHUNK_SAMPLES) {
            if self.cancel.load(Ordering::Relaxed) {
                return Err(JobError::Cancelled);
            }
            deliver(session.push_pcm(chunk).map_err(fail)?)?;
        }
        deliver(session.finish().map_err(fail)?)?;
        if next != total {
            return Err(JobError::Failed(format!(
                "the model produced {next} of {total} frames"
            )));
        }
        Ok(())
    }
}

/// Sets the flag when the request's future is dropped (the client went away).
pub(super) struct CancelOnDrop(pub(super) Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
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
