//! The differentiable time-major `Conv1d` (training) as one candle op with a hand-written
//! backward pass.
//!
//! candle 0.11's own `conv1d` backward is wrong (its kernel and padded-input gradients disagree
//! with finite differences), so the training formulation was an explicit im2col built from
//! pad, `k` narrows and a cat, times the `[k * in, out]` weight, plus a broadcast bias. Its
//! backward pays for that structure: each narrow's gradient is a zero-padded copy of the whole
//! input added to the others, the cat and the pad copy again, and the bias gradient goes
//! through candle's slow reduction over leading dimensions. This op keeps the same maths (an
//! im2col product) with one im2col copy forward, and backward the two products of a matmul's
//! gradient, a col2im scatter-add and a row sum:
//! `∂W = ∂yᵀ cols`, `∂cols = ∂y W` (scattered back onto the padded input), `∂b = Σ_rows ∂y`.

use candle_core::{CpuStorage, CustomOp3, DType, Device, Layout, Result, Shape, Tensor};

use super::diff_ops::{f32_slice, values};

/// Geometry of one conv call.
#[derive(Clone, Copy, Debug)]
struct Geom {
    b: usize,
    t: usize,
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    pad_left: usize,
    t_out: usize,
}

impl Geom {
    /// Row `r` of window `bi`'s im2col matrix, tap `j`: the padded input frame
    /// `r * stride + j`, or `None` inside the zero padding.
    #[inline(always)]
    fn source(&self, r: usize, j: usize) -> Option<usize> {
        (r * self.stride + j)
            .checked_sub(self.pad_left)
            .filter(|&f| f < self.t)
    }

    /// The im2col matrix `[b * t_out, in * k]` of `x [b, t, in]`, channel-major within a
    /// row (column `c * k + j` is channel `c` at tap `j`), so that the weight `[out, in, k]`
    /// is its `[out, in * k]` matrix as stored.
    fn im2col(&self, x: &[f32]) -> Vec<f32> {
        let (ci, k) = (self.c_in, self.k);
        let ki = ci * k;
        let mut cols = vec![0f32; self.b * self.t_out * ki];
        for bi in 0..self.b {
            let xb = &x[bi * self.t * ci..(bi + 1) * self.t * ci];
            for r in 0..self.t_out {
                let row = &mut cols[(bi * self.t_out + r) * ki..(bi * self.t_out + r + 1) * ki];
                for j in 0..k {
                    if let Some(f) = self.source(r, j) {
                        let src = &xb[f * ci..(f + 1) * ci];
                        for (c, &v) in src.iter().enumerate() {
                            row[c * k + j] = v;
                        }
                    }
                }
            }
        }
        cols
    }

    /// The gradient of `x` from the gradient of its im2col matrix (the transpose of
    /// [`Self::im2col`]: every copied value adds its gradient back to its source).
    fn col2im(&self, gcols: &[f32]) -> Vec<f32> {
        let (ci, k) = (self.c_in, self.k);
        let ki = ci * k;
        let mut gx = vec![0f32; self.b * self.t * ci];
        for bi in 0..self.b {
            let gxb = &mut gx[bi * self.t * ci..(bi + 1) * self.t * ci];
            for r in 0..self.t_out {
                let row = &gcols[(bi * self.t_out + r) * ki..(bi * self.t_out + r + 1) * ki];
                for j in 0..k {
                    if let Some(f) = self.source(r, j) {
                        for (c, g) in gxb[f * ci..(f + 1) * ci].iter_mut().enumerate() {
                            *g += row[c * k + j];
                        }
                    }
                }
            }
        }
        gx
    }
}

/// The op: `x [b, t, in]`, `weight [out, in, k]`, `bias [out]` -> `[b, t_out, out]`.
struct ConvOp(Geom);

impl CustomOp3 for ConvOp {
    fn name(&self) -> &'static str {
        "conv1d-time-major"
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
        let g = self.0;
        let (x, w, bias) = (
            f32_slice(s1, l1, "conv")?,
            f32_slice(s2, l2, "conv")?,
            f32_slice(s3, l3, "conv")?,
        );
        let (rows, ki) = (g.b * g.t_out, g.k * g.c_in);
        let dev = Device::Cpu;
        let cols = Tensor::from_vec(g.im2col(x), (rows, ki), &dev)?;
        let wm = Tensor::from_slice(w, (g.c_out, ki), &dev)?;
        let mut y = cols.matmul(&wm.t()?)?.flatten_all()?.to_vec1::<f32>()?;
        for row in y.chunks_exact_mut(g.c_out) {
            for (v, b) in row.iter_mut().zip(bias) {
                *v += b;
            }
        }
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.t_out, g.c_out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = self.0;
        let (rows, ki) = (g.b * g.t_out, g.k * g.c_in);
        let dev = Device::Cpu;
        let gy_v = values(grad)?;
        let mut gb = vec![0f32; g.c_out];
        for row in gy_v.chunks_exact(g.c_out) {
            for (a, v) in gb.iter_mut().zip(row) {
                *a += v;
            }
        }
        let gy = Tensor::from_vec(gy_v, (rows, g.c_out), &dev)?;
        let cols = Tensor::from_vec(g.im2col(&values(x)?), (rows, ki), &dev)?;
        let wm = Tensor::from_vec(values(w)?, (g.c_out, ki), &dev)?;
        let gw = gy.t()?.matmul(&cols)?.flatten_all()?.to_vec1::<f32>()?;
        let gcols = gy.matmul(&wm)?.flatten_all()?.to_vec1::<f32>()?;
        let out_dev = x.device();
        Ok((
            Some(Tensor::from_vec(g.col2im(&gcols), x.shape(), out_dev)?.to_dtype(x.dtype())?),
            Some(Tensor::from_vec(gw, w.shape(), out_dev)?.to_dtype(w.dtype())?),
            Some(Tensor::from_vec(gb, bias.shape(), out_dev)?.to_dtype(bias.dtype())?),
        ))
    }
}

/// The differentiable `Conv1d` of `x [b, t, in]` with `weight [out, in, k]`, `bias [out]`,
/// `stride` and zero padding `(pad_left, pad_right)`: `[b, t_out, out]`. `None` when the op
/// does not apply (not f32 on the CPU, or no output frame): the caller keeps its own path.
pub(crate) fn conv1d_time_major(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    (pad_left, pad_right): (usize, usize),
) -> Result<Option<Tensor>> {
    let f32s = [x, weight, bias].iter().all(|t| t.dtype() == DType::F32);
    if !x.device().is_cpu() || !f32s || stride == 0 {
        return Ok(None);
    }
    let (b, t, c_in) = x.dims3()?;
    let (c_out, w_in, k) = weight.dims3()?;
    if w_in != c_in {
        candle_core::bail!("conv expects {w_in} input channels, got {c_in}");
    }
    let padded = t + pad_left + pad_right;
    if padded < k || b == 0 {
        return Ok(None);
    }
    let geom = Geom {
        b,
        t,
        c_in,
        c_out,
        k,
        stride,
        pad_left,
        t_out: (padded - k) / stride + 1,
    };
    Ok(Some(x.contiguous()?.apply_op3(
        &weight.contiguous()?,
        &bias.contiguous()?,
        ConvOp(geom),
    )?))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use candle_core::Var;

    use super::*;
    use crate::kernels::tests::max_diff;

    /// The former formulation: pad, `k` narrows (every `stride`-th row), cat, matmul, bias.
    fn reference(
        x: &Tensor,
        w: &Tensor,
        b: &Tensor,
        stride: usize,
        pads: (usize, usize),
    ) -> Tensor {
        let (bs, _, c_in) = x.dims3().unwrap();
        let (c_out, _, k) = w.dims3().unwrap();
        let padded = x.pad_with_zeros(1, pads.0, pads.1).unwrap();
        let t_out = (padded.dim(1).unwrap() - k) / stride + 1;
        let idx: Vec<u32> = (0..t_out).map(|i| (i * stride) as u32).collect();
        let idx = Tensor::from_vec(idx, t_out, x.device()).unwrap();
        let span = (t_out - 1) * stride + 1;
        let cols: Vec<Tensor> = (0..k)
            .map(|j| {
                let view = padded.narrow(1, j, span).unwrap().contiguous().unwrap();
                view.index_select(&idx, 1).unwrap()
            })
            .collect();
        let cols = Tensor::cat(&cols, 2)
            .unwrap()
            .reshape((bs * t_out, k * c_in))
            .unwrap();
        let wm = w
            .permute((2, 1, 0))
            .unwrap()
            .contiguous()
            .unwrap()
            .reshape((k * c_in, c_out))
            .unwrap();
        cols.matmul(&wm)
            .unwrap()
            .broadcast_add(b)
            .unwrap()
            .reshape((bs, t_out, c_out))
            .unwrap()
    }

    /// Values and the gradients of input, weight and bias equal the pad / narrow / cat /
    /// matmul formulation (whose gradients `tests/training_paths.rs` checks against finite
    /// differences), for strides 1 and 2 and symmetric, causal and right-only padding.
    #[test]
    fn conv_op_equals_the_im2col_formulation() {
        let dev = Device::Cpu;
        let var =
            |s: &[usize]| Var::from_tensor(&Tensor::randn(0f32, 1.0, s, &dev).unwrap()).unwrap();
        for (stride, pads, k) in [
            (1, (1, 1), 3),
            (2, (1, 1), 4),
            (1, (2, 0), 3),
            (1, (0, 3), 4),
            (2, (0, 0), 3),
        ] {
            let (x, w, b) = (var(&[3, 13, 5]), var(&[7, 5, k]), var(&[7]));
            let ours = conv1d_time_major(&x, &w, &b, stride, pads)
                .unwrap()
                .unwrap();
            let theirs = reference(&x, &w, &b, stride, pads);
            assert_eq!(ours.dims(), theirs.dims());
            assert!(max_diff(&ours, &theirs) < 1e-5, "{stride} {pads:?} forward");
            let wt = Tensor::randn(0f32, 1.0, ours.dims(), &dev).unwrap();
            let g1 = (ours * &wt).unwrap().sum_all().unwrap().backward().unwrap();
            let g2 = (theirs * &wt)
                .unwrap()
                .sum_all()
                .unwrap()
                .backward()
                .unwrap();
            for (name, v) in [("x", &x), ("w", &w), ("b", &b)] {
                let d = max_diff(
                    g1.get(v.as_tensor()).unwrap(),
                    g2.get(v.as_tensor()).unwrap(),
                );
                assert!(d < 1e-4, "{stride} {pads:?} {name}: {d}");
            }
        }
    }
}
