//! Small building blocks shared by every network: linear layers, LayerNorm, activations,
//! convolutions with folded BatchNorm, and zero-copy access to CPU tensor data.
//!
//! Shapes follow PyTorch: `Linear(in, out)` holds `weight [out, in]`, `Conv1d` holds
//! `weight [out, in, k]` and acts on `[batch, channels, time]`.

use candle_core::{CpuStorage, D, DType, Module, Result, Storage, Tensor};

use crate::kernels::{MatMul, WeightCopies, matmul_layer, matmul_weight};
use candle_nn::{Init, VarBuilder};

mod conv;

pub use conv::{BatchNorm, Conv1d, ConvState};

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
    half: std::sync::Arc<WeightCopies>,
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
                let product = MatMul {
                    m,
                    n,
                    k,
                    dst: &mut out,
                    dst_rs: n,
                    lhs: xs,
                    lhs_rs: k,
                    rhs: w,
                    rhs_rs: n,
                    rhs_cs: 1,
                    accumulate,
                };
                matmul_weight(product, &self.half)
            })
        })???;
        Tensor::from_vec(out, (m, n), x.device())
    }
}

pub use crate::kernels::{few_row_kernel_rows, reduced_precision, set_reduced_precision};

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
                Some(b) => crate::kernels::diff_ops::add_bias(&y, b)?,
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
            crate::kernels::diff_ops::layer_norm_diff(&x, &self.weight, &self.bias, self.eps as f32)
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
    crate::kernels::diff_ops::leaky_relu(x, slope)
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
