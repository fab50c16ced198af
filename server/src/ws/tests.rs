//! The session state machine over a pair of channels instead of a socket: what the protocol
//! (`docs/PROTOCOL.md` §3, §9) says each phase answers.

#![allow(clippy::unwrap_used)]

use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::extract::ws::{CloseFrame, Message};
use futures_util::{Sink, Stream};
use mambatalk_model::stream::session::StreamModel;
use mambatalk_protocol::{
    AudioEncoding, AudioFormat, ClientMessage, ErrorCode, ServerMessage, Start, Status, frame_count,
};
use tokio::sync::mpsc;

use super::session::run;
use crate::{AppState, Config, ModelSource};

/// The server's end: reads what the client sent, writes to the client.
struct ChannelSocket {
    incoming: mpsc::UnboundedReceiver<Message>,
    outgoing: mpsc::UnboundedSender<Message>,
}

impl Stream for ChannelSocket {
    type Item = Result<Message, axum::Error>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        self.incoming.poll_recv(cx).map(|m| m.map(Ok))
    }
}

impl Sink<Message> for ChannelSocket {
    type Error = axum::Error;

    fn poll_ready(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<Result<(), axum::Error>> {
        Poll::Ready(Ok(()))
    }

    fn start_send(self: Pin<&mut Self>, item: Message) -> Result<(), axum::Error> {
        self.outgoing.send(item).map_err(axum::Error::new)
    }

    fn poll_flush(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<Result<(), axum::Error>> {
        Poll::Ready(Ok(()))
    }

    fn poll_close(self: Pin<&mut Self>, _: &mut Context<'_>) -> Poll<Result<(), axum::Error>> {
        Poll::Ready(Ok(()))
    }
}

/// The client's end of a session task running [`run`].
struct Client {
    tx: mpsc::UnboundedSender<Message>,
    rx: mpsc::UnboundedReceiver<Message>,
    task: tokio::task::JoinHandle<()>,
    /// The server's shutdown token.
    shutdown: tokio_util::sync::CancellationToken,
}

/// One seeded (untrained) model for every test.
fn model() -> Arc<StreamModel> {
    static MODEL: OnceLock<Arc<StreamModel>> = OnceLock::new();
    MODEL
        .get_or_init(|| Arc::new(crate::config::seeded_model(7).unwrap()))
        .clone()
}

fn connect() -> Client {
    let model = model();
    let config = Config {
        model: ModelSource::Loaded {
            model: model.clone(),
            trained: false,
            id: "test".into(),
        },
        workers: 1,
        web_root: None,
        ..Config::default()
    };
    let state = AppState::new(config, model).unwrap();
    let (tx, incoming) = mpsc::unbounded_channel();
    let (outgoing, rx) = mpsc::unbounded_channel();
    let socket = ChannelSocket { incoming, outgoing };
    let shutdown = state.shutdown.clone();
    let task = tokio::spawn(run(socket, state, None));
    Client {
        tx,
        rx,
        task,
        shutdown,
    }
}

fn start() -> Start {
    Start::new(AudioFormat {
        sample_rate: 16_000,
        channels: 1,
        encoding: AudioEncoding::PcmS16le,
    })
}

impl Client {
    fn send(&self, msg: &ClientMessage) {
        self.tx.send(Message::Text(msg.to_json().into())).unwrap();
    }

    fn send_raw(&self, msg: Message) {
        self.tx.send(msg).unwrap();
    }

    async fn recv(&mut self) -> Message {
        tokio::time::timeout(Duration::from_secs(60), self.rx.recv())
            .await
            .expect("a server message in time")
            .expect("the server is still there")
    }

    async fn recv_text(&mut self) -> ServerMessage {
        match self.recv().await {
            Message::Text(t) => ServerMessage::from_json(t.as_str()).unwrap(),
            other => panic!("expected a text message, got {other:?}"),
        }
    }

    /// Expects the close frame, answers it and waits for the task; returns the close code.
    async fn expect_close(mut self) -> u16 {
        let code = match self.recv().await {
            Message::Close(Some(CloseFrame { code, .. })) => code,
            other => panic!("expected a close frame, got {other:?}"),
        };
        let _ = self.tx.send(Message::Close(None));
        self.task.await.unwrap();
        code
    }

    /// Expects `error` with `code`, `status` failed, then the close with its close code.
    async fn expect_failure(mut self, code: ErrorCode) {
        match self.recv_text().await {
            ServerMessage::Error(e) => assert_eq!(e.code, code, "{}", e.message),
            other => panic!("expected error, got {other:?}"),
        }
        match self.recv_text().await {
            ServerMessage::Status(s) => assert_eq!(s, Status::failed(code)),
            other => panic!("expected status, got {other:?}"),
        }
        assert_eq!(self.expect_close().await, code.close_code().as_u16());
    }
}

#[tokio::test]
async fn start_is_answered_with_ready() {
    let mut c = connect();
    c.send(&ClientMessage::Start(start()));
    match c.recv_text().await {
        ServerMessage::Ready(r) => {
            assert!(!r.session_id.is_empty());
            assert_eq!((r.model.as_str(), r.sample_rate), ("test", 16_000));
            assert!(!r.resumed);
        }
        other => panic!("expected ready, got {other:?}"),
    }
    // A second `start` is `unexpected_message` (§3.1).
    c.send(&ClientMessage::Start(start()));
    c.expect_failure(ErrorCode::UnexpectedMessage).await;
}

#[tokio::test]
async fn ping_before_start_is_answered_with_pong() {
    let mut c = connect();
    c.send(&ClientMessage::Ping { id: Some(7) });
    match c.recv_text().await {
        ServerMessage::Pong { id } => assert_eq!(id, Some(7)),
        other => panic!("expected pong, got {other:?}"),
    }
    c.send(&ClientMessage::Start(start()));
    assert!(matches!(c.recv_text().await, ServerMessage::Ready(_)));
}

#[tokio::test]
async fn a_bad_first_message_is_an_error_and_a_close_code() {
    // Text other than `start`/`ping` before `start`: `unexpected_message`, close 4400.
    let c = connect();
    c.send(&ClientMessage::End);
    c.expect_failure(ErrorCode::UnexpectedMessage).await;
    assert_eq!(ErrorCode::UnexpectedMessage.close_code().as_u16(), 4400);
    // Binary before `start`: `audio_before_start`, close 4400.
    let c = connect();
    c.send_raw(Message::Binary(vec![0u8; 640].into()));
    c.expect_failure(ErrorCode::AudioBeforeStart).await;
    assert_eq!(ErrorCode::AudioBeforeStart.close_code().as_u16(), 4400);
    // Not JSON at all.
    let c = connect();
    c.send_raw(Message::Text("not json".into()));
    c.expect_failure(ErrorCode::BadJson).await;
}

impl Client {
    /// Sends `start`, expects `ready`, then sends `samples` samples of a tone in 0.1 s
    /// messages.
    async fn stream(&mut self, samples: usize) {
        self.send(&ClientMessage::Start(start()));
        assert!(matches!(self.recv_text().await, ServerMessage::Ready(_)));
        let pcm: Vec<f32> = (0..samples)
            .map(|i| (i as f32 * 0.05).sin() * 0.3)
            .collect();
        let bytes = start().audio.encode(&pcm);
        for chunk in bytes.chunks(3200) {
            self.send_raw(Message::Binary(chunk.to_vec().into()));
        }
    }

    /// Reads `frames` batches until `done`: consecutive frames from 0, `total` in all.
    async fn frames_until_done(&mut self, samples: usize) {
        let total = frame_count(samples as u64, 16_000);
        let mut next = 0u64;
        let done = loop {
            match self.recv_text().await {
                ServerMessage::Frames(batch) => {
                    assert_eq!(batch.first(), next);
                    next += batch.count() as u64;
                    assert!(next <= total);
                }
                ServerMessage::Done(done) => break done,
                other => panic!("expected frames or done, got {other:?}"),
            }
        };
        assert_eq!(next, total);
        assert_eq!(
            (done.total_frames, done.total_samples),
            (total, samples as u64)
        );
    }
}

/// Shutdown while streaming (§9): the session drains (every frame of the audio received,
/// `done`), then `error` and `status` `shutting_down`, close 1001.
#[tokio::test]
async fn shutdown_drains_the_session() {
    let mut c = connect();
    let samples = 8_000;
    c.stream(samples).await;
    // Let the session read every audio message first.
    tokio::time::sleep(Duration::from_millis(500)).await;
    c.shutdown.cancel();
    c.frames_until_done(samples).await;
    c.expect_failure(ErrorCode::ShuttingDown).await;
    assert_eq!(ErrorCode::ShuttingDown.close_code().as_u16(), 1001);
}

#[tokio::test]
async fn audio_gives_frames_and_end_gives_done() {
    let mut c = connect();
    let samples = 16_000 + 123;
    c.stream(samples).await;
    c.send(&ClientMessage::End);
    c.frames_until_done(samples).await;
    assert_eq!(
        match c.recv_text().await {
            ServerMessage::Status(s) => s,
            other => panic!("expected status, got {other:?}"),
        },
        Status::completed()
    );
    assert_eq!(c.expect_close().await, 1000);
}
