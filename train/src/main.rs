//! `mambatalk-train`: trains the `stream` model on a BEAT2-layout dataset (`stage1`, `stage2`,
//! `all`), evaluates a checkpoint on held-out data (`eval`), exports it as the server's model
//! file (`export`) and computes motion-quality figures of a model on WAV clips (`figures`).
//! See `mambatalk-train --help`, `mambatalk-train <command> --help` and the library docs
//! ([`mambatalk_train`]).

use clap::Parser;
use mambatalk_train::{Cli, Command};

fn main() -> anyhow::Result<()> {
    let command = Cli::parse().command;
    if let Some(args) = command.training() {
        if args.workers() > 1 {
            single_threaded_candle();
        }
        keep_freed_memory();
        println!("{}", mambatalk_train::run(&args)?);
        return Ok(());
    }
    match command {
        Command::Eval(args) => println!("{}", mambatalk_train::run_eval(&args)?.markdown()),
        Command::Export(args) => {
            let bytes = mambatalk_train::export(&args)?;
            println!(
                "wrote {} ({:.1} MB) and its config",
                args.to.display(),
                bytes as f64 / 1e6
            );
        }
        Command::Figures(args) => {
            for c in mambatalk_train::figures::run_figures(&args)? {
                println!("{}", serde_json::to_string(&c)?);
            }
        }
        Command::Stage1(_) | Command::Stage2(_) | Command::All(_) => {}
    }
    Ok(())
}

/// Data-parallel workers each run candle on one thread: unless the environment says
/// otherwise, `CANDLE_NUM_THREADS` and `RAYON_NUM_THREADS` (candle's element-wise pool and
/// its matrix products read them) are set to 1 before candle starts a pool.
fn single_threaded_candle() {
    for key in ["CANDLE_NUM_THREADS", "RAYON_NUM_THREADS"] {
        if std::env::var_os(key).is_none() {
            // SAFETY: called at the start of `main`, before this process starts any thread,
            // so nothing reads or writes the environment concurrently.
            unsafe { std::env::set_var(key, "1") };
        }
    }
}

/// A training step allocates and frees the same few hundred megabytes of tensors every time.
/// glibc hands blocks over 128 kB back to the kernel on every free (mmap / munmap, then a page
/// fault per 4 kB on the next use, ~15 % of a step); these settings keep freed memory in the
/// process for reuse instead.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `mallopt` only changes allocator parameters; it is called before any other
    // thread exists, and the values are in the documented ranges (mmap threshold at most
    // 32 MiB on 64-bit, trim threshold any size).
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
