//! `mambatalk-server`: parses flags and environment, sets up logging, serves until SIGTERM or
//! ctrl-c, then drains every session (at most `--shutdown-timeout-seconds`) and exits 0.

use anyhow::Context;
use clap::Parser;
use mambatalk_server::config::Cli;

fn main() -> anyhow::Result<()> {
    // Inference runs on dedicated 1-thread workers; keep candle's GEMM single-threaded too.
    for var in ["CANDLE_NUM_THREADS", "RAYON_NUM_THREADS"] {
        if std::env::var_os(var).is_none() {
            // SAFETY: `set_var` races only with other threads reading or writing the
            // environment, and this is the first statement of `main`: no other thread exists.
            unsafe { std::env::set_var(var, "1") };
        }
    }
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| "info,tower_http=info".into()),
        )
        .init();
    let cli = Cli::parse();
    let config = cli.to_config();
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let served = runtime.block_on(async move {
        // Handlers first: a SIGTERM that arrives while the model loads, or just after the
        // server first answers, must start a drain rather than kill the process.
        let shutdown = shutdown_signal()?;
        let listener = tokio::net::TcpListener::bind(cli.bind)
            .await
            .with_context(|| format!("binding {}", cli.bind))?;
        mambatalk_server::serve(listener, config, shutdown)
            .await
            .context("server")?;
        Ok(())
    });
    // A decode still running on the blocking pool must not hold the exit back.
    runtime.shutdown_timeout(std::time::Duration::from_secs(1));
    served
}

/// Installs the SIGTERM and ctrl-c handlers now (signal streams register when created, not
/// when first polled) and returns the future that resolves on either.
fn shutdown_signal() -> anyhow::Result<impl std::future::Future<Output = ()> + Send + 'static> {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        let mut term = signal(SignalKind::terminate()).context("installing the SIGTERM handler")?;
        let mut interrupt =
            signal(SignalKind::interrupt()).context("installing the ctrl-c handler")?;
        Ok(async move {
            tokio::select! {
                _ = term.recv() => {},
                _ = interrupt.recv() => {},
            }
        })
    }
    #[cfg(not(unix))]
    {
        Ok(async {
            let _ = tokio::signal::ctrl_c().await;
        })
    }
}
