//! `mambatalk-train figures`: the motion-quality figures ([`mambatalk_model::quality`]) of a
//! model file on audio clips, with or without words, and of the ground truth when there is
//! one. The figures the issue tracker, docs/TRAINING.md and the tests report.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::Device;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::data::textgrid::TextGrid;
use mambatalk_model::data::wav::read_wav_16k_mono;
use mambatalk_model::generator::{CodeChoice, FaceChoice};
use mambatalk_model::quality::{Figures, frame_figures};
use mambatalk_model::stream::session::{SessionConfig, StreamModel, Word};
use mambatalk_model::weights::Weights;
use serde::Serialize;

/// `mambatalk-train figures`.
#[derive(Clone, Debug, clap::Args)]
pub struct FiguresArgs {
    /// Model file (its config beside it as FILE.json).
    #[arg(long)]
    pub model: PathBuf,
    /// 16 kHz mono WAV clips.
    #[arg(long, value_delimiter = ',', required = true)]
    pub wav: Vec<PathBuf>,
    /// Start of the span (s) evaluated in every clip.
    #[arg(long, default_value_t = 0.0)]
    pub start: f64,
    /// End of the span (s; default: the clip's end).
    #[arg(long)]
    pub end: Option<f64>,
    /// Also run with the words of DIR/<clip stem>.TextGrid where that file exists.
    #[arg(long)]
    pub textgrids: Option<PathBuf>,
    /// Override the model's body code choice.
    #[arg(long, value_parser = parse_code_choice)]
    pub body_codes: Option<CodeChoice>,
    /// Override the model's face code choice (nearest | continuous | soft).
    #[arg(long, value_parser = parse_face_choice)]
    pub face_codes: Option<FaceChoice>,
    /// Override the sampler's temperature.
    #[arg(long)]
    pub temperature: Option<f32>,
    /// Override the face latent's spread.
    #[arg(long)]
    pub face_spread: Option<f32>,
    /// Override the sampler's noise.
    #[arg(long)]
    pub noise: Option<f32>,
    /// Override the sampler's noise period (frames).
    #[arg(long)]
    pub noise_frames: Option<u32>,
    /// Override the output smoothing.
    #[arg(long)]
    pub smoothing: Option<f32>,
    /// Override the jaw head's gain.
    #[arg(long)]
    pub jaw_gain: Option<f32>,
    /// Write each clip's generated motion as DIR/<stem>[_words].npz-like JSON (poses,
    /// expressions) for plots.
    #[arg(long)]
    pub dump: Option<PathBuf>,
}

fn parse_code_choice(s: &str) -> Result<CodeChoice, String> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|e| e.to_string())
}

fn parse_face_choice(s: &str) -> Result<FaceChoice, String> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|e| e.to_string())
}

/// The figures of one clip.
#[derive(Clone, Debug, Serialize)]
pub struct ClipFigures {
    pub clip: String,
    pub words: bool,
    pub figures: Figures,
}

/// Applies the overrides of `args` to `cfg`.
fn configure(cfg: &mut ModelConfig, args: &FiguresArgs) -> Result<()> {
    let Some(s) = cfg.generator.stream.as_mut() else {
        bail!("not a stream model")
    };
    if let Some(v) = args.body_codes {
        s.body_codes = v;
    }
    if let Some(v) = args.face_codes {
        s.face_codes = v;
    }
    if let Some(v) = args.face_spread {
        s.face_spread = v;
    }
    if let Some(v) = args.temperature {
        s.temperature = v;
    }
    if let Some(v) = args.noise {
        s.noise = v;
    }
    if let Some(v) = args.noise_frames {
        s.noise_frames = v;
    }
    if let Some(v) = args.smoothing {
        s.smoothing = v;
    }
    if let Some(v) = args.jaw_gain {
        s.jaw_gain = v;
    }
    Ok(())
}

/// The model of `path` with the overrides of `args`.
pub fn load_model(path: &Path, args: &FiguresArgs) -> Result<StreamModel> {
    let dev = Device::Cpu;
    let mut cfg = ModelConfig::read_sidecar(path)?;
    configure(&mut cfg, args)?;
    Ok(StreamModel::from_weights(
        cfg,
        &Weights::from_file(path, &dev)?,
        &dev,
    )?)
}

/// Runs `figures`: one line per clip (and per words setting).
pub fn run_figures(args: &FiguresArgs) -> Result<Vec<ClipFigures>> {
    let model = load_model(&args.model, args)?;
    let session = SessionConfig {
        vocab: model.config().vocab_map(),
        ..SessionConfig::default()
    };
    let mut out = Vec::new();
    for wav in &args.wav {
        let audio = read_wav_16k_mono(wav).with_context(|| format!("reading {}", wav.display()))?;
        let stem = wav
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("clip")
            .to_string();
        let end = args
            .end
            .map_or(audio.len(), |e| ((e * 16000.0) as usize).min(audio.len()));
        let start = ((args.start * 16000.0) as usize).min(end);
        let clip = &audio[start..end];
        let mut runs = vec![(false, Vec::new())];
        if let Some(dir) = &args.textgrids {
            let p = dir.join(format!("{stem}.TextGrid"));
            if p.exists() {
                let grid = TextGrid::read(&p)?;
                runs.push((
                    true,
                    Word::from_textgrid(&grid, start as f64 / 16000.0, end as f64 / 16000.0),
                ));
            }
        }
        for (with_words, words) in runs {
            let frames = model.stream_clip(session.clone(), clip, &words)?;
            let f = frame_figures(&frames, clip);
            if let Some(dir) = &args.dump {
                std::fs::create_dir_all(dir)?;
                let name = if with_words {
                    format!("{stem}_words.json")
                } else {
                    format!("{stem}.json")
                };
                let poses: Vec<&[f32]> = frames.iter().map(|f| f.poses.as_slice()).collect();
                let expr: Vec<&[f32]> = frames.iter().map(|f| f.expressions.as_slice()).collect();
                std::fs::write(
                    dir.join(name),
                    serde_json::to_string(
                        &serde_json::json!({"poses": poses, "expressions": expr}),
                    )?,
                )?;
            }
            out.push(ClipFigures {
                clip: stem.clone(),
                words: with_words,
                figures: f,
            });
        }
    }
    Ok(out)
}
