//! What the stream model's f16 key/value caches change against f32 ones: runs a whole clip
//! through `StreamModel::offline` with keys and values rounded to f16 (the model as defined)
//! and with them kept in f32 (`set_exact_kv_reference`), and prints the largest absolute
//! difference of the output frames, per field (poses as axis-angle and as rotation
//! matrices, expressions, translation, contacts). Also streams the clip in 20 ms chunks and
//! prints its difference to both.
//!
//! `cargo run --release -p mambatalk-model --example kv_f16_error -- server/weights/default.safetensors tests/data/beat2/2_scott_0_1_1.wav [speaker]`

use candle_core::Device;
use mambatalk_model::rotation::axis_angles_to_matrices;
use mambatalk_model::stream::session::{Frame, SessionConfig, StreamModel, StreamSession};
use mambatalk_model::transformer::set_exact_kv_reference;

/// Largest absolute differences: axis-angle poses, rotation matrices, expressions,
/// translation, contacts.
fn diffs(a: &[Frame], b: &[Frame]) -> [f32; 5] {
    assert_eq!(a.len(), b.len());
    let mut d = [0f32; 5];
    let mut up = |i: usize, x: &[f32], y: &[f32]| {
        for (p, q) in x.iter().zip(y) {
            d[i] = d[i].max((p - q).abs());
        }
    };
    for (x, y) in a.iter().zip(b) {
        up(0, &x.poses, &y.poses);
        up(
            1,
            &axis_angles_to_matrices(&x.poses),
            &axis_angles_to_matrices(&y.poses),
        );
        up(2, &x.expressions, &y.expressions);
        up(3, &x.trans, &y.trans);
        up(4, &x.contacts, &y.contacts);
    }
    d
}

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let model = args
        .next()
        .unwrap_or("server/weights/default.safetensors".into());
    let wav = args
        .next()
        .unwrap_or("tests/data/beat2/2_scott_0_1_1.wav".into());
    let speaker: u32 = args.next().map_or(Ok(1), |s| s.parse())?;
    let model = StreamModel::from_checkpoint(model.as_ref(), &Device::Cpu)?;
    let pcm = mambatalk_model::data::wav::read_wav_16k_mono(&wav)?;
    let cfg = SessionConfig {
        speaker,
        ..Default::default()
    };
    let t = std::time::Instant::now();
    let f16 = model.offline(&pcm, &cfg)?;
    let secs = t.elapsed().as_secs_f64();
    set_exact_kv_reference(true);
    let f32 = model.offline(&pcm, &cfg)?;
    set_exact_kv_reference(false);
    let mut s = StreamSession::new(&model, cfg)?;
    let mut live = vec![];
    for c in pcm.chunks(320) {
        live.extend(s.push_pcm(c)?);
    }
    live.extend(s.finish()?);
    println!(
        "{} frames ({:.1} s of audio, offline run {secs:.2} s)",
        f16.len(),
        pcm.len() as f64 / 16000.0
    );
    println!("max |diff|: poses (axis-angle), rotation matrices, expressions, trans, contacts");
    println!("offline f16 vs offline f32: {:?}", diffs(&f16, &f32));
    println!("stream (f16) vs offline f16: {:?}", diffs(&live, &f16));
    println!("stream (f16) vs offline f32: {:?}", diffs(&live, &f32));
    Ok(())
}
