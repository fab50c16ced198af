//! The matrix-product kernels on raw memory, behind a safe, extent-checked API.
//!
//! Every product of the inference path goes through [`matmul`] (or [`matmul_weight`] for a
//! layer's own weight, which may use its exact f16 copy): `dst[m, n] (+)= scale * lhs[m, k] *
//! rhs[k, n]` over slices with row strides. The extents are checked against the slices before
//! any raw-memory kernel runs, and the borrow rules keep `dst` apart from the inputs, so no
//! caller outside this module writes `unsafe`.
//!
//! Below it: gemm's kernels, split into one single-threaded block per rayon thread, and
//! [`small`], the few-row kernels of the batched streaming steps. [`scan`] holds the Mamba
//! mixer's depthwise conv and selective scan, [`scan_diff`] the scan of its training
//! formulation as one differentiable op, [`diff_ops`] the training formulations' bias add and
//! LayerNorm, [`conv_diff`] their `Conv1d`. [`kv`] is the streaming layers' single-query
//! attention over their f16 key/value caches. [`bf16`] is the opt-in reduced-precision product
//! ([`set_reduced_precision`]).

use std::sync::OnceLock;

use candle_core::Result;

mod bf16;
pub(crate) mod conv_diff;
pub(crate) mod diff_ops;
pub(crate) mod kv;
pub(crate) mod scan;
pub(crate) mod scan_diff;
mod small;

pub(crate) use small::HalfWeight;

use std::sync::atomic::{AtomicBool, Ordering};

/// Whether products with a layer's weight run in bfloat16 ([`set_reduced_precision`]).
static REDUCED: AtomicBool = AtomicBool::new(false);

/// Turns the opt-in reduced-precision mode on or off for this process: while it is on, every
/// product with a layer's own weight (linear layers, and the whole-sequence convolutions)
/// rounds both operands to bfloat16 and sums in f32 on AVX-512 BF16 (about 3.5x the f32 rate
/// per core on the reference machine). It is lossy (docs/BENCHMARKS.md measures it against
/// the official fixtures) and off by default; the server never turns it on. Returns whether
/// the mode is now as asked: turning it on fails (false, nothing changes) on a CPU without
/// AVX-512 BF16.
pub fn set_reduced_precision(on: bool) -> bool {
    if on && !bf16::available() {
        return false;
    }
    REDUCED.store(on, Ordering::Release);
    true
}

/// Whether the reduced-precision mode is on ([`set_reduced_precision`]).
pub fn reduced_precision() -> bool {
    REDUCED.load(Ordering::Acquire)
}

/// Shortest sum a product needs to go through the bfloat16 kernel.
const BF16_MIN_K: usize = 128;

/// A layer's copies of its weight for the kernels, each built on first use: the f16 copy of
/// the few-row kernel (when exact) and the packed bfloat16 copy of the reduced-precision mode.
#[derive(Default)]
pub(crate) struct WeightCopies {
    half: OnceLock<Option<HalfWeight>>,
    bf16: OnceLock<bf16::Bf16Weight>,
}

impl std::fmt::Debug for WeightCopies {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WeightCopies")
            .field("half", &self.half.get().map(Option::is_some))
            .field("bf16", &self.bf16.get().is_some())
            .finish()
    }
}

/// Runs `g` (whose rhs is a layer's weight) in bfloat16 if the reduced-precision mode is on;
/// false (nothing done) otherwise.
///
/// # Safety
/// As [`sgemm_scaled`].
unsafe fn try_bf16(g: &Gemm, rhs: &[f32], copies: &WeightCopies, scale: f32) -> bool {
    // Thin products (short sums or few columns) are bound by memory, not by multiplies:
    // rounding their activations would cost more than it saves.
    if !reduced_precision() || g.m == 0 || g.n < 32 || g.k < BF16_MIN_K {
        return false;
    }
    let (rs, cs) = (g.rhs_rs as usize, g.rhs_cs as usize);
    let w = copies
        .bf16
        .get_or_init(|| bf16::Bf16Weight::pack(rhs, g.k, g.n, rs, cs));
    if !w.fits(g.k, g.n) {
        return false;
    }
    let threads = rayon::current_num_threads().max(1);
    let panels = bf16::panels(g.n);
    if threads == 1 || g.m * g.n * g.k < PARALLEL_MACS || (panels < 2 && g.m < 24) {
        // SAFETY: forwarded; `w` is this product's rhs packed; the mode is only on when the
        // CPU has the kernel's features.
        unsafe { bf16::run(g, w, scale, 0..g.m, 0..panels) };
        return true;
    }
    rayon::scope(|s| {
        if panels >= 2 * threads || g.m < 24 {
            // Column panels, one share per thread: each thread reads only its share of the
            // weight.
            let share = panels.div_ceil(threads);
            for start in (0..panels).step_by(share) {
                let end = (start + share).min(panels);
                s.spawn(move |_| {
                    // SAFETY: as above; the shares' dst columns are disjoint.
                    unsafe { bf16::run(g, w, scale, 0..g.m, start..end) }
                });
            }
        } else {
            // Row blocks, one per thread.
            let block = g.m.div_ceil(threads);
            for start in (0..g.m).step_by(block) {
                let end = (start + block).min(g.m);
                s.spawn(move |_| {
                    // SAFETY: as above; the blocks' dst rows are disjoint.
                    unsafe { bf16::run(g, w, scale, start..end, 0..panels) }
                });
            }
        }
    });
    true
}

#[cfg(test)]
mod tests;

/// Rows up to which products run through the few-row kernel of this CPU (0 when it has none,
/// or `MAMBATALK_FEW_ROW_KERNEL=off`): up to that many sessions per step, a session's frames
/// do not depend, bit for bit, on which other sessions it is stepped with.
pub fn few_row_kernel_rows() -> usize {
    small::max_rows()
}

/// One f32 matrix product over slices: `dst[m, n] (+)= scale * lhs[m, k] * rhs[k, n]`.
/// Element `(i, j)` of `dst` is `dst[i * dst_rs + j]`, `(i, kk)` of `lhs` is
/// `lhs[i * lhs_rs + kk]`, `(kk, j)` of `rhs` is `rhs[kk * rhs_rs + j * rhs_cs]` (a transposed
/// weight is `rhs_rs = 1, rhs_cs = k`).
#[derive(Debug)]
pub(crate) struct MatMul<'a> {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub dst: &'a mut [f32],
    pub dst_rs: usize,
    pub lhs: &'a [f32],
    pub lhs_rs: usize,
    pub rhs: &'a [f32],
    pub rhs_rs: usize,
    pub rhs_cs: usize,
    /// Add to `dst` instead of overwriting it.
    pub accumulate: bool,
}

impl MatMul<'_> {
    /// Checks that every element the product touches lies inside its slice and that the rows
    /// of `dst` do not overlap; then describes the product as raw memory.
    fn checked(&mut self) -> Result<Gemm> {
        let (m, n, k) = (self.m, self.n, self.k);
        // One past the last element of a strided `rows x cols` view (0 when empty).
        let extent = |rows: usize, cols: usize, rs: usize, cs: usize| -> Option<usize> {
            if rows == 0 || cols == 0 {
                return Some(0);
            }
            (rows - 1)
                .checked_mul(rs)?
                .checked_add((cols - 1).checked_mul(cs)?)?
                .checked_add(1)
        };
        let fits = |need: Option<usize>, len: usize| need.is_some_and(|e| e <= len);
        if !fits(extent(m, n, self.dst_rs, 1), self.dst.len())
            || (m > 1 && n > self.dst_rs)
            || !fits(extent(m, k, self.lhs_rs, 1), self.lhs.len())
            || !fits(extent(k, n, self.rhs_rs, self.rhs_cs), self.rhs.len())
            || isize::try_from(self.rhs_rs).is_err()
            || isize::try_from(self.rhs_cs).is_err()
        {
            candle_core::bail!(
                "matmul {m}x{n}x{k}: operands of {} / {} / {} values with row strides {} / {} / \
                 ({}, {}) are too short",
                self.dst.len(),
                self.lhs.len(),
                self.rhs.len(),
                self.dst_rs,
                self.lhs_rs,
                self.rhs_rs,
                self.rhs_cs
            );
        }
        Ok(Gemm {
            m,
            n,
            k,
            dst: self.dst.as_mut_ptr(),
            dst_rs: self.dst_rs,
            lhs: self.lhs.as_ptr(),
            lhs_rs: self.lhs_rs,
            rhs: self.rhs.as_ptr(),
            rhs_rs: self.rhs_rs as isize,
            rhs_cs: self.rhs_cs as isize,
            accumulate: self.accumulate,
        })
    }
}

/// [`matmul`] of a layer's own weight (any strides) in a whole-sequence pass: in bfloat16
/// when the reduced-precision mode is on ([`set_reduced_precision`]), else exactly
/// [`matmul`]. `copies` must belong to this weight.
pub(crate) fn matmul_layer(mut p: MatMul<'_>, copies: &WeightCopies) -> Result<()> {
    let g = p.checked()?;
    // SAFETY: as in `matmul`; `p.rhs` is this layer's weight, whose copies `copies` holds.
    if unsafe { try_bf16(&g, p.rhs, copies, 1.0) } {
        return Ok(());
    }
    // SAFETY: as in `matmul`.
    unsafe { sgemm_scaled(&g, 1.0) }
}

/// Runs the product `p` with `dst (+)= scale * lhs * rhs`; an error (before anything is
/// written) when an operand is shorter than its extents.
pub(crate) fn matmul(mut p: MatMul<'_>, scale: f32) -> Result<()> {
    let g = p.checked()?;
    // SAFETY: `checked` verified that every element of the product lies inside its slice and
    // that the rows of `dst` are disjoint; `dst` is a `&mut` borrow, so it cannot alias the
    // inputs; the slices outlive the call.
    unsafe { sgemm_scaled(&g, scale) }
}

/// Runs `p`, whose rhs is a layer's own row-major weight `[k, n]`, through the weight's f16
/// copy in `half` when the product is small enough for the few-row kernel and the weight is
/// exactly representable in f16 (the copy is built on the first such call), else as
/// [`matmul`]. `half` must belong to this weight.
pub(crate) fn matmul_weight(mut p: MatMul<'_>, copies: &WeightCopies) -> Result<()> {
    let g = p.checked()?;
    // SAFETY: as in `matmul`; `p.rhs` is this layer's weight, whose copies `copies` holds.
    if unsafe { try_bf16(&g, p.rhs, copies, 1.0) } {
        return Ok(());
    }
    let half = &copies.half;
    let max = small::max_rows();
    if max > 0 && g.m <= BLOCKED_ROWS * max && p.rhs_cs == 1 && p.rhs_rs == p.n {
        let w = &p.rhs[..p.k * p.n];
        if let Some(hw) = half.get_or_init(|| HalfWeight::exact(w, p.k, p.n)) {
            // Taller products in equal blocks of at most `max` rows: the kernel computes each
            // row alike whatever the block, and the f16 weight stays in cache between blocks.
            let blocks = g.m.div_ceil(max).max(1);
            let rows = g.m.div_ceil(blocks);
            let mut r0 = 0;
            while r0 < g.m {
                let m = rows.min(g.m - r0);
                // SAFETY: as in `matmul`: rows `r0..r0 + m` of a checked product are inside
                // `lhs` and `dst`; `hw` is the f16 copy of this row-major `[k, n]` weight.
                let done = unsafe {
                    small::run_half(
                        m,
                        g.lhs.add(r0 * g.lhs_rs),
                        g.lhs_rs,
                        hw,
                        g.dst.add(r0 * g.dst_rs),
                        g.dst_rs,
                        g.accumulate,
                    )
                };
                if !done {
                    break;
                }
                r0 += m;
            }
            if r0 == g.m {
                return Ok(());
            }
            if r0 > 0 {
                // A block was refused after others ran (the kernel's limits are fixed, so
                // this cannot happen): the product is half done; say so rather than redo it.
                candle_core::bail!("few-row kernel refused a block of a blocked product");
            }
        }
    }
    // SAFETY: as in `matmul`.
    unsafe { sgemm_scaled(&g, 1.0) }
}

/// Products of up to this many times the few-row kernel's rows run through it in blocks
/// (a server worker's batch of live sessions); taller ones go to gemm.
const BLOCKED_ROWS: usize = 4;

/// One f32 matrix product `dst[m, n] (+)= lhs[m, k] * rhs[k, n]`; `lhs` has unit column
/// stride, `rhs` any strides (a transposed weight is `rhs_rs = 1, rhs_cs = k`).
#[derive(Clone, Copy)]
struct Gemm {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub dst: *mut f32,
    pub dst_rs: usize,
    pub lhs: *const f32,
    pub lhs_rs: usize,
    pub rhs: *const f32,
    pub rhs_rs: isize,
    pub rhs_cs: isize,
    /// Add to `dst` instead of overwriting it.
    pub accumulate: bool,
}

/// Below this many multiply-adds a product runs on one thread.
const PARALLEL_MACS: usize = 1 << 20;

// SAFETY: a `Gemm` is a description of memory the caller guarantees valid for the call;
// the blocks handed to threads write disjoint parts of `dst` and only read the inputs.
unsafe impl Send for Gemm {}
// SAFETY: as for `Send`: shared references to a `Gemm` only read its description.
unsafe impl Sync for Gemm {}

/// Runs `dst (+)= scale * lhs * rhs`, split into one block per rayon thread along its longer
/// output dimension, each block a single-threaded GEMM (gemm's own threading is slow for the
/// thin shapes of this model: 64-row products ran slower on two threads than on one).
///
/// # Safety
/// The pointers must describe valid, non-overlapping (dst vs inputs) matrices of the given
/// shapes and strides, with disjoint `dst` rows.
unsafe fn sgemm_scaled(g: &Gemm, scale: f32) -> Result<()> {
    // SAFETY: forwarded from the caller.
    if unsafe { small::try_run(g, scale) } {
        return Ok(());
    }
    if g.m == 1 && g.n > 1 {
        // SAFETY: forwarded from the caller.
        return unsafe { sgemm_one_row(g, scale) };
    }
    let threads = rayon::current_num_threads().max(1);
    let macs = g.m * g.n * g.k;
    let one = |m0: usize, m1: usize, n0: usize, n1: usize| {
        // SAFETY: the block [m0, m1) x [n0, n1) of a valid product is a valid product.
        unsafe {
            gemm::gemm(
                m1 - m0,
                n1 - n0,
                g.k,
                g.dst.add(m0 * g.dst_rs + n0),
                1,
                g.dst_rs as isize,
                g.accumulate,
                g.lhs.add(m0 * g.lhs_rs),
                1,
                g.lhs_rs as isize,
                g.rhs.offset(n0 as isize * g.rhs_cs),
                g.rhs_cs,
                g.rhs_rs,
                1.0,
                scale,
                false,
                false,
                false,
                gemm::Parallelism::None,
            )
        }
    };
    if threads == 1 || macs < PARALLEL_MACS || g.m == 0 || g.n == 0 {
        one(0, g.m, 0, g.n);
        return Ok(());
    }
    let split_rows = g.m >= g.n;
    let len = if split_rows { g.m } else { g.n };
    // Column blocks stay multiples of 16 (one AVX-512 register) where possible.
    let align = if split_rows { 1 } else { 16 };
    let block = len.div_ceil(threads).div_ceil(align) * align;
    rayon::scope(|s| {
        for start in (0..len).step_by(block.max(1)) {
            let end = (start + block).min(len);
            let one = &one;
            s.spawn(move |_| {
                if split_rows {
                    one(start, end, 0, g.n)
                } else {
                    one(0, g.m, start, end)
                }
            });
        }
    });
    Ok(())
}

/// [`sgemm_scaled`] of a one-row product.
///
/// # Safety
/// As [`sgemm_scaled`], with `g.m == 1`.
unsafe fn sgemm_one_row(g: &Gemm, scale: f32) -> Result<()> {
    // gemm takes a matrix-vector path for one row, with another summation order than its
    // matrix kernels: compute two identical rows instead, so that a row's result never
    // depends on how many rows are in the batch (a streaming session stepped alone equals
    // the same session stepped with others).
    let mut lhs2 = Vec::with_capacity(2 * g.k);
    // SAFETY: lhs row 0 holds k values with unit column stride.
    let row = unsafe { std::slice::from_raw_parts(g.lhs, g.k) };
    lhs2.extend_from_slice(row);
    lhs2.extend_from_slice(row);
    let mut dst2 = vec![0f32; 2 * g.n];
    if g.accumulate {
        // SAFETY: dst row 0 holds n values with unit column stride.
        let d = unsafe { std::slice::from_raw_parts(g.dst, g.n) };
        dst2[..g.n].copy_from_slice(d);
        dst2[g.n..].copy_from_slice(d);
    }
    let g2 = Gemm {
        m: 2,
        dst: dst2.as_mut_ptr(),
        dst_rs: g.n,
        lhs: lhs2.as_ptr(),
        lhs_rs: g.k,
        ..*g
    };
    // SAFETY: g2 describes the two local buffers and the caller's rhs.
    unsafe { sgemm_scaled(&g2, scale)? };
    // SAFETY: as above.
    unsafe { std::slice::from_raw_parts_mut(g.dst, g.n) }.copy_from_slice(&dst2[..g.n]);
    Ok(())
}
