//! Resuming a session after its connection dropped (PROTOCOL §11): nothing lost, nothing
//! duplicated, take-over of a stale connection, and every refusal.
#![allow(clippy::unwrap_used)]

use std::time::Duration;

use futures_util::SinkExt;
use mambatalk_model::stream::session::SessionConfig;
use mambatalk_protocol::{
    AudioEncoding, ClientMessage, FrameBatch, Ready, Resume, ServerMessage, Start, frame_count,
};
use mambatalk_tests::*;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::protocol::CloseFrame;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;

const RATE: u32 = 16_000;
/// 20 ms of 16 kHz PCM16.
const CHUNK_BYTES: usize = 640;

fn resumable_config(grace: Duration) -> mambatalk_server::Config {
    mambatalk_server::Config {
        resume_grace: grace,
        ..test_config()
    }
}

async fn expect_ready(ws: &mut Ws) -> Ready {
    match recv(ws).await {
        Received::Msg(ServerMessage::Ready(r)) => *r,
        other => panic!("expected ready, got {other:?}"),
    }
}

/// Opens a session and sends `bytes` of audio; returns the socket and the session id.
async fn open_and_send(url: &str, start: &Start, bytes: &[u8]) -> (Ws, Ready) {
    let mut ws = connect(url).await;
    send_msg(&mut ws, &ClientMessage::Start(start.clone())).await;
    let ready = expect_ready(&mut ws).await;
    assert!(!ready.resumed);
    assert!(
        ready.limits.resume_grace_seconds > 0,
        "the server announces a grace period"
    );
    for chunk in bytes.chunks(CHUNK_BYTES) {
        send_binary(&mut ws, chunk.to_vec()).await;
    }
    (ws, ready)
}

/// Reads frame batches until at least `n` frames arrived.
async fn read_frames(ws: &mut Ws, n: usize) -> Vec<FrameBatch> {
    let mut batches = Vec::new();
    let mut count = 0;
    while count < n {
        match recv(ws).await {
            Received::Batch(b) | Received::Msg(ServerMessage::Frames(b)) => {
                count += b.count();
                batches.push(b);
            }
            Received::Msg(other) => panic!("unexpected {other:?}"),
            Received::Closed(code) => panic!("closed ({code:?}) after {count} frames"),
        }
    }
    batches
}

fn resume_start(start: &Start, session_id: &str, last_frame: Option<u64>) -> Start {
    Start {
        resume: Some(Resume {
            session_id: session_id.to_owned(),
            last_frame,
        }),
        ..start.clone()
    }
}

/// Continues a resumed session: the rest of the audio from `received_samples`, `end`, and
/// everything the server sends until the close.
async fn continue_session(ws: &mut Ws, audio_bytes: &[u8], received_samples: u64) -> Transcript {
    let from = (received_samples as usize * 2).min(audio_bytes.len());
    for chunk in audio_bytes[from..].chunks(CHUNK_BYTES) {
        send_binary(ws, chunk.to_vec()).await;
    }
    send_msg(ws, &ClientMessage::End).await;
    let mut t = Transcript::default();
    collect(ws, &mut t).await;
    t
}

/// The frames of the first connection up to `last` plus those of the resumed one must be the
/// whole stream, once each, equal to a direct session on the same audio.
fn check_whole_stream(first: &[FrameBatch], last: u64, resumed: &Transcript, audio: &[f32]) {
    let mut indices: Vec<u64> = first
        .iter()
        .flat_map(|b| b.indices())
        .filter(|&i| i <= last)
        .collect();
    let mut values: Vec<Vec<f32>> = first
        .iter()
        .flat_map(|b| {
            (0..b.count())
                .map(move |i| (b.indices().start + i as u64, b.frame(i).unwrap().to_vec()))
        })
        .filter(|(i, _)| *i <= last)
        .map(|(_, v)| v)
        .collect();
    indices.extend(resumed.indices());
    values.extend(resumed.frames());
    let total = frame_count(audio.len() as u64, RATE);
    assert!(
        indices.iter().copied().eq(0..total),
        "indices 0..{total} exactly once (got {} frames: first {:?}.., last {:?})",
        indices.len(),
        indices.first(),
        indices.last()
    );
    let done = resumed
        .done
        .as_ref()
        .expect("done on the resumed connection");
    assert_eq!(done.total_frames, total);
    assert_eq!(done.total_samples, audio.len() as u64);
    assert!(
        resumed.status.as_ref().is_some_and(|s| s.ok),
        "status {:?}",
        resumed.status
    );
    assert_eq!(resumed.close, Some(1000));
    // What the server decoded: the PCM16 samples of `audio`.
    let pcm = mambatalk_protocol::decode_pcm(
        &mambatalk_protocol::encode_pcm(audio, AudioEncoding::PcmS16le),
        AudioEncoding::PcmS16le,
        1,
    )
    .unwrap();
    let expected = expected_frames(&pcm, RATE, SessionConfig::default());
    let diff = max_diff(&values, &expected);
    assert!(
        diff < 1e-5,
        "resumed stream differs from a direct session by {diff}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_dropped_connection_resumes_with_nothing_lost_or_duplicated() {
    let server = TestServer::start(resumable_config(Duration::from_secs(30))).await;
    let audio = beat2_16k(6.0);
    let start = start(RATE, 1, AudioEncoding::PcmS16le);
    let bytes = start.audio.encode(&audio);
    // Half the audio, a few frames read, then the TCP connection just goes away.
    let (mut ws1, ready) = open_and_send(&server.url(), &start, &bytes[..bytes.len() / 2]).await;
    let first = read_frames(&mut ws1, 20).await;
    let last = first
        .iter()
        .flat_map(|b| b.indices())
        .max()
        .expect("frames");
    drop(ws1);

    let mut ws2 = connect(&server.url()).await;
    send_msg(
        &mut ws2,
        &ClientMessage::Start(resume_start(&start, &ready.session_id, Some(last))),
    )
    .await;
    let again = expect_ready(&mut ws2).await;
    assert!(again.resumed);
    assert_eq!(again.session_id, ready.session_id);
    assert_eq!(again.next_frame, last + 1);
    assert!(
        again.received_samples > 0 && again.received_samples <= (audio.len() / 2) as u64,
        "received_samples {}",
        again.received_samples
    );
    let t = continue_session(&mut ws2, &bytes, again.received_samples).await;
    check_whole_stream(&first, last, &t, &audio);
    assert_serves(&server.url()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resume_takes_the_session_over_from_a_stale_connection() {
    let server = TestServer::start(resumable_config(Duration::from_secs(30))).await;
    let audio = beat2_16k(4.0);
    let start = start(RATE, 1, AudioEncoding::PcmS16le);
    let bytes = start.audio.encode(&audio);
    let (mut ws1, ready) = open_and_send(&server.url(), &start, &bytes[..bytes.len() / 2]).await;
    let first = read_frames(&mut ws1, 10).await;
    let last = first
        .iter()
        .flat_map(|b| b.indices())
        .max()
        .expect("frames");
    // The old connection is still open (the server has not noticed anything).
    let mut ws2 = connect(&server.url()).await;
    send_msg(
        &mut ws2,
        &ClientMessage::Start(resume_start(&start, &ready.session_id, Some(last))),
    )
    .await;
    let again = expect_ready(&mut ws2).await;
    assert!(again.resumed);
    assert_eq!(again.next_frame, last + 1);
    // The old connection ends with `session_taken_over` and 4409 (after whatever frames it
    // still had in flight): not the 1001 of a shutdown, and never `done`.
    let mut old = Transcript::default();
    collect(&mut ws1, &mut old).await;
    assert_eq!(old.close, Some(4409), "stale connection close");
    assert_eq!(
        old.error.as_ref().map(|e| e.code.as_str()),
        Some("session_taken_over")
    );
    let status = old.status.as_ref().expect("a status on the old connection");
    assert!(!status.ok && status.reason == "session_taken_over");
    assert!(old.done.is_none() && old.after_status == 0);
    let t = continue_session(&mut ws2, &bytes, again.received_samples).await;
    check_whole_stream(&first, last, &t, &audio);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_resume_after_end_gets_the_remaining_frames_and_done() {
    let server = TestServer::start(resumable_config(Duration::from_secs(30))).await;
    // The worker generates a few frames per round, so the session is still running when
    // the client drops after 5 frames (one that already sent `status` is not resumable).
    let audio = beat2_16k(3.0);
    let start = start(RATE, 1, AudioEncoding::PcmS16le);
    let bytes = start.audio.encode(&audio);
    let (mut ws1, ready) = open_and_send(&server.url(), &start, &bytes).await;
    send_msg(&mut ws1, &ClientMessage::End).await;
    let first = read_frames(&mut ws1, 5).await;
    let last = first
        .iter()
        .flat_map(|b| b.indices())
        .max()
        .expect("frames");
    drop(ws1);
    let mut ws2 = connect(&server.url()).await;
    send_msg(
        &mut ws2,
        &ClientMessage::Start(resume_start(&start, &ready.session_id, Some(last))),
    )
    .await;
    let again = expect_ready(&mut ws2).await;
    assert_eq!(
        again.received_samples,
        audio.len() as u64,
        "all audio had arrived"
    );
    // The client repeats `end` (ignored) and sends no more audio.
    let t = continue_session(&mut ws2, &bytes, again.received_samples).await;
    check_whole_stream(&first, last, &t, &audio);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_resumes_are_refused_and_leave_the_session_resumable() {
    let server = TestServer::start(resumable_config(Duration::from_secs(30))).await;
    let audio = beat2_16k(2.0);
    let start = start(RATE, 1, AudioEncoding::PcmS16le);
    let bytes = start.audio.encode(&audio);

    // Unknown id.
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &ClientMessage::Start(resume_start(&start, "no-such-session", None)),
    )
    .await;
    expect_error(&mut ws, "unknown_session", 4400).await;

    let (mut ws1, ready) = open_and_send(&server.url(), &start, &bytes[..bytes.len() / 2]).await;
    let first = read_frames(&mut ws1, 5).await;
    let last = first
        .iter()
        .flat_map(|b| b.indices())
        .max()
        .expect("frames");
    drop(ws1);
    // Different audio parameters.
    let mut other = resume_start(&start, &ready.session_id, Some(last));
    other.audio.sample_rate = 48_000;
    let mut ws = connect(&server.url()).await;
    send_msg(&mut ws, &ClientMessage::Start(other)).await;
    expect_error(&mut ws, "bad_resume", 4400).await;
    // A last frame that was never sent.
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &ClientMessage::Start(resume_start(&start, &ready.session_id, Some(1_000_000))),
    )
    .await;
    expect_error(&mut ws, "bad_resume", 4400).await;
    // The session is still there for a correct resume.
    let mut ws2 = connect(&server.url()).await;
    send_msg(
        &mut ws2,
        &ClientMessage::Start(resume_start(&start, &ready.session_id, Some(last))),
    )
    .await;
    let again = expect_ready(&mut ws2).await;
    let t = continue_session(&mut ws2, &bytes, again.received_samples).await;
    check_whole_stream(&first, last, &t, &audio);
    // A finished session cannot be resumed.
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &ClientMessage::Start(resume_start(&start, &ready.session_id, None)),
    )
    .await;
    expect_error(&mut ws, "unknown_session", 4400).await;
}

/// The grace period runs from the disconnect: failed resumes in between do not restart it
/// (PROTOCOL §11), so a correct resume after it has passed finds no session.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn failed_resumes_do_not_extend_the_grace_period() {
    let grace = Duration::from_millis(2000);
    let server = TestServer::start(resumable_config(grace)).await;
    let audio = beat2_16k(2.0);
    let start = start(RATE, 1, AudioEncoding::PcmS16le);
    let bytes = start.audio.encode(&audio);
    let (mut ws1, ready) = open_and_send(&server.url(), &start, &bytes[..bytes.len() / 2]).await;
    let first = read_frames(&mut ws1, 5).await;
    let last = first
        .iter()
        .flat_map(|b| b.indices())
        .max()
        .expect("frames");
    drop(ws1);
    let dropped = std::time::Instant::now();
    // Bad resumes every 400 ms during the first 1.6 s of the grace period (each used to
    // restart it: the last one would have kept the session until 3.6 s).
    for k in 1..=4u32 {
        tokio::time::sleep_until(tokio::time::Instant::from_std(
            dropped + Duration::from_millis(400) * k,
        ))
        .await;
        let mut ws = connect(&server.url()).await;
        send_msg(
            &mut ws,
            &ClientMessage::Start(resume_start(&start, &ready.session_id, Some(1_000_000))),
        )
        .await;
        expect_error(&mut ws, "bad_resume", 4400).await;
    }
    // 2.6 s after the disconnect the grace period is over: a correct resume finds nothing.
    tokio::time::sleep_until(tokio::time::Instant::from_std(
        dropped + grace + Duration::from_millis(600),
    ))
    .await;
    let mut ws2 = connect(&server.url()).await;
    send_msg(
        &mut ws2,
        &ClientMessage::Start(resume_start(&start, &ready.session_id, Some(last))),
    )
    .await;
    expect_error(&mut ws2, "unknown_session", 4400).await;
    assert_serves(&server.url()).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_close_1000_abandons_and_an_expired_grace_frees_the_slot() {
    let config = mambatalk_server::Config {
        max_sessions: 1,
        ..resumable_config(Duration::from_millis(1500))
    };
    let server = TestServer::start(config).await;
    let audio = beat2_16k(1.0);
    let start = start(RATE, 1, AudioEncoding::PcmS16le);
    let bytes = start.audio.encode(&audio);

    // Close 1000: abandoned at once (the single slot is free again right away).
    let (mut ws1, ready) = open_and_send(&server.url(), &start, &bytes).await;
    ws1.send(Message::Close(Some(CloseFrame {
        code: CloseCode::Normal,
        reason: "bye".into(),
    })))
    .await
    .unwrap();
    let mut t = Transcript::default();
    collect(&mut ws1, &mut t).await;
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &ClientMessage::Start(resume_start(&start, &ready.session_id, None)),
    )
    .await;
    expect_error(&mut ws, "unknown_session", 4400).await;

    // A drop parks the session: it keeps the only slot during the grace period...
    let (ws1, ready) = open_and_send(&server.url(), &start, &bytes).await;
    drop(ws1);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let mut ws = connect(&server.url()).await;
    send_msg(&mut ws, &ClientMessage::Start(start.clone())).await;
    expect_error(&mut ws, "too_many_sessions", 4429).await;
    // ...and after it the session is gone and the slot free.
    tokio::time::sleep(Duration::from_millis(1800)).await;
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &ClientMessage::Start(resume_start(&start, &ready.session_id, None)),
    )
    .await;
    expect_error(&mut ws, "unknown_session", 4400).await;
    assert_serves(&server.url()).await;
}
