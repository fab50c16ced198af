//! What a user sees of the shipped default model: the motion-quality figures
//! (`mambatalk_model::quality`, the definitions of docs/TRAINING.md) on material it was neither
//! trained nor selected on — the held-out last 10 s of the BEAT2 take, with and without its
//! words, and a voice from another dataset — plus the robustness of the motion to the client's
//! sample rate, the contact range, and the words flag of `ready` and `/v1/models`.

#![allow(clippy::unwrap_used)]

use std::path::PathBuf;

use mambatalk_model::data::textgrid::TextGrid;
use mambatalk_model::quality::{Figures, frame_figures, percentile, upper_angle_differences};
use mambatalk_model::stream::session::{Frame, SessionConfig, StreamModel, Word};
use mambatalk_protocol::{AudioEncoding, ServerMessage};
use mambatalk_server::resample::StreamResampler;
use mambatalk_server::{ModelSource, config::default_model};
use mambatalk_tests::*;

/// The held-out span: the last 300 motion frames of the take (1606..1906, 53.53..63.53 s),
/// which `mambatalk-train --test-seconds 10` leaves out of training and checkpoint selection.
const TEST_FRAMES: std::ops::Range<u64> = 1606..1906;

fn data(path: &str) -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/data")).join(path)
}

fn wav(path: &str) -> Vec<f32> {
    mambatalk_model::data::wav::read_wav_16k_mono(data(path)).unwrap()
}

fn shipped() -> &'static StreamModel {
    static MODEL: std::sync::OnceLock<StreamModel> = std::sync::OnceLock::new();
    MODEL.get_or_init(|| default_model().unwrap())
}

/// A fresh session of the model over 16 kHz `audio` (its vocabulary; `words` first).
fn generate(model: &StreamModel, audio: &[f32], words: &[Word]) -> Vec<Frame> {
    let cfg = SessionConfig {
        vocab: model.config().vocab_map(),
        ..SessionConfig::default()
    };
    model.stream_clip(cfg, audio, words).unwrap()
}

/// The held-out audio and its words (times from the span's start).
fn held_out() -> (Vec<f32>, Vec<Word>) {
    let audio = wav("beat2/2_scott_0_1_1.wav");
    let (a, b) = (
        (TEST_FRAMES.start * 1600 / 3) as usize,
        (TEST_FRAMES.end * 1600 / 3) as usize,
    );
    let (t0, t1) = (a as f64 / 16000.0, b as f64 / 16000.0);
    let grid = TextGrid::read(data("beat2/2_scott_0_1_1.TextGrid")).unwrap();
    let words = Word::from_textgrid(&grid, t0, t1);
    (audio[a..b].to_vec(), words)
}

/// The acceptance targets of issue 11 that these figures must meet; `expr_min` is the
/// expression-variance floor asserted (the issue asks 0.225 on scott material, 0.15 on other
/// voices).
fn assert_lively(name: &str, f: &Figures, expr_min: f64) {
    println!("{name}: {f:?}");
    assert!(f.finite, "{name}: non-finite output");
    assert!(f.jaw_r >= 0.25, "{name}: jaw_r {:.3} < 0.25", f.jaw_r);
    assert!(f.frozen <= 0.05, "{name}: frozen {:.3} > 0.05", f.frozen);
    assert!(f.snap <= 0.01, "{name}: snap {:.3} > 0.01", f.snap);
    assert!(
        (0.33..=0.98).contains(&f.upper_speed),
        "{name}: upper_speed {:.3} outside 0.33..0.98",
        f.upper_speed
    );
    assert!(
        f.jaw_std >= 0.0068,
        "{name}: jaw_std {:.4} < 0.0068",
        f.jaw_std
    );
    assert!(
        f.expr_std >= expr_min,
        "{name}: expr_std {:.3} < {expr_min}",
        f.expr_std
    );
}

fn assert_contacts(frames: &[Frame]) {
    for f in frames {
        assert!(
            f.contacts.iter().all(|c| (0.0..=1.0).contains(c)),
            "frame {}: contacts {:?}",
            f.index,
            f.contacts
        );
    }
}

#[test]
fn the_default_model_is_lively_on_held_out_speech_with_and_without_words() {
    let model = shipped();
    assert!(
        model.config().uses_words(),
        "the default model is word-conditioned"
    );
    let (audio, words) = held_out();
    assert!(words.len() > 10);
    let without = generate(model, &audio, &[]);
    let with = generate(model, &audio, &words);
    assert_contacts(&without);
    assert_contacts(&with);
    let f0 = frame_figures(&without, &audio);
    let f1 = frame_figures(&with, &audio);
    // The target on scott material: expr_std >= 0.225 (the shipped model: 0.244).
    assert_lively("held out, no words", &f0, 0.225);
    assert_lively("held out, with words", &f1, 0.225);
    // Words are no worse than none.
    assert!(
        f1.jaw_r >= f0.jaw_r - 0.02
            && f1.expr_std >= f0.expr_std - 0.01
            && f1.frozen <= f0.frozen + 0.01,
        "{f0:?} vs {f1:?}"
    );
}

#[test]
fn the_default_model_is_lively_on_another_voice() {
    let audio = wav("speech/ljspeech_lj001_f_clean_read.wav");
    let frames = generate(shipped(), &audio, &[]);
    assert_contacts(&frames);
    assert_lively("LJ Speech", &frame_figures(&frames, &audio), 0.15);
}

/// 16 kHz speech upsampled to 48 kHz (rubato), as a 48 kHz client would send it.
fn upsample_48k(x: &[f32]) -> Vec<f32> {
    use rubato::audioadapter_buffers::direct::InterleavedSlice;
    use rubato::{Fft, FixedSync, Resampler};
    let mut r = Fft::<f32>::new(16_000, 48_000, 1024, 1, FixedSync::Input).unwrap();
    let input = InterleavedSlice::new(x, 1, x.len()).unwrap();
    r.process_all(&input, x.len(), None).unwrap().take_data()
}

#[test]
fn motion_does_not_depend_on_the_client_sample_rate() {
    let (audio, _) = held_out();
    let voice = wav("speech/ljspeech_lj001_f_clean_read.wav");
    for (name, x) in [("held out", audio), ("LJ Speech", voice)] {
        let direct = generate(shipped(), &x, &[]);
        // The server's own path for a 48 kHz client: its resampler back to 16 kHz.
        let mut rs = StreamResampler::new(48_000).unwrap();
        let up = upsample_48k(&x);
        let mut pcm = rs.process(&up).unwrap();
        pcm.extend(rs.flush().unwrap());
        let via = generate(shipped(), &pcm, &[]);
        let n = direct.len().min(via.len());
        assert!(n + 2 >= direct.len());
        let a: Vec<f32> = direct[..n]
            .iter()
            .flat_map(|f| f.poses.iter().copied())
            .collect();
        let b: Vec<f32> = via[..n]
            .iter()
            .flat_map(|f| f.poses.iter().copied())
            .collect();
        let d = upper_angle_differences(&a, &b);
        let p99 = percentile(&d, 99.0);
        println!(
            "{name}: upper-body angle difference p99 {p99:.4} rad, max {:.4}",
            d.iter().copied().fold(0.0, f64::max)
        );
        assert!(p99 <= 0.1, "{name}: p99 {p99}");
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ready_and_models_say_the_default_model_uses_words() {
    let server = TestServer::start(mambatalk_server::Config {
        model: ModelSource::Embedded,
        ..test_config()
    })
    .await;
    let response = http_get(&server.addr, "/v1/models").await;
    let body = response.split("\r\n\r\n").nth(1).unwrap();
    let models: serde_json::Value = serde_json::from_str(body).unwrap();
    assert_eq!(
        models["models"][0]["uses_words"],
        serde_json::json!(true),
        "{models}"
    );
    assert!(models["models"][0]["vocabulary_size"].as_u64().unwrap() > 10);
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &mambatalk_protocol::ClientMessage::Start(start(16_000, 1, AudioEncoding::PcmS16le)),
    )
    .await;
    match recv(&mut ws).await {
        Received::Msg(ServerMessage::Ready(r)) => assert!(r.uses_words),
        other => panic!("expected ready, got {other:?}"),
    }
    server.shutdown().await.unwrap();
}

/// `start.seed` reaches the shipped model's sampler: the same seed repeats the motion exactly,
/// another seed gives other motion, and `POST /v1/generate?seed=` is the same sampler.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_session_seed_picks_the_sample() {
    let server = TestServer::start(mambatalk_server::Config {
        model: ModelSource::Embedded,
        ..test_config()
    })
    .await;
    let audio = beat2_16k(3.0);
    let run = |seed: Option<u64>| {
        let url = server.url();
        let audio = audio.clone();
        async move {
            let mut s = start(16_000, 1, AudioEncoding::PcmF32le);
            s.seed = seed;
            let bytes = s.audio.encode(&audio);
            stream_session(&url, &s, &bytes, 16_000 * 4).await.frames()
        }
    };
    let (a, b, c, none) = (
        run(Some(7)).await,
        run(Some(7)).await,
        run(Some(8)).await,
        run(None).await,
    );
    assert_eq!(a.len(), 90);
    assert_eq!(a, b, "the same seed repeats the motion");
    let diff = |x: &[Vec<f32>], y: &[Vec<f32>]| {
        x.iter()
            .zip(y)
            .flat_map(|(p, q)| p.iter().zip(q))
            .map(|(p, q)| (p - q).abs())
            .fold(0f32, f32::max)
    };
    assert!(
        diff(&a, &c) > 0.05,
        "another seed, other motion: {}",
        diff(&a, &c)
    );
    assert!(diff(&a, &none) > 0.05, "no seed is seed 0, not 7");
    server.shutdown().await.unwrap();
}
