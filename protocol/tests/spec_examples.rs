//! Keeps `docs/PROTOCOL.md` honest: every ```json block must decode as the message it
//! claims to be, and the binary hex dump must be the exact encoding of the JSON example.
#![allow(clippy::unwrap_used)]

use mambatalk_protocol::{ClientMessage, FrameBatch, ServerMessage};

const CLIENT_TYPES: [&str; 6] = ["start", "words", "end", "interrupt", "control", "ping"];

fn spec() -> String {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../docs/PROTOCOL.md");
    std::fs::read_to_string(path).expect("docs/PROTOCOL.md must exist next to the crate")
}

/// The contents of every fenced block whose info string is `lang`.
fn blocks(text: &str, lang: &str) -> Vec<String> {
    let mut out = Vec::new();
    // `Some((wanted, buffer))` while inside a fenced block.
    let mut inside: Option<(bool, String)> = None;
    for line in text.lines() {
        let fence = line.trim_start().strip_prefix("```");
        match (&mut inside, fence) {
            (None, Some(info)) => inside = Some((info.trim() == lang, String::new())),
            (Some(_), Some(_)) => {
                if let Some((true, buffer)) = inside.take() {
                    out.push(buffer);
                }
            }
            (Some((_, buffer)), None) => {
                buffer.push_str(line);
                buffer.push('\n');
            }
            (None, None) => {}
        }
    }
    out
}

#[test]
fn every_json_example_decodes() {
    let spec = spec();
    let examples = blocks(&spec, "json");
    assert!(
        examples.len() >= 20,
        "only {} json examples",
        examples.len()
    );
    let mut seen = std::collections::BTreeSet::new();
    for example in &examples {
        let value: serde_json::Value =
            serde_json::from_str(example).unwrap_or_else(|e| panic!("{example}: {e}"));
        let kind = value["type"].as_str().unwrap().to_owned();
        if CLIENT_TYPES.contains(&kind.as_str()) {
            ClientMessage::from_json(example).unwrap_or_else(|e| panic!("{example}: {e}"));
        } else {
            let msg =
                ServerMessage::from_json(example).unwrap_or_else(|e| panic!("{example}: {e}"));
            // Re-encoding gives back the same JSON value (field order aside).
            let again: serde_json::Value = serde_json::from_str(&msg.to_json()).unwrap();
            assert_eq!(again, value, "{example}");
        }
        seen.insert(kind);
    }
    for kind in CLIENT_TYPES
        .iter()
        .chain(&["ready", "frames", "done", "status", "error", "pong"])
    {
        assert!(seen.contains(*kind), "no example of `{kind}`");
    }
}

#[test]
fn binary_example_matches_json_example() {
    let spec = spec();
    let frames_json = blocks(&spec, "json")
        .into_iter()
        .find(|b| b.contains(r#""type":"frames""#))
        .unwrap();
    let batch = FrameBatch::from_json(&frames_json).unwrap();

    let dump = blocks(&spec, "text")
        .into_iter()
        .find(|b| b.contains("4d 54 46 31"))
        .unwrap();
    let mut bytes = Vec::new();
    for line in dump.lines().skip(1) {
        let mut tokens = line.split_whitespace();
        let offset: usize = tokens.next().unwrap().parse().unwrap();
        assert_eq!(offset, bytes.len(), "offset column of {line:?}");
        for t in tokens {
            if t.len() == 2 && t.chars().all(|c| c.is_ascii_hexdigit()) {
                bytes.push(u8::from_str_radix(t, 16).unwrap());
            } else {
                break;
            }
        }
    }
    assert_eq!(bytes, batch.to_binary());
    assert_eq!(FrameBatch::from_binary(&bytes).unwrap(), batch);
}

#[test]
fn error_table_matches_error_codes() {
    use mambatalk_protocol::ErrorCode;
    let spec = spec();
    let section = spec
        .split("## 9. Errors and close codes")
        .nth(1)
        .and_then(|s| s.split("\n## ").next())
        .unwrap();
    let mut documented = Vec::new();
    for line in section.lines().filter(|l| l.starts_with("| `")) {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        let code: ErrorCode = cells[1].trim_matches('`').parse().unwrap();
        let close: u16 = cells[2].parse().unwrap();
        assert_eq!(code.close_code().as_u16(), close, "{line}");
        documented.push(code);
    }
    let mut all: Vec<&str> = ErrorCode::ALL.iter().map(|c| c.as_str()).collect();
    let mut listed: Vec<&str> = documented.iter().map(|c| c.as_str()).collect();
    all.sort_unstable();
    listed.sort_unstable();
    assert_eq!(listed, all, "the table must list every code exactly once");
}

#[test]
fn ready_example_names_the_crate_tables() {
    let spec = spec();
    let ready = blocks(&spec, "json")
        .into_iter()
        .find_map(|b| match ServerMessage::from_json(&b) {
            Ok(ServerMessage::Ready(r)) => Some(r),
            _ => None,
        })
        .expect("a ready example");
    assert_eq!(ready.joint_names, mambatalk_protocol::JOINT_NAMES);
    assert_eq!(ready.vrm_bone_names, mambatalk_protocol::VRM_BONE_NAMES);
    assert_eq!(
        ready.vrm_expression_names,
        mambatalk_protocol::vrm::VRM_EXPRESSION_NAMES
    );
}
