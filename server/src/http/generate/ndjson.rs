//! The NDJSON response (`stream=true`, or `Accept: application/x-ndjson` with `format=json`):
//! a `metadata` line, then `frames` batches and `progress` lines while the session runs, then
//! `done` (or `error`). One line per JSON object, each ending in `\n`.

use std::convert::Infallible;
use std::time::Instant;

use axum::body::{Body, Bytes};
use axum::http::{HeaderValue, header};
use axum::response::Response;
use mambatalk_model::kinematics::Skeleton;
use serde::Serialize;
use serde_json::json;
use tokio::sync::{OwnedSemaphorePermit, mpsc};
use tracing::{Span, info, warn};

use super::job::{Job, JobError, JobGauge};
use super::params::Params;
use super::response::{MAX_BATCH, Metadata, encode_batch};
use super::{NDJSON, record};
use crate::error::ApiError;
use crate::metrics as m;

/// An NDJSON line: `{"type": kind, ..fields of body}`.
#[derive(Serialize)]
struct Line<'a, T: Serialize> {
    #[serde(rename = "type")]
    kind: &'a str,
    #[serde(flatten)]
    body: T,
}

#[derive(Serialize)]
struct Progress {
    frames: u64,
    total: u64,
}

#[derive(Serialize)]
struct DoneLine {
    total_frames: u64,
    total_samples: u64,
    elapsed_ms: u64,
}

/// One NDJSON line `{"type": kind, ..body}`.
fn line(kind: &str, body: impl Serialize) -> Bytes {
    let value = Line { kind, body };
    let mut text = serde_json::to_string(&value).unwrap_or_else(|e| {
        format!(
            r#"{{"type":"error","error":{{"code":"internal","message":{}}}}}"#,
            json!(e.to_string())
        )
    });
    text.push('\n');
    Bytes::from(text)
}

/// The NDJSON response: a `metadata` line, then `frames` batches and `progress` lines as the
/// session produces them, then `done` (or `error`). The job runs on tokio's blocking pool
/// and holds its slot (`permit`) and the jobs gauge until it ends.
pub(super) fn stream_ndjson(
    job: Job,
    metadata: Metadata,
    params: Params,
    permit: OwnedSemaphorePermit,
    gauge: JobGauge,
    started: Instant,
) -> Response {
    let (tx, rx) = mpsc::channel::<Bytes>(16);
    let span = Span::current();
    tokio::task::spawn_blocking(move || {
        let _enter = span.enter();
        let _permit = permit;
        let _gauge = gauge;
        if tx.blocking_send(line("metadata", &metadata)).is_err() {
            record("cancelled");
            return;
        }
        let error = match run(&job, &metadata, &params, &tx) {
            Ok(()) => None,
            Err(Stop::Cancelled) => {
                info!("cancelled: the client disconnected");
                record("cancelled");
                return;
            }
            Err(Stop::Failed(e)) => Some(e),
        };
        finish(error, &job, &metadata, started, &tx);
    });
    let stream = futures_util::stream::unfold(rx, |mut rx| async move {
        rx.recv().await.map(|b| (Ok::<Bytes, Infallible>(b), rx))
    });
    let mut response = Response::new(Body::from_stream(stream));
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(NDJSON));
    response
}

/// Why a streamed job stopped early.
enum Stop {
    /// The client went away: nothing more is sent.
    Cancelled,
    /// A failure, reported in an `error` line.
    Failed(ApiError),
}

/// Runs the job, sending each new run of frames as `frames` lines (at most [`MAX_BATCH`]
/// frames each) followed by a `progress` line.
fn run(
    job: &Job,
    metadata: &Metadata,
    params: &Params,
    tx: &mpsc::Sender<Bytes>,
) -> Result<(), Stop> {
    let skeleton = params
        .channels
        .joint_positions
        .then(Skeleton::default_smplx);
    let layout = params.layout();
    let rate = metadata.sample_rate;
    let total = job.total_frames;
    let mut failure: Option<ApiError> = None;
    let result = job.run(|frames, done| {
        let first = done - frames.len() as u64;
        for (k, chunk) in frames.chunks(MAX_BATCH).enumerate() {
            let batch = match encode_batch(
                first + (k * MAX_BATCH) as u64,
                chunk,
                layout,
                rate,
                skeleton.as_ref(),
            ) {
                Ok(b) => b,
                Err(e) => {
                    failure = Some(e);
                    return false;
                }
            };
            let mut text = batch.to_json();
            text.push('\n');
            if tx.blocking_send(Bytes::from(text)).is_err() {
                return false;
            }
        }
        tx.blocking_send(line(
            "progress",
            Progress {
                frames: done,
                total,
            },
        ))
        .is_ok()
    });
    match (result, failure) {
        (_, Some(e)) => Err(Stop::Failed(e)),
        (Ok(()), None) => Ok(()),
        (Err(JobError::Cancelled), None) => Err(Stop::Cancelled),
        (Err(JobError::Failed(m)), None) => Err(Stop::Failed(ApiError::Internal(m))),
    }
}

/// The last line: `done` with the totals, or the `error` that ended the stream.
fn finish(
    error: Option<ApiError>,
    job: &Job,
    metadata: &Metadata,
    started: Instant,
    tx: &mpsc::Sender<Bytes>,
) {
    let total = job.total_frames;
    match error {
        None => {
            let elapsed = started.elapsed();
            metrics::histogram!(m::GENERATE_SECONDS).record(elapsed.as_secs_f64());
            record("ok");
            info!(
                frames = total,
                seconds = elapsed.as_secs_f64(),
                "generated (ndjson)"
            );
            let done = DoneLine {
                total_frames: total,
                total_samples: metadata.total_samples,
                elapsed_ms: elapsed.as_millis() as u64,
            };
            let _ = tx.blocking_send(line("done", done));
        }
        Some(e) => {
            warn!(code = e.code(), "failed while streaming: {e}");
            record(e.code());
            let _ = tx.blocking_send(line("error", e.to_json()));
        }
    }
}
