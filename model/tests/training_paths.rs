//! The differentiable (training) formulations equal the inference kernels, and gradients
//! reach every parameter.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use mambatalk_model::mamba::{MambaConfig, MambaMixer, MambaScan, MambaState, MixerMode};
use mambatalk_model::weights::Weights;

fn frozen(varmap: &VarMap) -> Weights {
    let data = varmap.data().lock().expect("var map");
    let map: HashMap<String, Tensor> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().detach()))
        .collect();
    Weights::from_map(map)
}

/// `mean(t²)`, a scalar loss.
fn mean_square(t: &Tensor) -> Tensor {
    t.sqr().expect("sqr").mean_all().expect("mean")
}

/// `mean(t²)` as a number (zero exactly when `t` is).
fn mean_square_value(t: &Tensor) -> f32 {
    mean_square(t).to_scalar::<f32>().expect("scalar")
}

#[test]
fn mamba_mixer_training_path_equals_the_kernels_and_trains_every_parameter() {
    let dev = Device::Cpu;
    let cfg = MambaConfig::new(32);
    let varmap = VarMap::new();
    let trainable = MambaMixer::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev))
        .expect("trainable");
    let fast = frozen(&varmap)
        .build(DType::F32, &dev, |vb| MambaMixer::new(cfg, vb))
        .expect("fast");
    // The mode follows the weights: trainable variables train, a loaded copy infers.
    assert_eq!(trainable.mode(), MixerMode::Training);
    assert_eq!(fast.mode(), MixerMode::Inference);
    let x = Tensor::randn(0f32, 1.0, (2, 24, 32), &dev).expect("x");
    // Whole sequence, and a chunk continuing a state.
    let a = trainable.forward(&x).expect("diff");
    let b = fast.forward(&x).expect("fast");
    let diff = (&a - &b)
        .expect("sub")
        .abs()
        .expect("abs")
        .max_all()
        .expect("max")
        .to_scalar::<f32>()
        .expect("s");
    assert!(diff < 1e-5, "whole: {diff}");
    let (mut s1, mut s2) = (MambaState::zeros(&cfg, 2), MambaState::zeros(&cfg, 2));
    let mut outs = (vec![], vec![]);
    for (start, len) in [(0, 10), (10, 1), (11, 13)] {
        let xc = x.narrow(1, start, len).expect("chunk");
        outs.0.push(
            trainable
                .forward_with_state(&xc, &mut s1)
                .expect("diff chunk"),
        );
        outs.1
            .push(fast.forward_with_state(&xc, &mut s2).expect("fast chunk"));
    }
    let a = Tensor::cat(&outs.0, 1).expect("cat");
    let b = Tensor::cat(&outs.1, 1).expect("cat");
    let diff = (&a - &b)
        .expect("sub")
        .abs()
        .expect("abs")
        .max_all()
        .expect("max")
        .to_scalar::<f32>()
        .expect("s");
    assert!(diff < 1e-5, "chunked: {diff}");
    let sd = (s1.ssm_tensor(&dev).expect("t") - s2.ssm_tensor(&dev).expect("t"))
        .expect("sub")
        .abs()
        .expect("abs")
        .max_all()
        .expect("max")
        .to_scalar::<f32>()
        .expect("s");
    assert!(sd < 1e-5, "states: {sd}");
    // Gradients reach every parameter.
    let grads = mean_square(&trainable.forward(&x).expect("forward"))
        .backward()
        .expect("backward");
    let data = varmap.data().lock().expect("var map");
    for (name, var) in data.iter() {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        assert!(mean_square_value(g) > 0.0, "zero gradient for {name}");
    }
    drop(data);
    // A frozen mixer still passes gradients to a trained network upstream of it.
    let xv = candle_core::Var::from_tensor(&x).expect("var");
    let grads = mean_square(&fast.forward(xv.as_tensor()).expect("forward"))
        .backward()
        .expect("backward");
    let gx = grads.get(xv.as_tensor()).expect("a gradient for the input");
    assert!(
        mean_square_value(gx) > 0.0,
        "zero gradient for the input of a frozen mixer"
    );
}

#[test]
fn mamba_scan_trains_through_layer_norms_and_mlps() {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let scan = MambaScan::new(
        16,
        8,
        2,
        32,
        VarBuilder::from_varmap(&varmap, DType::F32, &dev),
    )
    .expect("scan");
    let x = Tensor::randn(0f32, 1.0, (1, 12, 16), &dev).expect("x");
    let loss = scan
        .forward(&x)
        .expect("forward")
        .sqr()
        .expect("sqr")
        .mean_all()
        .expect("mean");
    let grads = loss.backward().expect("backward");
    let data = varmap.data().lock().expect("var map");
    assert!(!data.is_empty());
    for (name, var) in data.iter() {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        assert!(
            g.abs()
                .expect("abs")
                .sum_all()
                .expect("sum")
                .to_scalar::<f32>()
                .expect("s")
                > 0.0,
            "zero gradient for {name}"
        );
    }
}

/// Central finite differences of `loss` against the analytic gradient on a few elements of
/// every variable (f64 would be exact; in f32 the step is large enough to rise above noise
/// and the tolerance is relative). A variable whose perturbation changes a discrete choice
/// (a VQ code) is skipped by the caller.
fn check_gradients(
    varmap: &VarMap,
    loss: &dyn Fn() -> Tensor,
    skip: &dyn Fn(&str) -> bool,
    elements: usize,
) -> usize {
    let l0 = loss();
    let grads = l0.backward().expect("backward");
    let data = varmap.data().lock().expect("var map").clone();
    let mut checked = 0;
    let mut bad = Vec::new();
    let mut names: Vec<&String> = data.keys().filter(|n| !skip(n)).collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let g = grads
            .get(var.as_tensor())
            .map(|g| {
                g.flatten_all()
                    .expect("flat")
                    .to_vec1::<f32>()
                    .expect("vec")
            })
            .unwrap_or_default();
        let orig = var
            .as_tensor()
            .flatten_all()
            .expect("flat")
            .to_vec1::<f32>()
            .expect("vec");
        let shape = var.as_tensor().shape().clone();
        let n = orig.len();
        let picks = [n / 2, 0, n - 1, n / 3];
        for &i in &picks[..elements.min(4)] {
            let eval = |delta: f32| {
                let mut w = orig.clone();
                w[i] += delta;
                var.set(&Tensor::from_vec(w, &shape, &Device::Cpu).expect("t"))
                    .expect("set");
                loss().to_scalar::<f32>().expect("s") as f64
            };
            let an = g.get(i).copied().unwrap_or(0.0) as f64;
            // Two steps: a large one rises above f32 rounding, a small one rarely crosses a
            // LeakyReLU kink. A wrong gradient (off by a factor or a sign) fails both.
            let fds: Vec<f64> = [1e-2f32, 2.5e-3]
                .iter()
                .map(|&rel| {
                    let h = rel * orig[i].abs().max(1.0);
                    (eval(h) - eval(-h)) / (2.0 * h as f64)
                })
                .collect();
            let ok = fds
                .iter()
                .any(|fd| (fd - an).abs() / fd.abs().max(an.abs()).max(5e-3) < 0.1);
            var.set(&Tensor::from_vec(orig.clone(), &shape, &Device::Cpu).expect("t"))
                .expect("set");
            if !ok {
                bad.push(format!(
                    "{name}[{i}]: analytic {an:e}, finite differences {fds:?}"
                ));
            }
            checked += 1;
        }
    }
    assert!(
        bad.is_empty(),
        "{} of {checked} gradients differ:\n{}",
        bad.len(),
        bad.join("\n")
    );
    checked
}

#[test]
fn stage1_losses_have_correct_gradients() {
    use mambatalk_model::config::ModelConfig;
    use mambatalk_model::rotation::axis_angle_to_rot6d;
    use mambatalk_model::skeleton::Part;
    use mambatalk_model::train::init::init_var_map;
    use mambatalk_model::train::losses::{global_vae_loss, part_vq_loss};
    use mambatalk_model::vq::{Vae, VqVae};

    let dev = Device::Cpu;
    let (b, t) = (2, 16);
    let wave = |n: usize, f: f32, a: f32| {
        (0..n)
            .map(|i| a * (f * i as f32 + 0.3 * (i % 7) as f32).sin())
            .collect::<Vec<f32>>()
    };
    // Smooth rotations of the 13 upper-body joints.
    let rot6d = |phase: f32| {
        let mut rows = Vec::new();
        for k in 0..b * t {
            for j in 0..13 {
                let s = (k as f32 * 0.07 + j as f32 + phase).sin();
                rows.extend_from_slice(&axis_angle_to_rot6d([
                    0.3 * s,
                    0.2 * (j as f32 + phase).cos(),
                    0.1 + 0.05 * s,
                ]));
            }
        }
        Tensor::from_vec(rows, (b, t, 78), &dev).expect("rot6d")
    };
    let gt = rot6d(0.0);

    // The causal part VQ-VAE's decoder (convs, residuals, LeakyReLU) under a smooth loss. The
    // encoder and the codebook only move through the straight-through estimator, which has no
    // finite-difference counterpart.
    let mut cfg = ModelConfig::default_stream().upper;
    cfg.width = 16;
    cfg.codebook = 8;
    let varmap = VarMap::new();
    let vq = VqVae::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).expect("vq");
    init_var_map(&varmap, 7, |_| true).expect("init");
    let mse_loss = || {
        let z = vq.encode(&gt).expect("encode");
        let q = vq.quantizer().forward(&z).expect("quantize");
        let rec = vq.decode_latent(&q.z_q).expect("decode");
        (rec - &gt)
            .expect("d")
            .sqr()
            .expect("s")
            .mean_all()
            .expect("m")
    };
    assert!(check_gradients(&varmap, &mse_loss, &|n| !n.starts_with("decoder."), 4) > 0);

    // The part losses themselves (geodesic angle through 6D Gram-Schmidt, velocity,
    // acceleration), on a reconstruction well away from the ground truth (acos is smooth there).
    let varmap = VarMap::new();
    let rec = varmap
        .get(
            (b, t, 78),
            "rec",
            candle_nn::Init::Const(0.0),
            DType::F32,
            &dev,
        )
        .expect("rec");
    let start = (rot6d(0.8)
        + Tensor::from_vec(wave(b * t * 78, 0.23, 0.05), (b, t, 78), &dev).expect("noise"))
    .expect("start");
    varmap.data().lock().expect("var map")["rec"]
        .set(&start)
        .expect("set");
    let zero = Tensor::zeros((), DType::F32, &dev).expect("zero");
    let loss = || {
        part_vq_loss(Part::Upper, &rec, &gt, &zero)
            .expect("loss")
            .total()
            .expect("total")
    };
    assert!(check_gradients(&varmap, &loss, &|_| false, 4) > 0);

    // The global-motion autoencoder (a deeper causal conv stack) under a smooth loss, and
    // its loss (velocities, integrated positions, contacts) against its input.
    let mut gcfg = ModelConfig::default_stream().global;
    gcfg.width = 16;
    let varmap = VarMap::new();
    let vae = Vae::new(gcfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).expect("vae");
    init_var_map(&varmap, 7, |_| true).expect("init");
    let x = Tensor::from_vec(wave(b * t * 61, 0.37, 0.5), (b, t, 61), &dev).expect("x");
    let target = Tensor::from_vec(wave(b * t * 61, 0.13, 0.3), (b, t, 61), &dev).expect("target");
    let loss = || {
        (vae.forward(&x).expect("vae") - &target)
            .expect("d")
            .sqr()
            .expect("s")
            .mean_all()
            .expect("m")
    };
    assert!(check_gradients(&varmap, &loss, &|_| false, 4) > 0);
    let trans = Tensor::from_vec(wave(b * t * 3, 0.11, 0.1), (b, t, 3), &dev)
        .expect("trans")
        .cumsum(1)
        .expect("cumsum");
    let contacts = Tensor::from_vec(wave(b * t * 4, 0.9, 1.0), (b, t, 4), &dev)
        .expect("contacts")
        .ge(0.0)
        .expect("ge")
        .to_dtype(DType::F32)
        .expect("f32");
    let varmap = VarMap::new();
    let out = varmap
        .get(
            (b, t, 61),
            "out",
            candle_nn::Init::Const(0.0),
            DType::F32,
            &dev,
        )
        .expect("out");
    varmap.data().lock().expect("var map")["out"]
        .set(&Tensor::from_vec(wave(b * t * 61, 0.29, 0.7), (b, t, 61), &dev).expect("start"))
        .expect("set");
    let loss = || {
        global_vae_loss(&out, &trans, &contacts)
            .expect("loss")
            .total()
            .expect("total")
    };
    assert!(check_gradients(&varmap, &loss, &|_| false, 4) > 0);
}

#[test]
fn stage2_generator_has_correct_gradients() {
    use mambatalk_model::generator::{Generator, GeneratorInput};
    use mambatalk_model::train::batch::seed_mask;
    use mambatalk_model::train::init::init_var_map;
    use mambatalk_model::train::losses::{PartTargets, generator_pass};
    use mambatalk_model::train::small_stream_config;

    let dev = Device::Cpu;
    let (b, t) = (2, 8);
    let wave = |n: usize, f: f32, a: f32| {
        (0..n)
            .map(|i| a * (f * i as f32 + 0.3 * (i % 7) as f32).sin())
            .collect::<Vec<f32>>()
    };
    let cfg = small_stream_config(16, 8).generator;
    let lookahead = cfg.stream.as_ref().map_or(0, |s| s.audio_lookahead);
    let dims = cfg.stream.as_ref().map_or(42, |s| s.front_end.dims());
    let varmap = VarMap::new();
    let generator =
        Generator::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).expect("generator");
    init_var_map(&varmap, 11, |_| true).expect("init");
    let audio = Tensor::from_vec(
        wave(b * (t + lookahead) * dims, 0.41, 1.0),
        (b, t + lookahead, dims),
        &dev,
    )
    .expect("audio");
    let words = Tensor::zeros((b, t), DType::U32, &dev).expect("words");
    let speakers = Tensor::zeros((b, t), DType::U32, &dev).expect("speakers");
    let motion = Tensor::from_vec(wave(b * t * 337, 0.17, 0.5), (b, t, 337), &dev).expect("motion");
    let mask = seed_mask(b, t, 4, &dev).expect("mask");
    let target = |k: u32| PartTargets {
        index: Tensor::from_vec(
            (0..(b * t) as u32).map(|i| (i * 5 + k) % 8).collect(),
            (b, t),
            &dev,
        )
        .expect("index"),
        latent: Tensor::from_vec(wave(b * t * 8, 0.3 + k as f32 * 0.1, 0.5), (b, t, 8), &dev)
            .expect("latent"),
    };
    let targets = [target(0), target(1), target(2), target(3)];
    let loss = || {
        let input = GeneratorInput {
            audio: &audio,
            words: &words,
            speakers: &speakers,
            motion: &motion,
            mask: &mask,
        };
        let out = generator.forward(&input).expect("forward");
        generator_pass(&out, &targets, 3.0, [1.0; 4])
            .expect("loss")
            .total()
            .expect("total")
    };
    // Audio feature statistics are fixed, not trained.
    assert!(
        check_gradients(
            &varmap,
            &loss,
            &|n| n.ends_with(".norm.mean") || n.ends_with(".norm.std"),
            1
        ) > 0
    );
}
