//! Websocket messages over `max_message_bytes` (issue 14 B.6): whatever their size (within
//! the read slack, far beyond it, or a frame header declaring 1 GiB) the client gets
//! `error message_too_large`, `status` and close 4413 in band, and the session ends for good:
//! a resume of it is `unknown_session`.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use mambatalk_protocol::{AudioEncoding, ClientMessage, Resume, ServerMessage};
use mambatalk_tests::{
    Received, TestServer, Ws, connect, expect_error, recv, send_msg, start, test_config,
};
use tokio::io::AsyncWriteExt;
use tokio_tungstenite::MaybeTlsStream;
use tokio_tungstenite::tungstenite::Message;

const RATE: u32 = 16_000;

/// What to send once the session streams.
enum Oversize {
    /// A binary message of this many bytes.
    Binary(usize),
    /// A text (`words`) message of about this many bytes.
    Text(usize),
    /// A raw binary frame header declaring 1 GiB, and nothing after it.
    Header1GiB,
}

/// Opens a session and returns it with its id.
async fn open(server: &TestServer) -> (Ws, String) {
    let mut ws = connect(&server.url()).await;
    send_msg(
        &mut ws,
        &ClientMessage::Start(start(RATE, 1, AudioEncoding::PcmS16le)),
    )
    .await;
    match recv(&mut ws).await {
        Received::Msg(ServerMessage::Ready(r)) => (ws, r.session_id.clone()),
        other => panic!("expected ready, got {other:?}"),
    }
}

/// Sends the oversize message without waiting for the send to complete (the server stops
/// reading it), then reads the error, status and close.
async fn send_oversize(
    mut ws: Ws,
    what: Oversize,
) -> (Option<String>, Option<String>, Option<u16>) {
    if let Oversize::Header1GiB = what {
        // FIN + binary, masked, 64-bit length 2^30, then the masking key.
        let mut header = vec![0x82u8, 0x80 | 127];
        header.extend_from_slice(&(1u64 << 30).to_be_bytes());
        header.extend_from_slice(&[1, 2, 3, 4]);
        match ws.get_mut() {
            MaybeTlsStream::Plain(tcp) => tcp.write_all(&header).await.unwrap(),
            _ => unreachable!("plain TCP"),
        }
    }
    let (mut tx, mut rx) = ws.split();
    let sender = tokio::spawn(async move {
        match what {
            Oversize::Binary(n) => {
                let _ = tx.send(Message::Binary(vec![0u8; n].into())).await;
            }
            Oversize::Text(n) => {
                let word = r#"{"word":"hello","start":1.0,"end":1.5},"#;
                let mut text = String::from(r#"{"type":"words","words":["#);
                while text.len() < n {
                    text.push_str(word);
                }
                text.push_str(r#"{"word":"end","start":2.0,"end":2.5}]}"#);
                let _ = tx.send(Message::Text(text.into())).await;
            }
            Oversize::Header1GiB => {}
        }
        tx
    });
    let (mut error, mut status, mut close) = (None, None, None);
    let read = async {
        while let Some(msg) = rx.next().await {
            match msg {
                Ok(Message::Text(t)) => match ServerMessage::from_json(t.as_str()).unwrap() {
                    ServerMessage::Error(e) => error = Some(e.code.as_str().to_owned()),
                    ServerMessage::Status(s) => {
                        assert!(!s.ok);
                        status = Some(s.reason.clone());
                    }
                    _ => {}
                },
                Ok(Message::Close(frame)) => {
                    close = frame.map(|f| u16::from(f.code));
                    break;
                }
                Ok(_) => {}
                Err(_) => break,
            }
        }
    };
    tokio::time::timeout(Duration::from_secs(20), read)
        .await
        .expect("no close from the server");
    sender.abort();
    (error, status, close)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversize_messages_get_4413_in_band_and_end_the_session_for_good() {
    let mut config = test_config();
    config.resume_grace = Duration::from_secs(30);
    let limit = config.max_message_bytes;
    let server = TestServer::start(config).await;
    for what in [
        Oversize::Binary(limit + 1000),
        Oversize::Binary(3_000_000),
        Oversize::Text(3_000_000),
        Oversize::Header1GiB,
    ] {
        let label = match &what {
            Oversize::Binary(n) => format!("binary {n}"),
            Oversize::Text(n) => format!("text {n}"),
            Oversize::Header1GiB => "1 GiB frame header".to_owned(),
        };
        let (ws, id) = open(&server).await;
        let (error, status, close) = send_oversize(ws, what).await;
        assert_eq!(error.as_deref(), Some("message_too_large"), "{label}");
        assert_eq!(status.as_deref(), Some("message_too_large"), "{label}");
        assert_eq!(close, Some(4413), "{label}");
        // The session is over: a resume finds nothing.
        let mut again = connect(&server.url()).await;
        let mut s = start(RATE, 1, AudioEncoding::PcmS16le);
        s.resume = Some(Resume {
            session_id: id,
            last_frame: None,
        });
        send_msg(&mut again, &ClientMessage::Start(s)).await;
        expect_error(&mut again, "unknown_session", 4400).await;
    }
    server.shutdown().await.unwrap();
}
