//! A `.vrma` written by the server plays in `@pixiv/three-vrm-animation` with the poses it
//! should have (issue 13): a real server on a loopback port writes the VRMA and, for the same
//! audio, the JSON `vrm` group; `node tests/browser/vrma_playback.mjs` loads both avatars of
//! `tests/data/avatars/` (Godette, VRM 0.x; the debug robot, VRM 1.0 with non-identity rest
//! rotations) in headless Chromium, seeks the animation to a few frames and compares bone world
//! directions with forward kinematics of the `vrm` group's rotations, and the `aa` weight.
//!
//! Needs `node`, `/usr/bin/chromium` and `npm ci --prefix tests/browser`. Without them the test
//! prints a skip note and passes, unless `MAMBATALK_REQUIRE_BROWSER=1` (CI), where it fails.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use mambatalk_protocol::skeleton::VRM_BONE_NAMES;
use mambatalk_protocol::vrm::VRM_EXPRESSIONS_ITEM;
use mambatalk_protocol::{ChannelGroup, FrameBatch};
use mambatalk_tests::{TestServer, beat2_16k, test_config};
use serde_json::{Map, Value, json};

const CHROMIUM: &str = "/usr/bin/chromium";
const AVATARS: [&str; 2] = ["Godette_vrm_v4.vrm", "debug_robot.vrm"];

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn missing_prerequisite(root: &Path) -> Option<String> {
    if !Path::new(CHROMIUM).exists() {
        return Some(format!("{CHROMIUM} is missing"));
    }
    for module in ["playwright-core", "three", "@pixiv/three-vrm-animation"] {
        let p = root.join(format!("tests/browser/node_modules/{module}/package.json"));
        if !p.exists() {
            return Some(format!(
                "tests/browser/node_modules/{module} is missing (npm ci --prefix tests/browser)"
            ));
        }
    }
    match std::process::Command::new("node")
        .arg("--version")
        .stdin(Stdio::null())
        .output()
    {
        Ok(o) if o.status.success() => None,
        _ => Some("node is not runnable".into()),
    }
}

fn wav(samples: &[f32]) -> Vec<u8> {
    mambatalk_tests::wav_16k(samples, false)
}

async fn post(server: &TestServer, query: &str, body: &[u8]) -> Vec<u8> {
    let r = reqwest::Client::builder()
        .timeout(Duration::from_secs(300))
        .build()
        .unwrap()
        .post(server.http(&format!("/v1/generate{query}")))
        .header("content-type", "audio/wav")
        .body(body.to_vec())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200, "{query}");
    r.bytes().await.unwrap().to_vec()
}

/// The expected rotations (glTF order `x, y, z, w`) and `aa` of `frames` frames of the batch.
fn expectations(batch: &FrameBatch, frames: &[usize]) -> Value {
    let list: Vec<Value> = frames
        .iter()
        .map(|&k| {
            let vrm = batch.group(k, ChannelGroup::Vrm).unwrap();
            let mut bones = Map::new();
            for (j, name) in VRM_BONE_NAMES.iter().enumerate() {
                let q = &vrm[4 * j..4 * j + 4];
                bones.insert((*name).to_owned(), json!([q[1], q[2], q[3], q[0]]));
            }
            json!({"frame": k, "bones": bones, "aa": vrm[4 * VRM_EXPRESSIONS_ITEM]})
        })
        .collect();
    json!({ "frames": list })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_vrma_plays_on_both_avatars_with_the_fk_pose() {
    let root = repo_root();
    if let Some(why) = missing_prerequisite(&root) {
        mambatalk_tests::skip_unless_required("the VRMA playback test", &why);
        return;
    }
    let server = TestServer::start(test_config()).await;
    let audio = wav(&beat2_16k(2.0));
    let json: Value = serde_json::from_slice(
        &post(
            &server,
            "?body=false&hands=false&face=false&trans=false&vrm=true",
            &audio,
        )
        .await,
    )
    .unwrap();
    let batch = FrameBatch::from_json(&json["batch"].to_string()).unwrap();
    let vrma = post(&server, "?format=vrma", &audio).await;
    server.shutdown().await.unwrap();

    let dir = std::env::temp_dir().join(format!("mambatalk-vrma-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (vrma_path, expect_path) = (dir.join("motion.vrma"), dir.join("expect.json"));
    std::fs::write(&vrma_path, vrma).unwrap();
    let n = batch.count();
    // A few frames, and the one with the widest-open mouth.
    let aa = |k: usize| batch.group(k, ChannelGroup::Vrm).unwrap()[4 * VRM_EXPRESSIONS_ITEM];
    let widest = (0..n).max_by(|&a, &b| aa(a).total_cmp(&aa(b))).unwrap();
    let expect = expectations(&batch, &[0, n / 3, 2 * n / 3, n - 1, widest]);
    std::fs::write(&expect_path, expect.to_string()).unwrap();
    let mut cmd = tokio::process::Command::new("node");
    cmd.arg(root.join("tests/browser/vrma_playback.mjs"))
        .arg("--vrma")
        .arg(&vrma_path)
        .arg("--expect")
        .arg(&expect_path)
        .arg("--chromium")
        .arg(CHROMIUM);
    for avatar in AVATARS {
        cmd.arg("--avatar")
            .arg(root.join("tests/data/avatars").join(avatar));
    }
    cmd.current_dir(&root)
        .stdin(Stdio::null())
        .kill_on_drop(true);
    let out = tokio::time::timeout(Duration::from_secs(180), cmd.output())
        .await
        .expect("the playback script timed out")
        .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let stdout = String::from_utf8_lossy(&out.stdout);
    let summary: String = stdout
        .lines()
        .filter(|l| !l.starts_with("RESULT "))
        .collect::<Vec<_>>()
        .join("\n");
    eprintln!("{summary}\n{}", String::from_utf8_lossy(&out.stderr));
    let result = stdout
        .lines()
        .find_map(|l| l.strip_prefix("RESULT "))
        .unwrap_or_else(|| panic!("no RESULT line: {stdout}"));
    let result: Value = serde_json::from_str(result).unwrap();
    assert!(out.status.success(), "{}", result["failures"]);
    assert_eq!(result["avatars"].as_array().unwrap().len(), AVATARS.len());
    for avatar in result["avatars"].as_array().unwrap() {
        let angles: Vec<&Value> = avatar["frames"]
            .as_array()
            .unwrap()
            .iter()
            .flat_map(|f| f["angles"].as_array().unwrap())
            .collect();
        let max = |key: &str| {
            angles
                .iter()
                .map(|a| a[key].as_f64().unwrap())
                .fold(0.0, f64::max)
        };
        let aa: Vec<String> = avatar["frames"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| format!("{}/{}", f["aa"], f["expectedAa"]))
            .collect();
        eprintln!(
            "{} (VRM {}): {} segments, largest error {:.4}°, largest motion {:.1}°, aa {}",
            avatar["avatar"],
            avatar["metaVersion"],
            avatar["segments"].as_array().unwrap().len(),
            max("error"),
            max("moved"),
            aa.join(" ")
        );
        // The pose must actually move the bones, or the comparison proves nothing.
        assert!(
            max("moved") > 5.0,
            "largest bone motion only {}°",
            max("moved")
        );
    }
}
