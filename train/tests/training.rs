//! Real training runs of the small stream model on seconds of the sample take: both stages
//! learn, checkpoints load into a streaming session, and `--resume` continues the exact
//! trajectory (weights, Adam moments, step, window order and masks restored).
#![allow(clippy::unwrap_used)]

mod common;

use std::path::Path;
use std::time::Instant;

use candle_core::Device;
use common::*;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::stream::session::{SessionConfig, StreamModel, StreamSession};
use mambatalk_model::weights::Weights;

/// Flags every run shares: 14 s of the take (the last 4 s for validation), 64-frame
/// windows every 16 frames (15 windows), batches of 4, seed 7.
fn line<'a>(
    stage: &'a str,
    data: &'a str,
    cfg: &'a str,
    out: &'a str,
    lr: &'a str,
    steps: &'a str,
) -> Vec<&'a str> {
    vec![
        stage,
        "--data",
        data,
        "--config",
        cfg,
        "--out",
        out,
        "--max-seconds",
        "14",
        "--val-seconds",
        "4",
        "--window",
        "64",
        "--stride",
        "16",
        "--batch",
        "4",
        "--epochs",
        "100",
        "--max-steps",
        steps,
        "--lr",
        lr,
        "--seed",
        "7",
        "--quiet",
    ]
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Relative fall from the first loss to the mean of the last three.
fn fall(losses: &[f32]) -> f32 {
    let tail = &losses[losses.len() - 3..];
    1.0 - tail.iter().sum::<f32>() / 3.0 / losses[0]
}

/// Stage 1 then stage 2 each cut their loss by at least 30 %, in well under two minutes,
/// and the checkpoint drives a streaming session. Training is deterministic given the seed;
/// stage 1 on so few steps is seed-sensitive (the VQ embedding loss can drift up while the
/// codebook collapses), so the seed is fixed.
#[test]
fn both_stages_learn_and_the_checkpoint_streams() {
    let dir = temp_dir("smoke");
    let (data, cfg, out) = (dataset(&dir), config_file(&dir), dir.join("out"));
    let t0 = Instant::now();
    let one = mambatalk_train::run(&args(&line(
        "stage1",
        s(&data),
        s(&cfg),
        s(&out),
        "3e-4",
        "30",
    )))
    .unwrap();
    let two = mambatalk_train::run(&args(&line(
        "stage2",
        s(&data),
        s(&cfg),
        s(&out),
        "1e-3",
        "20",
    )))
    .unwrap();
    let secs = t0.elapsed().as_secs_f64();
    println!("{one}{two}");
    let l1 = &one.stages[0].losses;
    let l2 = &two.stages[0].losses;
    println!("stage 1 losses {l1:?}\nstage 2 losses {l2:?}\nboth stages: {secs:.1} s");
    assert_eq!((l1.len(), l2.len()), (30, 20));
    assert!(
        fall(l1) >= 0.3,
        "stage 1 fell by {:.1} % only",
        100.0 * fall(l1)
    );
    assert!(
        fall(l2) >= 0.3,
        "stage 2 fell by {:.1} % only",
        100.0 * fall(l2)
    );
    assert!(secs < 120.0, "{secs} s");
    assert!(
        one.stages[0]
            .val_losses
            .last()
            .is_some_and(|(_, v)| v.is_finite())
    );
    assert_eq!(one.stages[0].usage.len(), 4);

    // The checkpoint is what the server loads.
    let dev = Device::Cpu;
    let cfg: ModelConfig =
        serde_json::from_str(&std::fs::read_to_string(out.join("model.safetensors.json")).unwrap())
            .unwrap();
    assert_eq!(cfg, small_config());
    let model = StreamModel::from_weights(
        cfg,
        &Weights::from_file(out.join("model.safetensors"), &dev).unwrap(),
        &dev,
    )
    .unwrap();
    let pcm = mambatalk_model::data::wav::read_wav_16k_mono(
        data.join("wave16k").join(format!("{ID}.wav")),
    )
    .unwrap();
    let mut session = StreamSession::new(
        &model,
        SessionConfig {
            speaker: 1,
            ..Default::default()
        },
    )
    .unwrap();
    let mut frames = Vec::new();
    for chunk in pcm[..16_000].chunks(1_600) {
        frames.extend(session.push_pcm(chunk).unwrap());
    }
    frames.extend(session.finish().unwrap());
    assert_eq!(frames.len(), 30);
    for f in &frames {
        assert!(
            f.poses
                .iter()
                .chain(&f.expressions)
                .chain(&f.trans)
                .chain(&f.contacts)
                .all(|v| v.is_finite()),
            "frame {}",
            f.index
        );
    }
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("state.json")).unwrap()).unwrap();
    assert_eq!(
        (state["stage"].as_u64(), state["step"].as_u64()),
        (Some(2), Some(20))
    );

    // `export` writes the f16 server model (it checks the loader itself); `eval` measures it.
    let exported = dir.join("server").join("default.safetensors");
    let bytes = mambatalk_train::export(&mambatalk_train::ExportArgs {
        out: out.clone(),
        to: exported.clone(),
        f32: false,
        smoothing: Some(0.5),
    })
    .unwrap();
    let f32_bytes = std::fs::metadata(out.join("model.safetensors"))
        .unwrap()
        .len();
    // Half the tensor bytes, plus the same JSON header.
    assert!(
        (bytes as f64) < 0.6 * f32_bytes as f64,
        "f16 export {bytes} B vs f32 checkpoint {f32_bytes} B"
    );
    let exported_cfg: ModelConfig = serde_json::from_str(
        &std::fs::read_to_string(dir.join("server").join("default.safetensors.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        exported_cfg.generator.stream.as_ref().map(|s| s.smoothing),
        Some(0.5)
    );
    let report = mambatalk_train::run_eval(&mambatalk_train::EvalArgs {
        data: data.clone(),
        out: out.clone(),
        model: Some(exported),
        ids: vec![],
        val_seconds: 4.0,
        silence_seconds: 2.0,
        report: Some(dir.join("eval.json")),
        test_seconds: 4.0,
        voices: None,
    })
    .unwrap();
    // The motion-quality figures of the held-out span, generated and ground truth.
    let f = &report.figures[0];
    assert!(
        f.figures.frames >= 100 && f.figures.finite && f.figures.upper_speed.is_finite(),
        "{f:?}"
    );
    assert!(
        f.ground_truth
            .as_ref()
            .is_some_and(|g| g.frozen == 0.0 && g.upper_speed > 0.3),
        "{f:?}"
    );
    assert_eq!(report.reconstruction.len(), 4);
    assert!(
        report
            .reconstruction
            .iter()
            .all(|r| r.rotation_error_deg.is_finite() && r.codes_used > 0)
    );
    let g = &report.generation[0];
    assert!(
        g.frames >= 100
            && g.jaw_envelope_r.is_finite()
            && g.speed_ratio.is_finite()
            && g.speed_ratio > 0.0,
        "{g:?}"
    );
    assert!(report.silence.finite);
    assert!(dir.join("eval.json").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

/// `--words` trains a word-conditioned generator on the stage-1 networks of a model file
/// (`--init-from`): the vocabulary holds exactly the words of the training span (none of
/// the test span's own words), the config carries it, step checkpoints are kept, and the
/// model maps a session's words through it.
#[test]
fn word_conditioned_stage2_from_a_model_file() {
    let dir = temp_dir("words");
    let (data, cfg, out) = (dataset(&dir), config_file(&dir), dir.join("one"));
    mambatalk_train::run(&args(&line(
        "stage1",
        s(&data),
        s(&cfg),
        s(&out),
        "3e-4",
        "2",
    )))
    .unwrap();
    let init = out.join("model.safetensors");
    let two = dir.join("two");
    let mut l = line("stage2", s(&data), s(&cfg), s(&two), "1e-3", "3");
    l.extend([
        "--words",
        "--test-seconds",
        "2",
        "--masked-weight",
        "0",
        "--save-every",
        "3",
        "--init-from",
        s(&init),
    ]);
    let summary = mambatalk_train::run(&args(&l)).unwrap();
    assert_eq!(summary.stages[0].losses.len(), 3);
    let trained: ModelConfig =
        serde_json::from_str(&std::fs::read_to_string(two.join("model.safetensors.json")).unwrap())
            .unwrap();
    assert!(
        trained.uses_words() && trained.words.len() > 10,
        "{:?}",
        trained.words
    );
    assert_eq!(trained.generator.word_index_num, 4 + trained.words.len());
    // The training span is the first 14 - 4 - 2 = 8 s: its words only.
    let grid = mambatalk_model::data::textgrid::TextGrid::read(
        data.join("textgrid").join(format!("{ID}.TextGrid")),
    )
    .unwrap();
    let spoken: Vec<String> = grid.tiers[0]
        .intervals
        .iter()
        .filter(|i| i.xmin < 8.0 && !i.text.trim().is_empty())
        .map(|i| i.text.trim().to_lowercase())
        .collect();
    assert!(
        trained.words.iter().all(|w| spoken.contains(w)),
        "{:?}",
        trained.words
    );
    assert!(two.join("steps").join("step_3.safetensors").exists());
    let dev = Device::Cpu;
    let model = StreamModel::from_weights(
        trained.clone(),
        &Weights::from_file(two.join("model.safetensors"), &dev).unwrap(),
        &dev,
    )
    .unwrap();
    let vocab = trained.vocab_map();
    assert_eq!(vocab.get(&trained.words[0]), Some(&4));
    let mut session = StreamSession::new(
        &model,
        SessionConfig {
            vocab,
            ..Default::default()
        },
    )
    .unwrap();
    let w = mambatalk_model::stream::session::Word {
        word: trained.words[0].clone(),
        start: 0.0,
        end: 0.5,
    };
    session.push_words(&[w]).unwrap();
    assert!(!session.push_pcm(&vec![0.01; 16_000]).unwrap().is_empty());
    let _ = std::fs::remove_dir_all(&dir);
}

fn assert_same(a: &[f32], b: &[f32], what: &str) {
    println!("{what}: uninterrupted {a:?}\n{what}: resumed       {b:?}");
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= 1e-5 * x.abs().max(1.0),
            "{what} step {i}: {x} vs {y}"
        );
    }
}

/// Stage `stage` run for `n + m` steps at once and as `n` steps plus `m` resumed ones.
fn resume_equals_uninterrupted(
    stage: &str,
    dir: &Path,
    data: &Path,
    cfg: &Path,
    init: Option<&Path>,
    n: usize,
    m: usize,
) {
    let (a, b) = (
        dir.join(format!("{stage}-whole")),
        dir.join(format!("{stage}-resumed")),
    );
    for d in [&a, &b] {
        std::fs::create_dir_all(d).unwrap();
        if let Some(src) = init {
            for f in ["model.safetensors", "model.safetensors.json"] {
                std::fs::copy(src.join(f), d.join(f)).unwrap();
            }
        }
    }
    let (nm, nn) = ((n + m).to_string(), n.to_string());
    let whole =
        mambatalk_train::run(&args(&line(stage, s(data), s(cfg), s(&a), "1e-3", &nm))).unwrap();
    let first =
        mambatalk_train::run(&args(&line(stage, s(data), s(cfg), s(&b), "1e-3", &nn))).unwrap();
    let mut resumed_line = line(stage, s(data), s(cfg), s(&b), "1e-3", &nm);
    resumed_line.push("--resume");
    let second = mambatalk_train::run(&args(&resumed_line)).unwrap();
    assert_eq!(second.stages[0].start_step, n);
    let joined: Vec<f32> = first.stages[0]
        .losses
        .iter()
        .chain(&second.stages[0].losses)
        .copied()
        .collect();
    assert_same(&whole.stages[0].losses, &joined, stage);
    // The final weights agree too.
    let dev = Device::Cpu;
    let wa = Weights::from_file(a.join("model.safetensors"), &dev).unwrap();
    let wb = Weights::from_file(b.join("model.safetensors"), &dev).unwrap();
    let mut worst = 0f32;
    for name in wa.names() {
        let (x, y) = (wa.get(&name).unwrap(), wb.get(&name).unwrap());
        let d = (x - y)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        worst = worst.max(d);
    }
    println!("{stage}: worst weight difference {worst:e}");
    assert!(worst < 1e-5, "{stage}: weights differ by {worst}");
}

/// `--resume` reproduces an uninterrupted run of both stages (stopping mid-epoch: 3 steps per
/// epoch), which needs the Adam moments, the step and the seeded streams restored.
#[test]
fn resume_continues_the_exact_trajectory() {
    let dir = temp_dir("resume");
    let (data, cfg) = (dataset(&dir), config_file(&dir));
    resume_equals_uninterrupted("stage1", &dir, &data, &cfg, None, 4, 4);
    // Stage 2 starts from a common stage-1 checkpoint.
    let init = dir.join("init");
    mambatalk_train::run(&args(&line(
        "stage1",
        s(&data),
        s(&cfg),
        s(&init),
        "1e-3",
        "2",
    )))
    .unwrap();
    resume_equals_uninterrupted("stage2", &dir, &data, &cfg, Some(&init), 2, 3);
    let _ = std::fs::remove_dir_all(&dir);
}
