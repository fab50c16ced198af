//! Every trainable parameter receives a gradient: each VQ network's from the stage-1 loss,
//! the generator's from the stage-2 loss. The only exceptions are parameters the stream
//! architecture never uses (checked to receive none):
//! * `generator.global_scan.face_q_self_attn.*`: the reference computes this layer and
//!   discards its output (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:models/mambatalk.py#L44, `GlobalScan.forward`); it is loaded for checkpoint compatibility only;
//! * `generator.audio_pre_encoder_{face,body}.norm.{mean,std}`: fixed feature statistics set
//!   from the data, not trained (the optimiser excludes them).
#![allow(clippy::unwrap_used)]

mod common;

use candle_core::Device;
use candle_core::backprop::GradStore;
use candle_nn::VarMap;
use common::*;
use mambatalk_model::train::batch::{Batch, Rng, WindowRef};
use mambatalk_model::train::{
    Stage1Options, Stage2Options, part_targets, stage1_loss, stage2_loss,
};

fn unused(name: &str) -> bool {
    name.starts_with("generator.global_scan.face_q_self_attn.")
        || name.ends_with(".norm.mean")
        || name.ends_with(".norm.std")
}

/// Names under `prefixes` with no or an all-zero gradient.
fn without_gradient(varmap: &VarMap, grads: &GradStore, prefixes: &[&str]) -> Vec<String> {
    let data = varmap.data().lock().unwrap();
    let mut out: Vec<String> = data
        .iter()
        .filter(|(n, _)| prefixes.iter().any(|p| n.starts_with(p)))
        .filter(|(_, v)| {
            grads.get(v.as_tensor()).is_none_or(|g| {
                g.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    == 0.0
            })
        })
        .map(|(n, _)| n.clone())
        .collect();
    out.sort();
    out
}

#[test]
fn every_used_parameter_gets_a_gradient() {
    let dir = temp_dir("gradients");
    let root = dataset(&dir);
    let dev = Device::Cpu;
    let (varmap, model, nets) = seeded_nets(3);
    let clip = sample_clip(&root, 300);
    let windows = [
        WindowRef { clip: 0, start: 30 },
        WindowRef {
            clip: 0,
            start: 200,
        },
    ];
    let batch = Batch::new(&[clip], &windows, 40, 3, &[0.0; 42], &dev).unwrap();

    let out = stage1_loss(&nets, &batch, &Stage1Options::default()).unwrap();
    let grads = out.terms.total().unwrap().backward().unwrap();
    let missing = without_gradient(
        &varmap,
        &grads,
        &["face.", "upper.", "hands.", "lower.", "global."],
    );
    assert!(missing.is_empty(), "stage 1: no gradient for {missing:?}");

    let targets = part_targets(&nets, &batch).unwrap();
    let terms = stage2_loss(
        model.generator(),
        &targets,
        &batch,
        &Stage2Options {
            mask_ratio: 0.3,
            ..Default::default()
        },
        &mut Rng::new(1),
    )
    .unwrap();
    let grads = terms.total().unwrap().backward().unwrap();
    let missing = without_gradient(&varmap, &grads, &["generator."]);
    let unexpected: Vec<&String> = missing.iter().filter(|n| !unused(n)).collect();
    assert!(
        unexpected.is_empty(),
        "stage 2: no gradient for {unexpected:?}"
    );
    // The exceptions really are unused, and stage 2 leaves the frozen VQ networks alone.
    let expected: Vec<String> = {
        let data = varmap.data().lock().unwrap();
        let mut v: Vec<String> = data
            .keys()
            .filter(|n| n.starts_with("generator.") && unused(n))
            .cloned()
            .collect();
        v.sort();
        v
    };
    assert_eq!(missing, expected);
    println!(
        "stage 2: {} generator tensors without gradient (unused by the architecture): {expected:?}",
        expected.len()
    );
    let vq_missing = without_gradient(
        &varmap,
        &grads,
        &["face.", "upper.", "hands.", "lower.", "global."],
    );
    let vq_total = varmap
        .data()
        .lock()
        .unwrap()
        .keys()
        .filter(|n| !n.starts_with("generator."))
        .count();
    assert_eq!(
        vq_missing.len(),
        vq_total,
        "stage 2 must not train the VQ networks"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
