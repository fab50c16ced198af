//! Encode → decode round trips of every message type.
#![allow(clippy::unwrap_used)]

mod common;

use mambatalk_protocol::frames::FRAME_HEADER_LEN;
use mambatalk_protocol::{
    AudioEncoding, AudioFormat, ChannelGroup, ChannelSet, ClientMessage, Control, Done, ErrorCode,
    ErrorMessage, FrameBatch, FrameLayout, Limits, OutputFormat, Ready, Resume, RotationFormat,
    ServerMessage, Speaker, Start, Status, Word, decode_pcm, encode_pcm,
};

fn client_roundtrip(msg: ClientMessage) {
    let json = msg.to_json();
    let back = ClientMessage::from_json(&json).unwrap_or_else(|e| panic!("{json}: {e}"));
    assert_eq!(back, msg, "{json}");
}

fn server_roundtrip(msg: ServerMessage) {
    let json = msg.to_json();
    let back = ServerMessage::from_json(&json).unwrap_or_else(|e| panic!("{json}: {e}"));
    assert_eq!(back, msg, "{json}");
}

fn full_start() -> Start {
    let mut start = Start::new(AudioFormat {
        sample_rate: 44_100,
        channels: 2,
        encoding: AudioEncoding::PcmF32le,
    });
    start.output.format = OutputFormat::Binary;
    start.output.rotation = RotationFormat::Quaternion;
    start.output.channels = ChannelSet::ALL.with(ChannelGroup::Face, false);
    start.speaker = Some(Speaker::Name("wayne".into()));
    start.intensity = Some(1.25);
    start.token = Some("secret-token".into());
    start.word_wait_ms = Some(150);
    start.resume = Some(Resume {
        session_id: "s-42".into(),
        last_frame: Some(99),
    });
    start
}

#[test]
fn start_minimal_roundtrips() {
    client_roundtrip(ClientMessage::Start(Start::new(AudioFormat::mono_s16(
        16_000,
    ))));
}

#[test]
fn start_full_roundtrips() {
    client_roundtrip(ClientMessage::Start(full_start()));
    let mut start = full_start();
    start.speaker = Some(Speaker::Id(24));
    start.seed = Some(mambatalk_protocol::MAX_SEED);
    start.resume = Some(Resume {
        session_id: "s-1".into(),
        last_frame: None,
    });
    client_roundtrip(ClientMessage::Start(start));
}

#[test]
fn start_defaults_are_as_documented() {
    let msg =
        ClientMessage::from_json(r#"{"type":"start","version":1,"sample_rate":16000}"#).unwrap();
    let ClientMessage::Start(s) = msg else {
        panic!("not a start")
    };
    assert_eq!(s.audio, AudioFormat::mono_s16(16_000));
    assert_eq!(s.output.format, OutputFormat::Json);
    assert_eq!(s.output.rotation, RotationFormat::AxisAngle);
    let c = s.output.channels;
    assert!(c.body && c.hands && c.face && c.trans && !c.contacts && !c.joint_positions);
    assert_eq!(s.speaker, None);
    assert_eq!(s.intensity, None);
    assert_eq!(s.token, None);
    assert_eq!(s.word_wait_ms, None);
    assert_eq!(s.seed, None);
    assert_eq!(s.resume, None);
    s.validate().unwrap();
}

#[test]
fn start_ignores_unknown_fields_and_nulls() {
    let msg = ClientMessage::from_json(
        r#"{"type":"start","version":1,"sample_rate":8000,"future_field":{"x":1},"speaker":null,"hands":null}"#,
    )
    .unwrap();
    let ClientMessage::Start(s) = msg else {
        panic!("not a start")
    };
    assert_eq!(s.speaker, None);
    assert!(s.output.channels.hands);
}

#[test]
fn words_roundtrip() {
    client_roundtrip(ClientMessage::Words(vec![
        Word::new("hello", 0.12, 0.4).unwrap(),
        Word::new("world,", 0.45, 0.9).unwrap(),
    ]));
    client_roundtrip(ClientMessage::Words(Vec::new()));
}

#[test]
fn end_interrupt_ping_roundtrip() {
    client_roundtrip(ClientMessage::End);
    client_roundtrip(ClientMessage::Interrupt);
    client_roundtrip(ClientMessage::Ping { id: None });
    client_roundtrip(ClientMessage::Ping { id: Some(u64::MAX) });
}

#[test]
fn control_roundtrips() {
    client_roundtrip(ClientMessage::Control(Control {
        speaker: Some(Speaker::Id(3)),
        intensity: Some(0.5),
    }));
    client_roundtrip(ClientMessage::Control(Control {
        speaker: None,
        intensity: Some(2.0),
    }));
    client_roundtrip(ClientMessage::Control(Control {
        speaker: Some(Speaker::Name("scott".into())),
        intensity: None,
    }));
}

fn ready(start: &Start) -> Ready {
    Ready::new(
        "s-0001",
        "mambatalk-beat2-v1",
        start,
        1856,
        Limits::default(),
    )
}

#[test]
fn ready_roundtrips_for_every_rotation_format() {
    for rotation in RotationFormat::ALL {
        let mut start = Start::new(AudioFormat::mono_s16(16_000));
        start.output.rotation = rotation;
        start.output.channels = ChannelSet::ALL;
        server_roundtrip(ServerMessage::from(ready(&start)));
    }
}

#[test]
fn resumed_ready_roundtrips() {
    let mut r = ready(&full_start());
    r.resumed = true;
    r.next_frame = 100;
    r.received_samples = 147_000;
    server_roundtrip(ServerMessage::from(r));
}

#[test]
fn ready_carries_names_and_layout() {
    let json = ServerMessage::from(ready(&Start::new(AudioFormat::mono_s16(16_000)))).to_json();
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["type"], "ready");
    assert_eq!(v["version"], 1);
    assert_eq!(v["fps"], 30);
    assert_eq!(v["quaternion_order"], "wxyz");
    assert_eq!(v["joint_names"].as_array().unwrap().len(), 55);
    assert_eq!(v["joint_names"][22], "jaw");
    assert_eq!(v["expression_names"].as_array().unwrap().len(), 100);
    assert_eq!(v["expression_names"][0], "expr_000");
    assert_eq!(v["expression_names"][99], "expr_099");
    // default groups with axis-angle: body 75, hands 90, face 100, trans 3
    assert_eq!(v["layout"]["floats_per_frame"], 268);
    assert_eq!(v["layout"]["groups"][1]["name"], "hands");
    assert_eq!(v["layout"]["groups"][1]["offset"], 75);
    assert_eq!(v["layout"]["groups"][1]["first_joint"], 25);
    assert_eq!(v["layout"]["groups"][3]["offset"], 265);
}

#[test]
fn json_frames_roundtrip_for_every_layout() {
    for rotation in RotationFormat::ALL {
        for bits in 1u16..64 {
            let layout = FrameLayout::new(ChannelSet::from_bits(bits), rotation);
            let b = common::batch(layout, u64::from(bits) * 10, 3);
            server_roundtrip(ServerMessage::Frames(b.clone()));
            assert_eq!(FrameBatch::from_json(&b.to_json()).unwrap(), b);
        }
    }
}

#[test]
fn binary_frames_roundtrip_for_every_layout() {
    for rotation in RotationFormat::ALL {
        for bits in 1u16..64 {
            let layout = FrameLayout::new(ChannelSet::from_bits(bits), rotation);
            let b = common::batch(layout, u64::from(bits), 4);
            let bytes = b.to_binary();
            assert_eq!(bytes.len(), b.binary_len());
            assert_eq!(
                bytes.len(),
                FRAME_HEADER_LEN + 4 * 8 + 4 * 4 * layout.floats_per_frame()
            );
            assert_eq!(FrameBatch::from_binary(&bytes).unwrap(), b);
        }
    }
}

#[test]
fn encode_follows_output_format() {
    let b = common::batch(FrameLayout::default(), 0, 2);
    match b.encode(OutputFormat::Binary) {
        mambatalk_protocol::WsMessage::Binary(bytes) => assert_eq!(bytes, b.to_binary()),
        other => panic!("{other:?}"),
    }
    match b.encode(OutputFormat::Json) {
        mambatalk_protocol::WsMessage::Text(text) => assert_eq!(text, b.to_json()),
        other => panic!("{other:?}"),
    }
}

#[test]
fn done_status_pong_roundtrip() {
    server_roundtrip(ServerMessage::Done(Done {
        total_frames: 31,
        total_samples: 16_001,
    }));
    server_roundtrip(ServerMessage::Status(Status::completed()));
    server_roundtrip(ServerMessage::Status(Status::failed(
        ErrorCode::IdleTimeout,
    )));
    server_roundtrip(ServerMessage::Pong { id: Some(7) });
    server_roundtrip(ServerMessage::Pong { id: None });
}

#[test]
fn error_roundtrips_for_every_code() {
    for code in ErrorCode::ALL {
        server_roundtrip(ServerMessage::Error(ErrorMessage::new(
            code,
            format!("detail of {code}"),
        )));
    }
}

#[test]
fn pcm_roundtrips() {
    let samples = [0.0f32, 0.5, -0.5, 0.999, -1.0];
    let f32_bytes = encode_pcm(&samples, AudioEncoding::PcmF32le);
    assert_eq!(
        decode_pcm(&f32_bytes, AudioEncoding::PcmF32le, 1).unwrap(),
        samples
    );
    let s16_bytes = encode_pcm(&samples, AudioEncoding::PcmS16le);
    let back = decode_pcm(&s16_bytes, AudioEncoding::PcmS16le, 1).unwrap();
    for (a, b) in samples.iter().zip(&back) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }
}

#[test]
fn stereo_decode_mono_averages_channels() {
    let format = AudioFormat {
        sample_rate: 48_000,
        channels: 2,
        encoding: AudioEncoding::PcmF32le,
    };
    let bytes = format.encode(&[1.0, 0.0, 0.5, -0.5]);
    assert_eq!(format.decode(&bytes).unwrap(), vec![1.0, 0.0, 0.5, -0.5]);
    assert_eq!(format.decode_mono(&bytes).unwrap(), vec![0.5, 0.0]);
}
