//! The Mamba mixer's kernels on raw memory: the causal depthwise conv with SiLU and the
//! selective scan (AVX-512 / AVX2 where available), and the fast scalar functions they use.

use rayon::prelude::*;

/// Causal depthwise conv + SiLU over the x-half of `xz [batch, frames, 2 di]` with tap-major weights
/// `w [k, di]`, continuing `conv_state [b, di, k]`; returns `u [batch, frames, di]` and leaves the last
/// `k` inputs in `conv_state`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn causal_conv_silu(
    xz: &[f32],
    b: usize,
    t: usize,
    di: usize,
    w: &[f32],
    bias: &[f32],
    k: usize,
    conv_states: &mut [&mut [f32]],
) -> Vec<f32> {
    let mut u = vec![0f32; b * t * di];
    let row = 2 * di;
    for bi in 0..b {
        let xs = &xz[bi * t * row..(bi + 1) * t * row];
        let state: &mut [f32] = conv_states[bi];
        let out = &mut u[bi * t * di..(bi + 1) * t * di];
        if t == 1 && k >= 1 {
            // One frame (a live session's step): per channel, the same sum in the same order
            // as below (bias, then the state's last k - 1 inputs, then x), reading the
            // channel's k state values together.
            let x = &xs[..di];
            for (c, (o, ch)) in out.iter_mut().zip(state.chunks_exact(k)).enumerate() {
                let mut v = bias[c];
                for j in 0..k - 1 {
                    v += w[j * di + c] * ch[j + 1];
                }
                *o = v + w[(k - 1) * di + c] * x[c];
            }
            for v in out.iter_mut() {
                *v = silu(*v);
            }
        } else {
            // x at time tau (tau may be negative: then it comes from the state,
            // state[k + tau]).
            for ti in 0..t {
                let o = &mut out[ti * di..(ti + 1) * di];
                o.copy_from_slice(bias);
                for j in 0..k {
                    let tau = ti as isize - (k as isize - 1) + j as isize;
                    let wj = &w[j * di..(j + 1) * di];
                    if tau >= 0 {
                        let xrow = &xs[tau as usize * row..tau as usize * row + di];
                        for ((o, &wv), &xv) in o.iter_mut().zip(wj).zip(xrow) {
                            *o += wv * xv;
                        }
                    } else {
                        let si = (k as isize + tau) as usize;
                        for c in 0..di {
                            o[c] += wj[c] * state[c * k + si];
                        }
                    }
                }
                for v in o.iter_mut() {
                    *v = silu(*v);
                }
            }
        }
        shift_in(state, xs, row, t, k);
    }
    u
}

/// Leaves in a conv state `[di, k]` the last `k` inputs of [old state, the `t` new frames of
/// `xs` (row stride `row`, channel `c` at offset `c`)], in place, channel by channel.
fn shift_in(state: &mut [f32], xs: &[f32], row: usize, t: usize, k: usize) {
    if k == 0 {
        return;
    }
    for (c, ch) in state.chunks_exact_mut(k).enumerate() {
        // Slot j holds input t - k + j: from the old state while that is negative.
        let kept = k.saturating_sub(t);
        ch.copy_within(k - kept.., 0);
        for (j, slot) in ch.iter_mut().enumerate().skip(kept) {
            *slot = xs[(t + j - k) * row + c];
        }
    }
}

pub(crate) struct ScanIo<'a> {
    /// `[batch, frames, di]` conv output after SiLU
    pub(crate) u: &'a [f32],
    /// `[batch, frames, di]` dt_proj output (bias included), before softplus
    pub(crate) dt: &'a [f32],
    /// `[batch, frames, r + 2n]` x_proj output: `[dt_low | B | C]`
    pub(crate) xd: &'a [f32],
    /// `[batch, frames, 2 di]` in_proj output; the gate z is the second half
    pub(crate) xz: &'a [f32],
    pub(crate) batch: usize,
    pub(crate) frames: usize,
    pub(crate) d_inner: usize,
    pub(crate) d_state: usize,
    pub(crate) dt_rank: usize,
}

/// Channels per parallel task of the scan (and per tile of the SSM state).
const SCAN_BLOCK: usize = 64;

/// f32 lanes of one AVX-512 register: the scan's inner loops run over chunks of this many.
const LANES: usize = 16;

/// One sequence's tiled state -> `[d_inner, d_state]`.
pub(crate) fn tiled_to_standard(tiled: &[f32], di: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; di * n];
    for (blk, tile) in tiled.chunks(SCAN_BLOCK * n).enumerate() {
        let w = tile.len() / n;
        for k in 0..n {
            for j in 0..w {
                out[(blk * SCAN_BLOCK + j) * n + k] = tile[k * w + j];
            }
        }
    }
    out
}

/// `[d_inner, d_state]` -> one sequence's tiled state.
pub(crate) fn standard_to_tiled(standard: &[f32], di: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; di * n];
    for (blk, tile) in out.chunks_mut(SCAN_BLOCK * n).enumerate() {
        let w = tile.len() / n;
        for k in 0..n {
            for j in 0..w {
                tile[k * w + j] = standard[(blk * SCAN_BLOCK + j) * n + k];
            }
        }
    }
    out
}

/// Selective scan with softplus on dt, `D` skip and `silu(z)` gating; `ssm[b]` (`[di, n]`)
/// is sequence `b`'s state before the chunk on entry and after it on return.
/// Returns `y [batch, frames, di]`.
pub(crate) fn selective_scan(
    io: &ScanIo,
    a_t: &[f32],
    d_skip: &[f32],
    ssm: &mut [&mut [f32]],
) -> Vec<f32> {
    let (b, t, di, n) = (io.batch, io.frames, io.d_inner, io.d_state);
    let blocks = di.div_ceil(SCAN_BLOCK);
    // Each task owns a contiguous slice of the state: batch bi, channels [c0, c1).
    let mut tasks: Vec<(usize, usize, &mut [f32])> = Vec::with_capacity(b * blocks);
    for (bi, state_b) in ssm.iter_mut().enumerate() {
        for (blk, chunk) in state_b.chunks_mut(SCAN_BLOCK * n).enumerate() {
            tasks.push((bi, blk * SCAN_BLOCK, chunk));
        }
    }
    let run = |(bi, c0, state): &mut (usize, usize, &mut [f32])| -> (usize, usize, Vec<f32>) {
        let y = scan_block_dispatch(io, a_t, d_skip, *bi, *c0, state);
        (*bi, *c0, y)
    };
    let work = b * t * di * n;
    let parts: Vec<(usize, usize, Vec<f32>)> = if work >= 1 << 16 && tasks.len() > 1 {
        tasks.par_iter_mut().map(run).collect()
    } else {
        tasks.iter_mut().map(run).collect()
    };
    let mut y = vec![0f32; b * t * di];
    for (bi, c0, part) in parts {
        let width = part.len() / t.max(1);
        for ti in 0..t {
            let dst = (bi * t + ti) * di + c0;
            y[dst..dst + width].copy_from_slice(&part[ti * width..(ti + 1) * width]);
        }
    }
    y
}

/// Scans channels `[c0, c0 + state.len() / n)` of sequence `bi`; returns `y [t, width]`.
///
/// The loops run over channels innermost (state held as `[n, width]`), so they vectorise
/// with no reduction inside a vector; the sum over the state index keeps the reference order.
#[inline(always)]
pub(crate) fn scan_block(
    io: &ScanIo,
    a_t: &[f32],
    d_skip: &[f32],
    bi: usize,
    c0: usize,
    state: &mut [f32],
) -> Vec<f32> {
    let (t, di, n) = (io.frames, io.d_inner, io.d_state);
    let width = state.len() / n;
    let mut y = vec![0f32; t * width];
    // The block's state tile, [n, width].
    let st = state;
    let xd_row = io.dt_rank + 2 * n;
    let mut delta = vec![0f32; width];
    let mut du = vec![0f32; width];
    for ti in 0..t {
        let base = bi * t + ti;
        let row = &io.xd[base * xd_row + io.dt_rank..base * xd_row + xd_row];
        let (bm, cm) = row.split_at(n);
        let u = &io.u[base * di + c0..base * di + c0 + width];
        let dt = &io.dt[base * di + c0..base * di + c0 + width];
        for j in 0..width {
            delta[j] = softplus(dt[j]);
            du[j] = delta[j] * u[j];
        }
        let out = &mut y[ti * width..(ti + 1) * width];
        for k in 0..n {
            let (bk, ck) = (bm[k], cm[k]);
            let ak = &a_t[k * di + c0..k * di + c0 + width];
            let sk = &mut st[k * width..(k + 1) * width];
            // Fixed 16-lane chunks: the compiler keeps these in vector registers (a plain
            // loop over the slices fell back to scalar code behind its overlap checks).
            let mut lanes = out
                .chunks_exact_mut(LANES)
                .zip(sk.chunks_exact_mut(LANES))
                .zip(ak.chunks_exact(LANES))
                .zip(delta.chunks_exact(LANES).zip(du.chunks_exact(LANES)));
            for (((o, s), a), (d, u)) in &mut lanes {
                let (o, s): (&mut [f32; LANES], &mut [f32; LANES]) = (
                    o.try_into().expect("lane chunk"),
                    s.try_into().expect("lane chunk"),
                );
                let (a, d, u): (&[f32; LANES], &[f32; LANES], &[f32; LANES]) = (
                    a.try_into().expect("lane chunk"),
                    d.try_into().expect("lane chunk"),
                    u.try_into().expect("lane chunk"),
                );
                for j in 0..LANES {
                    let v = fast_exp(d[j] * a[j]) * s[j] + u[j] * bk;
                    s[j] = v;
                    o[j] += v * ck;
                }
            }
            let done = width - width % LANES;
            for j in done..width {
                let v = fast_exp(delta[j] * ak[j]) * sk[j] + du[j] * bk;
                sk[j] = v;
                out[j] += v * ck;
            }
        }
        let z = &io.xz[base * 2 * di + di + c0..base * 2 * di + di + c0 + width];
        let dd = &d_skip[c0..c0 + width];
        for j in 0..width {
            out[j] = (out[j] + dd[j] * u[j]) * silu(z[j]);
        }
    }
    y
}

/// [`scan_block`] compiled for the widest vector unit the CPU has.
pub(crate) fn scan_block_dispatch(
    io: &ScanIo,
    a: &[f32],
    d_skip: &[f32],
    bi: usize,
    c0: usize,
    state: &mut [f32],
) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512(
            io: &ScanIo,
            a: &[f32],
            d: &[f32],
            bi: usize,
            c0: usize,
            s: &mut [f32],
        ) -> Vec<f32> {
            scan_block(io, a, d, bi, c0, s)
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2(
            io: &ScanIo,
            a: &[f32],
            d: &[f32],
            bi: usize,
            c0: usize,
            s: &mut [f32],
        ) -> Vec<f32> {
            scan_block(io, a, d, bi, c0, s)
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the features the function was compiled for.
            return unsafe { avx512(io, a, d_skip, bi, c0, state) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            return unsafe { avx2(io, a, d_skip, bi, c0, state) };
        }
    }
    scan_block(io, a, d_skip, bi, c0, state)
}

/// `e^x` to about one ulp for `x` in `[-87, 88]` (clamped outside), branch-free so that loops
/// over it vectorise: `2^n e^r` with `r` in `[-ln2/2, ln2/2]` and a degree-6 Taylor polynomial.
#[inline(always)]
pub(crate) fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting rounds to an integer
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // SAFETY: n is an integer in [-126, 127] (x was clamped), representable as i32.
    let n_int: i32 = unsafe { n.to_int_unchecked() };
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    p * scale
}

#[inline(always)]
pub(crate) fn silu(x: f32) -> f32 {
    x / (1.0 + fast_exp(-x))
}

/// PyTorch's softplus (beta 1, threshold 20) as `max(x, 0) + log1p(exp(-|x|))`, which equals
/// `x` in f32 above 20 and vectorises (no branch).
#[inline(always)]
pub(crate) fn softplus(x: f32) -> f32 {
    x.max(0.0) + fast_log1p(fast_exp(-x.abs()))
}

/// `ln(1 + y)` for `y` in `[0, 1]` to ~1e-8: `2 atanh(s)` with `s = y / (2 + y) <= 1/3`.
#[inline(always)]
pub(crate) fn fast_log1p(y: f32) -> f32 {
    let s = y / (2.0 + y);
    let s2 = s * s;
    let p = 1.0
        + s2 * (1.0 / 3.0
            + s2 * (1.0 / 5.0
                + s2 * (1.0 / 7.0 + s2 * (1.0 / 9.0 + s2 * (1.0 / 11.0 + s2 * (1.0 / 13.0))))));
    2.0 * s * p
}
