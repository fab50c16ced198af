//! The training loop of the `stream` model: stage 1 (part VQ-VAEs and the global-motion
//! autoencoder) and stage 2 (the generator against the frozen VQ codes), with checkpoints
//! that resume exactly.
//!
//! The maths (losses, batches, Adam, initialisation) is `mambatalk_model::train`; this crate
//! owns the data split, the schedule, validation, checkpoints and progress output.
//!
//! # Output directory
//!
//! | file | what |
//! | --- | --- |
//! | `model.safetensors` | every network under the stream prefixes (`generator.`, `face.`, ...): loads with `StreamModel::from_weights` |
//! | `model.safetensors.json` | the `ModelConfig` |
//! | `optimizer.safetensors` | Adam moments (`adam.m.<name>`, `adam.v.<name>`) and `adam.step` of the current stage |
//! | `state.json` | stage, step, epoch, seed and the batch geometry ([`State`]) |
//! | `history.jsonl` | one line per step: stage, step, epoch, loss, gradient norm, terms |
//!
//! # Determinism
//!
//! Given the seed, everything is a function of `(stage, step)`: the initial weights (drawn by
//! name), the window order of each epoch and each step's mask. A checkpoint holds the
//! weights, the Adam moments and the step, so `--resume` continues the exact trajectory.
//!
//! # Modules
//!
//! * [`args`]: the command line (one subcommand per task).
//! * [`run`]: `stage1` / `stage2` / `all` from configuration to summary.
//! * `stage` (private): one stage's step loop, validation, codebook revival.
//! * `data` (private): takes, the split, windows, words, augmentation.
//! * `data_init` (private): data-dependent initial values.
//! * [`checkpoint`]: output directory files, weights loading, `export`.
//! * [`summary`]: what a run reports.
//! * [`eval`]: `eval`, the held-out report. [`figures`]: `figures`, motion quality of WAV clips.

pub mod args;
pub mod checkpoint;
mod data;
mod data_init;
pub mod eval;
pub mod figures;
pub mod run;
mod stage;
pub mod summary;

pub use args::{Args, Cli, Command, ExportArgs, StageArg};
pub use checkpoint::{State, export};
pub use eval::{EvalArgs, Report, run_eval};
pub use run::run;
pub use summary::{StageSummary, Summary, Usage};

/// Stream labels of [`Rng::derive`].
pub(crate) const RNG_ORDER: u64 = 1;
pub(crate) const RNG_MASK: u64 = 2;
pub(crate) const RNG_VAL_MASK: u64 = 3;
pub(crate) const RNG_REVIVE: u64 = 4;
pub(crate) const RNG_WORDS: u64 = 5;
pub(crate) const RNG_AUGMENT: u64 = 6;
