//! The command line: one subcommand per task (`stage1`, `stage2`, `all`, `eval`, `export`,
//! `figures`), each with its own options.

use std::path::PathBuf;

use clap::{Parser, Subcommand, ValueEnum};

use crate::eval::EvalArgs;
use crate::figures::FiguresArgs;

/// `mambatalk-train`.
#[derive(Clone, Debug, Parser)]
#[command(
    name = "mambatalk-train",
    version,
    about = "Trains the mambatalk stream model (stage 1: VQ-VAEs, stage 2: generator), evaluates \
             and exports it"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

/// What to do.
#[derive(Clone, Debug, Subcommand)]
pub enum Command {
    /// Train stage 1: the part VQ-VAEs and the global-motion autoencoder.
    Stage1(Args),
    /// Train stage 2: the generator (needs stage-1 weights in `--out` or `--init-from`).
    Stage2(Args),
    /// Train stage 1, then stage 2.
    All(Args),
    /// Held-out figures of a checkpoint (reconstruction, generation, silence, motion quality).
    Eval(EvalArgs),
    /// A checkpoint as the server's model file (f16 by default).
    Export(ExportArgs),
    /// Motion-quality figures of a model file on WAV clips, one JSON line per clip.
    Figures(FiguresArgs),
}

impl Command {
    /// The training arguments of `stage1`/`stage2`/`all`, with [`Args::stage`] set from the
    /// subcommand; `None` for the other subcommands.
    pub fn training(&self) -> Option<Args> {
        let (stage, args) = match self {
            Command::Stage1(a) => (StageArg::Stage1, a),
            Command::Stage2(a) => (StageArg::Stage2, a),
            Command::All(a) => (StageArg::All, a),
            _ => return None,
        };
        Some(Args {
            stage,
            ..args.clone()
        })
    }
}

impl Args {
    /// The data-parallel shards per step: `--workers`, else the cores available; at least
    /// one, at most the batch size.
    pub fn workers(&self) -> usize {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        self.workers.unwrap_or(cores).clamp(1, self.batch.max(1))
    }
}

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

/// Options of the training subcommands.
#[derive(Clone, Debug, clap::Args)]
pub struct Args {
    /// stage1, stage2 or all (set by the subcommand).
    #[arg(skip = StageArg::All)]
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
    /// With `--augment`: the probability that an augmented window is also band-limited (a
    /// telephone or laptop channel), and the probability that it is also reverberant (a room).
    #[arg(long, default_value_t = 0.0)]
    pub augment_rooms: f64,
    /// Weight of the stage-2 jaw head's term (0 = off; the reference has no jaw head): its 6D
    /// jaw against the ground truth's (`mambatalk_model::train::losses::jaw_loss`, about
    /// 1 - R²). Needs a config with `jaw_head: true`.
    #[arg(long, default_value_t = 0.0)]
    pub jaw_weight: f64,
    /// Speed perturbation (both stages): for each factor (e.g. `0.9,1.1`), every training span is
    /// added again played that many times faster, audio and motion together
    /// (`mambatalk_model::train::speed`): other pitches and rates of the same speech. The
    /// validation and test spans are never sped.
    #[arg(long, value_delimiter = ',')]
    pub speeds: Vec<f64>,
    /// Seconds held out at the very end of each take from training and validation alike
    /// (a test span for figures nothing was selected on); the validation span precedes it.
    #[arg(long, default_value_t = 0.0)]
    pub test_seconds: f64,
    /// Weight of the stage-2 masked pass (the reference's two passes: 2; 0 = only the seeded
    /// pass, which is what streaming inference runs).
    #[arg(long, default_value_t = 2.0)]
    pub masked_weight: f64,
    /// Weight of the face code NLL in the stage-2 seeded pass (the reference's: 0, since its
    /// inference takes the face from the regressed latent). A model decoded with
    /// `face_codes: soft` needs a trained face classifier: with `--masked-weight 0` this is
    /// the only term that trains it.
    #[arg(long, default_value_t = 0.0)]
    pub face_nll: f64,
    /// Stage 2 from a fresh generator on the stage-1 networks of this model file (e.g. an
    /// exported model) instead of the checkpoint in --out.
    #[arg(long)]
    pub init_from: Option<PathBuf>,
    /// Also keep the weights of every N-th step as OUT/steps/step_<N>.safetensors (+ config),
    /// for choosing a checkpoint on the validation span.
    #[arg(long)]
    pub save_every: Option<usize>,
    /// Threads of rayon's pool (default: --workers when more than one).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Data-parallel training: each step's batch is split into this many shards of windows,
    /// each computed on its own thread, and their gradients summed (the full batch's
    /// gradient up to float summation order). Default: the cores available, at most the
    /// batch size. With more than one worker the binary runs candle single-threaded in each
    /// (`CANDLE_NUM_THREADS=1`, `RAYON_NUM_THREADS=1`, unless set).
    #[arg(long)]
    pub workers: Option<usize>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// `mambatalk-train export`: a checkpoint as the server's model file.
#[derive(Clone, Debug, clap::Args)]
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
