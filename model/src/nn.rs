//! Small building blocks shared by every network: linear layers, LayerNorm, activations,
//! convolutions with folded BatchNorm, and zero-copy access to CPU tensor data.
//!
//! Shapes follow PyTorch: `Linear(in, out)` holds `weight [out, in]`, `Conv1d` holds
//! `weight [out, in, k]` and acts on `[batch, channels, time]`.

use candle_core::{CpuStorage, D, DType, Device, Module, Result, Storage, Tensor};

mod small;
use candle_nn::{Init, VarBuilder};

/// A PyTorch `nn.Linear`: `y = x W^T + b`, `weight [out, in]`, optional `bias [out]`.
///
/// For inference the weight is kept transposed (`[in, out]`, contiguous), the layout the
/// GEMM packs fastest; a trainable weight (a `Var`) is kept as loaded.
#[derive(Clone, Debug)]
pub struct Linear {
    /// `[in, out]` contiguous when `transposed`, else `[out, in]`.
    weight: Tensor,
    bias: Option<Tensor>,
    transposed: bool,
    /// The `[in, out]` weight as f16 when that is exact (built on first use).
    half: std::sync::Arc<std::sync::OnceLock<Option<small::HalfWeight>>>,
}

impl Linear {
    /// Loads `weight` (and `bias` when `bias` is true) under `vb`.
    pub fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / (in_dim as f64).sqrt();
        let weight = vb.get_with_hints(
            (out_dim, in_dim),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let bias = if bias {
            Some(vb.get_with_hints(
                out_dim,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?)
        } else {
            None
        };
        Self::from_tensors(weight, bias)
    }

    /// Wraps existing tensors (`weight [out, in]`).
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        if weight.track_op() || !weight.device().is_cpu() || weight.dtype() != DType::F32 {
            return Ok(Self {
                weight,
                bias,
                transposed: false,
                half: Default::default(),
            });
        }
        Ok(Self {
            weight: weight.t()?.contiguous()?,
            bias,
            transposed: true,
            half: Default::default(),
        })
    }

    /// `weight [out, in]` (a view when stored transposed).
    pub fn weight(&self) -> Result<Tensor> {
        if self.transposed {
            self.weight.t()
        } else {
            Ok(self.weight.clone())
        }
    }

    /// Output width.
    pub fn out_dim(&self) -> usize {
        self.weight.dims()[if self.transposed { 1 } else { 0 }]
    }

    /// `bias [out]`.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// Inference on CPU f32: `x [rows, in]` -> `[rows, out]`, one (parallel) GEMM with the
    /// `[in, out]` weight, bias written first and accumulated into.
    fn forward_cpu(&self, x: &Tensor) -> Result<Tensor> {
        let (m, k) = x.dims2()?;
        let n = self.out_dim();
        let mut out = vec![0f32; m * n];
        if let Some(b) = &self.bias {
            with_f32(b, |b| {
                for row in out.chunks_exact_mut(n) {
                    row.copy_from_slice(b);
                }
            })?;
        }
        let accumulate = self.bias.is_some();
        with_f32(x, |xs| {
            with_f32(&self.weight, |w| {
                // SAFETY: out is m x n, xs is m x k, w is k x n, all row-major.
                unsafe {
                    let g = Gemm {
                        m,
                        n,
                        k,
                        dst: out.as_mut_ptr(),
                        dst_rs: n,
                        lhs: xs.as_ptr(),
                        lhs_rs: k,
                        rhs: w.as_ptr(),
                        rhs_rs: n as isize,
                        rhs_cs: 1,
                        accumulate,
                    };
                    sgemm_weight(&g, &self.half)
                }
            })
        })???;
        Tensor::from_vec(out, (m, n), x.device())
    }
}

/// Rows up to which products run through the few-row kernel of this CPU (0 when it has none,
/// or `MAMBATALK_FEW_ROW_KERNEL=off`): up to that many sessions per step, a session's frames
/// do not depend, bit for bit, on which other sessions it is stepped with.
pub fn few_row_kernel_rows() -> usize {
    small::max_rows()
}

/// Runs `g`, whose rhs is a layer's own row-major weight `[k, n]`, through the weight's f16
/// copy in `half` when the product is small enough for the few-row kernel and the weight is
/// exactly representable in f16 (the copy is built on the first such call), else as [`sgemm`].
///
/// # Safety
/// As [`sgemm`]; `half` must belong to this weight.
unsafe fn sgemm_weight(
    g: &Gemm,
    half: &std::sync::OnceLock<Option<small::HalfWeight>>,
) -> Result<()> {
    if g.m <= small::max_rows() && g.rhs_cs == 1 && g.rhs_rs == g.n as isize {
        // SAFETY: a row-major k x n rhs with row stride n holds k n values.
        let w = unsafe { std::slice::from_raw_parts(g.rhs, g.k * g.n) };
        if let Some(hw) = half.get_or_init(|| small::HalfWeight::exact(w, g.k, g.n)) {
            // SAFETY: forwarded from the caller.
            if unsafe { small::run_half(g.m, g.lhs, g.lhs_rs, hw, g.dst, g.dst_rs, g.accumulate) } {
                return Ok(());
            }
        }
    }
    // SAFETY: forwarded from the caller.
    unsafe { sgemm(g) }
}

/// One f32 matrix product `dst[m, n] (+)= lhs[m, k] * rhs[k, n]`; `lhs` has unit column
/// stride, `rhs` any strides (a transposed weight is `rhs_rs = 1, rhs_cs = k`).
#[derive(Clone, Copy)]
pub(crate) struct Gemm {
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
unsafe impl Sync for Gemm {}

/// Runs `g`, split into one block per rayon thread along its longer output dimension, each
/// block a single-threaded GEMM (gemm's own threading is slow for the thin shapes of this
/// model: 64-row products ran slower on two threads than on one).
///
/// # Safety
/// The pointers must describe valid, non-overlapping (dst vs inputs) matrices of the given
/// shapes and strides.
pub(crate) unsafe fn sgemm(g: &Gemm) -> Result<()> {
    // SAFETY: forwarded from the caller.
    unsafe { sgemm_scaled(g, 1.0) }
}

/// [`sgemm`] computing `dst (+)= scale * lhs * rhs`.
///
/// # Safety
/// As [`sgemm`].
pub(crate) unsafe fn sgemm_scaled(g: &Gemm, scale: f32) -> Result<()> {
    // SAFETY: forwarded from the caller.
    if unsafe { small::try_run(g, scale) } {
        return Ok(());
    }
    if g.m == 1 && g.n > 1 {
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
        return Ok(());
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

impl Module for Linear {
    /// `x [..., in]` -> `[..., out]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim.max(1);
        // One 2-D GEMM over all leading dims: faster than a broadcast batched matmul.
        let x2 = x.reshape((rows, in_dim))?;
        let y = if !self.transposed
            || x.track_op()
            || !x.device().is_cpu()
            || x.dtype() != DType::F32
        {
            let w_t = if self.transposed {
                self.weight.clone()
            } else {
                self.weight.t()?
            };
            let y = x2.matmul(&w_t)?;
            match &self.bias {
                Some(b) => y.broadcast_add(b)?,
                None => y,
            }
        } else {
            self.forward_cpu(&x2)?
        };
        let mut out_dims = dims;
        let last = out_dims.len() - 1;
        out_dims[last] = self.out_dim();
        y.reshape(out_dims)
    }
}

/// A PyTorch `nn.LayerNorm` over the last dimension, with weight and bias.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
    eps: f64,
}

impl LayerNorm {
    /// Loads `weight [dim]` and `bias [dim]` under `vb`.
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(dim, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(dim, "bias", Init::Const(0.0))?;
        Ok(Self { weight, bias, eps })
    }
}

impl Module for LayerNorm {
    /// `x [..., dim]` -> same shape. Uses candle's fused kernel at inference and the
    /// differentiable formulation when gradients are tracked.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = x.contiguous()?;
        if x.track_op() || self.weight.track_op() {
            candle_nn::ops::layer_norm_slow(&x, &self.weight, &self.bias, self.eps as f32)
        } else {
            candle_nn::ops::layer_norm(&x, &self.weight, &self.bias, self.eps as f32)
        }
    }
}

/// Softmax over the last dimension (fused at inference, differentiable when tracked).
pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if x.track_op() {
        candle_nn::ops::softmax(x, D::Minus1)
    } else {
        candle_nn::ops::softmax_last_dim(&x.contiguous()?)
    }
}

/// LeakyReLU with the given negative slope.
pub fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    candle_nn::ops::leaky_relu(x, slope)
}

/// A `nn.Embedding(num, dim)`: `weight [num, dim]`.
#[derive(Clone, Debug)]
pub struct Embedding {
    weight: Tensor,
}

impl Embedding {
    /// Loads `weight [num, dim]` under `vb`.
    pub fn new(num: usize, dim: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get_with_hints(
            (num, dim),
            "weight",
            Init::Randn {
                mean: 0.0,
                stdev: 1.0,
            },
        )?;
        Ok(Self { weight })
    }

    /// Number of rows.
    pub fn len(&self) -> usize {
        self.weight.dims()[0]
    }

    /// True for an empty table.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// `ids [...]` (u32 / i64) -> `[..., dim]`. Ids must be `< len()`; the caller validates.
    pub fn forward(&self, ids: &Tensor) -> Result<Tensor> {
        let mut dims = ids.dims().to_vec();
        let flat = ids.flatten_all()?.to_dtype(DType::U32)?;
        let rows = self.weight.index_select(&flat, 0)?;
        dims.push(self.weight.dim(1)?);
        rows.reshape(dims)
    }
}

/// A `Conv1d` (cross-correlation, PyTorch semantics) with optional folded BatchNorm.
///
/// Besides the channels-first [`Module::forward`], [`Conv1d::forward_time_major`] runs on
/// `[batch, time, channels]` as ONE matrix product per sequence with no im2col copy: in
/// time-major memory the im2col row of output step `t` is the contiguous run of `k * in`
/// values starting at input step `t * stride`, so the padded input itself, read with a row
/// stride of `stride * in`, is the im2col matrix.
#[derive(Clone, Debug)]
pub struct Conv1d {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    /// Zeros before the first input step.
    pad_left: usize,
    /// Zeros after the last input step (the conv's right context, for stride 1).
    pad_right: usize,
    /// `[k * in, out]`: row `j * in + i`, column `o` holds `weight[o, i, j]` (built on first use).
    packed: std::sync::Arc<std::sync::OnceLock<(Vec<f32>, Vec<f32>)>>,
    /// The packed weight as f16 when that is exact (built on the first streaming step).
    half: std::sync::Arc<std::sync::OnceLock<Option<small::HalfWeight>>>,
}

impl Conv1d {
    /// Loads `weight [out, in, k]` and `bias [out]` under `vb`.
    pub fn new(
        in_c: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        padding: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let bound = 1.0 / ((in_c * k) as f64).sqrt();
        let weight = vb.get_with_hints(
            (out_c, in_c, k),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        let bias = vb.get_with_hints(
            out_c,
            "bias",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        Ok(Self {
            weight,
            bias,
            stride,
            pad_left: padding,
            pad_right: padding,
            packed: Default::default(),
            half: Default::default(),
        })
    }

    /// The same conv with `left` zeros before and `right` after the input instead (e.g.
    /// `k - 1, 0` for a causal conv, whose output step `t` sees inputs `t-k+1 ..= t`).
    pub fn with_padding(mut self, left: usize, right: usize) -> Self {
        self.pad_left = left;
        self.pad_right = right;
        self
    }

    /// Folds an eval-mode BatchNorm that follows this conv into its weights:
    /// `bn(conv(x)) = conv'(x)` with `w' = w * g / sqrt(var + eps)`, `b' = (b - mean) * g / sqrt(var + eps) + beta`.
    pub fn fold_batch_norm(&self, bn: &BatchNorm) -> Result<Self> {
        let scale = bn.scale()?;
        let weight = self
            .weight
            .broadcast_mul(&scale.reshape((scale.elem_count(), 1, 1))?)?;
        let bias = ((&self.bias - &bn.running_mean)? * &scale)?.add(&bn.bias)?;
        Ok(Self {
            weight,
            bias,
            stride: self.stride,
            pad_left: self.pad_left,
            pad_right: self.pad_right,
            packed: Default::default(),
            half: Default::default(),
        })
    }

    /// Wraps existing tensors: `weight [out, in, k]`, `bias [out]`.
    pub fn from_parts(weight: Tensor, bias: Tensor, stride: usize, padding: usize) -> Self {
        Self {
            weight,
            bias,
            stride,
            pad_left: padding,
            pad_right: padding,
            packed: Default::default(),
            half: Default::default(),
        }
    }

    /// Output channels.
    pub fn out_channels(&self) -> usize {
        self.weight.dims()[0]
    }

    /// Output length for `t` input steps.
    pub fn output_len(&self, t: usize) -> usize {
        let k = self.kernel_size();
        let padded = t + self.pad_left + self.pad_right;
        if padded < k {
            0
        } else {
            (padded - k) / self.stride + 1
        }
    }

    fn packed(&self) -> Result<&(Vec<f32>, Vec<f32>)> {
        if let Some(p) = self.packed.get() {
            return Ok(p);
        }
        let (out_c, in_c, k) = self.weight.dims3()?;
        // [out, in, k] -> [k, in, out]
        let w = self
            .weight
            .permute((2, 1, 0))?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        debug_assert_eq!(w.len(), k * in_c * out_c);
        let b = self.bias.to_vec1::<f32>()?;
        Ok(self.packed.get_or_init(|| (w, b)))
    }

    /// `x [batch, time, in]` -> `[batch, time', out]` (same maths as [`Module::forward`]).
    /// Differentiable inputs or weights take candle's conv path; otherwise one GEMM per
    /// sequence over the zero-copy im2col view.
    pub fn forward_time_major(&self, x: &Tensor) -> Result<Tensor> {
        if x.track_op() || self.weight.track_op() {
            return self.forward_diff_time_major(x);
        }
        if !x.device().is_cpu() || x.dtype() != DType::F32 {
            return self
                .forward(&x.transpose(1, 2)?.contiguous()?)?
                .transpose(1, 2)?
                .contiguous();
        }
        let (b, t, in_c) = x.dims3()?;
        let t_out = self.output_len(t);
        let out_c = self.out_channels();
        let mut out = Vec::with_capacity(b * t_out * out_c);
        with_f32(x, |xs| {
            for bi in 0..b {
                let seq = &xs[bi * t * in_c..(bi + 1) * t * in_c];
                let (y, _) =
                    self.run_raw(seq, t, in_c, |_, row, bias| row.copy_from_slice(bias))?;
                out.extend_from_slice(&y);
            }
            Ok::<(), candle_core::Error>(())
        })??;
        Tensor::from_vec(out, (b, t_out, out_c), x.device())
    }

    /// The differentiable formulation: `x [batch, time, in]` -> `[batch, time', out]` as an
    /// explicit im2col (the `k` shifted views of the padded input side by side) times the
    /// `[k * in, out]` weight. Built from pad, narrow, cat and matmul only, whose gradients
    /// are exact; candle 0.11's own `conv1d` backward is not (its kernel and padded-input
    /// gradients disagree with finite differences, `tests/training_paths.rs`).
    pub fn forward_diff_time_major(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, in_c) = x.dims3()?;
        let (out_c, w_in, k) = self.weight.dims3()?;
        if w_in != in_c {
            candle_core::bail!("conv expects {w_in} input channels, got {in_c}");
        }
        let t_out = self.output_len(t);
        if t_out == 0 {
            return Tensor::zeros((b, 0, out_c), x.dtype(), x.device());
        }
        let padded = x.pad_with_zeros(1, self.pad_left, self.pad_right)?;
        let span = (t_out - 1) * self.stride + 1;
        let every = if self.stride > 1 {
            let idx: Vec<u32> = (0..t_out).map(|i| (i * self.stride) as u32).collect();
            Some(Tensor::from_vec(idx, t_out, x.device())?)
        } else {
            None
        };
        let mut cols = Vec::with_capacity(k);
        for j in 0..k {
            let view = padded.narrow(1, j, span)?;
            cols.push(match &every {
                Some(idx) => view.index_select(idx, 1)?,
                None => view,
            });
        }
        let cols = Tensor::cat(&cols, 2)?.reshape((b * t_out, k * in_c))?;
        // [out, in, k] -> [k, in, out] -> [k * in, out]: row j * in + c multiplies column block j.
        let w = self
            .weight
            .permute((2, 1, 0))?
            .contiguous()?
            .reshape((k * in_c, out_c))?;
        cols.matmul(&w)?
            .broadcast_add(&self.bias)?
            .reshape((b, t_out, out_c))
    }

    /// The time-major conv of one sequence on raw memory: `x [t, in]` -> `([t', out], t')`.
    /// `init(r, row, bias)` fills output row `r` before the product is added to it (e.g. the
    /// bias, or bias plus a residual), so epilogues cost no extra pass.
    pub(crate) fn run_raw(
        &self,
        x: &[f32],
        t: usize,
        in_c: usize,
        mut init: impl FnMut(usize, &mut [f32], &[f32]),
    ) -> Result<(Vec<f32>, usize)> {
        let (out_c, w_in, k) = self.weight.dims3()?;
        if w_in != in_c || x.len() != t * in_c {
            candle_core::bail!(
                "conv expects {w_in} input channels, got {in_c} ({} values for {t} steps)",
                x.len()
            );
        }
        let t_out = self.output_len(t);
        let (w, bias) = self.packed()?;
        let (s, pl, pr) = (self.stride, self.pad_left, self.pad_right);
        let padded;
        let src: &[f32] = if pl == 0 && pr == 0 {
            x
        } else {
            let mut buf = vec![0f32; (t + pl + pr) * in_c];
            buf[pl * in_c..(pl + t) * in_c].copy_from_slice(x);
            padded = buf;
            &padded
        };
        let mut dst = vec![0f32; t_out * out_c];
        for (r, row) in dst.chunks_exact_mut(out_c).enumerate() {
            init(r, row, bias);
        }
        if t_out > 0 {
            debug_assert!((t_out - 1) * s * in_c + k * in_c <= src.len());
            // SAFETY: dst is t_out x out_c (row stride out_c); the lhs view reads rows
            // r*s*in_c .. r*s*in_c + k*in_c of `src`, all in bounds (checked above);
            // w is (k*in_c) x out_c row-major; no aliasing between dst and the inputs.
            unsafe {
                sgemm(&Gemm {
                    m: t_out,
                    n: out_c,
                    k: k * in_c,
                    dst: dst.as_mut_ptr(),
                    dst_rs: out_c,
                    lhs: src.as_ptr(),
                    lhs_rs: s * in_c,
                    rhs: w.as_ptr(),
                    rhs_rs: out_c as isize,
                    rhs_cs: 1,
                    accumulate: true,
                })?;
            }
        }
        Ok((dst, t_out))
    }

    /// A fresh streaming state: the conv must have stride 1 and `pad_left + pad_right = k - 1`
    /// (its whole-sequence output has one row per input row). The first `pad_right` outputs
    /// of a stream are warm-up and are not emitted.
    pub fn stream_state(&self) -> Result<ConvState> {
        let (_, in_c, k) = self.weight.dims3()?;
        if self.stride != 1 || self.pad_left + self.pad_right + 1 != k {
            candle_core::bail!("only stride-1 convs with pad_left + pad_right = k - 1 can stream");
        }
        Ok(ConvState {
            buf: vec![0.0; (k - 1) * in_c],
            warmup: self.pad_right,
        })
    }

    /// Frames the output lags the input when streaming (the right context).
    pub fn lookahead(&self) -> usize {
        self.pad_right
    }

    /// One streaming step for `n` streams: `x [n, in]` (one new input frame each) ->
    /// `[n, out]`, the output frame `lookahead()` frames back; `ready[i]` is false while
    /// stream `i` is still warming up (its row is then meaningless and must be dropped).
    pub fn step_multi(
        &self,
        x: &[f32],
        states: &mut [&mut ConvState],
    ) -> Result<(Vec<f32>, Vec<bool>)> {
        let (out_c, in_c, k) = self.weight.dims3()?;
        let n = states.len();
        if x.len() != n * in_c || states.iter().any(|s| s.buf.len() != (k - 1) * in_c) {
            candle_core::bail!(
                "conv step: {} values for {n} streams of {in_c} channels",
                x.len()
            );
        }
        let (w, bias) = self.packed()?;
        let kin = k * in_c;
        let mut cols = Vec::with_capacity(n * kin);
        for (i, s) in states.iter_mut().enumerate() {
            cols.extend_from_slice(&s.buf);
            cols.extend_from_slice(&x[i * in_c..(i + 1) * in_c]);
            // Shift: keep the last k-1 inputs.
            let start = cols.len() - (k - 1) * in_c;
            s.buf.copy_from_slice(&cols[start..]);
        }
        let mut out = Vec::with_capacity(n * out_c);
        for _ in 0..n {
            out.extend_from_slice(bias);
        }
        // SAFETY: out is n x out_c, cols is n x (k*in_c), w is (k*in_c) x out_c, row-major.
        unsafe {
            let g = Gemm {
                m: n,
                n: out_c,
                k: kin,
                dst: out.as_mut_ptr(),
                dst_rs: out_c,
                lhs: cols.as_ptr(),
                lhs_rs: kin,
                rhs: w.as_ptr(),
                rhs_rs: out_c as isize,
                rhs_cs: 1,
                accumulate: true,
            };
            sgemm_weight(&g, &self.half)?;
        }
        let ready = states
            .iter_mut()
            .map(|s| {
                if s.warmup > 0 {
                    s.warmup -= 1;
                    false
                } else {
                    true
                }
            })
            .collect();
        Ok((out, ready))
    }

    /// `weight [out, in, k]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// Kernel size.
    pub fn kernel_size(&self) -> usize {
        self.weight.dims()[2]
    }

    /// Stride.
    pub fn stride(&self) -> usize {
        self.stride
    }

    /// Zero padding `(left, right)`.
    pub fn padding(&self) -> (usize, usize) {
        (self.pad_left, self.pad_right)
    }

    /// `bias [out]`.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }
}

impl Module for Conv1d {
    /// `x [batch, in, time]` -> `[batch, out, (time + 2 pad - k) / stride + 1]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if x.track_op() || self.weight.track_op() {
            return self
                .forward_diff_time_major(&x.transpose(1, 2)?)?
                .transpose(1, 2);
        }
        let y = if self.pad_left == self.pad_right {
            x.conv1d(&self.weight, self.pad_left, self.stride, 1, 1)?
        } else {
            x.pad_with_zeros(2, self.pad_left, self.pad_right)?.conv1d(
                &self.weight,
                0,
                self.stride,
                1,
                1,
            )?
        };
        y.broadcast_add(&self.bias.reshape((1, self.bias.elem_count(), 1))?)
    }
}

/// Streaming state of one conv for one stream: its last `k - 1` inputs.
#[derive(Clone, Debug, PartialEq)]
pub struct ConvState {
    buf: Vec<f32>,
    warmup: usize,
}

impl ConvState {
    /// Bytes held.
    pub fn size_bytes(&self) -> usize {
        self.buf.capacity() * std::mem::size_of::<f32>()
    }
}

/// An eval-mode `BatchNorm1d` (weight, bias, running statistics; eps 1e-5).
#[derive(Clone, Debug)]
pub struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
    eps: f64,
}

impl BatchNorm {
    /// Loads `weight`, `bias`, `running_mean`, `running_var` (all `[c]`) under `vb`.
    pub fn new(c: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            weight: vb.get_with_hints(c, "weight", Init::Const(1.0))?,
            bias: vb.get_with_hints(c, "bias", Init::Const(0.0))?,
            running_mean: vb.get_with_hints(c, "running_mean", Init::Const(0.0))?,
            running_var: vb.get_with_hints(c, "running_var", Init::Const(1.0))?,
            eps,
        })
    }

    fn scale(&self) -> Result<Tensor> {
        self.weight.div(&(&self.running_var + self.eps)?.sqrt()?)
    }
}

/// Runs `f` on the contiguous f32 data of a CPU tensor without copying.
pub fn with_f32<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> Result<R> {
    let t = if t.is_contiguous() {
        t.clone()
    } else {
        t.contiguous()?
    };
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(CpuStorage::F32(data)) => {
            let start = layout.start_offset();
            Ok(f(&data[start..start + t.elem_count()]))
        }
        _ => candle_core::bail!(
            "expected an f32 CPU tensor, got {:?} on {:?}",
            t.dtype(),
            t.device().location()
        ),
    }
}

/// A new CPU tensor from owned f32 data.
pub fn tensor_from_vec(data: Vec<f32>, shape: &[usize], device: &Device) -> Result<Tensor> {
    Tensor::from_vec(data, shape, device)
}

#[cfg(test)]
mod tests {
    use super::small::{self, Isa};
    use super::{Gemm, sgemm_scaled};

    /// `dst (+)= scale * lhs * rhs` in f64, as the reference.
    #[allow(clippy::too_many_arguments)]
    fn naive(
        m: usize,
        n: usize,
        k: usize,
        lhs: &[f32],
        lhs_rs: usize,
        rhs: &[f32],
        rhs_rs: usize,
        dst: &mut [f32],
        dst_rs: usize,
        accumulate: bool,
        scale: f32,
    ) {
        for i in 0..m {
            for j in 0..n {
                let s: f64 = (0..k)
                    .map(|kk| lhs[i * lhs_rs + kk] as f64 * rhs[kk * rhs_rs + j] as f64)
                    .sum();
                let d = &mut dst[i * dst_rs + j];
                *d = if accumulate {
                    *d + (scale as f64 * s) as f32
                } else {
                    (scale as f64 * s) as f32
                };
            }
        }
    }

    /// A weight exactly representable in f16 runs through the f16 copy and gives the same
    /// bits as the f32 kernel, with every kernel this CPU runs; one that is not representable
    /// gets no f16 copy.
    #[test]
    fn f16_weights_give_the_f32_results_bit_for_bit() {
        for &(m, n, k) in &[
            (1, 7, 5),
            (5, 61, 96),
            (8, 128, 128),
            (13, 384, 128),
            (48, 40, 256),
            (3, 106, 17),
        ] {
            let w: Vec<f32> = values(k * n, 9)
                .iter()
                .map(|&v| half::f16::from_f32(v).to_f32())
                .collect();
            let Some(hw) = small::HalfWeight::exact(&w, k, n) else {
                assert!(
                    !small_kernel_available(),
                    "an f16-exact weight got no f16 copy"
                );
                return;
            };
            let lhs = values(m * k, 4);
            for isa in Isa::available().into_iter().filter(|i| m <= i.max_rows()) {
                for accumulate in [false, true] {
                    let init = values(m * n, 5);
                    let (mut a, mut b) = (init.clone(), init.clone());
                    let g = Gemm {
                        m,
                        n,
                        k,
                        dst: b.as_mut_ptr(),
                        dst_rs: n,
                        lhs: lhs.as_ptr(),
                        lhs_rs: k,
                        rhs: w.as_ptr(),
                        rhs_rs: n as isize,
                        rhs_cs: 1,
                        accumulate,
                    };
                    // SAFETY: lhs is m x k, the outputs m x n, w k x n, all row-major; `isa` is available.
                    unsafe {
                        assert!(small::run_half_with(
                            isa,
                            m,
                            lhs.as_ptr(),
                            k,
                            &hw,
                            a.as_mut_ptr(),
                            n,
                            accumulate
                        ));
                        assert!(small::try_run_with(isa, &g, 1.0));
                    }
                    assert_eq!(a, b, "{isa:?} {m}x{n}x{k} accumulate={accumulate}");
                }
            }
        }
        let mut w = vec![0.5f32; 16];
        w[3] = 0.1; // not an f16 value
        assert!(small::HalfWeight::exact(&w, 4, 4).is_none());
    }

    fn small_kernel_available() -> bool {
        Isa::best().is_some()
    }

    fn values(len: usize, seed: u32) -> Vec<f32> {
        (0..len)
            .map(|i| {
                (((i as u32).wrapping_mul(2_654_435_761).wrapping_add(seed) >> 8) % 1000) as f32
                    / 500.0
                    - 1.0
            })
            .collect()
    }

    /// Few-row products (the streaming path, any tile remainder, padded strides) and taller
    /// ones (gemm) both match the reference, through the default dispatch and through every
    /// few-row kernel this CPU runs; a row's result does not depend on the row count.
    #[test]
    fn products_of_every_shape_match_the_reference() {
        let kernels: Vec<Option<Isa>> = std::iter::once(None)
            .chain(Isa::available().into_iter().map(Some))
            .collect();
        for &(m, n, k) in &[
            (1, 1, 1),
            (1, 61, 7),
            (3, 16, 128),
            (5, 106, 9),
            (8, 48, 64),
            (9, 100, 33),
            (17, 384, 128),
            (48, 40, 256),
            (49, 130, 20),
            (64, 512, 128),
        ] {
            for accumulate in [false, true] {
                for &isa in &kernels {
                    if isa.is_some_and(|i| m > i.max_rows()) {
                        continue;
                    }
                    let (lhs_rs, rhs_rs, dst_rs) = (k + 3, n + 5, n + 2);
                    let lhs = values(m * lhs_rs, 1);
                    let rhs = values(k * rhs_rs, 2);
                    let init = values(m * dst_rs, 3);
                    let (mut got, mut want) = (init.clone(), init.clone());
                    let scale = 0.75;
                    let g = Gemm {
                        m,
                        n,
                        k,
                        dst: got.as_mut_ptr(),
                        dst_rs,
                        lhs: lhs.as_ptr(),
                        lhs_rs,
                        rhs: rhs.as_ptr(),
                        rhs_rs: rhs_rs as isize,
                        rhs_cs: 1,
                        accumulate,
                    };
                    let product = |g: &Gemm| {
                        // SAFETY: every buffer holds the rows and strides described; `isa` is available.
                        unsafe {
                            match isa {
                                None => sgemm_scaled(g, scale).expect("product"),
                                Some(isa) => assert!(
                                    small::try_run_with(isa, g, scale),
                                    "{isa:?} refused {m}x{n}x{k}"
                                ),
                            }
                        }
                    };
                    product(&g);
                    naive(
                        m, n, k, &lhs, lhs_rs, &rhs, rhs_rs, &mut want, dst_rs, accumulate, scale,
                    );
                    for i in 0..m {
                        for j in 0..dst_rs {
                            let (a, b) = (got[i * dst_rs + j], want[i * dst_rs + j]);
                            if j >= n {
                                assert_eq!(
                                    a,
                                    init[i * dst_rs + j],
                                    "{isa:?}: padding column {j} of row {i} was written ({m}x{n}x{k})"
                                );
                            } else {
                                assert!(
                                    (a - b).abs() <= 1e-4 * (1.0 + b.abs()),
                                    "{isa:?} {m}x{n}x{k} acc={accumulate}: [{i},{j}] {a} vs {b}"
                                );
                            }
                        }
                    }
                    // Row 0 alone equals row 0 of the batch, bit for bit (the few-row kernels).
                    if isa.map_or(m <= small::max_rows(), |i| m <= i.max_rows()) {
                        let mut one = init[..dst_rs].to_vec();
                        product(&Gemm {
                            m: 1,
                            dst: one.as_mut_ptr(),
                            ..g
                        });
                        assert_eq!(
                            &one[..n],
                            &got[..n],
                            "{isa:?} {m}x{n}x{k}: a row alone differs from the same row in a batch"
                        );
                    }
                }
            }
        }
    }
}
