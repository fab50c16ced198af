//! The selective scan of the mixer's differentiable (training) formulation as ONE candle op
//! with a hand-written backward pass.
//!
//! In candle ops the scan is a loop over frames of ~8 broadcast ops on `[batch, d_inner,
//! d_state]` tensors, and its backward reduces every broadcast again (candle's reduction over
//! a non-last dimension walks the tensor element by element with a division per element):
//! with 64-frame windows that was most of a stage-2 training step. This op computes the same
//! maths in one pass over memory forward, and one recomputation plus one reverse pass backward.
//!
//! Forward, per window, channel `d` and state `k`, with `A = -exp(A_log)`:
//! `s_t = exp(δ_t A) s_{t-1} + δ_t u_t B_t`, `y_t = Σ_k s_t C_t`.
//! Backward, with `g_t = ∂L/∂s_t` accumulated from `t = T-1` down
//! (`g_t = gy_t C_t + exp(δ_{t+1} A) g_{t+1}`):
//! `∂C_t = Σ_d gy_t s_t`, `∂B_t = Σ_d g_t δ_t u_t`, `∂u_t = Σ_k g_t δ_t B_t`,
//! `∂δ_t = Σ_k g_t (s_{t-1} exp(δ_t A) A + u_t B_t)`, `∂A = Σ_{b,t} g_t s_{t-1} exp(δ_t A) δ_t`.
//! The entry state `s_{-1}` is a constant (the carried state of a chunked sequence).

use std::sync::{Arc, Mutex};

use candle_core::{CpuStorage, CustomOp3, DType, Layout, Result, Shape, Tensor};

use super::diff_ops::f32_slice;
use super::scan::fast_exp;

/// Sizes of one scan.
#[derive(Clone, Copy, Debug)]
struct Dims {
    b: usize,
    t: usize,
    di: usize,
    n: usize,
}

/// The op: inputs `du [b, t, 2 di]` (`δ | u`), `bc [b, t, 2 n]` (`B | C`), `a [di, n]`;
/// output `y [b, t, di]`. The final states go to `s_end`.
struct SelectiveScan {
    dims: Dims,
    /// Entry states `[b, di, n]`.
    s0: Vec<f32>,
    /// The states after the last frame, `[b, di, n]`, written by the forward pass.
    s_end: Arc<Mutex<Vec<f32>>>,
}

/// Runs the scan of window `bi` from its entry state; `visit(ti, s_prev, s)` sees the states
/// before and after frame `ti` (`s_prev` is `s` of the previous frame).
#[inline(always)]
fn scan_window(
    d: Dims,
    bi: usize,
    du: &[f32],
    bc: &[f32],
    a: &[f32],
    state: &mut [f32],
    mut visit: impl FnMut(usize, &[f32]),
) {
    let Dims { t, di, n, .. } = d;
    for ti in 0..t {
        let row = &du[(bi * t + ti) * 2 * di..(bi * t + ti + 1) * 2 * di];
        let bcr = &bc[(bi * t + ti) * 2 * n..(bi * t + ti + 1) * 2 * n];
        let bm = &bcr[..n];
        for c in 0..di {
            let (delta, uu) = (row[c], row[di + c]);
            let du_c = delta * uu;
            let s = &mut state[c * n..(c + 1) * n];
            let ac = &a[c * n..(c + 1) * n];
            for ((s, &av), &bv) in s.iter_mut().zip(ac).zip(bm) {
                *s = fast_exp(delta * av) * *s + du_c * bv;
            }
        }
        visit(ti, state);
    }
}

/// Runs `f(args)` compiled for AVX-512 or AVX2 + FMA when the CPU has them (the loops over
/// the `d_state` lanes vectorise), else as plain code.
macro_rules! dispatch {
    ($f:ident($($arg:expr),*)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU supports the features the function was compiled for.
                unsafe { $f::avx512($($arg),*) }
            } else if std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
            {
                // SAFETY: as above.
                unsafe { $f::avx2($($arg),*) }
            } else {
                $f::plain($($arg),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $f::plain($($arg),*)
        }
    }};
}

/// One function body compiled three ways (see [`dispatch`]).
macro_rules! multiversion {
    ($name:ident($($p:ident: $t:ty),*) -> $ret:ty $body:block) => {
        mod $name {
            use super::*;
            #[inline(always)]
            fn body($($p: $t),*) -> $ret $body
            pub(super) fn plain($($p: $t),*) -> $ret {
                body($($p),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx512f")]
            pub(super) fn avx512($($p: $t),*) -> $ret {
                body($($p),*)
            }
            #[cfg(target_arch = "x86_64")]
            #[target_feature(enable = "avx2,fma")]
            pub(super) fn avx2($($p: $t),*) -> $ret {
                body($($p),*)
            }
        }
    };
}

multiversion!(forward(d: Dims, s0: &[f32], du: &[f32], bc: &[f32], a: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let Dims { b, t, di, n } = d;
        let mut y = vec![0f32; b * t * di];
        let mut s_end = vec![0f32; b * di * n];
        for bi in 0..b {
            let state = &mut s_end[bi * di * n..(bi + 1) * di * n];
            state.copy_from_slice(&s0[bi * di * n..(bi + 1) * di * n]);
            let y_b = &mut y[bi * t * di..(bi + 1) * t * di];
            scan_window(d, bi, du, bc, a, state, |ti, s| {
                let cm = &bc[(bi * t + ti) * 2 * n + n..(bi * t + ti + 1) * 2 * n];
                for (c, yv) in y_b[ti * di..(ti + 1) * di].iter_mut().enumerate() {
                    *yv = s[c * n..(c + 1) * n]
                        .iter()
                        .zip(cm)
                        .map(|(s, c)| s * c)
                        .sum();
                }
            });
        }
    (y, s_end)
});

/// `(∂δ|u, ∂B|C, ∂A)` from `gy [b, t, di]`.
type Grads = (Vec<f32>, Vec<f32>, Vec<f32>);

multiversion!(backward(d: Dims, s0: &[f32], du_v: &[f32], bc_v: &[f32], a_v: &[f32], gy: &[f32]) -> Grads {
    let Dims { b, t, di, n } = d;
        let mut g_du = vec![0f32; b * t * 2 * di];
        let mut g_bc = vec![0f32; b * t * 2 * n];
        let mut g_a = vec![0f32; di * n];
        // Per window: the states s_{-1} .. s_{T-1} again, then the reverse pass.
        let mut states = vec![0f32; (t + 1) * di * n];
        let mut gs = vec![0f32; di * n];
        let (mut gb_acc, mut gc_acc) = (vec![0f32; n], vec![0f32; n]);
        let (mut gd_k, mut gu_k) = (vec![0f32; n], vec![0f32; n]);
        for bi in 0..b {
            states[..di * n].copy_from_slice(&s0[bi * di * n..(bi + 1) * di * n]);
            let mut state = states[..di * n].to_vec();
            scan_window(d, bi, du_v, bc_v, a_v, &mut state, |ti, s| {
                states[(ti + 1) * di * n..(ti + 2) * di * n].copy_from_slice(s);
            });
            gs.fill(0.0);
            for ti in (0..t).rev() {
                let base = bi * t + ti;
                let row = &du_v[base * 2 * di..(base + 1) * 2 * di];
                let bcr = &bc_v[base * 2 * n..(base + 1) * 2 * n];
                let (bm, cm) = bcr.split_at(n);
                let gy_t = &gy[base * di..(base + 1) * di];
                let s_prev = &states[ti * di * n..(ti + 1) * di * n];
                let s_now = &states[(ti + 1) * di * n..(ti + 2) * di * n];
                gb_acc.fill(0.0);
                gc_acc.fill(0.0);
                let g_row = &mut g_du[base * 2 * di..(base + 1) * 2 * di];
                let (bm, cm) = (&bm[..n], &cm[..n]);
                let (gb_acc, gc_acc) = (&mut gb_acc[..n], &mut gc_acc[..n]);
                let (gd_k, gu_k) = (&mut gd_k[..n], &mut gu_k[..n]);
                for c in 0..di {
                    let (delta, uu, gyv) = (row[c], row[di + c], gy_t[c]);
                    let du_c = delta * uu;
                    let r = c * n..(c + 1) * n;
                    let (gs_c, ac, ga_c) =
                        (&mut gs[r.clone()], &a_v[r.clone()], &mut g_a[r.clone()]);
                    let (sp, sn) = (&s_prev[r.clone()], &s_now[r]);
                    // Element-wise over the states (vectorised); the two sums over k after.
                    for k in 0..n {
                        let g = gs_c[k] + gyv * cm[k];
                        gc_acc[k] += gyv * sn[k];
                        let da = fast_exp(delta * ac[k]);
                        let g_da = g * sp[k] * da;
                        gd_k[k] = g_da * ac[k] + g * uu * bm[k];
                        ga_c[k] += g_da * delta;
                        gu_k[k] = g * delta * bm[k];
                        gb_acc[k] += g * du_c;
                        gs_c[k] = g * da;
                    }
                    g_row[c] = gd_k.iter().sum();
                    g_row[di + c] = gu_k.iter().sum();
                }
                let gbc_row = &mut g_bc[base * 2 * n..(base + 1) * 2 * n];
                gbc_row[..n].copy_from_slice(gb_acc);
                gbc_row[n..].copy_from_slice(gc_acc);
            }
        }
    (g_du, g_bc, g_a)
});

impl CustomOp3 for SelectiveScan {
    fn name(&self) -> &'static str {
        "selective-scan"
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
        let d = self.dims;
        let Dims { b, t, di, n } = d;
        let (du, bc, a) = (
            f32_slice(s1, l1, "δ|u")?,
            f32_slice(s2, l2, "B|C")?,
            f32_slice(s3, l3, "A")?,
        );
        if du.len() != b * t * 2 * di || bc.len() != b * t * 2 * n || a.len() != di * n {
            candle_core::bail!("selective scan: operand sizes do not match {d:?}");
        }
        let (y, s_end) = dispatch!(forward(d, &self.s0, du, bc, a));
        if let Ok(mut slot) = self.s_end.lock() {
            *slot = s_end;
        }
        Ok((CpuStorage::F32(y), Shape::from((b, t, di))))
    }

    fn bwd(
        &self,
        du: &Tensor,
        bc: &Tensor,
        a: &Tensor,
        _res: &Tensor,
        grad_res: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.dims;
        let Dims { b, t, di, n } = d;
        let flat = |x: &Tensor| -> Result<Vec<f32>> {
            x.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()
        };
        let (du_v, bc_v, a_v, gy) = (flat(du)?, flat(bc)?, flat(a)?, flat(grad_res)?);
        let (g_du, g_bc, g_a) = dispatch!(backward(d, &self.s0, &du_v, &bc_v, &a_v, &gy));
        let dev = du.device();
        Ok((
            Some(Tensor::from_vec(g_du, (b, t, 2 * di), dev)?.to_dtype(du.dtype())?),
            Some(Tensor::from_vec(g_bc, (b, t, 2 * n), dev)?.to_dtype(bc.dtype())?),
            Some(Tensor::from_vec(g_a, (di, n), dev)?.to_dtype(a.dtype())?),
        ))
    }
}

/// The differentiable selective scan of `delta, u [b, t, di]`, `bm, cm [b, t, n]`, `a [di, n]`
/// from the constant entry states `s0 [b, di, n]`: returns `y [b, t, di]` (`Σ_k s_t C_t`,
/// without the `D` skip) and the final states `[b, di, n]` (values, detached). f32 only.
pub(crate) fn selective_scan(
    delta: &Tensor,
    u: &Tensor,
    bm: &Tensor,
    cm: &Tensor,
    a: &Tensor,
    s0: &Tensor,
) -> Result<(Tensor, Tensor)> {
    let (b, t, di) = delta.dims3()?;
    let n = bm.dim(2)?;
    let du = Tensor::cat(&[delta, u], 2)?.contiguous()?;
    let bc = Tensor::cat(&[bm, cm], 2)?.contiguous()?;
    let a = a.contiguous()?;
    let s0v = s0.detach().flatten_all()?.to_vec1::<f32>()?;
    if s0v.len() != b * di * n || a.dims2()? != (di, n) {
        candle_core::bail!("selective scan: states or A do not match [{b}, {di}, {n}]");
    }
    let s_end = Arc::new(Mutex::new(Vec::new()));
    let op = SelectiveScan {
        dims: Dims { b, t, di, n },
        s0: s0v,
        s_end: s_end.clone(),
    };
    let y = du.apply_op3(&bc, &a, op)?;
    let s_end = s_end
        .lock()
        .map_err(|_| candle_core::Error::Msg("selective scan: poisoned state".into()))?
        .clone();
    Ok((y, Tensor::from_vec(s_end, (b, di, n), delta.device())?))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use candle_core::{Device, Var};

    use super::*;
    use crate::kernels::tests::max_diff;

    /// The loop the op replaces (the mixer's former training formulation).
    fn reference(
        delta: &Tensor,
        u: &Tensor,
        bm: &Tensor,
        cm: &Tensor,
        a: &Tensor,
        s0: &Tensor,
    ) -> (Tensor, Tensor) {
        let (b, t, di) = delta.dims3().unwrap();
        let n = bm.dim(2).unwrap();
        let mut s = s0.clone();
        let mut ys = Vec::new();
        for ti in 0..t {
            let dl = delta.narrow(1, ti, 1).unwrap().reshape((b, di, 1)).unwrap();
            let ut = u.narrow(1, ti, 1).unwrap().reshape((b, di, 1)).unwrap();
            let bt = bm.narrow(1, ti, 1).unwrap().reshape((b, 1, n)).unwrap();
            let ct = cm.narrow(1, ti, 1).unwrap().reshape((b, 1, n)).unwrap();
            let da = dl
                .broadcast_mul(&a.unsqueeze(0).unwrap())
                .unwrap()
                .exp()
                .unwrap();
            s = ((da * &s).unwrap() + (dl * ut).unwrap().broadcast_mul(&bt).unwrap()).unwrap();
            ys.push(s.broadcast_mul(&ct).unwrap().sum(2).unwrap());
        }
        (Tensor::stack(&ys, 1).unwrap(), s)
    }

    /// Values, final states and every input's gradient equal the candle-ops loop.
    #[test]
    fn fused_scan_equals_the_op_loop_forward_and_backward() {
        let dev = Device::Cpu;
        let (b, t, di, n) = (3, 11, 6, 4);
        let var = |shape: &[usize], lo: f32, hi: f32| {
            let x = Tensor::rand(lo, hi, shape, &dev).unwrap();
            Var::from_tensor(&x).unwrap()
        };
        let delta = var(&[b, t, di], 0.01, 0.5);
        let u = var(&[b, t, di], -1.0, 1.0);
        let bm = var(&[b, t, n], -1.0, 1.0);
        let cm = var(&[b, t, n], -1.0, 1.0);
        let a = var(&[di, n], -2.0, -0.1);
        let s0 = Tensor::rand(-0.5f32, 0.5, (b, di, n), &dev).unwrap();
        let w = Tensor::rand(-1f32, 1.0, (b, t, di), &dev).unwrap();
        let (y_ref, s_ref) = reference(&delta, &u, &bm, &cm, &a, &s0);
        let (y, s_end) = selective_scan(&delta, &u, &bm, &cm, &a, &s0).unwrap();
        assert!(max_diff(&y, &y_ref) < 1e-5, "y {}", max_diff(&y, &y_ref));
        assert!(max_diff(&s_end, &s_ref) < 1e-5);
        let g_ref = (y_ref * &w).unwrap().sum_all().unwrap().backward().unwrap();
        let g = (y * &w).unwrap().sum_all().unwrap().backward().unwrap();
        for (name, v) in [
            ("delta", &delta),
            ("u", &u),
            ("B", &bm),
            ("C", &cm),
            ("A", &a),
        ] {
            let (x, r) = (
                g.get(v.as_tensor()).unwrap(),
                g_ref.get(v.as_tensor()).unwrap(),
            );
            let d = max_diff(x, r);
            assert!(d < 1e-4, "{name}: {d}");
        }
    }
}
