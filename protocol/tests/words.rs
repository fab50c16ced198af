//! Each TTS timing shape normalises to the right words and times.
#![allow(clippy::unwrap_used)]

use mambatalk_protocol::words::DEFAULT_LAST_WORD_DURATION;
use mambatalk_protocol::{ClientMessage, Word};

fn words(json: &str) -> Vec<Word> {
    match ClientMessage::from_json(json).unwrap_or_else(|e| panic!("{json}: {e}")) {
        ClientMessage::Words(w) => w,
        other => panic!("not words: {other:?}"),
    }
}

/// Asserts texts exactly and times to 1e-9 s.
fn assert_words(got: &[Word], expected: &[(&str, f64, f64)]) {
    assert_eq!(got.len(), expected.len(), "{got:?}");
    for (g, (text, start, end)) in got.iter().zip(expected) {
        assert_eq!(g.word, *text);
        assert!((g.start - start).abs() < 1e-9, "{g:?} start vs {start}");
        assert!((g.end - end).abs() < 1e-9, "{g:?} end vs {end}");
    }
}

#[test]
fn plain_seconds_shape() {
    let w = words(
        r#"{"type":"words","words":[{"word":"hello","start":0.12,"end":0.40},{"word":" world ","start":0.45,"end":0.9}]}"#,
    );
    assert_words(&w, &[("hello", 0.12, 0.40), ("world", 0.45, 0.9)]);
    // Exact, not merely close, when there is no offset.
    assert_eq!(w[0].start, 0.12);
}

#[test]
fn empty_plain_list_is_accepted() {
    assert!(words(r#"{"type":"words","words":[]}"#).is_empty());
}

#[test]
fn elevenlabs_seconds_alignment_groups_on_whitespace() {
    let w = words(
        r#"{"type":"words","alignment":{
            "characters":["h","i"," ","y","o","u"],
            "character_start_times_seconds":[0.0,0.1,0.2,0.25,0.3,0.35],
            "character_end_times_seconds":[0.1,0.2,0.25,0.3,0.35,0.5]}}"#,
    );
    assert_words(&w, &[("hi", 0.0, 0.2), ("you", 0.25, 0.5)]);
}

#[test]
fn elevenlabs_alignment_handles_runs_of_whitespace_and_punctuation() {
    let w = words(
        r#"{"type":"words","alignment":{
            "characters":[" ","O","k",","," ","\n","g","o","!"," "],
            "character_start_times_seconds":[0,0.1,0.2,0.3,0.35,0.4,0.5,0.6,0.7,0.8],
            "character_end_times_seconds":[0.1,0.2,0.3,0.35,0.4,0.5,0.6,0.7,0.8,0.9]}}"#,
    );
    assert_words(&w, &[("Ok,", 0.1, 0.35), ("go!", 0.5, 0.8)]);
}

#[test]
fn elevenlabs_milliseconds_alignment() {
    let w = words(
        r#"{"type":"words","alignment":{
            "chars":["h","i"," ","y","o","u"],
            "charStartTimesMs":[0,100,200,250,300,350],
            "charDurationsMs":[100,100,50,50,50,150]}}"#,
    );
    assert_words(&w, &[("hi", 0.0, 0.2), ("you", 0.25, 0.5)]);
}

#[test]
fn polly_speech_marks_json_lines() {
    let marks = [
        r#"{"time":0,"type":"sentence","start":0,"end":23,"value":"Mary had a little lamb."}"#,
        r#"{"time":6,"type":"word","start":0,"end":4,"value":"Mary"}"#,
        r#"{"time":6,"type":"viseme","value":"p"}"#,
        r#"{"time":373,"type":"word","start":5,"end":8,"value":"had"}"#,
        r#"{"time":604,"type":"word","start":9,"end":10,"value":"a"}"#,
        r#"{"time":643,"type":"word","start":11,"end":17,"value":"little"}"#,
        r#"{"time":882,"type":"word","start":18,"end":22,"value":"lamb"}"#,
    ]
    .join("\n");
    let msg = serde_json::json!({"type": "words", "speech_marks": marks}).to_string();
    let w = words(&msg);
    assert_words(
        &w,
        &[
            ("Mary", 0.006, 0.373),
            ("had", 0.373, 0.604),
            ("a", 0.604, 0.643),
            ("little", 0.643, 0.882),
            ("lamb", 0.882, 0.882 + DEFAULT_LAST_WORD_DURATION),
        ],
    );
}

#[test]
fn polly_speech_marks_with_end_time_and_array_form() {
    let w = words(
        r#"{"type":"words","end_time":1.25,"speech_marks":[
            {"time":6,"type":"word","start":0,"end":4,"value":"Mary"},
            {"time":373,"type":"word","start":5,"end":8,"value":"had"}]}"#,
    );
    assert_words(&w, &[("Mary", 0.006, 0.373), ("had", 0.373, 1.25)]);
}

#[test]
fn polly_speech_marks_skip_blank_lines_and_non_word_marks() {
    let msg = serde_json::json!({
        "type": "words",
        "speech_marks": "\n{\"time\":0,\"type\":\"ssml\",\"value\":\"<mark/>\"}\n\n{\"time\":100,\"type\":\"word\",\"value\":\"hi\"}\n"
    })
    .to_string();
    assert_words(
        &words(&msg),
        &[("hi", 0.1, 0.1 + DEFAULT_LAST_WORD_DURATION)],
    );
}

#[test]
fn azure_word_boundaries_in_ticks() {
    let w = words(
        r#"{"type":"words","word_boundaries":[
            {"text":"hello","audio_offset":50000000,"duration":4000000},
            {"text":",","audio_offset":54000000,"duration":500000,"boundary_type":"Punctuation"},
            {"text":"world","audio_offset":56000000,"duration":4500000,"boundary_type":"Word"}]}"#,
    );
    assert_words(&w, &[("hello", 5.0, 5.4), ("world", 5.6, 6.05)]);
}

#[test]
fn azure_word_boundaries_accept_sdk_spellings() {
    let w = words(
        r#"{"type":"words","word_boundaries":[
            {"Text":"hi","AudioOffset":1000000,"Duration":2000000,"BoundaryType":"WordBoundary"},
            {"text":"there","audioOffset":3000000,"duration":2000000,"boundaryType":"SpeechSynthesisBoundaryType.Word"},
            {"text":".","audio_offset":5000000,"duration":0,"boundary_type":"SpeechSynthesisBoundaryType.Punctuation"}]}"#,
    );
    assert_words(&w, &[("hi", 0.1, 0.3), ("there", 0.3, 0.5)]);
}

#[test]
fn offset_is_added_to_every_shape() {
    let cases = [
        r#"{"type":"words","offset":10,"words":[{"word":"hi","start":0.0,"end":0.2}]}"#,
        r#"{"type":"words","offset":10,"alignment":{"characters":["h","i"],"character_start_times_seconds":[0,0.1],"character_end_times_seconds":[0.1,0.2]}}"#,
        r#"{"type":"words","offset":10,"alignment":{"chars":["h","i"],"charStartTimesMs":[0,100],"charDurationsMs":[100,100]}}"#,
        r#"{"type":"words","offset":10,"end_time":0.2,"speech_marks":"{\"time\":0,\"type\":\"word\",\"value\":\"hi\"}"}"#,
        r#"{"type":"words","offset":10,"word_boundaries":[{"text":"hi","audio_offset":0,"duration":2000000}]}"#,
    ];
    for json in cases {
        assert_words(&words(json), &[("hi", 10.0, 10.2)]);
    }
}

#[test]
fn normalised_words_reencode_in_plain_shape() {
    let msg = ClientMessage::from_json(
        r#"{"type":"words","alignment":{"chars":["o","k"],"charStartTimesMs":[0,100],"charDurationsMs":[100,100]}}"#,
    )
    .unwrap();
    let json = msg.to_json();
    assert_eq!(
        json,
        r#"{"type":"words","words":[{"word":"ok","start":0.0,"end":0.2}]}"#
    );
    assert_eq!(ClientMessage::from_json(&json).unwrap(), msg);
}

/// `parse_words` decodes a `words` message's object with or without its `type`, as
/// `ClientMessage::from_json` does, errors included.
#[test]
fn parse_words_reads_the_message_body() {
    let body = |json: &str| -> serde_json::Map<String, serde_json::Value> {
        serde_json::from_str(json).unwrap()
    };
    for json in [
        r#"{"type":"words","words":[{"word":"hi","start":0.1,"end":0.4}],"offset":1.5}"#,
        r#"{"type":"words","alignment":{"chars":["h","i"," ","y","o"],"charStartTimesMs":[0,100,200,300,400],"charDurationsMs":[100,100,100,100,100]}}"#,
        r#"{"type":"words","word_boundaries":[{"text":"hi","audio_offset":1000000,"duration":2000000}]}"#,
    ] {
        let mut object = body(json);
        assert_eq!(
            mambatalk_protocol::parse_words(&object).unwrap(),
            words(json)
        );
        object.remove("type");
        assert_eq!(
            mambatalk_protocol::parse_words(&object).unwrap(),
            words(json)
        );
    }
    let bad = body(r#"{"words":[{"word":"x","start":0.5,"end":0.1}]}"#);
    let e = mambatalk_protocol::parse_words(&bad).unwrap_err();
    assert_eq!(e.code(), mambatalk_protocol::ErrorCode::BadWords);
    assert!(mambatalk_protocol::parse_words(&body("{}")).is_err());
}
