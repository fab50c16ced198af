//! Profiles one official-width WavEncoder on a 64-frame test window (random weights).
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use mambatalk_model::audio::WavEncoder;
use mambatalk_model::weights::seeded_var_builder;

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let wav = WavEncoder::new(512, 3, seeded_var_builder(1, DType::F32, &dev))?;
    let audio = Tensor::randn(0f32, 1.0, (1, 34112, 3), &dev)?;
    let mut best = f64::INFINITY;
    for _ in 0..30 {
        let t = Instant::now();
        wav.forward(&audio)?;
        best = best.min(t.elapsed().as_secs_f64());
    }
    println!(
        "wav encoder: best {:.2} ms ({:.0} GFLOP/s)",
        best * 1e3,
        12.43 / best
    );
    Ok(())
}
