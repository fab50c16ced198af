//! The reference Python client (`clients/python/mambatalk_client.py`, written from
//! docs/PROTOCOL.md) against a real server on a loopback port: it streams a float WAV over the
//! websocket, writes the BEAT2-layout npz, and fetches the `.vrma` of the same WAV. The npz
//! frames equal a direct session on the same audio, and the `.vrma` is a glTF binary.
//!
//! Needs `python3` with `pip install -r clients/python/requirements.txt`. Without them the test
//! prints a skip note and passes, unless `MAMBATALK_REQUIRE_PYTHON=1` (CI), where it fails.

#![allow(clippy::unwrap_used)]

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::process::Command;

use mambatalk_model::stream::session::SessionConfig;
use mambatalk_tests::{TestServer, beat2_16k, expected_frames, test_config};

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the tests crate sits in the repository")
        .to_path_buf()
}

/// Whether `python3` can import the client's dependencies.
fn python_ready() -> bool {
    Command::new("python3")
        .args(["-c", "import websockets, numpy"])
        .output()
        .is_ok_and(|o| o.status.success())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_python_client_streams_a_wav_and_writes_npz_and_vrma() {
    if !python_ready() {
        assert!(
            std::env::var("MAMBATALK_REQUIRE_PYTHON").as_deref() != Ok("1"),
            "python3 with websockets and numpy is required (pip install -r clients/python/requirements.txt)"
        );
        eprintln!("skipped: python3 with websockets and numpy not available");
        return;
    }
    let server = TestServer::start(test_config()).await;
    let dir = std::env::temp_dir().join(format!("mambatalk-py-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let audio = beat2_16k(2.0);
    let wav = dir.join("speech.wav");
    std::fs::write(&wav, mambatalk_tests::wav_16k(&audio, true)).unwrap();
    let (npz, vrma) = (dir.join("motion.npz"), dir.join("motion.vrma"));
    let script = repo_root().join("clients/python/mambatalk_client.py");
    let url = server.url();
    let args = [
        script.to_str().unwrap().to_owned(),
        "--url".into(),
        url,
        "--wav".into(),
        wav.to_str().unwrap().into(),
        "--out".into(),
        npz.to_str().unwrap().into(),
        "--vrma".into(),
        vrma.to_str().unwrap().into(),
    ];
    let out = tokio::process::Command::new("python3")
        .args(&args)
        .output()
        .await
        .unwrap();
    assert!(
        out.status.success(),
        "client failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).trim()).unwrap();
    assert_eq!(summary["frames"], 60, "{summary}");
    assert_eq!(summary["total_samples"], 32_000);
    // The npz holds the frames of a direct session on the same audio.
    let bytes = std::fs::read(&npz).unwrap();
    let mut archive = npyz::npz::NpzArchive::new(Cursor::new(bytes)).unwrap();
    let read = |archive: &mut npyz::npz::NpzArchive<Cursor<Vec<u8>>>,
                name: &str|
     -> (Vec<u64>, Vec<f32>) {
        let arr = archive.by_name(name).unwrap().unwrap();
        (arr.shape().to_vec(), arr.into_vec().unwrap())
    };
    let (shape, poses) = read(&mut archive, "poses");
    assert_eq!(shape, [60, 165]);
    let (shape, expressions) = read(&mut archive, "expressions");
    assert_eq!(shape, [60, 100]);
    let (shape, trans) = read(&mut archive, "trans");
    assert_eq!(shape, [60, 3]);
    let (shape, contacts) = read(&mut archive, "contacts");
    assert_eq!(shape, [60, 4]);
    let expected = expected_frames(&audio, 16_000, SessionConfig::default());
    assert_eq!(expected.len(), 60);
    let mut worst = 0f32;
    for (k, f) in expected.iter().enumerate() {
        let rows = [
            (&poses[165 * k..165 * (k + 1)], &f.poses[..]),
            (&expressions[100 * k..100 * (k + 1)], &f.expressions[..]),
            (&trans[3 * k..3 * (k + 1)], &f.trans[..]),
            (&contacts[4 * k..4 * (k + 1)], &f.contacts[..]),
        ];
        for (got, want) in rows {
            for (a, b) in got.iter().zip(want) {
                worst = worst.max((a - b).abs());
            }
        }
    }
    assert!(worst <= 1e-5, "npz vs direct session: {worst}");
    let vrma = std::fs::read(&vrma).unwrap();
    assert_eq!(&vrma[..4], b"glTF", "the .vrma is a GLB");
    let json_len = u32::from_le_bytes(vrma[12..16].try_into().unwrap()) as usize;
    let gltf: serde_json::Value = serde_json::from_slice(&vrma[20..20 + json_len]).unwrap();
    assert_eq!(
        gltf["extensions"]["VRMC_vrm_animation"]["specVersion"], "1.0",
        "the .vrma carries VRMC_vrm_animation"
    );
    let _ = std::fs::remove_dir_all(&dir);
    server.shutdown().await.unwrap();
}
