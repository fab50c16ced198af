//! Load client: N concurrent websocket sessions paced at real time from a WAV.
//!
//! ```text
//! cargo run --release -p mambatalk-tests --bin load -- --sessions 64 --realtime --spawn-server
//! ```
//!
//! Each session streams 16 kHz PCM16 in 20 ms chunks (at real-time pace with `--realtime`),
//! then `end`. Reports the sessions sustained (completed with every frame, in order, status
//! ok), the frame emission latency (arrival time minus the instant the audio of the frame's
//! time code was due to be sent), frames lost, and the server's CPU and peak RSS (from /proc,
//! with `--server-pid` or `--spawn-server`).
//!
//! `--http-jobs J` adds `J` loops of back-to-back `POST /v1/generate` requests (the first
//! `--http-seconds` of the WAV, `--http-format`) that run while the sessions stream, and
//! reports each request's wall time; with `--sessions 0` it measures the requests alone
//! (`--http-count` of them per loop).
//!
//! `--soak SECONDS` keeps the sessions going for that long instead: each of the `--sessions`
//! slots runs session after session on a new connection, every `--drop-every`-th of them cut
//! off halfway (the connection dropped without `end`). It adds the server's RSS after the
//! `--warmup` and over the last 10 s, and their drift.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use clap::Parser;
use futures_util::{SinkExt, StreamExt};
use mambatalk_protocol::{
    AudioEncoding, ClientMessage, FrameBatch, ServerMessage, encode_pcm, frame_count,
};
use mambatalk_tests::{start, wav_16k};
use tokio_tungstenite::tungstenite::Message;

#[derive(Parser, Debug)]
#[command(about = "Concurrent real-time sessions against a mambatalk-server")]
struct Args {
    /// Websocket URL of the server.
    #[arg(long, default_value = "ws://127.0.0.1:8080/v1/stream")]
    url: String,
    /// Concurrent sessions.
    #[arg(long, default_value_t = 8)]
    sessions: usize,
    /// Seconds of audio per session.
    #[arg(long, default_value_t = 20.0)]
    seconds: f64,
    /// Pace the audio at real time (otherwise as fast as possible).
    #[arg(long)]
    realtime: bool,
    /// 16 kHz mono WAV to stream (default: the BEAT2 test sample).
    #[arg(long)]
    wav: Option<PathBuf>,
    /// Server process to measure (CPU, RSS).
    #[arg(long)]
    server_pid: Option<u32>,
    /// Start `mambatalk-server` from beside this binary on a free loopback port.
    #[arg(long)]
    spawn_server: bool,
    /// Soak: keep every session slot busy for this many seconds.
    #[arg(long)]
    soak: Option<f64>,
    /// Soak: every N-th session of a slot drops its connection halfway (0 = never).
    #[arg(long, default_value_t = 0)]
    drop_every: u64,
    /// Soak: seconds before the reference RSS is taken.
    #[arg(long, default_value_t = 60.0)]
    warmup: f64,
    /// Concurrent loops of back-to-back `POST /v1/generate` requests.
    #[arg(long, default_value_t = 0)]
    http_jobs: usize,
    /// Seconds of the WAV each request sends.
    #[arg(long, default_value_t = 60.0)]
    http_seconds: f64,
    /// Response format of the requests.
    #[arg(long, default_value = "npz")]
    http_format: String,
    /// Requests per loop when there are no sessions (otherwise: until the sessions end).
    #[arg(long, default_value_t = 5)]
    http_count: usize,
}

/// One loop of back-to-back `POST /v1/generate` requests with `wav` (a whole WAV file), until
/// `stop` is set (or `count` requests without it). Returns each request's wall time, or the
/// first failure.
async fn http_jobs(
    url: String,
    wav: std::sync::Arc<Vec<u8>>,
    count: Option<usize>,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> anyhow::Result<Vec<f64>> {
    let client = reqwest::Client::new();
    let mut times = Vec::new();
    while count.is_none_or(|c| times.len() < c) && !stop.load(std::sync::atomic::Ordering::Acquire)
    {
        let t = Instant::now();
        let r = client
            .post(url.as_str())
            .header("content-type", "audio/wav")
            .body(wav.as_ref().clone())
            .send()
            .await?;
        let status = r.status();
        let body = r.bytes().await?;
        if !status.is_success() {
            bail!(
                "POST /v1/generate: {status}: {}",
                String::from_utf8_lossy(&body)
            );
        }
        times.push(t.elapsed().as_secs_f64());
    }
    Ok(times)
}

#[derive(Default)]
struct SessionResult {
    /// Cut off on purpose (soak): neither sustained nor lost.
    dropped: bool,
    ok: bool,
    frames: u64,
    expected: u64,
    latencies_ms: Vec<f64>,
    error: Option<String>,
}

fn read_wav(path: &PathBuf, seconds: f64) -> anyhow::Result<Vec<f32>> {
    let mut r =
        hound::WavReader::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let spec = r.spec();
    if spec.sample_rate != 16_000 || spec.channels != 1 {
        bail!("{} must be 16 kHz mono", path.display());
    }
    let n = (seconds * 16_000.0) as usize;
    let x: Vec<f32> = match spec.sample_format {
        hound::SampleFormat::Float => r.samples::<f32>().take(n).collect::<Result<_, _>>()?,
        hound::SampleFormat::Int => {
            let scale = 1.0 / (1u64 << (spec.bits_per_sample - 1)) as f32;
            r.samples::<i32>()
                .take(n)
                .map(|s| s.map(|v| v as f32 * scale))
                .collect::<Result<_, _>>()?
        }
    };
    Ok(x)
}

/// The two halves of a session's connection.
type Sink = futures_util::stream::SplitSink<mambatalk_tests::Ws, Message>;
type Source = futures_util::stream::SplitStream<mambatalk_tests::Ws>;

/// One session; with `drop_after`, the connection is dropped after that many 20 ms chunks.
async fn session(
    url: String,
    pcm: std::sync::Arc<Vec<f32>>,
    realtime: bool,
    delay: Duration,
    drop_after: Option<usize>,
) -> SessionResult {
    tokio::time::sleep(delay).await;
    let mut res = SessionResult {
        expected: frame_count(pcm.len() as u64, 16_000),
        ..Default::default()
    };
    let (ws, _) = match tokio_tungstenite::connect_async(url.as_str()).await {
        Ok(c) => c,
        Err(e) => {
            res.error = Some(format!("connect: {e}"));
            return res;
        }
    };
    let (mut tx, mut rx) = ws.split();
    let start_msg = ClientMessage::Start(start(16_000, 1, AudioEncoding::PcmS16le)).to_json();
    if tx.send(Message::Text(start_msg.into())).await.is_err() {
        res.error = Some("send start".into());
        return res;
    }
    let t0 = Instant::now();
    let sender = tokio::spawn(send_audio(tx, pcm.clone(), realtime, t0, drop_after));
    if drop_after.is_some() {
        // Read until the sender stops, then drop both halves: an abrupt disconnect.
        let mut sender = sender;
        loop {
            tokio::select! {
                done = &mut sender => {
                    drop(done);
                    break;
                }
                msg = rx.next() => if msg.is_none() { break },
            }
        }
        res.dropped = true;
        return res;
    }
    let in_order = read_frames(&mut rx, t0, &mut res).await;
    sender.abort();
    res.ok &= in_order && res.frames == res.expected;
    res
}

/// The sending half of a session: 20 ms chunks (paced at real time with `realtime`), then
/// `end`; with `drop_after`, it stops after that many chunks. Returns the sink so that the
/// caller decides when the connection closes.
async fn send_audio(
    mut tx: Sink,
    pcm: std::sync::Arc<Vec<f32>>,
    realtime: bool,
    t0: Instant,
    drop_after: Option<usize>,
) -> Sink {
    for (k, chunk) in pcm.chunks(320).enumerate() {
        if drop_after.is_some_and(|d| k >= d) {
            return tx;
        }
        if realtime {
            let due = t0 + Duration::from_millis(20 * k as u64);
            tokio::time::sleep_until(due.into()).await;
        }
        let bytes = encode_pcm(chunk, AudioEncoding::PcmS16le);
        if tx.send(Message::Binary(bytes.into())).await.is_err() {
            return tx;
        }
    }
    let _ = tx
        .send(Message::Text(ClientMessage::End.to_json().into()))
        .await;
    // Keep the sink alive until the reader is done.
    tokio::time::sleep(Duration::from_secs(600)).await;
    tx
}

/// Reads a session's messages until its `status` (or an error, a close or 60 s of silence),
/// recording frames and latencies in `res`. Returns whether the frames came in order.
async fn read_frames(rx: &mut Source, t0: Instant, res: &mut SessionResult) -> bool {
    let mut next = 0u64;
    let mut in_order = true;
    while let Ok(Some(msg)) = tokio::time::timeout(Duration::from_secs(60), rx.next()).await {
        let batch = match msg {
            Ok(Message::Text(t)) => match ServerMessage::from_json(t.as_str()) {
                Ok(ServerMessage::Frames(b)) => Some(b),
                Ok(ServerMessage::Status(s)) => {
                    res.ok = s.ok;
                    break;
                }
                Ok(ServerMessage::Error(e)) => {
                    res.error = Some(format!("{:?}: {}", e.code, e.message));
                    None
                }
                Ok(_) => None,
                Err(e) => {
                    res.error = Some(format!("bad message: {e}"));
                    break;
                }
            },
            Ok(Message::Binary(b)) => FrameBatch::from_binary(&b).ok(),
            Ok(Message::Close(_)) | Err(_) => break,
            Ok(_) => None,
        };
        if let Some(b) = batch {
            let now = t0.elapsed().as_secs_f64();
            for (idx, tc) in b.indices().zip(b.time_codes().iter()) {
                in_order &= idx == next;
                next = idx + 1;
                res.frames += 1;
                // The audio of this instant was due at tc / 16000 s after the start.
                res.latencies_ms
                    .push((now - *tc as f64 / 16_000.0) * 1000.0);
            }
        }
    }
    in_order
}

fn proc_cpu_ticks(pid: u32) -> Option<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    let after = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = after.split_whitespace().collect();
    Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
}

fn proc_rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

/// Starts `mambatalk-server` from beside this binary on a free loopback port and waits until
/// it accepts connections. Returns the process and the stream URL.
async fn spawn_server(args: &Args) -> anyhow::Result<(tokio::process::Child, String)> {
    let exe = std::env::current_exe()?.with_file_name("mambatalk-server");
    let port = std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port();
    let c = tokio::process::Command::new(&exe)
        .args([
            "--bind",
            &format!("127.0.0.1:{port}"),
            "--max-sessions",
            // A soak's dropped sessions stay parked for the resume grace: room for them.
            &(args.sessions.max(1) * if args.drop_every > 0 { 4 } else { 1 }).to_string(),
        ])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .with_context(|| {
            format!(
                "cannot start {} (build it with cargo build --release -p mambatalk-server)",
                exe.display()
            )
        })?;
    let deadline = Instant::now() + Duration::from_secs(30);
    while tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .is_err()
    {
        if Instant::now() > deadline {
            bail!("server did not start");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    tokio::time::sleep(Duration::from_millis(500)).await;
    Ok((c, format!("ws://127.0.0.1:{port}/v1/stream")))
}

/// One session slot: a single session, or (soak) sessions back to back on new connections
/// until `soak` has passed since `wall0`, every `drop_every`-th cut off halfway.
async fn slot(
    url: String,
    pcm: std::sync::Arc<Vec<f32>>,
    realtime: bool,
    drop_every: u64,
    i: usize,
    soak: Option<Duration>,
    wall0: Instant,
) -> Vec<SessionResult> {
    let delay = Duration::from_millis((i as u64 * 997) % 1000);
    let Some(soak) = soak else {
        return vec![session(url, pcm, realtime, delay, None).await];
    };
    let mut out = Vec::new();
    let mut k = 0u64;
    while wall0.elapsed() < soak {
        k += 1;
        let drop_after =
            (drop_every > 0 && k.is_multiple_of(drop_every)).then_some(pcm.len() / 320 / 2);
        let d = if k == 1 { delay } else { Duration::ZERO };
        let r = session(url.clone(), pcm.clone(), realtime, d, drop_after).await;
        if r.error.is_some() {
            // Refused (e.g. every slot taken by parked sessions): back off.
            tokio::time::sleep(Duration::from_secs(1)).await;
        }
        out.push(r);
    }
    out
}

/// The soak lines: RSS before each minute, after the warm-up and over the last 10 s, from
/// `(seconds, KiB)` samples of a `wall`-second run.
fn soak_report(samples: &[(f64, u64)], wall: f64, warmup: f64, completed: usize, dropped: usize) {
    let mean_over = |a: f64, b: f64| {
        let v: Vec<f64> = samples
            .iter()
            .filter(|(t, _)| (a..b).contains(t))
            .map(|(_, r)| *r as f64 / 1024.0)
            .collect();
        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
    };
    let minutes: Vec<String> = (1..=(wall / 60.0) as usize)
        .filter_map(|m| mean_over(m as f64 * 60.0 - 10.0, m as f64 * 60.0))
        .map(|v| format!("{v:.0}"))
        .collect();
    println!(
        "soak RSS (MiB) over the 10 s before each minute: {}",
        minutes.join(" ")
    );
    let after_warmup = mean_over(warmup, warmup + 10.0);
    let at_end = mean_over(wall - 10.0, wall + 1.0);
    println!(
        "soak {wall:.0} s: {} sessions completed, {dropped} dropped halfway | RSS after {:.0} s warm-up {} MiB, last 10 s {} MiB, drift {}",
        completed,
        warmup,
        after_warmup.map_or("n/a".into(), |v| format!("{v:.0}")),
        at_end.map_or("n/a".into(), |v| format!("{v:.0}")),
        match (after_warmup, at_end) {
            (Some(a), Some(b)) => format!("{:+.1} %", (b - a) / a * 100.0),
            _ => "n/a".into(),
        }
    );
}

/// The load line: sessions sustained, emission latency percentiles, frames lost, the
/// server's CPU (%) and peak RSS (KiB, 0 when unknown).
fn print_summary(results: &[SessionResult], cpu: Option<f64>, peak_kib: u64) {
    let sustained = results.iter().filter(|r| r.ok).count();
    let lost: u64 = results
        .iter()
        .map(|r| r.expected.saturating_sub(r.frames))
        .sum();
    let mut lat: Vec<f64> = results
        .iter()
        .flat_map(|r| r.latencies_ms.iter().copied())
        .collect();
    lat.sort_by(f64::total_cmp);
    println!(
        "sessions {} sustained {} | emission latency p50 {:.0} ms p95 {:.0} ms p99 {:.0} ms | frames {} lost {} | server CPU {} RSS {}",
        results.len(),
        sustained,
        percentile(&lat, 0.5),
        percentile(&lat, 0.95),
        percentile(&lat, 0.99),
        lat.len(),
        lost,
        cpu.map_or("n/a".into(), |c| format!("{c:.0} %")),
        match peak_kib {
            0 => "n/a".into(),
            kib => format!("{:.0} MiB", kib as f64 / 1024.0),
        }
    );
}

#[tokio::main(flavor = "multi_thread", worker_threads = 1)]
async fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let wav = args.wav.clone().unwrap_or_else(|| {
        PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/data/beat2/2_scott_0_1_1.wav"
        ))
    });
    let pcm = std::sync::Arc::new(read_wav(&wav, args.seconds)?);
    let mut child = None;
    let mut url = args.url.clone();
    let mut pid = args.server_pid;
    if args.spawn_server {
        let (c, u) = spawn_server(&args).await?;
        pid = c.id();
        child = Some(c);
        url = u;
    }
    let ticks_per_s = 100.0; // Linux USER_HZ
    let cpu0 = pid.and_then(proc_cpu_ticks);
    let wall0 = Instant::now();
    let peak_rss = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
    // (seconds since the start, RSS KiB) every 250 ms.
    let rss_samples = std::sync::Arc::new(std::sync::Mutex::new(Vec::<(f64, u64)>::new()));
    let sampler = pid.map(|p| {
        let peak = peak_rss.clone();
        let samples = rss_samples.clone();
        tokio::spawn(async move {
            loop {
                if let Some(r) = proc_rss_kib(p) {
                    peak.fetch_max(r, std::sync::atomic::Ordering::Relaxed);
                    if let Ok(mut s) = samples.lock() {
                        s.push((wall0.elapsed().as_secs_f64(), r));
                    }
                }
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
        })
    });
    let soak = args.soak.map(Duration::from_secs_f64);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut http_audio_s = 0.0;
    let http = if args.http_jobs > 0 {
        let audio = read_wav(&wav, args.http_seconds)?;
        http_audio_s = audio.len() as f64 / 16_000.0;
        let body = std::sync::Arc::new(wav_16k(&audio, false));
        let base = url
            .replacen("ws://", "http://", 1)
            .replace("/v1/stream", "/v1/generate");
        let target = format!("{base}?format={}", args.http_format);
        let count = (args.sessions == 0).then_some(args.http_count);
        (0..args.http_jobs)
            .map(|_| tokio::spawn(http_jobs(target.clone(), body.clone(), count, stop.clone())))
            .collect()
    } else {
        Vec::new()
    };
    let tasks: Vec<_> = (0..args.sessions)
        .map(|i| {
            let (url, pcm, realtime, drop_every) =
                (url.clone(), pcm.clone(), args.realtime, args.drop_every);
            tokio::spawn(slot(url, pcm, realtime, drop_every, i, soak, wall0))
        })
        .collect();
    let mut results = Vec::new();
    for t in tasks {
        results.extend(t.await?);
    }
    if args.sessions > 0 {
        // The requests run while the sessions stream (alone, each loop makes `http_count`).
        stop.store(true, std::sync::atomic::Ordering::Release);
    }
    let mut http_times = Vec::new();
    for h in http {
        http_times.extend(h.await??);
    }
    let dropped = results.iter().filter(|r| r.dropped).count();
    results.retain(|r| !r.dropped);
    let wall = wall0.elapsed().as_secs_f64();
    let cpu = match (cpu0, pid.and_then(proc_cpu_ticks)) {
        (Some(a), Some(b)) => Some((b - a) as f64 / ticks_per_s / wall * 100.0),
        _ => None,
    };
    if let Some(s) = sampler {
        s.abort();
    }
    let peak_kib = peak_rss.load(std::sync::atomic::Ordering::Relaxed);
    if !results.is_empty() {
        print_summary(&results, cpu, peak_kib);
    }
    if args.http_jobs > 0 {
        http_times.sort_by(f64::total_cmp);
        println!(
            "http {} jobs of {:.0} s ({}) in {} loops | wall p50 {:.3} s min {:.3} s max {:.3} s | server CPU {}",
            http_times.len(),
            http_audio_s,
            args.http_format,
            args.http_jobs,
            percentile(&http_times, 0.5),
            http_times.first().copied().unwrap_or(f64::NAN),
            http_times.last().copied().unwrap_or(f64::NAN),
            cpu.map_or("n/a".into(), |c| format!("{c:.0} %")),
        );
    }
    if args.soak.is_some() {
        let samples = rss_samples.lock().map(|s| s.clone()).unwrap_or_default();
        soak_report(&samples, wall, args.warmup, results.len(), dropped);
    }
    for (i, r) in results.iter().enumerate().filter(|(_, r)| !r.ok).take(5) {
        println!(
            "  session {i}: {} of {} frames, error {:?}",
            r.frames, r.expected, r.error
        );
    }
    if let Some(mut c) = child {
        let _ = c.start_kill();
        let _ = c.wait().await;
    }
    Ok(())
}
