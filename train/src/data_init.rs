//! Data-dependent initial values: the audio encoders' fixed feature statistics, the
//! stage-1 decoders' output biases and the jaw head's.

use anyhow::Result;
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
        let (mean, n) = part_mean(data, part);
        let vq = match part {
            Part::Face => &cfg.face,
            Part::Upper => &cfg.upper,
            Part::Hands => &cfg.hands,
            Part::Lower => &cfg.lower,
        };
        varmap.set_one(
            format!("{}.decoder.main.{}.bias", part.name(), 2 + 2 * vq.layers),
            Tensor::from_vec(mean.clone(), part.vq_dims(), dev)?,
        )?;
        if part == Part::Lower {
            let height: f64 = data
                .train_ranges
                .iter()
                .map(|(c, r)| {
                    data.clips[*c]
                        .seq
                        .trans
                        .chunks_exact(3)
                        .skip(r.start)
                        .take(r.len())
                        .map(|t| t[1] as f64)
                        .sum::<f64>()
                })
                .sum();
            let mut g = vec![0f32; 61];
            g[55] = (height / n.max(1) as f64) as f32;
            g[57..61].copy_from_slice(&mean[57..61]);
            varmap.set_one(
                format!("global.decoder.main.{}.bias", 2 + 2 * cfg.global.layers),
                Tensor::from_vec(g, 61, dev)?,
            )?;
        }
    }
    Ok(())
}

/// The mean of `part`'s vectors over the training spans, and the frames averaged.
fn part_mean(data: &Data, part: Part) -> (Vec<f32>, usize) {
    let dims = part.vq_dims();
    let mut sum = vec![0f64; dims];
    let mut n = 0usize;
    for (c, r) in &data.train_ranges {
        for row in data.clips[*c].seq.part(part, r.clone()).chunks_exact(dims) {
            for (s, x) in sum.iter_mut().zip(row) {
                *s += *x as f64;
            }
            n += 1;
        }
    }
    let mean = sum.iter().map(|s| (s / n.max(1) as f64) as f32).collect();
    (mean, n)
}

/// A fresh generator's jaw head (if it has one) starts at the training spans' mean jaw (the
/// first six values of the face vectors, its 6D rotation): that bias and zero weights, so
/// the head starts at the mean exactly and the face scan gets no jaw gradient until the head
/// has learnt a direction.
pub(crate) fn set_jaw_bias(varmap: &mut VarMap, data: &Data, dev: &Device) -> Result<()> {
    let weight = "generator.local_scan.face_jaw.weight";
    let shape = {
        let vars = varmap
            .data()
            .lock()
            .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
        match vars.get(weight) {
            Some(v) => v.as_tensor().dims().to_vec(),
            None => return Ok(()),
        }
    };
    let (face, _) = part_mean(data, Part::Face);
    varmap.set_one(
        "generator.local_scan.face_jaw.bias",
        Tensor::from_vec(face[..6].to_vec(), 6, dev)?,
    )?;
    varmap.set_one(weight, Tensor::zeros(shape, candle_core::DType::F32, dev)?)?;
    Ok(())
}
