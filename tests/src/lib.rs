//! End-to-end test helpers of mambatalk-rs: a real server on a loopback port, a websocket
//! client speaking protocol v1, the BEAT2 sample audio, and reference frames computed with the
//! model crate directly.

#![allow(clippy::unwrap_used)]

pub mod fuzz;

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use mambatalk_model::stream::session::{Frame, SessionConfig, StreamModel, StreamSession};
use mambatalk_protocol::{
    AudioEncoding, AudioFormat, ClientMessage, Done, ErrorMessage, FrameBatch, Ready,
    ServerMessage, Start, Status, frame_count,
};
use mambatalk_server::resample::StreamResampler;
use mambatalk_server::{Config, ModelSource, ServerError};
use tokio::net::TcpStream;
use tokio::sync::oneshot;
use tokio::task::JoinHandle;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::{self, Message};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

/// The client socket type.
pub type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

/// Longest wait for any single server message in the tests.
pub const RECV_TIMEOUT: Duration = Duration::from_secs(60);

/// The seeded default stream model, built once per test binary.
pub fn model() -> Arc<StreamModel> {
    static MODEL: OnceLock<Arc<StreamModel>> = OnceLock::new();
    MODEL
        .get_or_init(|| Arc::new(mambatalk_server::config::seeded_model(7).unwrap()))
        .clone()
}

/// A small test configuration: the shared model, 1 worker, short limits, no web root.
pub fn test_config() -> Config {
    Config {
        model: ModelSource::Loaded {
            model: model(),
            trained: false,
            id: "test-random".into(),
        },
        max_sessions: 8,
        max_message_bytes: 256 * 1024,
        max_session_seconds: 120,
        idle_timeout: Duration::from_secs(20),
        output_queue_frames: 3000,
        write_timeout: Duration::from_secs(10),
        // Off unless a test turns it on: a dropped connection frees its slot at once.
        resume_grace: Duration::ZERO,
        token: None,
        allowed_origins: Vec::new(),
        workers: 1,
        batch_window: Duration::from_millis(mambatalk_server::config::DEFAULT_BATCH_WINDOW_MS),
        web_root: None,
        max_body_bytes: 32 << 20,
        max_audio_seconds: 120,
        max_jobs: 2,
        header_timeout: Duration::from_secs(
            mambatalk_server::config::defaults::HEADER_TIMEOUT_SECONDS,
        ),
        body_timeout: Duration::from_secs(mambatalk_server::config::defaults::BODY_TIMEOUT_SECONDS),
        max_connections: mambatalk_server::config::defaults::MAX_CONNECTIONS,
        shutdown_timeout: Duration::from_secs(
            mambatalk_server::config::defaults::SHUTDOWN_TIMEOUT_SECONDS,
        ),
    }
}

/// A server running on `127.0.0.1:0` inside the test's runtime.
pub struct TestServer {
    /// Its address.
    pub addr: SocketAddr,
    stop: Option<oneshot::Sender<()>>,
    handle: JoinHandle<Result<(), ServerError>>,
}

impl TestServer {
    /// Starts a server with `config`.
    pub async fn start(config: Config) -> Self {
        // `RUST_LOG=debug` shows the server's logs in failing tests.
        let _ = tracing_subscriber::fmt()
            .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
            .with_test_writer()
            .try_init();
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (stop, rx) = oneshot::channel::<()>();
        let handle = tokio::spawn(mambatalk_server::serve(listener, config, async move {
            let _ = rx.await;
        }));
        TestServer {
            addr,
            stop: Some(stop),
            handle,
        }
    }

    /// The websocket URL.
    pub fn url(&self) -> String {
        format!("ws://{}/v1/stream", self.addr)
    }

    /// An HTTP URL on the server.
    pub fn http(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    /// Asks the server to shut down (like SIGTERM) without waiting.
    pub fn signal_shutdown(&mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
    }

    /// Shuts down and returns what `serve` returned.
    pub async fn shutdown(mut self) -> Result<(), ServerError> {
        self.signal_shutdown();
        tokio::time::timeout(Duration::from_secs(60), &mut self.handle)
            .await
            .expect("serve did not return")
            .unwrap()
    }
}

/// Opens a websocket (panics on failure).
pub async fn connect(url: &str) -> Ws {
    try_connect(url, None).await.unwrap()
}

/// Opens a websocket, optionally with `Authorization: <auth>`.
pub async fn try_connect(url: &str, auth: Option<&str>) -> Result<Ws, tungstenite::Error> {
    let mut req = url.into_client_request()?;
    if let Some(auth) = auth {
        req.headers_mut()
            .insert("authorization", HeaderValue::from_str(auth).unwrap());
    }
    let (ws, _) = tokio_tungstenite::connect_async(req).await?;
    Ok(ws)
}

/// Sends a text message.
pub async fn send_text(ws: &mut Ws, text: impl Into<String>) {
    ws.send(Message::Text(text.into().into())).await.unwrap();
}

/// Sends a binary message.
pub async fn send_binary(ws: &mut Ws, bytes: Vec<u8>) {
    ws.send(Message::Binary(bytes.into())).await.unwrap();
}

/// Sends a client message.
pub async fn send_msg(ws: &mut Ws, msg: &ClientMessage) {
    send_text(ws, msg.to_json()).await;
}

/// One thing received from the server.
#[derive(Debug)]
pub enum Received {
    /// A text message.
    Msg(ServerMessage),
    /// A binary frame batch.
    Batch(FrameBatch),
    /// The close (code, if any) or the end of the connection.
    Closed(Option<u16>),
}

/// The next message from the server (panics on a malformed one or a timeout).
pub async fn recv(ws: &mut Ws) -> Received {
    loop {
        let next = tokio::time::timeout(RECV_TIMEOUT, ws.next())
            .await
            .expect("timed out waiting for the server");
        match next {
            None => return Received::Closed(None),
            Some(Err(_)) => return Received::Closed(None),
            Some(Ok(Message::Text(t))) => {
                return Received::Msg(ServerMessage::from_json(t.as_str()).unwrap());
            }
            Some(Ok(Message::Binary(b))) => {
                return Received::Batch(FrameBatch::from_binary(&b).unwrap());
            }
            Some(Ok(Message::Close(frame))) => {
                return Received::Closed(frame.map(|f| u16::from(f.code)));
            }
            Some(Ok(_)) => continue,
        }
    }
}

/// Everything a session received until the close.
#[derive(Debug, Default)]
pub struct Transcript {
    /// The `ready`.
    pub ready: Option<Ready>,
    /// Frame batches, JSON or binary.
    pub batches: Vec<FrameBatch>,
    /// The `done`.
    pub done: Option<Done>,
    /// The `status`.
    pub status: Option<Status>,
    /// The `error`.
    pub error: Option<ErrorMessage>,
    /// The close code.
    pub close: Option<u16>,
    /// Messages after `status` (must be none).
    pub after_status: usize,
}

impl Transcript {
    /// Frame indices of every batch, in order.
    pub fn indices(&self) -> Vec<u64> {
        self.batches.iter().flat_map(|b| b.indices()).collect()
    }

    /// Time codes of every batch, in order.
    pub fn time_codes(&self) -> Vec<u64> {
        self.batches
            .iter()
            .flat_map(|b| b.time_codes().to_vec())
            .collect()
    }

    /// Every frame's floats, in order.
    pub fn frames(&self) -> Vec<Vec<f32>> {
        self.batches
            .iter()
            .flat_map(|b| (0..b.count()).map(move |i| b.frame(i).unwrap().to_vec()))
            .collect()
    }
}

/// Reads until the connection closes, recording everything.
pub async fn collect(ws: &mut Ws, t: &mut Transcript) {
    loop {
        match recv(ws).await {
            Received::Closed(code) => {
                t.close = code;
                // Answer the close so the server does not linger.
                // (tungstenite writes its queued close reply on the next read).
                while let Ok(Some(Ok(_))) =
                    tokio::time::timeout(Duration::from_secs(1), ws.next()).await
                {}
                return;
            }
            _ if t.status.is_some() => t.after_status += 1,
            Received::Batch(b) => t.batches.push(b),
            Received::Msg(ServerMessage::Frames(b)) => t.batches.push(b),
            Received::Msg(ServerMessage::Ready(r)) => t.ready = Some(*r),
            Received::Msg(ServerMessage::Done(d)) => t.done = Some(d),
            Received::Msg(ServerMessage::Status(s)) => t.status = Some(s),
            Received::Msg(ServerMessage::Error(e)) => t.error = Some(e),
            Received::Msg(ServerMessage::Pong { .. }) => {}
        }
    }
}

/// Reads until the close and checks that the session failed with `code` and `close`:
/// `error {code}`, then `status {ok: false, reason: code}`, then the close code.
pub async fn expect_error(ws: &mut Ws, code: &str, close: u16) -> Transcript {
    let mut t = Transcript::default();
    collect(ws, &mut t).await;
    let error = t
        .error
        .as_ref()
        .unwrap_or_else(|| panic!("no error message (expected {code}): {t:?}"));
    assert_eq!(error.code.as_str(), code, "error code ({})", error.message);
    let status = t.status.as_ref().expect("no status");
    assert!(!status.ok);
    assert_eq!(status.reason, code);
    assert_eq!(t.close, Some(close), "close code");
    assert_eq!(t.after_status, 0, "messages after status");
    t
}

/// A `start` with the given audio format (everything else default).
pub fn start(rate: u32, channels: u16, encoding: AudioEncoding) -> Start {
    Start::new(AudioFormat {
        sample_rate: rate,
        channels,
        encoding,
    })
}

/// The first `seconds` of the BEAT2 sample, 16 kHz mono.
pub fn beat2_16k(seconds: f64) -> Vec<f32> {
    let path = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/data/beat2/2_scott_0_1_1.wav"
    ));
    let mut reader = hound::WavReader::open(path).unwrap();
    assert_eq!(reader.spec().sample_rate, 16_000);
    let n = (seconds * 16_000.0) as usize;
    reader
        .samples::<f32>()
        .take(n)
        .map(Result::unwrap)
        .collect()
}

/// Resamples by linear interpolation (test input only; quality does not matter).
pub fn resample_linear(x: &[f32], from: u32, to: u32) -> Vec<f32> {
    let n = (x.len() as u64 * u64::from(to) / u64::from(from)) as usize;
    (0..n)
        .map(|i| {
            let pos = i as f64 * f64::from(from) / f64::from(to);
            let k = pos.floor() as usize;
            let frac = (pos - k as f64) as f32;
            let a = x[k.min(x.len() - 1)];
            let b = x[(k + 1).min(x.len() - 1)];
            a + (b - a) * frac
        })
        .collect()
}

/// Interleaves mono into stereo with a slightly different right channel.
pub fn to_stereo(mono: &[f32]) -> Vec<f32> {
    mono.iter().flat_map(|&s| [s, s * 0.5]).collect()
}

/// What the server decodes from `bytes` (mono), computed with the protocol crate.
pub fn decoded_mono(format: &AudioFormat, bytes: &[u8]) -> Vec<f32> {
    format.decode_mono(bytes).unwrap()
}

/// The frames a direct `StreamSession` produces for client audio `mono` at `rate`: the server's
/// resampler, one session, `finish`, truncated to the protocol's `frame_count(n, rate)`.
pub fn expected_frames(mono: &[f32], rate: u32, config: SessionConfig) -> Vec<Frame> {
    let model = model();
    let mut rs = StreamResampler::new(rate).unwrap();
    let mut pcm = rs.process(mono).unwrap();
    pcm.extend(rs.flush().unwrap());
    let mut session = StreamSession::new(&model, config).unwrap();
    let mut frames = Vec::new();
    for chunk in pcm.chunks(3200) {
        frames.extend(session.push_pcm(chunk).unwrap());
    }
    frames.extend(session.finish().unwrap());
    frames.truncate(frame_count(mono.len() as u64, rate) as usize);
    frames
}

/// Floats of a model frame in the default axis-angle layout (body, hands, face, trans).
pub fn default_layout_values(f: &Frame) -> Vec<f32> {
    let mut v = f.poses.to_vec();
    v.extend_from_slice(&f.expressions);
    v.extend_from_slice(&f.trans);
    v
}

/// Largest absolute difference between received frames and expected ones.
pub fn max_diff(received: &[Vec<f32>], expected: &[Frame]) -> f32 {
    assert_eq!(received.len(), expected.len(), "frame counts differ");
    received
        .iter()
        .zip(expected)
        .map(|(r, e)| {
            let e = default_layout_values(e);
            assert_eq!(r.len(), e.len(), "floats per frame");
            r.iter()
                .zip(&e)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max)
        })
        .fold(0.0, f32::max)
}

/// Checks a completed session against the end-of-stream rule for `samples` sample frames at
/// `rate`: exactly `frame_count` frames, indices 0.., time codes on the clock, `done` with the
/// totals, `status ok`, close 1000.
pub fn check_completed(t: &Transcript, samples: u64, rate: u32) {
    assert!(t.error.is_none(), "unexpected error: {:?}", t.error);
    check_frames_and_done(t, samples, rate);
    let status = t.status.as_ref().expect("no status");
    assert!(status.ok, "status {status:?}");
    assert_eq!(status.reason, "completed");
    assert_eq!(t.after_status, 0);
}

/// Checks a session the server's shutdown ended before the client's `end` (PROTOCOL §9):
/// every frame of the `samples` received and `done`, then `error` and `status`
/// `shutting_down`, close 1001.
pub fn check_drained(t: &Transcript, samples: u64, rate: u32) {
    check_frames_and_done(t, samples, rate);
    assert_eq!(
        t.error.as_ref().map(|e| e.code.as_str()),
        Some("shutting_down"),
        "error {:?}",
        t.error
    );
    let status = t.status.as_ref().expect("no status");
    assert!(
        !status.ok && status.reason == "shutting_down",
        "status {status:?}"
    );
    assert_eq!(t.after_status, 0);
    assert_eq!(t.close, Some(1001));
}

/// Exactly `frame_count` frames, indices 0.., time codes on the clock, `done` with the totals.
fn check_frames_and_done(t: &Transcript, samples: u64, rate: u32) {
    let total = frame_count(samples, rate);
    let indices = t.indices();
    assert_eq!(indices.len() as u64, total, "frame count");
    assert!(
        indices.iter().copied().eq(0..total),
        "indices are 0..{total}"
    );
    let codes = t.time_codes();
    for (i, c) in codes.iter().enumerate() {
        assert_eq!(
            *c,
            mambatalk_protocol::time_code(i as u64, rate),
            "time code of frame {i}"
        );
        assert!(*c < samples.max(1), "frame {i} exists");
    }
    assert!(
        codes.windows(2).all(|w| w[0] < w[1]),
        "time codes strictly increase"
    );
    let done = t.done.as_ref().expect("no done");
    assert_eq!(done.total_frames, total);
    assert_eq!(done.total_samples, samples);
}

/// Streams `bytes` (already encoded client audio) in messages of `chunk_bytes`, then `end`,
/// and collects the whole session.
pub async fn stream_session(
    url: &str,
    start: &Start,
    bytes: &[u8],
    chunk_bytes: usize,
) -> Transcript {
    let mut ws = connect(url).await;
    send_msg(&mut ws, &ClientMessage::Start(start.clone())).await;
    let mut t = Transcript::default();
    match recv(&mut ws).await {
        Received::Msg(ServerMessage::Ready(r)) => t.ready = Some(*r),
        other => panic!("expected ready, got {other:?}"),
    }
    // Read concurrently so the server never waits for us.
    let (mut sink, mut stream) = ws.split();
    let reader = tokio::spawn(async move {
        let mut t = t;
        loop {
            let next = tokio::time::timeout(RECV_TIMEOUT, stream.next())
                .await
                .expect("timed out");
            let got = match next {
                None | Some(Err(_)) => Received::Closed(None),
                Some(Ok(Message::Text(x))) => {
                    Received::Msg(ServerMessage::from_json(x.as_str()).unwrap())
                }
                Some(Ok(Message::Binary(b))) => {
                    Received::Batch(FrameBatch::from_binary(&b).unwrap())
                }
                Some(Ok(Message::Close(f))) => Received::Closed(f.map(|f| u16::from(f.code))),
                Some(Ok(_)) => continue,
            };
            match got {
                Received::Closed(code) => {
                    t.close = code;
                    while let Ok(Some(Ok(_))) =
                        tokio::time::timeout(Duration::from_secs(1), stream.next()).await
                    {
                    }
                    return t;
                }
                _ if t.status.is_some() => t.after_status += 1,
                Received::Batch(b) | Received::Msg(ServerMessage::Frames(b)) => t.batches.push(b),
                Received::Msg(ServerMessage::Done(d)) => t.done = Some(d),
                Received::Msg(ServerMessage::Status(s)) => t.status = Some(s),
                Received::Msg(ServerMessage::Error(e)) => t.error = Some(e),
                Received::Msg(_) => {}
            }
        }
    });
    for chunk in bytes.chunks(chunk_bytes.max(1)) {
        sink.send(Message::Binary(chunk.to_vec().into()))
            .await
            .unwrap();
    }
    sink.send(Message::Text(ClientMessage::End.to_json().into()))
        .await
        .unwrap();
    let t = reader.await.unwrap();
    let _ = tokio::time::timeout(Duration::from_secs(1), sink.flush()).await;
    t
}

/// A minimal HTTP/1.1 GET: the whole response (status line, headers, body) as text.
pub async fn http_get(addr: &SocketAddr, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(
        format!("GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n").as_bytes(),
    )
    .await
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}

/// A short valid session (0.5 s of 16 kHz audio) completes: the server still serves.
pub async fn assert_serves(url: &str) {
    let audio = beat2_16k(0.5);
    let s = start(16_000, 1, AudioEncoding::PcmS16le);
    let bytes = s.audio.encode(&audio);
    let t = stream_session(url, &s, &bytes, 3200).await;
    check_completed(&t, audio.len() as u64, 16_000);
    assert_eq!(t.close, Some(1000));
}

/// The value of one series of a Prometheus text exposition, `series` as rendered
/// (`name{label="value"}`); `None` if the text has no such line. Every series the server has
/// exists from the start at 0, so a test of an event reads the value, not the name.
pub fn metric_value(text: &str, series: &str) -> Option<f64> {
    text.lines().find_map(|l| {
        l.strip_prefix(series)?
            .strip_prefix(' ')?
            .trim()
            .parse()
            .ok()
    })
}

/// `samples` (16 kHz mono, nominally -1..1) as a WAV file: PCM16, rounding `s * 32767`
/// after clamping, or 32-bit float when `float`.
pub fn wav_16k(samples: &[f32], float: bool) -> Vec<u8> {
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: 16_000,
        bits_per_sample: if float { 32 } else { 16 },
        sample_format: if float {
            hound::SampleFormat::Float
        } else {
            hound::SampleFormat::Int
        },
    };
    let mut out = std::io::Cursor::new(Vec::new());
    let mut w = hound::WavWriter::new(&mut out, spec).unwrap();
    for &s in samples {
        if float {
            w.write_sample(s).unwrap();
        } else {
            w.write_sample((s.clamp(-1.0, 1.0) * 32767.0).round() as i16)
                .unwrap();
        }
    }
    w.finalize().unwrap();
    out.into_inner()
}

/// A test that needs tools CI installs (chromium, node, the web client's `node_modules`)
/// and cannot run here, because `why`: panics when `MAMBATALK_REQUIRE_BROWSER=1` (CI), else
/// prints that `test` was skipped. The caller returns after it.
pub fn skip_unless_required(test: &str, why: &str) {
    assert!(
        std::env::var("MAMBATALK_REQUIRE_BROWSER").as_deref() != Ok("1"),
        "{test} is required (MAMBATALK_REQUIRE_BROWSER=1) but {why}"
    );
    eprintln!("SKIPPED {test}: {why}");
}
