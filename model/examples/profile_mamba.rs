//! Profiles the 4-layer face MambaScan of the official generator (random weights).
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use mambatalk_model::mamba::MambaScan;
use mambatalk_model::weights::seeded_var_builder;

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let vb = seeded_var_builder(1, DType::F32, &dev);
    let face = MambaScan::new(768, 768, 4, 768, vb.pp("face"))?;
    let x = Tensor::randn(0f32, 1.0, (1, 64, 768), &dev)?;
    let mut best = f64::INFINITY;
    for _ in 0..100 {
        let t = Instant::now();
        face.forward(&x)?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    println!("face MambaScan x4: best {:.2} ms", best * 1e3);
    Ok(())
}
