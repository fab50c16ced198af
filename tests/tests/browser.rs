//! Real-browser test of `web_client/` (issue 6): starts two servers in-process (one open, one
//! that requires a token), writes the BEAT2 sample as a PCM16 WAV for Chromium's fake
//! microphone, and runs `node tests/browser/web_client.mjs` (playwright-core driving Debian's
//! `/usr/bin/chromium`, headless). The script checks that the page connects, streams the
//! microphone, receives and animates frames, shows a numeric latency, shows the server's
//! `unauthorized` error in words, and logs no console error.
//!
//! With `npm ci --prefix web_client` (three.js and three-vrm for the page's avatar view) it also
//! drives the avatar view: Godette's mouth (`aa`) and right arm (normalized bone rotations, read
//! from `window.__avatarState`) move with the speech and the canvas is not blank.
//!
//! Needs `node`, `/usr/bin/chromium`, `npm ci --prefix tests/browser` and
//! `npm ci --prefix web_client`. Without them the test prints a skip note and passes, unless
//! `MAMBATALK_REQUIRE_BROWSER=1` (CI), where it fails.
//! `MAMBATALK_SCREENSHOT=PATH` (relative to the repository root) also saves a screenshot of the
//! page while it animates (`docs/web_client.png`), `MAMBATALK_AVATAR_SCREENSHOT=PATH` one of the
//! avatar view (`docs/avatar.png`).

#![allow(clippy::unwrap_used)]

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Output, Stdio};
use std::time::{Duration, Instant};

use mambatalk_tests::{TestServer, beat2_16k, test_config};

const CHROMIUM: &str = "/usr/bin/chromium";
/// The node process (and so the browser) is killed after this.
const NODE_TIMEOUT: Duration = Duration::from_secs(120);
/// The script's own watchdog, shorter so that it reports what it was waiting for.
const SCRIPT_TIMEOUT_SECONDS: u64 = 100;
const TOKEN: &str = "browser-test-token";
/// Seconds of the BEAT2 sample in the fake-microphone WAV (Chromium loops it).
const WAV_SECONDS: f64 = 20.0;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the tests crate sits in the repository")
        .to_path_buf()
}

/// A temporary directory removed on drop.
struct TempDir(PathBuf);

impl TempDir {
    fn new() -> Self {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.subsec_nanos());
        let dir =
            std::env::temp_dir().join(format!("mambatalk-browser-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("create a temporary directory");
        TempDir(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Writes the first `seconds` of the BEAT2 sample (16 kHz float) as 16 kHz mono PCM16.
fn write_pcm16_wav(path: &Path, seconds: f64) {
    std::fs::write(path, mambatalk_tests::wav_16k(&beat2_16k(seconds), false))
        .expect("write the WAV");
}

/// Why the browser test cannot run here, if it cannot.
async fn missing_prerequisite(root: &Path) -> Option<String> {
    if !Path::new(CHROMIUM).exists() {
        return Some(format!("{CHROMIUM} is missing (apt-get install chromium)"));
    }
    if !root
        .join("tests/browser/node_modules/playwright-core/package.json")
        .exists()
    {
        return Some(
            "tests/browser/node_modules is missing (npm ci --prefix tests/browser)".into(),
        );
    }
    if !root
        .join("web_client/node_modules/@pixiv/three-vrm/package.json")
        .exists()
    {
        return Some(
            "web_client/node_modules is missing (npm ci --prefix web_client, the avatar view)"
                .into(),
        );
    }
    let node = tokio::process::Command::new("node")
        .arg("--version")
        .stdin(Stdio::null())
        .kill_on_drop(true)
        .output();
    match tokio::time::timeout(Duration::from_secs(30), node).await {
        Ok(Ok(out)) if out.status.success() => None,
        Ok(Ok(out)) => Some(format!("`node --version` failed: {}", out.status)),
        Ok(Err(e)) => Some(format!("node is not runnable: {e}")),
        Err(_) => Some("`node --version` did not answer within 30 s".into()),
    }
}

/// Runs the script; kills it (and its process group) after [`NODE_TIMEOUT`].
async fn run_node(root: &Path, args: &[String]) -> Output {
    let mut cmd = tokio::process::Command::new("node");
    cmd.arg(root.join("tests/browser/web_client.mjs"))
        .args(args)
        .current_dir(root)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .kill_on_drop(true);
    #[cfg(unix)]
    cmd.process_group(0);
    let child = cmd.spawn().expect("spawn node");
    let pid = child.id();
    match tokio::time::timeout(NODE_TIMEOUT, child.wait_with_output()).await {
        Ok(out) => out.expect("wait for node"),
        Err(_) => {
            if let Some(pid) = pid {
                // The whole group: node and anything it started that stayed in it.
                let _ = std::process::Command::new("kill")
                    .args(["-KILL", "--", &format!("-{pid}")])
                    .status();
            }
            panic!(
                "the browser test did not finish within {} s (node killed)",
                NODE_TIMEOUT.as_secs()
            );
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn web_client_in_chromium() {
    let root = repo_root();
    if let Some(reason) = missing_prerequisite(&root).await {
        if std::env::var("MAMBATALK_REQUIRE_BROWSER").is_ok_and(|v| v == "1") {
            panic!("MAMBATALK_REQUIRE_BROWSER=1 but the browser test cannot run: {reason}");
        }
        // Written past the test harness's capture, so that it is seen.
        let _ = writeln!(
            std::io::stderr(),
            "\n********************************************************************\n\
             SKIPPED the browser test (tests/tests/browser.rs): {reason}.\n\
             Set MAMBATALK_REQUIRE_BROWSER=1 to make this a failure (CI does).\n\
             ********************************************************************\n"
        );
        return;
    }

    let tmp = TempDir::new();
    let wav = tmp.0.join("beat2_pcm16.wav");
    write_pcm16_wav(&wav, WAV_SECONDS);

    let web_root = root.join("web_client");
    assert!(
        web_root.join("index.html").is_file(),
        "web_client/index.html is missing"
    );
    // The page against the trained default model (what a user sees, and the screenshot).
    let mut open = test_config();
    open.model = mambatalk_server::ModelSource::Embedded;
    open.web_root = Some(web_root.clone());
    let mut guarded = test_config();
    guarded.web_root = Some(web_root);
    guarded.token = Some(TOKEN.into());
    let server = TestServer::start(open).await;
    let auth_server = TestServer::start(guarded).await;

    let mut args = vec![
        "--url".to_owned(),
        server.http("/"),
        "--auth-url".to_owned(),
        auth_server.http("/"),
        "--wav".to_owned(),
        wav.to_string_lossy().into_owned(),
        "--chromium".to_owned(),
        CHROMIUM.to_owned(),
        "--timeout-seconds".to_owned(),
        SCRIPT_TIMEOUT_SECONDS.to_string(),
        "--avatar".to_owned(),
    ];
    let screenshot = std::env::var_os("MAMBATALK_SCREENSHOT")
        .filter(|p| !p.is_empty())
        .map(|p| root.join(p));
    if let Some(path) = &screenshot {
        args.push("--screenshot".to_owned());
        args.push(path.to_string_lossy().into_owned());
    }
    let avatar_screenshot = std::env::var_os("MAMBATALK_AVATAR_SCREENSHOT")
        .filter(|p| !p.is_empty())
        .map(|p| root.join(p));
    if let Some(path) = &avatar_screenshot {
        args.push("--avatar-screenshot".to_owned());
        args.push(path.to_string_lossy().into_owned());
    }

    let started = Instant::now();
    let out = run_node(&root, &args).await;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!(
        "--- node stdout ---\n{stdout}--- node stderr ---\n{stderr}--- {:.1} s",
        started.elapsed().as_secs_f64()
    );

    let failures: Vec<&str> = stdout.lines().filter(|l| l.starts_with("FAIL: ")).collect();
    assert!(
        failures.is_empty(),
        "the browser test failed:\n{}",
        failures.join("\n")
    );
    assert!(
        out.status.success(),
        "node exited with {} (stderr: {stderr})",
        out.status
    );
    let result = stdout
        .lines()
        .rev()
        .find_map(|l| l.strip_prefix("RESULT "))
        .expect("no RESULT line from the script");
    let result: serde_json::Value = serde_json::from_str(result).expect("the RESULT line is JSON");
    assert_eq!(result["ok"], true, "result: {result}");
    assert!(
        result["checks"].as_u64().unwrap_or(0) >= 30,
        "too few checks ran: {result}"
    );
    assert_eq!(
        result["consoleErrors"].as_array().map(Vec::len),
        Some(0),
        "console errors: {}",
        result["consoleErrors"]
    );
    assert_eq!(
        result["pageErrors"].as_array().map(Vec::len),
        Some(0),
        "page errors: {}",
        result["pageErrors"]
    );
    assert!(
        result["mic"]["framesReceived"].as_u64().unwrap_or(0) >= 60,
        "frames received: {}",
        result["mic"]
    );
    assert!(
        result["canvasChangedPixels"].as_u64().unwrap_or(0) > 0,
        "canvas did not change: {result}"
    );
    assert!(
        result["emissionLatency"]["value"]
            .as_str()
            .and_then(|v| v.parse::<f64>().ok())
            .is_some(),
        "latency: {result}"
    );
    let auth = result["auth"].as_array().expect("auth results");
    assert_eq!(auth.len(), 2, "both token cases ran: {result}");
    for case in auth {
        assert_eq!(case["banner"]["code"], "unauthorized", "{case}");
        assert_eq!(case["banner"]["visible"], true, "{case}");
    }
    if let Some(path) = &screenshot {
        let png = std::fs::read(path).expect("the screenshot was written");
        assert!(
            png.starts_with(b"\x89PNG\r\n\x1a\n"),
            "the screenshot is a PNG"
        );
        eprintln!("screenshot: {} ({} bytes)", path.display(), png.len());
    }
    let avatar = &result["avatar"];
    assert!(
        avatar["aaMax"].as_f64().unwrap_or(0.0) - avatar["aaMin"].as_f64().unwrap_or(0.0) > 0.05,
        "the avatar's mouth did not move: {avatar}"
    );
    assert!(
        avatar["filledPixels"].as_u64().unwrap_or(0) > 0,
        "the avatar canvas is blank: {avatar}"
    );
    if let Some(path) = &avatar_screenshot {
        let png = std::fs::read(path).expect("the avatar screenshot was written");
        assert!(
            png.starts_with(b"\x89PNG\r\n\x1a\n"),
            "the avatar screenshot is a PNG"
        );
        eprintln!(
            "avatar screenshot: {} ({} bytes)",
            path.display(),
            png.len()
        );
    }

    tokio::time::timeout(Duration::from_secs(60), async {
        server
            .shutdown()
            .await
            .expect("the open server shuts down cleanly");
        auth_server
            .shutdown()
            .await
            .expect("the token server shuts down cleanly");
    })
    .await
    .expect("the servers did not shut down within 60 s");
}
