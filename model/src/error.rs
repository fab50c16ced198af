//! Error types at the `mambatalk-model` boundary.

use std::path::PathBuf;

/// Everything that can go wrong while loading weights or running the model.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A weight the module needs is not in the checkpoint.
    #[error("missing weight `{name}` (expected shape {expected:?})")]
    MissingWeight { name: String, expected: Vec<usize> },

    /// A weight exists but its shape is not the one the configuration implies.
    #[error("weight `{name}` has shape {found:?}, expected {expected:?}")]
    ShapeMismatch {
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },

    /// The checkpoint holds tensors the module does not use (listed, sorted; at most 20 shown).
    #[error("checkpoint has {count} unexpected weight(s): {}", shown.join(", "))]
    UnexpectedWeights { count: usize, shown: Vec<String> },

    /// A checkpoint or data file could not be read or parsed.
    #[error("cannot read `{path}`: {reason}")]
    File { path: PathBuf, reason: String },

    /// A configuration is inconsistent.
    #[error("invalid configuration: {0}")]
    Config(String),

    /// The caller passed tensors of the wrong shape or content.
    #[error("invalid input: {0}")]
    Input(String),

    /// A session holds [`crate::stream::session::MAX_PENDING_WORDS`] words that can still
    /// affect a frame; more were sent (nothing of the message was taken).
    #[error(
        "too many pending words: at most {limit} words that end after the current frame may be held"
    )]
    TooManyWords { limit: usize },

    /// An error inside candle (shape errors in model code end up here).
    #[error(transparent)]
    Candle(#[from] candle_core::Error),

    /// A dataset file (BEAT2 npz / WAV / TextGrid / split / vocabulary) is unusable.
    #[error(transparent)]
    Data(#[from] crate::data::DataError),
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, ModelError>;

impl ModelError {
    pub(crate) fn file(path: impl Into<PathBuf>, reason: impl ToString) -> Self {
        ModelError::File {
            path: path.into(),
            reason: reason.to_string(),
        }
    }
}
