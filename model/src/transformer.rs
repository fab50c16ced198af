//! PyTorch-equivalent transformer layers (eval mode): `nn.MultiheadAttention` with a packed
//! `in_proj`, post-norm `TransformerEncoderLayer` / `TransformerDecoderLayer` with ReLU, and
//! MambaTalk's `PeriodicPositionalEncoding` and `MLP`.
//!
//! Shapes are batch first: `[batch, frames, d_model]`.

use std::sync::atomic::{AtomicBool, Ordering};

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::kernels::{MatMul, matmul};
use crate::nn::{LayerNorm, Linear, leaky_relu, softmax_last, with_f32};

mod attention;

pub use attention::KvCache;
use attention::*;

/// LayerNorm epsilon of PyTorch's transformer layers.
pub const TRANSFORMER_EPS: f64 = 1e-5;

/// Whether whole-sequence causal attention keeps keys and values in f32 ([`set_exact_kv_reference`]).
static EXACT_KV: AtomicBool = AtomicBool::new(false);

/// Turns on or off, for this process, the f32 reference of the streaming attention: while it
/// is on, whole-sequence causal attention ([`AttentionSpan::Causal`], e.g.
/// `StreamModel::offline`) keeps its keys and values in f32 instead of rounding them to f16
/// as the streaming model defines them. For measuring what the f16 caches cost against
/// f32 (tests and tools); the live caches ([`KvCache`]) are f16 either way, and nothing in
/// the server turns it on.
pub fn set_exact_kv_reference(on: bool) {
    EXACT_KV.store(on, Ordering::Release);
}

/// Whether [`set_exact_kv_reference`] is on.
pub fn exact_kv_reference() -> bool {
    EXACT_KV.load(Ordering::Acquire)
}

/// `x` rounded to f16 and back, as the streaming caches hold keys and values: causal spans
/// of inference (not of training, whose tracked tensors stay f32 so that gradients are
/// those of the f32 function), unless [`set_exact_kv_reference`] is on.
fn kv_storage(x: Tensor, span: AttentionSpan) -> Result<Tensor> {
    if matches!(span, AttentionSpan::Causal { .. }) && !x.track_op() && !exact_kv_reference() {
        x.to_dtype(candle_core::DType::F16)?.to_dtype(x.dtype())
    } else {
        Ok(x)
    }
}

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

    /// Self-attention over the keys `span` allows: `x [batch, frames, d]` -> `[batch, frames, d]`.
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
        let k = kv_storage(qkv.narrow(2, d, d)?, span)?;
        let v = kv_storage(qkv.narrow(2, 2 * d, d)?, span)?;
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
        let k = kv_storage(kv.narrow(2, 0, self.d)?, span)?;
        let v = kv_storage(kv.narrow(2, self.d, self.d)?, span)?;
        let (tq, tk) = (x.dim(1)?, memory.dim(1)?);
        self.attend(&q, &k, &v, span.bias(tq, tk, x.device())?.as_ref())
    }

    /// Streaming steps of causal self-attention for `n` sessions: `x [n * frames, d]` (`frames` frames
    /// each, session-major) -> `[n * frames, d]`; each frame's key and value are appended to its
    /// session's cache before the frame attends.
    pub fn step_self(&self, x: &Tensor, caches: &mut [&mut KvCache]) -> Result<Tensor> {
        let qkv = self.qkv.forward(x)?;
        let d = self.d;
        let rows = x.dim(0)?;
        let o = with_f32(&qkv, |p| {
            self.step_attend(caches, rows, |i| {
                (
                    &p[i * 3 * d..i * 3 * d + d],
                    &p[i * 3 * d + d..i * 3 * d + 2 * d],
                    &p[i * 3 * d + 2 * d..i * 3 * d + 3 * d],
                )
            })
        })??;
        self.out_proj
            .forward(&Tensor::from_vec(o, (rows, d), x.device())?)
    }

    /// Streaming steps of causal cross-attention: queries `x [n * frames, d]`, their frames'
    /// memory `memory [n * frames, d]` (each appended to its session's cache before the frame
    /// attends) -> `[n * frames, d]`.
    pub fn step_cross(
        &self,
        x: &Tensor,
        memory: &Tensor,
        caches: &mut [&mut KvCache],
    ) -> Result<Tensor> {
        let q = self.q.forward(x)?;
        let kv = self.kv.forward(memory)?;
        let d = self.d;
        let rows = x.dim(0)?;
        let o = with_f32(&q, |qp| {
            with_f32(&kv, |kvp| {
                self.step_attend(caches, rows, |i| {
                    (
                        &qp[i * d..(i + 1) * d],
                        &kvp[i * 2 * d..i * 2 * d + d],
                        &kvp[i * 2 * d + d..(i + 1) * 2 * d],
                    )
                })
            })
        })???;
        self.out_proj
            .forward(&Tensor::from_vec(o, (rows, d), x.device())?)
    }

    /// Pushes and attends `rows` rows (`row(r)` gives `(q, k, v)` of row `r`), `rows /
    /// caches.len()` consecutive rows per cache, in order.
    fn step_attend<'a>(
        &self,
        caches: &mut [&mut KvCache],
        rows: usize,
        row: impl Fn(usize) -> (&'a [f32], &'a [f32], &'a [f32]),
    ) -> Result<Vec<f32>> {
        let d = self.d;
        let n = caches.len();
        if n == 0 || !rows.is_multiple_of(n) {
            candle_core::bail!("attention step: {rows} rows for {n} caches");
        }
        let t = rows / n;
        let mut out = vec![0f32; rows * d];
        let mut scratch = Vec::new();
        for i in 0..n {
            if let Some(next) = caches.get(i + 1) {
                next.prefetch();
            }
            let cache = &mut caches[i];
            for r in i * t..(i + 1) * t {
                let (q, k, v) = row(r);
                cache.push(k, v)?;
                cache.attend(q, self.n_head, &mut scratch, &mut out[r * d..(r + 1) * d]);
            }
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
    /// Query frame `i` sees key frames `i - window < j <= i` (causal, sliding window): the
    /// streaming model's layers, whose keys and values are held in f16 ([`KvCache`]). Its
    /// whole-sequence inference rounds them to f16 the same way (so that a stream equals
    /// the whole sequence); training keeps them in f32.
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

    /// `x [batch, frames, d]` -> `[batch, frames, d]` (bidirectional).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_span(x, AttentionSpan::Full)
    }

    /// `x [batch, frames, d]` -> `[batch, frames, d]` with self-attention over `span`.
    pub fn forward_span(&self, x: &Tensor, span: AttentionSpan) -> Result<Tensor> {
        let x = self
            .norm1
            .forward(&(x + self.self_attn.self_attention_span(x, span)?)?)?;
        self.norm2.forward(&(&x + self.ff.forward(&x)?)?)
    }

    /// Causal streaming steps: `x [n * frames, d]` (`frames` frames of each of `n` sessions,
    /// session-major) -> `[n * frames, d]`.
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

    /// `x [batch, frames, d]`, `memory [b, tm, d]` -> `[batch, frames, d]`.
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

    /// Causal streaming steps: `x, memory [n * frames, d]` (session-major) -> `[n * frames, d]`.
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

    /// `x [batch, frames, d]` -> `x + pe[(start + i) % period]` for frame `i`: the encoding of the
    /// absolute frame index (streaming), periodic so any length works.
    pub fn forward_from(&self, x: &Tensor, start: usize, period: usize) -> Result<Tensor> {
        let t = x.dim(1)?;
        let period = period.clamp(1, self.len());
        let idx: Vec<u32> = (0..t).map(|i| ((start + i) % period) as u32).collect();
        let idx = Tensor::from_vec(idx, t, x.device())?;
        x.broadcast_add(&self.pe.squeeze(0)?.index_select(&idx, 0)?.unsqueeze(0)?)
    }

    /// `x [batch, frames, d]` -> `x + pe[:, :t]`; `t` must not exceed [`Self::len`].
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
