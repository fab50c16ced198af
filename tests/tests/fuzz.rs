//! A short run of the decoder fuzz harness (`mambatalk_tests::fuzz`) in CI: every target, a
//! few thousand mutated inputs each, no panic. The long runs are recorded in
//! docs/BENCHMARKS.md (`cargo run --release -p mambatalk-tests --bin fuzz`).

use std::time::Duration;

use mambatalk_tests::fuzz::{mutated, run_target, targets};
use rand::SeedableRng;
use rand::rngs::SmallRng;

#[test]
fn no_decoder_panics_on_mutated_inputs() {
    for t in targets() {
        assert!(!t.seeds.is_empty(), "{} has no seeds", t.name);
        let executions = if t.name == "audio_file" {
            3_000
        } else {
            20_000
        };
        let r = run_target(&t, 20261218, executions, Duration::from_secs(60));
        assert!(r.executions >= t.seeds.len() as u64, "{}: {r:?}", t.name);
        assert_eq!(
            r.panics, 0,
            "{}: first panicking input {:02x?}",
            t.name, r.first_panic
        );
    }
}

#[test]
fn the_harness_catches_a_panic_and_mutates_reproducibly() {
    fn panics_on_x(bytes: &[u8]) -> bool {
        assert!(!bytes.contains(&b'x'), "found an x");
        true
    }
    let target = mambatalk_tests::fuzz::Target {
        name: "panics_on_x",
        seeds: vec![b"abc".to_vec(), b"xyz".to_vec()],
        run: panics_on_x,
        json: false,
    };
    std::panic::set_hook(Box::new(|_| {}));
    let r = run_target(&target, 3, 200, Duration::from_secs(10));
    let _ = std::panic::take_hook();
    assert_eq!(r.executions, 200);
    assert!(r.panics >= 1 && r.first_panic.as_deref().is_some_and(|i| i.contains(&b'x')));
    let seeds = vec![b"{\"a\":1}".to_vec()];
    let a: Vec<Vec<u8>> = {
        let mut rng = SmallRng::seed_from_u64(9);
        (0..50).map(|_| mutated(&seeds, &mut rng)).collect()
    };
    let b: Vec<Vec<u8>> = {
        let mut rng = SmallRng::seed_from_u64(9);
        (0..50).map(|_| mutated(&seeds, &mut rng)).collect()
    };
    assert_eq!(a, b);
    assert!(a.iter().any(|m| m != &seeds[0]));
}
