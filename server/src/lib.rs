//! `mambatalk-server`: the real-time websocket + HTTP service around `mambatalk-model`.
//!
//! A client streams speech PCM over `GET /v1/stream` (protocol v1, `docs/PROTOCOL.md`) and
//! receives 30 fps SMPL-X frames. The pieces:
//!
//! | module                       | content |
//! |------------------------------|---------|
//! | [`config`]                   | [`Config`], the table of defaults (each written once), [`config::Cli`], the model source |
//! | [`error`]                    | [`ServerError`] (start-up), [`error::SessionError`] (websocket), [`error::ApiError`] (HTTP) |
//! | [`http`]                     | the router of every endpoint |
//! | [`http::auth`]               | bearer token and `Origin` allow-list checks, shared by every endpoint |
//! | `http::health`               | `/health`, `/ready`, `/metrics` |
//! | `http::models`               | `/v1/models` |
//! | `http::static_files`         | the web client at `/`, regular files inside the web root only |
//! | [`http::generate`]           | `POST /v1/generate`: the route, its job slots and the request handler |
//! | [`http::generate::params`]   | query / text-part parameters |
//! | [`http::generate::body`]     | checks before the body, raw and multipart body reading |
//! | [`http::generate::words`]    | `words` and `textgrid` parts |
//! | [`http::generate::decode`]   | whole-file audio decoding (symphonia) to 16 kHz mono |
//! | [`http::generate::job`]      | the inference job of a request and its slots |
//! | [`http::generate::response`] | result metadata, JSON / npz / BVH bodies and headers |
//! | [`http::generate::ndjson`]   | the streamed NDJSON response |
//! | [`ws`]                       | `GET /v1/stream`: the upgrade handler and the [`ws::Socket`] trait |
//! | [`ws::session`]              | the session loop as a state machine ([`ws::session::Phase`]) |
//! | `ws::active`                 | a started session: open, resume, frames, client messages and audio |
//! | `ws::close`                  | how a session ends: closing messages, close codes, timed writes |
//! | [`ws::frames`]               | model frames as protocol frames and batches (shared with generate) |
//! | [`infer`]                    | inference workers: dedicated std threads batching their sessions |
//! | [`infer::flow`]              | flow control: the output budget and backlog shared with a worker |
//! | `infer::worker`              | the body of a worker thread |
//! | [`resample`]                 | per-session streaming resampler (any rate 8–48 kHz → 16 kHz) |
//! | [`resume`]                   | sessions kept across a dropped connection, waiting for a resume |
//! | [`export`]                   | BEAT2 `.npz` and BVH encodings of a frame sequence |
//! | [`metrics`]                  | Prometheus recorder and the metric names |
//! | [`listen`]                   | the accept loop: HTTP/1.1 connections, their timeouts and cap, the bounded drain |
//!
//! [`serve`] runs the whole server on a bound listener until its shutdown future resolves,
//! then drains every session (flush, `done`, `status`, close) before returning, within
//! `shutdown_timeout`.

pub mod config;
pub mod error;
pub mod export;
pub mod http;
pub mod infer;
pub mod listen;
pub mod metrics;
pub mod resample;
pub mod resume;
pub mod ws;

use std::future::Future;
use std::sync::Arc;

use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tracing::info;

pub use config::{Config, ModelSource};
pub use error::ServerError;

/// Shared state of a running server (cheap to clone).
#[derive(Clone)]
pub struct AppState {
    /// The configuration.
    pub config: Arc<Config>,
    /// The inference workers.
    pub pool: Arc<infer::Pool>,
    /// Cancelled when the server starts shutting down (the drain).
    pub shutdown: CancellationToken,
    /// Cancelled at the drain deadline (`shutdown_timeout`): every connection and session
    /// still open is dropped.
    pub abort: CancellationToken,
    /// Tracks every websocket session task.
    pub tasks: TaskTracker,
    /// Session slots (`max_sessions`).
    pub slots: Arc<tokio::sync::Semaphore>,
    /// Websocket connections open (with or without a session).
    pub connections: Arc<std::sync::atomic::AtomicUsize>,
    /// Renders `/metrics`.
    pub metrics: metrics::MetricsHandle,
    /// Description of the served model (`/v1/models`, `ready.model`).
    pub model_info: Arc<infer::ModelInfo>,
    /// Sessions that can be resumed (attached to a connection, or parked after it dropped).
    pub resumable: Arc<resume::Registry<ws::Active>>,
}

impl AppState {
    /// The state of a server serving `model` (already loaded) with `config`: starts the
    /// inference workers and installs the metrics recorder (once per process).
    pub fn new(
        config: Config,
        model: Arc<mambatalk_model::stream::session::StreamModel>,
    ) -> Result<Self, ServerError> {
        let metrics = metrics::install();
        let pool = Arc::new(infer::Pool::start(
            model,
            config.workers.max(1),
            config.output_queue_frames,
            config.batch_window,
        )?);
        let model_info = Arc::new(pool.model_info(&config.model));
        Ok(AppState {
            slots: Arc::new(tokio::sync::Semaphore::new(config.max_sessions)),
            connections: Arc::new(std::sync::atomic::AtomicUsize::new(0)),
            config: Arc::new(config),
            pool,
            shutdown: CancellationToken::new(),
            abort: CancellationToken::new(),
            tasks: TaskTracker::new(),
            metrics,
            model_info,
            resumable: Arc::new(resume::Registry::default()),
        })
    }
}

/// Runs the server on `listener` until `shutdown` resolves, then drains: tells every session
/// to finish (flush its frames, send `done` and `status`, close), lets every connection finish
/// its request, and waits for them, at most `shutdown_timeout`, after which whatever is still
/// open is dropped ([`listen`]). During the drain new connections are still accepted: `/ready`
/// answers 503 and new work is refused with `shutting_down`.
///
/// The model is loaded (or built) before the first connection is accepted; `/ready` answers
/// 200 from then on.
pub async fn serve(
    listener: TcpListener,
    config: Config,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServerError> {
    let model = {
        let source = config.model.clone();
        tokio::task::spawn_blocking(move || {
            let model = source.load()?;
            warm_up(&model)?;
            Ok::<_, ServerError>(model)
        })
        .await
        .map_err(|e| ServerError::Internal(format!("model loader panicked: {e}")))??
    };
    let state = AppState::new(config, model)?;
    let app = http::router(state.clone());
    let server = listen::Server::new(listener, app, &state);
    info!(
        addr = ?server.local_addr(),
        workers = state.pool.workers(),
        model = %state.config.model.id(),
        "serving"
    );
    let stop_accepting = CancellationToken::new();
    let accepting = tokio::spawn(server.clone().accept_loop(stop_accepting.clone()));
    shutdown.await;
    info!(
        bound_seconds = state.config.shutdown_timeout.as_secs_f64(),
        "shutdown requested: draining sessions"
    );
    state.shutdown.cancel();
    // Parked sessions cannot be resumed any more.
    state.resumable.clear_parked();
    server
        .drain(&state.tasks, state.config.shutdown_timeout)
        .await;
    stop_accepting.cancel();
    let _ = accepting.await;
    info!("all sessions finished");
    Ok(())
}

/// Runs one short silent session, so that the weight copies the streaming step prepares on
/// first use (packed convolution weights, f16 copies) exist before the first client arrives
/// instead of delaying its first frames.
fn warm_up(model: &mambatalk_model::stream::session::StreamModel) -> Result<(), ServerError> {
    use mambatalk_model::stream::session::{SessionConfig, StreamSession};
    let started = std::time::Instant::now();
    let mut session = StreamSession::new(model, SessionConfig::default())?;
    session.push_pcm(&[0.0; 8000])?;
    session.finish()?;
    tracing::debug!(
        ms = started.elapsed().as_secs_f64() * 1e3,
        "model warmed up"
    );
    Ok(())
}
