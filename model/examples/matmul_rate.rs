//! f32 matmul rate of candle on this machine: `[m,k] x [k,n]` for a few shapes.
use std::time::Instant;

use candle_core::{Device, Tensor};

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    for (m, k, n) in [
        (512, 512, 512),
        (64, 768, 768),
        (7460, 1920, 128),
        (1241, 1920, 256),
    ] {
        let a = Tensor::randn(0f32, 1.0, (m, k), &dev)?;
        let b = Tensor::randn(0f32, 1.0, (k, n), &dev)?;
        a.matmul(&b)?;
        let iters = (2e10 / (2.0 * (m * k * n) as f64)).clamp(3.0, 500.0) as usize;
        let t = Instant::now();
        for _ in 0..iters {
            a.matmul(&b)?;
        }
        let dt = t.elapsed().as_secs_f64() / iters as f64;
        println!(
            "[{m},{k}]x[{k},{n}]  {:>8.3} ms  {:>6.1} GFLOP/s",
            dt * 1e3,
            2.0 * (m * k * n) as f64 / dt / 1e9
        );
    }
    Ok(())
}
