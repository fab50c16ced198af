//! Times one official-config generator window (64 frames, random weights) per stage.
//! `cargo run --release -p mambatalk-model --example profile_window -- [batch]`

use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use mambatalk_model::generator::{Generator, GeneratorConfig, GeneratorInput};
use mambatalk_model::weights::seeded_var_builder;

fn main() -> anyhow::Result<()> {
    let batch: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(1);
    let dev = Device::Cpu;
    let cfg = GeneratorConfig::official();
    let t0 = Instant::now();
    let g = Generator::new(cfg, seeded_var_builder(1, DType::F32, &dev))?;
    println!("built in {:?}", t0.elapsed());
    let audio = Tensor::randn(0f32, 1.0, (batch, 34112, 3), &dev)?;
    let words = Tensor::zeros((batch, 64), DType::U32, &dev)?;
    let speakers = Tensor::ones((batch, 64), DType::U32, &dev)?;
    let motion = Tensor::randn(0f32, 1.0, (batch, 64, 337), &dev)?;
    let mut m = vec![1f32; 64 * 337];
    m[..4 * 337].fill(0.0);
    let mask = Tensor::from_vec(m, (1, 64, 337), &dev)?.repeat((batch, 1, 1))?;
    let input = GeneratorInput {
        audio: &audio,
        words: &words,
        speakers: &speakers,
        motion: &motion,
        mask: &mask,
    };
    for _ in 0..2 {
        g.forward(&input)?;
    }
    let mut dt = f64::INFINITY;
    for _ in 0..8 {
        let t = Instant::now();
        g.forward(&input)?;
        dt = dt.min(t.elapsed().as_secs_f64());
    }
    println!(
        "batch {batch}: best {:.1} ms per window, {:.1} GFLOP/s",
        dt * 1e3,
        41.5 * batch as f64 / dt
    );
    Ok(())
}
