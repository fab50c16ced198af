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
/// Histogram: wall time of one batched `advance_sessions` call, seconds.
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
/// Summary: wall time of a completed `POST /v1/generate` job (decode + inference + encoding), seconds.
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

/// Installs the process-wide recorder once (later calls share it).
pub fn install() -> MetricsHandle {
    static HANDLE: OnceLock<Option<PrometheusHandle>> = OnceLock::new();
    let handle = HANDLE.get_or_init(|| {
        let builder = PrometheusBuilder::new()
            .set_buckets_for_metric(
                Matcher::Full(STEP_SECONDS.to_owned()),
                &[
                    0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.033, 0.05, 0.1, 0.25, 0.5, 1.0,
                ],
            )
            .and_then(|b| {
                b.set_buckets_for_metric(
                    Matcher::Full(STEP_BATCH.to_owned()),
                    &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0],
                )
            });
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

fn describe() {
    metrics::describe_gauge!(SESSIONS_ACTIVE, "Sessions currently open");
    metrics::describe_counter!(SESSIONS_TOTAL, "Sessions opened");
    metrics::describe_counter!(FRAMES_EMITTED, "Frames sent to clients");
    metrics::describe_histogram!(
        STEP_SECONDS,
        metrics::Unit::Seconds,
        "Wall time of one batched inference call"
    );
    metrics::describe_histogram!(STEP_BATCH, "Sessions advanced per batched inference call");
    metrics::describe_counter!(
        REJECTED,
        "Sessions or requests refused or failed, by reason"
    );
    metrics::describe_gauge!(QUEUE_DEPTH, "Frames waiting in output queues");
    metrics::gauge!(SESSIONS_ACTIVE).set(0.0);
    metrics::counter!(SESSIONS_TOTAL).absolute(0);
    metrics::counter!(FRAMES_EMITTED).absolute(0);
    metrics::gauge!(QUEUE_DEPTH).set(0.0);
}

/// Counts a refusal or failure with its reason (an error code).
pub fn rejected(reason: &'static str) {
    metrics::counter!(REJECTED, "reason" => reason).increment(1);
}

/// Describes the `POST /v1/generate` metrics (called once when the route is built).
pub fn describe_generate() {
    metrics::describe_counter!(GENERATE_REQUESTS, "POST /v1/generate requests, by outcome");
    metrics::describe_gauge!(GENERATE_JOBS, "POST /v1/generate jobs decoding or running");
    metrics::describe_histogram!(
        GENERATE_SECONDS,
        metrics::Unit::Seconds,
        "Wall time of a completed POST /v1/generate job"
    );
    metrics::gauge!(GENERATE_JOBS).increment(0.0);
}
