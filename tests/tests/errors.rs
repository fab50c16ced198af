//! One test per malformed input: the documented error code, `status`, the close code, and the
//! server keeps serving afterwards.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

use mambatalk_protocol::{AudioEncoding, ClientMessage};
use mambatalk_tests::*;

fn start16() -> String {
    ClientMessage::Start(start(16_000, 1, AudioEncoding::PcmS16le)).to_json()
}

/// Opens a connection, sends `messages` (text or binary), and expects `code` / `close`; then
/// checks the same server still completes a session.
async fn rejects(config: mambatalk_server::Config, messages: Vec<Msg>, code: &str, close: u16) {
    let server = TestServer::start(config).await;
    let mut ws = connect(&server.url()).await;
    for m in messages {
        match m {
            Msg::Text(t) => send_text(&mut ws, t).await,
            Msg::Binary(b) => send_binary(&mut ws, b).await,
        }
    }
    expect_error(&mut ws, code, close).await;
    assert_serves(&server.url()).await;
    server.shutdown().await.unwrap();
}

enum Msg {
    Text(String),
    Binary(Vec<u8>),
}

fn text(s: impl Into<String>) -> Msg {
    Msg::Text(s.into())
}

#[tokio::test]
async fn bad_json() {
    rejects(test_config(), vec![text("{not json")], "bad_json", 4400).await;
}

#[tokio::test]
async fn unknown_type() {
    rejects(
        test_config(),
        vec![text(r#"{"type":"hello"}"#)],
        "unknown_type",
        4400,
    )
    .await;
}

#[tokio::test]
async fn audio_before_start() {
    rejects(
        test_config(),
        vec![Msg::Binary(vec![0; 320])],
        "audio_before_start",
        4400,
    )
    .await;
}

#[tokio::test]
async fn message_before_start() {
    rejects(
        test_config(),
        vec![text(r#"{"type":"end"}"#)],
        "unexpected_message",
        4400,
    )
    .await;
}

#[tokio::test]
async fn wrong_version() {
    rejects(
        test_config(),
        vec![text(r#"{"type":"start","version":2,"sample_rate":16000}"#)],
        "unsupported_version",
        4400,
    )
    .await;
}

#[tokio::test]
async fn unsupported_rate() {
    rejects(
        test_config(),
        vec![text(r#"{"type":"start","version":1,"sample_rate":96000}"#)],
        "unsupported_rate",
        4400,
    )
    .await;
}

#[tokio::test]
async fn unsupported_encoding() {
    let msg = r#"{"type":"start","version":1,"sample_rate":16000,"encoding":"mp3"}"#;
    rejects(test_config(), vec![text(msg)], "unsupported_encoding", 4400).await;
}

#[tokio::test]
async fn second_start() {
    rejects(
        test_config(),
        vec![text(start16()), text(start16())],
        "unexpected_message",
        4400,
    )
    .await;
}

#[tokio::test]
async fn odd_byte_count_for_s16() {
    rejects(
        test_config(),
        vec![text(start16()), Msg::Binary(vec![0; 3])],
        "odd_byte_count",
        4400,
    )
    .await;
}

#[tokio::test]
async fn empty_audio() {
    rejects(
        test_config(),
        vec![text(start16()), Msg::Binary(Vec::new())],
        "empty_audio",
        4400,
    )
    .await;
}

#[tokio::test]
async fn nan_in_f32_audio() {
    let s = ClientMessage::Start(start(16_000, 1, AudioEncoding::PcmF32le)).to_json();
    let mut bytes = mambatalk_protocol::encode_pcm(&[0.1; 100], AudioEncoding::PcmF32le);
    bytes.extend_from_slice(&f32::NAN.to_le_bytes());
    rejects(
        test_config(),
        vec![text(s), Msg::Binary(bytes)],
        "non_finite_audio",
        4400,
    )
    .await;
}

#[tokio::test]
async fn oversized_binary_message() {
    let mut config = test_config();
    config.max_message_bytes = 4096;
    rejects(
        config,
        vec![text(start16()), Msg::Binary(vec![0; 4098])],
        "message_too_large",
        4413,
    )
    .await;
}

#[tokio::test]
async fn oversized_text_message() {
    let mut config = test_config();
    config.max_message_bytes = 4096;
    let big = format!(r#"{{"type":"ping","pad":"{}"}}"#, "x".repeat(5000));
    rejects(config, vec![text(big)], "message_too_large", 4413).await;
}

#[tokio::test]
async fn words_with_end_before_start() {
    let words = r#"{"type":"words","words":[{"word":"hi","start":1.0,"end":0.5}]}"#;
    rejects(
        test_config(),
        vec![text(start16()), text(words)],
        "bad_words",
        4400,
    )
    .await;
}

/// Words are bounded per session: re-sending a message is harmless (duplicates are
/// ignored), but more than MAX_PENDING_WORDS distinct words that are still ahead is
/// `bad_words` (4400), and the server goes on serving others.
#[tokio::test]
async fn too_many_pending_words() {
    use mambatalk_model::stream::session::MAX_PENDING_WORDS;
    let message = |from: usize, n: usize| {
        let words: Vec<String> = (from..from + n)
            .map(|k| {
                format!(
                    r#"{{"word":"w","start":{}.0,"end":{}.5}}"#,
                    100 + k,
                    100 + k
                )
            })
            .collect();
        format!(r#"{{"type":"words","words":[{}]}}"#, words.join(","))
    };
    let half = MAX_PENDING_WORDS / 2;
    let msgs = vec![
        text(start16()),
        text(message(0, half)),
        text(message(0, half)),
        text(message(half, half)),
        text(message(0, half)),
        text(message(2 * half, 1)),
    ];
    rejects(test_config(), msgs, "bad_words", 4400).await;
}

#[tokio::test]
async fn binary_after_end() {
    let audio = vec![0u8; 32_000 * 3];
    rejects(
        test_config(),
        vec![
            text(start16()),
            Msg::Binary(audio),
            text(r#"{"type":"end"}"#),
            Msg::Binary(vec![0; 320]),
        ],
        "binary_after_end",
        4400,
    )
    .await;
}

#[tokio::test]
async fn session_too_long() {
    let mut config = test_config();
    config.max_session_seconds = 1;
    let audio = vec![0u8; 32_000 + 2];
    rejects(
        config,
        vec![text(start16()), Msg::Binary(audio)],
        "session_too_long",
        4413,
    )
    .await;
}

#[tokio::test]
async fn resume_is_refused_as_unknown_session() {
    let msg = r#"{"type":"start","version":1,"sample_rate":16000,"resume":{"session_id":"nope","last_frame":3}}"#;
    rejects(test_config(), vec![text(msg)], "unknown_session", 4400).await;
}

#[tokio::test]
async fn unknown_speaker_name() {
    let msg = r#"{"type":"start","version":1,"sample_rate":16000,"speaker":"nobody"}"#;
    rejects(test_config(), vec![text(msg)], "bad_field", 4400).await;
}

#[tokio::test]
async fn too_many_sessions() {
    let mut config = test_config();
    config.max_sessions = 1;
    let server = TestServer::start(config).await;
    let mut first = connect(&server.url()).await;
    send_text(&mut first, start16()).await;
    assert!(matches!(
        recv(&mut first).await,
        Received::Msg(mambatalk_protocol::ServerMessage::Ready(_))
    ));
    let mut second = connect(&server.url()).await;
    send_text(&mut second, start16()).await;
    expect_error(&mut second, "too_many_sessions", 4429).await;
    // The first session is unaffected and completes; then the slot is free again.
    send_binary(&mut first, vec![0; 3200]).await;
    send_text(&mut first, r#"{"type":"end"}"#).await;
    let mut t = Transcript::default();
    collect(&mut first, &mut t).await;
    check_completed(&t, 1600, 16_000);
    assert_serves(&server.url()).await;
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn missing_token() {
    let mut config = test_config();
    config.token = Some("secret".into());
    let server = TestServer::start(config).await;
    let mut ws = connect(&server.url()).await;
    send_text(&mut ws, start16()).await;
    expect_error(&mut ws, "unauthorized", 4401).await;
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn wrong_token_in_header_or_start() {
    let mut config = test_config();
    config.token = Some("secret".into());
    let server = TestServer::start(config).await;
    let mut ws = try_connect(&server.url(), Some("Bearer wrong"))
        .await
        .unwrap();
    send_text(&mut ws, start16()).await;
    expect_error(&mut ws, "unauthorized", 4401).await;
    // The header takes precedence over a correct start.token.
    let mut ws = try_connect(&server.url(), Some("Bearer wrong"))
        .await
        .unwrap();
    send_text(
        &mut ws,
        r#"{"type":"start","version":1,"sample_rate":16000,"token":"secret"}"#,
    )
    .await;
    expect_error(&mut ws, "unauthorized", 4401).await;
    let mut ws = connect(&server.url()).await;
    send_text(
        &mut ws,
        r#"{"type":"start","version":1,"sample_rate":16000,"token":"nope"}"#,
    )
    .await;
    expect_error(&mut ws, "unauthorized", 4401).await;
    // Correct tokens, either way, are accepted.
    for (auth, msg) in [
        (Some("Bearer secret"), start16()),
        (
            None,
            r#"{"type":"start","version":1,"sample_rate":16000,"token":"secret"}"#.to_owned(),
        ),
    ] {
        let mut ws = try_connect(&server.url(), auth).await.unwrap();
        send_text(&mut ws, msg).await;
        send_text(&mut ws, r#"{"type":"end"}"#).await;
        let mut t = Transcript::default();
        collect(&mut ws, &mut t).await;
        assert!(t.ready.is_some());
        check_completed(&t, 0, 16_000);
    }
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn idle_timeout_after_start() {
    let mut config = test_config();
    config.idle_timeout = Duration::from_millis(400);
    let server = TestServer::start(config).await;
    let mut ws = connect(&server.url()).await;
    send_text(&mut ws, start16()).await;
    send_binary(&mut ws, vec![0; 3200]).await;
    let t = expect_error(&mut ws, "idle_timeout", 4408).await;
    assert!(t.ready.is_some());
    // Before start the same timeout applies.
    let mut ws = connect(&server.url()).await;
    expect_error(&mut ws, "idle_timeout", 4408).await;
    assert_serves(&server.url()).await;
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn ping_gets_pong_and_http_endpoints_answer() {
    let server = TestServer::start(test_config()).await;
    let mut ws = connect(&server.url()).await;
    send_text(&mut ws, r#"{"type":"ping","id":42}"#).await;
    match recv(&mut ws).await {
        Received::Msg(mambatalk_protocol::ServerMessage::Pong { id }) => assert_eq!(id, Some(42)),
        other => panic!("expected pong, got {other:?}"),
    }
    drop(ws);
    for (path, needle) in [
        ("/health", "ok"),
        ("/ready", "ready"),
        ("/v1/models", "\"trained\":false"),
        ("/metrics", "mambatalk_"),
    ] {
        let body = http_get(&server.addr, path).await;
        assert!(body.starts_with("HTTP/1.1 200"), "{path}: {body}");
        assert!(body.contains(needle), "{path}: {body}");
    }
    server.shutdown().await.unwrap();
}

#[tokio::test]
async fn disallowed_origin_is_refused_before_the_upgrade() {
    let mut config = test_config();
    config.allowed_origins = vec!["http://good.example".into()];
    let server = TestServer::start(config).await;
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        server.url(),
    )
    .unwrap();
    req.headers_mut()
        .insert("origin", "http://evil.example".parse().unwrap());
    match tokio_tungstenite::connect_async(req).await {
        Err(tokio_tungstenite::tungstenite::Error::Http(resp)) => {
            assert_eq!(resp.status().as_u16(), 403);
            // The refusal carries the JSON error body of PROTOCOL §14.5.
            let body: serde_json::Value =
                serde_json::from_slice(resp.body().as_deref().unwrap_or_default()).unwrap();
            assert_eq!(body["error"]["code"], "forbidden_origin", "{body}");
        }
        other => panic!("expected HTTP 403, got {:?}", other.map(|_| ())),
    }
    let mut req = tokio_tungstenite::tungstenite::client::IntoClientRequest::into_client_request(
        server.url(),
    )
    .unwrap();
    req.headers_mut()
        .insert("origin", "http://good.example".parse().unwrap());
    assert!(tokio_tungstenite::connect_async(req).await.is_ok());
    server.shutdown().await.unwrap();
}
