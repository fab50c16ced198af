//! Benchmarks of the model crate (random weights; `cargo bench -p mambatalk-model`).
//!
//! Every group runs inside rayon pools of 1 and 2 threads, so both appear in one run.
//! Throughput is reported in "elements" = floating-point operations (2 per multiply-add,
//! `torch.utils.flop_counter` counts of the official modules, docs/BENCHMARKS.md "FLOP counts"), so criterion's `Gelem/s` reads as GFLOP/s.

use std::hint::black_box;

use candle_core::{DType, Device, Tensor};
use criterion::{BenchmarkId, Criterion, Throughput, criterion_group, criterion_main};
use mambatalk_model::audio::official_features;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::generator::{Generator, GeneratorConfig, GeneratorInput};
use mambatalk_model::mamba::{MambaConfig, MambaMixer, MambaState};
use mambatalk_model::pipeline::{Motion, OfficialInput, OfficialModel};
use mambatalk_model::vq::VqVae;
use mambatalk_model::weights::seeded_var_builder;

/// FLOPs of one official 64-frame generator window (docs/BENCHMARKS.md, "FLOP counts").
const WINDOW_FLOP: u64 = 41_500_000_000;

fn pool(threads: usize) -> rayon::ThreadPool {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("rayon pool")
}

#[path = "../examples/common/window.rs"]
mod window;

fn window_inputs(batch: usize, dev: &Device) -> [Tensor; 5] {
    window::window_inputs(batch, dev).expect("window inputs")
}

fn generator_window(c: &mut Criterion) {
    let dev = Device::Cpu;
    let g = Generator::new(
        GeneratorConfig::official(),
        seeded_var_builder(1, DType::F32, &dev),
    )
    .expect("generator");
    let mut group = c.benchmark_group("generator_window_official");
    group.sample_size(10);
    for batch in [1usize, 8] {
        let [audio, words, speakers, motion, mask] = window_inputs(batch, &dev);
        let input = GeneratorInput {
            audio: &audio,
            words: &words,
            speakers: &speakers,
            motion: &motion,
            mask: &mask,
        };
        group.throughput(Throughput::Elements(WINDOW_FLOP * batch as u64));
        for threads in [1usize, 2] {
            let p = pool(threads);
            group.bench_with_input(
                BenchmarkId::new(format!("batch{batch}"), format!("{threads}threads")),
                &input,
                |b, input| p.install(|| b.iter(|| black_box(g.forward(input).expect("forward")))),
            );
            // The opt-in reduced-precision mode (bfloat16 weight products), where the CPU has it.
            if mambatalk_model::nn::set_reduced_precision(true) {
                group.bench_with_input(
                    BenchmarkId::new(format!("batch{batch}"), format!("{threads}threads_bf16")),
                    &input,
                    |b, input| {
                        p.install(|| b.iter(|| black_box(g.forward(input).expect("forward"))))
                    },
                );
                mambatalk_model::nn::set_reduced_precision(false);
            }
        }
    }
    group.finish();
}

fn mamba_step(c: &mut Criterion) {
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("mamba_step");
    for d in [256usize, 768] {
        let cfg = MambaConfig::new(d);
        let mixer =
            MambaMixer::new(cfg, seeded_var_builder(2, DType::F32, &dev).pp("m")).expect("mixer");
        let (di, r, n) = (cfg.d_inner(), cfg.dt_rank, cfg.d_state);
        // in_proj + x_proj + dt_proj + out_proj multiply-adds, x2.
        group.throughput(Throughput::Elements(
            (2 * (d * 2 * di + di * (r + 2 * n) + r * di + di * d)) as u64,
        ));
        for threads in [1usize, 2] {
            let p = pool(threads);
            let x = Tensor::randn(0f32, 1.0, (1, 1, d), &dev).expect("x");
            let mut state = MambaState::zeros(&cfg, 1);
            group.bench_function(
                BenchmarkId::new(format!("d{d}"), format!("{threads}threads")),
                |b| {
                    p.install(|| {
                        b.iter(|| {
                            black_box(mixer.forward_with_state(&x, &mut state).expect("step"))
                        })
                    })
                },
            );
        }
    }
    group.finish();
}

fn vq_decode(c: &mut Criterion) {
    let dev = Device::Cpu;
    let cfg = ModelConfig::official();
    let frames = 1800;
    let mut group = c.benchmark_group("vq_decode_1800_frames");
    group.sample_size(10);
    for (name, vq_cfg, mflop_per_frame) in [
        ("upper", cfg.upper, 2.12),
        ("hands", cfg.hands, 2.44),
        ("face", cfg.face, 2.20),
        ("lower", cfg.lower, 2.87),
    ] {
        let vq = VqVae::new(vq_cfg, seeded_var_builder(3, DType::F32, &dev)).expect("vq");
        let idx: Vec<u32> = (0..frames as u32).map(|i| (i * 37) % 256).collect();
        let idx = Tensor::from_vec(idx, (1, frames), &dev).expect("indices");
        group.throughput(Throughput::Elements(
            (mflop_per_frame * 1e6 * frames as f64) as u64,
        ));
        for threads in [1usize, 2] {
            let p = pool(threads);
            group.bench_function(BenchmarkId::new(name, format!("{threads}threads")), |b| {
                p.install(|| b.iter(|| black_box(vq.decode(&idx).expect("decode"))))
            });
        }
    }
    group.finish();
}

fn official_pipeline(c: &mut Criterion) {
    let dev = Device::Cpu;
    let vbs = std::array::from_fn(|i| seeded_var_builder(10 + i as u64, DType::F32, &dev));
    let model =
        OfficialModel::from_var_builders(ModelConfig::official(), vbs).expect("official model");
    let seconds = 60;
    let x: Vec<f32> = (0..16000 * seconds)
        .map(|i| ((i as f32) * 0.07).sin() * (1.0 + ((i as f32) * 1e-4).sin()) * 0.2)
        .collect();
    let features = official_features(&x, None).expect("features");
    let seed = Motion::rest(4);
    let input = OfficialInput {
        audio: &features,
        frames: 30 * seconds,
        words: None,
        speaker: 1,
        seed: &seed,
    };
    let mut group = c.benchmark_group("official_pipeline_60s");
    group.sample_size(10);
    // Elements = seconds of motion produced, so criterion's elem/s is the real-time factor.
    let out_frames = mambatalk_model::pipeline::official_output_frames(30 * seconds, 64, 4);
    group.throughput(Throughput::Elements(out_frames as u64 / 30));
    let p = pool(2);
    group.bench_function("2threads", |b| {
        p.install(|| b.iter(|| black_box(model.infer(&input).expect("infer"))))
    });
    if mambatalk_model::nn::set_reduced_precision(true) {
        group.bench_function("2threads_bf16", |b| {
            p.install(|| b.iter(|| black_box(model.infer(&input).expect("infer"))))
        });
        mambatalk_model::nn::set_reduced_precision(false);
    }
    group.finish();
}

fn matmul_reference(c: &mut Criterion) {
    let dev = Device::Cpu;
    let a = Tensor::randn(0f32, 1.0, (512, 512), &dev).expect("a");
    let b2 = Tensor::randn(0f32, 1.0, (512, 512), &dev).expect("b");
    let mut group = c.benchmark_group("candle_matmul_512");
    group.throughput(Throughput::Elements(2 * 512 * 512 * 512));
    for threads in [1usize, 2] {
        let p = pool(threads);
        group.bench_function(format!("{threads}threads"), |b| {
            p.install(|| b.iter(|| black_box(a.matmul(&b2).expect("matmul"))))
        });
    }
    group.finish();
}

/// A layer's product (`nn::Linear`, the window's shapes: 64 frames through a 768 -> 1536 and
/// a 1536 -> 768 layer, and 512 rows of 768 -> 768) on one thread, exact f32 and, where the
/// CPU has it, the opt-in bfloat16 kernel.
fn linear_product(c: &mut Criterion) {
    use candle_core::Module;
    let dev = Device::Cpu;
    let mut group = c.benchmark_group("linear_product");
    let p = pool(1);
    for (m, k, n) in [
        (64usize, 768usize, 1536usize),
        (64, 1536, 768),
        (512, 768, 768),
    ] {
        let w = Tensor::randn(0f32, 0.05, (n, k), &dev).expect("weight");
        let layer = mambatalk_model::nn::Linear::from_tensors(w, None).expect("linear");
        let x = Tensor::randn(0f32, 1.0, (m, k), &dev).expect("x");
        group.throughput(Throughput::Elements(2 * (m * k * n) as u64));
        let name = format!("{m}x{k}x{n}");
        group.bench_function(format!("{name}/f32"), |b| {
            p.install(|| b.iter(|| black_box(layer.forward(&x).expect("forward"))))
        });
        if mambatalk_model::nn::set_reduced_precision(true) {
            group.bench_function(format!("{name}/bf16"), |b| {
                p.install(|| b.iter(|| black_box(layer.forward(&x).expect("forward"))))
            });
            mambatalk_model::nn::set_reduced_precision(false);
        }
    }
    group.finish();
}

/// Streaming: N sessions of the default `stream` model advanced together, 3 frames each per
/// iteration (1600 samples of speech-like audio each). Elements = session-frames.
fn stream_sessions(c: &mut Criterion) {
    use mambatalk_model::config::ModelConfig;
    use mambatalk_model::stream::session::{StreamModel, StreamSession};
    let dev = Device::Cpu;
    let model = StreamModel::from_var_builder(
        ModelConfig::default_stream(),
        seeded_var_builder(7, DType::F32, &dev),
    )
    .expect("stream model");
    let pcm: Vec<f32> = (0..16000 * 20)
        .map(|i| {
            ((i as f32 * 0.031).sin() * (i as f32 * 0.0011).sin() + 0.05 * (i as f32 * 1.3).cos())
                * 0.3
        })
        .collect();
    let mut group = c.benchmark_group("stream_sessions_default");
    group.sample_size(20);
    for n in [1usize, 8, 32, 64] {
        group.throughput(Throughput::Elements(3 * n as u64));
        for threads in [1usize, 2] {
            let p = pool(threads);
            let (mut sessions, mut at) = warm_sessions(&model, &pcm, n, 0);
            group.bench_function(
                BenchmarkId::new(format!("{n}sessions"), format!("{threads}threads")),
                |b| p.install(|| b.iter(|| step_sessions(&model, &pcm, &mut sessions, &mut at))),
            );
        }
    }
    // Two workers (one thread each, as the server's inference pool runs), each batching half
    // of the sessions.
    for n in [32usize, 64, 96] {
        group.throughput(Throughput::Elements(3 * n as u64));
        let pools = [pool(1), pool(1)];
        let mut halves: Vec<(Vec<StreamSession>, Vec<usize>)> = (0..2)
            .map(|h| warm_sessions(&model, &pcm, n / 2, h * n / 2))
            .collect();
        group.bench_function(BenchmarkId::new(format!("{n}sessions"), "2workers"), |b| {
            b.iter(|| {
                std::thread::scope(|scope| {
                    for ((sessions, at), p) in halves.iter_mut().zip(&pools) {
                        let (model, pcm) = (&model, &pcm);
                        scope.spawn(move || p.install(|| step_sessions(model, pcm, sessions, at)));
                    }
                })
            })
        });
    }
    group.finish();
}

/// `n` sessions warmed up past the look-ahead with 1 s of audio each, at staggered positions
/// (`first` offsets the stagger); returns them and their positions in `pcm`.
fn warm_sessions<'m>(
    model: &'m mambatalk_model::stream::session::StreamModel,
    pcm: &[f32],
    n: usize,
    first: usize,
) -> (
    Vec<mambatalk_model::stream::session::StreamSession<'m>>,
    Vec<usize>,
) {
    use mambatalk_model::stream::session::{SessionConfig, StreamSession};
    let mut sessions: Vec<StreamSession> = (0..n)
        .map(|_| StreamSession::new(model, SessionConfig::default()).expect("session"))
        .collect();
    let mut at = vec![0usize; n];
    for (i, s) in sessions.iter_mut().enumerate() {
        at[i] = ((first + i) * 4801) % (pcm.len() - 16000);
        s.push_pcm(&pcm[at[i]..at[i] + 16000]).expect("warm-up");
        at[i] += 16000;
    }
    (sessions, at)
}

/// Feeds every session 1600 samples (looping over `pcm`) and advances them together.
fn step_sessions(
    model: &mambatalk_model::stream::session::StreamModel,
    pcm: &[f32],
    sessions: &mut [mambatalk_model::stream::session::StreamSession],
    at: &mut [usize],
) {
    for (i, s) in sessions.iter_mut().enumerate() {
        if at[i] + 1600 > pcm.len() {
            at[i] = 0;
        }
        s.feed_pcm(&pcm[at[i]..at[i] + 1600]).expect("feed");
        at[i] += 1600;
    }
    let mut refs: Vec<&mut mambatalk_model::stream::session::StreamSession> =
        sessions.iter_mut().collect();
    black_box(
        mambatalk_model::stream::session::advance_sessions(model, &mut refs).expect("advance"),
    );
}

criterion_group!(
    benches,
    matmul_reference,
    linear_product,
    generator_window,
    mamba_step,
    vq_decode,
    official_pipeline,
    stream_sessions
);
criterion_main!(benches);
