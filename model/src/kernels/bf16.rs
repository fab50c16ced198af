//! The opt-in reduced-precision products ([`super::set_reduced_precision`]): the operands
//! rounded to bfloat16, multiplied and summed in f32 by AVX-512 BF16 dot products
//! (`vdpbf16ps`: 32 products and 16 sums per instruction, twice an f32 FMA's work).
//!
//! The weight is packed once per layer ([`Bf16Weight`]): columns in panels of 32, and within
//! a panel the `k` rows in pairs, so one 64-byte load holds the pairs `(w[2p, j], w[2p + 1,
//! j])` of 16 columns. The activations are rounded and paired row by row (`(x[2p], x[2p + 1])`
//! as one 32-bit word, broadcast to every lane). A microkernel computes 6 rows by 32 columns
//! in 12 accumulators. Rounding is to nearest even; an odd `k` gets a zero partner.

use super::Gemm;

/// Columns per panel of the packed weight.
const PANEL: usize = 32;
/// Rows per microkernel call.
const ROWS: usize = 6;

/// Whether this CPU runs the kernel (AVX-512F and AVX-512 BF16).
pub(super) fn available() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// f32 -> bfloat16 bits, rounded to nearest even (NaN stays NaN).
fn bf16_bits(x: f32) -> u32 {
    let b = x.to_bits();
    if x.is_nan() {
        return (b >> 16) | 0x40;
    }
    let round = 0x7fff + ((b >> 16) & 1);
    b.wrapping_add(round) >> 16
}

/// Two values as one bf16 pair word (`lo` in the low half).
fn pair(lo: f32, hi: f32) -> u32 {
    bf16_bits(lo) | (bf16_bits(hi) << 16)
}

/// A layer's weight `[k, n]` packed for the kernel (see the module docs).
pub(crate) struct Bf16Weight {
    k: usize,
    n: usize,
    /// `ceil(k / 2)`.
    kp: usize,
    /// `[n / 32 panels][kp][32]` pair words (columns past `n` are zero).
    data: Vec<u32>,
}

impl Bf16Weight {
    /// The packed copy of `w`, element `(kk, j)` at `w[kk * rs + j * cs]`.
    pub(super) fn pack(w: &[f32], k: usize, n: usize, rs: usize, cs: usize) -> Self {
        let kp = k.div_ceil(2);
        let panels = n.div_ceil(PANEL);
        let mut data = vec![0u32; panels * kp * PANEL];
        let at = |kk: usize, j: usize| if kk < k { w[kk * rs + j * cs] } else { 0.0 };
        for p in 0..panels {
            for q in 0..kp {
                let row = &mut data[(p * kp + q) * PANEL..(p * kp + q + 1) * PANEL];
                for (c, d) in row.iter_mut().enumerate() {
                    let j = p * PANEL + c;
                    if j < n {
                        *d = pair(at(2 * q, j), at(2 * q + 1, j));
                    }
                }
            }
        }
        Self { k, n, kp, data }
    }

    /// Whether it is the copy of a `[k, n]` weight.
    pub(super) fn fits(&self, k: usize, n: usize) -> bool {
        self.k == k && self.n == n
    }
}

/// `dst = scale * lhs * w` (or `dst += ...` with `accumulate`) for the rows `rows` of `g`,
/// whose rhs `w` is.
///
/// # Safety
/// `g` must describe a valid product (as [`super::sgemm_scaled`]); `w` must be its rhs packed
/// ([`Bf16Weight::fits`] its `k, n`); the CPU must be [`available`].
pub(super) unsafe fn run(g: &Gemm, w: &Bf16Weight, scale: f32, rows: std::ops::Range<usize>) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded; the caller checked that the CPU has the features.
    unsafe {
        run_avx512(g, w, scale, rows)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (g, w, scale, rows);
        unreachable!("the bf16 kernel is x86-64 only");
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn run_avx512(g: &Gemm, w: &Bf16Weight, scale: f32, rows: std::ops::Range<usize>) {
    use std::arch::x86_64::*;
    let (k, n, kp) = (g.k, g.n, w.kp);
    let panels = n.div_ceil(PANEL);
    let mut a = vec![0u32; ROWS * kp];
    let mut r0 = rows.start;
    while r0 < rows.end {
        let m = (rows.end - r0).min(ROWS);
        // Round and pair this block's rows.
        for r in 0..m {
            // SAFETY: row r0 + r of lhs holds k values (a valid product).
            let x = unsafe { std::slice::from_raw_parts(g.lhs.add((r0 + r) * g.lhs_rs), k) };
            for q in 0..kp {
                let hi = if 2 * q + 1 < k { x[2 * q + 1] } else { 0.0 };
                a[r * kp + q] = pair(x[2 * q], hi);
            }
        }
        for p in 0..panels {
            let mut acc = [[_mm512_setzero_ps(); 2]; ROWS];
            let panel = &w.data[p * kp * PANEL..(p + 1) * kp * PANEL];
            for q in 0..kp {
                // SAFETY: the panel holds kp rows of 32 words; the loads are unaligned.
                let (b0, b1) = unsafe {
                    let ptr = panel.as_ptr().add(q * PANEL) as *const __m512i;
                    (
                        std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(ptr)),
                        std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(ptr.add(1))),
                    )
                };
                for (r, acc) in acc.iter_mut().enumerate().take(m) {
                    // SAFETY: a bf16 pair broadcast to every lane.
                    let av = unsafe {
                        std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(
                            a[r * kp + q] as i32,
                        ))
                    };
                    acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                    acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
                }
            }
            let cols = (n - p * PANEL).min(PANEL);
            let s = _mm512_set1_ps(scale);
            for (r, acc) in acc.iter().enumerate().take(m) {
                let mut out = [0f32; PANEL];
                // SAFETY: `out` holds 32 floats.
                unsafe {
                    _mm512_storeu_ps(out.as_mut_ptr(), _mm512_mul_ps(acc[0], s));
                    _mm512_storeu_ps(out.as_mut_ptr().add(16), _mm512_mul_ps(acc[1], s));
                }
                // SAFETY: row r0 + r of dst holds n values from column 0 (a valid product);
                // columns p*32 .. p*32 + cols are inside it.
                let d = unsafe {
                    std::slice::from_raw_parts_mut(g.dst.add((r0 + r) * g.dst_rs + p * PANEL), cols)
                };
                if g.accumulate {
                    for (d, v) in d.iter_mut().zip(&out) {
                        *d += v;
                    }
                } else {
                    d.copy_from_slice(&out[..cols]);
                }
            }
        }
        r0 += m;
    }
}
