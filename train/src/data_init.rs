//! Data-dependent initial values: the audio encoders' fixed feature statistics, the
//! stage-1 decoders' output biases and the jaw head's.

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::skeleton::Part;
use mambatalk_model::train::batch::feature_stats;

use crate::data::Data;

/// Sets the audio encoders' `norm.{mean,std}` from the training features.
pub(crate) fn set_feature_stats(varmap: &mut VarMap, data: &Data, dev: &Device) -> Result<()> {
    let (mean, std) = feature_stats(&data.clips, &data.train_ranges);
    let n = mean.len();
    for enc in ["audio_pre_encoder_face", "audio_pre_encoder_body"] {
        varmap.set_one(
            format!("generator.{enc}.norm.mean"),
            Tensor::from_vec(mean.clone(), n, dev)?,
        )?;
        varmap.set_one(
            format!("generator.{enc}.norm.std"),
            Tensor::from_vec(std.clone(), n, dev)?,
        )?;
    }
    Ok(())
}

/// Data-dependent start for stage 1 (the reference zeroes these biases): the last conv bias
/// of each part decoder is the mean of the part's training vectors, so reconstructions
/// start at the mean pose instead of random rotations; the global-motion decoder's starts at
/// the mean height and contact rate (velocities 0).
pub(crate) fn set_decoder_biases(
    varmap: &mut VarMap,
    cfg: &ModelConfig,
    data: &Data,
    dev: &Device,
) -> Result<()> {
    for part in Part::ALL {
        let dims = part.vq_dims();
        let mut sum = vec![0f64; dims + 1];
        let mut n = 0usize;
        for (c, r) in &data.train_ranges {
            let v = data.clips[*c].seq.part(part, r.clone());
            for row in v.chunks_exact(dims) {
                for (s, x) in sum.iter_mut().zip(row) {
                    *s += *x as f64;
                }
                n += 1;
            }
            if part == Part::Lower {
                sum[dims] += data.clips[*c]
                    .seq
                    .trans
                    .chunks_exact(3)
                    .skip(r.start)
                    .take(r.len())
                    .map(|t| t[1] as f64)
                    .sum::<f64>();
            }
        }
        let mean: Vec<f32> = sum[..dims]
            .iter()
            .map(|s| (s / n.max(1) as f64) as f32)
            .collect();
        let vq = match part {
            Part::Face => &cfg.face,
            Part::Upper => &cfg.upper,
            Part::Hands => &cfg.hands,
            Part::Lower => &cfg.lower,
        };
        varmap.set_one(
            format!("{}.decoder.main.{}.bias", part.name(), 2 + 2 * vq.layers),
            Tensor::from_vec(mean.clone(), dims, dev)?,
        )?;
        if part == Part::Lower {
            let mut g = vec![0f32; 61];
            g[55] = (sum[dims] / n.max(1) as f64) as f32;
            g[57..61].copy_from_slice(&mean[57..61]);
            varmap.set_one(
                format!("global.decoder.main.{}.bias", 2 + 2 * cfg.global.layers),
                Tensor::from_vec(g, 61, dev)?,
            )?;
        }
    }
    Ok(())
}

/// A fresh generator's jaw head (if it has one) starts at the training spans' mean jaw (6D):
/// that bias and zero weights.
pub(crate) fn set_jaw_bias(varmap: &mut VarMap, data: &Data, dev: &Device) -> Result<()> {
    let name = "generator.local_scan.face_jaw.bias";
    if !has_var(varmap, name)? {
        return Ok(());
    }
    let dims = Part::Face.vq_dims();
    let (mut sum, mut n) = ([0f64; 6], 0usize);
    for (c, r) in &data.train_ranges {
        for row in data.clips[*c]
            .seq
            .part(Part::Face, r.clone())
            .chunks_exact(dims)
        {
            for (s, x) in sum.iter_mut().zip(row) {
                *s += *x as f64;
            }
            n += 1;
        }
    }
    let mean: Vec<f32> = sum.iter().map(|s| (s / n.max(1) as f64) as f32).collect();
    varmap.set_one(name, Tensor::from_vec(mean, 6, dev)?)?;
    // Zero weights: the head starts at the mean exactly, and the face scan gets no jaw
    // gradient until the head has learnt a direction.
    let weight = "generator.local_scan.face_jaw.weight";
    let shape = {
        let data = varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
        data.get(weight)
            .map(|v| v.as_tensor().dims().to_vec())
            .context("a jaw head bias without its weight")?
    };
    varmap.set_one(weight, Tensor::zeros(shape, candle_core::DType::F32, dev)?)?;
    Ok(())
}

/// Whether `varmap` holds a variable `name`.
fn has_var(varmap: &VarMap, name: &str) -> Result<bool> {
    let data = varmap
        .data()
        .lock()
        .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
    Ok(data.contains_key(name))
}
