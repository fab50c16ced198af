//! `POST /v1/generate`: motion for a whole audio file, as JSON, NDJSON, a BEAT2 `.npz` or a
//! BVH (normative description: `docs/PROTOCOL.md`, section "HTTP: `POST /v1/generate`").
//!
//! A request is handled in four steps, one module each:
//!
//! 1. **Checks before the body**, the job slot (`max_jobs`, else 429), and 2. **the body**,
//!    within `body_timeout` ([`body`], with [`params`] for the parameters and [`words`] for
//!    the word timings).
//! 3. **Decode** ([`decode`], on tokio's blocking pool, still inside the job slot).
//! 4. **Inference** ([`job`]: a session on the inference workers of [`crate::infer`], like a
//!    websocket session); the frames are then encoded in the requested format ([`response`],
//!    blocking pool), or streamed as they come ([`ndjson`]).

pub mod body;
pub mod decode;
pub mod job;
pub mod ndjson;
pub mod params;
pub mod response;
pub mod words;

#[cfg(test)]
mod tests;

use std::time::Instant;

use axum::Router;
use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, Extension, Request, State};
use axum::response::{IntoResponse, Response};
use axum::routing::post;
use tracing::{Instrument, Span, info, info_span};

use crate::AppState;
use crate::error::ApiError;
use crate::listen::ConnectionSlot;
use crate::metrics as m;
use body::Input;
use decode::{DecodedAudio, decode_audio};
use job::{Job, JobGauge, Jobs};
pub use params::{ExportFormat, Params};
use response::{Metadata, encode_body, file_response};

/// Path of the endpoint.
pub const GENERATE_PATH: &str = "/v1/generate";
/// Media type of the streamed (NDJSON) response.
pub const NDJSON: &str = "application/x-ndjson";

/// The route `POST /v1/generate` with its job slots (merged into [`crate::http::router`]).
///
/// axum's own body limit is off on this route: the handler enforces `max_body_bytes` itself
/// so that every refusal is a JSON 413.
pub fn routes(state: &AppState) -> Router<AppState> {
    let jobs = Jobs::new(state.config.max_jobs);
    Router::new()
        .route(GENERATE_PATH, post(generate).fallback(wrong_method))
        .layer(Extension(jobs))
        .layer(DefaultBodyLimit::disable())
}

/// Any method but POST on the generate path: 405 with a JSON body and `Allow: POST`.
async fn wrong_method(method: axum::http::Method) -> ApiError {
    record("method_not_allowed");
    ApiError::MethodNotAllowed(format!(
        "{method} is not allowed on {GENERATE_PATH}: use POST"
    ))
}

/// Counts a request's outcome (`ok`, `cancelled` or an error code).
fn record(outcome: &'static str) {
    metrics::counter!(m::GENERATE_REQUESTS, "outcome" => outcome).increment(1);
    if outcome != "ok" {
        m::rejected(outcome);
    }
}

/// The handler: runs the request in its span and counts its outcome.
async fn generate(
    State(state): State<AppState>,
    Extension(jobs): Extension<Jobs>,
    request: Request,
) -> Response {
    let id = uuid::Uuid::new_v4().simple().to_string();
    let span = info_span!(
        "generate",
        id = &id[..12],
        format = tracing::field::Empty,
        frames = tracing::field::Empty
    );
    let started = Instant::now();
    match handle(state, jobs, request, started)
        .instrument(span.clone())
        .await
    {
        Ok(response) => response,
        Err(e) => {
            let _enter = span.enter();
            info!(
                code = e.code(),
                status = e.status().as_u16(),
                "refused: {e}"
            );
            record(e.code());
            e.into_response()
        }
    }
}

/// One request: read it, take a job slot, decode, then run the job to a whole response or
/// stream it as NDJSON.
async fn handle(
    state: AppState,
    jobs: Jobs,
    request: Request,
    started: Instant,
) -> Result<Response, ApiError> {
    let connection = request.extensions().get::<ConnectionSlot>().cloned();
    let (input, permit) = body::read_input(&state, &jobs, request).await?;
    check_model(&state, input.params.model.as_deref())?;
    let stream = input.params.streams(&input.headers);
    let format = if stream {
        "ndjson"
    } else {
        input.params.format.as_str()
    };
    Span::current().record("format", format);
    let gauge = JobGauge::new();
    let Input {
        audio,
        hints,
        file_stem,
        params,
        words,
        ..
    } = input;
    let max_seconds = state.config.max_audio_seconds;
    let decoded = decode_blocking(audio, hints, max_seconds, words.len()).await?;
    let metadata = Metadata::new(&state, &decoded, &params, words.len());
    let job = Job::new(&state, decoded, words, &params);
    if stream {
        return Ok(ndjson::stream_ndjson(
            job,
            metadata,
            params,
            (permit, gauge),
            started,
            (state.config.write_timeout, connection),
        ));
    }
    let cancelled = CountCancelled::armed();
    let frames = job.collect().await;
    cancelled.disarm();
    let frames = frames?;
    let span = Span::current();
    let format = params.format;
    let result = tokio::task::spawn_blocking(move || {
        let _enter = span.enter();
        let _permit = permit;
        let _gauge = gauge;
        encode_body(format, &frames, &metadata, &params).map(|body| (body, metadata))
    })
    .await
    .map_err(|e| ApiError::Internal(format!("encoder task failed: {e}")))?;
    let ((content_type, body), metadata) = result?;
    let elapsed = started.elapsed().as_secs_f64();
    metrics::histogram!(m::GENERATE_SECONDS).record(elapsed);
    record("ok");
    info!(
        frames = metadata.total_frames,
        seconds = elapsed,
        "generated"
    );
    Ok(file_response(
        content_type,
        body,
        format,
        file_stem,
        &metadata,
    ))
}

/// `unknown_model` unless `requested` is absent, `default` or the served model's id.
fn check_model(state: &AppState, requested: Option<&str>) -> Result<(), ApiError> {
    match requested {
        Some(requested) if requested != state.model_info.id && requested != "default" => {
            Err(ApiError::UnknownModel(format!(
                "unknown model {requested:?} (this server serves {:?}; see GET /v1/models)",
                state.model_info.id
            )))
        }
        _ => Ok(()),
    }
}

/// Decodes the audio on tokio's blocking pool (in the request's span) and logs what it is.
async fn decode_blocking(
    audio: Bytes,
    hints: Vec<String>,
    max_seconds: u32,
    words: usize,
) -> Result<DecodedAudio, ApiError> {
    let span = Span::current();
    let decoded = tokio::task::spawn_blocking(move || {
        let _enter = span.enter();
        let hints: Vec<&str> = hints.iter().map(String::as_str).collect();
        decode_audio(audio, &hints, max_seconds)
    })
    .await
    .map_err(|e| ApiError::Internal(format!("decoder task failed: {e}")))??;
    let total_frames = mambatalk_protocol::frame_count(decoded.samples, decoded.sample_rate);
    Span::current().record("frames", total_frames);
    info!(
        rate = decoded.sample_rate,
        channels = decoded.channels,
        codec = %decoded.codec,
        seconds = decoded.samples as f64 / f64::from(decoded.sample_rate),
        words,
        "decoded"
    );
    Ok(decoded)
}

/// Counts a request as `cancelled` when it is dropped while its job runs (the client went
/// away, so axum dropped the request's future), unless disarmed first.
struct CountCancelled(bool);

impl CountCancelled {
    fn armed() -> Self {
        CountCancelled(true)
    }

    fn disarm(mut self) {
        self.0 = false;
    }
}

impl Drop for CountCancelled {
    fn drop(&mut self) {
        if self.0 {
            info!("cancelled: the client disconnected");
            record("cancelled");
        }
    }
}
