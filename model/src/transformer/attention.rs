//! Attention on raw memory: the per-session [`KvCache`] of a streaming layer, one-query
//! attention over it, and the windowed and full scaled dot-product attention of the
//! whole-sequence inference path.

use super::*;

/// The keys and values of the last `window` frames of one attention layer of one stream
/// (`[len, d]` each). Rows are kept in a ring: once the window is full, a new frame
/// overwrites the oldest, so a push copies one row instead of moving the window. Attention
/// does not depend on the order of its keys (positions are added before the projections),
/// so [`Self::keys`] and [`Self::values`] hand out the rows in storage order.
#[derive(Clone, Debug, PartialEq)]
pub struct KvCache {
    window: usize,
    d: usize,
    k: Vec<f32>,
    v: Vec<f32>,
    /// Row the next push writes once the window is full (the oldest row).
    next: usize,
}

impl KvCache {
    /// An empty cache of `window` frames of width `d`.
    pub fn new(window: usize, d: usize) -> Self {
        Self {
            window: window.max(1),
            d,
            k: Vec::with_capacity(window * d),
            v: Vec::with_capacity(window * d),
            next: 0,
        }
    }

    /// Frames held.
    pub fn len(&self) -> usize {
        self.k.len() / self.d.max(1)
    }

    /// True before the first frame.
    pub fn is_empty(&self) -> bool {
        self.k.is_empty()
    }

    /// Bytes held (bounded by the window).
    pub fn size_bytes(&self) -> usize {
        (self.k.capacity() + self.v.capacity()) * std::mem::size_of::<f32>()
    }

    /// The keys held, `[len, d]`, in storage (not time) order.
    pub fn keys(&self) -> &[f32] {
        &self.k
    }

    /// The values held, `[len, d]`, in the order of [`Self::keys`].
    pub fn values(&self) -> &[f32] {
        &self.v
    }

    /// Appends one frame's key and value, replacing the oldest beyond the window.
    pub fn push(&mut self, k: &[f32], v: &[f32]) -> Result<()> {
        if k.len() != self.d || v.len() != self.d {
            candle_core::bail!(
                "kv cache of width {} got rows of {} and {}",
                self.d,
                k.len(),
                v.len()
            );
        }
        if self.len() < self.window {
            self.k.extend_from_slice(k);
            self.v.extend_from_slice(v);
        } else {
            let row = self.next * self.d..(self.next + 1) * self.d;
            self.k[row.clone()].copy_from_slice(k);
            self.v[row].copy_from_slice(v);
            self.next = (self.next + 1) % self.window;
        }
        Ok(())
    }
}

/// Attention of one query row over `len` cached rows, all heads: `q [d]`, `k, v [len, d]`
/// (`d = h * dh`), written into `out [d]`. `scratch` holds the scores and the per-element
/// buffers, reused across calls. The loops run along `d` (every head at once), so they
/// vectorise whatever the head width.
pub(super) fn attend_one(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    h: usize,
    scratch: &mut Vec<f32>,
    out: &mut [f32],
) {
    let d = q.len();
    let len = k.len() / d.max(1);
    let dh = d / h.max(1);
    let scale = 1.0 / (dh as f32).sqrt();
    scratch.clear();
    scratch.resize(len * h + 2 * d + 2 * h, 0.0);
    let (scores, rest) = scratch.split_at_mut(len * h);
    let (prod, rest) = rest.split_at_mut(d);
    let (w, rest) = rest.split_at_mut(d);
    let (max, sum) = rest.split_at_mut(h);
    // scores[t * h + hh] = q_hh . k_t,hh
    for (t, kt) in k.chunks_exact(d).enumerate() {
        for ((p, &a), &b) in prod.iter_mut().zip(q).zip(kt) {
            *p = a * b;
        }
        for (hh, seg) in prod.chunks_exact(dh).enumerate() {
            scores[t * h + hh] = seg.iter().sum::<f32>() * scale;
        }
    }
    // Softmax over t for each head.
    max.fill(f32::NEG_INFINITY);
    for row in scores.chunks_exact(h) {
        for (m, &x) in max.iter_mut().zip(row) {
            *m = m.max(x);
        }
    }
    for row in scores.chunks_exact_mut(h) {
        for ((x, &m), s) in row.iter_mut().zip(&*max).zip(sum.iter_mut()) {
            *x = (*x - m).exp();
            *s += *x;
        }
    }
    for s in sum.iter_mut() {
        *s = 1.0 / *s;
    }
    // out_hh = sum_t p_t,hh v_t,hh; the weight of each element is its head's.
    out.fill(0.0);
    for (row, vt) in scores.chunks_exact(h).zip(v.chunks_exact(d)) {
        for (hh, seg) in w.chunks_exact_mut(dh).enumerate() {
            seg.fill(row[hh] * sum[hh]);
        }
        for ((o, &wv), &x) in out.iter_mut().zip(&*w).zip(vt) {
            *o += wv * x;
        }
    }
}

/// [`attention_raw`] restricted to `span`. For a causal window, queries go in blocks of
/// `window` frames, each against only the keys its block can see (cost linear in length).
pub(crate) fn attention_span_raw(a: &Heads, span: AttentionSpan) -> Result<Vec<f32>> {
    let AttentionSpan::Causal { window } = span else {
        return attention_raw(a, None);
    };
    let d = a.h * a.dh;
    let window = window.max(1);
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
