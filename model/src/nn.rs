//! Small building blocks shared by every network: linear layers, LayerNorm, activations,
//! convolutions with folded BatchNorm, and zero-copy access to CPU tensor data.
//!
//! Shapes follow PyTorch: `Linear(in, out)` holds `weight [out, in]`, `Conv1d` holds
//! `weight [out, in, k]` and acts on `[batch, channels, time]`.

use candle_core::{CpuStorage, D, DType, Device, Module, Result, Storage, Tensor};
use candle_nn::{Init, VarBuilder};

/// A PyTorch `nn.Linear`: `y = x W^T + b`, `weight [out, in]`, optional `bias [out]`.
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Tensor,
    bias: Option<Tensor>,
}

impl Linear {
    /// Loads `weight` (and `bias` when `bias` is true) under `vb`.
    pub fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / (in_dim as f64).sqrt();
        let weight = vb.get_with_hints((out_dim, in_dim), "weight", Init::Uniform { lo: -bound, up: bound })?;
        let bias = if bias {
            Some(vb.get_with_hints(out_dim, "bias", Init::Uniform { lo: -bound, up: bound })?)
        } else {
            None
        };
        Ok(Self { weight, bias })
    }

    /// Wraps existing tensors (`weight [out, in]`).
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self { weight, bias }
    }

    /// `weight [out, in]`.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// `bias [out]`.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
}

impl Module for Linear {
    /// `x [..., in]` -> `[..., out]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let in_dim = dims[dims.len() - 1];
        let rows = x.elem_count() / in_dim.max(1);
        // One 2-D GEMM over all leading dims: faster than a broadcast batched matmul.
        let x2 = x.reshape((rows, in_dim))?;
        let y = x2.matmul(&self.weight.t()?)?;
        let y = match &self.bias {
            Some(b) => y.broadcast_add(b)?,
            None => y,
        };
        let mut out_dims = dims;
        let last = out_dims.len() - 1;
        out_dims[last] = self.weight.dim(0)?;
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
        let weight = vb.get_with_hints((num, dim), "weight", Init::Randn { mean: 0.0, stdev: 1.0 })?;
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
#[derive(Clone, Debug)]
pub struct Conv1d {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    padding: usize,
}

impl Conv1d {
    /// Loads `weight [out, in, k]` and `bias [out]` under `vb`.
    pub fn new(in_c: usize, out_c: usize, k: usize, stride: usize, padding: usize, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / ((in_c * k) as f64).sqrt();
        let weight = vb.get_with_hints((out_c, in_c, k), "weight", Init::Uniform { lo: -bound, up: bound })?;
        let bias = vb.get_with_hints(out_c, "bias", Init::Uniform { lo: -bound, up: bound })?;
        Ok(Self { weight, bias, stride, padding })
    }

    /// Folds an eval-mode BatchNorm that follows this conv into its weights:
    /// `bn(conv(x)) = conv'(x)` with `w' = w * g / sqrt(var + eps)`, `b' = (b - mean) * g / sqrt(var + eps) + beta`.
    pub fn fold_batch_norm(&self, bn: &BatchNorm) -> Result<Self> {
        let scale = bn.scale()?;
        let weight = self.weight.broadcast_mul(&scale.reshape((scale.elem_count(), 1, 1))?)?;
        let bias = ((&self.bias - &bn.running_mean)? * &scale)?.add(&bn.bias)?;
        Ok(Self { weight, bias, stride: self.stride, padding: self.padding })
    }

    /// Wraps existing tensors: `weight [out, in, k]`, `bias [out]`.
    pub fn from_parts(weight: Tensor, bias: Tensor, stride: usize, padding: usize) -> Self {
        Self { weight, bias, stride, padding }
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

    /// Symmetric zero padding.
    pub fn padding(&self) -> usize {
        self.padding
    }

    /// `bias [out]`.
    pub fn bias(&self) -> &Tensor {
        &self.bias
    }
}

impl Module for Conv1d {
    /// `x [batch, in, time]` -> `[batch, out, (time + 2 pad - k) / stride + 1]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = x.conv1d(&self.weight, self.padding, self.stride, 1, 1)?;
        y.broadcast_add(&self.bias.reshape((1, self.bias.elem_count(), 1))?)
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
    let t = if t.is_contiguous() { t.clone() } else { t.contiguous()? };
    let (storage, layout) = t.storage_and_layout();
    match &*storage {
        Storage::Cpu(CpuStorage::F32(data)) => {
            let start = layout.start_offset();
            Ok(f(&data[start..start + t.elem_count()]))
        }
        _ => candle_core::bail!("expected an f32 CPU tensor, got {:?} on {:?}", t.dtype(), t.device().location()),
    }
}

/// A new CPU tensor from owned f32 data.
pub fn tensor_from_vec(data: Vec<f32>, shape: &[usize], device: &Device) -> Result<Tensor> {
    Tensor::from_vec(data, shape, device)
}
