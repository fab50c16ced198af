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
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use clap::Parser;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::data::beat2::{Beat2, LoadOptions};
use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::rotation::{Mat3, rot6d_to_matrix};
use mambatalk_model::skeleton::{
    JAW, NUM_EXPRESSIONS, NUM_JOINTS, POSE_AA_DIMS, Part, UPPER_JOINTS,
};
use mambatalk_model::stream::session::{Frame, SessionConfig};
use serde::Serialize;

use crate::{MODEL_FILE, build, list_ids};

/// `mambatalk-train eval`: held-out figures of a checkpoint.
#[derive(Clone, Debug, Parser)]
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

impl Report {
    /// The report as Markdown tables.
    pub fn markdown(&self) -> String {
        let mut s = String::new();
        s.push_str(&format!(
            "Held out: the last {} s of each take.\n\n",
            self.val_seconds
        ));
        s.push_str("| part | rotation error (deg / joint) | expression MSE | codes used |\n| --- | --- | --- | --- |\n");
        for r in &self.reconstruction {
            let e = r.expression_mse.map_or("".into(), |e| format!("{e:.4}"));
            s.push_str(&format!(
                "| {} | {:.2} | {e} | {} |\n",
                r.part, r.rotation_error_deg, r.codes_used
            ));
        }
        s.push_str("\n| take | frames (speech) | jaw-envelope r (GT r) | mean speed m/s (GT) | ratio | upper speed speech / silence (GT) | longest frozen speech |\n| --- | --- | --- | --- | --- | --- | --- |\n");
        for g in &self.generation {
            let silence = g
                .upper_speed_silence
                .map_or("n/a".into(), |v| format!("{v:.3}"));
            let silence_gt = g
                .upper_speed_silence_gt
                .map_or("n/a".into(), |v| format!("{v:.3}"));
            s.push_str(&format!(
                "| {} | {} ({}) | {:.2} ({:.2}) | {:.3} ({:.3}) | {:.2} | {:.3} / {silence} ({:.3} / {silence_gt}) | {:.2} s |\n",
                g.id, g.frames, g.speech_frames, g.jaw_envelope_r, g.jaw_envelope_r_gt, g.mean_speed, g.mean_speed_gt, g.speed_ratio, g.upper_speed_speech, g.upper_speed_speech_gt, g.longest_frozen_speech_s
            ));
        }
        s.push_str(&format!(
            "\nMotion-quality figures (takes: the last {} s; voices: whole clips):\n\n",
            self.test_seconds
        ));
        s.push_str("| clip | words | jaw_r | frozen | snap | upper_speed | jaw_std | expr_std |\n| --- | --- | --- | --- | --- | --- | --- | --- |\n");
        let row =
            |s: &mut String, clip: &str, words: &str, f: &mambatalk_model::quality::Figures| {
                s.push_str(&format!(
                    "| {clip} | {words} | {:.3} | {:.3} | {:.3} | {:.3} | {:.4} | {:.3} |\n",
                    f.jaw_r, f.frozen, f.snap, f.upper_speed, f.jaw_std, f.expr_std
                ));
            };
        for r in &self.figures {
            if let Some(gt) = r.ground_truth.as_ref().filter(|_| !r.words) {
                row(&mut s, &r.clip, "ground truth", gt);
            }
            row(
                &mut s,
                &r.clip,
                if r.words { "yes" } else { "no" },
                &r.figures,
            );
        }
        let q = &self.silence;
        s.push_str(&format!(
            "\nSilence ({} s of zeros): mean speed {:.4} m/s (upper body {:.4}), GT silent-frame mean {:.4} m/s, calm (< 2x): {}, finite: {}\n",
            q.seconds, q.mean_speed, q.upper_speed, q.gt_silent_mean_speed, q.calm, q.finite
        ));
        s
    }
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
    crate::load_into(&varmap, &model_path)?;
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

    // Reconstruction.
    let mut reconstruction = Vec::new();
    for part in Part::ALL {
        let vq = nets.vq.part(part);
        let (mut angle_sum, mut angle_n, mut expr_sum, mut expr_n) = (0f64, 0usize, 0f64, 0usize);
        let mut used = std::collections::BTreeSet::new();
        for seq in &loaded.sequences {
            let n = seq.frames();
            let range = n.saturating_sub(val_frames)..n;
            let dims = part.vq_dims();
            let gt = seq.part(part, range.clone());
            let x = Tensor::from_vec(gt.clone(), (1, range.len(), dims), &dev)?;
            let out = vq.forward(&x)?;
            for i in vq.map2index(&x)?.flatten_all()?.to_vec1::<u32>()? {
                used.insert(i);
            }
            let rec = out.rec_pose.flatten_all()?.to_vec1::<f32>()?;
            let joints = match part {
                Part::Face => 1,
                Part::Lower => 9,
                _ => dims / 6,
            };
            for (r, g) in rec.chunks_exact(dims).zip(gt.chunks_exact(dims)) {
                for j in 0..joints {
                    angle_sum += geodesic_deg(
                        &rot6d_to_matrix(six(&r[6 * j..])),
                        &rot6d_to_matrix(six(&g[6 * j..])),
                    );
                    angle_n += 1;
                }
                if part == Part::Face {
                    expr_sum += r[6..6 + NUM_EXPRESSIONS]
                        .iter()
                        .zip(&g[6..6 + NUM_EXPRESSIONS])
                        .map(|(a, b)| ((a - b) as f64).powi(2))
                        .sum::<f64>();
                    expr_n += NUM_EXPRESSIONS;
                }
            }
        }
        reconstruction.push(Reconstruction {
            part: part.name(),
            rotation_error_deg: angle_sum / angle_n.max(1) as f64,
            expression_mse: (part == Part::Face).then(|| expr_sum / expr_n.max(1) as f64),
            codes_used: used.len(),
        });
    }

    // Generation from held-out audio.
    let mut generation = Vec::new();
    let mut silent_speeds = Vec::new();
    for seq in &loaded.sequences {
        let n = seq.frames();
        let start = n.saturating_sub(val_frames);
        let env_all = envelope(&seq.audio, n);
        let threshold = 0.1 * percentile(&env_all, 0.95);
        let gt_speed_all = joint_speeds(&skeleton, &seq.poses_aa, 0..n, None)?;
        let speech_all = sustained_speech(&env_all, threshold);
        for t in 1..n {
            if !speech_all[t] {
                silent_speeds.push(gt_speed_all[t]);
            }
        }
        let a0 = (start as u64 * 1600 / 3) as usize;
        let a1 = (n as u64 * 1600 / 3) as usize;
        let audio = &seq.audio[a0.min(seq.audio.len())..a1.min(seq.audio.len())];
        let frames = generate(&nets, audio)?;
        let t = frames.len().min(n - start);
        if t < 30 {
            bail!("{}: only {t} held-out frames", seq.id);
        }
        let poses: Vec<f32> = frames[..t]
            .iter()
            .flat_map(|f| f.poses.iter().copied())
            .collect();
        let env = &env_all[start..start + t];
        let speech = sustained_speech(env, threshold);
        let jaw = |p: &[f32]| -> Vec<f64> {
            p.chunks_exact(POSE_AA_DIMS)
                .map(|f| norm3(&f[3 * JAW..3 * JAW + 3]))
                .collect()
        };
        let gt_poses = &seq.poses_aa[start * POSE_AA_DIMS..(start + t) * POSE_AA_DIMS];
        let speed = joint_speeds(&skeleton, &poses, 0..t, None)?;
        let upper = joint_speeds(&skeleton, &poses, 0..t, Some(&UPPER_JOINTS))?;
        let upper_gt = joint_speeds(&skeleton, gt_poses, 0..t, Some(&UPPER_JOINTS))?;
        // Frame speeds of the whole take, held-out span (its first frame's speed looks back
        // into the training span, so it is left out like the generated one's).
        let mean_gt = mean(&gt_speed_all[start + 1..start + t]);
        let (mut run, mut longest) = (0usize, 0usize);
        for i in 1..t {
            if speech[i] && speed[i] < 0.01 * mean_gt {
                run += 1;
                longest = longest.max(run);
            } else if speech[i] {
                run = 0;
            }
        }
        let pick = |v: &[f64], want: bool| -> Vec<f64> {
            (1..t)
                .filter(|&i| speech[i] == want)
                .map(|i| v[i])
                .collect()
        };
        let silence_upper = pick(&upper, false);
        let silence_upper_gt = pick(&upper_gt, false);
        generation.push(Generation {
            id: seq.id.clone(),
            frames: t,
            speech_frames: speech.iter().filter(|&&s| s).count(),
            jaw_envelope_r: pearson(&jaw(&poses), env),
            jaw_envelope_r_gt: pearson(&jaw(gt_poses), env),
            mean_speed: mean(&speed[1..]),
            mean_speed_gt: mean_gt,
            speed_ratio: mean(&speed[1..]) / mean_gt.max(1e-9),
            upper_speed_speech: mean(&pick(&upper, true)),
            upper_speed_silence: (silence_upper.len() >= 15).then(|| mean(&silence_upper)),
            upper_speed_speech_gt: mean(&pick(&upper_gt, true)),
            upper_speed_silence_gt: (silence_upper_gt.len() >= 15).then(|| mean(&silence_upper_gt)),
            longest_frozen_speech_s: longest as f64 / 30.0,
        });
    }

    // Idle motion from digital silence.
    let zeros = vec![0f32; (args.silence_seconds * 16000.0) as usize];
    let frames = generate(&nets, &zeros)?;
    let poses: Vec<f32> = frames
        .iter()
        .flat_map(|f| f.poses.iter().copied())
        .collect();
    let finite = frames.iter().all(|f| {
        f.poses
            .iter()
            .chain(&f.expressions)
            .chain(&f.trans)
            .all(|x| x.is_finite())
    });
    let speed = joint_speeds(&skeleton, &poses, 0..frames.len(), None)?;
    let mean_speed = if speed.len() > 1 {
        mean(&speed[1..])
    } else {
        0.0
    };
    let upper = joint_speeds(&skeleton, &poses, 0..frames.len(), Some(&UPPER_JOINTS))?;
    let upper_speed = if upper.len() > 1 {
        mean(&upper[1..])
    } else {
        0.0
    };
    let gt_silent = mean(&silent_speeds);
    let silence = Silence {
        seconds: args.silence_seconds,
        mean_speed,
        upper_speed,
        gt_silent_mean_speed: gt_silent,
        calm: mean_speed < 2.0 * gt_silent,
        finite,
    };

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

/// The motion-quality figures: the last `test_seconds` of each take (with its words too,
/// where `textgrid/<id>.TextGrid` exists), its ground truth, and every voice.
fn figure_rows(
    args: &EvalArgs,
    nets: &crate::Nets,
    sequences: &[mambatalk_model::data::beat2::Sequence],
    ds: &Beat2,
) -> Result<Vec<FigureRow>> {
    use mambatalk_model::data::textgrid::TextGrid;
    use mambatalk_model::quality::figures;
    use mambatalk_model::quality::frame_figures;
    use mambatalk_model::stream::session::Word;
    let session = SessionConfig {
        vocab: nets.model.config().vocab_map(),
        ..SessionConfig::default()
    };
    let mut rows = Vec::new();
    let frames = (args.test_seconds * 30.0).round() as usize;
    for seq in sequences {
        let n = seq.frames();
        let start = n.saturating_sub(frames);
        let (a0, a1) = (
            (start as u64 * 1600 / 3) as usize,
            ((n as u64 * 1600 / 3) as usize).min(seq.audio.len()),
        );
        let audio = &seq.audio[a0.min(a1)..a1];
        let gt = figures(
            &seq.poses_aa[start * POSE_AA_DIMS..n * POSE_AA_DIMS],
            &seq.expressions[start * NUM_EXPRESSIONS..n * NUM_EXPRESSIONS],
            audio,
        );
        let mut runs = vec![(false, Vec::new())];
        let tg = ds.textgrid_path(&seq.id);
        if tg.exists() {
            runs.push((
                true,
                Word::from_textgrid(
                    &TextGrid::read(&tg)?,
                    a0 as f64 / 16000.0,
                    a1 as f64 / 16000.0,
                ),
            ));
        }
        for (words, w) in runs {
            let out = nets.model.stream_clip(session.clone(), audio, &w)?;
            rows.push(FigureRow {
                clip: seq.id.clone(),
                words,
                figures: frame_figures(&out, audio),
                ground_truth: Some(gt.clone()),
            });
        }
    }
    if let Some(dir) = &args.voices {
        let mut wavs: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("reading {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "wav"))
            .collect();
        wavs.sort();
        for wav in wavs {
            let audio = mambatalk_model::data::wav::read_wav_16k_mono(&wav)?;
            let out = nets.model.stream_clip(session.clone(), &audio, &[])?;
            let clip = wav
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("voice")
                .to_string();
            rows.push(FigureRow {
                clip,
                words: false,
                figures: frame_figures(&out, &audio),
                ground_truth: None,
            });
        }
    }
    Ok(rows)
}

/// A fresh session over `audio` (16 kHz), finished: every frame.
fn generate(nets: &crate::Nets, audio: &[f32]) -> Result<Vec<Frame>> {
    Ok(nets
        .model
        .stream_clip(SessionConfig::default(), audio, &[])?)
}

fn six(v: &[f32]) -> [f32; 6] {
    [v[0], v[1], v[2], v[3], v[4], v[5]]
}

fn geodesic_deg(a: &Mat3, b: &Mat3) -> f64 {
    let mut tr = 0f64;
    for i in 0..3 {
        for k in 0..3 {
            tr += a[i][k] as f64 * b[i][k] as f64;
        }
    }
    ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

fn norm3(v: &[f32]) -> f64 {
    v.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt()
}

fn mean(v: &[f64]) -> f64 {
    if v.is_empty() {
        0.0
    } else {
        v.iter().sum::<f64>() / v.len() as f64
    }
}

fn percentile(v: &[f64], q: f64) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    s.get(((s.len() as f64 - 1.0) * q).round() as usize)
        .copied()
        .unwrap_or(0.0)
}

fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len());
    let (ma, mb) = (mean(&a[..n]), mean(&b[..n]));
    let (mut sab, mut saa, mut sbb) = (0f64, 0f64, 0f64);
    for i in 0..n {
        let (x, y) = (a[i] - ma, b[i] - mb);
        sab += x * y;
        saa += x * x;
        sbb += y * y;
    }
    if saa <= 0.0 || sbb <= 0.0 {
        0.0
    } else {
        sab / (saa * sbb).sqrt()
    }
}

/// Speech per frame: silence is a run of at least [`MIN_SILENCE_FRAMES`] frames whose
/// envelope stays at or below `threshold` (shorter gaps between words count as speech).
fn sustained_speech(env: &[f64], threshold: f64) -> Vec<bool> {
    let mut speech = vec![true; env.len()];
    let mut i = 0;
    while i < env.len() {
        if env[i] > threshold {
            i += 1;
            continue;
        }
        let start = i;
        while i < env.len() && env[i] <= threshold {
            i += 1;
        }
        if i - start >= MIN_SILENCE_FRAMES {
            speech[start..i].iter_mut().for_each(|s| *s = false);
        }
    }
    speech
}

/// Shortest silence (frames): 0.5 s.
const MIN_SILENCE_FRAMES: usize = 15;

/// RMS of the 16 kHz `audio` over each 30 fps frame (`frames` values, zero past the end).
fn envelope(audio: &[f32], frames: usize) -> Vec<f64> {
    (0..frames)
        .map(|t| {
            let a = (t as u64 * 1600 / 3) as usize;
            let b = (((t + 1) as u64 * 1600 / 3) as usize).min(audio.len());
            if a >= b {
                0.0
            } else {
                (audio[a..b].iter().map(|x| (*x as f64).powi(2)).sum::<f64>() / (b - a) as f64)
                    .sqrt()
            }
        })
        .collect()
}

/// Per-frame mean joint speed (m/s) of axis-angle `poses [frames, 165]` over `range`, with the
/// root fixed at the origin: the mean over `joints` (all 55 when `None`) of the distance a
/// joint moved since the previous frame times 30. Frame 0 gets 0.
fn joint_speeds(
    skeleton: &Skeleton,
    poses: &[f32],
    range: std::ops::Range<usize>,
    joints: Option<&[usize]>,
) -> Result<Vec<f64>> {
    let all: Vec<usize> = (0..NUM_JOINTS).collect();
    let joints = joints.unwrap_or(&all);
    let mut prev: Option<Vec<[f32; 3]>> = None;
    let mut out = Vec::with_capacity(range.len());
    for t in range {
        let p = poses
            .get(t * POSE_AA_DIMS..(t + 1) * POSE_AA_DIMS)
            .context("pose frame out of range")?;
        let pos = skeleton.forward(p, [0.0; 3]);
        out.push(match &prev {
            None => 0.0,
            Some(q) => {
                joints
                    .iter()
                    .map(|&j| {
                        (0..3)
                            .map(|k| ((pos[j][k] - q[j][k]) as f64).powi(2))
                            .sum::<f64>()
                            .sqrt()
                    })
                    .sum::<f64>()
                    / joints.len() as f64
                    * 30.0
            }
        });
        prev = Some(pos);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use mambatalk_model::rotation::axis_angle_to_matrix;

    use super::*;

    #[test]
    fn pearson_of_a_line_and_of_noise() {
        let a: Vec<f64> = (0..100).map(|i| i as f64).collect();
        let b: Vec<f64> = a.iter().map(|x| 2.0 * x + 1.0).collect();
        assert!((pearson(&a, &b) - 1.0).abs() < 1e-9);
        let c: Vec<f64> = a.iter().map(|x| -x).collect();
        assert!((pearson(&a, &c) + 1.0).abs() < 1e-9);
        assert_eq!(pearson(&a, &vec![3.0; 100]), 0.0);
    }

    #[test]
    fn geodesic_of_a_known_rotation() {
        let a = axis_angle_to_matrix([0.0, 0.0, 0.5]);
        let b = axis_angle_to_matrix([0.0, 0.0, 0.0]);
        assert!((geodesic_deg(&a, &b) - 0.5f64.to_degrees()).abs() < 1e-3);
    }

    #[test]
    fn only_long_quiet_runs_are_silence() {
        let mut env = vec![1.0; 60];
        env[10..14].iter_mut().for_each(|e| *e = 0.0); // 4 frames: a pause between words
        env[30..50].iter_mut().for_each(|e| *e = 0.0); // 20 frames: silence
        let s = sustained_speech(&env, 0.5);
        assert!(s[..30].iter().all(|&x| x));
        assert!(s[30..50].iter().all(|&x| !x));
        assert!(s[50..].iter().all(|&x| x));
    }

    #[test]
    fn envelope_follows_amplitude() {
        let mut audio = vec![0f32; 16000];
        for x in &mut audio[8000..] {
            *x = 0.5;
        }
        let e = envelope(&audio, 30);
        assert_eq!(e[0], 0.0);
        assert!((e[29] - 0.5).abs() < 1e-6);
    }
}
