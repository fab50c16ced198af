//! Differentiable ops of the training formulations whose candle-op versions are slow to
//! differentiate: the bias of a linear layer, LayerNorm and LeakyReLU.
//!
//! Both broadcast a `[dim]` parameter over every row; candle's backward of a broadcast sums the
//! gradient over the leading dimensions with its generic reduction, which walks the tensor
//! element by element with a division per element (its fast path only covers reductions over
//! the last dimensions). Here the parameter gradients are row sums accumulated row by row, and
//! LayerNorm's whole forward and backward are one pass each. LeakyReLU in candle ops is
//! `max(x, 0) + slope min(x, 0)`: four ops forward and two comparisons backward, here one each.

use candle_core::{
    CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};

/// The f32 values of a contiguous CPU operand of the custom op `op` (an error otherwise).
/// Shared by the kernels' custom ops ([`super::conv_diff`], [`super::scan_diff`]).
pub(super) fn f32_slice<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{op}: f32 only");
    };
    let Some((a, b)) = l.contiguous_offsets() else {
        candle_core::bail!("{op}: contiguous operands only");
    };
    Ok(&v[a..b])
}

/// A tensor's values as a flat f32 vector.
pub(super) fn values(x: &Tensor) -> Result<Vec<f32>> {
    x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
}

/// `x [rows, n]` with `f(x[row, j], r[j])` applied to every element (`r [n]` broadcast over
/// the rows), for the op `op`.
fn each_row(op: &str, x: &[f32], r: &[f32], f: impl Fn(&mut f32, f32)) -> Result<Vec<f32>> {
    let n = r.len();
    if n == 0 || !x.len().is_multiple_of(n) {
        candle_core::bail!("{op}: {} values for rows of {n}", x.len());
    }
    let mut out = x.to_vec();
    for row in out.chunks_exact_mut(n) {
        for (o, &v) in row.iter_mut().zip(r) {
            f(o, v);
        }
    }
    Ok(out)
}

/// `Σ_rows x[row, :]` of a `[rows, n]` buffer.
fn column_sums(x: &[f32], n: usize) -> Vec<f32> {
    let mut acc = vec![0f32; n];
    for row in x.chunks_exact(n) {
        for (a, v) in acc.iter_mut().zip(row) {
            *a += v;
        }
    }
    acc
}

/// `y [rows, n] + bias [n]`.
struct AddBias;

impl CustomOp2 for AddBias {
    fn name(&self) -> &'static str {
        "add-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (y, b) = (
            f32_slice(s1, l1, "add-bias")?,
            f32_slice(s2, l2, "add-bias")?,
        );
        let out = each_row("add-bias", y, b, |o, v| *o += v)?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        _y: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let n = bias.elem_count();
        let gb = column_sums(&values(grad)?, n);
        Ok((
            Some(grad.clone()),
            Some(Tensor::from_vec(gb, bias.shape(), bias.device())?.to_dtype(bias.dtype())?),
        ))
    }
}

/// `y [rows, n] + bias [n]` (bias broadcast over the rows), differentiable in both, with the
/// bias gradient summed row by row. Other devices and dtypes use candle's `broadcast_add`.
pub(crate) fn add_bias(y: &Tensor, bias: &Tensor) -> Result<Tensor> {
    if !y.device().is_cpu() || y.dtype() != DType::F32 || bias.dtype() != DType::F32 {
        return y.broadcast_add(bias);
    }
    y.contiguous()?.apply_op2(&bias.contiguous()?, AddBias)
}

/// `x [rows, n] * w [n]` (w broadcast over the rows).
struct MulRow;

impl CustomOp2 for MulRow {
    fn name(&self) -> &'static str {
        "mul-row"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (x, w) = (f32_slice(s1, l1, "mul-row")?, f32_slice(s2, l2, "mul-row")?);
        let out = each_row("mul-row", x, w, |o, v| *o *= v)?;
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let (xv, wv, gv) = (values(x)?, values(w)?, values(grad)?);
        let n = wv.len();
        let mut gx = gv.clone();
        let mut gw = vec![0f32; n];
        for ((gxr, xr), gr) in gx
            .chunks_exact_mut(n)
            .zip(xv.chunks_exact(n))
            .zip(gv.chunks_exact(n))
        {
            for k in 0..n {
                gxr[k] *= wv[k];
                gw[k] += gr[k] * xr[k];
            }
        }
        Ok((
            Some(Tensor::from_vec(gx, x.shape(), x.device())?.to_dtype(x.dtype())?),
            Some(Tensor::from_vec(gw, w.shape(), w.device())?.to_dtype(w.dtype())?),
        ))
    }
}

/// `x [..., n] * w [n]` (w broadcast over every leading index), differentiable in both, with
/// the gradient of `w` summed row by row. `w` may have any shape of `n` elements. Other
/// devices and dtypes use candle's `broadcast_mul`.
pub(crate) fn mul_row(x: &Tensor, w: &Tensor) -> Result<Tensor> {
    let n = w.elem_count();
    if !x.device().is_cpu() || x.dtype() != DType::F32 || w.dtype() != DType::F32 {
        let mut shape = vec![1; x.rank().max(1)];
        if let Some(last) = shape.last_mut() {
            *last = n;
        }
        return x.broadcast_mul(&w.reshape(shape)?);
    }
    x.contiguous()?
        .apply_op2(&w.flatten_all()?.contiguous()?, MulRow)
}

/// LayerNorm over the last dimension: `(x - mean) / sqrt(var + eps) * w + b` per row.
struct LayerNormOp {
    eps: f32,
}

/// Per row: `(mean, 1 / sqrt(var + eps))`, the statistics in f32 as candle's
/// `layer_norm_slow` computes them (mean of the row, then mean of the centred squares).
fn row_stats(row: &[f32], eps: f32) -> (f32, f32) {
    let n = row.len() as f32;
    let mean = row.iter().sum::<f32>() / n;
    let var = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    (mean, 1.0 / (var + eps).sqrt())
}

impl CustomOp3 for LayerNormOp {
    fn name(&self) -> &'static str {
        "layer-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "layer-norm")?;
        let w = f32_slice(s2, l2, "layer-norm")?;
        let b = f32_slice(s3, l3, "layer-norm")?;
        let n = w.len();
        if n == 0 || b.len() != n || x.len() % n != 0 {
            candle_core::bail!("layer-norm: {} values for rows of {n}", x.len());
        }
        let mut out = vec![0f32; x.len()];
        for (row, o) in x.chunks_exact(n).zip(out.chunks_exact_mut(n)) {
            let (mean, rstd) = row_stats(row, self.eps);
            for (((o, &v), &wv), &bv) in o.iter_mut().zip(row).zip(w).zip(b) {
                *o = (v - mean) * rstd * wv + bv;
            }
        }
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (xv, wv, gy) = (values(x)?, values(w)?, values(grad)?);
        let n = wv.len();
        let mut gx = vec![0f32; xv.len()];
        let (mut gw, mut gb) = (vec![0f32; n], vec![0f32; n]);
        let mut xhat = vec![0f32; n];
        for ((row, g), gxr) in xv
            .chunks_exact(n)
            .zip(gy.chunks_exact(n))
            .zip(gx.chunks_exact_mut(n))
        {
            let (mean, rstd) = row_stats(row, self.eps);
            let (mut sum_g, mut sum_gx) = (0f32, 0f32);
            for k in 0..n {
                let xh = (row[k] - mean) * rstd;
                xhat[k] = xh;
                gw[k] += g[k] * xh;
                gb[k] += g[k];
                let gh = g[k] * wv[k];
                sum_g += gh;
                sum_gx += gh * xh;
            }
            let (mg, mgx) = (sum_g / n as f32, sum_gx / n as f32);
            for k in 0..n {
                gxr[k] = rstd * (g[k] * wv[k] - mg - xhat[k] * mgx);
            }
        }
        let dev = x.device();
        Ok((
            Some(Tensor::from_vec(gx, x.shape(), dev)?.to_dtype(x.dtype())?),
            Some(Tensor::from_vec(gw, w.shape(), dev)?.to_dtype(w.dtype())?),
            Some(Tensor::from_vec(gb, b.shape(), dev)?.to_dtype(b.dtype())?),
        ))
    }
}

/// Differentiable LayerNorm over the last dimension (`candle_nn::ops::layer_norm_slow`'s
/// maths, one pass forward and backward). Other devices and dtypes use `layer_norm_slow`.
pub(crate) fn layer_norm_diff(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    let f32s = [x, w, b].iter().all(|t| t.dtype() == DType::F32);
    if !x.device().is_cpu() || !f32s {
        return candle_nn::ops::layer_norm_slow(x, w, b, eps);
    }
    x.contiguous()?
        .apply_op3(&w.contiguous()?, &b.contiguous()?, LayerNormOp { eps })
}

/// `x` where positive, `slope x` elsewhere.
struct LeakyRelu(f32);

impl CustomOp1 for LeakyRelu {
    fn name(&self) -> &'static str {
        "leaky-relu"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice(s, l, "leaky-relu")?;
        let y = x
            .iter()
            .map(|&v| if v > 0.0 { v } else { v * self.0 })
            .collect();
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (xv, gv) = (values(x)?, values(grad)?);
        let g: Vec<f32> = xv
            .iter()
            .zip(&gv)
            .map(|(&v, &g)| if v > 0.0 { g } else { g * self.0 })
            .collect();
        Ok(Some(
            Tensor::from_vec(g, x.shape(), x.device())?.to_dtype(x.dtype())?,
        ))
    }
}

/// LeakyReLU with negative slope `slope` (`candle_nn::ops::leaky_relu`'s values; its gradient
/// except at exactly 0, where this op takes the negative side's). Other devices and dtypes
/// use candle's.
pub(crate) fn leaky_relu(x: &Tensor, slope: f64) -> Result<Tensor> {
    if !x.device().is_cpu() || x.dtype() != DType::F32 {
        return candle_nn::ops::leaky_relu(x, slope);
    }
    x.contiguous()?.apply_op1(LeakyRelu(slope as f32))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;
    use crate::kernels::tests::max_diff;

    fn var(shape: &[usize]) -> Var {
        Var::from_tensor(&Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap()).unwrap()
    }

    /// Values and gradients equal candle's `broadcast_add` and `layer_norm_slow`.
    #[test]
    fn fused_ops_equal_the_candle_ops() {
        let (x, w, b) = (var(&[7, 5, 12]), var(&[12]), var(&[12]));
        let weight = Tensor::randn(0f32, 1.0, (7, 5, 12), &Device::Cpu).unwrap();
        let check = |ours: Tensor, theirs: Tensor, vars: &[&Var], what: &str| {
            assert!(max_diff(&ours, &theirs) < 1e-5, "{what} forward");
            let g1 = (ours * &weight)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            let g2 = (theirs * &weight)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (i, v) in vars.iter().enumerate() {
                let d = max_diff(
                    g1.get(v.as_tensor()).unwrap(),
                    g2.get(v.as_tensor()).unwrap(),
                );
                assert!(d < 1e-4, "{what} gradient {i}: {d}");
            }
        };
        let x2 = x.as_tensor().reshape((35, 12)).unwrap();
        check(
            add_bias(&x2, &b).unwrap().reshape((7, 5, 12)).unwrap(),
            x2.broadcast_add(&b).unwrap().reshape((7, 5, 12)).unwrap(),
            &[&x, &b],
            "add_bias",
        );
        check(
            mul_row(&x, &w).unwrap(),
            x.broadcast_mul(&w).unwrap(),
            &[&x, &w],
            "mul_row",
        );
        check(
            leaky_relu(&x, 0.2).unwrap(),
            candle_nn::ops::leaky_relu(&x, 0.2).unwrap(),
            &[&x],
            "leaky_relu",
        );
        check(
            layer_norm_diff(&x, &w, &b, 1e-5).unwrap(),
            candle_nn::ops::layer_norm_slow(&x, &w, &b, 1e-5).unwrap(),
            &[&x, &w, &b],
            "layer_norm",
        );
    }
}
