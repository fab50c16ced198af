//! Adam (PyTorch's `torch.optim.Adam`, no weight decay) with saveable moments, and global
//! gradient-norm clipping (`clip_grad_norm_`). candle's `AdamW` keeps its moments private,
//! so a resumed run would restart them; this one saves and restores them exactly.
//!
//! Update per variable with a gradient `g` at step `t` (counted from 1):
//! `m = b1 m + (1 - b1) g`, `v = b2 v + (1 - b2) g^2`,
//! `p -= lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)`.
//! A variable without a gradient in a step keeps its value and moments (PyTorch skips it
//! too); the step count `t` is the optimiser's.

use std::collections::HashMap;
use std::path::Path;

use candle_core::backprop::GradStore;
use candle_core::{DType, Device, Result, Tensor, Var};
use candle_nn::VarMap;
use rayon::prelude::*;

/// Adam hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AdamConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
}

impl Default for AdamConfig {
    /// The reference's stage-2 settings: lr 2.5e-4, betas (0.5, 0.999), eps 1e-8.
    fn default() -> Self {
        Self {
            lr: 2.5e-4,
            beta1: 0.5,
            beta2: 0.999,
            eps: 1e-8,
        }
    }
}

/// Adam over a named set of variables.
#[derive(Debug)]
pub struct Adam {
    cfg: AdamConfig,
    /// `(name, variable, first moment, second moment)`, sorted by name; the moments are the
    /// variable's elements in order, f32.
    slots: Vec<(String, Var, Vec<f32>, Vec<f32>)>,
    step: u64,
}

/// Name of the step-count tensor in a saved optimiser.
pub const STEP_KEY: &str = "adam.step";

impl Adam {
    /// Zero moments for `vars` (any order; kept sorted by name).
    pub fn new(vars: Vec<(String, Var)>, cfg: AdamConfig) -> Result<Self> {
        let mut slots = vars
            .into_iter()
            .map(|(n, v)| {
                let z = vec![0f32; v.elem_count()];
                Ok((n, v, z.clone(), z))
            })
            .collect::<Result<Vec<_>>>()?;
        slots.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Self {
            cfg,
            slots,
            step: 0,
        })
    }

    /// Over the variables of `varmap` whose names satisfy `select`.
    pub fn from_var_map(
        varmap: &VarMap,
        select: impl Fn(&str) -> bool,
        cfg: AdamConfig,
    ) -> Result<Self> {
        let vars = {
            let data = varmap
                .data()
                .lock()
                .map_err(|_| candle_core::Error::Msg("poisoned var map".into()))?;
            data.iter()
                .filter(|(n, _)| select(n))
                .map(|(n, v)| (n.clone(), v.clone()))
                .collect::<Vec<_>>()
        };
        Self::new(vars, cfg)
    }

    /// Hyper-parameters.
    pub fn config(&self) -> &AdamConfig {
        &self.cfg
    }

    /// Changes the learning rate (e.g. for a schedule).
    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// Steps taken.
    pub fn steps(&self) -> u64 {
        self.step
    }

    /// The optimised variables, sorted by name.
    pub fn vars(&self) -> impl Iterator<Item = (&str, &Var)> {
        self.slots.iter().map(|(n, v, _, _)| (n.as_str(), v))
    }

    /// One update from `grads`: one pass over each variable's elements (the variables in
    /// parallel on rayon's pool), in f32.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let AdamConfig {
            lr,
            beta1: b1,
            beta2: b2,
            eps,
        } = self.cfg;
        let t = self.step as i32;
        let step_size = (lr / (1.0 - b1.powi(t))) as f32;
        let bc2_sqrt = (1.0 - b2.powi(t)).sqrt() as f32;
        let (b1f, b2f, epsf) = (b1 as f32, b2 as f32, eps as f32);
        let (c1, c2) = ((1.0 - b1) as f32, (1.0 - b2) as f32);
        let results: Vec<Result<()>> = self
            .slots
            .par_iter_mut()
            .map(|(_, var, m, v)| {
                let Some(g) = grads.get(var.as_tensor()) else {
                    return Ok(());
                };
                let g = g.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
                let mut p = var
                    .as_tensor()
                    .to_dtype(DType::F32)?
                    .flatten_all()?
                    .to_vec1::<f32>()?;
                if g.len() != p.len() || m.len() != p.len() {
                    candle_core::bail!("adam: a gradient of {} values for {}", g.len(), p.len());
                }
                for (((p, m), v), g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(&g) {
                    *m = *m * b1f + g * c1;
                    *v = *v * b2f + g * g * c2;
                    let denom = v.sqrt() / bc2_sqrt + epsf;
                    *p -= *m / denom * step_size;
                }
                let new = Tensor::from_vec(p, var.shape(), var.device())?.to_dtype(var.dtype())?;
                var.set(&new)
            })
            .collect();
        results.into_iter().collect()
    }

    /// Saves the moments (`adam.m.<name>`, `adam.v.<name>`) and the step count
    /// ([`STEP_KEY`], an i64 scalar tensor of shape `[1]`) as safetensors.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<()> {
        let mut map: HashMap<String, Tensor> = HashMap::new();
        for (name, var, m, v) in &self.slots {
            let t = |x: &Vec<f32>| Tensor::from_slice(x, var.shape(), var.device());
            map.insert(format!("adam.m.{name}"), t(m)?);
            map.insert(format!("adam.v.{name}"), t(v)?);
        }
        let dev = self
            .slots
            .first()
            .map_or(Device::Cpu, |s| s.1.device().clone());
        map.insert(STEP_KEY.into(), Tensor::new(&[self.step as i64], &dev)?);
        candle_core::safetensors::save(&map, path)
    }

    /// Restores what [`Self::save`] wrote: every variable's moments must be present with its
    /// shape; extra entries are an error too (a different variable set).
    pub fn load(&mut self, path: impl AsRef<Path>) -> Result<()> {
        let dev = self
            .slots
            .first()
            .map_or(Device::Cpu, |s| s.1.device().clone());
        let map = candle_core::safetensors::load(path.as_ref(), &dev)?;
        let step = map.get(STEP_KEY).ok_or_else(|| {
            candle_core::Error::Msg(format!("{}: no `{STEP_KEY}`", path.as_ref().display()))
        })?;
        let step = step
            .flatten_all()?
            .to_vec1::<i64>()?
            .first()
            .copied()
            .unwrap_or(0);
        if map.len() != 2 * self.slots.len() + 1 {
            candle_core::bail!(
                "{}: {} moment tensors for {} variables",
                path.as_ref().display(),
                map.len() - 1,
                self.slots.len()
            );
        }
        for (name, var, m, v) in self.slots.iter_mut() {
            for (key, slot) in [
                (format!("adam.m.{name}"), &mut *m),
                (format!("adam.v.{name}"), &mut *v),
            ] {
                let t = map.get(&key).ok_or_else(|| {
                    candle_core::Error::Msg(format!("{}: missing `{key}`", path.as_ref().display()))
                })?;
                if t.shape() != var.shape() {
                    candle_core::bail!(
                        "{}: `{key}` has shape {:?}, the variable {:?}",
                        path.as_ref().display(),
                        t.shape(),
                        var.shape()
                    );
                }
                *slot = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            }
        }
        self.step = step.max(0) as u64;
        Ok(())
    }
}

/// The global L2 norm of the gradients of `vars`; when it exceeds `max_norm` every gradient
/// is scaled by `max_norm / (norm + 1e-6)` (PyTorch's `clip_grad_norm_`). Returns the norm
/// before clipping.
pub fn clip_grad_norm<'a>(
    grads: &mut GradStore,
    vars: impl IntoIterator<Item = &'a Var> + Clone,
    max_norm: f64,
) -> Result<f64> {
    // Each gradient's sum of squares in f64 (in parallel), summed in variable order.
    let present: Vec<&Tensor> = vars
        .clone()
        .into_iter()
        .filter_map(|v| grads.get(v.as_tensor()))
        .collect();
    let sums: Vec<Result<f64>> = present
        .par_iter()
        .map(|g| {
            let g = g.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            Ok(g.iter().map(|&x| x as f64 * x as f64).sum::<f64>())
        })
        .collect();
    let mut sq = 0f64;
    for s in sums {
        sq += s?;
    }
    let norm = sq.sqrt();
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        for v in vars {
            if let Some(g) = grads.remove(v.as_tensor()) {
                grads.insert(v.as_tensor(), (g * coef)?);
            }
        }
    }
    Ok(norm)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// One variable `x`, loss `sum(x^2)`: Adam's first step moves every element by `lr`
    /// (bias-corrected `m / sqrt(v) = sign(g)`).
    #[test]
    fn first_step_moves_by_lr_and_state_round_trips() {
        let dev = Device::Cpu;
        let x = Var::new(&[1f32, -2.0, 3.0], &dev).unwrap();
        let mut opt = Adam::new(
            vec![("x".into(), x.clone())],
            AdamConfig {
                lr: 0.1,
                ..Default::default()
            },
        )
        .unwrap();
        let grads = x
            .as_tensor()
            .sqr()
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        opt.step(&grads).unwrap();
        let v = x.as_tensor().to_vec1::<f32>().unwrap();
        for (a, b) in v.iter().zip([0.9f32, -1.9, 2.9]) {
            assert!((a - b).abs() < 1e-5, "{v:?}");
        }
        let dir = std::env::temp_dir().join(format!("mambatalk-adam-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("opt.safetensors");
        opt.save(&path).unwrap();
        // Continue two ways: the original, and a fresh optimiser loaded from the file.
        let y = Var::new(v.as_slice(), &dev).unwrap();
        let mut opt2 = Adam::new(vec![("x".into(), y.clone())], *opt.config()).unwrap();
        opt2.load(&path).unwrap();
        assert_eq!(opt2.steps(), 1);
        for _ in 0..3 {
            let g1 = x
                .as_tensor()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            opt.step(&g1).unwrap();
            let g2 = y
                .as_tensor()
                .sqr()
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            opt2.step(&g2).unwrap();
        }
        assert_eq!(
            x.as_tensor().to_vec1::<f32>().unwrap(),
            y.as_tensor().to_vec1::<f32>().unwrap()
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn clipping_scales_to_the_max_norm() {
        let dev = Device::Cpu;
        let a = Var::new(&[3f32], &dev).unwrap();
        let b = Var::new(&[4f32], &dev).unwrap();
        // d/da (a^2/2) = 3, d/db = 4: norm 5.
        let loss = ((a.as_tensor().sqr().unwrap() + b.as_tensor().sqr().unwrap()).unwrap() * 0.5)
            .unwrap()
            .sum_all()
            .unwrap();
        let mut grads = loss.backward().unwrap();
        let norm = clip_grad_norm(&mut grads, [&a, &b], 1.0).unwrap();
        assert!((norm - 5.0).abs() < 1e-6);
        let ga = grads.get(a.as_tensor()).unwrap().to_vec1::<f32>().unwrap()[0];
        let gb = grads.get(b.as_tensor()).unwrap().to_vec1::<f32>().unwrap()[0];
        assert!(((ga * ga + gb * gb).sqrt() - 1.0).abs() < 1e-5);
    }
}
