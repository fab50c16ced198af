//! Official windowed inference end to end, on seeded random weights at small widths.

use candle_core::{DType, Device};
use mambatalk_model::audio::official_features;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::generator::GeneratorConfig;
use mambatalk_model::pipeline::{Motion, OfficialInput, OfficialModel, official_output_frames};
use mambatalk_model::vq::VqConfig;
use mambatalk_model::weights::seeded_var_builder;

fn small_config() -> ModelConfig {
    let k = 32;
    let vq = |layers, dims, codebook| VqConfig {
        layers,
        width: k,
        dims,
        codebook,
        beta: 1.0,
        causal: false,
    };
    ModelConfig {
        generator: GeneratorConfig {
            hidden_size: 64,
            audio_f: 64,
            motion_f: 32,
            vae_codebook_size: k,
            word_index_num: 50,
            ..GeneratorConfig::official()
        },
        face: vq(2, 106, k),
        upper: vq(2, 78, k),
        hands: vq(2, 180, k),
        lower: vq(4, 61, k),
        global: vq(4, 61, 0),
        words: Vec::new(),
    }
}

fn model() -> OfficialModel {
    let dev = Device::Cpu;
    let vbs = std::array::from_fn(|i| seeded_var_builder(100 + i as u64, DType::F32, &dev));
    OfficialModel::from_var_builders(small_config(), vbs).expect("build")
}

/// A deterministic speech-like test signal: an amplitude-modulated chirp.
fn signal(samples: usize) -> Vec<f32> {
    (0..samples)
        .map(|i| {
            let t = i as f32 / 16000.0;
            let env = (0.5 + 0.5 * (t * 3.0).sin()).powi(2);
            env * (t * (200.0 + 50.0 * t) * std::f32::consts::TAU).sin() * 0.3
        })
        .collect()
}

#[test]
fn windowed_inference_produces_the_official_frame_count_and_finite_motion() {
    let model = model();
    let seconds = 5;
    let x = signal(16000 * seconds);
    let features = official_features(&x, None).expect("features");
    let seed = Motion {
        trans: [0.1f32, 0.9, -0.2].repeat(4),
        ..Motion::rest(4)
    };
    let frames = 30 * seconds;
    let input = OfficialInput {
        audio: &features,
        frames,
        words: None,
        speaker: 1,
        seed: &seed,
    };
    let m = model.infer(&input).expect("infer");
    assert_eq!(m.frames, official_output_frames(frames, 64, 4));
    assert_eq!(m.frames, 124);
    assert_eq!(m.poses.len(), m.frames * 165);
    assert_eq!(m.expressions.len(), m.frames * 100);
    assert_eq!(m.trans.len(), m.frames * 3);
    assert_eq!(m.contacts.len(), m.frames * 4);
    for v in m
        .poses
        .iter()
        .chain(&m.expressions)
        .chain(&m.trans)
        .chain(&m.contacts)
    {
        assert!(v.is_finite());
    }
    // Eyes are never generated; x and z start at the seed's first frame.
    for t in 0..m.frames {
        assert!(
            m.poses[t * 165 + 69..t * 165 + 75]
                .iter()
                .all(|&v| v == 0.0)
        );
    }
    assert_eq!(m.trans[0], 0.1);
    assert_eq!(m.trans[2], -0.2);
    // Deterministic.
    assert_eq!(model.infer(&input).expect("infer again"), m);
    // Something moves: the random network is not constant over time.
    let first = &m.poses[..165];
    assert!((1..m.frames).any(|t| m.poses[t * 165..(t + 1) * 165] != *first));
}

#[test]
fn inputs_that_cannot_be_served_are_clear_errors() {
    let model = model();
    let x = signal(16000 * 3);
    let features = official_features(&x, None).expect("features");
    let seed = Motion::rest(4);
    let ok = OfficialInput {
        audio: &features,
        frames: 90,
        words: None,
        speaker: 1,
        seed: &seed,
    };
    assert!(
        model
            .infer(&OfficialInput {
                frames: 40,
                ..ok.clone()
            })
            .is_err(),
        "shorter than a window"
    );
    assert!(
        model
            .infer(&OfficialInput {
                speaker: 25,
                ..ok.clone()
            })
            .is_err(),
        "speaker out of range"
    );
    let words = vec![999u32; 90];
    assert!(
        model
            .infer(&OfficialInput {
                words: Some(&words),
                ..ok.clone()
            })
            .is_err(),
        "word id outside vocab"
    );
    let mut bad = features.clone();
    bad[10] = f32::NAN;
    assert!(
        model
            .infer(&OfficialInput {
                audio: &bad,
                ..ok.clone()
            })
            .is_err(),
        "NaN audio"
    );
    let short_seed = Motion::rest(2);
    assert!(
        model
            .infer(&OfficialInput {
                seed: &short_seed,
                ..ok.clone()
            })
            .is_err(),
        "seed too short"
    );
    assert!(model.infer(&ok).is_ok());
}

/// The official model served live: feeding the features in chunks gives the frames of the
/// offline windowed inference, and frames only leave once certain.
#[test]
fn official_session_streams_the_windowed_inference() {
    use mambatalk_model::pipeline::OfficialSession;
    let model = model();
    let seconds = 9;
    let x = signal(16000 * seconds + 777);
    let features = official_features(&x, None).expect("features");
    let seed = Motion {
        trans: [0.2f32, 0.8, 0.1].repeat(4),
        ..Motion::rest(4)
    };
    let frames = x.len() * 30 / 16000;
    let offline = model
        .infer(&OfficialInput {
            audio: &features,
            frames,
            words: None,
            speaker: 2,
            seed: &seed,
        })
        .expect("infer");
    let mut live = OfficialSession::new(&model, 2, &seed).expect("session");
    let mut out = vec![];
    for chunk in features.chunks(3 * 1601) {
        out.extend(live.push_features(chunk).expect("push"));
    }
    let before_finish = out.len();
    out.extend(live.finish().expect("finish"));
    assert!(before_finish > 0 && before_finish < out.len());
    assert_eq!(out.len(), offline.frames);
    let m = mambatalk_model::rotation::axis_angles_to_matrices;
    let mut worst = 0f32;
    for (t, f) in out.iter().enumerate() {
        assert_eq!(f.index as usize, t);
        let a = m(&f.poses);
        let b = m(&offline.poses[t * 165..(t + 1) * 165]);
        let rest = f.expressions.iter().chain(&f.trans).chain(&f.contacts).zip(
            offline.expressions[t * 100..(t + 1) * 100]
                .iter()
                .chain(&offline.trans[t * 3..t * 3 + 3])
                .chain(&offline.contacts[t * 4..t * 4 + 4]),
        );
        for (p, q) in a.iter().zip(&b).chain(rest) {
            worst = worst.max((p - q).abs());
        }
    }
    assert!(worst < 1e-4, "max diff {worst}");
    assert!(
        live.latency_samples() > 16000 * 2 && live.latency_samples() < 16000 * 3,
        "latency {}",
        live.latency_samples()
    );
}
