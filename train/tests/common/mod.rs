//! Shared set-up of the training tests: a temporary BEAT2-layout root holding the real sample
//! take, a small stream config, and argument lists.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use candle_core::{DType, Device};
use candle_nn::{VarBuilder, VarMap};
use clap::Parser;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::data::beat2::{Beat2, LoadOptions};
use mambatalk_model::stream::frontend::FrontEnd;
use mambatalk_model::stream::session::StreamModel;
use mambatalk_model::train::batch::Clip;
use mambatalk_model::train::{VqNets, small_stream_config};
use mambatalk_train::Args;

pub(crate) const ID: &str = "2_scott_0_1_1";
const SAMPLE_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data/beat2");

/// A fresh temporary directory for test `name`.
pub(crate) fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mambatalk-train-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn link(from: &Path, to: &Path) {
    // A second dataset under the same root: `to` may already be a link to `from`, and
    // copying over it would truncate the sample itself.
    if std::fs::symlink_metadata(to).is_ok() {
        return;
    }
    #[cfg(unix)]
    if std::os::unix::fs::symlink(from, to).is_ok() {
        return;
    }
    std::fs::copy(from, to).unwrap();
}

/// A BEAT2-layout root under `dir` with the sample take as the only training take.
pub(crate) fn dataset(dir: &Path) -> PathBuf {
    let root = dir.join("beat2");
    for sub in ["smplxflame_30", "wave16k"] {
        std::fs::create_dir_all(root.join(sub)).unwrap();
    }
    link(
        &Path::new(SAMPLE_DIR).join(format!("{ID}.npz")),
        &root.join("smplxflame_30").join(format!("{ID}.npz")),
    );
    link(
        &Path::new(SAMPLE_DIR).join(format!("{ID}.wav")),
        &root.join("wave16k").join(format!("{ID}.wav")),
    );
    std::fs::write(
        root.join("train_test_split.csv"),
        format!("id,type\n{ID},train\n"),
    )
    .unwrap();
    std::fs::create_dir_all(root.join("textgrid")).unwrap();
    link(
        &Path::new(SAMPLE_DIR).join(format!("{ID}.TextGrid")),
        &root.join("textgrid").join(format!("{ID}.TextGrid")),
    );
    root
}

/// The test model: generator width 32, codebooks of 32 codes.
pub(crate) fn small_config() -> ModelConfig {
    small_stream_config(32, 32)
}

/// Writes the test config as JSON under `dir`.
pub(crate) fn config_file(dir: &Path) -> PathBuf {
    let path = dir.join("config.json");
    std::fs::write(
        &path,
        serde_json::to_string_pretty(&small_config()).unwrap(),
    )
    .unwrap();
    path
}

/// Parses a command line (without the program name).
pub(crate) fn args(line: &[&str]) -> Args {
    let cli = mambatalk_train::Cli::parse_from(
        std::iter::once("mambatalk-train").chain(line.iter().copied()),
    );
    match cli.command.training() {
        Some(args) => args,
        None => panic!("not a training command: {:?}", cli.command),
    }
}

/// The small config's networks on one var map, initialised with `seed`: the stream model and
/// the part VQ-VAEs (both read the same variables).
pub(crate) fn seeded_nets(seed: u64) -> (VarMap, StreamModel, VqNets) {
    let cfg = small_config();
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    StreamModel::from_var_builder(
        cfg.clone(),
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
    )
    .unwrap();
    mambatalk_model::train::init::init_var_map(&varmap, seed, |_| true).unwrap();
    let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
    let model = StreamModel::from_var_builder(cfg.clone(), vb.clone()).unwrap();
    let nets = VqNets::new(&cfg, vb).unwrap();
    (varmap, model, nets)
}

/// The sample take under `root` as a training clip of its first `frames` frames.
pub(crate) fn sample_clip(root: &Path, frames: usize) -> Clip {
    let seq = Beat2::new(root)
        .load_sequence(ID, &LoadOptions::default())
        .unwrap();
    let front = FrontEnd::new(Default::default()).unwrap();
    Clip::new(seq, &front, Some(frames))
}
