//! Complete sessions at several rates, encodings and chunkings: frame counts follow the
//! end-of-stream rule, time codes the client's clock, and the frames equal a direct
//! `StreamSession` run on the same resampled audio.

#![allow(clippy::unwrap_used)]

use mambatalk_model::stream::session::SessionConfig;
use mambatalk_protocol::{AudioEncoding, ChannelGroup, OutputFormat, RotationFormat};
use mambatalk_tests::*;

/// Seconds of BEAT2 audio per streaming test (kept short for CI).
const SECONDS: f64 = 6.0;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_48k_stereo_s16_in_20ms_chunks_matches_direct_session() {
    let server = TestServer::start(test_config()).await;
    let audio = resample_linear(&beat2_16k(SECONDS), 16_000, 48_000);
    let mut s = start(48_000, 2, AudioEncoding::PcmS16le);
    s.output.format = OutputFormat::Binary;
    let bytes = s.audio.encode(&to_stereo(&audio));
    let t = stream_session(&server.url(), &s, &bytes, 960 * 4).await;
    let n = audio.len() as u64;
    check_completed(&t, n, 48_000);
    assert_eq!(t.close, Some(1000));
    let ready = t.ready.as_ref().unwrap();
    assert_eq!(ready.sample_rate, 48_000);
    assert_eq!(ready.fps, 30);
    assert_eq!(ready.joint_names.len(), 55);
    assert_eq!(ready.expression_names.len(), 100);
    let expected = expected_frames(
        &decoded_mono(&s.audio, &bytes),
        48_000,
        SessionConfig::default(),
    );
    let diff = max_diff(&t.frames(), &expected);
    assert!(diff <= 1e-5, "max difference {diff}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_16k_mono_json_in_1s_chunks_matches_direct_session() {
    let server = TestServer::start(test_config()).await;
    let audio = beat2_16k(SECONDS);
    let s = start(16_000, 1, AudioEncoding::PcmF32le);
    let bytes = s.audio.encode(&audio);
    let t = stream_session(&server.url(), &s, &bytes, 16_000 * 4).await;
    check_completed(&t, audio.len() as u64, 16_000);
    let expected = expected_frames(&audio, 16_000, SessionConfig::default());
    let diff = max_diff(&t.frames(), &expected);
    assert!(diff <= 1e-5, "max difference {diff}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_8k_in_1_sample_messages() {
    let server = TestServer::start(test_config()).await;
    // 1.5 s plus an odd tail, so that the last frame is a partial one.
    let mut audio = resample_linear(&beat2_16k(1.5), 16_000, 8_000);
    audio.truncate(12_001);
    let s = start(8_000, 1, AudioEncoding::PcmS16le);
    let bytes = s.audio.encode(&audio);
    let t = stream_session(&server.url(), &s, &bytes, 2).await;
    check_completed(&t, audio.len() as u64, 8_000);
    let expected = expected_frames(
        &decoded_mono(&s.audio, &bytes),
        8_000,
        SessionConfig::default(),
    );
    let diff = max_diff(&t.frames(), &expected);
    assert!(diff <= 1e-5, "max difference {diff}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stream_44k1_in_uneven_chunks_with_all_channels() {
    let server = TestServer::start(test_config()).await;
    let audio = resample_linear(&beat2_16k(3.0), 16_000, 44_100);
    let mut s = start(44_100, 1, AudioEncoding::PcmF32le);
    s.output.rotation = RotationFormat::Quaternion;
    s.output.channels.contacts = true;
    s.output.channels.joint_positions = true;
    s.output.format = OutputFormat::Binary;
    let bytes = s.audio.encode(&audio);
    // Uneven chunks of 17..4000 sample frames (deterministic).
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &mambatalk_protocol::ClientMessage::Start(s.clone()),
    )
    .await;
    let mut offset = 0;
    let mut k: usize = 1;
    while offset < bytes.len() {
        k = (k * 7919 + 13) % 3984;
        let len = ((17 + k) * 4).min(bytes.len() - offset);
        send_binary(&mut ws, bytes[offset..offset + len].to_vec()).await;
        offset += len;
    }
    send_msg(&mut ws, &mambatalk_protocol::ClientMessage::End).await;
    let mut t = Transcript::default();
    collect(&mut ws, &mut t).await;
    check_completed(&t, audio.len() as u64, 44_100);
    let layout = t.ready.as_ref().unwrap().layout;
    assert_eq!(layout.floats_per_frame(), 100 + 120 + 100 + 3 + 4 + 165);
    let expected = expected_frames(&audio, 44_100, SessionConfig::default());
    assert_eq!(t.indices().len(), expected.len());
    for (b, e) in t
        .batches
        .iter()
        .flat_map(|b| (0..b.count()).map(move |i| (b, i)))
        .zip(&expected)
    {
        let (batch, i) = b;
        let trans = batch.group(i, ChannelGroup::Trans).unwrap();
        for (a, x) in trans.iter().zip(e.trans) {
            assert!((a - x).abs() <= 1e-5);
        }
        let quat = batch.group(i, ChannelGroup::Body).unwrap();
        assert!(
            quat.chunks_exact(4)
                .all(|q| q[0] >= 0.0 && (q.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-4)
        );
        let pos = batch.group(i, ChannelGroup::JointPositions).unwrap();
        assert_eq!(pos.len(), 165);
        assert!(pos.iter().all(|v| v.is_finite()));
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn whole_utterance_in_one_message_with_a_small_output_queue() {
    let mut config = test_config();
    config.output_queue_frames = 30;
    let server = TestServer::start(config).await;
    let audio = beat2_16k(7.5);
    let s = start(16_000, 1, AudioEncoding::PcmS16le);
    let bytes = s.audio.encode(&audio);
    // Two messages of 3.75 s each, ~112 frames each: far above the 30-frame queue.
    let t = stream_session(&server.url(), &s, &bytes, bytes.len() / 2).await;
    check_completed(&t, audio.len() as u64, 16_000);
    let expected = expected_frames(
        &decoded_mono(&s.audio, &bytes),
        16_000,
        SessionConfig::default(),
    );
    let diff = max_diff(&t.frames(), &expected);
    assert!(diff <= 1e-5, "max difference {diff}");
    assert!(
        t.batches.iter().all(|b| b.count() <= 40),
        "batches stay within the budget"
    );
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn words_control_interrupt_and_ping_mid_stream() {
    let server = TestServer::start(test_config()).await;
    let audio = beat2_16k(3.0);
    let s = start(16_000, 1, AudioEncoding::PcmS16le);
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &mambatalk_protocol::ClientMessage::Start(s.clone()),
    )
    .await;
    for (k, chunk) in audio.chunks(1600).enumerate() {
        send_binary(&mut ws, s.audio.encode(chunk)).await;
        match k {
            3 => send_text(&mut ws, r#"{"type":"words","words":[{"word":"hello","start":0.1,"end":0.4}]}"#).await,
            5 => send_text(&mut ws, r#"{"type":"words","alignment":{"chars":["h","i"],"charStartTimesMs":[0,100],"charDurationsMs":[100,100]},"offset":0.5}"#).await,
            8 => send_text(&mut ws, r#"{"type":"control","speaker":3,"intensity":1.5}"#).await,
            12 => send_text(&mut ws, r#"{"type":"interrupt"}"#).await,
            14 => send_text(&mut ws, r#"{"type":"ping"}"#).await,
            _ => {}
        }
    }
    send_text(&mut ws, r#"{"type":"end"}"#).await;
    send_text(&mut ws, r#"{"type":"end"}"#).await; // a repeated end is ignored
    let mut t = Transcript::default();
    collect(&mut ws, &mut t).await;
    check_completed(&t, audio.len() as u64, 16_000);
    assert_eq!(t.close, Some(1000));
    server.shutdown().await.unwrap();
}

/// A `ping` before `start` is answered at once (PROTOCOL §3.2: its `pong` is the one message
/// that may precede `ready`); after `start`, `ready` comes first and pings are answered in
/// order.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_ping_before_start_gets_its_pong_before_ready() {
    use mambatalk_protocol::{ClientMessage, ServerMessage};
    let server = TestServer::start(test_config()).await;
    let mut ws = connect(&server.url()).await;
    send_text(&mut ws, r#"{"type":"ping","id":7}"#).await;
    match recv(&mut ws).await {
        Received::Msg(ServerMessage::Pong { id }) => assert_eq!(id, Some(7)),
        other => panic!("expected pong, got {other:?}"),
    }
    send_msg(
        &mut ws,
        &ClientMessage::Start(start(16_000, 1, AudioEncoding::PcmS16le)),
    )
    .await;
    send_text(&mut ws, r#"{"type":"ping","id":8}"#).await;
    match recv(&mut ws).await {
        Received::Msg(ServerMessage::Ready(_)) => {}
        other => panic!("expected ready, got {other:?}"),
    }
    match recv(&mut ws).await {
        Received::Msg(ServerMessage::Pong { id }) => assert_eq!(id, Some(8)),
        other => panic!("expected pong, got {other:?}"),
    }
    server.shutdown().await.unwrap();
}

/// Frames received until the server has been quiet for `quiet`.
async fn frames_until_quiet(ws: &mut Ws, quiet: std::time::Duration) -> u64 {
    let mut n = 0;
    while let Ok(Some(Ok(msg))) =
        tokio::time::timeout(quiet, futures_util::StreamExt::next(ws)).await
    {
        if let tokio_tungstenite::tungstenite::Message::Binary(b) = msg {
            n += mambatalk_protocol::FrameBatch::from_binary(&b)
                .unwrap()
                .count() as u64;
        }
    }
    n
}

/// `word_wait_ms` counts on the audio clock (PROTOCOL §4.3): with 3 s of audio sent at once
/// and a 1000 ms wait, exactly the frames with 1 s of audio past their look-ahead come, however
/// long the client then waits; words covering the rest release the frames whose look-ahead
/// has arrived, and `end` the remainder.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn word_wait_counts_audio_past_the_frames_look_ahead() {
    use mambatalk_model::stream::frontend::frame_centre;
    let server = TestServer::start(test_config()).await;
    let (la, extra) = model().latency();
    let audio = beat2_16k(3.0);
    let n = audio.len() as u64;
    let ready_with = |wait: u64| {
        (0..90u64)
            .take_while(|&i| frame_centre(i + la as u64) + extra as u64 + wait <= n)
            .count() as u64
    };
    let mut s = start(16_000, 1, AudioEncoding::PcmF32le);
    s.output.format = OutputFormat::Binary;
    s.word_wait_ms = Some(1000);
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &mambatalk_protocol::ClientMessage::Start(s.clone()),
    )
    .await;
    assert!(matches!(
        recv(&mut ws).await,
        Received::Msg(mambatalk_protocol::ServerMessage::Ready(_))
    ));
    send_binary(&mut ws, s.audio.encode(&audio)).await;
    let quiet = std::time::Duration::from_millis(1500);
    let first = frames_until_quiet(&mut ws, quiet).await;
    assert_eq!(
        first,
        ready_with(16_000),
        "frames with 1 s of audio past their look-ahead"
    );
    assert!(first > 20 && first < 60, "{first}");
    // Words known to 3 s: every frame whose look-ahead has arrived may run.
    send_text(
        &mut ws,
        r#"{"type":"words","words":[{"word":"the","start":0.0,"end":3.0}]}"#,
    )
    .await;
    let second = frames_until_quiet(&mut ws, quiet).await;
    assert_eq!(
        first + second,
        ready_with(0),
        "frames whose look-ahead arrived"
    );
    send_text(&mut ws, r#"{"type":"end"}"#).await;
    let mut t = Transcript::default();
    collect(&mut ws, &mut t).await;
    assert_eq!(first + second + t.indices().len() as u64, 90);
    assert!(t.done.is_some());
    server.shutdown().await.unwrap();
}

/// The opt-in `vrm` group over the websocket (PROTOCOL §6.3): named in `ready`, flag bit 6 in
/// binary batches, each bone's quaternion the SMPL-X joint's local rotation, the hips the
/// pelvis in the model's world (rest pelvis + trans), `aa` from the jaw.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_vrm_group_streams_bones_hips_and_aa() {
    use mambatalk_protocol::rotation::axis_angle_to_quaternion;
    use mambatalk_protocol::vrm::{VRM_EXPRESSIONS_ITEM, VRM_HIPS_ITEM, aa_weight};

    let server = TestServer::start(test_config()).await;
    let audio = beat2_16k(2.0);
    let mut s = start(16_000, 1, AudioEncoding::PcmS16le);
    s.output.format = OutputFormat::Binary;
    s.output.channels.vrm = true;
    let bytes = s.audio.encode(&audio);
    let t = stream_session(&server.url(), &s, &bytes, 3200).await;
    check_completed(&t, audio.len() as u64, 16_000);
    let ready = t.ready.as_ref().unwrap();
    assert_eq!(ready.vrm_bone_names, mambatalk_protocol::VRM_BONE_NAMES);
    assert_eq!(ready.vrm_expression_names, ["aa"]);
    assert!(ready.layout.channels.vrm);
    let skeleton = mambatalk_model::kinematics::Skeleton::default_smplx();
    let pelvis = skeleton.rest()[0];
    for batch in &t.batches {
        assert_ne!(batch.layout().flags() & 0x0040, 0);
        for i in 0..batch.count() {
            let vrm = batch.group(i, ChannelGroup::Vrm).unwrap();
            let body = batch.group(i, ChannelGroup::Body).unwrap();
            let trans = batch.group(i, ChannelGroup::Trans).unwrap();
            for j in 0..25 {
                let aa = [body[3 * j], body[3 * j + 1], body[3 * j + 2]];
                let q = axis_angle_to_quaternion(aa);
                for k in 0..4 {
                    assert!((vrm[4 * j + k] - q[k]).abs() < 1e-6, "bone {j}");
                }
            }
            let hips = &vrm[4 * VRM_HIPS_ITEM..4 * VRM_HIPS_ITEM + 4];
            let expected = [
                pelvis[0] + trans[0],
                pelvis[1] + trans[1],
                pelvis[2] + trans[2],
                0.0,
            ];
            for k in 0..4 {
                assert!(
                    (hips[k] - expected[k]).abs() < 1e-5,
                    "hips {hips:?} vs {expected:?}"
                );
            }
            let jaw = [body[66], body[67], body[68]];
            assert!((vrm[4 * VRM_EXPRESSIONS_ITEM] - aa_weight(jaw)).abs() < 1e-6);
            assert_eq!(&vrm[4 * VRM_EXPRESSIONS_ITEM + 1..], &[0.0; 3]);
        }
    }
    server.shutdown().await.unwrap();
}

/// PROTOCOL §8.3: one latency, `ready.latency_samples` = D. At 16 kHz frame `i` comes exactly
/// once `time_code(i) + D` samples have arrived; at other rates (through the server's
/// resampler) no later than that and at most one resampler chunk earlier. Checked after every
/// piece of audio, with the server's own resampler and session code.
#[test]
fn frames_come_on_the_declared_latency_at_every_rate() {
    use mambatalk_model::stream::session::StreamSession;
    use mambatalk_protocol::time_code;
    use mambatalk_server::resample::StreamResampler;
    let model = model();
    let speech = beat2_16k(2.5);
    for rate in [16_000u32, 8_000, 11_025, 22_050, 44_100, 48_000, 44_099] {
        let audio = resample_linear(&speech, 16_000, rate);
        let mut res = StreamResampler::new(rate).unwrap();
        let d = res.session_latency(model.latency_samples());
        // One resampler call's input (about 10 ms), plus rounding.
        let slack = if rate == 16_000 {
            0
        } else {
            mambatalk_server::resample::chunk_frames(rate) as u64 + 2
        };
        let due = |n: u64, extra: u64| {
            (0..)
                .take_while(|&i| time_code(i, rate) + d <= n + extra)
                .count() as u64
        };
        let mut s = StreamSession::new(&model, SessionConfig::default()).unwrap();
        let (mut n, mut emitted, mut pieces) = (0u64, 0u64, 0usize);
        let sizes = [1usize, 7, 160, 33, 441, 2, 97];
        let mut rest = &audio[..];
        while !rest.is_empty() {
            let k = sizes[pieces % sizes.len()].min(rest.len());
            let (now, later) = rest.split_at(k);
            rest = later;
            pieces += 1;
            n += k as u64;
            let pcm = res.process(now).unwrap();
            emitted += s.push_pcm(&pcm).unwrap().len() as u64;
            assert!(
                emitted >= due(n, 0),
                "{rate} Hz: {emitted} frames after {n} samples, the rule says {}",
                due(n, 0)
            );
            assert!(
                emitted <= due(n, slack),
                "{rate} Hz: {emitted} frames after {n} samples, more than a chunk early"
            );
        }
        println!("{rate} Hz: latency_samples {d}, {emitted} frames before `end`");
        assert!(emitted > 20, "{rate} Hz: {emitted}");
        if rate == 16_000 {
            assert_eq!(d, 1856);
        }
    }
}

/// `ready` and `GET /v1/models` state the same latency: at 16 kHz without a word wait the
/// same three numbers; the word wait adds to `latency_ms` only; 48 kHz adds the resampler.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ready_and_models_declare_one_latency() {
    let server = TestServer::start(test_config()).await;
    let body = reqwest::get(server.http("/v1/models"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    let models: serde_json::Value = serde_json::from_str(&body).unwrap();
    let m = &models["models"][0];
    let ready_at = |rate: u32, wait: Option<u32>| {
        let url = server.url();
        async move {
            let mut s = start(rate, 1, AudioEncoding::PcmS16le);
            s.word_wait_ms = wait;
            let mut ws = connect(&url).await;
            send_msg(&mut ws, &mambatalk_protocol::ClientMessage::Start(s)).await;
            match recv(&mut ws).await {
                Received::Msg(mambatalk_protocol::ServerMessage::Ready(r)) => r,
                other => panic!("expected ready, got {other:?}"),
            }
        }
    };
    let r = ready_at(16_000, None).await;
    assert_eq!(r.latency_samples, model().latency_samples());
    assert_eq!(m["latency_samples"], r.latency_samples);
    assert_eq!(m["latency_frames"], r.latency_frames);
    assert_eq!(m["latency_ms"], r.latency_ms);
    assert!(m["latency_ms"].is_u64(), "{m}");
    assert_eq!(
        (r.latency_samples, r.latency_frames, r.latency_ms),
        (1856, 4, 116)
    );
    let w = ready_at(16_000, Some(250)).await;
    assert_eq!((w.latency_samples, w.latency_frames), (1856, 4));
    assert_eq!(w.latency_ms, 116 + 250);
    let h = ready_at(48_000, None).await;
    let res = mambatalk_server::resample::StreamResampler::new(48_000).unwrap();
    assert_eq!(h.latency_samples, res.session_latency(1856));
    assert!(h.latency_samples > 3 * 1856, "{}", h.latency_samples);
    assert_eq!(
        h.latency_frames,
        mambatalk_protocol::latency_frames(h.latency_samples, 48_000)
    );
    assert_eq!(
        h.latency_ms,
        mambatalk_protocol::latency_ms(h.latency_samples, 48_000, 0)
    );
    server.shutdown().await.unwrap();
}
