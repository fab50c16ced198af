//! Times batched one-frame streaming steps on one thread, the way a server worker runs them:
//! `n` warmed-up sessions each get one frame of audio (533 or 534 samples), then one
//! `advance_sessions` call steps them together. Prints the median and 10th-percentile step
//! time over 300 steps. Random (seeded) weights of the default stream architecture, or a
//! checkpoint (config in `PATH.json`) as the second argument.
//!
//! `cargo run --release -p mambatalk-model --example stream_step_timing -- 32 [server/weights/default.safetensors]`

use candle_core::{DType, Device};
use mambatalk_model::config::ModelConfig;
use mambatalk_model::stream::session::{
    SessionConfig, StreamModel, StreamSession, advance_sessions,
};
use mambatalk_model::weights::seeded_var_builder;

fn main() -> anyhow::Result<()> {
    let dev = Device::Cpu;
    let model = match std::env::args().nth(2) {
        Some(path) => StreamModel::from_checkpoint(path.as_ref(), &dev)?,
        None => StreamModel::from_var_builder(
            ModelConfig::default_stream(),
            seeded_var_builder(7, DType::F32, &dev),
        )?,
    };
    let pcm: Vec<f32> = (0..16000 * 20)
        .map(|i| {
            ((i as f32 * 0.031).sin() * (i as f32 * 0.0011).sin() + 0.05 * (i as f32 * 1.3).cos())
                * 0.3
        })
        .collect();
    let n: usize = match std::env::args().nth(1) {
        Some(s) => s.parse()?,
        None => 32,
    };
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build()?;
    pool.install(|| -> anyhow::Result<()> {
        let mut sessions: Vec<StreamSession> = (0..n)
            .map(|_| StreamSession::new(&model, SessionConfig::default()))
            .collect::<Result<_, _>>()?;
        let mut at = vec![0usize; n];
        for (i, s) in sessions.iter_mut().enumerate() {
            at[i] = (i * 4801) % (pcm.len() - 48000);
            s.feed_pcm(&pcm[at[i]..at[i] + 16000])?;
            at[i] += 16000;
        }
        advance_sessions(&model, &mut sessions.iter_mut().collect::<Vec<_>>())?;
        let mut times = Vec::with_capacity(300);
        for it in 0..300 {
            let len = 533 + usize::from(it % 3 == 0);
            for (i, s) in sessions.iter_mut().enumerate() {
                if at[i] + len > pcm.len() {
                    at[i] = 0;
                }
                s.feed_pcm(&pcm[at[i]..at[i] + len])?;
                at[i] += len;
            }
            let mut refs: Vec<&mut StreamSession> = sessions.iter_mut().collect();
            let t = std::time::Instant::now();
            std::hint::black_box(advance_sessions(&model, &mut refs)?);
            times.push(t.elapsed().as_secs_f64() * 1e3);
        }
        times.sort_by(f64::total_cmp);
        println!(
            "{n} sessions: median {:.2} ms per step, p10 {:.2} ms, {:.0} us per session-frame",
            times[150],
            times[30],
            times[150] * 1e3 / n as f64
        );
        Ok(())
    })
}
