//! Concurrency and lifecycle: a misbehaving session does not disturb another one, and a
//! shutdown drains live sessions.

#![allow(clippy::unwrap_used)]

use mambatalk_model::stream::session::SessionConfig;
use mambatalk_protocol::{AudioEncoding, ClientMessage, ServerMessage};
use mambatalk_tests::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_misbehaving_session_does_not_disturb_another() {
    // One worker, so both sessions are stepped in the same batches.
    let server = TestServer::start(test_config()).await;
    let url = server.url();

    let good_audio = beat2_16k(4.0);
    let good_start = start(16_000, 1, AudioEncoding::PcmS16le);
    let good_bytes = good_start.audio.encode(&good_audio);
    let good = {
        let url = url.clone();
        let (s, b) = (good_start.clone(), good_bytes.clone());
        tokio::spawn(async move { stream_session(&url, &s, &b, 640).await })
    };

    let bad = tokio::spawn(async move {
        let s = start(16_000, 1, AudioEncoding::PcmF32le);
        let mut ws = connect(&url).await;
        send_msg(&mut ws, &ClientMessage::Start(s.clone())).await;
        let audio = beat2_16k(2.0);
        for (k, chunk) in audio.chunks(320).enumerate() {
            let mut bytes = s.audio.encode(chunk);
            if k == 50 {
                bytes[4..8].copy_from_slice(&f32::NAN.to_le_bytes());
            }
            send_binary(&mut ws, bytes).await;
            if k == 50 {
                break;
            }
            tokio::task::yield_now().await;
        }
        expect_error(&mut ws, "non_finite_audio", 4400).await
    });

    let bad = bad.await.unwrap();
    assert!(bad.ready.is_some());
    let good = good.await.unwrap();
    check_completed(&good, good_audio.len() as u64, 16_000);
    let expected = expected_frames(
        &decoded_mono(&good_start.audio, &good_bytes),
        16_000,
        SessionConfig::default(),
    );
    let diff = max_diff(&good.frames(), &expected);
    assert!(diff <= 1e-5, "max difference {diff}");
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn shutdown_drains_two_live_sessions() {
    let mut config = test_config();
    config.workers = 2;
    let server = TestServer::start(config).await;
    let mut clients = Vec::new();
    for (k, rate) in [(0u32, 16_000u32), (1, 48_000)] {
        let audio = resample_linear(&beat2_16k(1.0 + f64::from(k)), 16_000, rate);
        let s = start(rate, 1, AudioEncoding::PcmS16le);
        let mut ws = connect(&server.url()).await;
        send_msg(&mut ws, &ClientMessage::Start(s.clone())).await;
        for chunk in audio.chunks(rate as usize / 50) {
            send_binary(&mut ws, s.audio.encode(chunk)).await;
        }
        // Messages are processed in order: the pong proves all audio has been received.
        send_text(&mut ws, r#"{"type":"ping","id":1}"#).await;
        let mut t = Transcript::default();
        loop {
            match recv(&mut ws).await {
                Received::Msg(ServerMessage::Pong { .. }) => break,
                Received::Msg(ServerMessage::Ready(r)) => t.ready = Some(*r),
                Received::Msg(ServerMessage::Frames(b)) | Received::Batch(b) => t.batches.push(b),
                other => panic!("unexpected {other:?}"),
            }
        }
        clients.push((ws, t, audio.len() as u64, rate));
    }
    let readers: Vec<_> = clients
        .into_iter()
        .map(|(mut ws, mut t, n, rate)| {
            tokio::spawn(async move {
                collect(&mut ws, &mut t).await;
                (t, n, rate)
            })
        })
        .collect();
    // Like SIGTERM: serve returns Ok once both sessions have drained.
    server.shutdown().await.unwrap();
    // Neither client sent `end`: each gets every frame and `done`, then `shutting_down`
    // (not a completed session) and 1001.
    for r in readers {
        let (t, n, rate) = r.await.unwrap();
        check_drained(&t, n, rate);
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dropped_connection_frees_its_slot() {
    let mut config = test_config();
    config.max_sessions = 1;
    let server = TestServer::start(config).await;
    let s = start(16_000, 1, AudioEncoding::PcmS16le);
    let mut ws = connect(&server.url()).await;
    send_msg(&mut ws, &ClientMessage::Start(s.clone())).await;
    send_binary(&mut ws, s.audio.encode(&beat2_16k(1.0))).await;
    assert!(matches!(
        recv(&mut ws).await,
        Received::Msg(ServerMessage::Ready(_))
    ));
    drop(ws); // no close handshake
    // The slot comes back once the server notices.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    loop {
        let mut ws = connect(&server.url()).await;
        send_msg(&mut ws, &ClientMessage::Start(s.clone())).await;
        send_text(&mut ws, r#"{"type":"end"}"#).await;
        let mut t = Transcript::default();
        collect(&mut ws, &mut t).await;
        if t.error.is_none() {
            check_completed(&t, 0, 16_000);
            break;
        }
        assert_eq!(t.error.unwrap().code.as_str(), "too_many_sessions");
        assert!(std::time::Instant::now() < deadline, "slot never freed");
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    server.shutdown().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_that_does_not_read_is_a_slow_consumer() {
    let mut config = test_config();
    config.output_queue_frames = 30;
    config.write_timeout = std::time::Duration::from_millis(300);
    let server = TestServer::start(config).await;
    let mut s = start(16_000, 1, AudioEncoding::PcmS16le);
    // Big frames fill the socket buffers quickly.
    s.output.rotation = mambatalk_protocol::RotationFormat::Matrix;
    s.output.channels = mambatalk_protocol::ChannelSet::ALL;
    let ws = connect(&server.url()).await;
    let (mut sink, mut stream) = futures_util::StreamExt::split(ws);
    use futures_util::SinkExt;
    sink.send(tokio_tungstenite::tungstenite::Message::Text(
        ClientMessage::Start(s.clone()).to_json().into(),
    ))
    .await
    .unwrap();
    // Send silence (cheap to make) without reading, until the server stops taking it.
    let sender = tokio::spawn(async move {
        let chunk = s.audio.encode(&vec![0.0; 16_000]);
        for _ in 0..600 {
            if sink
                .send(tokio_tungstenite::tungstenite::Message::Binary(
                    chunk.clone().into(),
                ))
                .await
                .is_err()
            {
                break;
            }
        }
        sink
    });
    // Only once the server has given up on us, read: everything queued, then the error.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    let series = "mambatalk_rejected_total{reason=\"slow_consumer\"}";
    while metric_value(&http_get(&server.addr, "/metrics").await, series).unwrap_or(0.0) < 1.0 {
        assert!(std::time::Instant::now() < deadline, "no slow_consumer");
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    let mut t = Transcript::default();
    let mut code = None;
    while let Ok(Some(msg)) = tokio::time::timeout(
        std::time::Duration::from_secs(20),
        futures_util::StreamExt::next(&mut stream),
    )
    .await
    {
        match msg {
            Ok(tokio_tungstenite::tungstenite::Message::Text(x)) => {
                match ServerMessage::from_json(x.as_str()).unwrap() {
                    ServerMessage::Error(e) => t.error = Some(e),
                    ServerMessage::Status(st) => t.status = Some(st),
                    _ => {}
                }
            }
            Ok(tokio_tungstenite::tungstenite::Message::Close(f)) => {
                code = f.map(|f| u16::from(f.code));
                break;
            }
            Ok(_) => {}
            Err(_) => break,
        }
    }
    assert_eq!(t.error.map(|e| e.code.as_str()), Some("slow_consumer"));
    assert_eq!(t.status.map(|s| s.ok), Some(false));
    assert_eq!(code, Some(4429));
    sender.abort();
    server.shutdown().await.unwrap();
}
