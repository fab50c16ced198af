//! The mixer's differentiable formulation (training): the same maths in candle ops.

use super::*;

impl MambaMixer {
    /// The differentiable formulation (training): the same maths in candle ops, the scan as a
    /// loop over frames. Continues and updates the states (their values enter as constants).
    pub(super) fn forward_diff(
        &self,
        x: &Tensor,
        conv_states: &mut [&mut [f32]],
        ssm_states: &mut [&mut [f32]],
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let cfg = &self.cfg;
        let (di, n, r, k) = (cfg.d_inner(), cfg.d_state, cfg.dt_rank, cfg.d_conv);
        let dev = x.device();
        let [_, _, a_log, d_skip] = &self.tensors;
        let xz = self.in_proj.forward(x)?;
        let xs = xz.narrow(2, 0, di)?;
        let z = xz.narrow(2, di, di)?;
        let (padded, xc) = self.diff_conv(&xs, conv_states)?;
        let u = candle_nn::ops::silu(&xc)?;
        let xd = self.x_proj.forward(&u)?;
        let dt = self.dt_proj.forward(&xd.narrow(2, 0, r)?)?;
        // softplus(x) = max(x, 0) + log(1 + exp(-|x|))
        let delta = (dt.relu()? + (dt.abs()?.neg()?.exp()? + 1.0)?.log()?)?;
        let bm = xd.narrow(2, r, n)?;
        let cm = xd.narrow(2, r + n, n)?;
        let a = a_log.exp()?.neg()?; // [di, n]
        let s0: Vec<f32> = ssm_states
            .iter()
            .flat_map(|s| tiled_to_standard(s, di, n))
            .collect();
        let mut s = Tensor::from_vec(s0, (b, di, n), dev)?.to_dtype(x.dtype())?;
        let y = if x.dtype() == candle_core::DType::F32 {
            // The same scan as one op with its own backward (kernels::scan_diff).
            let (y, s_end) =
                crate::kernels::scan_diff::selective_scan(&delta, &u, &bm, &cm, &a, &s)?;
            s = s_end;
            y
        } else {
            let mut ys = Vec::with_capacity(t);
            for ti in 0..t {
                let dl = delta.narrow(1, ti, 1)?.reshape((b, di, 1))?;
                let ut = u.narrow(1, ti, 1)?.reshape((b, di, 1))?;
                let bt = bm.narrow(1, ti, 1)?.reshape((b, 1, n))?;
                let ct = cm.narrow(1, ti, 1)?.reshape((b, 1, n))?;
                let da = dl.broadcast_mul(&a.unsqueeze(0)?)?.exp()?;
                s = ((da * &s)? + (dl * ut)?.broadcast_mul(&bt)?)?;
                ys.push(s.broadcast_mul(&ct)?.sum(2)?); // [b, di]
            }
            Tensor::stack(&ys, 1)? // [b, t, di]
        };
        let y = (y + crate::kernels::diff_ops::mul_row(&u, d_skip)?)?;
        let y = (y * candle_nn::ops::silu(&z)?)?;
        // Carry the states on (as values).
        let s_end = s
            .detach()
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1::<f32>()?;
        for (bi, st) in ssm_states.iter_mut().enumerate() {
            st.copy_from_slice(&standard_to_tiled(
                &s_end[bi * di * n..(bi + 1) * di * n],
                di,
                n,
            ));
        }
        let tail = padded
            .narrow(1, t + k - 1 - k, k)?
            .detach()
            .to_dtype(candle_core::DType::F32)?; // last k inputs [b, k, di]
        let tail = tail
            .transpose(1, 2)?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?; // [b, di, k]
        for (bi, st) in conv_states.iter_mut().enumerate() {
            st.copy_from_slice(&tail[bi * di * k..(bi + 1) * di * k]);
        }
        self.out_proj.forward(&y)
    }

    /// The causal depthwise conv (before SiLU) of `xs [batch, frames, d_inner]` continuing
    /// `conv_states`: returns `(padded, conv)`, `padded` being `[previous k-1 inputs | xs]`.
    fn diff_conv(&self, xs: &Tensor, conv_states: &[&mut [f32]]) -> Result<(Tensor, Tensor)> {
        let (b, t, di) = xs.dims3()?;
        let k = self.cfg.d_conv;
        let [conv_w, conv_b, _, _] = &self.tensors;
        // Causal depthwise conv over [previous k-1 inputs | chunk].
        let mut prev = Vec::with_capacity(b * (k - 1) * di);
        for st in conv_states.iter() {
            for j in 1..k {
                prev.extend((0..di).map(|c| st[c * k + j]));
            }
        }
        let prev = Tensor::from_vec(prev, (b, k - 1, di), xs.device())?.to_dtype(xs.dtype())?;
        let padded = Tensor::cat(&[&prev, xs], 1)?;
        let w = conv_w.reshape((di, k))?;
        // Row-vector ops with row-sum backward passes (kernels::diff_ops), in the same order.
        let zeros = Tensor::zeros((b, t, di), xs.dtype(), xs.device())?;
        let mut xc = crate::kernels::diff_ops::add_bias(&zeros, conv_b)?;
        for j in 0..k {
            let tap = w.narrow(1, j, 1)?.contiguous()?;
            xc = (xc + crate::kernels::diff_ops::mul_row(&padded.narrow(1, j, t)?, &tap)?)?;
        }
        Ok((padded, xc))
    }
}
