//! PyTorch-equivalent transformer layers (eval mode): `nn.MultiheadAttention` with a packed
//! `in_proj`, post-norm `TransformerEncoderLayer` / `TransformerDecoderLayer` with ReLU, and
//! MambaTalk's `PeriodicPositionalEncoding` and `MLP`.
//!
//! Shapes are batch first: `[batch, frames, d_model]`.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::kernels::{MatMul, matmul};
use crate::nn::{LayerNorm, Linear, leaky_relu, softmax_last, with_f32};

/// LayerNorm epsilon of PyTorch's transformer layers.
pub const TRANSFORMER_EPS: f64 = 1e-5;

/// `nn.MultiheadAttention(d, h, batch_first=True)` without masks: `in_proj_weight [3d, d]`
/// (rows Wq, Wk, Wv), `in_proj_bias [3d]`, `out_proj [d, d]`.
#[derive(Clone, Debug)]
pub struct MultiheadAttention {
    qkv: Linear,
    q: Linear,
    kv: Linear,
    out_proj: Linear,
    n_head: usize,
    d: usize,
}

impl MultiheadAttention {
    /// Loads `in_proj_weight`, `in_proj_bias`, `out_proj.{weight,bias}` under `vb`.
    pub fn new(d: usize, n_head: usize, vb: VarBuilder) -> Result<Self> {
        if n_head == 0 || !d.is_multiple_of(n_head) {
            candle_core::bail!("d_model {d} is not divisible by {n_head} heads");
        }
        let bound = (6.0 / (4 * d) as f64).sqrt();
        let w = vb.get_with_hints(
            (3 * d, d),
            "in_proj_weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let b = vb.get_with_hints(3 * d, "in_proj_bias", Init::Const(0.0))?;
        let q = Linear::from_tensors(w.narrow(0, 0, d)?, Some(b.narrow(0, 0, d)?))?;
        let kv = Linear::from_tensors(w.narrow(0, d, 2 * d)?, Some(b.narrow(0, d, 2 * d)?))?;
        let qkv = Linear::from_tensors(w, Some(b))?;
        let out_proj = Linear::new(d, d, true, vb.pp("out_proj"))?;
        Ok(Self {
            qkv,
            q,
            kv,
            out_proj,
            n_head,
            d,
        })
    }

    /// Self-attention over the keys `span` allows: `x [b, t, d]` -> `[b, t, d]`.
    pub fn self_attention_span(&self, x: &Tensor, span: AttentionSpan) -> Result<Tensor> {
        let qkv = self.qkv.forward(x)?;
        let d = self.d;
        if fast_path(&qkv) {
            let (b, t, _) = qkv.dims3()?;
            let o = with_f32(&qkv, |p| {
                attention_span_raw(
                    &Heads {
                        q: p,
                        k: &p[d..],
                        v: &p[2 * d..],
                        q_rs: 3 * d,
                        kv_rs: 3 * d,
                        b,
                        tq: t,
                        tk: t,
                        h: self.n_head,
                        dh: d / self.n_head,
                    },
                    span,
                )
            })??;
            return self
                .out_proj
                .forward(&Tensor::from_vec(o, (b, t, d), x.device())?);
        }
        let q = qkv.narrow(2, 0, d)?;
        let k = qkv.narrow(2, d, d)?;
        let v = qkv.narrow(2, 2 * d, d)?;
        let t = x.dim(1)?;
        self.attend(&q, &k, &v, span.bias(t, t, x.device())?.as_ref())
    }

    /// Cross-attention over the memory frames `span` allows (memory frame `j` is aligned with
    /// query frame `j`): `x [b, tq, d]`, `memory [b, tk, d]` -> `[b, tq, d]`.
    pub fn cross_attention_span(
        &self,
        x: &Tensor,
        memory: &Tensor,
        span: AttentionSpan,
    ) -> Result<Tensor> {
        let q = self.q.forward(x)?;
        let kv = self.kv.forward(memory)?;
        let d = self.d;
        if fast_path(&q) && fast_path(&kv) {
            let (b, tq, _) = q.dims3()?;
            let tk = kv.dim(1)?;
            let o = with_f32(&q, |qp| {
                with_f32(&kv, |kvp| {
                    attention_span_raw(
                        &Heads {
                            q: qp,
                            k: kvp,
                            v: &kvp[d..],
                            q_rs: d,
                            kv_rs: 2 * d,
                            b,
                            tq,
                            tk,
                            h: self.n_head,
                            dh: d / self.n_head,
                        },
                        span,
                    )
                })
            })???;
            return self
                .out_proj
                .forward(&Tensor::from_vec(o, (b, tq, d), x.device())?);
        }
        let k = kv.narrow(2, 0, self.d)?;
        let v = kv.narrow(2, self.d, self.d)?;
        let (tq, tk) = (x.dim(1)?, memory.dim(1)?);
        self.attend(&q, &k, &v, span.bias(tq, tk, x.device())?.as_ref())
    }

    /// One streaming step of causal self-attention for `n` sessions: `x [n, d]` (one frame
    /// each) -> `[n, d]`; each session's keys and values are appended to its cache first.
    pub fn step_self(&self, x: &Tensor, caches: &mut [&mut KvCache]) -> Result<Tensor> {
        let qkv = self.qkv.forward(x)?;
        let d = self.d;
        let o = with_f32(&qkv, |p| {
            self.step_attend(caches, |i| {
                (
                    &p[i * 3 * d..i * 3 * d + d],
                    &p[i * 3 * d + d..i * 3 * d + 2 * d],
                    &p[i * 3 * d + 2 * d..i * 3 * d + 3 * d],
                )
            })
        })??;
        self.out_proj
            .forward(&Tensor::from_vec(o, (caches.len(), d), x.device())?)
    }

    /// One streaming step of causal cross-attention: queries `x [n, d]`, this frame's memory
    /// `memory [n, d]` (appended to each session's cache) -> `[n, d]`.
    pub fn step_cross(
        &self,
        x: &Tensor,
        memory: &Tensor,
        caches: &mut [&mut KvCache],
    ) -> Result<Tensor> {
        let q = self.q.forward(x)?;
        let kv = self.kv.forward(memory)?;
        let d = self.d;
        let o = with_f32(&q, |qp| {
            with_f32(&kv, |kvp| {
                self.step_attend(caches, |i| {
                    (
                        &qp[i * d..(i + 1) * d],
                        &kvp[i * 2 * d..i * 2 * d + d],
                        &kvp[i * 2 * d + d..(i + 1) * 2 * d],
                    )
                })
            })
        })???;
        self.out_proj
            .forward(&Tensor::from_vec(o, (caches.len(), d), x.device())?)
    }

    fn step_attend<'a>(
        &self,
        caches: &mut [&mut KvCache],
        rows: impl Fn(usize) -> (&'a [f32], &'a [f32], &'a [f32]),
    ) -> Result<Vec<f32>> {
        let d = self.d;
        let mut out = vec![0f32; caches.len() * d];
        let mut scratch = Vec::new();
        for (i, cache) in caches.iter_mut().enumerate() {
            let (q, k, v) = rows(i);
            cache.push(k, v)?;
            attend_one(
                q,
                cache.keys(),
                cache.values(),
                self.n_head,
                &mut scratch,
                &mut out[i * d..(i + 1) * d],
            );
        }
        Ok(out)
    }

    /// Attention over projected `q [b, tq, d]`, `k, v [b, tk, d]`; `bias [tq, tk]` is added to
    /// the scores (use `-inf` to mask).
    pub fn attend(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        bias: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (b, tq, d) = q.dims3()?;
        let tk = k.dim(1)?;
        let h = self.n_head;
        let dh = d / h;
        let heads = |x: &Tensor, t: usize| x.reshape((b, t, h, dh))?.transpose(1, 2)?.contiguous();
        let q = (heads(q, tq)? * (1.0 / (dh as f64).sqrt()))?;
        let k = heads(k, tk)?;
        let v = heads(v, tk)?;
        let mut scores = q.matmul(&k.t()?)?; // [b, h, tq, tk]
        if let Some(bias) = bias {
            scores = scores.broadcast_add(bias)?;
        }
        let p = softmax_last(&scores)?;
        let o = p.matmul(&v)?.transpose(1, 2)?.reshape((b, tq, d))?;
        self.out_proj.forward(&o)
    }
}

/// Which keys each query may attend to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum AttentionSpan {
    /// Every key (the official, bidirectional layers).
    #[default]
    Full,
    /// Query frame `i` sees key frames `i - window < j <= i` (causal, sliding window).
    Causal { window: usize },
}

impl AttentionSpan {
    /// The additive score mask `[tq, tk]` (0 or -inf), or None for [`Self::Full`].
    pub fn bias(
        &self,
        tq: usize,
        tk: usize,
        device: &candle_core::Device,
    ) -> Result<Option<Tensor>> {
        match *self {
            AttentionSpan::Full => Ok(None),
            AttentionSpan::Causal { window } => {
                let data: Vec<f32> = (0..tq)
                    .flat_map(|i| {
                        (0..tk).map(move |j| {
                            if j <= i && j + window > i {
                                0.0
                            } else {
                                f32::NEG_INFINITY
                            }
                        })
                    })
                    .collect();
                Ok(Some(Tensor::from_vec(data, (tq, tk), device)?))
            }
        }
    }
}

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
fn attend_one(q: &[f32], k: &[f32], v: &[f32], h: usize, scratch: &mut Vec<f32>, out: &mut [f32]) {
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
fn fast_path(t: &Tensor) -> bool {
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

/// Position-wise feed-forward of the transformer layers: `linear2(relu(linear1(x)))`.
#[derive(Clone, Debug)]
struct FeedForward {
    linear1: Linear,
    linear2: Linear,
}

impl FeedForward {
    fn new(d: usize, ff: usize, vb: &VarBuilder) -> Result<Self> {
        Ok(Self {
            linear1: Linear::new(d, ff, true, vb.pp("linear1"))?,
            linear2: Linear::new(ff, d, true, vb.pp("linear2"))?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.linear2.forward(&self.linear1.forward(x)?.relu()?)
    }
}

/// `nn.TransformerEncoderLayer(d, h, ff, batch_first=True)`, post-norm, ReLU, eval:
/// `x = norm1(x + sa(x)); x = norm2(x + ff(x))`.
#[derive(Clone, Debug)]
pub struct TransformerEncoderLayer {
    self_attn: MultiheadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
}

impl TransformerEncoderLayer {
    /// Loads `self_attn`, `linear1`, `linear2`, `norm1`, `norm2` under `vb`.
    pub fn new(d: usize, n_head: usize, ff: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::new(d, n_head, vb.pp("self_attn"))?,
            ff: FeedForward::new(d, ff, &vb)?,
            norm1: LayerNorm::new(d, TRANSFORMER_EPS, vb.pp("norm1"))?,
            norm2: LayerNorm::new(d, TRANSFORMER_EPS, vb.pp("norm2"))?,
        })
    }

    /// `x [b, t, d]` -> `[b, t, d]` (bidirectional).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_span(x, AttentionSpan::Full)
    }

    /// `x [b, t, d]` -> `[b, t, d]` with self-attention over `span`.
    pub fn forward_span(&self, x: &Tensor, span: AttentionSpan) -> Result<Tensor> {
        let x = self
            .norm1
            .forward(&(x + self.self_attn.self_attention_span(x, span)?)?)?;
        self.norm2.forward(&(&x + self.ff.forward(&x)?)?)
    }

    /// One causal streaming step: `x [n, d]` (one frame of `n` sessions) -> `[n, d]`.
    pub fn step(&self, x: &Tensor, caches: &mut [&mut KvCache]) -> Result<Tensor> {
        let x = self
            .norm1
            .forward(&(x + self.self_attn.step_self(x, caches)?)?)?;
        self.norm2.forward(&(&x + self.ff.forward(&x)?)?)
    }
}

/// `nn.TransformerDecoderLayer(d, h, ff, batch_first=True)`, post-norm, ReLU, eval, no masks:
/// `x = norm1(x + sa(x)); x = norm2(x + mha(x, mem)); x = norm3(x + ff(x))`.
#[derive(Clone, Debug)]
pub struct TransformerDecoderLayer {
    self_attn: MultiheadAttention,
    multihead_attn: MultiheadAttention,
    ff: FeedForward,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
}

impl TransformerDecoderLayer {
    /// Loads `self_attn`, `multihead_attn`, `linear1`, `linear2`, `norm1..3` under `vb`.
    pub fn new(d: usize, n_head: usize, ff: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            self_attn: MultiheadAttention::new(d, n_head, vb.pp("self_attn"))?,
            multihead_attn: MultiheadAttention::new(d, n_head, vb.pp("multihead_attn"))?,
            ff: FeedForward::new(d, ff, &vb)?,
            norm1: LayerNorm::new(d, TRANSFORMER_EPS, vb.pp("norm1"))?,
            norm2: LayerNorm::new(d, TRANSFORMER_EPS, vb.pp("norm2"))?,
            norm3: LayerNorm::new(d, TRANSFORMER_EPS, vb.pp("norm3"))?,
        })
    }

    /// `x [b, t, d]`, `memory [b, tm, d]` -> `[b, t, d]`.
    pub fn forward(&self, x: &Tensor, memory: &Tensor) -> Result<Tensor> {
        self.forward_span(x, memory, AttentionSpan::Full)
    }

    /// As [`Self::forward`] with both attentions over `span` (memory frame-aligned with `x`).
    pub fn forward_span(&self, x: &Tensor, memory: &Tensor, span: AttentionSpan) -> Result<Tensor> {
        let x = self
            .norm1
            .forward(&(x + self.self_attn.self_attention_span(x, span)?)?)?;
        let x = self
            .norm2
            .forward(&(&x + self.multihead_attn.cross_attention_span(&x, memory, span)?)?)?;
        self.norm3.forward(&(&x + self.ff.forward(&x)?)?)
    }

    /// One causal streaming step: `x, memory [n, d]` -> `[n, d]`.
    pub fn step(
        &self,
        x: &Tensor,
        memory: &Tensor,
        self_caches: &mut [&mut KvCache],
        cross_caches: &mut [&mut KvCache],
    ) -> Result<Tensor> {
        let x = self
            .norm1
            .forward(&(x + self.self_attn.step_self(x, self_caches)?)?)?;
        let x = self
            .norm2
            .forward(&(&x + self.multihead_attn.step_cross(&x, memory, cross_caches)?)?)?;
        self.norm3.forward(&(&x + self.ff.forward(&x)?)?)
    }
}

/// MambaTalk's `PeriodicPositionalEncoding(d, period, max_seq_len)`: the buffer
/// `pe [1, period * (max_seq_len / period + 1), d]` with `pe[p, 2i] = sin(p w_i)`,
/// `pe[p, 2i+1] = cos(p w_i)`, `w_i = 10000^(-2i/d)`, `p` taken modulo `period`.
#[derive(Clone, Debug)]
pub struct PeriodicPositionalEncoding {
    pe: Tensor,
}

impl PeriodicPositionalEncoding {
    /// Reads the stored `pe` buffer when `vb` has it (official checkpoints do), otherwise
    /// computes it.
    pub fn new(d: usize, period: usize, max_seq_len: usize, vb: VarBuilder) -> Result<Self> {
        let len = period * (max_seq_len / period + 1);
        let pe = if vb.contains_tensor("pe") {
            let pe = vb.get((1, len, d), "pe")?;
            pe.detach()
        } else {
            Self::table(d, period, len, vb.device())?
        };
        Ok(Self { pe })
    }

    /// The table `[1, len, d]`.
    pub fn table(
        d: usize,
        period: usize,
        len: usize,
        device: &candle_core::Device,
    ) -> Result<Tensor> {
        let mut data = vec![0f32; len * d];
        for p in 0..len {
            let pos = (p % period) as f32;
            for i in (0..d).step_by(2) {
                let w = (i as f32 * (-(10000f32).ln() / d as f32)).exp();
                data[p * d + i] = (pos * w).sin();
                if i + 1 < d {
                    data[p * d + i + 1] = (pos * w).cos();
                }
            }
        }
        Tensor::from_vec(data, (1, len, d), device)
    }

    /// Number of positions in the table.
    pub fn len(&self) -> usize {
        self.pe.dims()[1]
    }

    /// True for an empty table.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Encodings of the absolute frames `positions` (one per row): `[n, d]`.
    pub fn rows(&self, positions: &[usize], period: usize) -> Result<Tensor> {
        let period = period.clamp(1, self.len());
        let idx: Vec<u32> = positions.iter().map(|&p| (p % period) as u32).collect();
        let n = idx.len();
        self.pe
            .squeeze(0)?
            .index_select(&Tensor::from_vec(idx, n, self.pe.device())?, 0)
    }

    /// `x [b, t, d]` -> `x + pe[(start + i) % period]` for frame `i`: the encoding of the
    /// absolute frame index (streaming), periodic so any length works.
    pub fn forward_from(&self, x: &Tensor, start: usize, period: usize) -> Result<Tensor> {
        let t = x.dim(1)?;
        let period = period.clamp(1, self.len());
        let idx: Vec<u32> = (0..t).map(|i| ((start + i) % period) as u32).collect();
        let idx = Tensor::from_vec(idx, t, x.device())?;
        x.broadcast_add(&self.pe.squeeze(0)?.index_select(&idx, 0)?.unsqueeze(0)?)
    }

    /// `x [b, t, d]` -> `x + pe[:, :t]`; `t` must not exceed [`Self::len`].
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let t = x.dim(1)?;
        if t > self.len() {
            candle_core::bail!(
                "sequence of {t} frames is longer than the positional table ({})",
                self.len()
            );
        }
        x.broadcast_add(&self.pe.narrow(1, 0, t)?)
    }
}

/// MambaTalk's `MLP(in, hidden, out)`: `Linear -> LeakyReLU(0.2) -> Linear` (`mlp.0`, `mlp.2`).
#[derive(Clone, Debug)]
pub struct Mlp {
    fc0: Linear,
    fc2: Linear,
}

impl Mlp {
    /// Loads `mlp.0` and `mlp.2` under `vb`.
    pub fn new(in_dim: usize, hidden: usize, out_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc0: Linear::new(in_dim, hidden, true, vb.pp("mlp.0"))?,
            fc2: Linear::new(hidden, out_dim, true, vb.pp("mlp.2"))?,
        })
    }
}

impl Module for Mlp {
    /// `[..., in]` -> `[..., out]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&leaky_relu(&self.fc0.forward(x)?, 0.2)?)
    }
}
