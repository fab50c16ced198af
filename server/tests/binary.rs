//! The binary: flags and environment, `/health`, a clean exit 0 on SIGTERM, and the
//! container's runtime contract: the binary starts with exactly the entrypoint, command and
//! environment of docker/Dockerfile (only the bind port and the web-root path are mapped to
//! this machine), passes the HEALTHCHECK's `/ready`, and exits 0 on SIGTERM. No docker engine
//! is needed: the Dockerfile is parsed.

#![allow(clippy::unwrap_used)]

use std::io::{Read, Write};
use std::net::TcpStream;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const DOCKERFILE: &str = include_str!("../../docker/Dockerfile");

fn get(addr: &str, path: &str) -> Option<String> {
    let mut s = TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n"
    )
    .ok()?;
    let mut out = String::new();
    s.read_to_string(&mut out).ok()?;
    Some(out)
}

/// A free loopback address.
fn free_addr() -> String {
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    format!("127.0.0.1:{port}")
}

/// Polls `path` until the server answers; returns the response.
fn wait_for(addr: &str, path: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        if let Some(r) = get(addr, path) {
            return r;
        }
        assert!(Instant::now() < deadline, "server did not come up");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// The binary serving on `addr` with `args`, its output discarded.
fn spawn_server(addr: &str, args: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_mambatalk-server"))
        .env("MAMBATALK_BIND", addr)
        .args(args)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

/// Sends SIGTERM and asserts a clean exit.
fn terminate(mut child: std::process::Child) {
    assert!(
        Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status()
            .unwrap()
            .success()
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    let code = loop {
        if let Some(code) = child.try_wait().unwrap() {
            break code;
        }
        assert!(Instant::now() < deadline, "server did not exit");
        std::thread::sleep(Duration::from_millis(50));
    };
    assert!(code.success(), "exit status {code}");
}

#[cfg(unix)]
#[test]
fn serves_health_and_exits_cleanly_on_sigterm() {
    let addr = free_addr();
    let child = spawn_server(&addr, &["--workers", "1", "--max-sessions", "4"]);
    let ready = wait_for(&addr, "/ready");
    assert!(ready.starts_with("HTTP/1.1 200"), "{ready}");
    assert!(get(&addr, "/health").unwrap().starts_with("HTTP/1.1 200"));
    let models = get(&addr, "/v1/models").unwrap();
    // With no flags the binary serves the trained model compiled into it.
    assert!(
        models.contains("\"trained\":true") && models.contains("mambatalk-stream-beat2-sample"),
        "{models}"
    );
    let index = get(&addr, "/").unwrap();
    assert!(
        index.starts_with("HTTP/1.1 200") && index.contains("<html"),
        "web client at /"
    );
    terminate(child);
}

/// `["a", "b"]` of an exec-form instruction.
fn exec_form(line: &str) -> Vec<String> {
    let inner = line.trim().trim_start_matches('[').trim_end_matches(']');
    inner
        .split(',')
        .map(|s| s.trim().trim_matches('"').to_owned())
        .filter(|s| !s.is_empty())
        .collect()
}

/// The runtime stage's ENV pairs, ENTRYPOINT, CMD and HEALTHCHECK command.
type RuntimeStage = (Vec<(String, String)>, Vec<String>, Vec<String>, Vec<String>);

/// Reads [`RuntimeStage`] from the Dockerfile.
fn runtime_stage() -> RuntimeStage {
    let stage = DOCKERFILE
        .split("AS runtime")
        .nth(1)
        .expect("a runtime stage");
    let (mut env, mut entry, mut cmd, mut health) = (vec![], vec![], vec![], vec![]);
    for line in stage.lines() {
        if let Some(kv) = line.strip_prefix("ENV ") {
            let (k, v) = kv.split_once('=').expect("ENV KEY=VALUE");
            env.push((k.trim().to_owned(), v.trim().to_owned()));
        } else if let Some(rest) = line.strip_prefix("ENTRYPOINT ") {
            entry = exec_form(rest);
        } else if let Some(rest) = line.strip_prefix("CMD ") {
            cmd = exec_form(rest);
        } else if line.starts_with("HEALTHCHECK ") {
            health = exec_form(
                line.split(" CMD ")
                    .nth(1)
                    .expect("HEALTHCHECK ... CMD [...]"),
            );
        }
    }
    (env, entry, cmd, health)
}

#[cfg(unix)]
#[test]
fn the_binary_starts_with_the_containers_entrypoint_command_and_environment() {
    let (env, entry, cmd, health) = runtime_stage();
    assert_eq!(entry, vec!["/usr/local/bin/mambatalk-server".to_owned()]);
    assert!(env.iter().any(|(k, _)| k == "MAMBATALK_BIND"));
    let ready_url = health
        .iter()
        .find(|a| a.starts_with("http://"))
        .expect("healthcheck url");
    let ready_path = &ready_url[ready_url.find("/ready").expect("healthcheck on /ready")..];

    let addr = free_addr();
    let web_root = concat!(env!("CARGO_MANIFEST_DIR"), "/../web_client");
    let mut command = Command::new(env!("CARGO_BIN_EXE_mambatalk-server"));
    command
        .env_clear()
        .env("PATH", std::env::var("PATH").unwrap_or_default());
    for (k, v) in &env {
        let v = match k.as_str() {
            "MAMBATALK_BIND" => addr.clone(),
            "MAMBATALK_WEB_ROOT" => web_root.to_owned(),
            _ => v.clone(),
        };
        command.env(k, v);
    }
    let child = command
        .args(&cmd)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let ready = wait_for(&addr, ready_path);
    assert!(ready.starts_with("HTTP/1.1 200"), "{ready}");
    assert!(
        get(&addr, "/").unwrap().contains("<html"),
        "the web client from the container's web root"
    );
    let metrics = get(&addr, "/metrics").unwrap();
    assert!(metrics.starts_with("HTTP/1.1 200"), "{metrics}");
    terminate(child);
}

/// `--model` naming a file that does not exist: the binary exits non-zero and its error names
/// that file, not the `.json` sidecar it would read next.
#[test]
fn a_missing_model_file_is_named_in_the_error() {
    let dir = std::env::temp_dir().join(format!("mambatalk-missing-model-{}", std::process::id()));
    let missing = dir.join("missing.safetensors");
    let out = Command::new(env!("CARGO_BIN_EXE_mambatalk-server"))
        .args(["--bind", &free_addr(), "--model", missing.to_str().unwrap()])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("missing.safetensors") && !stderr.contains("missing.safetensors.json"),
        "stderr: {stderr}"
    );
}

/// SIGTERM with hostile clients (an unfinished request head, an upload trickling one byte per
/// 100 ms): the process still exits 0 within `--shutdown-timeout-seconds` (plus a second), and
/// `/ready` answers 503 with the JSON error body meanwhile instead of refusing connections.
#[cfg(unix)]
#[test]
fn sigterm_exits_within_the_drain_bound_despite_hostile_clients() {
    let addr = free_addr();
    let mut child = spawn_server(
        &addr,
        &["--workers", "1", "--shutdown-timeout-seconds", "2"],
    );
    assert!(wait_for(&addr, "/ready").starts_with("HTTP/1.1 200"));
    let mut head = TcpStream::connect(&addr).unwrap();
    head.write_all(b"GET /health HTTP/1.1\r\nHost: loc")
        .unwrap();
    let mut upload = TcpStream::connect(&addr).unwrap();
    upload
        .write_all(
            b"POST /v1/generate HTTP/1.1\r\nHost: localhost\r\nContent-Type: audio/wav\r\n\
              Content-Length: 10000000\r\n\r\nRIFF",
        )
        .unwrap();
    let trickle = std::thread::spawn(move || {
        for _ in 0..100 {
            std::thread::sleep(Duration::from_millis(100));
            if upload.write_all(&[0]).is_err() {
                return;
            }
        }
    });
    std::thread::sleep(Duration::from_millis(300));
    assert!(
        Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status()
            .unwrap()
            .success()
    );
    let signalled = Instant::now();
    std::thread::sleep(Duration::from_millis(300));
    let ready = get(&addr, "/ready").expect("/ready answers during the drain");
    assert!(ready.starts_with("HTTP/1.1 503"), "{ready}");
    assert!(ready.contains("\"shutting_down\""), "{ready}");
    let code = loop {
        if let Some(code) = child.try_wait().unwrap() {
            break code;
        }
        assert!(
            signalled.elapsed() < Duration::from_secs(10),
            "server did not exit"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let took = signalled.elapsed();
    eprintln!("exited {took:?} after SIGTERM");
    assert!(code.success(), "exit status {code}");
    assert!(
        took >= Duration::from_millis(1800) && took < Duration::from_millis(3500),
        "exit {took:?} after SIGTERM (drain bound 2 s)"
    );
    drop(head);
    let _ = trickle.join();
}

/// A fresh process's `/metrics` has every series the server has, each with its `# HELP`,
/// at zero (labelled ones for every reason and outcome), and no windowed summary.
#[cfg(unix)]
#[test]
fn every_metric_is_described_and_present_from_the_start() {
    use mambatalk_server::metrics as m;
    let addr = free_addr();
    let child = spawn_server(&addr, &["--workers", "1", "--max-sessions", "4"]);
    wait_for(&addr, "/ready");
    let text = get(&addr, "/metrics").unwrap();
    let names = [
        m::SESSIONS_ACTIVE,
        m::SESSIONS_TOTAL,
        m::SESSIONS_PARKED,
        m::SESSIONS_RESUMED,
        m::FRAMES_EMITTED,
        m::STEP_SECONDS,
        m::STEP_BATCH,
        m::REJECTED,
        m::QUEUE_DEPTH,
        m::GENERATE_REQUESTS,
        m::GENERATE_JOBS,
        m::GENERATE_SECONDS,
    ];
    for name in names {
        assert!(
            text.contains(&format!("# HELP {name} ")),
            "no HELP for {name}: {text}"
        );
        assert!(
            text.contains(&format!("# TYPE {name} ")),
            "no TYPE for {name}"
        );
    }
    for line in [
        format!("{} 0", m::SESSIONS_PARKED),
        format!("{} 0", m::FRAMES_EMITTED),
        format!("{}_count 0", m::STEP_SECONDS),
        format!("{}_count 0", m::GENERATE_SECONDS),
        format!("{}{{reason=\"slow_consumer\"}} 0", m::REJECTED),
        format!("{}{{reason=\"busy\"}} 0", m::REJECTED),
        format!("{}{{outcome=\"ok\"}} 0", m::GENERATE_REQUESTS),
        format!(
            "{}{{outcome=\"unsupported_media\"}} 0",
            m::GENERATE_REQUESTS
        ),
    ] {
        assert!(
            text.lines().any(|l| l == line),
            "no `{line}` at start: {text}"
        );
    }
    assert!(!text.contains("quantile="), "a windowed summary: {text}");
    terminate(child);
}
