//! Attention on raw memory: the per-session [`KvCache`] of a streaming layer, one-query
//! attention over it, and the windowed and full scaled dot-product attention of the
//! whole-sequence inference path.

use super::*;
use crate::kernels::kv;

/// The keys and values of the last `window` frames of one attention layer of one stream
/// (`[len, d]` each), held in f16: the streaming model's attention is defined on keys and
/// values rounded to f16 (to nearest, ties to even), and its whole-sequence form rounds them
/// the same way ([`AttentionSpan::Causal`]). Rows are kept in a ring: once the window is
/// full, a new frame overwrites the oldest, so a push writes one row instead of moving the
/// window. Attention does not depend on the order of its keys (positions are added before
/// the projections), so [`Self::keys`] and [`Self::values`] hand out the rows in storage
/// order. Keys are stored transposed (`[d, cols]`, `cols` the window rounded up to 16) for
/// the attention kernel ([`crate::kernels::kv`]).
#[derive(Clone, Debug, PartialEq)]
pub struct KvCache {
    window: usize,
    d: usize,
    /// Slots per transposed key row: `window` rounded up to a multiple of 16.
    cols: usize,
    /// Keys as f16 bits, transposed: element `i` of slot `t` at `kt[i * cols + t]`.
    kt: Vec<u16>,
    /// Values as f16 bits, `[window, d]`.
    v: Vec<u16>,
    /// Slots filled.
    len: usize,
    /// Slot the next push writes once the window is full (the oldest row).
    next: usize,
}

impl KvCache {
    /// An empty cache of `window` frames of width `d`.
    pub fn new(window: usize, d: usize) -> Self {
        let window = window.max(1);
        let cols = window.div_ceil(16) * 16;
        Self {
            window,
            d,
            cols,
            kt: vec![0; d * cols],
            v: vec![0; window * d],
            len: 0,
            next: 0,
        }
    }

    /// Frames held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True before the first frame.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Bytes held (fixed: the whole window is allocated up front).
    pub fn size_bytes(&self) -> usize {
        (self.kt.capacity() + self.v.capacity()) * std::mem::size_of::<u16>()
    }

    /// The keys held, `[len, d]`, in storage (not time) order, as f32 (each exactly an f16
    /// number).
    pub fn keys(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.len * self.d);
        for t in 0..self.len {
            out.extend(
                (0..self.d).map(|i| half::f16::from_bits(self.kt[i * self.cols + t]).to_f32()),
            );
        }
        out
    }

    /// The values held, `[len, d]`, in the order of [`Self::keys`], as f32.
    pub fn values(&self) -> Vec<f32> {
        self.v[..self.len * self.d]
            .iter()
            .map(|&b| half::f16::from_bits(b).to_f32())
            .collect()
    }

    /// Appends one frame's key and value (rounded to f16), replacing the oldest beyond the
    /// window.
    pub fn push(&mut self, k: &[f32], v: &[f32]) -> Result<()> {
        if k.len() != self.d || v.len() != self.d {
            candle_core::bail!(
                "kv cache of width {} got rows of {} and {}",
                self.d,
                k.len(),
                v.len()
            );
        }
        let slot = if self.len < self.window {
            self.len += 1;
            self.len - 1
        } else {
            let s = self.next;
            self.next = (self.next + 1) % self.window;
            s
        };
        kv::to_half_strided(k, &mut self.kt, self.cols, slot);
        kv::to_half(v, &mut self.v[slot * self.d..(slot + 1) * self.d]);
        Ok(())
    }

    /// Hints the CPU to bring the cache's rows in from memory (see [`kv::prefetch`]).
    pub(super) fn prefetch(&self) {
        kv::prefetch(&self.kt, &self.v[..self.len * self.d]);
    }

    /// Attention of one query row `q [d]` over the rows held, all `h` heads, into `out [d]`
    /// (`scratch` is reused across calls).
    pub(super) fn attend(&self, q: &[f32], h: usize, scratch: &mut Vec<f32>, out: &mut [f32]) {
        kv::attend(
            q,
            &self.kt,
            &self.v,
            kv::KvShape {
                d: self.d,
                h,
                cols: self.cols,
                len: self.len,
            },
            scratch,
            out,
        );
    }
}

/// Keys and values `[rows, d]` read from `src` (row stride `rs`) and rounded to f16, as the
/// streaming caches hold them (row stride `d`).
fn rounded_rows(src: &[f32], rows: usize, d: usize, rs: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(rows * d);
    for r in 0..rows {
        out.extend(src[r * rs..r * rs + d].iter().map(|&x| kv::round_half(x)));
    }
    out
}

/// [`attention_raw`] restricted to `span`. For a causal window, queries go in blocks of
/// `window` frames, each against only the keys its block can see (cost linear in length).
pub(crate) fn attention_span_raw(a: &Heads, span: AttentionSpan) -> Result<Vec<f32>> {
    let AttentionSpan::Causal { window } = span else {
        return attention_raw(a, None);
    };
    let d = a.h * a.dh;
    let window = window.max(1);
    // The streaming caches hold keys and values in f16; so does this reference of theirs
    // (unless [`set_exact_kv_reference`] is on).
    let (k, v);
    let a = &if exact_kv_reference() {
        *a
    } else {
        k = rounded_rows(a.k, a.b * a.tk, d, a.kv_rs);
        v = rounded_rows(a.v, a.b * a.tk, d, a.kv_rs);
        Heads {
            k: &k,
            v: &v,
            kv_rs: d,
            ..*a
        }
    };
    let mut o = vec![0f32; a.b * a.tq * d];
    for bi in 0..a.b {
        let mut i0 = 0;
        while i0 < a.tq {
            let i1 = (i0 + window).min(a.tq);
            let k0 = (i0 + 1).saturating_sub(window);
            let k1 = i1.min(a.tk);
            if k1 <= k0 {
                candle_core::bail!("causal attention: query {i0} has no key (keys: {})", a.tk);
            }
            let bias: Vec<f32> = (i0..i1)
                .flat_map(|i| {
                    (k0..k1).map(move |j| {
                        if j <= i && j + window > i {
                            0.0
                        } else {
                            f32::NEG_INFINITY
                        }
                    })
                })
                .collect();
            let heads = Heads {
                q: &a.q[(bi * a.tq + i0) * a.q_rs..],
                k: &a.k[(bi * a.tk + k0) * a.kv_rs..],
                v: &a.v[(bi * a.tk + k0) * a.kv_rs..],
                b: 1,
                tq: i1 - i0,
                tk: k1 - k0,
                ..*a
            };
            let block = attention_raw(&heads, Some(&bias))?;
            o[(bi * a.tq + i0) * d..(bi * a.tq + i1) * d].copy_from_slice(&block);
            i0 = i1;
        }
    }
    Ok(o)
}

/// True when `t` can take the raw-memory inference path.
pub(super) fn fast_path(t: &Tensor) -> bool {
    !t.track_op()
        && t.device().is_cpu()
        && t.dtype() == candle_core::DType::F32
        && t.is_contiguous()
}

/// Head views into projected activations: head `hh` of query row `(bi, i)` is
/// `q[(bi * tq + i) * q_rs + hh * dh ..][..dh]`, keys and values likewise with `kv_rs`.
#[derive(Clone, Copy)]
pub(crate) struct Heads<'a> {
    pub q: &'a [f32],
    pub k: &'a [f32],
    pub v: &'a [f32],
    pub q_rs: usize,
    pub kv_rs: usize,
    pub b: usize,
    pub tq: usize,
    pub tk: usize,
    pub h: usize,
    pub dh: usize,
}

/// Scaled dot-product attention on raw memory, one (batch, head) pair per task:
/// `softmax(q k^T / sqrt(dh) + bias) v`, written as `[b, tq, h * dh]`. `bias [tq, tk]` is
/// added to the scores (`-inf` masks). The products read the heads in place (no transposes).
pub(crate) fn attention_raw(a: &Heads, bias: Option<&[f32]>) -> Result<Vec<f32>> {
    use rayon::prelude::*;
    let d = a.h * a.dh;
    let scale = 1.0 / (a.dh as f32).sqrt();
    let tasks: Vec<(usize, usize)> = (0..a.b)
        .flat_map(|bi| (0..a.h).map(move |hh| (bi, hh)))
        .collect();
    let one = |&(bi, hh): &(usize, usize)| -> Result<Vec<f32>> {
        let (tq, tk, dh) = (a.tq, a.tk, a.dh);
        let q = &a.q[bi * tq * a.q_rs + hh * dh..];
        let k = &a.k[bi * tk * a.kv_rs + hh * dh..];
        let v = &a.v[bi * tk * a.kv_rs + hh * dh..];
        let mut scores = match bias {
            Some(bias) => bias.to_vec(),
            None => vec![0f32; tq * tk],
        };
        // scores = scale q k^T (+ bias): k read transposed in place.
        matmul(
            MatMul {
                m: tq,
                n: tk,
                k: dh,
                dst: &mut scores,
                dst_rs: tk,
                lhs: q,
                lhs_rs: a.q_rs,
                rhs: k,
                rhs_rs: 1,
                rhs_cs: a.kv_rs,
                accumulate: bias.is_some(),
            },
            scale,
        )?;
        for row in scores.chunks_exact_mut(tk) {
            let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
            let mut sum = 0f32;
            for x in row.iter_mut() {
                *x = (*x - max).exp();
                sum += *x;
            }
            let inv = 1.0 / sum;
            for x in row.iter_mut() {
                *x *= inv;
            }
        }
        let mut out = vec![0f32; tq * dh];
        matmul(
            MatMul {
                m: tq,
                n: dh,
                k: tk,
                dst: &mut out,
                dst_rs: dh,
                lhs: &scores,
                lhs_rs: tk,
                rhs: v,
                rhs_rs: a.kv_rs,
                rhs_cs: 1,
                accumulate: false,
            },
            1.0,
        )?;
        Ok(out)
    };
    let work = a.b * a.h * a.tq * a.tk * a.dh;
    let parts: Vec<Result<Vec<f32>>> = if tasks.len() > 1 && work >= 1 << 16 {
        tasks.par_iter().map(one).collect()
    } else {
        tasks.iter().map(one).collect()
    };
    let mut o = vec![0f32; a.b * a.tq * d];
    for (&(bi, hh), part) in tasks.iter().zip(parts) {
        let part = part?;
        for i in 0..a.tq {
            let dst = (bi * a.tq + i) * d + hh * a.dh;
            o[dst..dst + a.dh].copy_from_slice(&part[i * a.dh..(i + 1) * a.dh]);
        }
    }
    Ok(o)
}
