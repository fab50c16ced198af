//! Server configuration: [`Config`] (what [`crate::serve`] needs) and [`Cli`], its
//! command-line / environment form.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use candle_core::{DType, Device};
use clap::Parser;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::stream::session::StreamModel;

use crate::error::ServerError;

/// The default of every setting, written once: [`Cli`]'s defaults and [`Config::default`]
/// both read them.
pub mod defaults {
    /// Address to listen on.
    pub const BIND: &str = "127.0.0.1:8080";
    /// Most concurrent sessions.
    pub const MAX_SESSIONS: usize = 64;
    /// Largest client message, bytes (1 MiB).
    pub const MAX_MESSAGE_BYTES: usize = 1 << 20;
    /// Longest session, seconds of received audio (1 hour).
    pub const MAX_SESSION_SECONDS: u32 = 3600;
    /// Idle timeout, seconds.
    pub const IDLE_TIMEOUT_SECONDS: u64 = 30;
    /// Most frames queued per client before `slow_consumer`.
    pub const OUTPUT_QUEUE_FRAMES: usize = 300;
    /// Longest socket write before `slow_consumer`, seconds.
    pub const WRITE_TIMEOUT_SECONDS: u64 = 10;
    /// Seconds a session survives a dropped connection, waiting for a resume.
    pub const RESUME_GRACE_SECONDS: u64 = 30;
    /// Milliseconds a worker gathers input from its sessions before a batched step.
    pub const BATCH_WINDOW_MS: u64 = 5;
    /// Seed of the random weights of `--random-weights`.
    pub const SEED: u64 = 42;
    /// Largest `POST /v1/generate` body: 100 MiB (about 9 minutes of 48 kHz stereo PCM16
    /// WAV).
    pub const MAX_BODY_BYTES: usize = 100 << 20;
    /// Longest audio file `POST /v1/generate` accepts: 10 minutes.
    pub const MAX_AUDIO_SECONDS: u32 = 600;
    /// Most concurrent `POST /v1/generate` jobs.
    pub const MAX_JOBS: usize = 2;
    /// Longest wait for a complete HTTP request head, seconds: after the connection opens and
    /// between the requests of a kept-alive connection (the keep-alive idle timeout).
    pub const HEADER_TIMEOUT_SECONDS: u64 = 10;
    /// Longest time a `POST /v1/generate` body may take to arrive, seconds.
    pub const BODY_TIMEOUT_SECONDS: u64 = 60;
    /// Most open HTTP connections (websockets included) served normally.
    pub const MAX_CONNECTIONS: usize = 1024;
    /// Longest drain after SIGTERM, seconds; then every connection still open is dropped.
    pub const SHUTDOWN_TIMEOUT_SECONDS: u64 = 20;
}

pub use defaults::{
    BATCH_WINDOW_MS as DEFAULT_BATCH_WINDOW_MS, MAX_AUDIO_SECONDS as DEFAULT_MAX_AUDIO_SECONDS,
    MAX_BODY_BYTES as DEFAULT_MAX_BODY_BYTES, MAX_JOBS as DEFAULT_MAX_JOBS,
    RESUME_GRACE_SECONDS as DEFAULT_RESUME_GRACE_SECONDS, SEED as DEFAULT_SEED,
};

/// The default model, compiled into the binary: the `stream` configuration trained by
/// `mambatalk-train` on the BEAT2 sample (audio only; docs/TRAINING.md), f16 storage.
pub static DEFAULT_MODEL: &[u8] = include_bytes!("../weights/default.safetensors");
/// Its configuration (`ModelConfig` JSON).
pub static DEFAULT_MODEL_CONFIG: &str = include_str!("../weights/default.safetensors.json");
/// Its identifier.
pub const DEFAULT_MODEL_ID: &str = "mambatalk-stream-beat2-sample";

/// Where the served model comes from.
#[derive(Clone)]
pub enum ModelSource {
    /// The trained default model compiled into the binary ([`DEFAULT_MODEL`]).
    Embedded,
    /// The default `stream` configuration with seeded random (untrained) weights.
    Seeded(u64),
    /// A checkpoint (`.safetensors`, `.bin`, `.pt`, `.pth`) with its config in `PATH.json`.
    File(PathBuf),
    /// An already built model (tests share one between servers).
    Loaded {
        /// The model.
        model: Arc<StreamModel>,
        /// Whether its weights are trained.
        trained: bool,
        /// Its identifier.
        id: String,
    },
}

impl std::fmt::Debug for ModelSource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ModelSource::Embedded => write!(f, "Embedded({DEFAULT_MODEL_ID})"),
            ModelSource::Seeded(s) => write!(f, "Seeded({s})"),
            ModelSource::File(p) => write!(f, "File({})", p.display()),
            ModelSource::Loaded { id, .. } => write!(f, "Loaded({id})"),
        }
    }
}

impl ModelSource {
    /// Builds or loads the model (blocking; call from a blocking context).
    pub fn load(&self) -> Result<Arc<StreamModel>, ServerError> {
        let dev = Device::Cpu;
        match self {
            ModelSource::Embedded => Ok(Arc::new(default_model()?)),
            ModelSource::Seeded(seed) => Ok(Arc::new(seeded_model(*seed)?)),
            ModelSource::File(path) => Ok(Arc::new(StreamModel::from_checkpoint(path, &dev)?)),
            ModelSource::Loaded { model, .. } => Ok(model.clone()),
        }
    }

    /// Whether the weights are trained (seeded random weights are not).
    pub fn trained(&self) -> bool {
        match self {
            ModelSource::Embedded => true,
            ModelSource::Seeded(_) => false,
            ModelSource::File(_) => true,
            ModelSource::Loaded { trained, .. } => *trained,
        }
    }

    /// The model identifier announced in `ready.model` and `/v1/models`.
    pub fn id(&self) -> String {
        match self {
            ModelSource::Embedded => DEFAULT_MODEL_ID.to_owned(),
            ModelSource::Seeded(seed) => format!("mambatalk-stream-random-seed{seed}"),
            ModelSource::File(path) => path.file_stem().map_or_else(
                || "mambatalk-stream".to_owned(),
                |s| s.to_string_lossy().into_owned(),
            ),
            ModelSource::Loaded { id, .. } => id.clone(),
        }
    }
}

/// The trained default model ([`DEFAULT_MODEL`]).
pub fn default_model() -> Result<StreamModel, ServerError> {
    let dev = Device::Cpu;
    let cfg: ModelConfig =
        serde_json::from_str(DEFAULT_MODEL_CONFIG).map_err(|e| ServerError::ModelConfig {
            path: "embedded default model".into(),
            reason: e.to_string(),
        })?;
    let weights = mambatalk_model::weights::Weights::from_safetensors_bytes(
        DEFAULT_MODEL,
        "embedded default model",
        &dev,
    )?;
    Ok(StreamModel::from_weights(cfg, &weights, &dev)?)
}

/// The default `stream` model with seeded random weights.
pub fn seeded_model(seed: u64) -> Result<StreamModel, ServerError> {
    let vb = mambatalk_model::weights::seeded_var_builder(seed, DType::F32, &Device::Cpu);
    Ok(StreamModel::from_var_builder(
        ModelConfig::default_stream(),
        vb,
    )?)
}

/// Everything [`crate::serve`] needs.
#[derive(Debug, Clone)]
pub struct Config {
    /// The model to serve.
    pub model: ModelSource,
    /// Most concurrent sessions; more get `too_many_sessions` (4429).
    pub max_sessions: usize,
    /// Largest client message in bytes (`message_too_large`, 4413).
    pub max_message_bytes: usize,
    /// Longest session in seconds of received audio (`session_too_long`, 4413).
    pub max_session_seconds: u32,
    /// Longest gap between client data messages (`idle_timeout`, 4408).
    pub idle_timeout: Duration,
    /// Most frames queued for a client that does not read (`slow_consumer`, 4429).
    pub output_queue_frames: usize,
    /// Longest time one socket write may take before the client counts as a slow consumer.
    pub write_timeout: Duration,
    /// How long a session whose connection dropped waits for a resume (0 = not resumable).
    pub resume_grace: Duration,
    /// Bearer token required from clients, if any.
    pub token: Option<String>,
    /// Allowed `Origin` headers; empty = any.
    pub allowed_origins: Vec<String>,
    /// Inference worker threads.
    pub workers: usize,
    /// How long a worker with several sessions gathers input before a batched step
    /// (latency against batching efficiency; 0 = step as soon as anything arrives).
    pub batch_window: Duration,
    /// Directory served at `/` (the web client), if any.
    pub web_root: Option<PathBuf>,
    /// Largest `POST /v1/generate` request body in bytes (`body_too_large`, 413).
    pub max_body_bytes: usize,
    /// Longest audio file `POST /v1/generate` accepts, seconds (`audio_too_long`, 413).
    pub max_audio_seconds: u32,
    /// Most `POST /v1/generate` jobs reading their body, decoding or running at once; more
    /// get `busy` (429).
    pub max_jobs: usize,
    /// Longest wait for a complete HTTP request head, on a new connection and between the
    /// requests of a kept-alive one (the connection is then closed).
    pub header_timeout: Duration,
    /// Longest time a `POST /v1/generate` body may take to arrive (`body_timeout`, 408).
    pub body_timeout: Duration,
    /// Most HTTP connections served normally; beyond it a few more are answered on `/health`
    /// and `/ready` only ([`crate::listen`]).
    pub max_connections: usize,
    /// Longest drain after the shutdown signal; then every connection still open is dropped.
    pub shutdown_timeout: Duration,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            model: ModelSource::Embedded,
            max_sessions: defaults::MAX_SESSIONS,
            max_message_bytes: defaults::MAX_MESSAGE_BYTES,
            max_session_seconds: defaults::MAX_SESSION_SECONDS,
            idle_timeout: Duration::from_secs(defaults::IDLE_TIMEOUT_SECONDS),
            output_queue_frames: defaults::OUTPUT_QUEUE_FRAMES,
            write_timeout: Duration::from_secs(defaults::WRITE_TIMEOUT_SECONDS),
            resume_grace: Duration::from_secs(defaults::RESUME_GRACE_SECONDS),
            token: None,
            allowed_origins: Vec::new(),
            workers: default_workers(),
            batch_window: Duration::from_millis(defaults::BATCH_WINDOW_MS),
            web_root: Some(default_web_root()),
            max_body_bytes: defaults::MAX_BODY_BYTES,
            max_audio_seconds: defaults::MAX_AUDIO_SECONDS,
            max_jobs: defaults::MAX_JOBS,
            header_timeout: Duration::from_secs(defaults::HEADER_TIMEOUT_SECONDS),
            body_timeout: Duration::from_secs(defaults::BODY_TIMEOUT_SECONDS),
            max_connections: defaults::MAX_CONNECTIONS,
            shutdown_timeout: Duration::from_secs(defaults::SHUTDOWN_TIMEOUT_SECONDS),
        }
    }
}

impl Config {
    /// The limits announced in `ready.limits`.
    pub fn limits(&self) -> mambatalk_protocol::Limits {
        mambatalk_protocol::Limits {
            max_message_bytes: self.max_message_bytes as u64,
            max_session_seconds: self.max_session_seconds,
            idle_timeout_seconds: u32::try_from(self.idle_timeout.as_secs_f64().ceil() as u64)
                .unwrap_or(u32::MAX),
            output_queue_frames: u32::try_from(self.output_queue_frames).unwrap_or(u32::MAX),
            resume_grace_seconds: u32::try_from(self.resume_grace.as_secs()).unwrap_or(u32::MAX),
        }
    }
}

/// Number of cores (at least 1).
pub fn default_workers() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The repository's `web_client` folder, located at build time.
pub fn default_web_root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../web_client"))
}

/// Command line and environment of the `mambatalk-server` binary.
#[derive(Debug, Parser)]
#[command(
    name = "mambatalk-server",
    version,
    about = "Streams speech PCM in, 30 fps SMPL-X motion out (protocol v1)"
)]
pub struct Cli {
    /// Address to listen on.
    #[arg(long, env = "MAMBATALK_BIND", default_value = defaults::BIND)]
    pub bind: SocketAddr,
    /// Checkpoint to serve (config in PATH.json); default: the trained model compiled into
    /// the binary.
    #[arg(long, env = "MAMBATALK_MODEL")]
    pub model: Option<PathBuf>,
    /// Serve the default architecture with seeded random (untrained) weights instead.
    #[arg(long, env = "MAMBATALK_RANDOM_WEIGHTS", conflicts_with = "model")]
    pub random_weights: bool,
    /// Most concurrent sessions.
    #[arg(long, env = "MAMBATALK_MAX_SESSIONS", default_value_t = defaults::MAX_SESSIONS)]
    pub max_sessions: usize,
    /// Largest client message, bytes.
    #[arg(long, env = "MAMBATALK_MAX_MESSAGE_BYTES", default_value_t = defaults::MAX_MESSAGE_BYTES)]
    pub max_message_bytes: usize,
    /// Longest session, seconds of audio.
    #[arg(long, env = "MAMBATALK_MAX_SESSION_SECONDS", default_value_t = defaults::MAX_SESSION_SECONDS)]
    pub max_session_seconds: u32,
    /// Idle timeout, seconds.
    #[arg(long, env = "MAMBATALK_IDLE_TIMEOUT_SECONDS", default_value_t = defaults::IDLE_TIMEOUT_SECONDS)]
    pub idle_timeout_seconds: u64,
    /// Most frames queued per client before `slow_consumer`.
    #[arg(long, env = "MAMBATALK_OUTPUT_QUEUE_FRAMES", default_value_t = defaults::OUTPUT_QUEUE_FRAMES)]
    pub output_queue_frames: usize,
    /// Longest socket write before `slow_consumer`, seconds.
    #[arg(long, env = "MAMBATALK_WRITE_TIMEOUT_SECONDS", default_value_t = defaults::WRITE_TIMEOUT_SECONDS)]
    pub write_timeout_seconds: u64,
    /// Seconds a session survives a dropped connection, waiting for a resume (0 = off).
    #[arg(long, env = "MAMBATALK_RESUME_GRACE_SECONDS", default_value_t = defaults::RESUME_GRACE_SECONDS)]
    pub resume_grace_seconds: u64,
    /// Bearer token clients must present (header or `start.token`).
    #[arg(long, env = "MAMBATALK_TOKEN")]
    pub token: Option<String>,
    /// Comma-separated allowed Origin values (empty = any).
    #[arg(long, env = "MAMBATALK_ALLOWED_ORIGINS", value_delimiter = ',')]
    pub allowed_origins: Vec<String>,
    /// Inference worker threads (default: number of cores).
    #[arg(long, env = "MAMBATALK_WORKERS")]
    pub workers: Option<usize>,
    /// Milliseconds a worker gathers input from its sessions before a batched step (0 = none).
    #[arg(long, env = "MAMBATALK_BATCH_WINDOW_MS", default_value_t = defaults::BATCH_WINDOW_MS)]
    pub batch_window_ms: u64,
    /// Directory served at `/` (default: the repository's web_client).
    #[arg(long, env = "MAMBATALK_WEB_ROOT")]
    pub web_root: Option<PathBuf>,
    /// Seed of --random-weights.
    #[arg(long, env = "MAMBATALK_SEED", default_value_t = defaults::SEED)]
    pub seed: u64,
    /// Largest `POST /v1/generate` body, bytes.
    #[arg(long, env = "MAMBATALK_MAX_BODY_BYTES", default_value_t = defaults::MAX_BODY_BYTES)]
    pub max_body_bytes: usize,
    /// Longest audio file `POST /v1/generate` accepts, seconds.
    #[arg(long, env = "MAMBATALK_MAX_AUDIO_SECONDS", default_value_t = defaults::MAX_AUDIO_SECONDS)]
    pub max_audio_seconds: u32,
    /// Most concurrent `POST /v1/generate` jobs.
    #[arg(long, env = "MAMBATALK_MAX_JOBS", default_value_t = defaults::MAX_JOBS)]
    pub max_jobs: usize,
    /// Longest wait for a complete HTTP request head (and keep-alive idle time), seconds.
    #[arg(long, env = "MAMBATALK_HEADER_TIMEOUT_SECONDS", default_value_t = defaults::HEADER_TIMEOUT_SECONDS)]
    pub header_timeout_seconds: u64,
    /// Longest time a `POST /v1/generate` body may take to arrive, seconds.
    #[arg(long, env = "MAMBATALK_BODY_TIMEOUT_SECONDS", default_value_t = defaults::BODY_TIMEOUT_SECONDS)]
    pub body_timeout_seconds: u64,
    /// Most HTTP connections served normally (websockets included).
    #[arg(long, env = "MAMBATALK_MAX_CONNECTIONS", default_value_t = defaults::MAX_CONNECTIONS)]
    pub max_connections: usize,
    /// Longest drain after SIGTERM, seconds.
    #[arg(long, env = "MAMBATALK_SHUTDOWN_TIMEOUT_SECONDS", default_value_t = defaults::SHUTDOWN_TIMEOUT_SECONDS)]
    pub shutdown_timeout_seconds: u64,
}

impl Cli {
    /// The server configuration these options describe.
    pub fn to_config(&self) -> Config {
        Config {
            model: match (&self.model, self.random_weights) {
                (Some(path), _) => ModelSource::File(path.clone()),
                (None, true) => ModelSource::Seeded(self.seed),
                (None, false) => ModelSource::Embedded,
            },
            max_sessions: self.max_sessions,
            max_message_bytes: self.max_message_bytes,
            max_session_seconds: self.max_session_seconds,
            idle_timeout: Duration::from_secs(self.idle_timeout_seconds.max(1)),
            output_queue_frames: self.output_queue_frames.max(1),
            write_timeout: Duration::from_secs(self.write_timeout_seconds.max(1)),
            resume_grace: Duration::from_secs(self.resume_grace_seconds),
            token: self.token.clone().filter(|t| !t.is_empty()),
            allowed_origins: self
                .allowed_origins
                .iter()
                .map(|o| o.trim().to_owned())
                .filter(|o| !o.is_empty())
                .collect(),
            workers: self.workers.unwrap_or_else(default_workers).max(1),
            batch_window: Duration::from_millis(self.batch_window_ms.min(1000)),
            web_root: Some(self.web_root.clone().unwrap_or_else(default_web_root)),
            max_body_bytes: self.max_body_bytes,
            max_audio_seconds: self.max_audio_seconds,
            max_jobs: self.max_jobs.max(1),
            header_timeout: Duration::from_secs(self.header_timeout_seconds.max(1)),
            body_timeout: Duration::from_secs(self.body_timeout_seconds.max(1)),
            max_connections: self.max_connections.max(1),
            shutdown_timeout: Duration::from_secs(self.shutdown_timeout_seconds),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(args: &[&str]) -> Config {
        let mut argv = vec!["mambatalk-server"];
        argv.extend_from_slice(args);
        Cli::try_parse_from(argv).expect("arguments").to_config()
    }

    #[test]
    fn batch_window_defaults_parses_and_is_bounded() {
        assert_eq!(
            parse(&[]).batch_window,
            Duration::from_millis(DEFAULT_BATCH_WINDOW_MS)
        );
        assert_eq!(
            parse(&["--batch-window-ms", "0"]).batch_window,
            Duration::ZERO
        );
        assert_eq!(
            parse(&["--batch-window-ms", "12"]).batch_window,
            Duration::from_millis(12)
        );
        assert_eq!(
            parse(&["--batch-window-ms", "999999"]).batch_window,
            Duration::from_secs(1)
        );
        assert!(Cli::try_parse_from(["mambatalk-server", "--batch-window-ms", "-1"]).is_err());
        assert_eq!(parse(&["--workers", "3"]).workers, 3);
    }

    #[test]
    fn connection_timeouts_default_parse_and_are_bounded() {
        let c = parse(&[]);
        assert_eq!(c.header_timeout, Duration::from_secs(10));
        assert_eq!(c.body_timeout, Duration::from_secs(60));
        assert_eq!(c.max_connections, 1024);
        assert_eq!(c.shutdown_timeout, Duration::from_secs(20));
        let c = parse(&[
            "--header-timeout-seconds",
            "0",
            "--body-timeout-seconds",
            "5",
            "--max-connections",
            "0",
            "--shutdown-timeout-seconds",
            "3",
        ]);
        assert_eq!(c.header_timeout, Duration::from_secs(1));
        assert_eq!(c.body_timeout, Duration::from_secs(5));
        assert_eq!(c.max_connections, 1);
        assert_eq!(c.shutdown_timeout, Duration::from_secs(3));
        let d = Config::default();
        assert_eq!(
            (d.header_timeout, d.body_timeout, d.shutdown_timeout),
            (
                Duration::from_secs(10),
                Duration::from_secs(60),
                Duration::from_secs(20)
            )
        );
    }

    /// The protocol crate's default limits (PROTOCOL §10) are this server's: the command
    /// line's defaults and `Config::default` announce exactly them.
    #[test]
    fn default_limits_are_the_protocol_defaults() {
        assert_eq!(parse(&[]).limits(), mambatalk_protocol::Limits::default());
        assert_eq!(
            Config::default().limits(),
            mambatalk_protocol::Limits::default()
        );
    }
}
