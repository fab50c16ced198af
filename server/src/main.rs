//! `mambatalk-server`: parses flags and environment, sets up logging, serves until SIGTERM or
//! ctrl-c, then drains every session and exits 0.

use anyhow::Context;
use clap::Parser;
use mambatalk_server::config::Cli;

fn main() -> anyhow::Result<()> {
    // Inference runs on dedicated 1-thread workers; keep candle's GEMM single-threaded too.
    // SAFETY: no other thread exists yet.
    for var in ["CANDLE_NUM_THREADS", "RAYON_NUM_THREADS"] {
        if std::env::var_os(var).is_none() {
            unsafe { std::env::set_var(var, "1") };
        }
    }
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info,tower_http=info".into()))
        .init();
    let cli = Cli::parse();
    let config = cli.to_config();
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build().context("tokio runtime")?;
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(cli.bind).await.with_context(|| format!("binding {}", cli.bind))?;
        mambatalk_server::serve(listener, config, shutdown_signal()).await.context("server")?;
        Ok(())
    })
}

/// Resolves on ctrl-c or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {},
        () = term => {},
    }
}
