//! The opt-in reduced-precision mode (`nn::set_reduced_precision`, bfloat16 weight products)
//! against the official reference fixtures: every float output within a bound a few times
//! the error measured in docs/BENCHMARKS.md ("Reduced precision"), and every integer output
//! exact (VQ code indices, and the generator's classifier codes as argmax of `cls_*`).
//!
//! The mode is process-wide, so it lives in its own test binary: the exact-f32 conformance
//! tests (`tests/conformance.rs`) never see it. On a CPU without AVX-512 BF16 the mode cannot
//! be switched on and the test says so and checks nothing.

use std::path::PathBuf;

use mambatalk_model::fixture::{Fixture, FixtureModule, check};

/// `(fixture, module, bound on the max abs difference of float outputs)`. Measured maxima
/// (BENCHMARKS): Mamba fixtures 5.7e-4-1.3e-3, WavEncoder 9.2e-4, VQ-VAEs and the VAE
/// 7.6e-3-7.7e-3, the generator 6.5e-3.
const CASES: [(&str, FixtureModule, f64); 9] = [
    ("mamba_mixer", FixtureModule::MambaMixer, 4e-3),
    ("mamba_block", FixtureModule::MambaBlock, 4e-3),
    ("mamba_scan_l2", FixtureModule::MambaScan, 4e-3),
    ("mamba_model_l2", FixtureModule::MambaModel, 4e-3),
    ("wav_encoder_in3", FixtureModule::WavEncoder, 4e-3),
    ("vqvae_upper", FixtureModule::VqVae, 2.5e-2),
    ("vqvae_face", FixtureModule::VqVae, 2.5e-2),
    ("vae_lower_global", FixtureModule::Vae, 2.5e-2),
    ("mambatalk_small", FixtureModule::MambaTalk, 2.5e-2),
];

#[test]
fn bf16_mode_stays_close_to_the_official_fixtures_and_keeps_every_code() {
    if !mambatalk_model::nn::set_reduced_precision(true) {
        eprintln!("this CPU has no AVX-512 BF16: the reduced-precision mode is not checked");
        return;
    }
    let mut report = String::new();
    let mut bad = 0;
    for (name, module, bound) in CASES {
        let path = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/fixtures")
            .join(format!("{name}.safetensors"));
        let fx = Fixture::load(&path).unwrap_or_else(|e| panic!("cannot load {name}: {e}"));
        let results = check(module, &fx).unwrap_or_else(|e| panic!("{name}: {e}"));
        let mut worst = 0f64;
        for r in &results {
            // Integer outputs (code indices, argmax codes) have tolerance 0 and count the
            // elements that differ; the VQ perplexity is relative.
            let ok = if r.tolerance == 0.0 {
                r.diff == 0.0
            } else if r.relative {
                r.diff <= 1e-2
            } else {
                worst = worst.max(r.diff);
                r.diff <= bound
            };
            if !ok {
                bad += 1;
                report.push_str(&format!("  {name}: {} = {:.3e} FAILS\n", r.name, r.diff));
            }
        }
        report.push_str(&format!(
            "  {name}: worst float output {worst:.3e} (bound {bound:.1e})\n"
        ));
    }
    mambatalk_model::nn::set_reduced_precision(false);
    println!("{report}");
    assert_eq!(bad, 0, "the bf16 mode is out of its bounds:\n{report}");
}
