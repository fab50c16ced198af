//! One named test per malformed input: each must be rejected with a precise error
//! (variant, wire code and close code).
#![allow(clippy::unwrap_used)]

mod common;

use mambatalk_protocol::frames::FRAME_HEADER_LEN;
use mambatalk_protocol::{
    AudioEncoding, ChannelSet, ClientMessage, CloseCode, ErrorCode, FrameBatch, FrameLayout,
    ProtocolError, RotationFormat, ServerMessage, Word, decode_pcm,
};

/// Decodes a client message that must fail, checking its wire code.
fn reject(json: &str, code: ErrorCode) -> ProtocolError {
    let err = ClientMessage::from_json(json).expect_err(json);
    assert_eq!(err.code(), code, "{json}: {err}");
    assert_eq!(err.close_code(), code.close_code());
    err
}

fn start_with(extra: &str) -> String {
    format!(r#"{{"type":"start","version":1,"sample_rate":16000{extra}}}"#)
}

fn field_of(err: &ProtocolError) -> &str {
    match err {
        ProtocolError::BadField { field, .. }
        | ProtocolError::MissingField { field }
        | ProtocolError::BadWords { field, .. } => field,
        other => panic!("no field in {other:?}"),
    }
}

// ----- envelope ------------------------------------------------------------------

#[test]
fn bad_json_is_rejected() {
    let err = reject(r#"{"type":"start","#, ErrorCode::BadJson);
    assert!(matches!(err, ProtocolError::BadJson(_)));
    assert_eq!(err.close_code(), CloseCode::BadInput);
}

#[test]
fn non_object_json_is_rejected() {
    let err = reject(r#"["start"]"#, ErrorCode::BadJson);
    assert_eq!(err, ProtocolError::NotAnObject);
}

#[test]
fn missing_type_is_rejected() {
    let err = reject(r#"{"version":1}"#, ErrorCode::BadJson);
    assert_eq!(err, ProtocolError::MissingType);
}

#[test]
fn non_string_type_is_rejected() {
    let err = reject(r#"{"type":5}"#, ErrorCode::BadJson);
    assert_eq!(err, ProtocolError::MissingType);
}

#[test]
fn unknown_type_is_rejected() {
    let err = reject(r#"{"type":"stop"}"#, ErrorCode::UnknownType);
    assert_eq!(err, ProtocolError::UnknownType("stop".into()));
}

#[test]
fn server_message_type_from_client_is_rejected() {
    reject(r#"{"type":"ready"}"#, ErrorCode::UnknownType);
}

// ----- start ---------------------------------------------------------------------

#[test]
fn missing_version_is_rejected() {
    let err = reject(
        r#"{"type":"start","sample_rate":16000}"#,
        ErrorCode::BadField,
    );
    assert_eq!(
        err,
        ProtocolError::MissingField {
            field: "version".into()
        }
    );
}

#[test]
fn wrong_version_is_rejected() {
    let err = reject(
        r#"{"type":"start","version":2,"sample_rate":16000}"#,
        ErrorCode::UnsupportedVersion,
    );
    assert_eq!(err, ProtocolError::UnsupportedVersion { found: 2 });
    assert_eq!(err.close_code().as_u16(), 4400);
}

#[test]
fn wrong_version_is_reported_before_other_fields() {
    reject(
        r#"{"type":"start","version":0,"sample_rate":"fast"}"#,
        ErrorCode::UnsupportedVersion,
    );
}

#[test]
fn non_integer_version_is_rejected() {
    let err = reject(
        r#"{"type":"start","version":"1","sample_rate":16000}"#,
        ErrorCode::BadField,
    );
    assert_eq!(field_of(&err), "version");
}

#[test]
fn missing_sample_rate_is_rejected() {
    let err = reject(r#"{"type":"start","version":1}"#, ErrorCode::BadField);
    assert_eq!(
        err,
        ProtocolError::MissingField {
            field: "sample_rate".into()
        }
    );
}

#[test]
fn sample_rate_out_of_range_is_rejected() {
    for rate in [0u64, 7999, 48_001, 96_000, 1 << 40] {
        let err = reject(
            &format!(r#"{{"type":"start","version":1,"sample_rate":{rate}}}"#),
            ErrorCode::UnsupportedRate,
        );
        assert_eq!(err, ProtocolError::UnsupportedSampleRate { found: rate });
    }
}

#[test]
fn sample_rate_bounds_are_inclusive() {
    for rate in [8000, 48_000] {
        ClientMessage::from_json(&format!(
            r#"{{"type":"start","version":1,"sample_rate":{rate}}}"#
        ))
        .unwrap();
    }
}

#[test]
fn non_integer_sample_rate_is_rejected() {
    let err = reject(
        r#"{"type":"start","version":1,"sample_rate":16000.5}"#,
        ErrorCode::BadField,
    );
    assert_eq!(field_of(&err), "sample_rate");
}

#[test]
fn bad_channel_count_is_rejected() {
    for channels in [0u64, 3, 6] {
        let err = reject(
            &start_with(&format!(r#","channels":{channels}"#)),
            ErrorCode::BadChannels,
        );
        assert_eq!(err, ProtocolError::BadChannels { found: channels });
    }
}

#[test]
fn unknown_encoding_is_rejected() {
    let err = reject(
        &start_with(r#","encoding":"opus""#),
        ErrorCode::UnsupportedEncoding,
    );
    assert_eq!(
        err,
        ProtocolError::UnsupportedEncoding {
            found: "opus".into()
        }
    );
}

#[test]
fn non_string_encoding_is_rejected() {
    let err = reject(&start_with(r#","encoding":16"#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "encoding");
}

#[test]
fn unknown_rotation_is_rejected() {
    let err = reject(&start_with(r#","rotation":"euler""#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "rotation");
}

#[test]
fn unsupported_quaternion_order_is_rejected() {
    let err = reject(
        &start_with(r#","rotation":"quaternion","quaternion_order":"xyzw""#),
        ErrorCode::BadField,
    );
    assert_eq!(field_of(&err), "quaternion_order");
}

#[test]
fn unknown_output_format_is_rejected() {
    let err = reject(&start_with(r#","format":"msgpack""#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "format");
}

#[test]
fn non_boolean_channel_flag_is_rejected() {
    let err = reject(&start_with(r#","hands":"yes""#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "hands");
}

#[test]
fn all_channel_groups_disabled_is_rejected() {
    reject(
        &start_with(r#","body":false,"hands":false,"face":false,"trans":false"#),
        ErrorCode::BadField,
    );
}

#[test]
fn speaker_id_out_of_range_is_rejected() {
    let err = reject(&start_with(r#","speaker":25"#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "speaker");
    reject(&start_with(r#","speaker":-1"#), ErrorCode::BadField);
}

#[test]
fn empty_speaker_name_is_rejected() {
    let err = reject(&start_with(r#","speaker":"  ""#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "speaker");
}

#[test]
fn overlong_speaker_name_is_rejected() {
    let name = "x".repeat(65);
    reject(
        &start_with(&format!(r#","speaker":"{name}""#)),
        ErrorCode::BadField,
    );
}

#[test]
fn speaker_of_wrong_type_is_rejected() {
    let err = reject(&start_with(r#","speaker":[1]"#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "speaker");
}

#[test]
fn intensity_out_of_range_is_rejected() {
    for v in ["-0.1", "2.01", "1e300"] {
        let err = reject(
            &start_with(&format!(r#","intensity":{v}"#)),
            ErrorCode::BadField,
        );
        assert_eq!(field_of(&err), "intensity");
    }
}

#[test]
fn word_wait_ms_too_large_is_rejected() {
    let err = reject(&start_with(r#","word_wait_ms":5001"#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "word_wait_ms");
}

#[test]
fn negative_word_wait_ms_is_rejected() {
    let err = reject(&start_with(r#","word_wait_ms":-5"#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "word_wait_ms");
}

#[test]
fn seeds_outside_the_exact_json_integers_are_rejected() {
    for bad in [
        r#","seed":9007199254740992"#,
        r#","seed":-1"#,
        r#","seed":1.5"#,
        r#","seed":"7""#,
    ] {
        let err = reject(&start_with(bad), ErrorCode::BadField);
        assert_eq!(field_of(&err), "seed", "{bad}");
    }
    let ok = start_with(r#","seed":9007199254740991"#);
    let ClientMessage::Start(s) = ClientMessage::from_json(&ok).unwrap() else {
        panic!("not a start")
    };
    assert_eq!(s.seed, Some(mambatalk_protocol::MAX_SEED));
}

#[test]
fn non_string_token_is_rejected() {
    let err = reject(&start_with(r#","token":123"#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "token");
}

#[test]
fn resume_of_wrong_type_is_rejected() {
    let err = reject(&start_with(r#","resume":"s-1""#), ErrorCode::BadField);
    assert_eq!(field_of(&err), "resume");
}

#[test]
fn resume_without_session_id_is_rejected() {
    let err = reject(
        &start_with(r#","resume":{"last_frame":3}"#),
        ErrorCode::BadField,
    );
    assert_eq!(
        err,
        ProtocolError::MissingField {
            field: "resume.session_id".into()
        }
    );
}

#[test]
fn resume_with_empty_session_id_is_rejected() {
    let err = reject(
        &start_with(r#","resume":{"session_id":""}"#),
        ErrorCode::BadField,
    );
    assert_eq!(field_of(&err), "resume.session_id");
}

#[test]
fn resume_with_negative_last_frame_is_rejected() {
    let err = reject(
        &start_with(r#","resume":{"session_id":"s-1","last_frame":-1}"#),
        ErrorCode::BadField,
    );
    assert_eq!(field_of(&err), "resume.last_frame");
}

// ----- control / ping ------------------------------------------------------------

#[test]
fn empty_control_is_rejected() {
    reject(r#"{"type":"control"}"#, ErrorCode::BadField);
}

#[test]
fn control_intensity_out_of_range_is_rejected() {
    let err = reject(r#"{"type":"control","intensity":3}"#, ErrorCode::BadField);
    assert_eq!(field_of(&err), "intensity");
}

#[test]
fn control_speaker_out_of_range_is_rejected() {
    let err = reject(r#"{"type":"control","speaker":100}"#, ErrorCode::BadField);
    assert_eq!(field_of(&err), "speaker");
}

#[test]
fn ping_with_non_integer_id_is_rejected() {
    let err = reject(r#"{"type":"ping","id":"abc"}"#, ErrorCode::BadField);
    assert_eq!(field_of(&err), "id");
}

// ----- audio ---------------------------------------------------------------------

#[test]
fn empty_audio_is_rejected() {
    let err = decode_pcm(&[], AudioEncoding::PcmS16le, 1).unwrap_err();
    assert_eq!(err, ProtocolError::EmptyAudio);
    assert_eq!(err.code(), ErrorCode::EmptyAudio);
}

#[test]
fn odd_byte_count_for_s16_is_rejected() {
    let err = decode_pcm(&[0, 0, 0], AudioEncoding::PcmS16le, 1).unwrap_err();
    assert!(matches!(
        err,
        ProtocolError::MisalignedAudio {
            len: 3,
            block: 2,
            ..
        }
    ));
    assert_eq!(err.code(), ErrorCode::OddByteCount);
    assert_eq!(err.close_code().as_u16(), 4400);
}

#[test]
fn stereo_s16_length_not_multiple_of_four_is_rejected() {
    let err = decode_pcm(&[0; 6], AudioEncoding::PcmS16le, 2).unwrap_err();
    assert!(matches!(
        err,
        ProtocolError::MisalignedAudio {
            len: 6,
            block: 4,
            ..
        }
    ));
    assert_eq!(err.code(), ErrorCode::OddByteCount);
}

#[test]
fn f32_length_not_multiple_of_four_is_rejected() {
    let err = decode_pcm(&[0; 6], AudioEncoding::PcmF32le, 1).unwrap_err();
    assert!(matches!(
        err,
        ProtocolError::MisalignedAudio {
            len: 6,
            block: 4,
            ..
        }
    ));
    assert_eq!(err.code(), ErrorCode::OddByteCount);
}

#[test]
fn stereo_f32_length_not_multiple_of_eight_is_rejected() {
    let err = decode_pcm(&[0; 12], AudioEncoding::PcmF32le, 2).unwrap_err();
    assert!(matches!(
        err,
        ProtocolError::MisalignedAudio {
            len: 12,
            block: 8,
            ..
        }
    ));
}

#[test]
fn nan_in_f32_audio_is_rejected() {
    let mut bytes = 0.5f32.to_le_bytes().to_vec();
    bytes.extend_from_slice(&f32::NAN.to_le_bytes());
    let err = decode_pcm(&bytes, AudioEncoding::PcmF32le, 1).unwrap_err();
    assert_eq!(err, ProtocolError::NonFiniteAudio { index: 1 });
    assert_eq!(err.code(), ErrorCode::NonFiniteAudio);
}

#[test]
fn infinity_in_f32_audio_is_rejected() {
    let bytes = f32::NEG_INFINITY.to_le_bytes();
    let err = decode_pcm(&bytes, AudioEncoding::PcmF32le, 1).unwrap_err();
    assert_eq!(err, ProtocolError::NonFiniteAudio { index: 0 });
}

#[test]
fn unsupported_channel_count_in_decoder_is_rejected() {
    let err = decode_pcm(&[0; 8], AudioEncoding::PcmS16le, 3).unwrap_err();
    assert_eq!(err, ProtocolError::BadChannels { found: 3 });
}

#[test]
fn message_too_large_maps_to_4413() {
    let err = ProtocolError::MessageTooLarge {
        size: 2_000_000,
        limit: 1 << 20,
    };
    assert_eq!(err.code(), ErrorCode::MessageTooLarge);
    assert_eq!(err.close_code().as_u16(), 4413);
}

// ----- words ---------------------------------------------------------------------

#[test]
fn words_without_shape_is_rejected() {
    let err = reject(r#"{"type":"words","offset":1.0}"#, ErrorCode::BadWords);
    assert!(matches!(err, ProtocolError::BadWords { .. }));
}

#[test]
fn words_with_two_shapes_is_rejected() {
    let err = reject(
        r#"{"type":"words","words":[],"word_boundaries":[]}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(err, ProtocolError::BadWords { .. }));
}

#[test]
fn words_of_wrong_type_is_rejected() {
    let err = reject(
        r#"{"type":"words","words":{"word":"a"}}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(field_of(&err), "words");
}

#[test]
fn words_end_before_start_is_rejected() {
    let err = reject(
        r#"{"type":"words","words":[{"word":"a","start":0.0,"end":0.1},{"word":"b","start":0.5,"end":0.4}]}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(
        err,
        ProtocolError::WordEndBeforeStart {
            location: "words[1]".into(),
            start: 0.5,
            end: 0.4
        }
    );
}

#[test]
fn negative_word_time_is_rejected() {
    let err = reject(
        r#"{"type":"words","words":[{"word":"a","start":-0.1,"end":0.1}]}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(
        err,
        ProtocolError::NegativeWordTime {
            location: "words[0].start".into(),
            value: -0.1
        }
    );
}

#[test]
fn negative_offset_is_rejected() {
    let err = reject(
        r#"{"type":"words","offset":-1,"words":[]}"#,
        ErrorCode::BadWords,
    );
    assert!(
        matches!(err, ProtocolError::NegativeWordTime { ref location, .. } if location == "offset")
    );
}

#[test]
fn nan_word_time_is_rejected() {
    let err = Word::new("a", f64::NAN, 1.0).unwrap_err();
    assert_eq!(
        err,
        ProtocolError::NonFiniteWordTime {
            location: "word.start".into()
        }
    );
    assert_eq!(err.code(), ErrorCode::BadWords);
    let err = Word::new("a", 0.0, f64::INFINITY).unwrap_err();
    assert_eq!(
        err,
        ProtocolError::NonFiniteWordTime {
            location: "word.end".into()
        }
    );
}

#[test]
fn word_time_overflowing_to_infinity_is_rejected() {
    let err = reject(
        r#"{"type":"words","offset":1.7e308,"words":[{"word":"a","start":0,"end":1.7e308}]}"#,
        ErrorCode::BadWords,
    );
    assert!(
        matches!(err, ProtocolError::NonFiniteWordTime { .. }),
        "{err:?}"
    );
}

#[test]
fn empty_word_text_is_rejected() {
    let err = reject(
        r#"{"type":"words","words":[{"word":"","start":0,"end":0.1}]}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(
        err,
        ProtocolError::EmptyWord {
            location: "words[0]".into()
        }
    );
}

#[test]
fn whitespace_word_text_is_rejected() {
    let err = reject(
        r#"{"type":"words","words":[{"word":" \t ","start":0,"end":0.1}]}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(
        err,
        ProtocolError::EmptyWord {
            location: "words[0]".into()
        }
    );
}

#[test]
fn word_with_missing_end_is_rejected() {
    let err = reject(
        r#"{"type":"words","words":[{"word":"a","start":0}]}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(field_of(&err), "words[0].end");
}

#[test]
fn word_with_string_time_is_rejected() {
    let err = reject(
        r#"{"type":"words","words":[{"word":"a","start":"0.1","end":0.2}]}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(field_of(&err), "words[0].start");
}

#[test]
fn alignment_length_mismatch_is_rejected() {
    let err = reject(
        r#"{"type":"words","alignment":{"characters":["h","i"],"character_start_times_seconds":[0.0],"character_end_times_seconds":[0.1,0.2]}}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(
        err,
        ProtocolError::WordArrayLengthMismatch {
            field: "alignment.character_start_times_seconds".into(),
            expected: 2,
            found: 1
        }
    );
}

#[test]
fn alignment_ms_length_mismatch_is_rejected() {
    let err = reject(
        r#"{"type":"words","alignment":{"chars":["h","i"],"charStartTimesMs":[0,100],"charDurationsMs":[100,100,100]}}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(
        err,
        ProtocolError::WordArrayLengthMismatch { expected: 2, found: 3, ref field } if field == "alignment.charDurationsMs"
    ));
}

#[test]
fn alignment_character_end_before_start_is_rejected() {
    let err = reject(
        r#"{"type":"words","alignment":{"characters":["h","i"],"character_start_times_seconds":[0.0,0.3],"character_end_times_seconds":[0.1,0.2]}}"#,
        ErrorCode::BadWords,
    );
    assert!(
        matches!(err, ProtocolError::WordEndBeforeStart { ref location, .. } if location == "alignment.characters[1]")
    );
}

#[test]
fn alignment_negative_time_is_rejected() {
    let err = reject(
        r#"{"type":"words","alignment":{"chars":["a"],"charStartTimesMs":[-5],"charDurationsMs":[10]}}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(err, ProtocolError::NegativeWordTime { .. }));
}

#[test]
fn alignment_negative_duration_is_rejected() {
    let err = reject(
        r#"{"type":"words","alignment":{"chars":["a"],"charStartTimesMs":[5],"charDurationsMs":[-10]}}"#,
        ErrorCode::BadWords,
    );
    assert!(
        matches!(err, ProtocolError::NegativeWordTime { ref location, .. } if location == "alignment.charDurationsMs[0]")
    );
}

#[test]
fn alignment_without_known_arrays_is_rejected() {
    let err = reject(
        r#"{"type":"words","alignment":{"letters":["a"]}}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(field_of(&err), "alignment");
}

#[test]
fn alignment_non_string_character_is_rejected() {
    let err = reject(
        r#"{"type":"words","alignment":{"characters":["a",7],"character_start_times_seconds":[0,1],"character_end_times_seconds":[1,2]}}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(field_of(&err), "alignment.characters[1]");
}

#[test]
fn speech_marks_malformed_line_is_rejected() {
    let err = reject(
        r#"{"type":"words","speech_marks":"{\"time\":0,\"type\":\"word\",\"value\":\"a\"}\n{not json"}"#,
        ErrorCode::BadWords,
    );
    assert!(
        matches!(err, ProtocolError::BadSpeechMark { line: 2, .. }),
        "{err:?}"
    );
}

#[test]
fn speech_mark_without_time_is_rejected() {
    let err = reject(
        r#"{"type":"words","speech_marks":"{\"type\":\"word\",\"value\":\"a\"}"}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(err, ProtocolError::BadSpeechMark { line: 1, .. }));
}

#[test]
fn speech_mark_without_type_is_rejected() {
    let err = reject(
        r#"{"type":"words","speech_marks":[{"time":0,"value":"a"}]}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(err, ProtocolError::BadSpeechMark { line: 1, .. }));
}

#[test]
fn speech_marks_out_of_order_are_rejected() {
    let err = reject(
        r#"{"type":"words","speech_marks":[{"time":500,"type":"word","value":"a"},{"time":100,"type":"word","value":"b"}]}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(err, ProtocolError::WordEndBeforeStart { .. }));
}

#[test]
fn speech_marks_end_time_before_last_word_is_rejected() {
    let err = reject(
        r#"{"type":"words","end_time":0.2,"speech_marks":[{"time":500,"type":"word","value":"a"}]}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(err, ProtocolError::WordEndBeforeStart { .. }));
}

#[test]
fn speech_mark_with_negative_time_is_rejected() {
    let err = reject(
        r#"{"type":"words","speech_marks":[{"time":-3,"type":"word","value":"a"}]}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(err, ProtocolError::NegativeWordTime { .. }));
}

#[test]
fn speech_mark_with_empty_value_is_rejected() {
    let err = reject(
        r#"{"type":"words","speech_marks":[{"time":0,"type":"word","value":""}]}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(err, ProtocolError::EmptyWord { .. }));
}

#[test]
fn speech_marks_of_wrong_type_are_rejected() {
    let err = reject(r#"{"type":"words","speech_marks":42}"#, ErrorCode::BadWords);
    assert_eq!(field_of(&err), "speech_marks");
}

#[test]
fn word_boundary_negative_duration_is_rejected() {
    let err = reject(
        r#"{"type":"words","word_boundaries":[{"text":"a","audio_offset":0,"duration":-1}]}"#,
        ErrorCode::BadWords,
    );
    assert!(matches!(err, ProtocolError::NegativeWordTime { .. }));
}

#[test]
fn word_boundary_without_text_is_rejected() {
    let err = reject(
        r#"{"type":"words","word_boundaries":[{"audio_offset":0,"duration":1}]}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(field_of(&err), "word_boundaries[0].text");
}

#[test]
fn word_boundary_with_string_ticks_is_rejected() {
    let err = reject(
        r#"{"type":"words","word_boundaries":[{"text":"a","audio_offset":"0","duration":1}]}"#,
        ErrorCode::BadWords,
    );
    assert_eq!(field_of(&err), "word_boundaries[0].audio_offset");
}

// ----- binary frames -------------------------------------------------------------

fn sample_binary() -> Vec<u8> {
    common::batch(FrameLayout::default(), 5, 2).to_binary()
}

#[test]
fn binary_frame_with_bad_magic_is_rejected() {
    let mut bytes = sample_binary();
    bytes[..4].copy_from_slice(b"MTF2");
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert_eq!(err, ProtocolError::BadMagic { found: *b"MTF2" });
}

#[test]
fn truncated_binary_header_is_rejected() {
    let bytes = sample_binary();
    for len in [0, 3, 4, 12, FRAME_HEADER_LEN - 1] {
        let err = FrameBatch::from_binary(&bytes[..len]).unwrap_err();
        assert_eq!(
            err,
            ProtocolError::TruncatedFrames {
                needed: FRAME_HEADER_LEN,
                found: len
            },
            "len {len}"
        );
    }
}

#[test]
fn truncated_binary_body_is_rejected() {
    let bytes = sample_binary();
    let err = FrameBatch::from_binary(&bytes[..bytes.len() - 1]).unwrap_err();
    assert_eq!(
        err,
        ProtocolError::TruncatedFrames {
            needed: bytes.len(),
            found: bytes.len() - 1
        }
    );
}

#[test]
fn binary_frame_with_trailing_bytes_is_rejected() {
    let mut bytes = sample_binary();
    let expected = bytes.len();
    bytes.push(0);
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert_eq!(
        err,
        ProtocolError::TrailingBytes {
            expected,
            found: expected + 1
        }
    );
}

#[test]
fn unsupported_binary_frame_version_is_rejected() {
    let mut bytes = sample_binary();
    bytes[4..6].copy_from_slice(&2u16.to_le_bytes());
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert_eq!(err, ProtocolError::UnsupportedFrameVersion { found: 2 });
}

#[test]
fn binary_frame_with_reserved_flag_bits_is_rejected() {
    let mut bytes = sample_binary();
    // Bit 6 is the `vrm` group; bit 7 and bits 10–15 stay reserved.
    for flags in [0x0080u16 | 0x0f, 0x0400 | 0x0f, 0x8001] {
        bytes[6..8].copy_from_slice(&flags.to_le_bytes());
        let err = FrameBatch::from_binary(&bytes).unwrap_err();
        assert_eq!(err, ProtocolError::BadFrameFlags { flags });
    }
}

#[test]
fn binary_frame_without_channel_groups_is_rejected() {
    let mut bytes = sample_binary();
    bytes[6..8].copy_from_slice(&0x0100u16.to_le_bytes());
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert_eq!(err, ProtocolError::BadFrameFlags { flags: 0x0100 });
}

#[test]
fn binary_frame_floats_per_frame_mismatch_is_rejected() {
    let mut bytes = sample_binary();
    bytes[20..24].copy_from_slice(&100u32.to_le_bytes());
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert_eq!(
        err,
        ProtocolError::FloatsPerFrameMismatch {
            expected: 268,
            found: 100
        }
    );
}

#[test]
fn binary_frame_flags_disagreeing_with_floats_is_rejected() {
    let mut bytes = sample_binary();
    // Claim quaternions while the payload was written for axis-angle.
    let flags = FrameLayout::new(ChannelSet::default(), RotationFormat::Quaternion).flags();
    bytes[6..8].copy_from_slice(&flags.to_le_bytes());
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert!(matches!(err, ProtocolError::FloatsPerFrameMismatch { .. }));
}

#[test]
fn binary_frame_with_zero_count_is_rejected() {
    let mut bytes = sample_binary()[..FRAME_HEADER_LEN].to_vec();
    bytes[16..20].copy_from_slice(&0u32.to_le_bytes());
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert_eq!(err, ProtocolError::EmptyBatch);
}

#[test]
fn binary_frame_with_huge_count_is_rejected() {
    let mut bytes = sample_binary();
    bytes[16..20].copy_from_slice(&u32::MAX.to_le_bytes());
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert!(
        matches!(err, ProtocolError::TruncatedFrames { .. }),
        "{err:?}"
    );
}

#[test]
fn binary_frame_with_decreasing_time_codes_is_rejected() {
    let mut bytes = sample_binary();
    bytes[24..32].copy_from_slice(&u64::MAX.to_le_bytes());
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert_eq!(err, ProtocolError::TimeCodesNotIncreasing { index: 1 });
}

#[test]
fn binary_frame_with_nan_value_is_rejected() {
    let mut bytes = sample_binary();
    let at = FRAME_HEADER_LEN + 2 * 8 + 4 * (268 + 7);
    bytes[at..at + 4].copy_from_slice(&f32::NAN.to_le_bytes());
    let err = FrameBatch::from_binary(&bytes).unwrap_err();
    assert_eq!(
        err,
        ProtocolError::NonFiniteFrameValue {
            frame: 1,
            offset: 7
        }
    );
}

// ----- frame batch construction ---------------------------------------------------

#[test]
fn frame_batch_with_wrong_value_count_is_rejected() {
    let layout = FrameLayout::new(
        ChannelSet::NONE.with(mambatalk_protocol::ChannelGroup::Trans, true),
        RotationFormat::AxisAngle,
    );
    let err = FrameBatch::new(0, layout, vec![0, 533], vec![0.0; 5]).unwrap_err();
    assert!(matches!(
        err,
        ProtocolError::FrameShapeMismatch {
            expected: 6,
            found: 5,
            ..
        }
    ));
    let err = FrameBatch::from_clock(0, layout, 16_000, vec![0.0; 5]).unwrap_err();
    assert!(matches!(err, ProtocolError::FrameShapeMismatch { .. }));
}

#[test]
fn frame_batch_with_nan_is_rejected() {
    let layout = FrameLayout::new(
        ChannelSet::NONE.with(mambatalk_protocol::ChannelGroup::Trans, true),
        RotationFormat::AxisAngle,
    );
    let err = FrameBatch::from_clock(0, layout, 16_000, vec![0.0, f32::INFINITY, 0.0]).unwrap_err();
    assert_eq!(
        err,
        ProtocolError::NonFiniteFrameValue {
            frame: 0,
            offset: 1
        }
    );
}

#[test]
fn empty_frame_batch_is_rejected() {
    let err = FrameBatch::from_clock(0, FrameLayout::default(), 16_000, Vec::new()).unwrap_err();
    assert_eq!(err, ProtocolError::EmptyBatch);
}

#[test]
fn frame_batch_without_groups_is_rejected() {
    let layout = FrameLayout::new(ChannelSet::NONE, RotationFormat::AxisAngle);
    let err = FrameBatch::new(0, layout, vec![0], Vec::new()).unwrap_err();
    assert!(matches!(err, ProtocolError::BadFrameFlags { .. }));
}

// ----- JSON frames and other server messages --------------------------------------

const TRANS_FRAMES: &str = r#"{"type":"frames","first":0,"count":2,"rotation":"axis_angle","time_codes":[0,533],"frames":[{"trans":[0,0.9,0]},{"trans":[0.01,0.9,0]}]}"#;

#[test]
fn valid_json_frames_decode() {
    let msg = ServerMessage::from_json(TRANS_FRAMES).unwrap();
    let ServerMessage::Frames(b) = msg else {
        panic!("not frames")
    };
    assert_eq!(b.count(), 2);
    assert_eq!(b.values(), &[0.0, 0.9, 0.0, 0.01, 0.9, 0.0]);
}

#[test]
fn json_frames_count_mismatch_is_rejected() {
    let err = ServerMessage::from_json(&TRANS_FRAMES.replace(r#""count":2"#, r#""count":3"#))
        .unwrap_err();
    assert!(matches!(
        err,
        ProtocolError::FrameShapeMismatch {
            expected: 3,
            found: 2,
            ..
        }
    ));
}

#[test]
fn json_frames_wrong_group_length_is_rejected() {
    let err = ServerMessage::from_json(&TRANS_FRAMES.replace("[0,0.9,0]", "[0,0.9]")).unwrap_err();
    assert!(
        matches!(err, ProtocolError::FrameShapeMismatch { expected: 3, found: 2, ref field } if field == "frames[0].trans")
    );
}

#[test]
fn json_frames_inconsistent_groups_is_rejected() {
    let text = TRANS_FRAMES.replace(
        r#"{"trans":[0.01,0.9,0]}"#,
        r#"{"trans":[0.01,0.9,0],"contacts":[0,0,0,0]}"#,
    );
    let err = ServerMessage::from_json(&text).unwrap_err();
    assert!(matches!(err, ProtocolError::BadFrames { ref field, .. } if field == "frames[1]"));
}

#[test]
fn json_frames_unknown_rotation_is_rejected() {
    let err = ServerMessage::from_json(&TRANS_FRAMES.replace("axis_angle", "euler")).unwrap_err();
    assert!(matches!(err, ProtocolError::BadFrames { ref field, .. } if field == "rotation"));
}

#[test]
fn json_frames_non_numeric_value_is_rejected() {
    let err =
        ServerMessage::from_json(&TRANS_FRAMES.replace("[0,0.9,0]", r#"[0,"x",0]"#)).unwrap_err();
    assert!(
        matches!(err, ProtocolError::BadFrames { ref field, .. } if field == "frames[0].trans[1]")
    );
}

#[test]
fn json_frames_without_groups_is_rejected() {
    let text = r#"{"type":"frames","first":0,"count":1,"rotation":"axis_angle","time_codes":[0],"frames":[{}]}"#;
    assert!(matches!(
        ServerMessage::from_json(text).unwrap_err(),
        ProtocolError::BadFrames { .. }
    ));
}

#[test]
fn json_frames_with_decreasing_time_codes_is_rejected() {
    let err = ServerMessage::from_json(&TRANS_FRAMES.replace("[0,533]", "[533,0]")).unwrap_err();
    assert_eq!(err, ProtocolError::TimeCodesNotIncreasing { index: 1 });
}

#[test]
fn json_frames_value_overflowing_f32_is_rejected() {
    let err =
        ServerMessage::from_json(&TRANS_FRAMES.replace("[0,0.9,0]", "[0,1e39,0]")).unwrap_err();
    assert!(matches!(
        err,
        ProtocolError::NonFiniteFrameValue {
            frame: 0,
            offset: 1
        }
    ));
}

#[test]
fn unknown_server_type_is_rejected() {
    let err = ServerMessage::from_json(r#"{"type":"start"}"#).unwrap_err();
    assert_eq!(err, ProtocolError::UnknownType("start".into()));
}

#[test]
fn error_with_unknown_code_is_rejected() {
    let err =
        ServerMessage::from_json(r#"{"type":"error","code":"oops","message":"x"}"#).unwrap_err();
    assert!(matches!(err, ProtocolError::BadField { ref field, .. } if field == "error"));
}

#[test]
fn done_with_missing_field_is_rejected() {
    let err = ServerMessage::from_json(r#"{"type":"done","total_frames":3}"#).unwrap_err();
    assert!(matches!(err, ProtocolError::BadField { ref field, .. } if field == "done"));
}

fn ready_json() -> serde_json::Value {
    use mambatalk_protocol::{AudioFormat, Limits, Ready, Start};
    let ready = Ready::new(
        "s",
        "m",
        &Start::new(AudioFormat::mono_s16(16_000)),
        1856,
        Limits::default(),
    );
    serde_json::from_str(&ServerMessage::from(ready).to_json()).unwrap()
}

#[test]
fn ready_with_inconsistent_layout_is_rejected() {
    let mut v = ready_json();
    v["layout"]["groups"][1]["offset"] = 74.into();
    let err = ServerMessage::from_json(&v.to_string()).unwrap_err();
    assert!(matches!(err, ProtocolError::BadField { ref field, .. } if field == "layout"));

    let mut v = ready_json();
    v["rotation"] = "matrix".into();
    let err = ServerMessage::from_json(&v.to_string()).unwrap_err();
    assert!(matches!(err, ProtocolError::BadField { ref field, .. } if field == "layout"));
}

#[test]
fn ready_with_unknown_group_is_rejected() {
    let mut v = ready_json();
    v["layout"]["groups"][0]["name"] = "tail".into();
    let err = ServerMessage::from_json(&v.to_string()).unwrap_err();
    assert!(
        matches!(err, ProtocolError::BadField { ref field, .. } if field == "layout.groups[0].name")
    );
}

#[test]
fn ready_with_wrong_version_is_rejected() {
    let mut v = ready_json();
    v["version"] = 2.into();
    let err = ServerMessage::from_json(&v.to_string()).unwrap_err();
    assert_eq!(err, ProtocolError::UnsupportedVersion { found: 2 });
}

#[test]
fn ready_with_other_quaternion_order_is_rejected() {
    let mut v = ready_json();
    v["quaternion_order"] = "xyzw".into();
    let err = ServerMessage::from_json(&v.to_string()).unwrap_err();
    assert!(
        matches!(err, ProtocolError::BadField { ref field, .. } if field == "quaternion_order")
    );
}
