//! Held-out evaluation of a trained checkpoint (`mambatalk-train eval`): VQ-VAE
//! reconstruction per part and the generator's motion from held-out audio, the figures
//! docs/TRAINING.md reports.
//!
//! The held-out span is the last `--val-seconds` of every take (the span `run` never trains
//! on when the dataset has no validation ids). Measures:
//!
//! * reconstruction: mean geodesic angle per joint (degrees) between the ground-truth
//!   rotations and the part VQ-VAE's output (encode, quantise, decode), per part; the face
//!   expression MSE;
//! * generation (a fresh streaming session on the held-out audio, nothing else): Pearson r of
//!   the jaw opening (jaw rotation angle) with the audio amplitude envelope (RMS over each
//!   frame's 1/30 s); mean joint speed (forward kinematics on the default skeleton, root
//!   fixed) against the ground truth's; upper-body speed in speech and in silence frames;
//!   the longest stretch of speech frames whose speed stays under 1 % of the ground-truth mean;
//!   and, from 10 s of digital silence, the mean speed against twice the ground truth's
//!   silent-frame mean, with every value finite.
//!
//! Silence frames are runs of at least 0.5 s whose envelope stays at or below 10 % of the
//! take's 95th-percentile envelope (about -20 dB); everything else (pauses between words
//! included) is speech.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use candle_nn::VarMap;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::data::beat2::{Beat2, LoadOptions};
use mambatalk_model::kinematics::Skeleton;
use serde::Serialize;

use crate::checkpoint::{MODEL_FILE, build, load_into};
use crate::data::list_ids;
use figures::figure_rows;
use stats::mean;

mod figures;
mod measure;
mod report;
mod stats;

/// `mambatalk-train eval`: held-out figures of a checkpoint.
#[derive(Clone, Debug, clap::Args)]
pub struct EvalArgs {
    /// BEAT2-layout dataset root.
    #[arg(long)]
    pub data: PathBuf,
    /// Checkpoint directory (model.safetensors + model.safetensors.json); the report goes
    /// here too.
    #[arg(long)]
    pub out: PathBuf,
    /// Evaluate this weights file instead (e.g. the exported f16 default model; its config
    /// is FILE.json).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// Takes to evaluate (default: every take in smplxflame_30/ with a WAV).
    #[arg(long, value_delimiter = ',')]
    pub ids: Vec<String>,
    /// Held-out seconds at the end of each take.
    #[arg(long, default_value_t = 10.0)]
    pub val_seconds: f64,
    /// Seconds of digital silence for the idle test.
    #[arg(long, default_value_t = 10.0)]
    pub silence_seconds: f64,
    /// Write the report as JSON here (default: OUT/eval.json).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Seconds at the end of each take for the motion-quality figures (the test span of
    /// `--test-seconds` in training), with and without the take's words where it has a
    /// TextGrid.
    #[arg(long, default_value_t = 10.0)]
    pub test_seconds: f64,
    /// Also report the figures of every 16 kHz WAV in this folder (other voices, no ground
    /// truth).
    #[arg(long)]
    pub voices: Option<PathBuf>,
}

/// The motion-quality figures of one clip ([`mambatalk_model::quality`]).
#[derive(Clone, Debug, Serialize)]
pub struct FigureRow {
    pub clip: String,
    /// Generated with the clip's words.
    pub words: bool,
    pub figures: mambatalk_model::quality::Figures,
    /// The ground truth's figures on the same span (takes only).
    pub ground_truth: Option<mambatalk_model::quality::Figures>,
}

/// Reconstruction figures of one part.
#[derive(Clone, Debug, Serialize)]
pub struct Reconstruction {
    pub part: &'static str,
    /// Mean geodesic angle per joint and frame (degrees).
    pub rotation_error_deg: f64,
    /// Face only: expression MSE.
    pub expression_mse: Option<f64>,
    /// Distinct codes the held-out frames use.
    pub codes_used: usize,
}

/// Generation figures of one take.
#[derive(Clone, Debug, Serialize)]
pub struct Generation {
    pub id: String,
    pub frames: usize,
    pub speech_frames: usize,
    /// Pearson r of the generated jaw opening with the audio envelope.
    pub jaw_envelope_r: f64,
    /// The same for the ground-truth jaw (what the data allows).
    pub jaw_envelope_r_gt: f64,
    /// Mean joint speed (m/s), generated and ground truth.
    pub mean_speed: f64,
    pub mean_speed_gt: f64,
    /// `mean_speed / mean_speed_gt` (target 0.5..2).
    pub speed_ratio: f64,
    /// Upper-body mean speed (m/s) over speech and silence frames.
    pub upper_speed_speech: f64,
    pub upper_speed_silence: Option<f64>,
    /// The same for the ground truth.
    pub upper_speed_speech_gt: f64,
    pub upper_speed_silence_gt: Option<f64>,
    /// Longest run of speech frames below 1 % of the ground-truth mean speed (s; target <= 2).
    pub longest_frozen_speech_s: f64,
}

/// The idle test.
#[derive(Clone, Debug, Serialize)]
pub struct Silence {
    pub seconds: f64,
    pub mean_speed: f64,
    /// Upper-body mean speed (m/s): compare with the generation's `upper_speed_speech`.
    pub upper_speed: f64,
    /// Ground-truth mean speed over silent frames of the takes (m/s).
    pub gt_silent_mean_speed: f64,
    /// `mean_speed < 2 * gt_silent_mean_speed`.
    pub calm: bool,
    pub finite: bool,
}

/// Everything `eval` measures.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub val_seconds: f64,
    pub reconstruction: Vec<Reconstruction>,
    pub generation: Vec<Generation>,
    pub silence: Silence,
    pub test_seconds: f64,
    pub figures: Vec<FigureRow>,
}

/// Runs the evaluation and writes the JSON report.
pub fn run_eval(args: &EvalArgs) -> Result<Report> {
    let dev = Device::Cpu;
    let model_path = args
        .model
        .clone()
        .unwrap_or_else(|| args.out.join(MODEL_FILE));
    let cfg = ModelConfig::read_sidecar(&model_path)?;
    let varmap = VarMap::new();
    build(&cfg, &varmap, &dev)?;
    load_into(&varmap, &model_path)?;
    let nets = build(&cfg, &varmap, &dev)?;

    let ds = Beat2::new(&args.data);
    let ids = if args.ids.is_empty() {
        list_ids(&ds)?
    } else {
        args.ids.clone()
    };
    let loaded = ds.load(&ids, &LoadOptions::default())?;
    if loaded.sequences.is_empty() {
        bail!("no takes to evaluate in {}", args.data.display());
    }
    let skeleton = Skeleton::default_smplx();
    let val_frames = (args.val_seconds * 30.0).round() as usize;

    let reconstruction = measure::reconstruction(&nets, &loaded.sequences, val_frames, &dev)?;
    let (generation, silent_speeds) =
        measure::generation(&nets, &skeleton, &loaded.sequences, val_frames)?;
    let silence = measure::silence(&nets, &skeleton, args.silence_seconds, mean(&silent_speeds))?;
    let figures = figure_rows(args, &nets, &loaded.sequences, &ds)?;
    let report = Report {
        val_seconds: args.val_seconds,
        reconstruction,
        generation,
        silence,
        test_seconds: args.test_seconds,
        figures,
    };
    let path = args
        .report
        .clone()
        .unwrap_or_else(|| args.out.join("eval.json"));
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(report)
}
