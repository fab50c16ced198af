//! Times the official windowed inference on a 60 s clip (official widths, random weights).
use std::time::Instant;

use candle_core::{DType, Device};
use mambatalk_model::audio::official_features;
use mambatalk_model::pipeline::{OfficialConfig, OfficialInput, OfficialModel, Seed};
use mambatalk_model::weights::seeded_var_builder;

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let vbs = std::array::from_fn(|i| seeded_var_builder(10 + i as u64, DType::F32, &dev));
    let model = OfficialModel::from_var_builders(OfficialConfig::official(), vbs)?;
    let seconds = 60;
    let x: Vec<f32> = (0..16000 * seconds)
        .map(|i| ((i as f32) * 0.07).sin() * 0.2)
        .collect();
    let features = official_features(&x, None)?;
    let seed = Seed::rest(4);
    let input = OfficialInput {
        audio: &features,
        frames: 30 * seconds,
        words: None,
        speaker: 1,
        seed: &seed,
    };
    model.infer(&input)?;
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let t = Instant::now();
        let m = model.infer(&input)?;
        best = best.min(t.elapsed().as_secs_f64());
        assert_eq!(m.frames, 1744);
    }
    println!(
        "60 s clip: best {:.2} s = {:.3} s per second of motion",
        best,
        best / (1744.0 / 30.0)
    );
    Ok(())
}
