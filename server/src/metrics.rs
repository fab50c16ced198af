//! Prometheus metrics: one process-wide recorder, rendered by `GET /metrics`.

use std::sync::OnceLock;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

/// Gauge: sessions currently open.
pub const SESSIONS_ACTIVE: &str = "mambatalk_sessions_active";
/// Counter: sessions opened since start.
pub const SESSIONS_TOTAL: &str = "mambatalk_sessions_total";
/// Counter: sessions parked after their connection dropped (waiting for a resume).
pub const SESSIONS_PARKED: &str = "mambatalk_sessions_parked_total";
/// Counter: sessions resumed on a new connection.
pub const SESSIONS_RESUMED: &str = "mambatalk_sessions_resumed_total";
/// Counter: frames sent to clients.
pub const FRAMES_EMITTED: &str = "mambatalk_frames_emitted_total";
/// Histogram: wall time of one batched `advance_sessions` call (live sessions), seconds.
pub const STEP_SECONDS: &str = "mambatalk_step_seconds";
/// Histogram: sessions advanced per batched call.
pub const STEP_BATCH: &str = "mambatalk_step_batch_sessions";
/// Counter (label `reason`): sessions or requests refused or failed, by error code.
pub const REJECTED: &str = "mambatalk_rejected_total";
/// Gauge: frames waiting in output queues, over all sessions.
pub const QUEUE_DEPTH: &str = "mambatalk_output_queue_frames";
/// Counter (label `outcome`: `ok`, `cancelled` or an error code): `POST /v1/generate` requests.
pub const GENERATE_REQUESTS: &str = "mambatalk_generate_requests_total";
/// Gauge: `POST /v1/generate` jobs decoding or running.
pub const GENERATE_JOBS: &str = "mambatalk_generate_jobs_active";
/// Histogram: wall time of a completed `POST /v1/generate` job (decode + inference + encoding), seconds.
pub const GENERATE_SECONDS: &str = "mambatalk_generate_seconds";

/// Renders the metrics text (a no-op renderer if another recorder was installed first).
#[derive(Clone)]
pub struct MetricsHandle(Option<PrometheusHandle>);

impl MetricsHandle {
    /// The Prometheus text exposition.
    pub fn render(&self) -> String {
        self.0
            .as_ref()
            .map_or_else(String::new, PrometheusHandle::render)
    }
}

/// Bucket upper bounds (seconds) of [`STEP_SECONDS`].
const STEP_BUCKETS: [f64; 12] = [
    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.033, 0.05, 0.1, 0.25, 0.5, 1.0,
];
/// Bucket upper bounds (sessions) of [`STEP_BATCH`].
const BATCH_BUCKETS: [f64; 7] = [1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0];
/// Bucket upper bounds (seconds) of [`GENERATE_SECONDS`].
const GENERATE_BUCKETS: [f64; 10] = [0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 25.0, 60.0, 120.0];

/// Installs the process-wide recorder once (later calls share it). Every series the server
/// has is described (`# HELP`) and present from the start at zero, labelled ones for every
/// reason and outcome the server can count; all distributions are cumulative histograms
/// (nothing is windowed).
pub fn install() -> MetricsHandle {
    static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();
    let handle = HANDLE.get_or_init(|| {
        let bucket = |b: PrometheusBuilder, name: &str, buckets: &[f64]| {
            b.set_buckets_for_metric(Matcher::Full(name.to_owned()), buckets)
        };
        let builder = bucket(PrometheusBuilder::new(), STEP_SECONDS, &STEP_BUCKETS)
            .and_then(|b| bucket(b, STEP_BATCH, &BATCH_BUCKETS))
            .and_then(|b| bucket(b, GENERATE_SECONDS, &GENERATE_BUCKETS));
        match builder.and_then(PrometheusBuilder::install_recorder) {
            Ok(h) => {
                describe();
                Some(h)
            }
            Err(e) => {
                tracing::warn!("metrics recorder not installed: {e}");
                None
            }
        }
    });
    MetricsHandle(handle.clone())
}

/// Every reason [`REJECTED`] counts: the websocket error codes and the HTTP ones.
fn reasons() -> impl Iterator<Item = &'static str> {
    mambatalk_protocol::ErrorCode::ALL
        .iter()
        .map(|c| c.as_str())
        .chain(crate::error::ApiError::CODES)
}

fn describe() {
    use metrics::Unit;
    metrics::describe_gauge!(SESSIONS_ACTIVE, "Sessions currently open");
    metrics::describe_counter!(SESSIONS_TOTAL, "Sessions opened");
    metrics::describe_counter!(
        SESSIONS_PARKED,
        "Sessions parked after their connection dropped, waiting for a resume"
    );
    metrics::describe_counter!(SESSIONS_RESUMED, "Sessions resumed on a new connection");
    metrics::describe_counter!(FRAMES_EMITTED, "Frames sent to clients");
    metrics::describe_histogram!(
        STEP_SECONDS,
        Unit::Seconds,
        "Wall time of one batched inference call"
    );
    metrics::describe_histogram!(STEP_BATCH, "Sessions advanced per batched inference call");
    metrics::describe_counter!(
        REJECTED,
        "Sessions or requests refused or failed, by reason (an error code)"
    );
    metrics::describe_gauge!(QUEUE_DEPTH, "Frames waiting in output queues");
    metrics::describe_counter!(
        GENERATE_REQUESTS,
        "POST /v1/generate requests, by outcome (ok, cancelled or an error code)"
    );
    metrics::describe_gauge!(GENERATE_JOBS, "POST /v1/generate jobs decoding or running");
    metrics::describe_histogram!(
        GENERATE_SECONDS,
        Unit::Seconds,
        "Wall time of a completed POST /v1/generate job (decode, inference, encoding)"
    );
    // Every series exists from the start, so rates and alerts see zeros, not gaps.
    for gauge in [SESSIONS_ACTIVE, QUEUE_DEPTH, GENERATE_JOBS] {
        metrics::gauge!(gauge).set(0.0);
    }
    for counter in [
        SESSIONS_TOTAL,
        SESSIONS_PARKED,
        SESSIONS_RESUMED,
        FRAMES_EMITTED,
    ] {
        metrics::counter!(counter).absolute(0);
    }
    for histogram in [STEP_SECONDS, STEP_BATCH, GENERATE_SECONDS] {
        // Registering the handle is enough: an empty histogram renders its zero buckets.
        let _ = metrics::histogram!(histogram);
    }
    for reason in reasons() {
        metrics::counter!(REJECTED, "reason" => reason).absolute(0);
    }
    // `slow_consumer`: a streamed (NDJSON) response whose client stopped reading.
    let outcomes = ["ok", "cancelled", "slow_consumer"];
    for outcome in outcomes.into_iter().chain(crate::error::ApiError::CODES) {
        metrics::counter!(GENERATE_REQUESTS, "outcome" => outcome).absolute(0);
    }
}

/// Counts a refusal or failure with its reason (an error code).
pub fn rejected(reason: &'static str) {
    metrics::counter!(REJECTED, "reason" => reason).increment(1);
}
