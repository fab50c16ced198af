//! Single-query attention over an f16 key/value cache (the streaming model's
//! [`crate::transformer::KvCache`]), with the f16 -> f32 conversion fused into the loops.
//!
//! A batched live step reads every session's 21 caches once; in f32 that is more than the
//! last-level cache, so the loop is bound by DRAM bandwidth, and storing the rows in f16
//! halves the bytes. The conversion has to happen in registers (`vcvtph2ps`): converting to
//! an f32 buffer first costs more than it saves.
//!
//! Layout (chosen by the cache, checked here): keys transposed, `kt[i * cols + t]` for
//! element `i` of the row at slot `t` (`cols` a multiple of 16), so a query's scores are 16
//! slots per vector with no horizontal sums; values row-major, `v[t * d + i]`.
//!
//! Every function has an AVX-512 kernel and a portable version that perform the same f32
//! operations in the same order (no fused multiply-adds: a product is rounded, then added),
//! so they give the same bits; the tests check it. Which one runs depends on the CPU and on
//! the layer's shape, never on how many sessions are stepped.

/// Whether the AVX-512 kernels run on this CPU (checked once).
fn avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *ON.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx512f")
                && std::env::var("MAMBATALK_KV_KERNEL").as_deref() != Ok("portable")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The shapes of one single-query attention over a cache.
#[derive(Clone, Copy, Debug)]
pub(crate) struct KvShape {
    /// Row width (`h * dh`).
    pub d: usize,
    /// Heads.
    pub h: usize,
    /// Key columns (slots) per transposed key row, a multiple of 16.
    pub cols: usize,
    /// Slots in use, `<= cols`.
    pub len: usize,
}

impl KvShape {
    fn check(&self, q: usize, kt: usize, v: usize, scores: usize, out: usize) {
        assert!(
            self.h > 0
                && self.d.is_multiple_of(self.h)
                && self.cols.is_multiple_of(16)
                && self.len <= self.cols
                && q == self.d
                && kt == self.d * self.cols
                && v >= self.len * self.d
                && scores == self.h * self.cols
                && out == self.d,
            "single-query attention: extents do not match {self:?}"
        );
    }
}

/// Rounds `x` to the nearest f16 (ties to even), as the caches store it.
pub(crate) fn round_half(x: f32) -> f32 {
    half::f16::from_f32(x).to_f32()
}

/// `dst[i] = f16(src[i])` (bits), round to nearest even.
pub(crate) fn to_half(src: &[f32], dst: &mut [u16]) {
    assert_eq!(src.len(), dst.len(), "f16 conversion of unequal slices");
    #[cfg(target_arch = "x86_64")]
    if avx512() {
        // SAFETY: the CPU has AVX-512F; the slices have equal lengths.
        unsafe { x86::to_half(src, dst) };
        return;
    }
    portable::to_half(src, dst);
}

/// `dst[i * stride + offset] = f16(src[i])` (bits): a column of a transposed matrix.
pub(crate) fn to_half_strided(src: &[f32], dst: &mut [u16], stride: usize, offset: usize) {
    assert!(
        offset < stride && src.len() * stride <= dst.len(),
        "f16 column of {} rows, stride {stride}, offset {offset}, into {}",
        src.len(),
        dst.len()
    );
    #[cfg(target_arch = "x86_64")]
    if avx512() {
        // SAFETY: the CPU has AVX-512F (the indices are checked by the slices).
        unsafe { x86::to_half_strided(src, dst, stride, offset) };
        return;
    }
    portable::to_half_strided(src, dst, stride, offset);
}

/// Asks for the cache lines of `kt` and `v` to be brought into the core's L2 cache (a hint,
/// no effect on any result): a batched step calls it for the next session's cache while
/// it works on the current one, so that the DRAM reads overlap the work.
pub(crate) fn prefetch(kt: &[u16], v: &[u16]) {
    #[cfg(target_arch = "x86_64")]
    for s in [kt, v] {
        for line in s.chunks(32) {
            // SAFETY: a prefetch never faults, and the address is inside the slice anyway.
            unsafe {
                std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(
                    line.as_ptr() as *const i8
                )
            };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (kt, v);
}

/// Softmax-weighted sum of the cached values for one query, all heads: `out[i] = sum_t
/// p[head(i), t] v[t, i]` with `p` the softmax over the `len` slots of `scale * q_hh .
/// k_t,hh`. `scratch` holds the `h * cols` scores and the softmax's per-head maxima and sums
/// (its contents on entry do not matter).
pub(crate) fn attend(
    q: &[f32],
    kt: &[u16],
    v: &[u16],
    shape: KvShape,
    scratch: &mut Vec<f32>,
    out: &mut [f32],
) {
    let KvShape { d, h, cols, len } = shape;
    scratch.resize(h * cols + 2 * h, 0.0);
    let (w, stats) = scratch.split_at_mut(h * cols);
    shape.check(q.len(), kt.len(), v.len(), w.len(), out.len());
    if len == 0 {
        out.fill(0.0);
        return;
    }
    let dh = d / h;
    let scale = 1.0 / (dh as f32).sqrt();
    scores(q, kt, shape, scale, w);
    // Softmax over the slots of each head (the weights replace the scores): the heads are
    // interleaved, slot by slot, so that their maxima and sums (each in slot order) do not
    // wait on one another.
    let (max, sum) = stats.split_at_mut(h);
    max.fill(f32::NEG_INFINITY);
    sum.fill(0.0);
    for t in 0..len {
        for (hh, m) in max.iter_mut().enumerate() {
            *m = m.max(w[hh * cols + t]);
        }
    }
    for t in 0..len {
        for (hh, (m, s)) in max.iter().zip(sum.iter_mut()).enumerate() {
            let x = &mut w[hh * cols + t];
            *x = (*x - m).exp();
            *s += *x;
        }
    }
    for (row, s) in w.chunks_exact_mut(cols).zip(&*sum) {
        let inv = 1.0 / s;
        for x in &mut row[..len] {
            *x *= inv;
        }
    }
    mix(w, v, shape, out);
}

/// `scores[hh * cols + t] = scale * (q_hh . k_t,hh)` for `t < len` (the sum in element
/// order from 0); later slots of a 16-slot block may be written with anything.
fn scores(q: &[f32], kt: &[u16], shape: KvShape, scale: f32, scores: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if avx512() {
        // SAFETY: the CPU has AVX-512F; `attend` checked the extents.
        unsafe { x86::scores(q, kt, shape, scale, scores) };
        return;
    }
    portable::scores(q, kt, shape, scale, scores);
}

/// `out[i] = sum_t w[head(i) * cols + t] * v[t * d + i]`, summed in slot order from 0.
fn mix(w: &[f32], v: &[u16], shape: KvShape, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if avx512() && (shape.d / shape.h).is_multiple_of(16) {
        // SAFETY: the CPU has AVX-512F; `attend` checked the extents; heads are whole
        // vectors.
        unsafe { x86::mix(w, v, shape, out) };
        return;
    }
    portable::mix(w, v, shape, out);
}

/// The reference versions, and the only ones off x86-64 or without AVX-512.
pub(super) mod portable {
    use super::KvShape;

    fn f32_of(bits: u16) -> f32 {
        half::f16::from_bits(bits).to_f32()
    }

    pub(in crate::kernels) fn to_half(src: &[f32], dst: &mut [u16]) {
        for (d, &x) in dst.iter_mut().zip(src) {
            *d = half::f16::from_f32(x).to_bits();
        }
    }

    pub(in crate::kernels) fn to_half_strided(
        src: &[f32],
        dst: &mut [u16],
        stride: usize,
        offset: usize,
    ) {
        for (i, &x) in src.iter().enumerate() {
            dst[i * stride + offset] = half::f16::from_f32(x).to_bits();
        }
    }

    pub(in crate::kernels) fn scores(
        q: &[f32],
        kt: &[u16],
        shape: KvShape,
        scale: f32,
        scores: &mut [f32],
    ) {
        let KvShape { d, h, cols, len } = shape;
        let dh = d / h;
        for hh in 0..h {
            let row = &mut scores[hh * cols..hh * cols + len];
            row.fill(0.0);
            for i in hh * dh..(hh + 1) * dh {
                let k = &kt[i * cols..i * cols + len];
                for (s, &b) in row.iter_mut().zip(k) {
                    *s += q[i] * f32_of(b);
                }
            }
            for s in row.iter_mut() {
                *s *= scale;
            }
        }
    }

    pub(in crate::kernels) fn mix(w: &[f32], v: &[u16], shape: KvShape, out: &mut [f32]) {
        let KvShape { d, h, cols, len } = shape;
        let dh = d / h;
        out.fill(0.0);
        for t in 0..len {
            let vt = &v[t * d..(t + 1) * d];
            for (i, (o, &b)) in out.iter_mut().zip(vt).enumerate() {
                *o += w[i / dh * cols + t] * f32_of(b);
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
pub(super) mod x86 {
    use super::KvShape;
    use std::arch::x86_64::*;

    /// 16 values (`lanes <= 16` of them read) as f16 bits.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn half16(src: *const f32, lanes: usize) -> [u16; 16] {
        let m = ((1u32 << lanes) - 1) as __mmask16;
        let mut out = [0u16; 16];
        // SAFETY: the masked load reads `lanes` values from `src` (the caller's promise);
        // the store writes the 32 bytes of `out`.
        unsafe {
            let x = _mm512_maskz_loadu_ps(m, src);
            let hx = _mm512_cvtps_ph::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(x);
            _mm256_storeu_si256(out.as_mut_ptr() as *mut __m256i, hx);
        }
        out
    }

    #[target_feature(enable = "avx512f")]
    pub(in crate::kernels) unsafe fn to_half(src: &[f32], dst: &mut [u16]) {
        for (s, d) in src.chunks(16).zip(dst.chunks_mut(16)) {
            // SAFETY: `s` holds `s.len()` values.
            let h = unsafe { half16(s.as_ptr(), s.len()) };
            d.copy_from_slice(&h[..d.len()]);
        }
    }

    #[target_feature(enable = "avx512f")]
    pub(in crate::kernels) unsafe fn to_half_strided(
        src: &[f32],
        dst: &mut [u16],
        stride: usize,
        offset: usize,
    ) {
        for (c, s) in src.chunks(16).enumerate() {
            // SAFETY: `s` holds `s.len()` values.
            let h = unsafe { half16(s.as_ptr(), s.len()) };
            for (l, &x) in h[..s.len()].iter().enumerate() {
                dst[(16 * c + l) * stride + offset] = x;
            }
        }
    }

    /// As [`super::portable::scores`]: per (head, 16-slot block) one accumulator, summed
    /// over the head's elements in order; two blocks and up to four heads at a time.
    #[target_feature(enable = "avx512f")]
    pub(in crate::kernels) unsafe fn scores(
        q: &[f32],
        kt: &[u16],
        shape: KvShape,
        scale: f32,
        scores: &mut [f32],
    ) {
        let KvShape { d, h, cols, len } = shape;
        let dh = d / h;
        let blocks = len.div_ceil(16);
        let mut b0 = 0;
        while b0 < blocks {
            let nb = (blocks - b0).min(2);
            let mut h0 = 0;
            while h0 < h {
                let nh = if h - h0 >= 4 { 4 } else { 1 };
                // SAFETY: the tile's heads and blocks lie inside `q`, `kt` and `scores`
                // (extents checked by `attend`).
                unsafe {
                    match (nb, nh) {
                        (2, 4) => tile::<2, 4>(q, kt, cols, dh, scale, scores, b0, h0),
                        (2, _) => tile::<2, 1>(q, kt, cols, dh, scale, scores, b0, h0),
                        (_, 4) => tile::<1, 4>(q, kt, cols, dh, scale, scores, b0, h0),
                        _ => tile::<1, 1>(q, kt, cols, dh, scale, scores, b0, h0),
                    }
                }
                h0 += nh;
            }
            b0 += nb;
        }
    }

    /// Scores of heads `[h0, h0 + H)` at slots `[16 b0, 16 (b0 + B))`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn tile<const B: usize, const H: usize>(
        q: &[f32],
        kt: &[u16],
        cols: usize,
        dh: usize,
        scale: f32,
        scores: &mut [f32],
        b0: usize,
        h0: usize,
    ) {
        let mut acc = [[_mm512_setzero_ps(); B]; H];
        // SAFETY: (whole body) element `(hh * dh + j)` of `q` and its key row of `cols`
        // slots exist for every head of the tile; slots `16 (b0 + b) + 16 <= cols`.
        unsafe {
            let kp = kt.as_ptr().add(16 * b0);
            for j in 0..dh {
                for (g, a) in acc.iter_mut().enumerate() {
                    let i = (h0 + g) * dh + j;
                    let x = _mm512_set1_ps(*q.get_unchecked(i));
                    let row = kp.add(i * cols);
                    for (b, ab) in a.iter_mut().enumerate() {
                        let k =
                            _mm512_cvtph_ps(_mm256_loadu_si256(row.add(16 * b) as *const __m256i));
                        *ab = _mm512_add_ps(*ab, _mm512_mul_ps(x, k));
                    }
                }
            }
            let sv = _mm512_set1_ps(scale);
            for (g, a) in acc.iter().enumerate() {
                let dst = scores.as_mut_ptr().add((h0 + g) * cols + 16 * b0);
                for (b, &ab) in a.iter().enumerate() {
                    _mm512_storeu_ps(dst.add(16 * b), _mm512_mul_ps(ab, sv));
                }
            }
        }
    }

    /// As [`super::portable::mix`], 16 elements per vector (a head is whole vectors), up to
    /// eight vectors of the output at a time, summed over the slots in order.
    #[target_feature(enable = "avx512f")]
    pub(in crate::kernels) unsafe fn mix(w: &[f32], v: &[u16], shape: KvShape, out: &mut [f32]) {
        let vecs = shape.d / 16;
        let mut c0 = 0;
        while c0 < vecs {
            let nc = (vecs - c0).min(8);
            // SAFETY: the vectors `[c0, c0 + nc)` lie inside every value row and `out`.
            unsafe {
                match nc {
                    1 => mix_tile::<1>(w, v, shape, out, c0),
                    2 => mix_tile::<2>(w, v, shape, out, c0),
                    3 => mix_tile::<3>(w, v, shape, out, c0),
                    4 => mix_tile::<4>(w, v, shape, out, c0),
                    5 => mix_tile::<5>(w, v, shape, out, c0),
                    6 => mix_tile::<6>(w, v, shape, out, c0),
                    7 => mix_tile::<7>(w, v, shape, out, c0),
                    _ => mix_tile::<8>(w, v, shape, out, c0),
                }
            }
            c0 += nc;
        }
    }

    /// Output vectors `[c0, c0 + C)`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn mix_tile<const C: usize>(
        w: &[f32],
        v: &[u16],
        shape: KvShape,
        out: &mut [f32],
        c0: usize,
    ) {
        let KvShape { d, h, cols, len } = shape;
        let dh = d / h;
        let heads: [usize; C] = std::array::from_fn(|c| (c0 + c) * 16 / dh * cols);
        let mut acc = [_mm512_setzero_ps(); C];
        // SAFETY: (whole body) slot `t < len` has a value row of `d` elements and a weight
        // in every head's row of `w`; the vectors lie inside the row and `out`.
        unsafe {
            let vp = v.as_ptr().add(16 * c0);
            for t in 0..len {
                let row = vp.add(t * d);
                for (c, a) in acc.iter_mut().enumerate() {
                    let x = _mm512_set1_ps(*w.get_unchecked(heads[c] + t));
                    let y = _mm512_cvtph_ps(_mm256_loadu_si256(row.add(16 * c) as *const __m256i));
                    *a = _mm512_add_ps(*a, _mm512_mul_ps(x, y));
                }
            }
            let dst = out.as_mut_ptr().add(16 * c0);
            for (c, &a) in acc.iter().enumerate() {
                _mm512_storeu_ps(dst.add(16 * c), a);
            }
        }
    }
}
