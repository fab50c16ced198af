//! Accepting and serving connections (PROTOCOL §10 "HTTP connections"): the accept loop,
//! HTTP/1.1 connections served by hyper with a header-read timeout (which is also the
//! keep-alive idle timeout), the connection cap and its small overflow that still answers
//! `/health` and `/ready`, and the bounded drain after the shutdown signal.
//!
//! * A connection must deliver each complete request head within `header_timeout`, counted
//!   from its opening and, on a kept-alive connection, from the end of the previous response;
//!   otherwise it is closed.
//! * At most `max_connections` connections are served normally; a websocket keeps its
//!   connection's slot for its whole life. [`OVERFLOW_CONNECTIONS`] more are accepted and
//!   answered once each (with a short header timeout): `/health` and `/ready` as usual,
//!   anything else `503 too_many_connections`. Connections beyond those are closed at once.
//! * On the shutdown signal ([`Server::drain`]) the server keeps accepting (so `/ready`
//!   answers 503 rather than refusing connections) but every connection answers at most one
//!   more request; idle kept-alive connections close at once. After `shutdown_timeout` every
//!   connection and session still open is dropped.

use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use axum::extract::Request;
use axum::routing::get;
use hyper::body::Incoming;
use hyper::server::conn::http1;
use hyper_util::rt::{TokioIo, TokioTimer};
use hyper_util::service::TowerToHyperService;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;
use tower::ServiceExt;
use tracing::{debug, info, warn};

use crate::AppState;
use crate::error::ApiError;
use crate::http::health;
use crate::metrics as m;

/// Connections accepted beyond `max_connections`, each answered once (`/health`, `/ready`,
/// else `too_many_connections`).
pub const OVERFLOW_CONNECTIONS: usize = 64;
/// Header-read timeout of an overflow connection (at most; the configured one if shorter).
pub const OVERFLOW_HEADER_TIMEOUT: Duration = Duration::from_secs(2);
/// How long the connections and sessions dropped at the drain deadline get to wind down.
const ABORT_GRACE: Duration = Duration::from_secs(1);

/// A connection's slot of `max_connections`, shared by the requests of the connection (an
/// upgraded websocket session keeps a clone for its whole life), and a handle that closes
/// the connection.
#[derive(Clone)]
pub struct ConnectionSlot {
    _permit: Arc<OwnedSemaphorePermit>,
    close: CancellationToken,
}

impl ConnectionSlot {
    /// Drops the connection now (an HTTP connection; an upgraded one is not affected).
    pub fn close(&self) {
        self.close.cancel();
    }
}

/// The accepting side of a running server (cheap to clone).
#[derive(Clone)]
pub(crate) struct Server {
    listener: Arc<TcpListener>,
    app: Router,
    overflow_app: Router,
    header_timeout: Duration,
    slots: Arc<Semaphore>,
    overflow: Arc<Semaphore>,
    /// Cancelled when the drain starts.
    draining: CancellationToken,
    /// Cancelled at the drain deadline: everything still open is dropped.
    abort: CancellationToken,
    /// Every connection task.
    connections: TaskTracker,
}

impl Server {
    /// The server of `state` on `listener`, serving `app`.
    pub(crate) fn new(listener: TcpListener, app: Router, state: &AppState) -> Self {
        Server {
            listener: Arc::new(listener),
            app,
            overflow_app: overflow_router(state.clone()),
            header_timeout: state.config.header_timeout,
            slots: Arc::new(Semaphore::new(state.config.max_connections.max(1))),
            overflow: Arc::new(Semaphore::new(OVERFLOW_CONNECTIONS)),
            draining: state.shutdown.clone(),
            abort: state.abort.clone(),
            connections: TaskTracker::new(),
        }
    }

    /// The address the server listens on.
    pub(crate) fn local_addr(&self) -> Option<std::net::SocketAddr> {
        self.listener.local_addr().ok()
    }

    /// Accepts connections until `stop` is cancelled.
    pub(crate) async fn accept_loop(self, stop: CancellationToken) {
        loop {
            let accepted = tokio::select! {
                _ = stop.cancelled() => return,
                accepted = self.listener.accept() => accepted,
            };
            let tcp = match accepted {
                Ok((tcp, _)) => tcp,
                Err(e) if is_connection_error(&e) => continue,
                Err(e) => {
                    // Out of file descriptors or memory: wait for some to be released.
                    warn!("accept failed: {e}");
                    tokio::select! {
                        _ = stop.cancelled() => return,
                        _ = tokio::time::sleep(Duration::from_millis(50)) => continue,
                    }
                }
            };
            // Frames are small and latency-sensitive: no Nagle.
            let _ = tcp.set_nodelay(true);
            if let Ok(permit) = self.slots.clone().try_acquire_owned() {
                self.spawn(tcp, permit, false);
            } else if let Ok(permit) = self.overflow.clone().try_acquire_owned() {
                self.spawn(tcp, permit, true);
            } else {
                m::rejected("too_many_connections");
                debug!("connection closed at once: every slot and overflow slot is taken");
            }
        }
    }

    /// Serves one connection in its own task.
    fn spawn(&self, tcp: TcpStream, permit: OwnedSemaphorePermit, overflow: bool) {
        let during_drain = self.draining.is_cancelled();
        let mut builder = http1::Builder::new();
        builder
            .timer(TokioTimer::new())
            .keep_alive(!overflow && !during_drain)
            // A client may shut its write side after its body and still read the answer
            // (e.g. `incomplete_body` for a body shorter than it declared).
            .half_close(true)
            .header_read_timeout(if overflow {
                self.header_timeout.min(OVERFLOW_HEADER_TIMEOUT)
            } else {
                self.header_timeout
            });
        let close = CancellationToken::new();
        let slot = ConnectionSlot {
            _permit: Arc::new(permit),
            close: close.clone(),
        };
        let app = if overflow {
            self.overflow_app.clone()
        } else {
            self.app.clone()
        };
        let service = TowerToHyperService::new(app.map_request(move |mut r: Request<Incoming>| {
            r.extensions_mut().insert(slot.clone());
            r
        }));
        let draining = self.draining.clone();
        let abort = self.abort.clone();
        self.connections.spawn(async move {
            let conn = builder
                .serve_connection(TokioIo::new(tcp), service)
                .with_upgrades();
            let mut conn = std::pin::pin!(conn);
            // A connection opened before the drain finishes its request, then closes (an idle
            // one at once); one opened during the drain already has keep-alive off.
            let drain_starts = async {
                if during_drain {
                    std::future::pending::<()>().await;
                }
                draining.cancelled().await;
            };
            tokio::select! {
                _ = conn.as_mut() => return,
                _ = abort.cancelled() => return,
                _ = close.cancelled() => return,
                _ = drain_starts => conn.as_mut().graceful_shutdown(),
            }
            tokio::select! {
                _ = conn.as_mut() => {},
                _ = abort.cancelled() => {},
                _ = close.cancelled() => {},
            }
        });
    }

    /// The drain: waits for every connection and every websocket session (`sessions`) to
    /// finish, at most `bound`; then drops whatever is still open. The shutdown token must
    /// already be cancelled.
    pub(crate) async fn drain(&self, sessions: &TaskTracker, bound: Duration) {
        self.connections.close();
        sessions.close();
        let connections = self.connections.clone();
        let all = async {
            connections.wait().await;
            sessions.wait().await;
        };
        if tokio::time::timeout(bound, all).await.is_err() {
            warn!(
                seconds = bound.as_secs_f64(),
                connections = self.connections.len(),
                sessions = sessions.len(),
                "drain deadline: dropping what is still open"
            );
            self.abort.cancel();
            let all = async {
                self.connections.wait().await;
                sessions.wait().await;
            };
            let _ = tokio::time::timeout(ABORT_GRACE, all).await;
        } else {
            info!("drained");
        }
    }
}

/// The router of an overflow connection: `/health`, `/ready`, else `too_many_connections`.
fn overflow_router(state: AppState) -> Router {
    Router::new()
        .route("/health", get(health::health))
        .route("/ready", get(health::ready))
        .fallback(|| async {
            m::rejected("too_many_connections");
            ApiError::TooManyConnections(
                "the server's connection cap is reached; only /health and /ready are answered"
                    .into(),
            )
        })
        .with_state(state)
}

/// Errors of one connection (not of the listener): accept the next one at once.
fn is_connection_error(e: &std::io::Error) -> bool {
    use std::io::ErrorKind;
    matches!(
        e.kind(),
        ErrorKind::ConnectionRefused | ErrorKind::ConnectionAborted | ErrorKind::ConnectionReset
    )
}
