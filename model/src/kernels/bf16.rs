//! The opt-in reduced-precision products ([`super::set_reduced_precision`]): the operands
//! rounded to bfloat16, multiplied and summed in f32 by AVX-512 BF16 dot products
//! (`vdpbf16ps`: 32 products and 16 sums per instruction, twice an f32 FMA's work).
//!
//! The weight is packed once per layer ([`Bf16Weight`]): columns in panels of 32, and within
//! a panel the `k` rows in pairs, so one 64-byte load holds the pairs `(w[2p, j], w[2p + 1,
//! j])` of 16 columns. The activations are rounded and paired row by row with
//! `vcvtne2ps2bf16` (`(x[2p], x[2p + 1])` as one 32-bit word, broadcast to every lane).
//! Rounding is to nearest even; an odd `k` gets a zero partner.
//!
//! Blocking: rows a chunk at a time (up to 96, their pairs in cache); for each panel, the
//! sum in slices of 128 pairs (16 KB of the panel, kept in the first-level cache) over every
//! block of up to 12 rows of the chunk; a microkernel holds 12 rows by 32 columns in 24
//! accumulators. Each output sums its pairs in order whatever the blocking, so any split of
//! rows or panels (between threads) gives the same bits.

use super::Gemm;

/// Columns per panel of the packed weight.
const PANEL: usize = 32;
/// Most rows per microkernel call (2 accumulators each: 24 of the 32 vector registers).
const ROWS: usize = 12;
/// Words of paired activations a chunk of rows may take (256 KB).
const CHUNK_WORDS: usize = 1 << 16;
/// Rows of the panel prefetched ahead of the one in use.
const PREFETCH: usize = 8;
/// Pairs per slice of the sum (a panel's slice is `KC * 128` bytes).
const KC: usize = 128;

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

/// `dst = scale * lhs * w` (or `dst += ...` with `accumulate`) for the rows `rows` and the
/// column panels `panels` (of 32 columns; `0..n.div_ceil(32)` is every column) of `g`, whose
/// rhs `w` is. Every output is computed the same way whatever the ranges, so splitting a
/// product between threads by rows or by panels gives the same bits.
///
/// # Safety
/// `g` must describe a valid product (as [`super::sgemm_scaled`]); `w` must be its rhs packed
/// ([`Bf16Weight::fits`] its `k, n`); the CPU must be [`available`].
pub(super) unsafe fn run(
    g: &Gemm,
    w: &Bf16Weight,
    scale: f32,
    rows: std::ops::Range<usize>,
    panels: std::ops::Range<usize>,
) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: forwarded; the caller checked that the CPU has the features.
    unsafe {
        run_avx512(g, w, scale, rows, panels)
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (g, w, scale, rows, panels);
        unreachable!("the bf16 kernel is x86-64 only");
    }
}

/// Column panels of a `[k, n]` product.
pub(super) fn panels(n: usize) -> usize {
    n.div_ceil(PANEL)
}

/// One slice of the `R x 32` tile of rows `a` by one panel: `acc[r][j] += sum over q <
/// len of a[r * a_rs + q] . panel[q * 32 + j]` (bfloat16 pairs, summed over `q` in order;
/// `acc` is `[R][32]` floats, taken as zero when `first`).
///
/// # Safety
/// Row `r < R` of `a` must hold `len` words from `r * a_rs`, `panel` `len * 32` words and
/// `acc` `R * 32` floats; the CPU must be [`available`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn tile<const R: usize>(
    a: *const u32,
    a_rs: usize,
    panel: *const u32,
    len: usize,
    acc_out: *mut f32,
    first: bool,
) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    if !first {
        for (r, acc) in acc.iter_mut().enumerate() {
            // SAFETY: `acc_out` holds R rows of 32 floats.
            unsafe {
                acc[0] = _mm512_loadu_ps(acc_out.add(r * PANEL));
                acc[1] = _mm512_loadu_ps(acc_out.add(r * PANEL + 16));
            }
        }
    }
    for q in 0..len {
        // The panel's rows PREFETCH ahead (a prefetch past the buffer is harmless: it
        // cannot fault, and the address is only formed, never read, by Rust).
        let ahead = panel.wrapping_add((q + PREFETCH) * PANEL);
        _mm_prefetch::<_MM_HINT_T0>(ahead as *const i8);
        _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(16) as *const i8);
        // SAFETY: q < len, so the panel's row q (32 words, two unaligned 64-byte loads) and
        // word q of each of the R activation rows are inside the buffers.
        unsafe {
            let ptr = panel.add(q * PANEL) as *const __m512i;
            let b0 = std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(ptr));
            let b1 = std::mem::transmute::<__m512i, __m512bh>(_mm512_loadu_si512(ptr.add(1)));
            for (r, acc) in acc.iter_mut().enumerate() {
                let av = std::mem::transmute::<__m512i, __m512bh>(_mm512_set1_epi32(
                    *a.add(r * a_rs + q) as i32,
                ));
                acc[0] = _mm512_dpbf16_ps(acc[0], av, b0);
                acc[1] = _mm512_dpbf16_ps(acc[1], av, b1);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate() {
        // SAFETY: `acc_out` holds R rows of 32 floats.
        unsafe {
            _mm512_storeu_ps(acc_out.add(r * PANEL), acc[0]);
            _mm512_storeu_ps(acc_out.add(r * PANEL + 16), acc[1]);
        }
    }
}

/// Rounds the `k` values at `x` to bfloat16 pairs (`ceil(k / 2)` words at `dst`, an odd
/// `k`'s last word with a zero partner), 32 values per `vcvtne2ps2bf16`: nearest even, as
/// [`bf16_bits`], except that denormal inputs become zero (the instruction's rule).
///
/// # Safety
/// `x` must hold `k` values and `dst` `ceil(k / 2)` words; the CPU must be [`available`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pair_row(x: *const f32, k: usize, dst: *mut u32) {
    use std::arch::x86_64::*;
    let mut i = 0;
    while i < k {
        let left = k - i;
        // SAFETY: the loads read only the lanes the masks select, all below k; the store
        // writes words i/2 .. i/2 + ceil(min(left, 32) / 2), all below ceil(k / 2).
        unsafe {
            let m_lo: __mmask16 = if left >= 16 { !0 } else { (1u16 << left) - 1 };
            let m_hi: __mmask16 = if left >= 32 {
                !0
            } else if left > 16 {
                (1u16 << (left - 16)) - 1
            } else {
                0
            };
            let lo = _mm512_maskz_loadu_ps(m_lo, x.add(i));
            let hi = _mm512_maskz_loadu_ps(m_hi, x.add(i + 16));
            let v = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(hi, lo));
            let words = left.min(32).div_ceil(2);
            let m_out: __mmask16 = if words >= 16 { !0 } else { (1u16 << words) - 1 };
            _mm512_mask_storeu_epi32(dst.add(i / 2) as *mut i32, m_out, v);
        }
        i += 32;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn run_avx512(
    g: &Gemm,
    w: &Bf16Weight,
    scale: f32,
    rows: std::ops::Range<usize>,
    panels: std::ops::Range<usize>,
) {
    let (k, n, kp) = (g.k, g.n, w.kp);
    // Rows are taken a chunk at a time: the chunk's activations (at most about 256 KB,
    // in blocks of ROWS rows) stay in cache while every panel of the weight passes over
    // them once, so each panel is read from memory once per chunk.
    let chunk = (CHUNK_WORDS / (kp * ROWS)).clamp(1, 8) * ROWS;
    let mut a = vec![0u32; chunk * kp];
    // The chunk's sums for one panel, `[chunk][32]`.
    let mut acc = vec![0f32; chunk * PANEL];
    let mut c0 = rows.start;
    while c0 < rows.end {
        let rows_here = (rows.end - c0).min(chunk);
        // Round and pair the chunk's rows: row r's pair q is word r * kp + q.
        for r in 0..rows_here {
            // SAFETY: row c0 + r of lhs holds k values (a valid product); the chunk's buffer
            // holds row r's kp words.
            unsafe {
                pair_row(
                    g.lhs.add((c0 + r) * g.lhs_rs),
                    k,
                    a.as_mut_ptr().add(r * kp),
                );
            }
        }
        // Blocks of equal size (within one row): a short last block would leave the
        // microkernel too few independent accumulators.
        let blocks = rows_here.div_ceil(ROWS);
        let (base, extra) = (rows_here / blocks, rows_here % blocks);
        for p in panels.clone() {
            let panel = &w.data[p * kp * PANEL..(p + 1) * kp * PANEL];
            // The sum in slices of KC pairs: a slice of the panel (16 KB) stays in the
            // first-level cache while every block of rows passes over it.
            for q0 in (0..kp).step_by(KC) {
                let len = KC.min(kp - q0);
                for b in 0..blocks {
                    let (r0, m) = (b * base + b.min(extra), base + usize::from(b < extra));
                    let rows_a = a[r0 * kp + q0..].as_ptr();
                    let acc_b = acc[r0 * PANEL..][..m * PANEL].as_mut_ptr();
                    let panel_q = panel[q0 * PANEL..].as_ptr();
                    macro_rules! tile_rows {
                        ($($r:literal)*) => {
                            match m {
                                // SAFETY: the block's m rows hold kp words each from
                                // r0 * kp (stride kp), so len words from q0; the
                                // panel holds kp - q0 >= len rows from q0; `acc_b` holds
                                // m rows of 32; the CPU has the features (this function's).
                                $($r => unsafe {
                                    tile::<$r>(rows_a, kp, panel_q, len, acc_b, q0 == 0)
                                },)*
                                _ => unreachable!("a block has 1..=ROWS rows"),
                            }
                        };
                    }
                    tile_rows!(1 2 3 4 5 6 7 8 9 10 11 12);
                }
            }
            let cols = (n - p * PANEL).min(PANEL);
            for r in 0..rows_here {
                let sums = &acc[r * PANEL..][..cols];
                // SAFETY: row c0 + r of dst holds n values from column 0 (a valid product);
                // columns p*32 .. p*32 + cols are inside it.
                let d = unsafe {
                    std::slice::from_raw_parts_mut(g.dst.add((c0 + r) * g.dst_rs + p * PANEL), cols)
                };
                if g.accumulate {
                    for (d, v) in d.iter_mut().zip(sums) {
                        *d += v * scale;
                    }
                } else {
                    for (d, v) in d.iter_mut().zip(sums) {
                        *d = v * scale;
                    }
                }
            }
        }
        c0 += rows_here;
    }
}
