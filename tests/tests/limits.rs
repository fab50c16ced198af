//! Resource limits against hostile HTTP clients (issue 14 A.1–A.3), each with real sockets on
//! a loopback port and short configured timeouts: upload bodies take their job slot before
//! they are read and have a deadline; streamed NDJSON responses have a write deadline;
//! connections have a header-read / keep-alive timeout and a cap that keeps `/health`
//! answering.

#![allow(clippy::unwrap_used)]

use std::time::{Duration, Instant};

use mambatalk_tests::{TestServer, http_get, test_config};
use serde_json::Value;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpSocket, TcpStream};

/// A 16 kHz mono PCM16 WAV of `seconds` of a warbling tone.
fn tone_wav(seconds: f64) -> Vec<u8> {
    let tone: Vec<f32> = (0..(seconds * 16_000.0) as usize)
        .map(|i| {
            let t = i as f64 / 16_000.0;
            let s = (t * 2.0 * std::f64::consts::PI * (180.0 + 40.0 * (t * 3.0).sin())).sin();
            (s * 0.25) as f32
        })
        .collect();
    mambatalk_tests::wav_16k(&tone, false)
}

/// Reads what the server sends until it closes the connection (or `limit` passes); returns
/// the text and when the connection ended (`None`: still open at `limit`).
async fn read_until_closed(tcp: &mut TcpStream, limit: Duration) -> (String, Option<Duration>) {
    let started = Instant::now();
    let mut out = Vec::new();
    let mut buf = [0u8; 4096];
    loop {
        let left = limit.saturating_sub(started.elapsed());
        match tokio::time::timeout(left, tcp.read(&mut buf)).await {
            Err(_) => return (String::from_utf8_lossy(&out).into_owned(), None),
            Ok(Ok(0) | Err(_)) => {
                return (
                    String::from_utf8_lossy(&out).into_owned(),
                    Some(started.elapsed()),
                );
            }
            Ok(Ok(n)) => out.extend_from_slice(&buf[..n]),
        }
    }
}

/// The JSON error code of a raw HTTP response (`None` if it has no JSON error body).
fn error_code(response: &str) -> Option<String> {
    let body = response.split("\r\n\r\n").nth(1)?;
    let v: Value = serde_json::from_str(body.trim()).ok()?;
    v["error"]["code"].as_str().map(str::to_owned)
}

/// The head of a raw-body `POST /v1/generate` declaring `len` bytes.
fn post_head(query: &str, len: usize, extra: &str) -> String {
    format!(
        "POST /v1/generate{query} HTTP/1.1\r\nHost: localhost\r\nContent-Type: audio/wav\r\n\
         Content-Length: {len}\r\n{extra}\r\n"
    )
}

/// POSTs a small WAV with reqwest; returns the status and the JSON error code, if any.
async fn post_small(server: &TestServer) -> (u16, Option<String>) {
    let r = reqwest::Client::new()
        .post(server.http("/v1/generate"))
        .header("content-type", "audio/wav")
        .body(tone_wav(0.5))
        .send()
        .await
        .unwrap();
    let status = r.status().as_u16();
    let text = r.text().await.unwrap();
    let code = serde_json::from_str::<Value>(&text)
        .ok()
        .and_then(|v| v["error"]["code"].as_str().map(str::to_owned));
    (status, code)
}

/// A1: an upload takes its job slot before its body is read, so a second upload is refused
/// with `busy` before it sends a byte of body; an upload whose body stalls gets `408
/// body_timeout` (JSON, `Connection: close`) at the deadline, and its slot is free again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn uploads_take_their_slot_first_and_a_stalled_body_gets_408() {
    let mut config = test_config();
    config.max_jobs = 1;
    config.body_timeout = Duration::from_millis(1500);
    let server = TestServer::start(config).await;
    // The stalled upload: a head declaring 8 MB, then 1 KB of body, then nothing.
    let mut stalled = TcpStream::connect(server.addr).await.unwrap();
    stalled
        .write_all(post_head("", 8 << 20, "").as_bytes())
        .await
        .unwrap();
    stalled.write_all(&[0u8; 1024]).await.unwrap();
    let sent = Instant::now();
    tokio::time::sleep(Duration::from_millis(300)).await;
    // The slot is taken: a second upload that waits for `100 Continue` is refused at once.
    let mut second = TcpStream::connect(server.addr).await.unwrap();
    second
        .write_all(post_head("", 8 << 20, "Expect: 100-continue\r\n").as_bytes())
        .await
        .unwrap();
    let (busy, _) = read_until_closed(&mut second, Duration::from_secs(5)).await;
    assert!(busy.starts_with("HTTP/1.1 429"), "{busy}");
    assert_eq!(error_code(&busy).as_deref(), Some("busy"), "{busy}");
    // The stalled body hits its deadline.
    let (timed_out, closed) = read_until_closed(&mut stalled, Duration::from_secs(10)).await;
    let waited = sent.elapsed();
    assert!(timed_out.starts_with("HTTP/1.1 408"), "{timed_out}");
    assert_eq!(error_code(&timed_out).as_deref(), Some("body_timeout"));
    assert!(timed_out.to_ascii_lowercase().contains("connection: close"));
    assert!(closed.is_some(), "the connection stays open after the 408");
    assert!(
        waited >= Duration::from_millis(1400) && waited < Duration::from_secs(4),
        "408 after {waited:?}"
    );
    // The slot is free again.
    assert_eq!(post_small(&server).await, (200, None));
    server.shutdown().await.unwrap();
}

/// A3: a streamed (NDJSON) response whose client never reads loses its job at the write
/// deadline, so other requests are served again instead of getting `busy` for as long as
/// the socket stays open.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_non_reading_ndjson_client_loses_its_slot_at_the_write_deadline() {
    let mut config = test_config();
    config.max_jobs = 1;
    config.write_timeout = Duration::from_secs(1);
    let server = TestServer::start(config).await;
    // 90 s of audio with joint positions: far more NDJSON than the socket buffers hold.
    let body = tone_wav(90.0);
    let socket = TcpSocket::new_v4().unwrap();
    socket.set_recv_buffer_size(4096).unwrap();
    let mut hog = socket.connect(server.addr).await.unwrap();
    hog.write_all(post_head("?stream=true&joint_positions=true", body.len(), "").as_bytes())
        .await
        .unwrap();
    hog.write_all(&body).await.unwrap();
    let sent = Instant::now();
    // Its job has the slot once the jobs gauge says so.
    while !http_get(&server.addr, "/metrics")
        .await
        .contains("mambatalk_generate_jobs_active 1")
    {
        assert!(
            sent.elapsed() < Duration::from_secs(20),
            "the job never ran"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(post_small(&server).await, (429, Some("busy".to_owned())));
    // The job holds the only slot until the write deadline frees it.
    let freed = loop {
        match post_small(&server).await {
            (200, None) => break sent.elapsed(),
            (429, Some(code)) if code == "busy" => {}
            other => panic!("unexpected answer {other:?}"),
        }
        assert!(
            sent.elapsed() < Duration::from_secs(30),
            "the slot was never freed"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    eprintln!("slot freed {freed:?} after the upload");
    let metrics = http_get(&server.addr, "/metrics").await;
    let series = "mambatalk_generate_requests_total{outcome=\"slow_consumer\"}";
    assert!(
        mambatalk_tests::metric_value(&metrics, series).unwrap_or(0.0) >= 1.0,
        "{metrics}"
    );
    // Its connection is closed too: what was sent drains, then the end of the stream.
    let (_, closed) = read_until_closed(&mut hog, Duration::from_secs(10)).await;
    assert!(
        closed.is_some(),
        "the slow consumer's connection stays open"
    );
    server.shutdown().await.unwrap();
}

/// A2: a connection that sends nothing, one whose request head never ends and an idle
/// kept-alive one are all closed after the header timeout.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn idle_and_slow_connections_are_closed_at_the_header_timeout() {
    let mut config = test_config();
    config.header_timeout = Duration::from_secs(1);
    let server = TestServer::start(config).await;
    let limit = Duration::from_secs(5);
    let bound = Duration::from_millis(2500);
    // Sends nothing at all.
    let mut bare = TcpStream::connect(server.addr).await.unwrap();
    // An unfinished head, trickled.
    let mut slow = TcpStream::connect(server.addr).await.unwrap();
    slow.write_all(b"GET /health HTTP/1.1\r\nHost: loc")
        .await
        .unwrap();
    let trickle = tokio::spawn(async move {
        for _ in 0..20 {
            tokio::time::sleep(Duration::from_millis(200)).await;
            if slow.write_all(b"a").await.is_err() {
                break;
            }
        }
        read_until_closed(&mut slow, Duration::from_secs(1)).await.1
    });
    // A complete request on a kept-alive connection, then silence.
    let mut kept = TcpStream::connect(server.addr).await.unwrap();
    kept.write_all(b"GET /health HTTP/1.1\r\nHost: localhost\r\n\r\n")
        .await
        .unwrap();
    let (bare_text, bare_closed) = read_until_closed(&mut bare, limit).await;
    let bare_closed = bare_closed.expect("an idle connection stays open");
    assert!(bare_closed < bound, "closed after {bare_closed:?}");
    assert!(!bare_text.contains("200 OK"), "{bare_text}");
    let (kept_text, kept_closed) = read_until_closed(&mut kept, limit).await;
    assert!(kept_text.starts_with("HTTP/1.1 200"), "{kept_text}");
    assert!(
        kept_closed.is_some(),
        "an idle kept-alive connection stays open"
    );
    assert!(
        trickle.await.unwrap().is_some(),
        "a trickled head is served forever"
    );
    server.shutdown().await.unwrap();
}

/// A2: beyond `max_connections` open (idle) connections, `/health` and `/ready` still answer
/// at once; anything else gets `503 too_many_connections`, until connections close.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_answers_under_a_connection_flood() {
    let mut config = test_config();
    config.max_connections = 4;
    let server = TestServer::start(config).await;
    let mut flood = Vec::new();
    for _ in 0..12 {
        flood.push(TcpStream::connect(server.addr).await.unwrap());
    }
    tokio::time::sleep(Duration::from_millis(200)).await;
    let started = Instant::now();
    let health = http_get(&server.addr, "/health").await;
    assert!(health.starts_with("HTTP/1.1 200"), "{health}");
    assert!(started.elapsed() < Duration::from_secs(2));
    let ready = http_get(&server.addr, "/ready").await;
    assert!(ready.starts_with("HTTP/1.1 200"), "{ready}");
    let models = http_get(&server.addr, "/v1/models").await;
    assert!(models.starts_with("HTTP/1.1 503"), "{models}");
    assert_eq!(error_code(&models).as_deref(), Some("too_many_connections"));
    drop(flood);
    let deadline = Instant::now() + Duration::from_secs(5);
    while !http_get(&server.addr, "/v1/models")
        .await
        .starts_with("HTTP/1.1 200")
    {
        assert!(Instant::now() < deadline, "the slots were never released");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    server.shutdown().await.unwrap();
}

/// B.13: a raw body that ends before its `Content-Length` (the client half-closes after
/// 1 KB of a declared 8 MB) is `400 incomplete_body`, not a multipart error.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_truncated_body_is_an_incomplete_body() {
    let server = TestServer::start(test_config()).await;
    let mut tcp = TcpStream::connect(server.addr).await.unwrap();
    tcp.write_all(post_head("", 8 << 20, "").as_bytes())
        .await
        .unwrap();
    tcp.write_all(&tone_wav(0.5)[..1024]).await.unwrap();
    tcp.shutdown().await.unwrap();
    let (response, closed) = read_until_closed(&mut tcp, Duration::from_secs(10)).await;
    assert!(response.starts_with("HTTP/1.1 400"), "{response}");
    assert_eq!(
        error_code(&response).as_deref(),
        Some("incomplete_body"),
        "{response}"
    );
    assert!(closed.is_some());
    server.shutdown().await.unwrap();
}
