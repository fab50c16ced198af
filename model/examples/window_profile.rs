//! Runs the official 64-frame generator window (random weights, batch 1) repeatedly, for
//! profiling: `cargo run --release -p mambatalk-model --example window_profile -- [windows]
//! [threads] [bf16]`. Prints the median time per window.

use std::time::Instant;

use candle_core::{DType, Device};
use mambatalk_model::generator::{Generator, GeneratorConfig, GeneratorInput};
use mambatalk_model::weights::seeded_var_builder;

#[path = "common/window.rs"]
mod window;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let windows: usize = args.first().map_or(Ok(20), |a| a.parse())?;
    let threads: usize = args.get(1).map_or(Ok(2), |a| a.parse())?;
    let bf16 = args.get(2).is_some_and(|a| a == "bf16");
    if bf16 && !mambatalk_model::nn::set_reduced_precision(true) {
        anyhow::bail!("this CPU has no AVX-512 BF16");
    }
    let dev = Device::Cpu;
    let g = Generator::new(
        GeneratorConfig::official(),
        seeded_var_builder(1, DType::F32, &dev),
    )?;
    let [audio, words, speakers, motion, mask] = window::window_inputs(1, &dev)?;
    let input = GeneratorInput {
        audio: &audio,
        words: &words,
        speakers: &speakers,
        motion: &motion,
        mask: &mask,
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let first = Instant::now();
    pool.install(|| g.forward(&input))?;
    let first = first.elapsed().as_secs_f64() * 1e3;
    let mut times = pool.install(|| -> anyhow::Result<Vec<f64>> {
        (0..windows)
            .map(|_| {
                let t = Instant::now();
                g.forward(&input)?;
                Ok(t.elapsed().as_secs_f64() * 1e3)
            })
            .collect()
    })?;
    // The same windows in two parts: the speech encoding and the rest.
    let mut parts = pool.install(|| -> anyhow::Result<Vec<(f64, f64)>> {
        (0..windows)
            .map(|_| {
                let t = Instant::now();
                let speech = g.encode_speech(&audio, &words)?;
                let e = t.elapsed().as_secs_f64() * 1e3;
                let t = Instant::now();
                g.forward_speech(&speech, &speakers, &motion, &mask)?;
                Ok((e, t.elapsed().as_secs_f64() * 1e3))
            })
            .collect()
    })?;
    times.sort_by(f64::total_cmp);
    parts.sort_by(|a, b| (a.0 + a.1).total_cmp(&(b.0 + b.1)));
    let (enc, rest) = parts[parts.len() / 2];
    println!(
        "{windows} windows, {threads} threads, {}: median {:.1} ms, min {:.1} ms \
         (split: speech encoding {enc:.1} ms + the rest {rest:.1} ms; the first window \
         {first:.0} ms)",
        if bf16 { "bf16" } else { "f32" },
        times[times.len() / 2],
        times[0]
    );
    Ok(())
}
