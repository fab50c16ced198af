//! Error codes, close codes and their mapping.
#![allow(clippy::unwrap_used)]

use mambatalk_protocol::{CloseCode, ErrorCode, ErrorMessage, ProtocolError, Status};

#[test]
fn every_error_code_has_the_specified_close_code() {
    let expected = [
        ("bad_json", 4400),
        ("unknown_type", 4400),
        ("bad_field", 4400),
        ("unexpected_message", 4400),
        ("audio_before_start", 4400),
        ("unsupported_version", 4400),
        ("unsupported_rate", 4400),
        ("unsupported_encoding", 4400),
        ("bad_channels", 4400),
        ("odd_byte_count", 4400),
        ("non_finite_audio", 4400),
        ("empty_audio", 4400),
        ("message_too_large", 4413),
        ("session_too_long", 4413),
        ("bad_words", 4400),
        ("binary_after_end", 4400),
        ("too_many_sessions", 4429),
        ("unauthorized", 4401),
        ("idle_timeout", 4408),
        ("slow_consumer", 4429),
        ("unknown_session", 4400),
        ("bad_resume", 4400),
        ("shutting_down", 1001),
        ("session_taken_over", 4409),
        ("internal", 4500),
    ];
    assert_eq!(expected.len(), ErrorCode::ALL.len());
    for (code, (name, close)) in ErrorCode::ALL.into_iter().zip(expected) {
        assert_eq!(code.as_str(), name);
        assert_eq!(name.parse::<ErrorCode>().unwrap(), code);
        assert_eq!(code.to_string(), name);
        assert_eq!(code.close_code().as_u16(), close, "{name}");
        assert_eq!(serde_json::to_string(&code).unwrap(), format!("\"{name}\""));
    }
    assert!("no_such_code".parse::<ErrorCode>().is_err());
}

#[test]
fn close_codes_roundtrip_through_numbers() {
    for code in CloseCode::ALL {
        assert_eq!(CloseCode::from_u16(code.as_u16()), Some(code));
        assert_eq!(u16::from(code), code.as_u16());
    }
    assert_eq!(CloseCode::from_u16(1006), None);
}

#[test]
fn error_message_from_protocol_error_keeps_code_and_text() {
    let err = ProtocolError::UnsupportedSampleRate { found: 96_000 };
    let msg = ErrorMessage::from(&err);
    assert_eq!(msg.code, ErrorCode::UnsupportedRate);
    assert_eq!(msg.close_code(), CloseCode::BadInput);
    assert!(msg.message.contains("96000"), "{}", msg.message);
}

#[test]
fn status_close_codes() {
    assert_eq!(Status::completed().close_code(), Some(CloseCode::Normal));
    assert_eq!(
        Status::failed(ErrorCode::Unauthorized).close_code(),
        Some(CloseCode::Unauthorized)
    );
    assert_eq!(
        Status::failed(ErrorCode::Unauthorized).reason,
        "unauthorized"
    );
}
