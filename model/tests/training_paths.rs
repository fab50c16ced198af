//! The differentiable (training) formulations equal the inference kernels, and gradients
//! reach every parameter.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use mambatalk_model::mamba::{MambaConfig, MambaMixer, MambaScan, MambaState};
use mambatalk_model::weights::Weights;

fn frozen(varmap: &VarMap) -> Weights {
    let data = varmap.data().lock().expect("var map");
    let map: HashMap<String, Tensor> = data.iter().map(|(k, v)| (k.clone(), v.as_tensor().detach())).collect();
    Weights::from_map(map)
}

#[test]
fn mamba_mixer_training_path_equals_the_kernels_and_trains_every_parameter() {
    let dev = Device::Cpu;
    let cfg = MambaConfig::new(32);
    let varmap = VarMap::new();
    let trainable = MambaMixer::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).expect("trainable");
    let fast = frozen(&varmap).build(DType::F32, &dev, |vb| MambaMixer::new(cfg, vb)).expect("fast");
    let x = Tensor::randn(0f32, 1.0, (2, 24, 32), &dev).expect("x");
    // Whole sequence, and a chunk continuing a state.
    let a = trainable.forward(&x).expect("diff");
    let b = fast.forward(&x).expect("fast");
    let diff = (&a - &b).expect("sub").abs().expect("abs").max_all().expect("max").to_scalar::<f32>().expect("s");
    assert!(diff < 1e-5, "whole: {diff}");
    let (mut s1, mut s2) = (MambaState::zeros(&cfg, 2), MambaState::zeros(&cfg, 2));
    let mut outs = (vec![], vec![]);
    for (start, len) in [(0, 10), (10, 1), (11, 13)] {
        let xc = x.narrow(1, start, len).expect("chunk");
        outs.0.push(trainable.forward_with_state(&xc, &mut s1).expect("diff chunk"));
        outs.1.push(fast.forward_with_state(&xc, &mut s2).expect("fast chunk"));
    }
    let a = Tensor::cat(&outs.0, 1).expect("cat");
    let b = Tensor::cat(&outs.1, 1).expect("cat");
    let diff = (&a - &b).expect("sub").abs().expect("abs").max_all().expect("max").to_scalar::<f32>().expect("s");
    assert!(diff < 1e-5, "chunked: {diff}");
    let sd = (s1.ssm_tensor(&dev).expect("t") - s2.ssm_tensor(&dev).expect("t")).expect("sub").abs().expect("abs").max_all().expect("max").to_scalar::<f32>().expect("s");
    assert!(sd < 1e-5, "states: {sd}");
    // Gradients reach every parameter.
    let loss = trainable.forward(&x).expect("forward").sqr().expect("sqr").mean_all().expect("mean");
    let grads = loss.backward().expect("backward");
    let data = varmap.data().lock().expect("var map");
    for (name, var) in data.iter() {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        let norm = g.sqr().expect("sqr").sum_all().expect("sum").to_scalar::<f32>().expect("s");
        assert!(norm > 0.0, "zero gradient for {name}");
    }
}

#[test]
fn mamba_scan_trains_through_layer_norms_and_mlps() {
    let dev = Device::Cpu;
    let varmap = VarMap::new();
    let scan = MambaScan::new(16, 8, 2, 32, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).expect("scan");
    let x = Tensor::randn(0f32, 1.0, (1, 12, 16), &dev).expect("x");
    let loss = scan.forward(&x).expect("forward").sqr().expect("sqr").mean_all().expect("mean");
    let grads = loss.backward().expect("backward");
    let data = varmap.data().lock().expect("var map");
    assert!(!data.is_empty());
    for (name, var) in data.iter() {
        let g = grads.get(var.as_tensor()).unwrap_or_else(|| panic!("no gradient for {name}"));
        assert!(g.abs().expect("abs").sum_all().expect("sum").to_scalar::<f32>().expect("s") > 0.0, "zero gradient for {name}");
    }
}
