//! The output directory: checkpoint files, `state.json`, the step history, building the
//! networks on a var map, loading weights into it, and `export` to the server's model file.

use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use mambatalk_model::config::ModelConfig;
use mambatalk_model::stream::session::StreamModel;
use mambatalk_model::train::VqNets;
use mambatalk_model::train::optim::Adam;
use serde::{Deserialize, Serialize};

use crate::args::ExportArgs;

pub(crate) const MODEL_FILE: &str = "model.safetensors";
pub(crate) const OPTIMIZER_FILE: &str = "optimizer.safetensors";
pub(crate) const STATE_FILE: &str = "state.json";
pub(crate) const HISTORY_FILE: &str = "history.jsonl";

/// `state.json`: where a run stands.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct State {
    /// 1 or 2.
    pub stage: u8,
    /// Steps of this stage done.
    pub step: usize,
    /// Epochs of this stage started (`step / steps_per_epoch`).
    pub epoch: usize,
    pub seed: u64,
    pub batch: usize,
    pub window: usize,
    pub stride: usize,
    /// Last validation loss.
    pub val_loss: Option<f64>,
}

/// Variables no optimiser touches: the audio encoders' fixed feature statistics.
pub(crate) fn is_fixed(name: &str) -> bool {
    name.ends_with(".norm.mean") || name.ends_with(".norm.std")
}

pub(crate) fn stage_vars(stage: u8, name: &str) -> bool {
    if is_fixed(name) {
        return false;
    }
    match stage {
        1 => ["face.", "upper.", "hands.", "lower.", "global."]
            .iter()
            .any(|p| name.starts_with(p)),
        _ => name.starts_with("generator."),
    }
}

/// The networks built on a var map.
pub(crate) struct Nets {
    pub(crate) model: StreamModel,
    pub(crate) vq: VqNets,
}

pub(crate) fn build(cfg: &ModelConfig, varmap: &VarMap, dev: &Device) -> Result<Nets> {
    let vb = VarBuilder::from_varmap(varmap, DType::F32, dev);
    let model = StreamModel::from_var_builder(cfg.clone(), vb.clone())?;
    let vq = VqNets::new(cfg, vb)?;
    Ok(Nets { model, vq })
}

/// Sets every variable of `varmap` from a safetensors file of any float dtype (strict: a
/// missing or extra tensor, or a shape mismatch, is an error).
pub(crate) fn load_into(varmap: &VarMap, path: &Path) -> Result<()> {
    set_vars(varmap, path, |_| true, true)
}

/// Sets every stage-1 variable (the part VQ-VAEs and the global-motion autoencoder) of
/// `varmap` from the model file `path` (any float dtype; shapes must match).
pub(crate) fn copy_stage1(varmap: &VarMap, path: &Path) -> Result<()> {
    set_vars(varmap, path, |n| stage_vars(1, n), false)
}

/// Sets the variables of `varmap` that `select` names from the tensors of `path` (each must
/// be there with its shape); `strict` also refuses tensors the var map does not have.
pub(crate) fn set_vars(
    varmap: &VarMap,
    path: &Path,
    select: impl Fn(&str) -> bool,
    strict: bool,
) -> Result<()> {
    let tensors = candle_core::safetensors::load(path, &Device::Cpu)
        .with_context(|| format!("loading {}", path.display()))?;
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
    for (name, var) in data.iter().filter(|(n, _)| select(n)) {
        let t = tensors
            .get(name)
            .with_context(|| format!("{}: no tensor `{name}`", path.display()))?;
        var.set(&t.to_dtype(var.dtype())?)
            .with_context(|| format!("{}: tensor `{name}`", path.display()))?;
    }
    if strict && let Some(extra) = tensors.keys().find(|k| !data.contains_key(*k)) {
        bail!("{}: unexpected tensor `{extra}`", path.display());
    }
    Ok(())
}

/// Writes the checkpoint's networks (every tensor the stream model loads) in f16 or f32
/// and its config beside them, after checking that the model builds from the result.
pub fn export(args: &ExportArgs) -> Result<u64> {
    let src = args.out.join(MODEL_FILE);
    let mut cfg = ModelConfig::read_sidecar(&src)?;
    if let Some(a) = args.smoothing {
        if !(0.0..1.0).contains(&a) {
            bail!("--smoothing {a} must be within 0..1");
        }
        match cfg.generator.stream.as_mut() {
            Some(s) => s.smoothing = a,
            None => bail!("--smoothing needs a stream model"),
        }
    }
    let tensors = candle_core::safetensors::load(&src, &Device::Cpu)
        .with_context(|| format!("loading {}", src.display()))?;
    let dtype = if args.f32 { DType::F32 } else { DType::F16 };
    let converted: std::collections::HashMap<String, Tensor> = tensors
        .into_iter()
        .map(|(k, v)| Ok((k, v.to_dtype(dtype)?)))
        .collect::<Result<_>>()?;
    if let Some(dir) = args.to.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    candle_core::safetensors::save(&converted, &args.to)?;
    std::fs::write(
        ModelConfig::sidecar_path(&args.to),
        serde_json::to_string_pretty(&cfg)?,
    )?;
    // The server's loader must accept it.
    StreamModel::from_checkpoint(&args.to, &Device::Cpu)
        .with_context(|| format!("{} does not load as a stream model", args.to.display()))?;
    Ok(std::fs::metadata(&args.to)?.len())
}

pub(crate) fn write_atomic(path: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let tmp = path.with_extension("tmp");
    write(&tmp)?;
    std::fs::rename(&tmp, path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

pub(crate) fn save_checkpoint(
    out: &Path,
    varmap: &VarMap,
    cfg: &ModelConfig,
    adam: &Adam,
    state: &State,
) -> Result<()> {
    write_atomic(&out.join(MODEL_FILE), |p| Ok(varmap.save(p)?))?;
    write_atomic(&ModelConfig::sidecar_path(&out.join(MODEL_FILE)), |p| {
        Ok(std::fs::write(p, serde_json::to_string_pretty(cfg)?)?)
    })?;
    write_atomic(&out.join(OPTIMIZER_FILE), |p| Ok(adam.save(p)?))?;
    write_atomic(&out.join(STATE_FILE), |p| {
        Ok(std::fs::write(p, serde_json::to_string_pretty(state)?)?)
    })?;
    Ok(())
}

/// Keeps the history lines of other stages and of this stage's steps before `step`.
pub(crate) fn truncate_history(path: &Path, stage: u8, step: usize) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Ok(());
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l).is_ok_and(|v| {
                v["stage"].as_u64() != Some(stage as u64)
                    || v["step"].as_u64().is_some_and(|s| (s as usize) < step)
            })
        })
        .collect();
    std::fs::write(
        path,
        kept.iter().map(|l| format!("{l}\n")).collect::<String>(),
    )?;
    Ok(())
}

pub(crate) fn read_state(out: &Path) -> Result<Option<State>> {
    let path = out.join(STATE_FILE);
    if !path.exists() {
        return Ok(None);
    }
    Ok(Some(
        serde_json::from_str(&std::fs::read_to_string(&path)?)
            .with_context(|| format!("reading {}", path.display()))?,
    ))
}
