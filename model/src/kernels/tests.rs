//! The kernels against an f64 reference, and the few-row kernels against each other.

use super::small::{self, Isa};
use super::{Gemm, MatMul, kv, matmul_weight, sgemm_scaled};

/// `dst (+)= scale * lhs * rhs` in f64, as the reference.
#[allow(clippy::too_many_arguments)]
fn naive(
    m: usize,
    n: usize,
    k: usize,
    lhs: &[f32],
    lhs_rs: usize,
    rhs: &[f32],
    rhs_rs: usize,
    dst: &mut [f32],
    dst_rs: usize,
    accumulate: bool,
    scale: f32,
) {
    for i in 0..m {
        for j in 0..n {
            let s: f64 = (0..k)
                .map(|kk| lhs[i * lhs_rs + kk] as f64 * rhs[kk * rhs_rs + j] as f64)
                .sum();
            let d = &mut dst[i * dst_rs + j];
            *d = if accumulate {
                *d + (scale as f64 * s) as f32
            } else {
                (scale as f64 * s) as f32
            };
        }
    }
}

/// A weight exactly representable in f16 runs through the f16 copy and gives the same
/// bits as the f32 kernel, with every kernel this CPU runs; one that is not representable
/// gets no f16 copy.
#[test]
fn f16_weights_give_the_f32_results_bit_for_bit() {
    for &(m, n, k) in &[
        (1, 7, 5),
        (5, 61, 96),
        (8, 128, 128),
        (13, 384, 128),
        (48, 40, 256),
        (3, 106, 17),
    ] {
        let w: Vec<f32> = values(k * n, 9)
            .iter()
            .map(|&v| half::f16::from_f32(v).to_f32())
            .collect();
        let Some(hw) = small::HalfWeight::exact(&w, k, n) else {
            assert!(
                !small_kernel_available(),
                "an f16-exact weight got no f16 copy"
            );
            return;
        };
        let lhs = values(m * k, 4);
        for isa in Isa::available().into_iter().filter(|i| m <= i.max_rows()) {
            for accumulate in [false, true] {
                let init = values(m * n, 5);
                let (mut a, mut b) = (init.clone(), init.clone());
                let g = Gemm {
                    m,
                    n,
                    k,
                    dst: b.as_mut_ptr(),
                    dst_rs: n,
                    lhs: lhs.as_ptr(),
                    lhs_rs: k,
                    rhs: w.as_ptr(),
                    rhs_rs: n as isize,
                    rhs_cs: 1,
                    accumulate,
                };
                // SAFETY: lhs is m x k, the outputs m x n, w k x n, all row-major; `isa` is available.
                unsafe {
                    assert!(small::run_half_with(
                        isa,
                        m,
                        lhs.as_ptr(),
                        k,
                        &hw,
                        a.as_mut_ptr(),
                        n,
                        accumulate
                    ));
                    assert!(small::try_run_with(isa, &g, 1.0));
                }
                assert_eq!(a, b, "{isa:?} {m}x{n}x{k} accumulate={accumulate}");
            }
        }
    }
    let mut w = vec![0.5f32; 16];
    w[3] = 0.1; // not an f16 value
    assert!(small::HalfWeight::exact(&w, 4, 4).is_none());
}

/// The largest absolute difference of two tensors of one shape (the custom ops' tests).
#[allow(clippy::unwrap_used)]
pub(super) fn max_diff(a: &candle_core::Tensor, b: &candle_core::Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn small_kernel_available() -> bool {
    Isa::best().is_some()
}

fn values(len: usize, seed: u32) -> Vec<f32> {
    (0..len)
        .map(|i| {
            (((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 8) % 1000) as f32 / 500.0
                - 1.0
        })
        .collect()
}

/// Few-row products (the streaming path, any tile remainder, padded strides) and taller
/// ones (gemm) both match the reference, through the default dispatch and through every
/// few-row kernel this CPU runs; a row's result does not depend on the row count.
#[test]
fn products_of_every_shape_match_the_reference() {
    let kernels: Vec<Option<Isa>> = std::iter::once(None)
        .chain(Isa::available().into_iter().map(Some))
        .collect();
    for &(m, n, k) in &[
        (1, 1, 1),
        (1, 61, 7),
        (3, 16, 128),
        (5, 106, 9),
        (8, 48, 64),
        (9, 100, 33),
        (17, 384, 128),
        (48, 40, 256),
        (49, 130, 20),
        (64, 512, 128),
    ] {
        for accumulate in [false, true] {
            for &isa in &kernels {
                if isa.is_some_and(|i| m > i.max_rows()) {
                    continue;
                }
                let (lhs_rs, rhs_rs, dst_rs) = (k + 3, n + 5, n + 2);
                let lhs = values(m * lhs_rs, 1);
                let rhs = values(k * rhs_rs, 2);
                let init = values(m * dst_rs, 3);
                let (mut got, mut want) = (init.clone(), init.clone());
                let scale = 0.75;
                let g = Gemm {
                    m,
                    n,
                    k,
                    dst: got.as_mut_ptr(),
                    dst_rs,
                    lhs: lhs.as_ptr(),
                    lhs_rs,
                    rhs: rhs.as_ptr(),
                    rhs_rs: rhs_rs as isize,
                    rhs_cs: 1,
                    accumulate,
                };
                let product = |g: &Gemm| {
                    // SAFETY: every buffer holds the rows and strides described; `isa` is available.
                    unsafe {
                        match isa {
                            None => sgemm_scaled(g, scale).expect("product"),
                            Some(isa) => assert!(
                                small::try_run_with(isa, g, scale),
                                "{isa:?} refused {m}x{n}x{k}"
                            ),
                        }
                    }
                };
                product(&g);
                naive(
                    m, n, k, &lhs, lhs_rs, &rhs, rhs_rs, &mut want, dst_rs, accumulate, scale,
                );
                for i in 0..m {
                    for j in 0..dst_rs {
                        let (a, b) = (got[i * dst_rs + j], want[i * dst_rs + j]);
                        if j >= n {
                            assert_eq!(
                                a,
                                init[i * dst_rs + j],
                                "{isa:?}: padding column {j} of row {i} was written ({m}x{n}x{k})"
                            );
                        } else {
                            assert!(
                                (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                                "{isa:?} {m}x{n}x{k} acc={accumulate}: [{i},{j}] {a} vs {b}"
                            );
                        }
                    }
                }
                // Row 0 alone equals row 0 of the batch, bit for bit (the few-row kernels).
                if isa.map_or(m <= small::max_rows(), |i| m <= i.max_rows()) {
                    let mut one = init[..dst_rs].to_vec();
                    product(&Gemm {
                        m: 1,
                        dst: one.as_mut_ptr(),
                        ..g
                    });
                    assert_eq!(
                        &one[..n],
                        &got[..n],
                        "{isa:?} {m}x{n}x{k}: a row alone differs from the same row in a batch"
                    );
                }
            }
        }
    }
}

/// A product of a layer's f16-exact weight with more rows than the few-row kernel takes (a
/// worker's batch of many live sessions) runs in blocks through it: every row comes out
/// bit for bit as it does alone, and matches the reference.
#[test]
fn tall_weight_products_run_in_blocks_row_for_row() {
    let (n, k) = (72, 96);
    let w: Vec<f32> = values(k * n, 3)
        .iter()
        .map(|&v| half::f16::from_f32(v).to_f32())
        .collect();
    let max = small::max_rows();
    for m in [max + 1, 2 * max + 7, 4 * max] {
        let lhs = values(m * k, 8);
        let half = super::WeightCopies::default();
        let mut all = vec![0f32; m * n];
        fn product<'a>(
            lhs: &'a [f32],
            w: &'a [f32],
            dst: &'a mut [f32],
            (m, n, k): (usize, usize, usize),
        ) -> MatMul<'a> {
            MatMul {
                m,
                n,
                k,
                dst,
                dst_rs: n,
                lhs,
                lhs_rs: k,
                rhs: w,
                rhs_rs: n,
                rhs_cs: 1,
                accumulate: false,
            }
        }
        matmul_weight(product(&lhs, &w, &mut all, (m, n, k)), &half).expect("blocked product");
        let mut reference = vec![0f32; m * n];
        naive(m, n, k, &lhs, k, &w, n, &mut reference, n, false, 1.0);
        for r in 0..m {
            let mut one = vec![0f32; n];
            matmul_weight(
                product(&lhs[r * k..(r + 1) * k], &w, &mut one, (1, n, k)),
                &half,
            )
            .expect("one row");
            if max > 0 {
                assert_eq!(&all[r * n..(r + 1) * n], &one[..], "row {r} of {m}");
            }
            for (a, b) in all[r * n..(r + 1) * n]
                .iter()
                .zip(&reference[r * n..(r + 1) * n])
            {
                assert!((a - b).abs() < 1e-4, "row {r} of {m}: {a} vs {b}");
            }
        }
    }
}

/// The bfloat16 kernel of the reduced-precision mode against the f64 reference, within
/// bfloat16 rounding of both operands, for shapes with every remainder (rows past a
/// multiple of 12, columns past a multiple of 32, an odd `k`, a `k` past a multiple of 32),
/// several chunks of rows (long sums make short chunks), strided and transposed weights,
/// `accumulate` and `scale`; and the same bits when the product is split by rows or by
/// column panels (as between threads). (The mode itself is process-wide and is not switched
/// on here, so the other tests of this binary are unaffected.)
#[test]
fn bf16_products_match_the_reference_within_rounding() {
    if !super::bf16::available() {
        return;
    }
    for &(m, n, k) in &[
        (1, 32, 128),
        (7, 45, 129),
        (13, 64, 256),
        (64, 100, 300),
        (200, 70, 301),
        (50, 96, 3001),
    ] {
        let lhs = values(m * k, 2);
        let init = values(m * n, 6);
        for transposed in [false, true] {
            // rhs element (kk, j) at rhs[kk * rs + j * cs].
            let (rs, cs) = if transposed { (1, k) } else { (n, 1) };
            let rhs = values(k * n, 7);
            let w = super::bf16::Bf16Weight::pack(&rhs, k, n, rs, cs);
            for accumulate in [false, true] {
                let mut dst = init.clone();
                let g = Gemm {
                    m,
                    n,
                    k,
                    dst: dst.as_mut_ptr(),
                    dst_rs: n,
                    lhs: lhs.as_ptr(),
                    lhs_rs: k,
                    rhs: rhs.as_ptr(),
                    rhs_rs: rs as isize,
                    rhs_cs: cs as isize,
                    accumulate,
                };
                let panels = super::bf16::panels(n);
                // SAFETY: lhs is m x k, dst m x n, rhs k x n with the strides given; the CPU
                // has the kernel (checked above); `w` is rhs packed.
                unsafe { super::bf16::run(&g, &w, 0.5, 0..m, 0..panels) };
                for split in ["rows", "panels"] {
                    let mut parts = init.clone();
                    let g = Gemm {
                        dst: parts.as_mut_ptr(),
                        ..g
                    };
                    // SAFETY: as above; the two calls write disjoint rows or columns.
                    unsafe {
                        if split == "rows" {
                            super::bf16::run(&g, &w, 0.5, 0..m / 3, 0..panels);
                            super::bf16::run(&g, &w, 0.5, m / 3..m, 0..panels);
                        } else {
                            super::bf16::run(&g, &w, 0.5, 0..m, 0..panels / 2);
                            super::bf16::run(&g, &w, 0.5, 0..m, panels / 2..panels);
                        }
                    }
                    assert!(
                        parts
                            .iter()
                            .zip(&dst)
                            .all(|(a, b)| a.to_bits() == b.to_bits()),
                        "{m}x{n}x{k}: split by {split} differs"
                    );
                }
                let mut reference = init.clone();
                let dense: Vec<f32> = (0..k * n)
                    .map(|i| rhs[(i / n) * rs + (i % n) * cs])
                    .collect();
                naive(
                    m,
                    n,
                    k,
                    &lhs,
                    k,
                    &dense,
                    n,
                    &mut reference,
                    n,
                    accumulate,
                    0.5,
                );
                for (i, (a, b)) in dst.iter().zip(&reference).enumerate() {
                    // Each operand loses at most 2^-9 relatively: |error| <= 2^-8 * sum |x w|.
                    let (r, c) = (i / n, i % n);
                    let bound: f64 = (0..k)
                        .map(|kk| (lhs[r * k + kk] as f64 * dense[kk * n + c] as f64).abs())
                        .sum::<f64>()
                        * 0.5
                        / 256.0
                        + 1e-5;
                    assert!(
                        ((a - b) as f64).abs() <= bound,
                        "{m}x{n}x{k} t={transposed} acc={accumulate} [{r},{c}]: {a} vs {b}"
                    );
                }
            }
        }
    }
}

/// Random f16 bits of values in [-1, 1), and the f32 values they stand for.
fn half_values(len: usize, seed: u32) -> (Vec<u16>, Vec<f32>) {
    let bits: Vec<u16> = values(len, seed)
        .iter()
        .map(|&v| half::f16::from_f32(v * 3.0).to_bits())
        .collect();
    let f = bits
        .iter()
        .map(|&b| half::f16::from_bits(b).to_f32())
        .collect();
    (bits, f)
}

/// Shapes of single-query attention over an f16 cache: the stream model's two (4 and 8 heads
/// of 128), a window that is not a multiple of 16, heads that are not whole vectors, head
/// counts that are not a multiple of 4, and every fill of the window.
fn kv_shapes() -> Vec<kv::KvShape> {
    let mut out = vec![];
    for (d, h, window) in [
        (128, 4, 32),
        (128, 8, 32),
        (48, 3, 20),
        (40, 5, 7),
        (96, 6, 48),
    ] {
        let cols = usize::div_ceil(window, 16) * 16;
        for len in 0..=window {
            out.push(kv::KvShape { d, h, cols, len });
        }
    }
    out
}

/// The AVX-512 single-query attention gives the bits of the portable version, for every
/// shape (the stream model's results do not depend on which one the CPU runs), and both
/// match an f64 reference on the same f16 keys and values.
#[test]
fn f16_cache_attention_kernel_equals_the_portable_version_bit_for_bit() {
    for (n, shape) in kv_shapes().into_iter().enumerate() {
        let kv::KvShape { d, h, cols, len } = shape;
        let (kt, ktf) = half_values(d * cols, 3 + n as u32);
        let (v, vf) = half_values(cols * d, 7 + n as u32);
        let q: Vec<f32> = values(d, 11 + n as u32).iter().map(|x| x * 2.0).collect();
        let mut scratch = vec![];
        let mut out = vec![f32::NAN; d];
        kv::attend(&q, &kt, &v, shape, &mut scratch, &mut out);
        // The f64 reference.
        let dh = d / h;
        let mut want = vec![0f64; d];
        for hh in 0..h {
            let s: Vec<f64> = (0..len)
                .map(|t| {
                    (hh * dh..(hh + 1) * dh)
                        .map(|i| q[i] as f64 * ktf[i * cols + t] as f64)
                        .sum::<f64>()
                        / (dh as f64).sqrt()
                })
                .collect();
            let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
            let e: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
            let z: f64 = e.iter().sum();
            for i in hh * dh..(hh + 1) * dh {
                want[i] = (0..len).map(|t| e[t] / z * vf[t * d + i] as f64).sum();
            }
        }
        for (i, (&o, &w)) in out.iter().zip(&want).enumerate() {
            assert!(
                (o as f64 - w).abs() < 1e-5,
                "{shape:?} element {i}: {o} vs {w}"
            );
        }
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            let scale = 1.0 / (dh as f32).sqrt();
            let mut a = vec![0f32; h * cols];
            let mut b = vec![0f32; h * cols];
            kv::portable::scores(&q, &kt, shape, scale, &mut a);
            // SAFETY: the CPU has AVX-512F; the extents are the shape's.
            unsafe { kv::x86::scores(&q, &kt, shape, scale, &mut b) };
            for hh in 0..h {
                for t in 0..len {
                    let (x, y) = (a[hh * cols + t], b[hh * cols + t]);
                    assert_eq!(x.to_bits(), y.to_bits(), "{shape:?} score {hh}, {t}");
                }
            }
            if dh.is_multiple_of(16) {
                let w: Vec<f32> = values(h * cols, 13).iter().map(|x| x.abs()).collect();
                let mut a = vec![0f32; d];
                let mut b = vec![0f32; d];
                kv::portable::mix(&w, &v, shape, &mut a);
                // SAFETY: as above; heads are whole vectors.
                unsafe { kv::x86::mix(&w, &v, shape, &mut b) };
                for (i, (x, y)) in a.iter().zip(&b).enumerate() {
                    assert_eq!(x.to_bits(), y.to_bits(), "{shape:?} output {i}");
                }
            }
        }
    }
}

/// f32 -> f16 rounding (to nearest, ties to even) is the same in the kernel and the
/// portable version, for ordinary values, ties, subnormals, overflow and infinities, in rows
/// and in columns of a transposed matrix.
#[test]
fn f16_cache_rounding_is_the_same_in_the_kernel_and_the_portable_version() {
    let mut src: Vec<f32> = values(1000, 5).iter().map(|x| x * 70000.0).collect();
    src.extend(values(300, 6).iter().map(|x| x * 1e-6));
    src.extend([
        0.0,
        -0.0,
        1.0 + 1.0 / 2048.0,
        1.0 + 3.0 / 2048.0,
        65504.0,
        65520.0,
        -1e9,
        f32::INFINITY,
        f32::NEG_INFINITY,
        5.96e-8,
        2.98e-8,
        f32::MIN_POSITIVE,
    ]);
    let want: Vec<u16> = src
        .iter()
        .map(|&x| half::f16::from_f32(x).to_bits())
        .collect();
    for n in [src.len(), 17, 16, 15, 1] {
        let mut a = vec![0u16; n];
        kv::to_half(&src[..n], &mut a);
        assert_eq!(a, want[..n]);
        let (stride, offset) = (5, 3);
        let mut b = vec![0u16; n * stride];
        kv::to_half_strided(&src[..n], &mut b, stride, offset);
        let col: Vec<u16> = (0..n).map(|i| b[i * stride + offset]).collect();
        assert_eq!(col, want[..n]);
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx512f") {
            let mut c = vec![0u16; n];
            // SAFETY: the CPU has AVX-512F.
            unsafe { kv::x86::to_half(&src[..n], &mut c) };
            assert_eq!(c, want[..n]);
            let mut c = vec![0u16; n * stride];
            // SAFETY: as above.
            unsafe { kv::x86::to_half_strided(&src[..n], &mut c, stride, offset) };
            assert_eq!(c, b);
        }
    }
}
