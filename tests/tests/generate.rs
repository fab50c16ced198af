//! `POST /v1/generate` against a real server with a real HTTP client: the batch frames equal
//! the websocket stream of the same audio, every output format round-trips, every audio
//! container decodes, NDJSON streams progress, and every refusal is the documented JSON error.

#![allow(clippy::unwrap_used)]

use std::io::Cursor;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::stream::session::SessionConfig;
use mambatalk_protocol::{
    AudioEncoding, ChannelGroup, FrameBatch, OutputFormat, RotationFormat, frame_count, time_code,
};
use mambatalk_tests::*;
use reqwest::multipart::{Form, Part};
use serde_json::Value;

/// A WAV file of interleaved samples (written with hound): PCM of `bits` 16/24/32, quantised
/// by rounding `s * 2^(bits-1)`, or 32-bit float when `float`.
fn wav_file(samples: &[f32], rate: u32, channels: u16, bits: u16, float: bool) -> Vec<u8> {
    let format = if float {
        hound::SampleFormat::Float
    } else {
        hound::SampleFormat::Int
    };
    let spec = hound::WavSpec {
        channels,
        sample_rate: rate,
        bits_per_sample: bits,
        sample_format: format,
    };
    let mut out = Cursor::new(Vec::new());
    let mut w = hound::WavWriter::new(&mut out, spec).unwrap();
    let full = f64::from(1u32 << (bits - 1));
    for &s in samples {
        if float {
            w.write_sample(s).unwrap();
        } else {
            w.write_sample(
                (f64::from(s.clamp(-1.0, 1.0)) * full)
                    .round()
                    .clamp(-full, full - 1.0) as i32,
            )
            .unwrap();
        }
    }
    w.finalize().unwrap();
    out.into_inner()
}

/// A PCM16 WAV of exactly the samples `AudioFormat::encode` turns `samples` into.
fn wav_s16(samples: &[f32], rate: u32, channels: u16) -> Vec<u8> {
    let s16: Vec<f32> = mambatalk_protocol::decode_pcm(
        &mambatalk_protocol::encode_pcm(samples, AudioEncoding::PcmS16le),
        AudioEncoding::PcmS16le,
        1,
    )
    .unwrap();
    wav_file(&s16, rate, channels, 16, false)
}

/// The source of the committed fixtures in `tests/data/audio/` (see its README): the first
/// 2 s of the BEAT2 sample, linearly resampled to `rate`, stereo if asked, quantised to PCM16.
fn fixture_source(rate: u32, channels: u16) -> Vec<f32> {
    let mono = resample_linear(&beat2_16k(2.0), 16_000, rate);
    let x = if channels == 2 {
        to_stereo(&mono)
    } else {
        mono
    };
    mambatalk_protocol::decode_pcm(
        &mambatalk_protocol::encode_pcm(&x, AudioEncoding::PcmS16le),
        AudioEncoding::PcmS16le,
        1,
    )
    .unwrap()
}

fn audio_fixture(name: &str) -> Vec<u8> {
    std::fs::read(PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/data/audio")).join(name))
        .unwrap()
}

/// Writes the PCM16 WAV sources of the fixtures into `$MAMBATALK_FIXTURE_DIR` (run once, by
/// hand, before encoding them; see `tests/data/audio/README.md`).
#[test]
#[ignore = "writes fixture sources; run by hand"]
fn write_fixture_sources() {
    let dir =
        PathBuf::from(std::env::var("MAMBATALK_FIXTURE_DIR").expect("set MAMBATALK_FIXTURE_DIR"));
    for (name, rate, channels) in [
        ("src_22050_mono.wav", 22_050, 1),
        ("src_44100_mono.wav", 44_100, 1),
        ("src_48000_stereo.wav", 48_000, 2),
    ] {
        std::fs::write(
            dir.join(name),
            wav_file(&fixture_source(rate, channels), rate, channels, 16, false),
        )
        .unwrap();
    }
}

fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(300))
        .build()
        .unwrap()
}

/// POSTs a raw audio body with a query string.
async fn post_raw(
    server: &TestServer,
    query: &str,
    content_type: &str,
    body: Vec<u8>,
) -> reqwest::Response {
    client()
        .post(server.http(&format!("/v1/generate{query}")))
        .header("content-type", content_type)
        .body(body)
        .send()
        .await
        .unwrap()
}

/// Expects a JSON error with `status` and `code`.
async fn expect_error(response: reqwest::Response, status: u16, code: &str) -> String {
    assert_eq!(response.status().as_u16(), status, "status");
    assert_eq!(
        response.headers().get("content-type").unwrap(),
        "application/json"
    );
    let v: Value = serde_json::from_str(&response.text().await.unwrap()).unwrap();
    assert_eq!(v["error"]["code"], code, "{v}");
    let message = v["error"]["message"].as_str().unwrap().to_owned();
    assert!(!message.is_empty());
    message
}

/// A JSON result: metadata and the frames of `batch`.
async fn json_result(response: reqwest::Response) -> (Value, FrameBatch) {
    assert_eq!(response.status().as_u16(), 200, "status");
    assert_eq!(
        response.headers().get("content-type").unwrap(),
        "application/json"
    );
    let v: Value = serde_json::from_str(&response.text().await.unwrap()).unwrap();
    let batch = FrameBatch::from_json(&v["batch"].to_string()).unwrap();
    (v, batch)
}

fn batch_frames(b: &FrameBatch) -> Vec<Vec<f32>> {
    (0..b.count())
        .map(|i| b.frame(i).unwrap().to_vec())
        .collect()
}

fn max_abs_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!(a.len(), b.len(), "frame counts differ");
    a.iter()
        .zip(b)
        .flat_map(|(x, y)| x.iter().zip(y).map(|(p, q)| (p - q).abs()))
        .fold(0.0, f32::max)
}

/// The frames a direct session gives for `audio` as [`short_wav`] stores it (PCM16).
fn short_wav_frames(audio: &[f32]) -> Vec<mambatalk_model::stream::session::Frame> {
    let pcm = mambatalk_protocol::decode_pcm(
        &mambatalk_protocol::encode_pcm(audio, AudioEncoding::PcmS16le),
        AudioEncoding::PcmS16le,
        1,
    )
    .unwrap();
    expected_frames(&pcm, 16_000, SessionConfig::default())
}

/// A small WAV (16 kHz mono PCM16) of the first `seconds` of the BEAT2 sample.
fn short_wav(seconds: f64) -> (Vec<f32>, Vec<u8>) {
    let audio = beat2_16k(seconds);
    let bytes = wav_s16(&audio, 16_000, 1);
    (audio, bytes)
}

/// A small request completes: the server still serves after a refusal.
async fn assert_generates(server: &TestServer) {
    let (audio, wav) = short_wav(0.5);
    let (v, batch) = json_result(post_raw(server, "", "audio/wav", wav).await).await;
    assert_eq!(
        v["total_frames"].as_u64(),
        Some(frame_count(audio.len() as u64, 16_000))
    );
    assert_eq!(
        batch.count() as u64,
        frame_count(audio.len() as u64, 16_000)
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_stream_equals_generate_on_the_same_wav() {
    let server = TestServer::start(test_config()).await;
    // The whole BEAT2 sample, 48 kHz stereo PCM16: streamed in 20 ms chunks, and as one WAV file.
    let audio = resample_linear(&beat2_16k(70.0), 16_000, 48_000);
    let mut s = start(48_000, 2, AudioEncoding::PcmS16le);
    s.output.format = OutputFormat::Binary;
    let stereo = to_stereo(&audio);
    let bytes = s.audio.encode(&stereo);
    let t0 = Instant::now();
    let t = stream_session(&server.url(), &s, &bytes, 960 * 4).await;
    let ws_seconds = t0.elapsed().as_secs_f64();
    let n = audio.len() as u64;
    check_completed(&t, n, 48_000);

    let t0 = Instant::now();
    let (v, batch) =
        json_result(post_raw(&server, "", "audio/wav", wav_s16(&stereo, 48_000, 2)).await).await;
    let http_seconds = t0.elapsed().as_secs_f64();
    eprintln!(
        "{:.1} s of 48 kHz stereo audio: websocket {ws_seconds:.2} s, POST /v1/generate {http_seconds:.2} s",
        n as f64 / 48_000.0
    );
    assert_eq!(v["sample_rate"], 48_000);
    assert_eq!(v["channels"], 2);
    assert_eq!(v["total_samples"].as_u64(), Some(n));
    assert_eq!(v["total_frames"].as_u64(), Some(frame_count(n, 48_000)));
    assert_eq!(v["model"], "test-random");
    assert_eq!(batch.count() as u64, frame_count(n, 48_000), "frame count");
    assert_eq!(
        batch.count(),
        t.indices().len(),
        "same frame count as the websocket"
    );
    assert_eq!(batch.time_codes(), &t.time_codes()[..], "same time codes");
    let diff = max_abs_diff(&batch_frames(&batch), &t.frames());
    if mambatalk_model::nn::few_row_kernel_rows() > 0 {
        // PROTOCOL §14.6: the job's rows go through the live frames' kernels.
        assert_eq!(diff, 0.0, "the job's frames differ from the websocket's");
    } else {
        assert!(diff <= 1e-5, "max difference {diff}");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_npz_and_bvh_round_trip() {
    let server = TestServer::start(test_config()).await;
    let (audio, wav) = short_wav(3.0);
    let n = audio.len() as u64;
    let total = frame_count(n, 16_000);
    let expected = short_wav_frames(&audio);

    // json (default format), default layout: body, hands, face, trans in axis-angle.
    let (v, batch) =
        json_result(post_raw(&server, "?format=json", "audio/wav", wav.clone()).await).await;
    assert_eq!(v["fps"], 30);
    assert_eq!(v["total_frames"].as_u64(), Some(total));
    assert_eq!(v["layout"]["floats_per_frame"], 75 + 90 + 100 + 3);
    assert_eq!(v["joint_names"].as_array().unwrap().len(), 55);
    assert_eq!(v["expression_names"].as_array().unwrap().len(), 100);
    assert_eq!(v["rotation"], "axis_angle");
    assert_eq!(batch.first(), 0);
    assert_eq!(batch.count() as u64, total);
    assert!(
        batch
            .time_codes()
            .iter()
            .enumerate()
            .all(|(i, c)| *c == time_code(i as u64, 16_000))
    );
    let diff = max_diff(&batch_frames(&batch), &expected);
    assert!(diff <= 1e-5, "max difference to a direct session {diff}");

    // json with quaternions, contacts and joint positions.
    let (v, q) = json_result(
        post_raw(
            &server,
            "?rotation=quaternion&contacts=true&joint_positions=true&face=false",
            "audio/wav",
            wav.clone(),
        )
        .await,
    )
    .await;
    assert_eq!(v["layout"]["floats_per_frame"], 100 + 120 + 3 + 4 + 165);
    assert_eq!(q.count() as u64, total);
    for i in 0..q.count() {
        let body = q.group(i, ChannelGroup::Body).unwrap();
        assert!(
            body.chunks_exact(4)
                .all(|c| c[0] >= 0.0 && (c.iter().map(|x| x * x).sum::<f32>() - 1.0).abs() < 1e-4)
        );
        assert!(
            q.group(i, ChannelGroup::JointPositions)
                .unwrap()
                .iter()
                .all(|x| x.is_finite())
        );
    }
    assert_eq!(q.layout().rotation, RotationFormat::Quaternion);

    // npz: the BEAT2 keys, shapes and dtypes; poses/expressions/trans equal the JSON frames.
    let r = post_raw(&server, "?format=npz", "audio/wav", wav.clone()).await;
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(
        r.headers().get("content-type").unwrap(),
        "application/octet-stream"
    );
    assert!(
        r.headers()
            .get("content-disposition")
            .unwrap()
            .to_str()
            .unwrap()
            .contains(".npz")
    );
    assert_eq!(
        r.headers()
            .get("x-mambatalk-frames")
            .unwrap()
            .to_str()
            .unwrap(),
        total.to_string()
    );
    let bytes = r.bytes().await.unwrap().to_vec();
    let mut npz = npyz::npz::NpzArchive::new(Cursor::new(bytes)).unwrap();
    let mut names: Vec<String> = npz.array_names().map(str::to_owned).collect();
    names.sort();
    assert_eq!(
        names,
        [
            "betas",
            "expressions",
            "gender",
            "mocap_frame_rate",
            "model",
            "poses",
            "trans"
        ]
    );
    let arr = npz.by_name("poses").unwrap().unwrap();
    assert_eq!(arr.shape(), &[total, 165]);
    let poses: Vec<f32> = arr.into_vec().unwrap();
    let arr = npz.by_name("expressions").unwrap().unwrap();
    assert_eq!(arr.shape(), &[total, 100]);
    let expressions: Vec<f64> = arr.into_vec().unwrap();
    let arr = npz.by_name("trans").unwrap().unwrap();
    assert_eq!(arr.shape(), &[total, 3]);
    let trans: Vec<f64> = arr.into_vec().unwrap();
    let arr = npz.by_name("betas").unwrap().unwrap();
    assert_eq!(arr.shape(), &[300]);
    assert!(arr.into_vec::<f32>().unwrap().iter().all(|b| *b == 0.0));
    assert_eq!(
        npz.by_name("model")
            .unwrap()
            .unwrap()
            .into_vec::<String>()
            .unwrap(),
        ["smplx2020"]
    );
    assert_eq!(
        npz.by_name("gender")
            .unwrap()
            .unwrap()
            .into_vec::<String>()
            .unwrap(),
        ["neutral"]
    );
    let rate = npz.by_name("mocap_frame_rate").unwrap().unwrap();
    assert_eq!(rate.shape(), &[] as &[u64]);
    assert_eq!(rate.into_vec::<i32>().unwrap(), [30]);
    for (i, f) in batch_frames(&batch).iter().enumerate() {
        assert_eq!(
            &poses[i * 165..(i + 1) * 165],
            &f[..165],
            "poses of frame {i}"
        );
        assert!(
            expressions[i * 100..(i + 1) * 100]
                .iter()
                .zip(&f[165..265])
                .all(|(a, b)| *a as f32 == *b)
        );
        assert!(
            trans[i * 3..(i + 1) * 3]
                .iter()
                .zip(&f[265..268])
                .all(|(a, b)| *a as f32 == *b)
        );
    }

    // bvh: parses with the SMPL-X hierarchy, one motion line per frame.
    let r = post_raw(&server, "?format=bvh", "audio/wav", wav).await;
    assert_eq!(r.status().as_u16(), 200);
    let bvh = Bvh::parse(&r.text().await.unwrap());
    assert_eq!(bvh.joints.len(), 55);
    let mut names = bvh.joints.clone();
    names.sort();
    let mut expected_names = mambatalk_protocol::JOINT_NAMES.map(str::to_owned).to_vec();
    expected_names.sort();
    assert_eq!(names, expected_names);
    assert_eq!(bvh.joints[0], "pelvis");
    assert_eq!(bvh.channels, 6 + 54 * 3);
    assert_eq!(bvh.frames.len() as u64, total);
    assert!((bvh.frame_time - 1.0 / 30.0).abs() < 1e-6);
    assert!(
        bvh.frames
            .iter()
            .all(|f| f.len() == bvh.channels && f.iter().all(|x| x.is_finite()))
    );
    // The root position channels are the absolute pelvis position: rest + trans.
    let rest = Skeleton::default_smplx().rest()[0];
    for (k, f) in bvh.frames.iter().enumerate() {
        for a in 0..3 {
            assert!((f[a] - f64::from(rest[a] + batch.frame(k).unwrap()[265 + a])).abs() < 1e-5);
        }
    }
    server.shutdown().await.unwrap();
}

/// What a minimal BVH reader gets from a file.
struct Bvh {
    joints: Vec<String>,
    channels: usize,
    frame_time: f64,
    frames: Vec<Vec<f64>>,
}

impl Bvh {
    /// Parses HIERARCHY (ROOT/JOINT names, OFFSET, CHANNELS, End Site, balanced braces) and MOTION.
    fn parse(text: &str) -> Bvh {
        let (hierarchy, motion) = text.split_once("\nMOTION\n").expect("no MOTION section");
        let mut tokens = hierarchy.split_whitespace();
        assert_eq!(tokens.next(), Some("HIERARCHY"));
        let (mut joints, mut channels, mut depth) = (Vec::new(), 0usize, 0i32);
        while let Some(tok) = tokens.next() {
            match tok {
                "ROOT" | "JOINT" => {
                    assert!(tok == "JOINT" || joints.is_empty(), "one ROOT, first");
                    joints.push(tokens.next().unwrap().to_owned());
                }
                "End" => assert_eq!(tokens.next(), Some("Site")),
                "OFFSET" => {
                    for _ in 0..3 {
                        assert!(tokens.next().unwrap().parse::<f64>().unwrap().is_finite());
                    }
                }
                "CHANNELS" => {
                    let k: usize = tokens.next().unwrap().parse().unwrap();
                    for _ in 0..k {
                        let c = tokens.next().unwrap();
                        assert!(
                            [
                                "Xposition",
                                "Yposition",
                                "Zposition",
                                "Xrotation",
                                "Yrotation",
                                "Zrotation"
                            ]
                            .contains(&c),
                            "{c}"
                        );
                    }
                    channels += k;
                }
                "{" => depth += 1,
                "}" => {
                    depth -= 1;
                    assert!(depth >= 0, "unbalanced braces");
                }
                other => panic!("unexpected token {other:?}"),
            }
        }
        assert_eq!(depth, 0, "unbalanced braces");
        let mut lines = motion.lines();
        let count: usize = lines
            .next()
            .unwrap()
            .strip_prefix("Frames:")
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        let frame_time: f64 = lines
            .next()
            .unwrap()
            .strip_prefix("Frame Time:")
            .unwrap()
            .trim()
            .parse()
            .unwrap();
        let frames: Vec<Vec<f64>> = lines
            .filter(|l| !l.trim().is_empty())
            .map(|l| l.split_whitespace().map(|v| v.parse().unwrap()).collect())
            .collect();
        assert_eq!(frames.len(), count, "Frames: line");
        Bvh {
            joints,
            channels,
            frame_time,
            frames,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wav_pcm16_24_32_and_float_give_the_same_frames() {
    let server = TestServer::start(test_config()).await;
    // PCM16 values, written exactly in every encoding: every file decodes to the same samples.
    let x = fixture_source(44_100, 2);
    let mut results = Vec::new();
    for (bits, float) in [(16, false), (24, false), (32, false), (32, true)] {
        let file = wav_file(&x, 44_100, 2, bits, float);
        let (v, batch) = json_result(post_raw(&server, "", "audio/wav", file).await).await;
        assert_eq!(v["sample_rate"], 44_100, "{bits} bits");
        assert_eq!(v["total_samples"].as_u64(), Some(x.len() as u64 / 2));
        results.push(batch_frames(&batch));
    }
    for r in &results[1..] {
        assert_eq!(max_abs_diff(r, &results[0]), 0.0);
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn flac_mp3_and_ogg_fixtures_decode() {
    let server = TestServer::start(test_config()).await;
    // FLAC is lossless: the same frames as the PCM16 WAV it was encoded from.
    let source = fixture_source(22_050, 1);
    let (_, wav) = json_result(
        post_raw(
            &server,
            "",
            "audio/wav",
            wav_file(&source, 22_050, 1, 16, false),
        )
        .await,
    )
    .await;
    let (v, flac) = json_result(
        post_raw(
            &server,
            "",
            "audio/flac",
            audio_fixture("speech_22050_mono.flac"),
        )
        .await,
    )
    .await;
    assert_eq!(
        (
            v["sample_rate"].as_u64(),
            v["channels"].as_u64(),
            v["codec"].as_str()
        ),
        (Some(22_050), Some(1), Some("flac"))
    );
    assert_eq!(v["total_samples"].as_u64(), Some(source.len() as u64));
    assert_eq!(max_abs_diff(&batch_frames(&flac), &batch_frames(&wav)), 0.0);

    // Lossy codecs: the right rate, channels and duration (within the codecs' padding).
    for (name, content_type, rate, channels) in [
        ("speech_44100_mono.mp3", "audio/mpeg", 44_100u64, 1u64),
        ("speech_48000_stereo.ogg", "audio/ogg", 48_000, 2),
    ] {
        // Raw body with its media type, and multipart with only a file name as hint.
        let (v, batch) =
            json_result(post_raw(&server, "", content_type, audio_fixture(name)).await).await;
        assert_eq!(
            (v["sample_rate"].as_u64(), v["channels"].as_u64()),
            (Some(rate), Some(channels)),
            "{name}"
        );
        let seconds = v["duration_seconds"].as_f64().unwrap();
        assert!((seconds - 2.0).abs() < 0.1, "{name}: {seconds} s");
        let samples = v["total_samples"].as_u64().unwrap();
        assert_eq!(
            batch.count() as u64,
            frame_count(samples, rate as u32),
            "{name}"
        );
        assert!(batch.values().iter().all(|x| x.is_finite()));
        let form = Form::new().part(
            "audio",
            Part::bytes(audio_fixture(name)).file_name(name.to_owned()),
        );
        let r = client()
            .post(server.http("/v1/generate"))
            .multipart(form)
            .send()
            .await
            .unwrap();
        let (v2, batch2) = json_result(r).await;
        assert_eq!(v2["total_samples"], v["total_samples"], "{name}");
        assert_eq!(
            max_abs_diff(&batch_frames(&batch2), &batch_frames(&batch)),
            0.0,
            "{name}"
        );
    }
    server.shutdown().await.unwrap();
}

/// Reads an NDJSON response into its lines.
async fn ndjson_lines(response: reqwest::Response) -> Vec<Value> {
    assert_eq!(response.status().as_u16(), 200);
    assert_eq!(
        response.headers().get("content-type").unwrap(),
        "application/x-ndjson"
    );
    let mut lines = Vec::new();
    let mut pending = Vec::new();
    let mut stream = response.bytes_stream();
    while let Some(chunk) = stream.next().await {
        pending.extend_from_slice(&chunk.unwrap());
        while let Some(pos) = pending.iter().position(|b| *b == b'\n') {
            let line: Vec<u8> = pending.drain(..=pos).collect();
            lines.push(serde_json::from_slice(&line).unwrap());
        }
    }
    assert!(pending.is_empty(), "the last line ends with a newline");
    lines
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ndjson_streams_progress_and_the_same_frames() {
    let server = TestServer::start(test_config()).await;
    let (audio, wav) = short_wav(4.5);
    let total = frame_count(audio.len() as u64, 16_000);
    let (_, whole) = json_result(post_raw(&server, "", "audio/wav", wav.clone()).await).await;
    let by_param =
        ndjson_lines(post_raw(&server, "?stream=true", "audio/wav", wav.clone()).await).await;
    let by_accept = ndjson_lines(
        client()
            .post(server.http("/v1/generate"))
            .header("accept", "application/x-ndjson")
            .body(wav)
            .send()
            .await
            .unwrap(),
    )
    .await;
    for lines in [by_param, by_accept] {
        assert_eq!(lines[0]["type"], "metadata");
        assert_eq!(lines[0]["total_frames"].as_u64(), Some(total));
        let last = lines.last().unwrap();
        assert_eq!(last["type"], "done", "{last}");
        assert_eq!(last["total_frames"].as_u64(), Some(total));
        assert_eq!(last["total_samples"].as_u64(), Some(audio.len() as u64));
        let progress: Vec<u64> = lines
            .iter()
            .filter(|l| l["type"] == "progress")
            .map(|l| l["frames"].as_u64().unwrap())
            .collect();
        assert!(
            progress.len() >= 4,
            "one progress line per second of audio: {progress:?}"
        );
        assert!(progress.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(progress.last().copied(), Some(total));
        assert!(
            lines
                .iter()
                .filter(|l| l["type"] == "progress")
                .all(|l| l["total"].as_u64() == Some(total))
        );
        let mut frames = Vec::new();
        let mut next = 0;
        for l in lines.iter().filter(|l| l["type"] == "frames") {
            let b = FrameBatch::from_json(&l.to_string()).unwrap();
            assert_eq!(b.first(), next);
            next += b.count() as u64;
            frames.extend(batch_frames(&b));
        }
        assert_eq!(max_abs_diff(&frames, &batch_frames(&whole)), 0.0);
    }
    server.shutdown().await.unwrap();
}

const TEXTGRID: &str = "File type = \"ooTextFile\"\nObject class = \"TextGrid\"\n\nxmin = 0\nxmax = 1.5\ntiers? <exists>\nsize = 1\nitem []:\n\
    item [1]:\n class = \"IntervalTier\"\n name = \"words\"\n xmin = 0\n xmax = 1.5\n intervals: size = 3\n\
    intervals [1]:\n xmin = 0\n xmax = 0.2\n text = \"\"\n intervals [2]:\n xmin = 0.2\n xmax = 0.7\n text = \"hello\"\n\
    intervals [3]:\n xmin = 0.7\n xmax = 1.5\n text = \"there\"\n";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn multipart_with_words_textgrid_and_parameters() {
    let server = TestServer::start(test_config()).await;
    let (audio, wav) = short_wav(1.5);
    let total = frame_count(audio.len() as u64, 16_000);
    let audio_part = || {
        Part::bytes(wav.clone())
            .file_name("take 1.wav")
            .mime_str("audio/wav")
            .unwrap()
    };
    let shapes = [
        r#"[{"word":"hello","start":0.2,"end":0.7},{"word":"there","start":0.7,"end":1.5}]"#,
        r#"{"words":[{"word":"hello","start":0.2,"end":0.7}],"offset":0.1}"#,
        r#"{"alignment":{"characters":["h","i"],"character_start_times_seconds":[0.1,0.2],"character_end_times_seconds":[0.2,0.3]}}"#,
        "{\"time\":200,\"type\":\"word\",\"value\":\"hello\"}\n{\"time\":700,\"type\":\"word\",\"value\":\"there\"}",
    ];
    for words in shapes {
        let form = Form::new()
            .part("audio", audio_part())
            .text("words", words)
            .text("speaker", "2");
        let (v, batch) = json_result(
            client()
                .post(server.http("/v1/generate"))
                .multipart(form)
                .send()
                .await
                .unwrap(),
        )
        .await;
        assert!(v["words"].as_u64().unwrap() >= 1, "{words}");
        assert_eq!(v["speaker"], 2);
        assert_eq!(batch.count() as u64, total);
    }
    let form = Form::new()
        .part("audio", audio_part())
        .text("textgrid", TEXTGRID)
        .text("format", "bvh");
    let r = client()
        .post(server.http("/v1/generate?intensity=0.5&model=test-random"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200);
    assert_eq!(
        r.headers().get("content-disposition").unwrap(),
        "attachment; filename=\"take1.bvh\""
    );
    assert_eq!(
        Bvh::parse(&r.text().await.unwrap()).frames.len() as u64,
        total
    );
    server.shutdown().await.unwrap();
}

/// A WAV whose header declares a sample rate outside 4000..=384000 Hz is unsupported media
/// (415), even when its sample count would be "too long" at that rate.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_1_hz_wav_is_unsupported_media() {
    let server = TestServer::start(test_config()).await;
    for rate in [1u32, 3999, 400_000] {
        let wav = wav_file(&vec![0.1f32; 48_000], rate, 1, 16, false);
        let r = post_raw(&server, "", "audio/wav", wav).await;
        let message = expect_error(r, 415, "unsupported_media").await;
        assert!(message.contains(&format!("{rate} Hz")), "{message}");
    }
    server.shutdown().await.unwrap();
}

/// `words` and `textgrid` together are `bad_multipart` whatever they hold (an invalid
/// TextGrid included), and more than MAX_PENDING_WORDS words is `bad_words`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn words_and_textgrid_together_and_too_many_words() {
    use mambatalk_model::stream::session::MAX_PENDING_WORDS;
    let server = TestServer::start(test_config()).await;
    let (_, wav) = short_wav(1.0);
    let form = Form::new()
        .part("audio", Part::bytes(wav.clone()).file_name("a.wav"))
        .part(
            "words",
            Part::text(r#"[{"word":"hi","start":0.1,"end":0.4}]"#),
        )
        .part("textgrid", Part::text("not a textgrid"));
    let r = client()
        .post(server.http("/v1/generate"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    expect_error(r, 400, "bad_multipart").await;
    let many: Vec<String> = (0..=MAX_PENDING_WORDS)
        .map(|k| format!(r#"{{"word":"w","start":{k}.0,"end":{k}.5}}"#))
        .collect();
    let form = Form::new()
        .part("audio", Part::bytes(wav).file_name("a.wav"))
        .part("words", Part::text(format!("[{}]", many.join(","))));
    let r = client()
        .post(server.http("/v1/generate"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    let message = expect_error(r, 400, "bad_words").await;
    assert!(
        message.contains(&MAX_PENDING_WORDS.to_string()),
        "{message}"
    );
    server.shutdown().await.unwrap();
}

/// Every refusal has a JSON body: a GET (or PUT) on the generate path is a 405 with
/// `Allow: POST`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn other_methods_get_a_405_json() {
    let server = TestServer::start(test_config()).await;
    for method in [
        reqwest::Method::GET,
        reqwest::Method::PUT,
        reqwest::Method::DELETE,
    ] {
        let response = client()
            .request(method.clone(), server.http("/v1/generate"))
            .send()
            .await
            .unwrap();
        assert_eq!(
            response
                .headers()
                .get("allow")
                .map(|v| v.to_str().unwrap().to_owned()),
            Some("POST".to_owned()),
            "{method}"
        );
        let message = expect_error(response, 405, "method_not_allowed").await;
        assert!(message.contains(method.as_str()), "{message}");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_bodies_get_a_413_json() {
    let mut config = test_config();
    config.max_body_bytes = 1 << 20;
    let server = TestServer::start(config).await;
    let big = vec![0u8; 3 << 20];
    // With a Content-Length.
    let message = expect_error(
        post_raw(&server, "", "audio/wav", big.clone()).await,
        413,
        "body_too_large",
    )
    .await;
    assert!(message.contains("1048576"), "{message}");
    // Chunked (no length): refused once the limit is crossed.
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> =
        big.chunks(64 * 1024).map(|c| Ok(c.to_vec())).collect();
    let body = reqwest::Body::wrap_stream(futures_util::stream::iter(chunks));
    let r = client()
        .post(server.http("/v1/generate"))
        .header("content-type", "audio/wav")
        .body(body)
        .send()
        .await
        .unwrap();
    expect_error(r, 413, "body_too_large").await;
    // A multipart body over the limit.
    let form = Form::new().part("audio", Part::bytes(big).file_name("a.wav"));
    let r = client()
        .post(server.http("/v1/generate"))
        .multipart(form)
        .send()
        .await
        .unwrap();
    expect_error(r, 413, "body_too_large").await;
    assert_generates(&server).await;
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn undecodable_audio_gets_a_415_json() {
    let server = TestServer::start(test_config()).await;
    let garbage = b"this is certainly not an audio file; ".repeat(300);
    expect_error(
        post_raw(&server, "", "application/octet-stream", garbage.clone()).await,
        415,
        "unsupported_media",
    )
    .await;
    expect_error(
        post_raw(&server, "", "audio/mpeg", garbage.clone()).await,
        415,
        "unsupported_media",
    )
    .await;
    let form = Form::new().part("audio", Part::bytes(garbage).file_name("x.ogg"));
    expect_error(
        client()
            .post(server.http("/v1/generate"))
            .multipart(form)
            .send()
            .await
            .unwrap(),
        415,
        "unsupported_media",
    )
    .await;
    // A WAV cut inside its header; a WAV at an unsupported rate.
    let (_, wav) = short_wav(0.5);
    expect_error(
        post_raw(&server, "", "audio/wav", wav[..40].to_vec()).await,
        415,
        "unsupported_media",
    )
    .await;
    expect_error(
        post_raw(
            &server,
            "",
            "audio/wav",
            wav_file(&[0.0; 400], 2_000, 1, 16, false),
        )
        .await,
        415,
        "unsupported_media",
    )
    .await;
    // No audio at all.
    expect_error(
        post_raw(&server, "", "audio/wav", Vec::new()).await,
        400,
        "empty_audio",
    )
    .await;
    expect_error(
        post_raw(
            &server,
            "",
            "audio/wav",
            wav_file(&[], 16_000, 1, 16, false),
        )
        .await,
        400,
        "empty_audio",
    )
    .await;
    assert_generates(&server).await;
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn too_long_audio_gets_a_413_json() {
    let mut config = test_config();
    config.max_audio_seconds = 2;
    let server = TestServer::start(config).await;
    let (_, wav) = short_wav(3.0);
    let message = expect_error(
        post_raw(&server, "", "audio/wav", wav).await,
        413,
        "audio_too_long",
    )
    .await;
    assert!(message.contains("2 s"), "{message}");
    assert_generates(&server).await;
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_parameters_words_and_textgrids_get_a_400_json() {
    let server = TestServer::start(test_config()).await;
    let (_, wav) = short_wav(0.5);
    for query in [
        "?format=mp4",
        "?format=npz&rotation=quaternion",
        "?format=bvh&stream=true",
        "?speaker=99",
        "?intensity=-1",
        "?seed=-1",
        "?seed=9007199254740992",
        "?fromat=npz",
        "?format=npz&format=bvh",
        "?body=maybe",
        "?stream=%zz",
    ] {
        expect_error(
            post_raw(&server, query, "audio/wav", wav.clone()).await,
            400,
            "bad_parameter",
        )
        .await;
    }
    expect_error(
        post_raw(&server, "?model=another-model", "audio/wav", wav.clone()).await,
        400,
        "unknown_model",
    )
    .await;
    let part = || Part::bytes(wav.clone()).file_name("a.wav");
    for words in [
        r#"[{"word":"x","start":1.0,"end":0.5}]"#,
        r#"[{"word":"x","start":-0.5,"end":0.5}]"#,
        "{not json",
        r#"{"alignment":{"chars":["a"],"charStartTimesMs":[0,1],"charDurationsMs":[1]}}"#,
    ] {
        let form = Form::new().part("audio", part()).text("words", words);
        expect_error(
            client()
                .post(server.http("/v1/generate"))
                .multipart(form)
                .send()
                .await
                .unwrap(),
            400,
            "bad_words",
        )
        .await;
    }
    let form = Form::new().part("audio", part()).text(
        "textgrid",
        "File type = \"ooTextFile\"\nObject class = \"Nope\"\n",
    );
    expect_error(
        client()
            .post(server.http("/v1/generate"))
            .multipart(form)
            .send()
            .await
            .unwrap(),
        400,
        "bad_textgrid",
    )
    .await;
    let form = Form::new()
        .part("audio", part())
        .text("words", "[]")
        .text("textgrid", TEXTGRID);
    expect_error(
        client()
            .post(server.http("/v1/generate"))
            .multipart(form)
            .send()
            .await
            .unwrap(),
        400,
        "bad_multipart",
    )
    .await;
    let form = Form::new().part("audio", part()).text("colour", "blue");
    expect_error(
        client()
            .post(server.http("/v1/generate"))
            .multipart(form)
            .send()
            .await
            .unwrap(),
        400,
        "bad_multipart",
    )
    .await;
    let form = Form::new().part("audio", part()).text("format", "npz");
    expect_error(
        client()
            .post(server.http("/v1/generate?format=json"))
            .multipart(form)
            .send()
            .await
            .unwrap(),
        400,
        "bad_parameter",
    )
    .await;
    let form = Form::new().text("words", "[]");
    expect_error(
        client()
            .post(server.http("/v1/generate"))
            .multipart(form)
            .send()
            .await
            .unwrap(),
        400,
        "empty_audio",
    )
    .await;
    assert_generates(&server).await;
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn token_and_origin_are_checked() {
    let mut config = test_config();
    config.token = Some("s3cret".into());
    config.allowed_origins = vec!["https://app.example".into()];
    let server = TestServer::start(config).await;
    let (_, wav) = short_wav(0.5);
    let post = |auth: Option<&str>, origin: Option<&str>| {
        let mut r = client()
            .post(server.http("/v1/generate"))
            .header("content-type", "audio/wav")
            .body(wav.clone());
        if let Some(a) = auth {
            r = r.header("authorization", a);
        }
        if let Some(o) = origin {
            r = r.header("origin", o);
        }
        r.send()
    };
    let r = post(None, None).await.unwrap();
    assert_eq!(r.headers().get("www-authenticate").unwrap(), "Bearer");
    assert_eq!(expect_error(r, 401, "unauthorized").await, "missing token");
    assert_eq!(
        expect_error(
            post(Some("Bearer nope"), None).await.unwrap(),
            401,
            "unauthorized"
        )
        .await,
        "invalid token"
    );
    expect_error(
        post(Some("Basic czNjcmV0"), None).await.unwrap(),
        401,
        "unauthorized",
    )
    .await;
    expect_error(
        post(Some("Bearer s3cret"), Some("https://evil.example"))
            .await
            .unwrap(),
        403,
        "forbidden_origin",
    )
    .await;
    assert_eq!(
        post(Some("Bearer s3cret"), Some("https://app.example"))
            .await
            .unwrap()
            .status()
            .as_u16(),
        200
    );
    assert_eq!(
        post(Some("Bearer s3cret"), None)
            .await
            .unwrap()
            .status()
            .as_u16(),
        200
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn busy_gets_a_429_json_and_a_slot_frees_when_the_client_leaves() {
    let mut config = test_config();
    config.max_jobs = 1;
    let server = TestServer::start(config).await;
    let (_, long) = short_wav(40.0);
    // A streamed job that we stop reading after its first line holds the only slot.
    let r = post_raw(
        &server,
        "?stream=true&joint_positions=true",
        "audio/wav",
        long,
    )
    .await;
    assert_eq!(r.status().as_u16(), 200);
    let mut stream = r.bytes_stream();
    let first = stream.next().await.unwrap().unwrap();
    let line = first.split(|b| *b == b'\n').next().unwrap();
    assert_eq!(
        serde_json::from_slice::<Value>(line).unwrap()["type"],
        "metadata"
    );
    let (_, wav) = short_wav(0.5);
    let busy = post_raw(&server, "", "audio/wav", wav.clone()).await;
    assert_eq!(busy.headers().get("retry-after").unwrap(), "1");
    expect_error(busy, 429, "busy").await;
    // The client goes away: the job stops and frees its slot.
    drop(stream);
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let r = post_raw(&server, "", "audio/wav", wav.clone()).await;
        if r.status().as_u16() == 200 {
            break;
        }
        expect_error(r, 429, "busy").await;
        assert!(Instant::now() < deadline, "the slot was never freed");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let metrics = client()
        .get(server.http("/metrics"))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let count = |outcome: &str| {
        let series = format!("mambatalk_generate_requests_total{{outcome=\"{outcome}\"}}");
        metric_value(&metrics, &series).unwrap_or(0.0)
    };
    assert!(count("busy") >= 1.0, "{metrics}");
    assert!(count("ok") >= 1.0, "{metrics}");
    server.shutdown().await.unwrap();
}

/// A job and live sessions on the same single worker at once (PROTOCOL §14.6: the job runs
/// between the live rounds): each gets exactly the frames it gets alone.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_job_and_live_sessions_share_one_worker_exactly() {
    let server = TestServer::start(test_config()).await;
    let (audio, wav) = short_wav(12.0);
    let n = audio.len() as u64;
    let live_audio = beat2_16k(4.0);
    let mut s = start(16_000, 1, AudioEncoding::PcmS16le);
    s.output.format = OutputFormat::Binary;
    let live_bytes = s.audio.encode(&live_audio);
    let url = server.url();
    // Two live sessions in small messages, and the job, all started together.
    let live: Vec<_> = (0..2)
        .map(|_| {
            let (url, s, bytes) = (url.clone(), s.clone(), live_bytes.clone());
            tokio::spawn(async move { stream_session(&url, &s, &bytes, 640).await })
        })
        .collect();
    let job = post_raw(&server, "?format=json", "audio/wav", wav).await;
    let (_, batch) = json_result(job).await;
    let alone = short_wav_frames(&audio);
    assert_eq!(batch.count() as u64, frame_count(n, 16_000));
    let job_diff = max_diff(&batch_frames(&batch), &alone);
    let live_alone = expected_frames(
        &decoded_mono(&s.audio, &live_bytes),
        16_000,
        SessionConfig::default(),
    );
    for t in live {
        let t = t.await.unwrap();
        check_completed(&t, live_audio.len() as u64, 16_000);
        let d = max_diff(&t.frames(), &live_alone);
        assert!(d <= 1e-5, "live session differs by {d}");
    }
    assert!(job_diff <= 1e-5, "the job differs by {job_diff}");
    server.shutdown().await.unwrap();
}
