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
//! mixer's depthwise conv and selective scan, [`scan_diff`] the scan of its training formulation
//! as one differentiable op, [`diff_ops`] the training formulations' bias add and LayerNorm, [`conv_diff`] their
//! `Conv1d`.

use std::sync::OnceLock;

use candle_core::Result;

pub(crate) mod conv_diff;
pub(crate) mod diff_ops;
pub(crate) mod scan;
pub(crate) mod scan_diff;
mod small;

pub(crate) use small::HalfWeight;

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
pub(crate) fn matmul_weight(mut p: MatMul<'_>, half: &OnceLock<Option<HalfWeight>>) -> Result<()> {
    let g = p.checked()?;
    if g.m <= small::max_rows() && p.rhs_cs == 1 && p.rhs_rs == p.n {
        let w = &p.rhs[..p.k * p.n];
        if let Some(hw) = half.get_or_init(|| HalfWeight::exact(w, p.k, p.n)) {
            // SAFETY: as in `matmul`; `hw` is the f16 copy of this row-major `[k, n]` weight.
            if unsafe { small::run_half(g.m, g.lhs, g.lhs_rs, hw, g.dst, g.dst_rs, g.accumulate) } {
                return Ok(());
            }
        }
    }
    // SAFETY: as in `matmul`.
    unsafe { sgemm_scaled(&g, 1.0) }
}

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
