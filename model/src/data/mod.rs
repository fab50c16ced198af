//! The BEAT2 dataset: file readers, vocabulary, per-frame alignment and windowing, shared by
//! the trainer, the evaluation code and the tests (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py,
//! dataloaders/build_vocab.py).
//!
//! Layout of a dataset root (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py `__init__`, `cache_generation`):
//!
//! ```text
//! smplxflame_30/<id>.npz     poses [N,165], expressions [N,100], trans [N,3], betas [300] (+ strings)
//! wave16k/<id>.wav           16 kHz mono speech (PCM 8/16/24/32-bit or 32-bit float)
//! textgrid/<id>.TextGrid     optional word alignment (tier 0); missing -> every word is PAD
//! train_test_split.csv       columns id,type (train / val / test / additional)
//! ```
//!
//! * [`npz`]: numeric arrays from npz/npy files with mixed dtypes and string entries.
//! * [`wav`]: 16 kHz mono WAV in any PCM or float sample format, normalised to `[-1, 1]`.
//! * [`textgrid`]: a Praat TextGrid parser (long and short text formats, UTF-8 / UTF-16).
//! * [`vocab`]: the word vocabulary (PAD/SOS/EOS/UNK + words) and per-frame word alignment.
//! * [`beat2`]: the dataset reader, [`beat2::Sequence`], the per-part vectors, windowing and
//!   mirror augmentation.
//!
//! Every problem with a file is a [`DataError`] naming the file and what is wrong with it;
//! it converts into [`crate::ModelError::Data`] at the crate boundary.

pub mod beat2;
pub mod npz;
pub mod textgrid;
pub mod vocab;
pub mod wav;

use std::path::PathBuf;

/// Result alias of the data module.
pub type Result<T> = std::result::Result<T, DataError>;

/// What is wrong with one array of an npz/npy file (the file is named by the enclosing
/// [`DataError::Array`], or by the caller).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ArrayIssue {
    /// The archive has no entry of this name.
    #[error("missing array `{0}`")]
    Missing(String),
    /// The entry's dimensions are not the expected ones.
    #[error("array `{key}` has shape {found:?}, expected {expected}")]
    Shape {
        /// Entry name.
        key: String,
        /// Expected dimensions, e.g. `[N, 165]`.
        expected: String,
        /// Dimensions found.
        found: Vec<usize>,
    },
    /// The entry is not numeric (a string, a pickled object such as a scipy sparse matrix, ...).
    #[error("array `{key}` has dtype `{dtype}`, expected a dense numeric array")]
    Dtype {
        /// Entry name.
        key: String,
        /// numpy type descriptor, e.g. `|O` or `<U7`.
        dtype: String,
    },
    /// The entry holds a NaN or an infinity.
    #[error("array `{key}` has a non-finite value ({value}) at flat index {index}")]
    NonFinite {
        /// Entry name.
        key: String,
        /// Row-major index of the first bad value.
        index: usize,
        /// The bad value.
        value: f32,
    },
    /// The entry's bytes could not be read (truncated or corrupt).
    #[error("cannot read array `{key}`: {reason}")]
    Read {
        /// Entry name.
        key: String,
        /// What the reader reported.
        reason: String,
    },
}

/// A data file that cannot be used, and why. Every variant names the file (or the sequence id).
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// The file is missing, unreadable or not in the expected container format.
    #[error("cannot read `{}`: {reason}", path.display())]
    Read {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        reason: String,
    },
    /// An npz entry is missing, has the wrong shape or dtype, or holds NaN/Inf.
    #[error("`{}`: {issue}", path.display())]
    Array {
        /// The npz file.
        path: PathBuf,
        /// The problem with the entry.
        issue: ArrayIssue,
    },
    /// `poses`, `expressions` and `trans` do not have the same number of frames.
    #[error("`{}`: frame counts differ: poses {poses}, expressions {expressions}, trans {trans}", path.display())]
    LengthMismatch {
        /// The npz file.
        path: PathBuf,
        /// Frames of `poses`.
        poses: usize,
        /// Frames of `expressions`.
        expressions: usize,
        /// Frames of `trans`.
        trans: usize,
    },
    /// `mocap_frame_rate` is present and is not 30.
    #[error("`{}`: mocap_frame_rate is {found}, expected 30", path.display())]
    FrameRate {
        /// The npz file.
        path: PathBuf,
        /// The stored rate.
        found: f32,
    },
    /// The WAV file is malformed, truncated or of an unsupported format.
    #[error("`{}`: invalid WAV: {reason}", path.display())]
    Wav {
        /// The WAV file.
        path: PathBuf,
        /// What the decoder reported.
        reason: String,
    },
    /// The WAV file is not sampled at 16 kHz.
    #[error("`{}`: sample rate is {found} Hz, expected 16000 Hz", path.display())]
    SampleRate {
        /// The WAV file.
        path: PathBuf,
        /// The stored rate.
        found: u32,
    },
    /// The WAV file is not mono.
    #[error("`{}`: {found} channels, expected 1 (mono)", path.display())]
    Channels {
        /// The WAV file.
        path: PathBuf,
        /// The stored channel count.
        found: u16,
    },
    /// The TextGrid does not parse.
    #[error("`{}`: line {line}: {reason}", path.display())]
    TextGrid {
        /// The TextGrid file.
        path: PathBuf,
        /// 1-based line of the problem (the last line for a truncated file).
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// The split CSV is malformed.
    #[error("`{}`: line {line}: {reason}", path.display())]
    Split {
        /// The CSV file.
        path: PathBuf,
        /// 1-based line of the problem.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// The vocabulary JSON is malformed.
    #[error("`{}`: invalid vocabulary: {reason}", path.display())]
    Vocab {
        /// The JSON file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A sequence id does not follow `<speaker>_<name>_...` with a known speaker number.
    #[error("invalid sequence id `{id}`: {reason}")]
    BadId {
        /// The id.
        id: String,
        /// What is wrong.
        reason: String,
    },
}
