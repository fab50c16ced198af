//! `fuzz`: runs the decoder fuzz harness (`mambatalk_tests::fuzz`) and prints a Markdown
//! table of executions and panics per target (docs/BENCHMARKS.md keeps a long run's table).
//!
//! `cargo run --release -p mambatalk-tests --bin fuzz -- --executions 2000000 --seconds 600`

use std::time::Duration;

use clap::Parser;
use mambatalk_tests::fuzz::{run_target, targets};

#[derive(Parser)]
#[command(about = "Fuzzes every decoder a client reaches; exits non-zero on any panic")]
struct Args {
    /// Executions per target.
    #[arg(long, default_value_t = 100_000)]
    executions: u64,
    /// Time budget per target (s).
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Seed of the mutations.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Only the targets whose name contains this.
    #[arg(long)]
    only: Option<String>,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    // Panics are the finding, counted per target: keep the output to the table.
    std::panic::set_hook(Box::new(|_| {}));
    println!("| target | executions | accepted | panics | seconds | executions/s |");
    println!("| --- | --- | --- | --- | --- | --- |");
    let (mut total, mut panics) = (0u64, 0u64);
    for t in targets() {
        if args
            .only
            .as_ref()
            .is_some_and(|o| !t.name.contains(o.as_str()))
        {
            continue;
        }
        let r = run_target(
            &t,
            args.seed,
            args.executions,
            Duration::from_secs_f64(args.seconds),
        );
        println!(
            "| {} | {} | {:.1} % | {} | {:.1} | {:.0} |",
            r.name,
            r.executions,
            100.0 * r.accepted as f64 / r.executions.max(1) as f64,
            r.panics,
            r.seconds,
            r.executions as f64 / r.seconds.max(1e-9)
        );
        if let Some(input) = &r.first_panic {
            eprintln!("{}: first panicking input: {:02x?}", r.name, input);
        }
        total += r.executions;
        panics += r.panics;
    }
    println!("\n{total} executions, {panics} panics (seed {})", args.seed);
    if panics > 0 {
        anyhow::bail!("{panics} panics");
    }
    Ok(())
}
