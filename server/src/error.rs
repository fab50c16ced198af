//! Errors crossing module boundaries of the server.

use thiserror::Error;

/// What can go wrong while starting or running the server (not per-session protocol errors:
/// those are `error` messages on the session's socket).
#[derive(Debug, Error)]
pub enum ServerError {
    /// The model could not be loaded or built.
    #[error("model: {0}")]
    Model(#[from] mambatalk_model::ModelError),
    /// A model config file could not be read or parsed.
    #[error("model config {path}: {reason}")]
    ModelConfig {
        /// The config file.
        path: String,
        /// What went wrong.
        reason: String,
    },
    /// An I/O error (binding, serving).
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    /// The resampler could not be built for a rate.
    #[error("resampler: {0}")]
    Resampler(String),
    /// An inference worker could not be started or is gone.
    #[error("inference worker: {0}")]
    Worker(String),
    /// Anything else that should not happen.
    #[error("internal: {0}")]
    Internal(String),
}
