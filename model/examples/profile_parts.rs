//! Times the big pieces of the official generator separately (random weights).
use std::time::Instant;

use candle_core::{DType, Device, Module, Tensor};
use mambatalk_model::audio::WavEncoder;
use mambatalk_model::mamba::{MambaModel, MambaScan};
use mambatalk_model::transformer::TransformerDecoderLayer;
use mambatalk_model::weights::seeded_var_builder;

fn time<F: FnMut() -> anyhow::Result<()>>(name: &str, gflop: f64, mut f: F) -> anyhow::Result<()> {
    f()?;
    let mut dt = f64::INFINITY;
    for _ in 0..10 {
        let t = Instant::now();
        f()?;
        dt = dt.min(t.elapsed().as_secs_f64());
    }
    println!(
        "{name:<28} {:>8.2} ms  {:>6.1} GFLOP/s",
        dt * 1e3,
        gflop / dt
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let vb = seeded_var_builder(1, DType::F32, &dev);
    let wav = WavEncoder::new(512, 3, vb.pp("wav"))?;
    let audio = Tensor::randn(0f32, 1.0, (1, 34112, 3), &dev)?;
    time("wav encoder (face)", 12.43, || {
        wav.forward(&audio)?;
        Ok(())
    })?;
    let dec: Vec<TransformerDecoderLayer> = (0..8)
        .map(|i| TransformerDecoderLayer::new(768, 4, 768, vb.pp(format!("dec{i}"))))
        .collect::<Result<_, _>>()?;
    let x = Tensor::randn(0f32, 1.0, (1, 64, 768), &dev)?;
    time("cross-attn decoder x8", 6.24, || {
        let mut q = x.clone();
        for l in &dec {
            q = l.forward(&q, &x)?;
        }
        Ok(())
    })?;
    let face = MambaScan::new(768, 768, 4, 768, vb.pp("face"))?;
    time("face MambaScan x4", 2.90, || {
        face.forward(&x)?;
        Ok(())
    })?;
    let mm = MambaModel::new(768, 1, 768, vb.pp("mm"))?;
    time("MambaModel", 1.17, || {
        mm.forward(&x)?;
        Ok(())
    })?;
    let lin = mambatalk_model::nn::Linear::new(768, 768, true, vb.pp("lin"))?;
    time("linear 64x768x768", 0.0755, || {
        lin.forward(&x)?;
        Ok(())
    })?;
    Ok(())
}
