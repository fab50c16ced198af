//! The drain after the shutdown signal is bounded whatever clients do (issue 14 A.5): a
//! trickling upload, an unfinished request head and a websocket client that never reads do
//! not hold the server past `shutdown_timeout`, while a session that reads still gets all its
//! frames, and `/ready` answers 503 with the JSON error body during the drain.

#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use futures_util::StreamExt;
use mambatalk_protocol::{AudioEncoding, ClientMessage, ServerMessage};
use mambatalk_tests::{
    Received, TestServer, Transcript, Ws, beat2_16k, check_drained, collect, connect, http_get,
    recv, send_binary, send_msg, send_text, start, test_config,
};
use serde_json::Value;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpSocket, TcpStream};
use tokio_tungstenite::MaybeTlsStream;

const RATE: u32 = 16_000;

/// A connection that sends `head`, then one byte of `trickle` every 100 ms until it fails.
async fn trickler(server: &TestServer, head: &'static str, trickle: u8) {
    let mut tcp = TcpStream::connect(server.addr).await.unwrap();
    tcp.write_all(head.as_bytes()).await.unwrap();
    tokio::spawn(async move {
        loop {
            tokio::time::sleep(Duration::from_millis(100)).await;
            if tcp.write_all(&[trickle]).await.is_err() {
                return;
            }
        }
    });
}

/// A websocket session that sends 40 s of audio and never reads (4 KiB receive buffer; JSON
/// frames with joint positions, several MB of them).
async fn non_reader(server: &TestServer) -> Ws {
    let socket = TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let tcp = socket.connect(server.addr).await.unwrap();
    let (mut ws, _) = tokio_tungstenite::client_async(server.url(), MaybeTlsStream::Plain(tcp))
        .await
        .unwrap();
    let mut s = start(RATE, 1, AudioEncoding::PcmS16le);
    s.output.channels.joint_positions = true;
    send_msg(&mut ws, &ClientMessage::Start(s.clone())).await;
    let second: Vec<f32> = beat2_16k(1.0);
    for _ in 0..40 {
        send_binary(&mut ws, s.audio.encode(&second)).await;
    }
    ws
}

/// A live session that has sent `seconds` of audio, all of it received (its `pong` came);
/// returns the task reading it to the end and its sample count.
async fn live_reader(
    server: &TestServer,
    seconds: f64,
) -> (tokio::task::JoinHandle<Transcript>, u64) {
    let audio = beat2_16k(seconds);
    let s = start(RATE, 1, AudioEncoding::PcmS16le);
    let mut ws = connect(&server.url()).await;
    send_msg(&mut ws, &ClientMessage::Start(s.clone())).await;
    for chunk in audio.chunks(RATE as usize / 50) {
        send_binary(&mut ws, s.audio.encode(chunk)).await;
    }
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
    let reader = tokio::spawn(async move {
        collect(&mut ws, &mut t).await;
        t
    });
    (reader, audio.len() as u64)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_drain_is_bounded_whatever_clients_do() {
    let bound = Duration::from_secs(3);
    let mut config = test_config();
    config.workers = 2;
    config.shutdown_timeout = bound;
    let mut server = TestServer::start(config).await;
    trickler(
        &server,
        "POST /v1/generate HTTP/1.1\r\nHost: localhost\r\nContent-Type: audio/wav\r\n\
         Content-Length: 8000000\r\n\r\nRIFF",
        0,
    )
    .await;
    trickler(&server, "GET /health HTTP/1.1\r\nHost: loc", b'a').await;
    let mut hog = non_reader(&server).await;
    let (reader, samples) = live_reader(&server, 2.0).await;

    server.signal_shutdown();
    let signalled = Instant::now();
    // During the drain `/ready` answers 503 with the JSON error (it does not refuse).
    tokio::time::sleep(Duration::from_millis(200)).await;
    let ready = http_get(&server.addr, "/ready").await;
    assert!(ready.starts_with("HTTP/1.1 503"), "{ready}");
    let body: Value = serde_json::from_str(ready.split("\r\n\r\n").nth(1).unwrap()).unwrap();
    assert_eq!(body["error"]["code"], "shutting_down");

    server.shutdown().await.unwrap();
    let took = signalled.elapsed();
    eprintln!("drain took {took:?} (bound {bound:?})");
    assert!(
        took >= bound - Duration::from_millis(200),
        "the hostile clients should have held the drain to its bound: {took:?}"
    );
    assert!(
        took < bound + Duration::from_millis(1500),
        "drain took {took:?}"
    );
    // The session that reads got every frame, `done`, then `shutting_down` and 1001.
    let t = tokio::time::timeout(Duration::from_secs(5), reader)
        .await
        .unwrap()
        .unwrap();
    check_drained(&t, samples, RATE);
    // The non-reading session was dropped with its connection.
    let ended = tokio::time::timeout(Duration::from_secs(5), async {
        while let Some(Ok(_)) = hog.next().await {}
    })
    .await;
    assert!(
        ended.is_ok(),
        "the non-reading client's connection is still open"
    );
}
