//! The stream model's attention caches hold keys and values in f16: what that costs against
//! f32 caches on the shipped model and a real clip, and what a cache weighs. (Its own test
//! binary: `set_exact_kv_reference` is process-wide.)

use candle_core::Device;
use mambatalk_model::rotation::axis_angles_to_matrices;
use mambatalk_model::stream::session::{Frame, SessionConfig, StreamModel};
use mambatalk_model::transformer::{KvCache, set_exact_kv_reference};

/// Largest absolute difference of two frame sequences: poses as rotation matrices (axis-angle
/// near pi is ill-conditioned), expressions, translation, contacts.
fn frame_diff(a: &[Frame], b: &[Frame]) -> f32 {
    assert_eq!(a.len(), b.len());
    let m = axis_angles_to_matrices;
    let mut d = 0f32;
    for (x, y) in a.iter().zip(b) {
        let (mx, my) = (m(&x.poses), m(&y.poses));
        let xs = mx
            .iter()
            .chain(&x.expressions)
            .chain(&x.trans)
            .chain(&x.contacts);
        let ys = my
            .iter()
            .chain(&y.expressions)
            .chain(&y.trans)
            .chain(&y.contacts);
        for (p, q) in xs.zip(ys) {
            d = d.max((p - q).abs());
        }
    }
    d
}

/// The shipped model on the whole BEAT2 sample (64 s), offline, f16 against f32 keys and
/// values: measured 1.2e-4 (rotation matrices; axis-angle 1.2e-4, expressions 0, translation
/// 2.3e-5, contacts 1.4e-4). The bound leaves a margin of about 4x; the difference must not be
/// zero either (the rounding is on).
#[test]
fn f16_caches_stay_close_to_f32_caches_on_the_shipped_model() {
    let dir = env!("CARGO_MANIFEST_DIR");
    let path = format!("{dir}/../server/weights/default.safetensors");
    let model = StreamModel::from_checkpoint(path.as_ref(), &Device::Cpu).expect("model");
    let wav = format!("{dir}/../tests/data/beat2/2_scott_0_1_1.wav");
    let pcm = mambatalk_model::data::wav::read_wav_16k_mono(wav).expect("sample wav");
    let cfg = SessionConfig {
        speaker: 1,
        ..Default::default()
    };
    let f16 = model.offline(&pcm, &cfg).expect("offline");
    set_exact_kv_reference(true);
    let f32 = model.offline(&pcm, &cfg);
    set_exact_kv_reference(false);
    let f32 = f32.expect("offline, f32 keys and values");
    assert!(f16.len() > 1900);
    let d = frame_diff(&f16, &f32);
    assert!(d > 0.0, "f16 keys and values changed nothing");
    assert!(d < 5e-4, "f16 caches moved the output by {d}");
}

/// A cache weighs two f16 values per element of its window (keys padded to 16 slots).
#[test]
fn a_cache_holds_its_window_in_f16() {
    assert_eq!(KvCache::new(32, 128).size_bytes(), 32 * 128 * 2 * 2);
    assert_eq!(KvCache::new(20, 8).size_bytes(), (32 + 20) * 8 * 2);
}
