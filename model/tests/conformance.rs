//! Conformance with the official PyTorch MambaTalk modules: one test per reference fixture
//! in `tests/fixtures/` (see `tests/fixtures/README.md` for provenance and tolerances).
//!
//! Run with `cargo test --release -p mambatalk-model --test conformance`.

use std::path::PathBuf;

use mambatalk_model::fixture::{Fixture, FixtureModule, check};
use mambatalk_model::weights::Weights;

fn fixture_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(format!("{name}.safetensors"))
}

/// Loads fixture `name`, runs `module` on it and asserts every output is within tolerance.
fn conform(name: &str, module: FixtureModule) {
    let fx = Fixture::load(fixture_path(name))
        .unwrap_or_else(|e| panic!("cannot load fixture {name}: {e}"));
    let results = check(module, &fx).unwrap_or_else(|e| panic!("{name}: {e}"));
    let mut report = String::new();
    for r in &results {
        report.push_str(&format!(
            "  {:<60} {:>10.3e} (tol {:.0e}){}\n",
            r.name,
            r.diff,
            r.tolerance,
            if r.passed() { "" } else { "  FAIL" }
        ));
    }
    println!("{name}:\n{report}");
    assert!(
        results.iter().all(|r| r.passed()),
        "{name} is out of tolerance:\n{report}"
    );
}

#[test]
fn mamba_mixer() {
    conform("mamba_mixer", FixtureModule::MambaMixer);
}

#[test]
fn mamba_block() {
    conform("mamba_block", FixtureModule::MambaBlock);
}

#[test]
fn mamba_scan_one_layer() {
    conform("mamba_scan_l1", FixtureModule::MambaScan);
}

#[test]
fn mamba_scan_two_layers() {
    conform("mamba_scan_l2", FixtureModule::MambaScan);
}

#[test]
fn mamba_model_one_layer() {
    conform("mamba_model_l1", FixtureModule::MambaModel);
}

#[test]
fn mamba_model_two_layers() {
    conform("mamba_model_l2", FixtureModule::MambaModel);
}

#[test]
fn wav_encoder_three_channels() {
    conform("wav_encoder_in3", FixtureModule::WavEncoder);
}

#[test]
fn wav_encoder_two_channels() {
    conform("wav_encoder_in2", FixtureModule::WavEncoder);
}

/// The repo copy of this fixture holds no weights: they come from the official-format `.bin`.
#[test]
fn vqvae_face_from_official_format_bin() {
    conform("vqvae_face", FixtureModule::VqVae);
}

#[test]
fn vqvae_upper() {
    conform("vqvae_upper", FixtureModule::VqVae);
}

#[test]
fn vqvae_hands() {
    conform("vqvae_hands", FixtureModule::VqVae);
}

#[test]
fn vqvae_lower_foot() {
    conform("vqvae_lower_foot", FixtureModule::VqVae);
}

#[test]
fn vae_lower_global() {
    conform("vae_lower_global", FixtureModule::Vae);
}

/// The full generator at reduced widths; weights from the official-format `.bin`
/// (`module.`-prefixed keys under `model_state`).
#[test]
fn mambatalk_small_from_official_format_bin() {
    conform("mambatalk_small", FixtureModule::MambaTalk);
}

#[test]
fn rotations() {
    conform("rotations", FixtureModule::Rotations);
}

/// The `.bin` loader strips `module.` and reads `model_state`: every key of the official
/// name listing at small dims is present, and nothing else.
#[test]
fn official_format_bin_keys_match_the_state_dict() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    for name in ["mambatalk_small", "vqvae_face"] {
        let w = Weights::from_pytorch(
            dir.join(format!("{name}_official_format.bin")),
            &candle_core::Device::Cpu,
        )
        .expect("load .bin");
        let sidecar =
            std::fs::read_to_string(dir.join(format!("{name}.json"))).expect("json sidecar");
        let meta: serde_json::Value = serde_json::from_str(&sidecar).expect("parse sidecar");
        let mut expected: Vec<String> = meta["weights"]
            .as_object()
            .expect("weights listing")
            .keys()
            .cloned()
            .collect();
        expected.sort();
        assert_eq!(w.names(), expected, "{name}");
    }
}
