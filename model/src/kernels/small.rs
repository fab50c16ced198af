//! Products of a few rows (the batched streaming steps: one row per session) by a row-major
//! weight, without packing.
//!
//! gemm packs its operands on every call; for a handful of rows that costs about as much as
//! the product, and the weight has to come from memory anyway (the model's weights do not fit
//! in the core's caches). These kernels read the weight in place, a tile of columns at a time
//! (AVX-512: 48 columns by up to 8 rows, 24 accumulators; AVX2: 24 columns by up to 4 rows,
//! 12 accumulators), summing over `k` in order with fused multiply-adds, and prefetch the
//! weight rows ahead. Every row is computed the same way whatever the number of rows, so a
//! session stepped alone and stepped with others get identical results.
//!
//! [`HalfWeight`] is an f16 copy of a weight whose every value is exactly an f16 number (a
//! model stored in f16, as the shipped one is): the kernels convert it in registers, read
//! half the bytes and produce the same bits as from the f32 weight.

use super::Gemm;

/// Rows of the weight prefetched ahead of the one in use.
const PREFETCH: usize = 8;

/// The instruction sets the kernels are written for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum Isa {
    /// AVX-512F (16 lanes).
    Avx512,
    /// AVX2 + FMA + F16C (8 lanes).
    Avx2,
}

impl Isa {
    /// Most rows the kernel takes; taller products go to gemm. (Measured on an AVX-512
    /// machine: 48 rows still match gemm there; the AVX2 kernel matches gemm's AVX-512
    /// kernels up to 16 rows, and AVX2-only machines were not available to measure on.)
    pub(super) fn max_rows(self) -> usize {
        match self {
            Isa::Avx512 => 48,
            Isa::Avx2 => 16,
        }
    }

    /// Every kernel this CPU can run, best first.
    pub(super) fn available() -> Vec<Isa> {
        let mut out = Vec::new();
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                out.push(Isa::Avx512);
            }
            if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
                && std::arch::is_x86_feature_detected!("f16c")
            {
                out.push(Isa::Avx2);
            }
        }
        out
    }

    /// The kernel in use (chosen once): the best this CPU runs, unless the environment
    /// variable `MAMBATALK_FEW_ROW_KERNEL` says `avx2` (if available) or `off` (gemm for
    /// everything), for comparisons and as an escape hatch.
    pub(super) fn best() -> Option<Isa> {
        static BEST: std::sync::OnceLock<Option<Isa>> = std::sync::OnceLock::new();
        *BEST.get_or_init(|| {
            let available = Isa::available();
            match std::env::var("MAMBATALK_FEW_ROW_KERNEL").as_deref() {
                Ok("off") => None,
                Ok("avx2") => available.into_iter().find(|&i| i == Isa::Avx2),
                _ => available.first().copied(),
            }
        })
    }
}

/// Most rows of a product the kernel in use takes (0 without one).
pub(super) fn max_rows() -> usize {
    Isa::best().map_or(0, Isa::max_rows)
}

/// Runs `g` here if it qualifies (few rows, unit-stride operands, a supported CPU); returns
/// false otherwise, and then has done nothing.
///
/// # Safety
/// As [`super::sgemm_scaled`].
pub(super) unsafe fn try_run(g: &Gemm, scale: f32) -> bool {
    match Isa::best() {
        // SAFETY: forwarded; the ISA is the CPU's.
        Some(isa) => unsafe { try_run_with(isa, g, scale) },
        None => false,
    }
}

/// [`try_run`] with a given kernel (which the CPU must support).
///
/// # Safety
/// As [`super::sgemm_scaled`], and `isa` must be one of [`Isa::available`].
pub(super) unsafe fn try_run_with(isa: Isa, g: &Gemm, scale: f32) -> bool {
    if g.m == 0
        || g.m > isa.max_rows()
        || g.n == 0
        || g.k == 0
        || g.rhs_cs != 1
        || g.rhs_rs < g.n as isize
    {
        return false;
    }
    let p = Product {
        m: g.m,
        n: g.n,
        k: g.k,
        lhs: g.lhs,
        lhs_rs: g.lhs_rs,
        dst: g.dst,
        dst_rs: g.dst_rs,
        accumulate: g.accumulate,
        scale,
    };
    let w = Weight {
        ptr: g.rhs as *const u8,
        stride: g.rhs_rs as usize,
        half: false,
    };
    // SAFETY: forwarded.
    unsafe { run(isa, &p, w) };
    true
}

/// A row-major weight `[k, n]` held as f16, rows padded to a multiple of 16 columns.
#[derive(Clone, Debug)]
pub(crate) struct HalfWeight {
    data: Vec<u16>,
    k: usize,
    n: usize,
    stride: usize,
}

impl HalfWeight {
    /// The f16 copy of `w [k, n]` (row-major), if every value converts exactly and the CPU
    /// has a kernel; None otherwise.
    pub(crate) fn exact(w: &[f32], k: usize, n: usize) -> Option<Self> {
        if w.len() != k * n || k == 0 || n == 0 || Isa::best().is_none() {
            return None;
        }
        let stride = n.div_ceil(16) * 16;
        let mut data = vec![0u16; k * stride];
        for (row, src) in data.chunks_exact_mut(stride).zip(w.chunks_exact(n)) {
            for (d, &v) in row.iter_mut().zip(src) {
                let h = half::f16::from_f32(v);
                if h.to_f32() != v {
                    return None;
                }
                *d = h.to_bits();
            }
        }
        Some(Self { data, k, n, stride })
    }
}

/// `dst[m, n] (+)= lhs[m, k] * w` for `m <= max_rows()` (`lhs` row stride `lhs_rs`, `dst` row
/// stride `dst_rs`); false (nothing done) for taller products.
///
/// # Safety
/// `lhs` and `dst` must hold the rows described; `dst` must not overlap `lhs`.
pub(super) unsafe fn run_half(
    m: usize,
    lhs: *const f32,
    lhs_rs: usize,
    w: &HalfWeight,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
) -> bool {
    match Isa::best() {
        // SAFETY: forwarded; the ISA is the CPU's.
        Some(isa) => unsafe { run_half_with(isa, m, lhs, lhs_rs, w, dst, dst_rs, accumulate) },
        None => false,
    }
}

/// [`run_half`] with a given kernel (which the CPU must support).
///
/// # Safety
/// As [`run_half`], and `isa` must be one of [`Isa::available`].
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn run_half_with(
    isa: Isa,
    m: usize,
    lhs: *const f32,
    lhs_rs: usize,
    w: &HalfWeight,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
) -> bool {
    if m == 0 || m > isa.max_rows() {
        return false;
    }
    let p = Product {
        m,
        n: w.n,
        k: w.k,
        lhs,
        lhs_rs,
        dst,
        dst_rs,
        accumulate,
        scale: 1.0,
    };
    // SAFETY: forwarded; the f16 rows hold `stride >= n` values.
    unsafe {
        run(
            isa,
            &p,
            Weight {
                ptr: w.data.as_ptr() as *const u8,
                stride: w.stride,
                half: true,
            },
        )
    };
    true
}

/// The operands of one product except the weight.
struct Product {
    m: usize,
    n: usize,
    k: usize,
    lhs: *const f32,
    lhs_rs: usize,
    dst: *mut f32,
    dst_rs: usize,
    accumulate: bool,
    scale: f32,
}

/// The weight `[k, n]`, row-major with row stride `stride` (in elements): f32 values, or f16
/// bits (`half`; then `stride` is a multiple of 16, so whole vectors never leave a row).
#[derive(Clone, Copy)]
struct Weight {
    ptr: *const u8,
    stride: usize,
    half: bool,
}

impl Weight {
    /// Bytes per element.
    fn elem(&self) -> usize {
        if self.half { 2 } else { 4 }
    }

    /// Element `(kk, j)` as f32 (for the scalar column tail).
    ///
    /// # Safety
    /// `(kk, j)` must be inside the weight.
    unsafe fn at(&self, kk: usize, j: usize) -> f32 {
        let i = kk * self.stride + j;
        // SAFETY: forwarded.
        unsafe {
            if self.half {
                half::f16::from_bits(*(self.ptr as *const u16).add(i)).to_f32()
            } else {
                *(self.ptr as *const f32).add(i)
            }
        }
    }
}

/// Runs the whole product with `isa`'s kernel.
///
/// # Safety
/// The CPU supports `isa`; the memory is valid as described.
unsafe fn run(isa: Isa, p: &Product, w: Weight) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: the CPU supports the kernel.
        Isa::Avx512 => unsafe { x86::run512(p, w) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2 => unsafe { x86::run256(p, w) },
        #[cfg(not(target_arch = "x86_64"))]
        _ => unreachable!("no few-row kernel on this architecture"),
    }
}

/// Columns `[j0, n)` of rows `[0, m)` one at a time (the part of a product narrower than a
/// vector), with the same fused multiply-adds in the same order as the vector lanes.
///
/// # Safety
/// As [`run`].
#[inline(always)]
unsafe fn scalar_columns(p: &Product, w: Weight, j0: usize) {
    for i in 0..p.m {
        for j in j0..p.n {
            // SAFETY: (i, kk) and (kk, j) lie inside the operands.
            unsafe {
                let mut acc = 0f32;
                for kk in 0..p.k {
                    acc = (*p.lhs.add(i * p.lhs_rs + kk)).mul_add(w.at(kk, j), acc);
                }
                let d = p.dst.add(i * p.dst_rs + j);
                *d = if p.accumulate {
                    p.scale.mul_add(acc, *d)
                } else {
                    p.scale * acc
                };
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{PREFETCH, Product, Weight, scalar_columns};
    use std::arch::x86_64::*;

    /// Rows per AVX-512 tile (8 rows x 3 vectors = 24 accumulators of 32 registers).
    const ROWS_512: usize = 8;
    /// Rows per AVX2 tile (4 rows x 3 vectors = 12 accumulators of 16 registers).
    const ROWS_256: usize = 4;

    /// Prefetches the weight row `PREFETCH` rows below `row` (`bytes` wide from it).
    #[inline(always)]
    unsafe fn prefetch(row: *const u8, row_bytes: usize, kk: usize, k: usize, bytes: usize) {
        if kk + PREFETCH < k {
            // SAFETY: a prefetch never faults; the address is inside the weight anyway.
            unsafe {
                let ahead = row.add(PREFETCH * row_bytes) as *const i8;
                let mut off = 0;
                while off < bytes {
                    _mm_prefetch::<_MM_HINT_T0>(ahead.add(off));
                    off += 64;
                }
            }
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn run512(p: &Product, w: Weight) {
        let mut j0 = 0;
        while j0 < p.n {
            let cols = (p.n - j0).min(48);
            let mut i0 = 0;
            while i0 < p.m {
                let r = (p.m - i0).min(ROWS_512);
                // SAFETY: the tile lies inside the product.
                unsafe {
                    match cols.div_ceil(16) {
                        1 => rows512::<1>(p, w, i0, j0, cols, r),
                        2 => rows512::<2>(p, w, i0, j0, cols, r),
                        _ => rows512::<3>(p, w, i0, j0, cols, r),
                    }
                }
                i0 += r;
            }
            j0 += cols;
        }
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn rows512<const V: usize>(
        p: &Product,
        w: Weight,
        i0: usize,
        j0: usize,
        cols: usize,
        r: usize,
    ) {
        // SAFETY: forwarded.
        unsafe {
            match r {
                1 => tile512::<1, V>(p, w, i0, j0, cols),
                2 => tile512::<2, V>(p, w, i0, j0, cols),
                3 => tile512::<3, V>(p, w, i0, j0, cols),
                4 => tile512::<4, V>(p, w, i0, j0, cols),
                5 => tile512::<5, V>(p, w, i0, j0, cols),
                6 => tile512::<6, V>(p, w, i0, j0, cols),
                7 => tile512::<7, V>(p, w, i0, j0, cols),
                _ => tile512::<8, V>(p, w, i0, j0, cols),
            }
        }
    }

    /// Rows `[i0, i0 + R)` times columns `[j0, j0 + cols)`, `cols <= 16 V`; loads and stores
    /// past `cols` are masked (f32) or stay inside the padded row (f16).
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn tile512<const R: usize, const V: usize>(
        p: &Product,
        w: Weight,
        i0: usize,
        j0: usize,
        cols: usize,
    ) {
        // SAFETY: forwarded.
        unsafe {
            if w.half {
                tile512_of::<R, V, true>(p, w, i0, j0, cols)
            } else {
                tile512_of::<R, V, false>(p, w, i0, j0, cols)
            }
        }
    }

    /// [`tile512`] for f16 (`HALF`) or f32 weights.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn tile512_of<const R: usize, const V: usize, const HALF: bool>(
        p: &Product,
        w: Weight,
        i0: usize,
        j0: usize,
        cols: usize,
    ) {
        let masks: [__mmask16; V] = std::array::from_fn(|v| {
            let lanes = cols.saturating_sub(16 * v).min(16);
            if lanes == 16 {
                0xffff
            } else {
                ((1u32 << lanes) - 1) as __mmask16
            }
        });
        let elem = w.elem();
        let mut acc = [[_mm512_setzero_ps(); V]; R];
        // SAFETY: (whole body) lhs rows i0..i0+R hold k values; the weight rows hold the
        // columns read (masked for f32, padded for f16); dst rows hold n values and the
        // stores are masked to the tile's columns.
        unsafe {
            let lhs: [*const f32; R] = std::array::from_fn(|i| p.lhs.add((i0 + i) * p.lhs_rs));
            let mut row = w.ptr.add(j0 * elem);
            for kk in 0..p.k {
                prefetch(row, w.stride * elem, kk, p.k, cols * elem);
                let wv: [__m512; V] = std::array::from_fn(|v| {
                    if HALF {
                        _mm512_cvtph_ps(_mm256_loadu_si256(row.add(32 * v) as *const __m256i))
                    } else {
                        _mm512_maskz_loadu_ps(masks[v], row.add(64 * v) as *const f32)
                    }
                });
                for i in 0..R {
                    let x = _mm512_set1_ps(*lhs[i].add(kk));
                    for v in 0..V {
                        acc[i][v] = _mm512_fmadd_ps(x, wv[v], acc[i][v]);
                    }
                }
                row = row.add(w.stride * elem);
            }
            let sv = _mm512_set1_ps(p.scale);
            for (i, a) in acc.iter().enumerate() {
                let d = p.dst.add((i0 + i) * p.dst_rs + j0);
                for v in 0..V {
                    let q = d.add(16 * v);
                    let y = if p.accumulate {
                        _mm512_fmadd_ps(sv, a[v], _mm512_maskz_loadu_ps(masks[v], q))
                    } else {
                        _mm512_mul_ps(sv, a[v])
                    };
                    _mm512_mask_storeu_ps(q, masks[v], y);
                }
            }
        }
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    pub(super) unsafe fn run256(p: &Product, w: Weight) {
        // Whole 8-lane vectors here, the last n % 8 columns one by one.
        let full = p.n / 8 * 8;
        let mut j0 = 0;
        while j0 < full {
            let vecs = ((full - j0) / 8).min(3);
            let mut i0 = 0;
            while i0 < p.m {
                let r = (p.m - i0).min(ROWS_256);
                // SAFETY: the tile lies inside the product.
                unsafe {
                    match vecs {
                        1 => rows256::<1>(p, w, i0, j0, r),
                        2 => rows256::<2>(p, w, i0, j0, r),
                        _ => rows256::<3>(p, w, i0, j0, r),
                    }
                }
                i0 += r;
            }
            j0 += 8 * vecs;
        }
        if full < p.n {
            // SAFETY: forwarded.
            unsafe { scalar_columns(p, w, full) };
        }
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    unsafe fn rows256<const V: usize>(p: &Product, w: Weight, i0: usize, j0: usize, r: usize) {
        // SAFETY: forwarded.
        unsafe {
            match r {
                1 => tile256::<1, V>(p, w, i0, j0),
                2 => tile256::<2, V>(p, w, i0, j0),
                3 => tile256::<3, V>(p, w, i0, j0),
                _ => tile256::<4, V>(p, w, i0, j0),
            }
        }
    }

    /// Rows `[i0, i0 + R)` times the `8 V` columns from `j0` (all inside the product).
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn tile256<const R: usize, const V: usize>(
        p: &Product,
        w: Weight,
        i0: usize,
        j0: usize,
    ) {
        // SAFETY: forwarded.
        unsafe {
            if w.half {
                tile256_of::<R, V, true>(p, w, i0, j0)
            } else {
                tile256_of::<R, V, false>(p, w, i0, j0)
            }
        }
    }

    /// [`tile256`] for f16 (`HALF`) or f32 weights.
    #[target_feature(enable = "avx2,fma,f16c")]
    #[inline]
    unsafe fn tile256_of<const R: usize, const V: usize, const HALF: bool>(
        p: &Product,
        w: Weight,
        i0: usize,
        j0: usize,
    ) {
        let elem = w.elem();
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        // SAFETY: (whole body) lhs rows i0..i0+R hold k values; the 8 V columns from j0
        // lie inside every weight row and every dst row.
        unsafe {
            let lhs: [*const f32; R] = std::array::from_fn(|i| p.lhs.add((i0 + i) * p.lhs_rs));
            let mut row = w.ptr.add(j0 * elem);
            for kk in 0..p.k {
                prefetch(row, w.stride * elem, kk, p.k, 8 * V * elem);
                let wv: [__m256; V] = std::array::from_fn(|v| {
                    if HALF {
                        _mm256_cvtph_ps(_mm_loadu_si128(row.add(16 * v) as *const __m128i))
                    } else {
                        _mm256_loadu_ps(row.add(32 * v) as *const f32)
                    }
                });
                for i in 0..R {
                    let x = _mm256_set1_ps(*lhs[i].add(kk));
                    for v in 0..V {
                        acc[i][v] = _mm256_fmadd_ps(x, wv[v], acc[i][v]);
                    }
                }
                row = row.add(w.stride * elem);
            }
            let sv = _mm256_set1_ps(p.scale);
            for (i, a) in acc.iter().enumerate() {
                let d = p.dst.add((i0 + i) * p.dst_rs + j0);
                for (v, &av) in a.iter().enumerate() {
                    let q = d.add(8 * v);
                    let y = if p.accumulate {
                        _mm256_fmadd_ps(sv, av, _mm256_loadu_ps(q))
                    } else {
                        _mm256_mul_ps(sv, av)
                    };
                    _mm256_storeu_ps(q, y);
                }
            }
        }
    }
}
