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

use std::fmt;
use std::io::Write;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use clap::{Parser, ValueEnum};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use mambatalk_model::config::ModelConfig;
use mambatalk_model::data::beat2::{Beat2, LoadOptions, Split};
use mambatalk_model::skeleton::Part;
use mambatalk_model::stream::frontend::FrontEnd;
use mambatalk_model::stream::session::StreamModel;
use mambatalk_model::train::batch::{
    Batch, Clip, Rng, WindowRef, feature_stats, mask_ratio, window_starts,
};
use mambatalk_model::train::losses::{CodebookUsage, LossTerms};
use mambatalk_model::train::optim::{Adam, AdamConfig, clip_grad_norm};
use mambatalk_model::train::{
    Stage1Options, Stage2Options, VqNets, init, part_targets, revive_codes, stage1_loss,
    stage2_loss,
};
use serde::{Deserialize, Serialize};

pub mod eval;
pub mod figures;
pub use eval::{EvalArgs, Report, run_eval};

/// Which stages to run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum StageArg {
    /// Part VQ-VAEs and the global-motion autoencoder.
    Stage1,
    /// The generator (needs stage-1 weights in `--out`).
    Stage2,
    /// Stage 1, then stage 2.
    All,
}

/// Command line.
#[derive(Clone, Debug, Parser)]
#[command(
    name = "mambatalk-train",
    version,
    about = "Trains the mambatalk stream model (stage 1: VQ-VAEs, stage 2: generator)"
)]
pub struct Args {
    /// stage1, stage2 or all.
    #[arg(value_enum)]
    pub stage: StageArg,
    /// BEAT2-layout dataset root (smplxflame_30/, wave16k/, optional train_test_split.csv).
    #[arg(long)]
    pub data: PathBuf,
    /// ModelConfig JSON (default: ModelConfig::default_stream()).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output directory (checkpoints, state, history).
    #[arg(long)]
    pub out: PathBuf,
    /// Epochs per stage.
    #[arg(long, default_value_t = 10)]
    pub epochs: usize,
    /// Stop each stage at this step (counted from the stage's start, across resumes).
    #[arg(long)]
    pub max_steps: Option<usize>,
    /// Windows per batch.
    #[arg(long, default_value_t = 32)]
    pub batch: usize,
    /// Frames per window (the causal stream model can use windows longer than 64).
    #[arg(long, default_value_t = 128)]
    pub window: usize,
    /// Frames between window starts (default: window / 4, rounded up).
    #[arg(long)]
    pub stride: Option<usize>,
    /// Learning rate (default: the reference's 1.5e-4 for stage 1, 2.5e-4 for stage 2).
    #[arg(long)]
    pub lr: Option<f64>,
    /// Seed of the initialisation, the window order and the masks.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue from the checkpoint in --out.
    #[arg(long)]
    pub resume: bool,
    /// Validation ids (comma separated); default: the split's val ids, else the last
    /// --val-seconds of every training take.
    #[arg(long, value_delimiter = ',')]
    pub val_ids: Vec<String>,
    /// Training ids (comma separated); default: the split's train ids, else every take.
    #[arg(long, value_delimiter = ',')]
    pub ids: Vec<String>,
    /// Seconds held out at the end of each take when there are no validation ids.
    #[arg(long, default_value_t = 10.0)]
    pub val_seconds: f64,
    /// Use only the first seconds of every take (quick runs).
    #[arg(long)]
    pub max_seconds: Option<f64>,
    /// Stage-2 global gradient-norm clip (0 = off).
    #[arg(long, default_value_t = 0.99)]
    pub clip: f64,
    /// Epochs over which the stage-2 mask ratio ramps from 0.05 to 1.
    #[arg(long, default_value_t = 200)]
    pub mask_epochs: usize,
    /// Stage 1 without codebook revival. By default (not in the reference, which trains on
    /// hours of data) the codebooks start on encoder outputs and every code no training
    /// frame chose during an epoch is reset to an encoder output at the epoch's end; without
    /// it a small dataset collapses onto a handful of codes.
    #[arg(long)]
    pub no_revive_codes: bool,
    /// The reference's step schedule: the learning rate drops x0.1 from this epoch on
    /// (the reference VQ-VAEs use 780 of 800; default: constant).
    #[arg(long)]
    pub lr_decay_epoch: Option<usize>,
    /// Start the decoders' output biases at zero as the reference does, instead of at the
    /// data mean (mean pose, mean height and contact rate).
    #[arg(long)]
    pub no_data_init: bool,
    /// Train a word-conditioned model: the vocabulary is every word of the training spans of
    /// the TextGrids (`textgrid/<id>.TextGrid`), stored in the model config; silence is PAD.
    #[arg(long)]
    pub words: bool,
    /// Stage-2 word dropout: probability that one word (all its frames) becomes UNK, so
    /// words outside the vocabulary are in distribution.
    #[arg(long, default_value_t = 0.3)]
    pub word_unk: f64,
    /// Stage-2 word dropout: probability that a window has no words at all (every frame PAD,
    /// as a client that sends none).
    #[arg(long, default_value_t = 0.3)]
    pub word_none: f64,
    /// Stage-2 audio augmentation: probability that a training window's features get a random
    /// voice warp, microphone colour, noise floor and gain residual
    /// (`mambatalk_model::train::augment`; 0 = off).
    #[arg(long, default_value_t = 0.0)]
    pub augment: f64,
    /// Seconds held out at the very end of each take from training and validation alike
    /// (a test span for figures nothing was selected on); the validation span precedes it.
    #[arg(long, default_value_t = 0.0)]
    pub test_seconds: f64,
    /// Weight of the stage-2 masked pass (the reference's two passes: 2; 0 = only the seeded
    /// pass, which is what streaming inference runs).
    #[arg(long, default_value_t = 2.0)]
    pub masked_weight: f64,
    /// Stage 2 from a fresh generator on the stage-1 networks of this model file (e.g. an
    /// exported model) instead of the checkpoint in --out.
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// Also keep the weights of every N-th step as OUT/steps/step_<N>.safetensors (+ config),
    /// for choosing a checkpoint on the validation span.
    #[arg(long)]
    pub save_every: Option<usize>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// `state.json`: where a run stands.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// 1 or 2.
    pub stage: u8,
    /// Steps of this stage done.
    pub step: usize,
    /// Epochs of this stage started (`step / steps_per_epoch`).
    pub epoch: usize,
    pub seed: u64,
    pub batch: usize,
    pub window: usize,
    pub stride: usize,
    /// Last validation loss.
    pub val_loss: Option<f64>,
}

/// Code usage of one part's quantizer on the validation windows.
#[derive(Clone, Debug, PartialEq)]
pub struct Usage {
    pub part: &'static str,
    pub used: usize,
    pub dead: usize,
    pub perplexity: f64,
}

/// One stage of one invocation.
#[derive(Clone, Debug, PartialEq)]
pub struct StageSummary {
    pub stage: u8,
    /// Step the invocation started from (0, or the resumed step).
    pub start_step: usize,
    /// Step reached.
    pub end_step: usize,
    pub steps_per_epoch: usize,
    /// Training loss of every step run here, in order.
    pub losses: Vec<f32>,
    /// `(step, validation loss)` after each epoch and at the end.
    pub val_losses: Vec<(usize, f64)>,
    /// Stage 1: codebook usage at the last validation.
    pub usage: Vec<Usage>,
    pub seconds: f64,
}

/// What [`run`] did.
#[derive(Clone, Debug, PartialEq)]
pub struct Summary {
    pub stages: Vec<StageSummary>,
    pub train_windows: usize,
    pub val_windows: usize,
    pub out: PathBuf,
}

impl fmt::Display for Summary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "training summary ({} training windows, {} validation windows) -> {}",
            self.train_windows,
            self.val_windows,
            self.out.display()
        )?;
        for s in &self.stages {
            let first = s.losses.first().copied().unwrap_or(f32::NAN);
            let last = s.losses.last().copied().unwrap_or(f32::NAN);
            write!(
                f,
                "  stage {}: steps {}..{} ({} per epoch) in {:.1} s, loss {first:.4} -> {last:.4}",
                s.stage, s.start_step, s.end_step, s.steps_per_epoch, s.seconds
            )?;
            if let Some((_, v)) = s.val_losses.last() {
                write!(f, ", validation {v:.4}")?;
            }
            writeln!(f)?;
            for u in &s.usage {
                writeln!(
                    f,
                    "    {:<5} codes used {:>4}, dead {:>4}, perplexity {:.1}",
                    u.part, u.used, u.dead, u.perplexity
                )?;
            }
        }
        Ok(())
    }
}

pub(crate) const MODEL_FILE: &str = "model.safetensors";
const OPTIMIZER_FILE: &str = "optimizer.safetensors";
const STATE_FILE: &str = "state.json";
const HISTORY_FILE: &str = "history.jsonl";

/// Stream labels of [`Rng::derive`].
const RNG_ORDER: u64 = 1;
const RNG_MASK: u64 = 2;
const RNG_VAL_MASK: u64 = 3;
const RNG_REVIVE: u64 = 4;
const RNG_WORDS: u64 = 5;
const RNG_AUGMENT: u64 = 6;

/// Variables no optimiser touches: the audio encoders' fixed feature statistics.
fn is_fixed(name: &str) -> bool {
    name.ends_with(".norm.mean") || name.ends_with(".norm.std")
}

fn stage_vars(stage: u8, name: &str) -> bool {
    if is_fixed(name) {
        return false;
    }
    match stage {
        1 => ["face.", "upper.", "hands.", "lower.", "global."]
            .iter()
            .any(|p| name.starts_with(p)),
        _ => name.starts_with("generator."),
    }
}

/// The networks built on a var map.
pub(crate) struct Nets {
    pub(crate) model: StreamModel,
    pub(crate) vq: VqNets,
}

pub(crate) fn build(cfg: &ModelConfig, varmap: &VarMap, dev: &Device) -> Result<Nets> {
    let vb = VarBuilder::from_varmap(varmap, DType::F32, dev);
    let model = StreamModel::from_var_builder(cfg.clone(), vb.clone())?;
    let vq = VqNets::new(cfg, vb)?;
    Ok(Nets { model, vq })
}

/// Sets every variable of `varmap` from a safetensors file of any float dtype (strict: a
/// missing or extra tensor, or a shape mismatch, is an error).
pub(crate) fn load_into(varmap: &VarMap, path: &Path) -> Result<()> {
    set_vars(varmap, path, |_| true, true)
}

/// Sets every stage-1 variable (the part VQ-VAEs and the global-motion autoencoder) of
/// `varmap` from the model file `path` (any float dtype; shapes must match).
fn copy_stage1(varmap: &VarMap, path: &Path) -> Result<()> {
    set_vars(varmap, path, |n| stage_vars(1, n), false)
}

/// Sets the variables of `varmap` that `select` names from the tensors of `path` (each must
/// be there with its shape); `strict` also refuses tensors the var map does not have.
fn set_vars(
    varmap: &VarMap,
    path: &Path,
    select: impl Fn(&str) -> bool,
    strict: bool,
) -> Result<()> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("loading {}", path.display()))?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
    for (name, var) in data.iter().filter(|(n, _)| select(n)) {
        let t = tensors
            .get(name)
            .with_context(|| format!("{}: no tensor `{name}`", path.display()))?;
        var.set(&t.to_dtype(var.dtype())?)
            .with_context(|| format!("{}: tensor `{name}`", path.display()))?;
    }
    if strict && let Some(extra) = tensors.keys().find(|k| !data.contains_key(*k)) {
        bail!("{}: unexpected tensor `{extra}`", path.display());
    }
    Ok(())
}

/// `mambatalk-train export`: a checkpoint as the server's model file.
#[derive(Clone, Debug, Parser)]
pub struct ExportArgs {
    /// Checkpoint directory (model.safetensors + model.safetensors.json).
    #[arg(long)]
    pub out: PathBuf,
    /// Destination weights file; its config is written beside it as FILE.json.
    #[arg(long)]
    pub to: PathBuf,
    /// Keep f32 storage (default: f16, half the size; the server computes in f32).
    #[arg(long)]
    pub f32: bool,
    /// Output smoothing of the exported model (`StreamOptions::smoothing`, 0 = off).
    #[arg(long)]
    pub smoothing: Option<f32>,
}

/// Writes the checkpoint's networks (every tensor the stream model loads) in f16 or f32
/// and its config beside them, after checking that the model builds from the result.
pub fn export(args: &ExportArgs) -> Result<u64> {
    let src = args.out.join(MODEL_FILE);
    let mut cfg = ModelConfig::read_sidecar(&src)?;
    if let Some(a) = args.smoothing {
        if !(0.0..1.0).contains(&a) {
            bail!("--smoothing {a} must be within 0..1");
        }
        match cfg.generator.stream.as_mut() {
            Some(s) => s.smoothing = a,
            None => bail!("--smoothing needs a stream model"),
        }
    }
    let tensors = candle_core::safetensors::load(&src, &Device::Cpu)
        .with_context(|| format!("loading {}", src.display()))?;
    let dtype = if args.f32 { DType::F32 } else { DType::F16 };
    let converted: std::collections::HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, v)| Ok((k, v.to_dtype(dtype)?)))
        .collect::<Result<_>>()?;
    if let Some(dir) = args.to.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    candle_core::safetensors::save(&converted, &args.to)?;
    std::fs::write(
        ModelConfig::sidecar_path(&args.to),
        serde_json::to_string_pretty(&cfg)?,
    )?;
    // The server's loader must accept it.
    StreamModel::from_checkpoint(&args.to, &Device::Cpu)
        .with_context(|| format!("{} does not load as a stream model", args.to.display()))?;
    Ok(std::fs::metadata(&args.to)?.len())
}

/// Training data: clips and windows.
struct Data {
    clips: Vec<Clip>,
    train: Vec<WindowRef>,
    val: Vec<WindowRef>,
    val_len: usize,
    /// Training frames, for the feature statistics.
    train_ranges: Vec<(usize, Range<usize>)>,
    /// `--words`: the vocabulary (ids from 4), from the training spans' TextGrids.
    vocab: Vec<String>,
}

pub(crate) fn list_ids(ds: &Beat2) -> Result<Vec<String>> {
    let dir = ds.root().join("smplxflame_30");
    let mut ids: Vec<String> = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            e.path()
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(".npz"))
                .map(str::to_owned)
        })
        .filter(|id| ds.wav_path(id).exists())
        .collect();
    ids.sort();
    Ok(ids)
}

fn load_data(
    args: &Args,
    front_end: &FrontEnd,
    window: usize,
    stride: usize,
    known_words: &[String],
    log: &dyn Fn(String),
) -> Result<Data> {
    let ds = Beat2::new(&args.data);
    let split = ds.split_path().exists().then(|| ds.split()).transpose()?;
    let exists = |id: &String| ds.npz_path(id).exists() && ds.wav_path(id).exists();
    let train_ids: Vec<String> = if !args.ids.is_empty() {
        args.ids.clone()
    } else if let Some(split) = &split {
        split
            .iter()
            .filter(|e| e.split == Split::Train)
            .map(|e| e.id.clone())
            .filter(exists)
            .collect()
    } else {
        list_ids(&ds)?
    };
    let mut val_ids: Vec<String> = if !args.val_ids.is_empty() {
        args.val_ids.clone()
    } else if let Some(split) = &split {
        split
            .iter()
            .filter(|e| e.split == Split::Val)
            .map(|e| e.id.clone())
            .filter(exists)
            .collect()
    } else {
        Vec::new()
    };
    val_ids.retain(|id| !train_ids.contains(id));
    if train_ids.is_empty() {
        bail!("no training takes in {}", args.data.display());
    }
    let opts = LoadOptions {
        skip_bad: true,
        ..Default::default()
    };
    let max_frames = args.max_seconds.map(|s| (s * 30.0).round() as usize);
    let mut clips = Vec::new();
    let mut train_ranges = Vec::new();
    let mut val_ranges = Vec::new();
    let loaded = ds.load(&train_ids, &opts)?;
    for s in &loaded.skipped {
        log(format!("skipped {}: {}", s.id, s.error));
    }
    let hold_out = val_ids.is_empty();
    let val_frames = (args.val_seconds.max(0.0) * 30.0).round() as usize;
    let test_frames = (args.test_seconds.max(0.0) * 30.0).round() as usize;
    for seq in loaded.sequences {
        let clip = Clip::new(seq, front_end, max_frames);
        let n = clip.frames.saturating_sub(test_frames);
        let idx = clips.len();
        if hold_out && val_frames > 0 && n >= val_frames + window {
            train_ranges.push((idx, 0..n - val_frames));
            val_ranges.push((idx, n - val_frames..n));
        } else {
            train_ranges.push((idx, 0..n));
        }
        clips.push(clip);
    }
    if !hold_out {
        let loaded = ds.load(&val_ids, &opts)?;
        for s in &loaded.skipped {
            log(format!("skipped validation take {}: {}", s.id, s.error));
        }
        for seq in loaded.sequences {
            let clip = Clip::new(seq, front_end, max_frames);
            val_ranges.push((clips.len(), 0..clip.frames));
            clips.push(clip);
        }
    }
    let vocab = if args.words {
        word_ids(&ds, &mut clips, &train_ranges, known_words)?
    } else {
        Vec::new()
    };
    let train: Vec<WindowRef> = train_ranges
        .iter()
        .flat_map(|(c, r)| {
            window_starts(r.clone(), window, stride)
                .into_iter()
                .map(|start| WindowRef { clip: *c, start })
        })
        .collect();
    if train.is_empty() {
        bail!("no training window of {window} frames fits the training takes");
    }
    let val_len = val_ranges
        .iter()
        .map(|(_, r)| r.len())
        .filter(|&l| l >= 8)
        .min()
        .unwrap_or(0)
        .min(window);
    let val: Vec<WindowRef> = if val_len == 0 {
        vec![]
    } else {
        val_ranges
            .iter()
            .flat_map(|(c, r)| {
                window_starts(r.clone(), val_len, val_len)
                    .into_iter()
                    .map(|start| WindowRef { clip: *c, start })
            })
            .collect()
    };
    Ok(Data {
        clips,
        train,
        val,
        val_len,
        train_ranges,
        vocab,
    })
}

/// `--words`: builds the vocabulary from the words of the training spans (in order of first
/// appearance; `known` instead when resuming a word model) and sets every clip's per-frame
/// ids: the first interval holding the frame's instant gives its word, silence and frames
/// outside every interval are PAD, words outside the vocabulary UNK.
fn word_ids(
    ds: &Beat2,
    clips: &mut [Clip],
    train_ranges: &[(usize, Range<usize>)],
    known: &[String],
) -> Result<Vec<String>> {
    use mambatalk_model::data::textgrid::TextGrid;
    use mambatalk_model::data::vocab::{PAD, UNK};
    let fps = 30.0;
    let mut grids = Vec::with_capacity(clips.len());
    for clip in clips.iter() {
        let path = ds.textgrid_path(&clip.seq.id);
        grids.push(if path.exists() {
            Some(TextGrid::read(&path)?)
        } else {
            None
        });
    }
    let mut vocab: Vec<String> = known.to_vec();
    if vocab.is_empty() {
        for (c, r) in train_ranges {
            let Some(tier) = grids[*c].as_ref().and_then(|g| g.tiers.first()) else {
                continue;
            };
            for iv in &tier.intervals {
                let w = iv.text.trim().to_lowercase();
                if !w.is_empty()
                    && iv.xmax > r.start as f64 / fps
                    && iv.xmin < r.end as f64 / fps
                    && !vocab.contains(&w)
                {
                    vocab.push(w);
                }
            }
        }
    }
    if vocab.is_empty() {
        bail!("--words: no words in the training spans (no textgrid/<id>.TextGrid?)");
    }
    let index: std::collections::HashMap<&str, u32> = vocab
        .iter()
        .enumerate()
        .map(|(i, w)| (w.as_str(), i as u32 + 4))
        .collect();
    for (clip, grid) in clips.iter_mut().zip(&grids) {
        let tier = grid.as_ref().and_then(|g| g.tiers.first());
        clip.seq.words = (0..clip.seq.words.len())
            .map(|i| {
                let t = i as f64 / fps;
                match tier.and_then(|tier| {
                    tier.intervals
                        .iter()
                        .find(|iv| iv.xmin <= t && t <= iv.xmax)
                }) {
                    Some(iv) if iv.text.trim().is_empty() => PAD,
                    Some(iv) => index
                        .get(iv.text.trim().to_lowercase().as_str())
                        .copied()
                        .unwrap_or(UNK),
                    None => PAD,
                }
            })
            .collect();
    }
    Ok(vocab)
}

/// Stage-2 word dropout on `words [b, t]` (u32): with probability `none` a window loses
/// every word (PAD), otherwise each word (a run of equal non-PAD ids) becomes UNK with
/// probability `unk`.
fn drop_words(words: &Tensor, unk: f64, none: f64, rng: &mut Rng) -> Result<Tensor> {
    use mambatalk_model::data::vocab::{PAD, UNK};
    let (b, t) = words.dims2()?;
    let mut w = words.flatten_all()?.to_vec1::<u32>()?;
    for row in w.chunks_exact_mut(t) {
        if rng.uniform_f64() < none {
            row.fill(PAD);
            continue;
        }
        let mut i = 0;
        while i < t {
            let id = row[i];
            let mut j = i + 1;
            while j < t && row[j] == id {
                j += 1;
            }
            if id != PAD && rng.uniform_f64() < unk {
                row[i..j].fill(UNK);
            }
            i = j;
        }
    }
    Ok(Tensor::from_vec(w, (b, t), words.device())?)
}

/// Stage-2 feature augmentation (`--augment`) of `audio [b, t, dims]`, one seeded stream per
/// window of the step.
fn augment_audio(audio: &Tensor, args: &Args, cfg: &ModelConfig, step: usize) -> Result<Tensor> {
    let front = cfg
        .generator
        .stream
        .as_ref()
        .map(|s| s.front_end.clone())
        .unwrap_or_default();
    let (b, t, d) = audio.dims3()?;
    let mut v = audio.flatten_all()?.to_vec1::<f32>()?;
    mambatalk_model::train::augment::Augment::with_prob(args.augment).batch(
        &mut v,
        b,
        &front,
        args.seed,
        &[2, RNG_AUGMENT, step as u64],
    );
    Ok(Tensor::from_vec(v, (b, t, d), audio.device())?)
}

fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = path.with_extension("tmp");
    write(&tmp)?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn save_checkpoint(
    out: &Path,
    varmap: &VarMap,
    cfg: &ModelConfig,
    adam: &Adam,
    state: &State,
) -> Result<()> {
    write_atomic(&out.join(MODEL_FILE), |p| Ok(varmap.save(p)?))?;
    write_atomic(&ModelConfig::sidecar_path(&out.join(MODEL_FILE)), |p| {
        Ok(std::fs::write(p, serde_json::to_string_pretty(cfg)?)?)
    })?;
    write_atomic(&out.join(OPTIMIZER_FILE), |p| Ok(adam.save(p)?))?;
    write_atomic(&out.join(STATE_FILE), |p| {
        Ok(std::fs::write(p, serde_json::to_string_pretty(state)?)?)
    })?;
    Ok(())
}

/// Keeps the history lines of other stages and of this stage's steps before `step`.
fn truncate_history(path: &Path, stage: u8, step: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l).is_ok_and(|v| {
                v["stage"].as_u64() != Some(stage as u64)
                    || v["step"].as_u64().is_some_and(|s| (s as usize) < step)
            })
        })
        .collect();
    std::fs::write(
        path,
        kept.iter().map(|l| format!("{l}\n")).collect::<String>(),
    )?;
    Ok(())
}

/// Sets the audio encoders' `norm.{mean,std}` from the training features.
fn set_feature_stats(varmap: &mut VarMap, data: &Data, dev: &Device) -> Result<()> {
    let (mean, std) = feature_stats(&data.clips, &data.train_ranges);
    let n = mean.len();
    for enc in ["audio_pre_encoder_face", "audio_pre_encoder_body"] {
        varmap.set_one(
            format!("generator.{enc}.norm.mean"),
            Tensor::from_vec(mean.clone(), n, dev)?,
        )?;
        varmap.set_one(
            format!("generator.{enc}.norm.std"),
            Tensor::from_vec(std.clone(), n, dev)?,
        )?;
    }
    Ok(())
}

/// Data-dependent start for stage 1 (the reference zeroes these biases): the last conv bias
/// of each part decoder is the mean of the part's training vectors, so reconstructions
/// start at the mean pose instead of random rotations; the global-motion decoder's starts at
/// the mean height and contact rate (velocities 0).
fn set_decoder_biases(
    varmap: &mut VarMap,
    cfg: &ModelConfig,
    data: &Data,
    dev: &Device,
) -> Result<()> {
    for part in Part::ALL {
        let dims = part.vq_dims();
        let mut sum = vec![0f64; dims + 1];
        let mut n = 0usize;
        for (c, r) in &data.train_ranges {
            let v = data.clips[*c].seq.part(part, r.clone());
            for row in v.chunks_exact(dims) {
                for (s, x) in sum.iter_mut().zip(row) {
                    *s += *x as f64;
                }
                n += 1;
            }
            if part == Part::Lower {
                sum[dims] += data.clips[*c]
                    .seq
                    .trans
                    .chunks_exact(3)
                    .skip(r.start)
                    .take(r.len())
                    .map(|t| t[1] as f64)
                    .sum::<f64>();
            }
        }
        let mean: Vec<f32> = sum[..dims]
            .iter()
            .map(|s| (s / n.max(1) as f64) as f32)
            .collect();
        let vq = match part {
            Part::Face => &cfg.face,
            Part::Upper => &cfg.upper,
            Part::Hands => &cfg.hands,
            Part::Lower => &cfg.lower,
        };
        varmap.set_one(
            format!("{}.decoder.main.{}.bias", part.name(), 2 + 2 * vq.layers),
            Tensor::from_vec(mean.clone(), dims, dev)?,
        )?;
        if part == Part::Lower {
            let mut g = vec![0f32; 61];
            g[55] = (sum[dims] / n.max(1) as f64) as f32;
            g[57..61].copy_from_slice(&mean[57..61]);
            varmap.set_one(
                format!("global.decoder.main.{}.bias", 2 + 2 * cfg.global.layers),
                Tensor::from_vec(g, 61, dev)?,
            )?;
        }
    }
    Ok(())
}

/// Everything one stage needs.
struct Ctx<'a> {
    args: &'a Args,
    cfg: &'a ModelConfig,
    dev: &'a Device,
    data: &'a Data,
    window: usize,
    stride: usize,
    pad: Vec<f32>,
    lookahead: usize,
    log: &'a dyn Fn(String),
}

impl Ctx<'_> {
    fn batch(&self, windows: &[WindowRef], length: usize) -> Result<Batch> {
        Ok(Batch::new(
            &self.data.clips,
            windows,
            length,
            self.lookahead,
            &self.pad,
            self.dev,
        )?)
    }

    fn steps_per_epoch(&self) -> usize {
        (self.data.train.len() / self.args.batch.max(1)).max(1)
    }

    fn batch_size(&self) -> usize {
        self.args.batch.clamp(1, self.data.train.len())
    }

    fn total_steps(&self) -> usize {
        let by_epochs = self.args.epochs * self.steps_per_epoch();
        self.args.max_steps.map_or(by_epochs, |m| m.min(by_epochs))
    }

    /// The windows of `step`: epoch `step / spe`'s seeded permutation, chunk `step % spe`.
    fn step_windows(
        &self,
        stage: u8,
        step: usize,
        perm: &mut Option<(usize, Vec<usize>)>,
    ) -> Vec<WindowRef> {
        let spe = self.steps_per_epoch();
        let (epoch, k) = (step / spe, step % spe);
        if perm.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut p: Vec<usize> = (0..self.data.train.len()).collect();
            Rng::derive(self.args.seed, &[stage as u64, RNG_ORDER, epoch as u64]).shuffle(&mut p);
            *perm = Some((epoch, p));
        }
        let b = self.batch_size();
        let p = perm.as_ref().map(|(_, p)| p.as_slice()).unwrap_or_default();
        p[k * b..(k + 1) * b]
            .iter()
            .map(|&i| self.data.train[i])
            .collect()
    }
}

fn stage2_options(ctx: &Ctx, epoch: usize) -> Stage2Options {
    Stage2Options {
        mask_ratio: mask_ratio(epoch, ctx.args.mask_epochs),
        masked_passes: ctx.args.masked_weight,
        ..Default::default()
    }
}

/// One step's loss terms.
fn step_loss(
    ctx: &Ctx,
    nets: &Nets,
    stage: u8,
    batch: &Batch,
    epoch: usize,
    mask_rng: &mut Rng,
    usage: Option<&mut [CodebookUsage; 4]>,
) -> Result<LossTerms> {
    if stage == 1 {
        let out = stage1_loss(&nets.vq, batch, &Stage1Options::default())?;
        if let Some(usage) = usage {
            for (u, c) in usage.iter_mut().zip(&out.codes) {
                u.add(c)?;
            }
        }
        Ok(out.terms)
    } else {
        let targets = part_targets(&nets.vq, batch)?;
        Ok(stage2_loss(
            nets.model.generator(),
            &targets,
            batch,
            &stage2_options(ctx, epoch),
            mask_rng,
        )?)
    }
}

/// Stage 1, epoch end: codes no frame of a seeded sample of training windows chose are reset
/// to encoder outputs of that sample ([`revive_codes`]). Depends only on the weights, the
/// seed and the epoch, so resumed runs revive identically. Returns the codes reset per part.
fn revive(ctx: &Ctx, nets: &Nets, varmap: &VarMap, epoch: usize) -> Result<[usize; 4]> {
    let mut rng = Rng::derive(ctx.args.seed, &[1, RNG_REVIVE, epoch as u64]);
    let mut order: Vec<usize> = (0..ctx.data.train.len()).collect();
    rng.shuffle(&mut order);
    let windows: Vec<WindowRef> = order
        .iter()
        .take(2 * ctx.batch_size())
        .map(|&i| ctx.data.train[i])
        .collect();
    let batch = ctx.batch(&windows, ctx.window)?;
    let mut counts = [0usize; 4];
    for (k, part) in Part::ALL.iter().enumerate() {
        let vq = nets.vq.part(*part);
        let z = vq.encode(batch.part(*part))?.detach();
        let (b, t, w) = z.dims3()?;
        let mut usage = CodebookUsage::new(vq.quantizer().codebook().dim(0)?);
        usage.add(&vq.quantizer().map2index(&z)?)?;
        let (codebook, n) = revive_codes(
            vq.quantizer().codebook(),
            &usage,
            &z.reshape((b * t, w))?,
            &mut rng,
        )?;
        if n > 0 {
            let name = format!("{}.quantizer.embedding.weight", part.name());
            let data = varmap
                .data()
                .lock()
                .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
            data.get(&name)
                .with_context(|| format!("no variable {name}"))?
                .set(&codebook)?;
        }
        counts[k] = n;
    }
    Ok(counts)
}

/// Mean loss over the validation windows (and stage-1 code usage).
fn validate(ctx: &Ctx, nets: &Nets, stage: u8, epoch: usize) -> Result<Option<(f64, Vec<Usage>)>> {
    if ctx.data.val.is_empty() {
        return Ok(None);
    }
    let mut usage: [CodebookUsage; 4] =
        std::array::from_fn(|_| CodebookUsage::new(ctx.cfg.generator.vae_codebook_size));
    let (mut sum, mut n) = (0f64, 0usize);
    for (i, chunk) in ctx.data.val.chunks(ctx.args.batch.max(1)).enumerate() {
        let batch = ctx.batch(chunk, ctx.data.val_len)?;
        let mut rng = Rng::derive(ctx.args.seed, &[stage as u64, RNG_VAL_MASK, i as u64]);
        let terms = step_loss(ctx, nets, stage, &batch, epoch, &mut rng, Some(&mut usage))?;
        sum += terms.total()?.to_scalar::<f32>()? as f64 * chunk.len() as f64;
        n += chunk.len();
    }
    let usage = if stage == 1 {
        Part::ALL
            .iter()
            .zip(&usage)
            .map(|(p, u)| Usage {
                part: p.name(),
                used: u.used(),
                dead: u.dead(),
                perplexity: u.perplexity(),
            })
            .collect()
    } else {
        vec![]
    };
    Ok(Some((sum / n.max(1) as f64, usage)))
}

fn read_state(out: &Path) -> Result<Option<State>> {
    let path = out.join(STATE_FILE);
    if !path.exists() {
        return Ok(None);
    }
    Ok(Some(
        serde_json::from_str(&std::fs::read_to_string(&path)?)
            .with_context(|| format!("reading {}", path.display()))?,
    ))
}

/// Runs one stage from `start` (a resumed state of this stage, or a fresh start).
fn run_stage(
    ctx: &Ctx,
    stage: u8,
    varmap: &VarMap,
    nets: &Nets,
    resume: Option<&State>,
) -> Result<StageSummary> {
    let args = ctx.args;
    let lr = args.lr.unwrap_or(if stage == 1 { 1.5e-4 } else { 2.5e-4 });
    let mut adam = Adam::from_var_map(
        varmap,
        |n| stage_vars(stage, n),
        AdamConfig {
            lr,
            ..Default::default()
        },
    )?;
    let start = resume.map_or(0, |s| s.step);
    if resume.is_some() {
        adam.load(args.out.join(OPTIMIZER_FILE))
            .context("restoring the optimiser")?;
        if adam.steps() as usize != start {
            bail!(
                "the optimiser has {} steps, the state {start}",
                adam.steps()
            );
        }
    }
    let history = args.out.join(HISTORY_FILE);
    truncate_history(&history, stage, start)?;
    let mut hist = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&history)?;
    let spe = ctx.steps_per_epoch();
    let total = ctx.total_steps();
    let vars: Vec<candle_core::Var> = adam.vars().map(|(_, v)| v.clone()).collect();
    let pb = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::with_draw_target(
            Some((total - start.min(total)) as u64),
            ProgressDrawTarget::stderr(),
        )
    };
    pb.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} (ETA {eta})")
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .progress_chars("=> "),
    );
    pb.set_prefix(format!("stage {stage}"));
    let say = |s: String| pb.suspend(|| (ctx.log)(s));
    say(format!(
        "stage {stage}: {} windows, {spe} steps per epoch, steps {start}..{total}, lr {lr:e}",
        ctx.data.train.len()
    ));
    let t0 = Instant::now();
    let mut losses = Vec::new();
    let mut val_losses = Vec::new();
    let mut usage = Vec::new();
    let mut perm = None;
    let mut last_val_step = None;
    let mut state = State {
        stage,
        step: start,
        epoch: start / spe,
        seed: args.seed,
        batch: args.batch,
        window: ctx.window,
        stride: ctx.stride,
        val_loss: resume.and_then(|s| s.val_loss),
    };
    let mut epoch_loss = (0f64, 0usize);
    if stage == 1 && !args.no_revive_codes && start == 0 && total > 0 {
        // Codebooks start on encoder outputs: random codes far from the data never win.
        let n = revive(ctx, nets, varmap, usize::MAX)?;
        say(format!(
            "stage 1: codebooks started on encoder outputs ({n:?} codes replaced)"
        ));
    }
    for step in start..total {
        let epoch = step / spe;
        adam.set_lr(if args.lr_decay_epoch.is_some_and(|d| epoch >= d) {
            lr * 0.1
        } else {
            lr
        });
        let windows = ctx.step_windows(stage, step, &mut perm);
        let mut batch = ctx.batch(&windows, ctx.window)?;
        if stage == 2 && args.words {
            let mut wr = Rng::derive(args.seed, &[stage as u64, RNG_WORDS, step as u64]);
            batch.words = drop_words(&batch.words, args.word_unk, args.word_none, &mut wr)?;
        }
        if stage == 2 && args.augment > 0.0 {
            batch.audio = augment_audio(&batch.audio, args, ctx.cfg, step)?;
        }
        let mut rng = Rng::derive(args.seed, &[stage as u64, RNG_MASK, step as u64]);
        let terms = step_loss(ctx, nets, stage, &batch, epoch, &mut rng, None)?;
        let loss = terms.total()?;
        let loss_value = loss.to_scalar::<f32>()?;
        if !loss_value.is_finite() {
            bail!("stage {stage} step {step}: the loss is {loss_value}");
        }
        let mut grads = loss.backward()?;
        let clip = if stage == 2 { args.clip } else { 0.0 };
        let grad_norm = clip_grad_norm(
            &mut grads,
            vars.iter(),
            if clip > 0.0 { clip } else { f64::INFINITY },
        )?;
        adam.step(&grads)?;
        losses.push(loss_value);
        epoch_loss = (epoch_loss.0 + loss_value as f64, epoch_loss.1 + 1);
        let terms_json: serde_json::Map<String, serde_json::Value> = terms
            .values()?
            .into_iter()
            .map(|(k, v)| (k, serde_json::json!(v)))
            .collect();
        writeln!(
            hist,
            "{}",
            serde_json::json!({ "stage": stage, "step": step, "epoch": epoch, "loss": loss_value, "grad_norm": grad_norm, "terms": terms_json })
        )?;
        pb.inc(1);
        pb.set_message(format!("epoch {} loss {loss_value:.4}", epoch + 1));
        state.step = step + 1;
        state.epoch = (step + 1) / spe;
        if args
            .save_every
            .is_some_and(|k| k > 0 && (step + 1) % k == 0)
        {
            let dir = args.out.join("steps");
            std::fs::create_dir_all(&dir)?;
            let path = dir.join(format!("step_{}.safetensors", step + 1));
            varmap.save(&path)?;
            std::fs::write(
                ModelConfig::sidecar_path(&path),
                serde_json::to_string_pretty(ctx.cfg)?,
            )?;
        }
        let epoch_end = (step + 1) % spe == 0;
        if epoch_end || step + 1 == total {
            let mut line = format!(
                "stage {stage} epoch {} step {}: train {:.4}",
                epoch + 1,
                step + 1,
                epoch_loss.0 / epoch_loss.1.max(1) as f64
            );
            if stage == 1 && epoch_end && !args.no_revive_codes {
                let n = revive(ctx, nets, varmap, epoch)?;
                line.push_str(&format!(", revived codes {n:?}"));
            }
            let v = validate(ctx, nets, stage, epoch)?;
            if let Some((val, u)) = v {
                line.push_str(&format!(", validation {val:.4}"));
                for x in &u {
                    line.push_str(&format!(
                        ", {} {}/{} codes (ppl {:.1})",
                        x.part,
                        x.used,
                        x.used + x.dead,
                        x.perplexity
                    ));
                }
                val_losses.push((step + 1, val));
                writeln!(
                    hist,
                    "{}",
                    serde_json::json!({ "stage": stage, "step": step, "epoch": epoch, "val_loss": val })
                )?;
                state.val_loss = Some(val);
                usage = u;
            }
            say(line);
            epoch_loss = (0.0, 0);
            save_checkpoint(&args.out, varmap, ctx.cfg, &adam, &state)?;
            last_val_step = Some(step + 1);
        }
    }
    hist.flush()?;
    pb.finish_and_clear();
    if last_val_step.is_none() && start >= total {
        say(format!("stage {stage}: already at step {start} of {total}"));
    }
    Ok(StageSummary {
        stage,
        start_step: start,
        end_step: total.max(start),
        steps_per_epoch: spe,
        losses,
        val_losses,
        usage,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Runs the stages `args` asks for. Logs go to stderr; the summary is returned.
pub fn run(args: &Args) -> Result<Summary> {
    if let Some(n) = args.threads {
        // Fails when a pool exists already (several runs in one process): keep that one.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(n.max(1))
            .build_global();
    }
    let log = |s: String| eprintln!("{s}");
    let dev = Device::Cpu;
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let state = if args.resume {
        read_state(&args.out)?
    } else {
        None
    };
    if args.resume && state.is_none() {
        bail!("--resume: no {STATE_FILE} in {}", args.out.display());
    }
    let ckpt = args.out.join(MODEL_FILE);
    let ckpt_cfg = ModelConfig::sidecar_path(&ckpt);
    let stage2_only = args.stage == StageArg::Stage2;
    let from_ckpt = args.resume || (stage2_only && args.init_from.is_none());
    let mut cfg: ModelConfig = if from_ckpt && ckpt_cfg.exists() {
        let c = ModelConfig::read_sidecar(&ckpt)?;
        if let Some(path) = &args.config {
            let given: ModelConfig = serde_json::from_str(&std::fs::read_to_string(path)?)?;
            if given != c {
                bail!(
                    "--config differs from the checkpoint's {}",
                    ckpt_cfg.display()
                );
            }
        }
        c
    } else if let Some(path) = &args.config {
        serde_json::from_str(
            &std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?,
        )
        .with_context(|| format!("parsing {}", path.display()))?
    } else {
        ModelConfig::default_stream()
    };
    let window = args.window;
    let stride = args.stride.unwrap_or(window.div_ceil(4)).max(1);
    if let Some(s) = &state
        && (s.batch != args.batch
            || s.window != window
            || s.stride != stride
            || s.seed != args.seed)
    {
        bail!(
            "--resume with batch {} window {window} stride {stride} seed {}, the checkpoint has {} {} {} {}",
            args.batch,
            args.seed,
            s.batch,
            s.window,
            s.stride,
            s.seed
        );
    }
    let front = FrontEnd::new(
        cfg.generator
            .stream
            .as_ref()
            .map(|s| s.front_end.clone())
            .unwrap_or_default(),
    )?;
    let known = if state.is_some() {
        cfg.words.clone()
    } else {
        Vec::new()
    };
    let data = load_data(args, &front, window, stride, &known, &log)?;
    if args.words {
        cfg.words = data.vocab.clone();
        cfg.generator.word_index_num = 4 + cfg.words.len();
        log(format!(
            "words: a vocabulary of {} words from the training spans",
            cfg.words.len()
        ));
    }
    log(format!(
        "data: {} takes, {} training windows of {window} frames, {} validation windows of {}",
        data.clips.len(),
        data.train.len(),
        data.val.len(),
        data.val_len
    ));

    let mut varmap = VarMap::new();
    build(&cfg, &varmap, &dev)?;
    let model_path = args.out.join(MODEL_FILE);
    let stages: Vec<u8> = match args.stage {
        StageArg::Stage1 => vec![1],
        StageArg::Stage2 => vec![2],
        StageArg::All => vec![1, 2],
    };
    if state.is_some() || (stage2_only && args.init_from.is_none()) {
        if !model_path.exists() {
            bail!(
                "{} is missing (stage 2 needs the stage-1 networks: run stage1 first)",
                model_path.display()
            );
        }
        varmap
            .load(&model_path)
            .with_context(|| format!("loading {}", model_path.display()))?;
    } else {
        init::init_var_map(&varmap, args.seed, |_| true)?;
        set_feature_stats(&mut varmap, &data, &dev)?;
        if !args.no_data_init {
            set_decoder_biases(&mut varmap, &cfg, &data, &dev)?;
        }
    }
    if let Some(src) = args.init_from.as_ref().filter(|_| state.is_none()) {
        copy_stage1(&varmap, src)?;
        log(format!("stage-1 networks from {}", src.display()));
    }
    let mut nets = build(&cfg, &varmap, &dev)?;
    // Feature rows past a take's end: the model's feature mean (zeros once normalised).
    let pad = {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
        let mean = data
            .get("generator.audio_pre_encoder_face.norm.mean")
            .context("the model has no audio feature statistics")?;
        mean.as_tensor().to_vec1::<f32>()?
    };
    let lookahead = cfg
        .generator
        .stream
        .as_ref()
        .map_or(0, |s| s.audio_lookahead);
    let ctx = Ctx {
        args,
        cfg: &cfg,
        dev: &dev,
        data: &data,
        window,
        stride,
        pad,
        lookahead,
        log: &log,
    };
    let mut summaries = Vec::new();
    for &stage in &stages {
        let resume = state.as_ref().filter(|s| s.stage == stage);
        if state.as_ref().is_some_and(|s| s.stage > stage) {
            log(format!(
                "stage {stage}: done (the checkpoint is in stage {})",
                state.as_ref().map_or(0, |s| s.stage)
            ));
            continue;
        }
        if stage == 2 && resume.is_none() {
            // A fresh generator (the same values an `all` run started with) on the data's statistics.
            init::init_var_map(&varmap, args.seed, |n| n.starts_with("generator."))?;
            set_feature_stats(&mut varmap, &data, &dev)?;
            nets = build(&cfg, &varmap, &dev)?;
        }
        summaries.push(run_stage(&ctx, stage, &varmap, &nets, resume)?);
    }
    Ok(Summary {
        stages: summaries,
        train_windows: data.train.len(),
        val_windows: data.val.len(),
        out: args.out.clone(),
    })
}
