//! A fuzz harness on stable Rust over every decoder a client's bytes reach: JSON client
//! messages (`start`, `words` in all its shapes, `control`, ...), binary audio in every
//! encoding, the TextGrid parser, whole-file audio heads (WAV and the other containers the
//! HTTP endpoint decodes), `POST /v1/generate` request bodies (query string, multipart parts,
//! the `words` and `textgrid` parts, parameters), and, for client authors, the server-message and frame-batch
//! decoders of the protocol crate.
//!
//! It is a seeded mutation fuzzer, not a coverage-guided one: each execution takes a seed
//! input of the target (valid examples, most of them straight from `docs/PROTOCOL.md`),
//! applies one to eight random mutations (bit flips, interesting bytes, inserted or deleted
//! runs, duplicated runs, splices with other seeds, JSON tokens, extreme numbers,
//! truncation) and runs the decoder under `catch_unwind`. A decoder may accept or refuse an
//! input; it must never panic. Runs are reproducible from `(seed, executions)`.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::time::{Duration, Instant};

use mambatalk_protocol::{
    AudioEncoding, AudioFormat, ChannelSet, ClientMessage, FrameBatch, FrameLayout, RotationFormat,
    ServerMessage,
};
use rand::rngs::SmallRng;
use rand::{Rng, SeedableRng};

/// One decoder under test.
pub struct Target {
    /// Short name (report rows).
    pub name: &'static str,
    /// Valid (or nearly valid) inputs the mutations start from.
    pub seeds: Vec<Vec<u8>>,
    /// Runs the decoder on an input: whether it accepted it (only a panic is a failure; the
    /// share of accepted inputs shows how deep the mutations reach).
    pub run: fn(&[u8]) -> bool,
    /// The seeds are JSON: half of the inputs are mutated as JSON values (a field replaced,
    /// removed or duplicated), so that most of them reach the field validation.
    pub json: bool,
}

/// What a run of one target did.
#[derive(Clone, Debug, Default)]
pub struct TargetReport {
    pub name: &'static str,
    pub executions: u64,
    pub panics: u64,
    /// Inputs the decoder accepted.
    pub accepted: u64,
    /// The first input that panicked, if any.
    pub first_panic: Option<Vec<u8>>,
    pub seconds: f64,
}

/// The protocol document, whose examples seed the JSON targets.
const PROTOCOL_MD: &str = include_str!("../../docs/PROTOCOL.md");

/// Every line of PROTOCOL.md that is a JSON object with a `type`.
fn protocol_examples() -> Vec<Vec<u8>> {
    PROTOCOL_MD
        .lines()
        .map(|l| {
            l.trim()
                .trim_start_matches("C→S")
                .trim_start_matches("S→C")
                .trim()
        })
        .filter(|l| l.starts_with("{\"type\""))
        .map(|l| l.as_bytes().to_vec())
        .collect()
}

fn client_json(bytes: &[u8]) -> bool {
    ClientMessage::from_json(&String::from_utf8_lossy(bytes)).is_ok()
}

fn server_json(bytes: &[u8]) -> bool {
    let text = String::from_utf8_lossy(bytes);
    let message = ServerMessage::from_json(&text).is_ok();
    FrameBatch::from_json(&text).is_ok() || message
}

/// The first byte picks the encoding and channel count (including invalid counts); the rest
/// is one binary audio message.
fn audio_binary(bytes: &[u8]) -> bool {
    let Some((&head, body)) = bytes.split_first() else {
        return false;
    };
    let encoding = if head & 1 == 0 {
        AudioEncoding::PcmS16le
    } else {
        AudioEncoding::PcmF32le
    };
    let format = AudioFormat {
        sample_rate: 16_000,
        channels: u16::from(head >> 1 & 3),
        encoding,
    };
    format.decode_mono(body).is_ok()
}

fn words_part(bytes: &[u8]) -> bool {
    mambatalk_server::http::generate::words::parse_words_part(&String::from_utf8_lossy(bytes))
        .is_ok()
}

/// `query \n content-type \n body`: one `POST /v1/generate` request head and body, parsed as
/// the endpoint does (query, multipart parts, words and TextGrid parts, parameters).
fn http_request(bytes: &[u8]) -> bool {
    thread_local! {
        static RUNTIME: Option<tokio::runtime::Runtime> =
            tokio::runtime::Builder::new_current_thread().build().ok();
    }
    let mut it = bytes.splitn(3, |&b| b == b'\n');
    let query = String::from_utf8_lossy(it.next().unwrap_or_default()).into_owned();
    let content_type = String::from_utf8_lossy(it.next().unwrap_or_default()).into_owned();
    let body = bytes::Bytes::copy_from_slice(it.next().unwrap_or_default());
    RUNTIME.with(|rt| {
        rt.as_ref().is_some_and(|rt| {
            rt.block_on(mambatalk_server::http::generate::body::parse_request(
                &query,
                &content_type,
                body,
            ))
            .is_ok()
        })
    })
}

/// Seeds of [`http_request`]: raw bodies with query parameters and multipart bodies with
/// audio, words, TextGrid and parameter parts.
fn http_seeds() -> Vec<Vec<u8>> {
    let boundary = "XyZ";
    let part = |name: &str, file: Option<&str>, ctype: &str, data: &[u8]| {
        let mut v =
            format!("--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"").into_bytes();
        if let Some(f) = file {
            v.extend_from_slice(format!("; filename=\"{f}\"").as_bytes());
        }
        v.extend_from_slice(format!("\r\nContent-Type: {ctype}\r\n\r\n").as_bytes());
        v.extend_from_slice(data);
        v.extend_from_slice(b"\r\n");
        v
    };
    let words = br#"{"words":[{"word":"hello","start":0.1,"end":0.4}]}"#;
    let mut multipart =
        b"format=json&rotation=quaternion\nmultipart/form-data; boundary=XyZ\n".to_vec();
    multipart.extend(part("audio", Some("a.wav"), "audio/wav", &wav(16_000, 32)));
    multipart.extend(part("words", None, "application/json", words));
    multipart.extend(part("speaker", None, "text/plain", b"2"));
    multipart.extend(format!("--{boundary}--\r\n").into_bytes());
    let mut textgrid = b"\nmultipart/form-data; boundary=XyZ\n".to_vec();
    textgrid.extend(part("audio", Some("a.wav"), "audio/wav", &wav(16_000, 16)));
    textgrid.extend(part(
        "textgrid",
        Some("a.TextGrid"),
        "text/plain",
        TEXTGRID_SHORT.as_bytes(),
    ));
    textgrid.extend(format!("--{boundary}--\r\n").into_bytes());
    let raw = b"format=npz&rotation=rot6d&body=true&hands=false&intensity=1.5&speaker=3&smoothing=0.2\naudio/wav\nRIFF".to_vec();
    vec![multipart, textgrid, raw]
}

fn frame_batch_binary(bytes: &[u8]) -> bool {
    FrameBatch::from_binary(bytes).is_ok()
}

fn textgrid(bytes: &[u8]) -> bool {
    mambatalk_model::data::textgrid::TextGrid::parse_bytes(bytes).is_ok()
}

fn audio_file(bytes: &[u8]) -> bool {
    let bytes = bytes::Bytes::copy_from_slice(bytes);
    mambatalk_server::http::generate::decode::decode_audio(bytes, &["wav"], 60).is_ok()
}

/// A valid binary frame batch and its JSON form: 3 frames of every group, quaternions.
fn frame_batch_seeds() -> Vec<Vec<u8>> {
    let layout = FrameLayout::new(ChannelSet::from_bits(0b11_1111), RotationFormat::Quaternion);
    let values = (0..3 * layout.floats_per_frame())
        .map(|i| (i % 7) as f32 * 0.1)
        .collect();
    match FrameBatch::from_clock(0, layout, 16_000, values) {
        Ok(b) => vec![b.to_binary(), b.to_json().into_bytes()],
        Err(_) => vec![],
    }
}

const TEXTGRID_LONG: &str = "File type = \"ooTextFile\"\nObject class = \"TextGrid\"\n\nxmin = 0\nxmax = 1.5\ntiers? <exists>\nsize = 2\nitem []:\n    item [1]:\n        class = \"IntervalTier\"\n        name = \"words\"\n        xmin = 0\n        xmax = 1.5\n        intervals: size = 3\n        intervals [1]:\n            xmin = 0\n            xmax = 0.4\n            text = \"\"\n        intervals [2]:\n            xmin = 0.4\n            xmax = 0.9\n            text = \"hello\"\n        intervals [3]:\n            xmin = 0.9\n            xmax = 1.5\n            text = \"world\"\n    item [2]:\n        class = \"TextTier\"\n        name = \"marks\"\n        xmin = 0\n        xmax = 1.5\n        points: size = 1\n        points [1]:\n            number = 0.5\n            mark = \"a \"\"quoted\"\" mark\"\n";

const TEXTGRID_SHORT: &str = "File type = \"ooTextFile\"\nObject class = \"TextGrid\"\n\n0\n1.5\n<exists>\n1\n\"IntervalTier\"\n\"words\"\n0\n1.5\n2\n0\n0.7\n\"hi\"\n0.7\n1.5\n\"\"\n";

/// A 16-bit mono WAV of `n` samples at `rate` (empty if hound refuses the spec).
fn wav(rate: u32, n: usize) -> Vec<u8> {
    let spec = hound::WavSpec {
        channels: 1,
        sample_rate: rate,
        bits_per_sample: 16,
        sample_format: hound::SampleFormat::Int,
    };
    let mut out = std::io::Cursor::new(Vec::new());
    if let Ok(mut w) = hound::WavWriter::new(&mut out, spec) {
        for i in 0..n {
            let _ = w.write_sample(((i * 97) % 2000) as i16 - 1000);
        }
        let _ = w.finalize();
    }
    out.into_inner()
}

/// Inputs a target's mutations start from.
type Seeds = Vec<Vec<u8>>;

/// Seeds of the JSON targets from PROTOCOL.md's `examples`: client messages (plus a few
/// extremes), the bodies of its `words` messages without their `type` (as the HTTP `words`
/// part takes them), and server messages (plus a JSON frame batch).
fn json_seeds(examples: Vec<Vec<u8>>) -> (Seeds, Seeds, Seeds) {
    let extremes = [
        r#"{"type":"words","words":[{"word":"a","start":1e308,"end":-1e308}]}"#,
        r#"{"type":"words","words":[]}"#,
        r#"{"type":"words","offset":-5,"words":[{"word":"x","start":0,"end":0}]}"#,
        r#"{"type":"control","speaker":3,"intensity":1.5}"#,
        r#"{"type":"ping","id":18446744073709551615}"#,
    ];
    let words: Vec<Vec<u8>> = examples
        .iter()
        .filter_map(|e| {
            let mut v: serde_json::Value = serde_json::from_slice(e).ok()?;
            (v.get("type")? == "words").then_some(())?;
            v.as_object_mut()?.remove("type");
            Some(v.to_string().into_bytes())
        })
        .collect();
    let mut client = examples.clone();
    client.extend(extremes.iter().map(|s| s.as_bytes().to_vec()));
    let mut server = examples;
    server.extend(frame_batch_seeds().into_iter().skip(1));
    (client, words, server)
}

/// Every target with its seeds.
pub fn targets() -> Vec<Target> {
    let examples = protocol_examples();
    let (client, words_seeds, server) = json_seeds(examples);
    let audio: Vec<Vec<u8>> = (0u8..8)
        .map(|h| {
            let mut v = vec![h];
            v.extend((0..64u8).map(|i| i.wrapping_mul(37)));
            v
        })
        .collect();
    vec![
        Target {
            name: "client_json",
            seeds: client,
            run: client_json,
            json: true,
        },
        Target {
            name: "audio_binary",
            seeds: audio,
            run: audio_binary,
            json: false,
        },
        Target {
            name: "textgrid",
            seeds: vec![TEXTGRID_LONG.into(), TEXTGRID_SHORT.into()],
            run: textgrid,
            json: false,
        },
        Target {
            name: "audio_file",
            seeds: vec![wav(16_000, 64), wav(44_100, 32), wav(1, 8)],
            run: audio_file,
            json: false,
        },
        Target {
            name: "words_part",
            seeds: words_seeds,
            run: words_part,
            json: true,
        },
        Target {
            name: "http_request",
            seeds: http_seeds(),
            run: http_request,
            json: false,
        },
        Target {
            name: "server_json",
            seeds: server,
            run: server_json,
            json: true,
        },
        Target {
            name: "frame_batch_binary",
            seeds: frame_batch_seeds().into_iter().take(1).collect(),
            run: frame_batch_binary,
            json: false,
        },
    ]
}

const EXTREME_NUMBERS: [&str; 5] = [
    "0",
    "-1",
    "4294967296",
    "1e400",
    "99999999999999999999999999999999999999999",
];
const INTERESTING_BYTES: [u8; 8] = [0, 1, 0x7f, 0x80, 0xff, b'"', b'\\', b'0'];
const TOKENS: [&str; 16] = [
    "{",
    "}",
    "[",
    "]",
    "\"",
    ":",
    ",",
    "null",
    "true",
    "-",
    "1e309",
    "-0",
    "NaN",
    "18446744073709551616",
    "\\u0000",
    "\u{10ffff}",
];

/// One random mutation of `input` (in place); `others` are splice sources.
fn mutate_once(input: &mut Vec<u8>, others: &[Vec<u8>], rng: &mut SmallRng) {
    let len = input.len();
    let at = |rng: &mut SmallRng| {
        if len == 0 {
            0
        } else {
            rng.random_range(0..len)
        }
    };
    match rng.random_range(0..9) {
        0 if len > 0 => {
            let i = at(rng);
            input[i] ^= 1 << rng.random_range(0..8);
        }
        1 if len > 0 => {
            let i = at(rng);
            input[i] = INTERESTING_BYTES[rng.random_range(0..INTERESTING_BYTES.len())];
        }
        2 => {
            let i = at(rng);
            let n = rng.random_range(1..16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            input.splice(i..i, bytes);
        }
        3 if len > 0 => {
            let i = at(rng);
            let n = rng.random_range(1..=(len - i).min(32));
            input.drain(i..i + n);
        }
        4 if len > 0 => {
            let i = at(rng);
            let n = rng.random_range(1..=(len - i).min(64));
            let run = input[i..i + n].to_vec();
            let j = at(rng);
            input.splice(j..j, run);
        }
        5 if !others.is_empty() => {
            let other = &others[rng.random_range(0..others.len())];
            if !other.is_empty() {
                let a = rng.random_range(0..other.len());
                let b = rng.random_range(a..=other.len());
                let i = at(rng);
                let j = rng.random_range(i..=len);
                input.splice(i..j, other[a..b].iter().copied());
            }
        }
        6 => {
            let i = at(rng);
            let t = TOKENS[rng.random_range(0..TOKENS.len())];
            input.splice(i..i, t.bytes());
        }
        7 if len > 0 => {
            // Replace a run of ASCII digits by an extreme number.
            let i = at(rng);
            let mut j = i;
            while j < len && (input[j].is_ascii_digit() || input[j] == b'.') {
                j += 1;
            }
            let t = EXTREME_NUMBERS[rng.random_range(0..EXTREME_NUMBERS.len())];
            input.splice(i..j, t.bytes());
        }
        _ if len > 0 => input.truncate(at(rng)),
        _ => input.push(rng.random()),
    }
}

/// A random JSON value: extremes of every type.
fn random_value(rng: &mut SmallRng, depth: u32) -> serde_json::Value {
    use serde_json::{Value, json};
    const FLOATS: [f64; 8] = [0.0, -0.0, 1e308, -1e308, 1e-320, 0.5, 16000.0, 48000.5];
    const STRINGS: [&str; 8] = [
        "start",
        "words",
        "pcm_f32le",
        "quaternion",
        "binary",
        "wxyz",
        "\u{0}",
        "é",
    ];
    const KEYS: [&str; 8] = [
        "word", "start", "end", "text", "type", "offset", "chars", "value",
    ];
    match rng.random_range(0..12) {
        0 => Value::Null,
        1 => Value::Bool(rng.random()),
        2 => json!(rng.random::<i64>()),
        3 => json!(rng.random::<u64>()),
        4 => json!(FLOATS[rng.random_range(0..FLOATS.len())]),
        5 => json!(rng.random_range(-3i64..70_000)),
        6 => Value::String(String::new()),
        7 => Value::String(STRINGS[rng.random_range(0..STRINGS.len())].to_owned()),
        8 => Value::String("x".repeat(rng.random_range(0..300))),
        9 if depth < 3 => Value::Array(
            (0..rng.random_range(0..4))
                .map(|_| random_value(rng, depth + 1))
                .collect(),
        ),
        10 if depth < 3 => Value::Object(
            (0..rng.random_range(0..4))
                .map(|_| {
                    let k = KEYS[rng.random_range(0..KEYS.len())].to_owned();
                    (k, random_value(rng, depth + 1))
                })
                .collect(),
        ),
        _ => json!(rng.random::<f64>() * 10.0 - 5.0),
    }
}

/// One step of a path into a JSON value.
#[derive(Clone)]
enum PathStep {
    Index(usize),
    Key(String),
}

/// The paths of every node of `v`, pre-order.
fn paths(v: &serde_json::Value, prefix: &mut Vec<PathStep>, out: &mut Vec<Vec<PathStep>>) {
    out.push(prefix.clone());
    match v {
        serde_json::Value::Array(a) => {
            for (i, x) in a.iter().enumerate() {
                prefix.push(PathStep::Index(i));
                paths(x, prefix, out);
                prefix.pop();
            }
        }
        serde_json::Value::Object(m) => {
            for (k, x) in m {
                prefix.push(PathStep::Key(k.clone()));
                paths(x, prefix, out);
                prefix.pop();
            }
        }
        _ => {}
    }
}

fn node<'a>(v: &'a mut serde_json::Value, path: &[PathStep]) -> Option<&'a mut serde_json::Value> {
    path.iter().try_fold(v, |v, step| match step {
        PathStep::Index(i) => v.get_mut(*i),
        PathStep::Key(k) => v.get_mut(k.as_str()),
    })
}

/// A JSON-level mutation of `seed`: one to three times, a node replaced by a random value,
/// or removed from its object, or (in an array) duplicated. `None` when the seed is not JSON.
fn json_mutated(seed: &[u8], rng: &mut SmallRng) -> Option<Vec<u8>> {
    let mut v: serde_json::Value = serde_json::from_slice(seed).ok()?;
    for _ in 0..rng.random_range(1..=3) {
        let mut all = Vec::new();
        paths(&v, &mut Vec::new(), &mut all);
        let path = all.get(rng.random_range(0..all.len()))?.clone();
        match (rng.random_range(0..4), path.split_last()) {
            (0, Some((last, parent))) => match (node(&mut v, parent), last) {
                (Some(serde_json::Value::Object(m)), PathStep::Key(k)) => {
                    m.remove(k);
                }
                (Some(serde_json::Value::Array(a)), PathStep::Index(i)) => {
                    let x = a[*i].clone();
                    a.insert(*i, x);
                }
                _ => {}
            },
            _ => {
                let value = random_value(rng, 0);
                if let Some(n) = node(&mut v, &path) {
                    *n = value;
                }
            }
        }
    }
    Some(v.to_string().into_bytes())
}

/// A mutated copy of one of `seeds`, mutated as JSON half of the time (byte-level
/// otherwise, and whenever the chosen seed is not JSON).
pub fn mutated_json(seeds: &[Vec<u8>], rng: &mut SmallRng) -> Vec<u8> {
    if !seeds.is_empty() && rng.random() {
        let seed = &seeds[rng.random_range(0..seeds.len())];
        if let Some(m) = json_mutated(seed, rng) {
            return m;
        }
    }
    mutated(seeds, rng)
}

/// A mutated copy of one of `seeds`.
pub fn mutated(seeds: &[Vec<u8>], rng: &mut SmallRng) -> Vec<u8> {
    let mut input = seeds
        .get(rng.random_range(0..seeds.len().max(1)))
        .cloned()
        .unwrap_or_default();
    for _ in 0..rng.random_range(1..=8) {
        mutate_once(&mut input, seeds, rng);
    }
    input
}

/// Runs `target` for `executions` inputs or until `budget` has passed, whichever comes
/// first. Panics are caught and counted (install a silent panic hook to keep the output
/// quiet).
pub fn run_target(target: &Target, seed: u64, executions: u64, budget: Duration) -> TargetReport {
    let mut rng = SmallRng::seed_from_u64(seed ^ crate_hash(target.name));
    let t0 = Instant::now();
    let mut report = TargetReport {
        name: target.name,
        ..Default::default()
    };
    // Seeds themselves first.
    let inputs = target.seeds.iter().cloned();
    let run_one = |input: Vec<u8>, report: &mut TargetReport| {
        report.executions += 1;
        match catch_unwind(AssertUnwindSafe(|| (target.run)(&input))) {
            Ok(accepted) => report.accepted += u64::from(accepted),
            Err(_) => {
                report.panics += 1;
                report.first_panic.get_or_insert(input);
            }
        }
    };
    for input in inputs {
        run_one(input, &mut report);
    }
    while report.executions < executions {
        if report.executions.is_multiple_of(1024) && t0.elapsed() >= budget {
            break;
        }
        let input = if target.json {
            mutated_json(&target.seeds, &mut rng)
        } else {
            mutated(&target.seeds, &mut rng)
        };
        run_one(input, &mut report);
    }
    report.seconds = t0.elapsed().as_secs_f64();
    report
}

/// FNV-1a of a name: each target draws its own stream from the run's seed.
fn crate_hash(s: &str) -> u64 {
    s.bytes().fold(0xCBF2_9CE4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0000_0100_0000_01B3)
    })
}
