//! [`Conv1d`] (with folded [`BatchNorm`]) over `[batch, channels, time]`, as one GEMM over
//! strided windows of the padded input, and its streaming [`ConvState`].

use super::*;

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
    half: std::sync::Arc<WeightCopies>,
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
    /// gradients disagree with finite differences, `tests/training_paths.rs`). On the CPU in
    /// f32 the same product runs as one op with its own backward (`kernels::conv_diff`).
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
        // The same im2col product as one op with its own backward (kernels::conv_diff).
        let pads = (self.pad_left, self.pad_right);
        if let Some(y) = crate::kernels::conv_diff::conv1d_time_major(
            x,
            &self.weight,
            &self.bias,
            self.stride,
            pads,
        )? {
            return Ok(y);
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
            // The lhs view reads rows r*s*in_c .. r*s*in_c + k*in_c of `src` (overlapping
            // windows of the padded input, an im2col without the copy).
            matmul_layer(
                MatMul {
                    m: t_out,
                    n: out_c,
                    k: k * in_c,
                    dst: &mut dst,
                    dst_rs: out_c,
                    lhs: src,
                    lhs_rs: s * in_c,
                    rhs: w,
                    rhs_rs: out_c,
                    rhs_cs: 1,
                    accumulate: true,
                },
                &self.half,
            )?;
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

    /// Streaming steps for `n` streams, `frames` frames each: `x [n, frames, in]` (stream-major: the
    /// new input frames of stream 0, then of stream 1, ...; `frames = x.len() / (n * in)`)
    /// -> `[n, frames, out]`, each output the frame `lookahead()` back. `ready[i * frames + j]` is false
    /// while stream `i` is still warming up at its frame `j` (that row is then meaningless and
    /// must be dropped). All `n * frames` rows go through one matrix product.
    pub fn step_multi(
        &self,
        x: &[f32],
        states: &mut [&mut ConvState],
    ) -> Result<(Vec<f32>, Vec<bool>)> {
        let (out_c, in_c, k) = self.weight.dims3()?;
        let n = states.len();
        let t = x.len().checked_div(n * in_c).unwrap_or(0);
        if t == 0 || x.len() != n * t * in_c || states.iter().any(|s| s.buf.len() != (k - 1) * in_c)
        {
            candle_core::bail!(
                "conv step: {} values for {n} streams of {in_c} channels",
                x.len()
            );
        }
        let (w, bias) = self.packed()?;
        let kin = k * in_c;
        let hist = (k - 1) * in_c;
        let mut cols = Vec::with_capacity(n * t * kin);
        for (i, s) in states.iter_mut().enumerate() {
            // Over the stream's last k-1 inputs followed by its t new ones, output j reads
            // the k consecutive input frames starting at j.
            let new = &x[i * t * in_c..(i + 1) * t * in_c];
            for j in 0..t {
                let from_buf = hist.saturating_sub(j * in_c);
                cols.extend_from_slice(&s.buf[hist - from_buf..]);
                let start = (j * in_c).saturating_sub(hist);
                cols.extend_from_slice(&new[start..(j + 1) * in_c]);
            }
            // Keep the last k-1 inputs.
            if t * in_c >= hist {
                s.buf.copy_from_slice(&new[t * in_c - hist..]);
            } else {
                s.buf.copy_within(t * in_c.., 0);
                s.buf[hist - t * in_c..].copy_from_slice(new);
            }
        }
        let mut out = Vec::with_capacity(n * t * out_c);
        for _ in 0..n * t {
            out.extend_from_slice(bias);
        }
        let product = MatMul {
            m: n * t,
            n: out_c,
            k: kin,
            dst: &mut out,
            dst_rs: out_c,
            lhs: &cols,
            lhs_rs: kin,
            rhs: w,
            rhs_rs: out_c,
            rhs_cs: 1,
            accumulate: true,
        };
        matmul_weight(product, &self.half)?;
        let mut ready = Vec::with_capacity(n * t);
        for s in states.iter_mut() {
            for _ in 0..t {
                if s.warmup > 0 {
                    s.warmup -= 1;
                    ready.push(false);
                } else {
                    ready.push(true);
                }
            }
        }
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
