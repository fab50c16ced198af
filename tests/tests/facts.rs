//! One home per fact, and a pin on every copy the crate rule forces: the protocol and the
//! model may not depend on each other, and the web client is JavaScript, so the SMPL-X joint
//! table, the parents and the frame clock exist in each of them. These tests fail as soon as
//! one copy drifts from the protocol crate's.

use std::path::Path;

use mambatalk_protocol as protocol;

/// The web client's `protocol.js`, read from the source tree (the server embeds the same file).
fn web_protocol_js() -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../web_client/js/protocol.js");
    std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// The text between `export const NAME = [` and the closing `];`, comments removed.
fn js_array<'a>(js: &'a str, name: &str) -> Vec<&'a str> {
    let open = format!("export const {name} = [");
    let start = js
        .find(&open)
        .unwrap_or_else(|| panic!("protocol.js has no {name} array"))
        + open.len();
    let end = start
        + js[start..]
            .find("];")
            .unwrap_or_else(|| panic!("{name} is not closed"));
    js[start..end]
        .lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .flat_map(|l| l.split(','))
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .collect()
}

/// `export const NAME = VALUE;`
fn js_const<'a>(js: &'a str, name: &str) -> &'a str {
    let open = format!("export const {name} = ");
    let start = js
        .find(&open)
        .unwrap_or_else(|| panic!("protocol.js has no {name}"))
        + open.len();
    let end = start + js[start..].find(';').unwrap_or(0);
    js[start..end].trim()
}

#[test]
fn joint_names_agree_in_protocol_model_and_web_client() {
    let js = web_protocol_js();
    let web: Vec<String> = js_array(&js, "JOINT_NAMES")
        .iter()
        .map(|s| s.trim_matches('"').to_owned())
        .collect();
    assert_eq!(web, protocol::JOINT_NAMES.to_vec());
    assert_eq!(
        mambatalk_model::skeleton::JOINT_NAMES,
        protocol::JOINT_NAMES
    );
    assert_eq!(mambatalk_model::skeleton::NUM_JOINTS, protocol::NUM_JOINTS);
    assert_eq!(
        js_const(&js, "NUM_JOINTS"),
        protocol::NUM_JOINTS.to_string()
    );
}

#[test]
fn joint_parents_agree_in_protocol_model_and_web_client() {
    let js = web_protocol_js();
    let web: Vec<i64> = js_array(&js, "JOINT_PARENTS")
        .iter()
        .map(|s| s.parse().unwrap_or_else(|e| panic!("parent {s:?}: {e}")))
        .collect();
    let proto: Vec<i64> = protocol::JOINT_PARENTS.iter().map(|&p| p as i64).collect();
    let model: Vec<i64> = mambatalk_model::skeleton::PARENTS
        .iter()
        .map(|&p| p as i64)
        .collect();
    assert_eq!(web, proto);
    assert_eq!(model, proto);
}

#[test]
fn the_frame_clock_and_rates_agree_everywhere() {
    let js = web_protocol_js();
    let fps = protocol::FPS as u64;
    assert_eq!(js_const(&js, "FPS"), fps.to_string());
    assert_eq!(mambatalk_model::stream::frontend::FPS, fps);
    assert_eq!(mambatalk_model::motion::FPS as u64, fps);
    assert_eq!(mambatalk_server::export::EXPORT_FPS as u64, fps);
    assert_eq!(
        mambatalk_model::motion::SAMPLE_RATE as u64,
        mambatalk_model::stream::frontend::SAMPLE_RATE
    );
    assert_eq!(
        js_const(&js, "MIN_SAMPLE_RATE"),
        protocol::MIN_SAMPLE_RATE.to_string()
    );
    assert_eq!(
        js_const(&js, "MAX_SAMPLE_RATE"),
        protocol::MAX_SAMPLE_RATE.to_string()
    );
}

/// The rotation conversions exist twice: the model's follow the reference's f32 arithmetic
/// (through the quaternion, for the conformance fixtures) and the protocol's are the wire's
/// (f64 inside, canonical `w >= 0`, degenerate input -> identity). Both must describe the same
/// rotations: axis-angle -> matrix and -> quaternion agree to f32 precision on angles up to
/// 2π, the tiny-angle series included.
#[test]
fn model_and_protocol_rotations_agree() {
    use mambatalk_model::rotation as model_rot;
    use protocol::rotation as wire_rot;
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f32 / (1u64 << 53) as f32 * 2.0 - 1.0
    };
    let mut cases: Vec<[f32; 3]> = (0..2000)
        .map(|k| {
            let scale = if k % 10 == 0 {
                1e-7
            } else {
                std::f32::consts::TAU / 1.8
            };
            [next() * scale, next() * scale, next() * scale]
        })
        .collect();
    cases.extend([[0.0; 3], [3.0, 0.0, 0.0], [0.0, -3.1, 0.0]]);
    for aa in cases {
        let m = model_rot::axis_angle_to_matrix(aa);
        let w = wire_rot::axis_angle_to_matrix(aa);
        for r in 0..3 {
            for c in 0..3 {
                let d = (m[r][c] - w[3 * r + c]).abs();
                assert!(
                    d < 2e-6,
                    "{aa:?}: matrix [{r}][{c}] {} vs {}",
                    m[r][c],
                    w[3 * r + c]
                );
            }
        }
        let qm = model_rot::axis_angle_to_quaternion(aa);
        let qw = wire_rot::axis_angle_to_quaternion(aa);
        // Same rotation: equal up to the sign the wire canonicalises.
        let sign = if qm[0] < 0.0 { -1.0 } else { 1.0 };
        for k in 0..4 {
            assert!(
                (sign * qm[k] - qw[k]).abs() < 2e-6,
                "{aa:?}: {qm:?} vs {qw:?}"
            );
        }
    }
}

#[test]
fn channel_groups_agree_in_protocol_and_web_client() {
    let js = web_protocol_js();
    let start = js
        .find("export const GROUPS = [")
        .expect("protocol.js has GROUPS");
    let end = start + js[start..].find("].map(").expect("GROUPS is closed");
    // One `{ name: "...", items: N, ... }` entry per group, in wire order.
    let entries: Vec<&str> = js[start..end]
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("{ name:"))
        .collect();
    assert_eq!(entries.len(), protocol::ChannelGroup::ALL.len());
    let rotation = protocol::RotationFormat::default();
    for (entry, group) in entries.iter().zip(protocol::ChannelGroup::ALL) {
        assert!(
            entry.contains(&format!("name: \"{}\"", group.name())),
            "{entry}"
        );
        assert!(
            entry.contains(&format!("items: {},", group.items())),
            "{entry}"
        );
        if !entry.contains("rotation: true") {
            assert!(
                entry.contains(&format!("components: {}", group.components(rotation))),
                "{entry}"
            );
        }
    }
}

#[test]
fn jaw_and_eye_joints_agree_in_protocol_and_model() {
    assert_eq!(
        mambatalk_model::skeleton::JAW,
        protocol::skeleton::JAW_JOINT
    );
    assert_eq!(
        mambatalk_model::skeleton::EYE_JOINTS,
        protocol::skeleton::EYE_JOINTS
    );
}

/// The web client's error -> close code table is the protocol crate's, code for code.
#[test]
fn error_close_codes_agree_in_protocol_and_web_client() {
    let js = web_protocol_js();
    let open = "export const ERROR_CLOSE_CODES = {";
    let start = js.find(open).expect("protocol.js has ERROR_CLOSE_CODES") + open.len();
    let end = start + js[start..].find("};").expect("ERROR_CLOSE_CODES is closed");
    let mut table: Vec<(String, u16)> = js[start..end]
        .split(',')
        .map(str::trim)
        .filter(|e| !e.is_empty())
        .map(|e| {
            let (name, code) = e.split_once(':').expect("name: code");
            (
                name.trim().to_owned(),
                code.trim().parse().expect("a close code"),
            )
        })
        .collect();
    let mut expected: Vec<(String, u16)> = protocol::ErrorCode::ALL
        .iter()
        .map(|c| (c.as_str().to_owned(), c.close_code().as_u16()))
        .collect();
    table.sort();
    expected.sort();
    assert_eq!(table, expected);
}
