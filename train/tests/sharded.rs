//! Data-parallel steps (`--workers`): the shards' summed gradients equal the full batch's, for
//! both stages (stage 2 with a masked pass, whose mask is drawn for the whole batch and cut per
//! shard), and a few-step training run follows the one-worker trajectory (the unsharded
//! step, the code path of one worker) within float noise.
#![allow(clippy::unwrap_used)]

mod common;

use std::ops::Range;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use candle_nn::VarMap;
use common::*;
use mambatalk_model::stream::session::StreamModel;
use mambatalk_model::train::batch::{Batch, Rng, WindowRef};
use mambatalk_model::train::losses::LossTerms;
use mambatalk_model::train::parallel::{shard_ranges, sharded_step};
use mambatalk_model::train::{
    Stage1Options, Stage2Options, VqNets, part_targets, stage1_loss, stage2_loss_masked,
    stage2_mask,
};

/// The largest `|a - b| / |a|` (L2 norms of one variable's gradient) over every variable with
/// a gradient; both stores must hold the same variables.
fn worst_relative(vars: &[(String, Var)], a: &GradStore, b: &GradStore) -> (f32, String) {
    let norm = |t: &Tensor| {
        t.sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
            .sqrt()
    };
    let mut worst = (0f32, String::new());
    for (name, v) in vars {
        match (a.get(v.as_tensor()), b.get(v.as_tensor())) {
            (None, None) => {}
            (Some(x), Some(y)) => {
                let d = norm(&(x - y).unwrap()) / norm(x).max(1e-12);
                if d > worst.0 {
                    worst = (d, name.clone());
                }
            }
            _ => panic!("{name}: a gradient on one side only"),
        }
    }
    worst
}

/// Five windows of the sample take (uneven shards for two and three workers).
fn setup(dir: &Path) -> (VarMap, StreamModel, VqNets, Batch) {
    let root = dataset(dir);
    let dev = Device::Cpu;
    let (varmap, model, nets) = seeded_nets(11);
    let clip = sample_clip(&root, 400);
    let windows: Vec<WindowRef> = [10, 60, 130, 200, 310]
        .into_iter()
        .map(|start| WindowRef { clip: 0, start })
        .collect();
    let batch = Batch::new(&[clip], &windows, 48, 3, &[0.0; 42], &dev).unwrap();
    (varmap, model, nets, batch)
}

fn vars_under(varmap: &VarMap, prefixes: &[&str]) -> Vec<(String, Var)> {
    let data = varmap.data().lock().unwrap();
    let mut v: Vec<(String, Var)> = data
        .iter()
        .filter(|(n, _)| prefixes.iter().any(|p| n.starts_with(p)))
        .map(|(n, v)| (n.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Runs `loss_fn` unsharded and with 2 and 3 workers; the losses and terms must agree to
/// 1e-5 and every variable's gradient to 1e-3 of its norm (the shards only reorder float sums:
/// measured 1e-6 with two workers; three, with a one-window shard, reach 4e-4 on the hands
/// encoder of stage 1, whose geodesic and commitment terms amplify rounding; a wrong shard
/// weight or a lost shard is off by 20 % or more).
fn check<F>(what: &str, batch: &Batch, vars: &[(String, Var)], loss_fn: F)
where
    F: Fn(&Batch, Range<usize>) -> candle_core::Result<LossTerms> + Sync,
{
    let plain: Vec<Var> = vars.iter().map(|(_, v)| v.clone()).collect();
    let full = sharded_step(batch, 1, &plain, &loss_fn).unwrap();
    // One worker is the plain unsharded step: the loss's own backward.
    let direct = loss_fn(batch, 0..batch.len()).unwrap().total().unwrap();
    assert_eq!(direct.to_scalar::<f32>().unwrap(), full.loss, "{what}");
    assert!(full.grads.get(plain[0].as_tensor()).is_some(), "{what}");
    for workers in [2, 3] {
        let sharded = sharded_step(batch, workers, &plain, &loss_fn).unwrap();
        let rel = (sharded.loss - full.loss).abs() / full.loss.abs();
        println!(
            "{what}, {workers} workers: loss {} vs {} (relative {rel:e})",
            sharded.loss, full.loss
        );
        assert!(rel < 1e-5, "{what}, {workers} workers: loss");
        assert_eq!(sharded.terms.len(), full.terms.len());
        for ((n, a), (m, b)) in sharded.terms.iter().zip(&full.terms) {
            assert_eq!(n, m);
            assert!(
                (a - b).abs() <= 1e-5 * b.abs().max(1e-3),
                "{what}, {workers} workers: term {n} {a} vs {b}"
            );
        }
        let (worst, name) = worst_relative(vars, &sharded.grads, &full.grads);
        println!(
            "{what}, {workers} workers: worst relative gradient difference {worst:e} ({name})"
        );
        assert!(
            worst < 1e-3,
            "{what}, {workers} workers: {name} differs by {worst}"
        );
    }
}

#[test]
fn shards_cover_the_batch() {
    assert_eq!(shard_ranges(8, 2), vec![0..4, 4..8]);
    assert_eq!(shard_ranges(5, 3), vec![0..2, 2..4, 4..5]);
    assert_eq!(shard_ranges(2, 4), vec![0..1, 1..2]);
    assert_eq!(shard_ranges(7, 1), vec![0..7]);
    assert_eq!(shard_ranges(7, 0), vec![0..7]);
}

#[test]
fn sharded_gradients_equal_the_full_batch_gradients() {
    let dir = temp_dir("sharded-gradients");
    let (varmap, model, nets, batch) = setup(&dir);
    let vq = vars_under(&varmap, &["face.", "upper.", "hands.", "lower.", "global."]);
    check("stage 1", &batch, &vq, |shard, _| {
        Ok(stage1_loss(&nets, shard, &Stage1Options::default())?.terms)
    });
    // Stage 2 with both passes: the masked pass's mask is the whole batch's, cut per shard.
    let opts = Stage2Options {
        mask_ratio: 0.3,
        ..Default::default()
    };
    let mask = stage2_mask(
        batch.len(),
        batch.frames(),
        &opts,
        &mut Rng::new(5),
        &Device::Cpu,
    )
    .unwrap();
    let mask = mask.unwrap();
    let generator = vars_under(&varmap, &["generator."]);
    check("stage 2", &batch, &generator, |shard, range| {
        let targets = part_targets(&nets, shard)?;
        let m = mask.narrow(0, range.start, range.len())?.contiguous()?;
        stage2_loss_masked(model.generator(), &targets, shard, &opts, Some(&m))
    });
    let _ = std::fs::remove_dir_all(&dir);
}

/// Losses of a short run with `workers` data-parallel workers.
fn run_losses(stage: &str, dir: &Path, init: Option<&Path>, workers: usize) -> Vec<f32> {
    let (data, cfg) = (dir.join("beat2"), dir.join("config.json"));
    let out = dir.join(format!("{stage}-{workers}"));
    std::fs::create_dir_all(&out).unwrap();
    if let Some(src) = init {
        for f in ["model.safetensors", "model.safetensors.json"] {
            std::fs::copy(src.join(f), out.join(f)).unwrap();
        }
    }
    let w = workers.to_string();
    let line = [
        stage,
        "--data",
        data.to_str().unwrap(),
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--max-seconds",
        "14",
        "--val-seconds",
        "4",
        "--window",
        "64",
        "--stride",
        "16",
        "--batch",
        "5",
        "--epochs",
        "100",
        "--max-steps",
        "4",
        "--lr",
        "1e-3",
        "--seed",
        "7",
        "--masked-weight",
        "2",
        "--workers",
        &w,
        "--quiet",
    ];
    let summary = mambatalk_train::run(&args(&line)).unwrap();
    summary.stages[0].losses.clone()
}

/// A four-step run of each stage with two workers follows the one-worker (unsharded)
/// trajectory within float noise.
#[test]
fn two_workers_follow_the_one_worker_trajectory() {
    let dir = temp_dir("sharded-trajectory");
    dataset(&dir);
    config_file(&dir);
    let one = run_losses("stage1", &dir, None, 1);
    let two = run_losses("stage1", &dir, None, 2);
    println!("stage 1: one worker {one:?}\nstage 1: two workers {two:?}");
    assert_eq!(one.len(), 4);
    for (i, (a, b)) in one.iter().zip(&two).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4 * a.abs(),
            "stage 1 step {i}: {a} vs {b}"
        );
    }
    let init = dir.join("stage1-1");
    let one = run_losses("stage2", &dir, Some(&init), 1);
    let two = run_losses("stage2", &dir, Some(&init), 2);
    println!("stage 2: one worker {one:?}\nstage 2: two workers {two:?}");
    assert_eq!(one.len(), 4);
    for (i, (a, b)) in one.iter().zip(&two).enumerate() {
        assert!(
            (a - b).abs() <= 1e-4 * a.abs(),
            "stage 2 step {i}: {a} vs {b}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
