//! # mambatalk-model
//!
//! MambaTalk (speech -> holistic gesture) in candle, pure and synchronous.
//!
//! Layout, from the leaves up:
//! * [`nn`]: Linear, LayerNorm, Conv1d (+ folded BatchNorm), activations.
//! * [`mamba`]: the Mamba1 mixer with carried [`mamba::MambaState`], blocks, `MambaScan`, `MambaModel`.
//! * [`transformer`]: PyTorch-equivalent attention layers, positional encoding, `MLP`.
//! * [`audio`]: `BasicBlock` / `WavEncoder` and the audio feature channels.
//! * [`vq`]: the per-part VQ-VAEs and the global-motion VAE.
//! * [`generator`]: the MambaTalk generator (fusion, speakers, GlobalScan, LocalScan).
//! * [`rotation`], [`skeleton`]: rotation conversions, SMPL-X joints, part masks, vector layouts.
//! * [`kinematics`]: SMPL-X forward kinematics (built-in rest skeleton or a model file) and foot contacts.
//! * [`data`]: the BEAT2 dataset reader (npz, WAV, TextGrid, vocabulary, windows, part vectors).
//! * [`pipeline`]: official windowed inference from audio features to SMPL-X motion.
//! * [`stream`]: the causal streaming configuration and its incremental engine.
//! * [`train`]: training maths: stage-1/2 losses, batches, seeded init, Adam with saveable state.
//! * [`config`]: the whole-model configuration (official and stream presets).
//! * [`weights`]: safetensors / PyTorch checkpoint loading with strict name and shape checks.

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
