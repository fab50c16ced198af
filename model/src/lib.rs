//! # mambatalk-model
//!
//! MambaTalk (speech -> holistic gesture) in candle, pure and synchronous.
//!
//! ## Modules, from the leaves up
//!
//! * [`error`]: [`ModelError`], the crate's error type.
//! * `kernels` (private): the matrix-product kernels behind a safe, extent-checked API, and the
//!   Mamba conv and scan kernels; all of the crate's `unsafe` code.
//! * [`nn`]: Linear, LayerNorm, Embedding, Conv1d (+ folded BatchNorm), activations.
//! * [`mamba`]: the Mamba1 mixer with carried [`mamba::MambaState`], blocks, `MambaScan`,
//!   `MambaModel`.
//! * [`transformer`]: PyTorch-equivalent attention layers, KV caches, positional encoding, `Mlp`.
//! * [`audio`]: `BasicBlock` / `WavEncoder`, the stream `FrameEncoder` and the audio feature
//!   channels.
//! * [`vq`]: the per-part VQ-VAEs and the global-motion VAE.
//! * [`generator`]: the MambaTalk generator (fusion, speakers, GlobalScan, LocalScan, streaming
//!   step).
//! * [`config`]: [`config::ModelConfig`], the whole-model configuration (official and stream
//!   presets).
//! * [`networks`]: the six networks of a configuration, built once for both inference paths.
//! * [`rotation`], [`skeleton`]: rotation conversions, SMPL-X joints, part masks, vector layouts.
//! * [`motion`]: output frames, clips, seeds, translation integration, pose assembly.
//! * [`kinematics`]: SMPL-X forward kinematics (built-in rest skeleton or a model file) and foot
//!   contacts.
//! * [`quality`]: motion-quality figures against the audio (body speed, jaw-voice correlation, face
//!   motion).
//! * [`rng`]: the seeded SplitMix64 generator of training and of the streaming sampler.
//! * [`data`]: the BEAT2 dataset reader (npz, WAV, TextGrid, vocabulary, windows, part vectors).
//! * [`pipeline`]: official windowed inference from audio features to SMPL-X motion.
//! * [`stream`]: the causal front-end, the stream model and its incremental, batched sessions.
//! * [`weights`]: safetensors / PyTorch checkpoint loading with strict name and shape checks.
//! * `train` (feature `train`): training maths: losses, batches, seeded init, Adam with saveable
//!   state.
//! * `fixture` (feature `fixtures`): official-reference fixtures and the checks that run on them.
//!
//! ## Shape vocabulary of the doc comments
//!
//! Shapes are written `[dim, dim, ...]`, row-major, with these names:
//!
//! * `batch`: windows (or clips) processed together by a whole-sequence pass.
//! * `n`: sessions stepped together by a streaming step, one row each; a step of several
//!   frames per session (`[n, frames, ..]`, or `[n * frames, ..]` as rows) is session-major:
//!   the frames of session 0 in order, then those of session 1, and so on.
//! * `frames`: 30 fps motion frames (`t` in kernel comments); `samples`: 16 kHz audio samples.
//! * `hidden`, `audio_f`, `motion_f`: the generator's widths ([`generator::GeneratorConfig`]).
//! * `codebook` (or `codes`): the part VQ-VAEs' code count, also the latent width.
//! * `d_model`, `d_inner`, `d_state`, `d_conv`: a Mamba mixer's widths ([`mamba::MambaConfig`]).
//! * `dims` / `features`: front-end feature width; `in`, `out`: a layer's input and output widths.
//! * Fixed widths: 165 axis-angle pose (55 joints x 3), 330 6D pose, 337 generator motion
//!   rows (6D pose, translation, 4 contacts), 100 FLAME expressions.

#![deny(clippy::undocumented_unsafe_blocks)]

pub mod audio;
pub mod config;
pub mod data;
pub mod error;
#[cfg(feature = "fixtures")]
pub mod fixture;
pub mod generator;
mod kernels;
pub mod kinematics;
pub mod mamba;
pub mod motion;
pub mod networks;
pub mod nn;
pub mod pipeline;
pub mod quality;
pub mod rng;
pub mod rotation;
pub mod skeleton;
pub mod stream;
#[cfg(feature = "train")]
pub mod train;
pub mod transformer;
pub mod vq;
pub mod weights;

pub use error::{ModelError, Result};
