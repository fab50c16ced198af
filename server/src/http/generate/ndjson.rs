//! The NDJSON response (`stream=true`, or `Accept: application/x-ndjson` with `format=json`):
//! a `metadata` line, then `frames` batches and `progress` lines while the session runs, then
//! `done` (or `error`). One line per JSON object, each ending in `\n`.
//!
//! Each line must be taken by the connection within `write_timeout` (the websocket's
//! slow-consumer rule): a client that stops reading loses its job, its slot is freed at once
//! and its connection is closed.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::http::{HeaderValue, header};
use axum::response::Response;
use mambatalk_model::stream::session::Frame;
use mambatalk_protocol::FPS;
use serde::Serialize;
use serde_json::json;
use tokio::sync::{OwnedSemaphorePermit, mpsc};
use tracing::{Instrument, Span, info, warn};

use super::job::{Job, JobError, JobGauge};
use super::params::Params;
use super::response::{MAX_BATCH, Metadata, encode_batch};
use super::{NDJSON, record};
use crate::error::ApiError;
use crate::listen::ConnectionSlot;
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
/// session produces them (about one of each per second of audio), then `done` (or `error`).
/// The job runs in its own task and holds its slot (`permit`) and the jobs gauge until it
/// ends; a client that goes away, or does not take a line within `write_timeout`, ends it.
pub(super) fn stream_ndjson(
    job: Job,
    metadata: Metadata,
    params: Params,
    (permit, gauge): (OwnedSemaphorePermit, JobGauge),
    started: Instant,
    (write_timeout, connection): (Duration, Option<ConnectionSlot>),
) -> Response {
    let (tx, rx) = mpsc::channel::<Bytes>(16);
    let aborted = Arc::new(AtomicBool::new(false));
    let out = Out {
        tx,
        deadline: write_timeout,
    };
    let abort = aborted.clone();
    let task = async move {
        let _permit = permit;
        let _gauge = gauge;
        let total = job.total_frames;
        let sent = match out.send(line("metadata", &metadata)).await {
            Ok(()) => run(job, &metadata, &params, &out).await,
            Err(stop) => Err(stop),
        };
        let error = match sent {
            Ok(()) => None,
            Err(Stop::Cancelled) => {
                info!("cancelled: the client disconnected");
                record("cancelled");
                return;
            }
            Err(Stop::SlowConsumer) => {
                warn!(
                    seconds = write_timeout.as_secs_f64(),
                    "slow consumer: a line waited too long, the job is dropped"
                );
                abort.store(true, Ordering::Release);
                if let Some(connection) = connection {
                    connection.close();
                }
                record("slow_consumer");
                return;
            }
            Err(Stop::Failed(e)) => Some(e),
        };
        finish(error, total, &metadata, started, &out).await;
    };
    tokio::spawn(task.instrument(Span::current()));
    let stream = futures_util::stream::unfold((rx, aborted), |(mut rx, aborted)| async move {
        match rx.recv().await {
            Some(b) => Some((Ok(b), (rx, aborted))),
            // A dropped job ends the body with an error: the connection is closed instead of
            // ending the response as if it were complete.
            None if aborted.load(Ordering::Acquire) => Some((
                Err(std::io::Error::new(
                    std::io::ErrorKind::TimedOut,
                    "slow consumer",
                )),
                (rx, aborted),
            )),
            None => None,
        }
    });
    let mut response = Response::new(Body::from_stream(stream));
    response
        .headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(NDJSON));
    response
}

/// The sending side of the response body, with its write deadline.
struct Out {
    tx: mpsc::Sender<Bytes>,
    deadline: Duration,
}

impl Out {
    /// Queues one line for the connection, waiting at most the write deadline for room.
    async fn send(&self, line: Bytes) -> Result<(), Stop> {
        match tokio::time::timeout(self.deadline, self.tx.send(line)).await {
            Ok(Ok(())) => Ok(()),
            Ok(Err(_)) => Err(Stop::Cancelled),
            Err(_) => Err(Stop::SlowConsumer),
        }
    }
}

/// Why a streamed job stopped early.
enum Stop {
    /// The client went away: nothing more is sent.
    Cancelled,
    /// The client did not take a line within the write deadline: the response is aborted.
    SlowConsumer,
    /// A failure, reported in an `error` line.
    Failed(ApiError),
}

impl From<JobError> for Stop {
    fn from(e: JobError) -> Self {
        Stop::Failed(e.into())
    }
}

/// Runs the job. Its frames are gathered until a second of frames ([`FPS`]) is complete (or
/// the stream ends), then sent as `frames` lines of at most [`MAX_BATCH`] frames followed by
/// a `progress` line.
async fn run(job: Job, metadata: &Metadata, params: &Params, out: &Out) -> Result<(), Stop> {
    let skeleton = crate::ws::frames::skeleton_for(params.channels);
    let layout = params.layout();
    let rate = metadata.sample_rate;
    let mut running = job.start().await?;
    let total = running.total();
    let mut pending: Vec<Frame> = Vec::new();
    loop {
        let new = running.next().await?;
        let end = new.is_none();
        pending.extend(new.into_iter().flatten());
        let done = running.done();
        let second_done = done / u64::from(FPS) > (done - pending.len() as u64) / u64::from(FPS);
        if pending.is_empty() || !(end || second_done) {
            if end {
                return Ok(());
            }
            continue;
        }
        let first = done - pending.len() as u64;
        for (k, chunk) in pending.chunks(MAX_BATCH).enumerate() {
            let start = first + (k * MAX_BATCH) as u64;
            let batch = encode_batch(start, chunk, layout, rate, skeleton.as_ref())
                .map_err(Stop::Failed)?;
            let mut text = batch.to_json();
            text.push('\n');
            out.send(Bytes::from(text)).await?;
        }
        pending.clear();
        let progress = line(
            "progress",
            Progress {
                frames: done,
                total,
            },
        );
        out.send(progress).await?;
        if end {
            return Ok(());
        }
    }
}

/// The last line: `done` with the totals, or the `error` that ended the stream.
async fn finish(
    error: Option<ApiError>,
    total: u64,
    metadata: &Metadata,
    started: Instant,
    out: &Out,
) {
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
            let _ = out.send(line("done", done)).await;
        }
        Some(e) => {
            warn!(code = e.code(), "failed while streaming: {e}");
            record(e.code());
            let _ = out.send(line("error", e.to_json())).await;
        }
    }
}
