//! The mixer's scalar functions against their reference formulas.

use super::fast_exp;

#[test]
fn softplus_matches_the_reference_formula() {
    for i in -4000..4000 {
        let x = i as f32 * 0.01;
        let reference = if x > 20.0 {
            x as f64
        } else {
            (x as f64).exp().ln_1p()
        };
        let err = (super::softplus(x) as f64 - reference).abs() / reference.max(1e-30);
        assert!(err < 1e-6, "softplus({x}) off by {err:e}");
    }
}

#[test]
fn fast_exp_is_accurate_to_about_an_ulp() {
    let mut worst = 0f64;
    let mut x = -87.0f32;
    while x < 88.0 {
        let exact = (x as f64).exp();
        let rel = ((fast_exp(x) as f64 - exact) / exact).abs();
        worst = worst.max(rel);
        x += 0.0137;
    }
    assert!(worst < 3e-7, "worst relative error {worst:e}");
    assert_eq!(fast_exp(0.0), 1.0);
    assert!(fast_exp(-1e4) >= 0.0 && fast_exp(-1e4) < 1e-37);
}
