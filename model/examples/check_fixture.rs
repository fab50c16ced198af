//! Checks our candle modules against a reference fixture of the official PyTorch code.
//!
//! ```text
//! cargo run --release -p mambatalk-model --example check_fixture -- \
//!     --module mamba_mixer --fixture path/to/mamba_mixer.safetensors
//! ```
//!
//! The fixture is `weights.*` / `input.*` / `output.*` tensors with a JSON sidecar holding
//! the module's `config` (any seed, any dimensions). Prints the max abs difference of every
//! output tensor and exits non-zero when one exceeds its tolerance. `--bf16` runs the module
//! in the reduced-precision mode (`nn::set_reduced_precision`) to measure its error.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;
use mambatalk_model::fixture::{Fixture, FixtureModule, check};

#[derive(Parser, Debug)]
#[command(about = "Compare a mambatalk-model module with an official-reference fixture")]
struct Args {
    /// mamba_mixer | mamba_block | mamba_scan | mamba_model | wav_encoder | vqvae | vae | mambatalk | rotations
    #[arg(long)]
    module: String,
    /// The fixture's .safetensors file (its .json sidecar must sit beside it).
    #[arg(long)]
    fixture: PathBuf,
    /// Run in the opt-in reduced-precision mode (bfloat16 weight products; lossy, so the
    /// f32 tolerances are expected to fail: this measures by how much).
    #[arg(long)]
    bf16: bool,
}

fn main() -> anyhow::Result<ExitCode> {
    let args = Args::parse();
    if args.bf16 && !mambatalk_model::nn::set_reduced_precision(true) {
        anyhow::bail!("this CPU has no AVX-512 BF16: the reduced-precision mode is unavailable");
    }
    let module: FixtureModule = args.module.parse()?;
    let fixture = Fixture::load(&args.fixture)?;
    let results = check(module, &fixture)?;
    let mut failed = 0;
    for r in &results {
        let verdict = if r.passed() { "ok" } else { "FAIL" };
        let kind = if r.relative { "rel" } else { "abs" };
        println!(
            "{verdict:>4}  {:<62} {kind} {:>10.3e}  tol {:.0e}",
            r.name, r.diff, r.tolerance
        );
        failed += usize::from(!r.passed());
    }
    println!(
        "{} of {} outputs within tolerance",
        results.len() - failed,
        results.len()
    );
    Ok(if failed == 0 {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}
