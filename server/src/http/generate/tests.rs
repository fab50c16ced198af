//! Unit tests of `POST /v1/generate`: parameters, word parts, decoding, error bodies.

#![allow(clippy::unwrap_used)]

use axum::body::Bytes;
use axum::http::{StatusCode, header};
use axum::response::IntoResponse;
use mambatalk_protocol::{RotationFormat, Word};
use serde_json::json;

use super::body::safe_stem;
use super::decode::{MAX_INPUT_RATE, MIN_INPUT_RATE, decode_audio};
use super::params::{ExportFormat, Params, parse_query};
use super::words::{parse_textgrid_part, parse_words_part};
use crate::error::ApiError;
use crate::resample::StreamResampler;

fn pairs(q: &str) -> Vec<(String, String)> {
    parse_query(q).unwrap()
}

/// A WAV file of interleaved samples (written with hound): PCM16 quantised as the
/// protocol's `pcm_s16le` encoder does, or 32-bit float when `float`.
fn wav(samples: &[f32], rate: u32, channels: u16, float: bool) -> Bytes {
    let format = if float {
        hound::SampleFormat::Float
    } else {
        hound::SampleFormat::Int
    };
    let spec = hound::WavSpec {
        channels,
        sample_rate: rate,
        bits_per_sample: if float { 32 } else { 16 },
        sample_format: format,
    };
    let mut out = std::io::Cursor::new(Vec::new());
    let mut w = hound::WavWriter::new(&mut out, spec).unwrap();
    if float {
        samples.iter().for_each(|&s| w.write_sample(s).unwrap());
    } else {
        let pcm =
            mambatalk_protocol::encode_pcm(samples, mambatalk_protocol::AudioEncoding::PcmS16le);
        pcm.chunks_exact(2)
            .for_each(|b| w.write_sample(i16::from_le_bytes([b[0], b[1]])).unwrap());
    }
    w.finalize().unwrap();
    Bytes::from(out.into_inner())
}

fn tone(n: usize, rate: u32) -> Vec<f32> {
    (0..n)
        .map(|i| (i as f32 * 440.0 * std::f32::consts::TAU / rate as f32).sin() * 0.3)
        .collect()
}

#[test]
fn parameters_parse_and_refuse() {
    let p = Params::parse(&pairs("format=npz&speaker=3&intensity=1.5&model=x&seed=42")).unwrap();
    assert_eq!(
        (p.format, p.speaker, p.intensity, p.model.as_deref(), p.seed),
        (ExportFormat::Npz, 3, 1.5, Some("x"), 42)
    );
    let p = Params::parse(&pairs(
        "rotation=quaternion&contacts=true&face=0&quaternion_order=wxyz",
    ))
    .unwrap();
    assert_eq!(p.rotation, RotationFormat::Quaternion);
    assert!(p.channels.contacts && !p.channels.face);
    assert_eq!(Params::parse(&[]).unwrap(), Params::default());
    for bad in [
        "format=wav",
        "formt=npz",
        "speaker=25",
        "speaker=alice",
        "intensity=3",
        "intensity=nan",
        "seed=1.5",
        "seed=x",
        "stream=maybe",
        "format=npz&stream=true",
        "format=bvh&rotation=matrix",
        "format=json&format=npz",
        "quaternion_order=xyzw",
        "body=false&hands=false&face=false&trans=false",
        "model=",
    ] {
        let e = Params::parse(&pairs(bad)).unwrap_err();
        assert_eq!(e.code(), "bad_parameter", "{bad}");
        assert_eq!(e.status(), StatusCode::BAD_REQUEST);
    }
    assert_eq!(
        pairs("a=x%20y+z&b=%C3%A9"),
        [("a".into(), "x y z".into()), ("b".into(), "é".into())]
    );
    assert!(parse_query("a=%zz").is_err());
    assert!(parse_query("a=%C3").is_err());
}

#[test]
fn words_parts_in_every_shape() {
    let w = parse_words_part(r#"[{"word":"hi","start":0.1,"end":0.4}]"#).unwrap();
    assert_eq!(
        w,
        [Word {
            word: "hi".into(),
            start: 0.1,
            end: 0.4
        }]
    );
    let w = parse_words_part(r#"{"alignment":{"chars":["h","i"," ","y","o"],"charStartTimesMs":[0,100,200,300,400],"charDurationsMs":[100,100,100,100,100]}}"#).unwrap();
    assert_eq!(w.len(), 2);
    let w = parse_words_part("{\"time\":6,\"type\":\"word\",\"value\":\"Hello\"}\n{\"time\":732,\"type\":\"word\",\"value\":\"world\"}\n").unwrap();
    assert_eq!(w.len(), 2);
    assert!((w[0].end - 0.732).abs() < 1e-9);
    let w = parse_words_part(
        r#"{"word_boundaries":[{"text":"hi","audio_offset":1000000,"duration":2000000}]}"#,
    )
    .unwrap();
    assert!((w[0].start - 0.1).abs() < 1e-9);
    for bad in [
        r#"[{"word":"x","start":0.5,"end":0.1}]"#,
        r#"[{"word":"x","start":-1,"end":0.1}]"#,
        "not json",
        "42",
        r#"{"nothing":1}"#,
    ] {
        assert_eq!(
            parse_words_part(bad).unwrap_err().code(),
            "bad_words",
            "{bad}"
        );
    }
}

#[test]
fn textgrid_words_tier() {
    let tg = "File type = \"ooTextFile\"\nObject class = \"TextGrid\"\n\nxmin = 0\nxmax = 2\ntiers? <exists>\nsize = 2\nitem []:\n\
        item [1]:\n class = \"IntervalTier\"\n name = \"phones\"\n xmin = 0\n xmax = 2\n intervals: size = 1\n intervals [1]:\n xmin = 0\n xmax = 2\n text = \"a\"\n\
        item [2]:\n class = \"IntervalTier\"\n name = \"words\"\n xmin = 0\n xmax = 2\n intervals: size = 3\n\
        intervals [1]:\n xmin = 0\n xmax = 0.5\n text = \"\"\n intervals [2]:\n xmin = 0.5\n xmax = 1.2\n text = \"hello\"\n\
        intervals [3]:\n xmin = 1.2\n xmax = 2\n text = \"world\"\n";
    let w = parse_textgrid_part(tg.as_bytes()).unwrap();
    assert_eq!(
        w,
        [
            Word {
                word: "hello".into(),
                start: 0.5,
                end: 1.2
            },
            Word {
                word: "world".into(),
                start: 1.2,
                end: 2.0
            }
        ]
    );
    assert_eq!(
        parse_textgrid_part(b"garbage").unwrap_err().code(),
        "bad_textgrid"
    );
}

#[test]
fn wav_decodes_like_the_websocket_path() {
    // 48 kHz stereo PCM16: the same samples as protocol decoding + downmix + resampler.
    let mono = tone(4800 * 3 + 17, 48_000);
    let stereo: Vec<f32> = mono.iter().flat_map(|&s| [s, s * 0.5]).collect();
    let file = wav(&stereo, 48_000, 2, false);
    let d = decode_audio(file, &["wav"], 60).unwrap();
    assert_eq!(
        (d.sample_rate, d.channels, d.samples),
        (48_000, 2, mono.len() as u64)
    );
    let format = mambatalk_protocol::AudioFormat {
        sample_rate: 48_000,
        channels: 2,
        encoding: mambatalk_protocol::AudioEncoding::PcmS16le,
    };
    let bytes = format.encode(&stereo);
    let mut rs = StreamResampler::new(48_000).unwrap();
    let mut expected = Vec::new();
    for chunk in bytes.chunks(960 * 4) {
        expected.extend(rs.process(&format.decode_mono(chunk).unwrap()).unwrap());
    }
    expected.extend(rs.flush().unwrap());
    assert_eq!(d.pcm_16k, expected);
}

#[test]
fn float_wav_at_extreme_rates() {
    for rate in [
        MIN_INPUT_RATE,
        11_025,
        16_000,
        44_099,
        192_000,
        383_999,
        MAX_INPUT_RATE,
    ] {
        let x = tone(rate as usize / 2, rate);
        let d = decode_audio(wav(&x, rate, 1, true), &[], 60).unwrap();
        assert_eq!(d.samples, x.len() as u64, "{rate}");
        assert_eq!(
            d.pcm_16k.len() as u64,
            crate::resample::resampled_len(x.len() as u64, rate),
            "{rate}"
        );
    }
    let e = decode_audio(wav(&tone(100, 2_000), 2_000, 1, true), &[], 60).unwrap_err();
    assert_eq!(e.code(), "unsupported_media");
}

#[test]
fn bad_audio_is_refused_with_the_right_code() {
    assert_eq!(
        decode_audio(Bytes::new(), &[], 60).unwrap_err().code(),
        "empty_audio"
    );
    let garbage = Bytes::from("this is not audio at all. ".repeat(400));
    assert_eq!(
        decode_audio(garbage, &["wav"], 60).unwrap_err().code(),
        "unsupported_media"
    );
    let mut truncated = wav(&tone(16_000, 16_000), 16_000, 1, false).to_vec();
    truncated.truncate(30);
    assert_eq!(
        decode_audio(Bytes::from(truncated), &[], 60)
            .unwrap_err()
            .code(),
        "unsupported_media"
    );
    let long = wav(&tone(16_000 * 3, 16_000), 16_000, 1, false);
    let e = decode_audio(long, &[], 2).unwrap_err();
    assert_eq!(
        (e.code(), e.status()),
        ("audio_too_long", StatusCode::PAYLOAD_TOO_LARGE)
    );
    let mut x = tone(1000, 16_000);
    x[500] = f32::NAN;
    assert_eq!(
        decode_audio(wav(&x, 16_000, 1, true), &[], 60)
            .unwrap_err()
            .code(),
        "non_finite_audio"
    );
    let empty = wav(&[], 16_000, 1, false);
    assert_eq!(
        decode_audio(empty, &[], 60).unwrap_err().code(),
        "empty_audio"
    );
    // Random bytes behind a valid RIFF header: no panic, a clean refusal or a decode.
    let mut noisy = wav(&tone(1000, 16_000), 16_000, 1, false).to_vec();
    for (i, b) in noisy.iter_mut().enumerate().skip(20).take(30) {
        *b = (i * 37 % 251) as u8;
    }
    let _ = decode_audio(Bytes::from(noisy), &[], 60);
}

#[test]
fn error_bodies_are_json() {
    let e = ApiError::BodyTooLarge("too big".into());
    assert_eq!(
        e.to_json(),
        json!({"error": {"code": "body_too_large", "message": "too big"}})
    );
    let r = e.into_response();
    assert_eq!(r.status(), StatusCode::PAYLOAD_TOO_LARGE);
    assert_eq!(
        r.headers().get(header::CONTENT_TYPE).unwrap(),
        "application/json"
    );
    let r = ApiError::BodyTimeout("slow".into()).into_response();
    assert_eq!(r.status(), StatusCode::REQUEST_TIMEOUT);
    assert_eq!(r.headers().get(header::CONNECTION).unwrap(), "close");
    assert_eq!(
        safe_stem("../dir/My File (1).wav").as_deref(),
        Some("MyFile1")
    );
    assert_eq!(safe_stem("...").as_deref(), None);
    assert_eq!(safe_stem("take.2.flac").as_deref(), Some("take.2"));
    assert_eq!(safe_stem("").as_deref(), None);
}

/// A job runs on the inference workers: `frame_count` frames, contiguous from 0, and the
/// same frames every time for the same audio.
#[tokio::test]
async fn a_job_on_the_workers_gives_every_frame_deterministically() {
    use mambatalk_model::stream::session::Frame;
    use std::sync::Arc;

    let model = Arc::new(crate::config::seeded_model(7).unwrap());
    let config = crate::Config {
        model: crate::ModelSource::Loaded {
            model: model.clone(),
            trained: false,
            id: "test".into(),
        },
        workers: 1,
        web_root: None,
        ..crate::Config::default()
    };
    let state = crate::AppState::new(config, model).unwrap();
    let samples = 16_000 * 2 + 77;
    let decoded = decode_audio(wav(&tone(samples, 16_000), 16_000, 1, true), &[], 60).unwrap();
    let total = mambatalk_protocol::frame_count(samples as u64, 16_000);
    let run = || async {
        let job = super::job::Job::new(&state, decoded.clone(), Vec::new(), &Params::default());
        job.collect().await.unwrap()
    };
    let first: Vec<Frame> = run().await;
    assert_eq!(first.len() as u64, total);
    assert!(first.iter().enumerate().all(|(i, f)| f.index == i as u64));
    let second = run().await;
    assert!(first.iter().zip(&second).all(|(a, b)| a.poses == b.poses));
}
