//! Seeded initialisation of every trainable variable of a stream model (candle's CPU RNG
//! cannot be seeded, so the values a `VarMap` draws on creation are redrawn here from
//! [`Rng`] streams derived from the seed and each variable's name: any order, same values).
//!
//! Rules, by name (the reference's: kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:models/utils/layer.py
//! `init_weight`, models/quantizer.py, models/mamba_block.py `_init_weights`; Mamba's own from
//! state-spaces/mamba@95d8aba8a8c75aedcaa6143713b11e745e7cd0d9:mamba_ssm/modules/mamba_simple.py):
//! * part VQ-VAEs and the global-motion autoencoder: conv weights xavier-normal, biases 0,
//!   codebook `U(-1/K, 1/K)`;
//! * generator: PyTorch defaults (Linear and Conv `U(±1/sqrt(fan_in))` for weight and bias,
//!   LayerNorm 1/0, Embedding `N(0, 1)`, attention `in_proj_weight` xavier-uniform with zero
//!   `in_proj_bias` and `out_proj.bias`, `learnable_query` 0); inside the Mamba scans every
//!   Linear bias is 0, `out_proj.weight` / `fc2.weight` are divided by `sqrt(2 n_layer)`,
//!   `dt_proj.weight ~ U(±dt_rank^-0.5)`, `dt_proj.bias = softplus^-1(dt)` with `dt`
//!   log-uniform in `[1e-3, 1e-1]` (floored at 1e-4), `A_log[c, n] = log(n + 1)`, `D = 1`;
//! * the audio encoders' fixed feature statistics `norm.mean` 0 and `norm.std` 1 (the trainer
//!   then sets them from the data).

use std::collections::{BTreeMap, BTreeSet};

use candle_core::{Result, Tensor};
use candle_nn::VarMap;

use super::batch::{Rng, hash_str};

/// Networks initialised with the VQ-VAE rules.
const VQ_NETWORKS: [&str; 5] = ["face", "upper", "hands", "lower", "global"];
/// Module names of the generator's Mamba scans (`MambaScan` / `MambaModel`).
const MAMBA_SCANS: [&str; 5] = [
    "face_scan",
    "body_scan",
    "upper_scan",
    "hands_scan",
    "lower_scan",
];
/// Module names of the generator's embedding tables.
const EMBEDDINGS: [&str; 4] = [
    "text_pre_encoder_face",
    "text_pre_encoder_body",
    "speaker_encoder_face",
    "speaker_encoder_body",
];

#[derive(Clone, Copy, Debug, PartialEq)]
enum Rule {
    Const(f32),
    Uniform(f64),
    Normal(f64),
    /// `log(n + 1)` along the last dimension.
    ALog,
    /// `softplus^-1` of a log-uniform time step.
    DtBias,
}

/// The rule of variable `name` of shape `shape`, given every variable's shape.
fn rule(name: &str, shape: &[usize], shapes: &BTreeMap<String, Vec<usize>>) -> Option<Rule> {
    let (parent, leaf) = name.rsplit_once('.').unwrap_or(("", name));
    let segments: Vec<&str> = name.split('.').collect();
    let net = segments[0];
    let sibling_weight = shapes.get(&format!("{parent}.weight")).map(Vec::as_slice);
    let fan_in = |w: &[usize]| w[1..].iter().product::<usize>().max(1) as f64;
    let scan = if net == "generator" {
        segments.iter().position(|s| MAMBA_SCANS.contains(s))
    } else {
        None
    };

    if parent.ends_with("norm") && leaf == "mean" && shape.len() == 1 {
        return Some(Rule::Const(0.0));
    }
    if parent.ends_with("norm") && leaf == "std" && shape.len() == 1 {
        return Some(Rule::Const(1.0));
    }
    match leaf {
        "A_log" => return Some(Rule::ALog),
        "D" if shape.len() == 1 => return Some(Rule::Const(1.0)),
        "learnable_query" => return Some(Rule::Const(0.0)),
        "in_proj_weight" if shape.len() == 2 => {
            return Some(Rule::Uniform((6.0 / (shape[0] + shape[1]) as f64).sqrt()));
        }
        "in_proj_bias" => return Some(Rule::Const(0.0)),
        _ => {}
    }
    if parent.ends_with("dt_proj") {
        return match leaf {
            "weight" => Some(Rule::Uniform((shape[1] as f64).powf(-0.5))),
            "bias" => Some(Rule::DtBias),
            _ => None,
        };
    }
    if VQ_NETWORKS.contains(&net) {
        return vq_rule(parent, leaf, shape);
    }
    if leaf == "weight" && shape.len() == 2 && EMBEDDINGS.contains(&segments[segments.len() - 2]) {
        return Some(Rule::Normal(1.0));
    }
    match (leaf, shape.len(), sibling_weight.map(<[usize]>::len)) {
        ("weight", 1, _) => Some(Rule::Const(1.0)),
        ("bias", 1, Some(1)) => Some(Rule::Const(0.0)),
        ("bias", 1, Some(_))
            if parent.ends_with("self_attn.out_proj")
                || parent.ends_with("multihead_attn.out_proj") =>
        {
            Some(Rule::Const(0.0))
        }
        // Mamba's depthwise conv is a conv, not a Linear: PyTorch default.
        ("weight" | "bias", _, Some(3)) if parent.ends_with("mixer.conv1d") => {
            sibling_weight.map(|w| Rule::Uniform(1.0 / fan_in(w).sqrt()))
        }
        ("bias", 1, Some(2)) if scan.is_some() => Some(Rule::Const(0.0)),
        ("weight", 2, _)
            if scan.is_some() && (parent.ends_with("out_proj") || parent.ends_with("fc2")) =>
        {
            let n_layer = scan_layers(shapes, &segments[..=scan.unwrap_or(0)].join("."));
            Some(Rule::Uniform(
                1.0 / fan_in(shape).sqrt() / (2.0 * n_layer).sqrt(),
            ))
        }
        ("weight", 2 | 3, _) => Some(Rule::Uniform(1.0 / fan_in(shape).sqrt())),
        ("bias", 1, Some(2 | 3)) => sibling_weight.map(|w| Rule::Uniform(1.0 / fan_in(w).sqrt())),
        _ => None,
    }
}

/// The VQ-VAE rules: codebook `U(-1/K, 1/K)`, conv weights xavier-normal, biases 0.
fn vq_rule(parent: &str, leaf: &str, shape: &[usize]) -> Option<Rule> {
    match (leaf, shape.len()) {
        ("weight", 2) if parent.ends_with("quantizer.embedding") => {
            Some(Rule::Uniform(1.0 / shape[0] as f64))
        }
        ("weight", 3) => Some(Rule::Normal(
            (2.0 / ((shape[0] + shape[1]) * shape[2]) as f64).sqrt(),
        )),
        ("bias", 1) => Some(Rule::Const(0.0)),
        _ => None,
    }
}

/// Number of blocks (at least 1) of the Mamba scan whose variables start with `scan_prefix`.
fn scan_layers(shapes: &BTreeMap<String, Vec<usize>>, scan_prefix: &str) -> f64 {
    let layers: BTreeSet<&str> = shapes
        .keys()
        .filter_map(|k| k.strip_prefix(&format!("{scan_prefix}.layers.")))
        .filter_map(|rest| rest.split('.').next())
        .collect();
    layers.len().max(1) as f64
}

fn draw(rule: Rule, shape: &[usize], rng: &mut Rng) -> Vec<f32> {
    let n: usize = shape.iter().product();
    match rule {
        Rule::Const(c) => vec![c; n],
        Rule::Uniform(b) => (0..n).map(|_| rng.range(-b, b) as f32).collect(),
        Rule::Normal(s) => (0..n).map(|_| (rng.normal() * s) as f32).collect(),
        Rule::ALog => {
            let last = *shape.last().unwrap_or(&1);
            (0..n).map(|i| ((i % last) as f32 + 1.0).ln()).collect()
        }
        Rule::DtBias => (0..n)
            .map(|_| {
                let dt = rng.range(1e-3f64.ln(), 1e-1f64.ln()).exp().max(1e-4);
                (dt + (-(-dt).exp_m1()).ln()) as f32
            })
            .collect(),
    }
}

/// Redraws every variable of `varmap` whose name satisfies `select` from `seed`. Returns how
/// many were set.
///
/// # Errors
/// A variable no rule covers (a new module type: add its rule here).
pub fn init_var_map(varmap: &VarMap, seed: u64, select: impl Fn(&str) -> bool) -> Result<usize> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("poisoned var map".into()))?;
    let shapes: BTreeMap<String, Vec<usize>> = data
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect();
    let mut count = 0;
    for (name, shape) in &shapes {
        if !select(name) {
            continue;
        }
        let r = rule(name, shape, &shapes).ok_or_else(|| {
            candle_core::Error::Msg(format!("no initialisation rule for `{name}` {shape:?}"))
        })?;
        let values = draw(r, shape, &mut Rng::derive(seed, &[hash_str(name)]));
        let var = &data[name];
        var.set(&Tensor::from_vec(values, shape.as_slice(), var.device())?.to_dtype(var.dtype())?)?;
        count += 1;
    }
    Ok(count)
}
