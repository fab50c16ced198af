//! Mamba (v1) selective state space blocks, as in `mamba_ssm` 2.2.4 and MambaTalk's wrappers.
//!
//! * [`MambaMixer`]: `in_proj` -> causal depthwise conv -> SiLU -> `x_proj` -> `dt_proj` ->
//!   selective scan (+ `D` skip) -> gate with `silu(z)` -> `out_proj`.
//! * [`MambaBlock`]: mamba_ssm's `Block` with LayerNorm and a [`GatedMlp`]
//!   (`(h, r) -> (mlp(ln2(m + r1)), m + r1)` with `r1 = h + r`, `m = mixer(ln(r1))`).
//! * [`MambaScan`] (blocks, `norm_f`, output Linear) and [`MambaModel`] (one self-attention
//!   encoder layer, blocks, `norm_f`).
//!
//! Every mixer runs over a whole sequence or over a chunk continuing a [`MambaState`]; one
//! step is a chunk of one frame. The depthwise conv and the scan are written as plain loops
//! over the tensors' memory (candle's grouped conv1d runs one conv per channel, and a scan in
//! tensor ops would be one op per time step); all projections are single GEMMs.
//!
//! Shapes: `[batch, frames, channels]` throughout; states follow `mamba_ssm`:
//! `conv [batch, d_inner, d_conv]` (the last `d_conv` pre-conv inputs, oldest first) and
//! `ssm [batch, d_inner, d_state]`.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::nn::{LayerNorm, Linear, with_f32};
use crate::transformer::{AttentionSpan, KvCache, TransformerEncoderLayer};

/// LayerNorm epsilon of every Mamba block.
pub const NORM_EPS: f64 = 1e-5;

/// Dimensions of one Mamba1 mixer (defaults of `mamba_simple.Mamba`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MambaConfig {
    pub d_model: usize,
    pub d_state: usize,
    pub d_conv: usize,
    pub expand: usize,
    pub dt_rank: usize,
}

impl MambaConfig {
    /// The defaults MambaTalk uses: `d_state 16, d_conv 4, expand 2, dt_rank ceil(d/16)`.
    pub fn new(d_model: usize) -> Self {
        Self {
            d_model,
            d_state: 16,
            d_conv: 4,
            expand: 2,
            dt_rank: d_model.div_ceil(16),
        }
    }

    /// `expand * d_model`.
    pub fn d_inner(&self) -> usize {
        self.expand * self.d_model
    }
}

/// Recurrent state of one mixer for a batch of sequences.
#[derive(Clone, Debug, PartialEq)]
pub struct MambaState {
    batch: usize,
    d_inner: usize,
    d_conv: usize,
    d_state: usize,
    /// `[batch, d_inner, d_conv]`, oldest input first.
    conv: Vec<f32>,
    /// Per sequence, tiled by [`SCAN_BLOCK`] channels: for each block of `w` channels, its
    /// `[d_state, w]` state, contiguous (the layout the scan works in, so a step copies
    /// nothing). [`MambaState::ssm_tensor`] gives the `mamba_ssm` layout.
    ssm: Vec<f32>,
}

impl MambaState {
    /// The zero state (start of a sequence) for `batch` sequences.
    pub fn zeros(cfg: &MambaConfig, batch: usize) -> Self {
        let d_inner = cfg.d_inner();
        Self {
            batch,
            d_inner,
            d_conv: cfg.d_conv,
            d_state: cfg.d_state,
            conv: vec![0.0; batch * d_inner * cfg.d_conv],
            ssm: vec![0.0; batch * d_inner * cfg.d_state],
        }
    }

    /// Number of sequences.
    pub fn batch(&self) -> usize {
        self.batch
    }

    /// Conv state as a tensor `[batch, d_inner, d_conv]`.
    pub fn conv_tensor(&self, device: &candle_core::Device) -> Result<Tensor> {
        Tensor::from_slice(&self.conv, (self.batch, self.d_inner, self.d_conv), device)
    }

    /// SSM state as a tensor `[batch, d_inner, d_state]` (the `mamba_ssm` layout).
    pub fn ssm_tensor(&self, device: &candle_core::Device) -> Result<Tensor> {
        let per = self.d_inner * self.d_state;
        let data: Vec<f32> = self
            .ssm
            .chunks(per.max(1))
            .flat_map(|t| tiled_to_standard(t, self.d_inner, self.d_state))
            .collect();
        Tensor::from_vec(data, (self.batch, self.d_inner, self.d_state), device)
    }

    /// Bytes held.
    pub fn size_bytes(&self) -> usize {
        (self.conv.len() + self.ssm.len()) * std::mem::size_of::<f32>()
    }

    /// Stacks the states of several batches into one (batch sizes add up).
    pub fn concat(states: &[&MambaState]) -> Result<Self> {
        let Some(first) = states.first() else {
            candle_core::bail!("cannot concatenate zero Mamba states")
        };
        let mut out = Self {
            batch: 0,
            ..first.clone_dims()
        };
        for s in states {
            if (s.d_inner, s.d_conv, s.d_state) != (first.d_inner, first.d_conv, first.d_state) {
                candle_core::bail!("Mamba states of different dimensions cannot be concatenated");
            }
            out.batch += s.batch;
            out.conv.extend_from_slice(&s.conv);
            out.ssm.extend_from_slice(&s.ssm);
        }
        Ok(out)
    }

    /// Splits a batched state back into per-sequence batches of the given sizes.
    pub fn split(&self, sizes: &[usize]) -> Result<Vec<Self>> {
        if sizes.iter().sum::<usize>() != self.batch {
            candle_core::bail!(
                "split sizes {sizes:?} do not add up to batch {}",
                self.batch
            );
        }
        let (cs, ss) = (self.d_inner * self.d_conv, self.d_inner * self.d_state);
        let mut at = 0;
        Ok(sizes
            .iter()
            .map(|&n| {
                let s = Self {
                    batch: n,
                    conv: self.conv[at * cs..(at + n) * cs].to_vec(),
                    ssm: self.ssm[at * ss..(at + n) * ss].to_vec(),
                    ..self.clone_dims()
                };
                at += n;
                s
            })
            .collect())
    }

    fn clone_dims(&self) -> Self {
        Self {
            batch: self.batch,
            d_inner: self.d_inner,
            d_conv: self.d_conv,
            d_state: self.d_state,
            conv: vec![],
            ssm: vec![],
        }
    }
}

/// One Mamba1 mixer (`mamba_simple.Mamba`, `bias=False`, `conv_bias=True`).
#[derive(Clone, Debug)]
pub struct MambaMixer {
    cfg: MambaConfig,
    in_proj: Linear,
    x_proj: Linear,
    dt_proj: Linear,
    out_proj: Linear,
    /// `[d_conv, d_inner]` (tap-major, so the per-tap loop over channels is contiguous)
    conv_w: Vec<f32>,
    /// `[d_inner]`
    conv_b: Vec<f32>,
    /// `A = -exp(A_log)`, transposed: `[d_state, d_inner]`
    a_t: Vec<f32>,
    /// `[d_inner]`
    d: Vec<f32>,
    /// The parameters as tensors (`conv1d.weight [di,1,k]`, `conv1d.bias [di]`, `A_log [di,n]`,
    /// `D [di]`) for the differentiable path.
    tensors: [Tensor; 4],
}

impl MambaMixer {
    /// Loads `in_proj`, `conv1d`, `x_proj`, `dt_proj`, `A_log`, `D`, `out_proj` under `vb`.
    pub fn new(cfg: MambaConfig, vb: VarBuilder) -> Result<Self> {
        let (d, di, n, r, k) = (
            cfg.d_model,
            cfg.d_inner(),
            cfg.d_state,
            cfg.dt_rank,
            cfg.d_conv,
        );
        let in_proj = Linear::new(d, 2 * di, false, vb.pp("in_proj"))?;
        let cb = 1.0 / (k as f64).sqrt();
        let conv_w = vb.pp("conv1d").get_with_hints(
            (di, 1, k),
            "weight",
            Init::Uniform { lo: -cb, up: cb },
        )?;
        let conv_b =
            vb.pp("conv1d")
                .get_with_hints(di, "bias", Init::Uniform { lo: -cb, up: cb })?;
        let x_proj = Linear::new(di, r + 2 * n, false, vb.pp("x_proj"))?;
        let dt_proj = Linear::new(r, di, true, vb.pp("dt_proj"))?;
        let a_log = vb.get_with_hints((di, n), "A_log", Init::Const(0.0))?;
        let d_skip = vb.get_with_hints(di, "D", Init::Const(1.0))?;
        let out_proj = Linear::new(di, d, false, vb.pp("out_proj"))?;
        let a_t = a_log
            .exp()?
            .neg()?
            .t()?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let conv_w_rows = conv_w
            .reshape((di, k))?
            .t()?
            .contiguous()?
            .flatten_all()?
            .to_vec1()?;
        Ok(Self {
            cfg,
            in_proj,
            x_proj,
            dt_proj,
            out_proj,
            conv_w: conv_w_rows,
            conv_b: conv_b.to_vec1()?,
            a_t,
            d: d_skip.to_vec1()?,
            tensors: [conv_w, conv_b, a_log, d_skip],
        })
    }

    /// The mixer's dimensions.
    pub fn config(&self) -> &MambaConfig {
        &self.cfg
    }

    /// Full-sequence forward from the zero state: `x [batch, frames, d_model]` -> same shape.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut state = MambaState::zeros(&self.cfg, x.dim(0)?);
        self.forward_with_state(x, &mut state)
    }

    /// Continues the sequences in `state` with the chunk `x [batch, frames, d_model]`
    /// (frames >= 1) and returns `[batch, frames, d_model]`; `state` is advanced past the chunk.
    /// A chunk of one frame is `Mamba.step`.
    pub fn forward_with_state(&self, x: &Tensor, state: &mut MambaState) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let cfg = &self.cfg;
        if d != cfg.d_model || state.batch != b || state.d_inner != cfg.d_inner() {
            candle_core::bail!(
                "Mamba mixer input [{b},{t},{d}] does not match d_model {} / state batch {}",
                cfg.d_model,
                state.batch
            );
        }
        let (cs, ss) = (state.d_inner * state.d_conv, state.d_inner * state.d_state);
        let mut conv: Vec<&mut [f32]> = state.conv.chunks_mut(cs).collect();
        let mut ssm: Vec<&mut [f32]> = state.ssm.chunks_mut(ss).collect();
        self.forward_multi(x, &mut conv, &mut ssm)
    }

    /// One chunk for `n` independent sequences, each with its own (batch-1) state:
    /// `x [n, frames, d_model]` -> `[n, frames, d_model]`. The projections run as one batched
    /// GEMM; the conv and the scan continue each sequence's own state.
    pub fn step_multi(&self, x: &Tensor, states: &mut [&mut MambaState]) -> Result<Tensor> {
        if states
            .iter()
            .any(|s| s.batch != 1 || s.d_inner != self.cfg.d_inner())
        {
            candle_core::bail!("step_multi takes one batch-1 state of matching width per sequence");
        }
        let mut conv: Vec<&mut [f32]> = Vec::with_capacity(states.len());
        let mut ssm: Vec<&mut [f32]> = Vec::with_capacity(states.len());
        for s in states.iter_mut() {
            let s: &mut MambaState = s;
            conv.push(&mut s.conv);
            ssm.push(&mut s.ssm);
        }
        self.forward_multi(x, &mut conv, &mut ssm)
    }

    fn forward_multi(
        &self,
        x: &Tensor,
        conv_states: &mut [&mut [f32]],
        ssm_states: &mut [&mut [f32]],
    ) -> Result<Tensor> {
        let (b, t, d) = x.dims3()?;
        let cfg = &self.cfg;
        let (di, n, r) = (cfg.d_inner(), cfg.d_state, cfg.dt_rank);
        if d != cfg.d_model || conv_states.len() != b || ssm_states.len() != b {
            candle_core::bail!(
                "Mamba mixer input [{b},{t},{d}] does not match d_model {} / {} states",
                cfg.d_model,
                conv_states.len()
            );
        }
        if x.track_op() || self.tensors.iter().any(Tensor::track_op) {
            return self.forward_diff(x, conv_states, ssm_states);
        }
        let device = x.device().clone();
        let xz = self.in_proj.forward(x)?.contiguous()?; // [b, t, 2 di]
        let u = with_f32(&xz, |xz| {
            causal_conv_silu(
                xz,
                b,
                t,
                di,
                &self.conv_w,
                &self.conv_b,
                cfg.d_conv,
                conv_states,
            )
        })?;
        let u = Tensor::from_vec(u, (b * t, di), &device)?;
        let xd = self.x_proj.forward(&u)?.contiguous()?; // [b t, r + 2n]
        let dt = self
            .dt_proj
            .forward(&xd.narrow(1, 0, r)?.contiguous()?)?
            .contiguous()?; // [b t, di]
        let y = with_f32(&u, |u| {
            with_f32(&dt, |dt| {
                with_f32(&xd, |xd| {
                    with_f32(&xz, |xz| {
                        let io = ScanIo {
                            u,
                            dt,
                            xd,
                            xz,
                            batch: b,
                            frames: t,
                            d_inner: di,
                            d_state: n,
                            dt_rank: r,
                        };
                        selective_scan(&io, &self.a_t, &self.d, ssm_states)
                    })
                })
            })
        })????;
        let y = Tensor::from_vec(y, (b, t, di), &device)?;
        self.out_proj.forward(&y)
    }
}

impl MambaMixer {
    /// The differentiable formulation (training): the same maths in candle ops, the scan as a
    /// loop over frames. Continues and updates the states (their values enter as constants).
    fn forward_diff(
        &self,
        x: &Tensor,
        conv_states: &mut [&mut [f32]],
        ssm_states: &mut [&mut [f32]],
    ) -> Result<Tensor> {
        let (b, t, _) = x.dims3()?;
        let cfg = &self.cfg;
        let (di, n, r, k) = (cfg.d_inner(), cfg.d_state, cfg.dt_rank, cfg.d_conv);
        let dev = x.device();
        let [conv_w, conv_b, a_log, d_skip] = &self.tensors;
        let xz = self.in_proj.forward(x)?;
        let xs = xz.narrow(2, 0, di)?;
        let z = xz.narrow(2, di, di)?;
        // Causal depthwise conv over [previous k-1 inputs | chunk].
        let mut prev = Vec::with_capacity(b * (k - 1) * di);
        for st in conv_states.iter() {
            for j in 1..k {
                prev.extend((0..di).map(|c| st[c * k + j]));
            }
        }
        let prev = Tensor::from_vec(prev, (b, k - 1, di), dev)?.to_dtype(x.dtype())?;
        let padded = Tensor::cat(&[&prev, &xs], 1)?;
        let w = conv_w.reshape((di, k))?;
        let mut xc = conv_b
            .reshape((1, 1, di))?
            .broadcast_as((b, t, di))?
            .contiguous()?;
        for j in 0..k {
            xc = (xc
                + padded
                    .narrow(1, j, t)?
                    .broadcast_mul(&w.narrow(1, j, 1)?.reshape((1, 1, di))?)?)?;
        }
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
        let y = Tensor::stack(&ys, 1)?; // [b, t, di]
        let y = (y + u.broadcast_mul(&d_skip.reshape((1, 1, di))?)?)?;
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
}

/// Causal depthwise conv + SiLU over the x-half of `xz [b, t, 2 di]` with tap-major weights
/// `w [k, di]`, continuing `conv_state [b, di, k]`; returns `u [b, t, di]` and leaves the last
/// `k` inputs in `conv_state`.
#[allow(clippy::too_many_arguments)]
fn causal_conv_silu(
    xz: &[f32],
    b: usize,
    t: usize,
    di: usize,
    w: &[f32],
    bias: &[f32],
    k: usize,
    conv_states: &mut [&mut [f32]],
) -> Vec<f32> {
    let mut u = vec![0f32; b * t * di];
    let row = 2 * di;
    for bi in 0..b {
        let xs = &xz[bi * t * row..(bi + 1) * t * row];
        let state: &mut [f32] = conv_states[bi];
        let out = &mut u[bi * t * di..(bi + 1) * t * di];
        // x at time tau (tau may be negative: then it comes from the state, state[k + tau]).
        for ti in 0..t {
            let o = &mut out[ti * di..(ti + 1) * di];
            o.copy_from_slice(bias);
            for j in 0..k {
                let tau = ti as isize - (k as isize - 1) + j as isize;
                let wj = &w[j * di..(j + 1) * di];
                if tau >= 0 {
                    let xrow = &xs[tau as usize * row..tau as usize * row + di];
                    for ((o, &wv), &xv) in o.iter_mut().zip(wj).zip(xrow) {
                        *o += wv * xv;
                    }
                } else {
                    let si = (k as isize + tau) as usize;
                    for c in 0..di {
                        o[c] += wj[c] * state[c * k + si];
                    }
                }
            }
            for v in o.iter_mut() {
                *v = silu(*v);
            }
        }
        // New state: the last k inputs of [old state, x].
        let mut new_state = vec![0f32; di * k];
        for j in 0..k {
            let pos = t as isize - k as isize + j as isize; // index into x, negative -> old state
            for c in 0..di {
                new_state[c * k + j] = if pos >= 0 {
                    xs[pos as usize * row + c]
                } else {
                    state[c * k + (k as isize + pos) as usize]
                };
            }
        }
        state.copy_from_slice(&new_state);
    }
    u
}

struct ScanIo<'a> {
    /// `[b, t, di]` conv output after SiLU
    u: &'a [f32],
    /// `[b, t, di]` dt_proj output (bias included), before softplus
    dt: &'a [f32],
    /// `[b, t, r + 2n]` x_proj output: `[dt_low | B | C]`
    xd: &'a [f32],
    /// `[b, t, 2 di]` in_proj output; the gate z is the second half
    xz: &'a [f32],
    batch: usize,
    frames: usize,
    d_inner: usize,
    d_state: usize,
    dt_rank: usize,
}

/// Channels per parallel task of the scan (and per tile of the SSM state).
const SCAN_BLOCK: usize = 64;

/// f32 lanes of one AVX-512 register: the scan's inner loops run over chunks of this many.
const LANES: usize = 16;

/// One sequence's tiled state -> `[d_inner, d_state]`.
fn tiled_to_standard(tiled: &[f32], di: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; di * n];
    for (blk, tile) in tiled.chunks(SCAN_BLOCK * n).enumerate() {
        let w = tile.len() / n;
        for k in 0..n {
            for j in 0..w {
                out[(blk * SCAN_BLOCK + j) * n + k] = tile[k * w + j];
            }
        }
    }
    out
}

/// `[d_inner, d_state]` -> one sequence's tiled state.
fn standard_to_tiled(standard: &[f32], di: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0f32; di * n];
    for (blk, tile) in out.chunks_mut(SCAN_BLOCK * n).enumerate() {
        let w = tile.len() / n;
        for k in 0..n {
            for j in 0..w {
                tile[k * w + j] = standard[(blk * SCAN_BLOCK + j) * n + k];
            }
        }
    }
    out
}

/// Selective scan with softplus on dt, `D` skip and `silu(z)` gating; `ssm[b]` (`[di, n]`)
/// is sequence `b`'s state before the chunk on entry and after it on return.
/// Returns `y [b, t, di]`.
fn selective_scan(io: &ScanIo, a_t: &[f32], d_skip: &[f32], ssm: &mut [&mut [f32]]) -> Vec<f32> {
    let (b, t, di, n) = (io.batch, io.frames, io.d_inner, io.d_state);
    let blocks = di.div_ceil(SCAN_BLOCK);
    // Each task owns a contiguous slice of the state: batch bi, channels [c0, c1).
    let mut tasks: Vec<(usize, usize, &mut [f32])> = Vec::with_capacity(b * blocks);
    for (bi, state_b) in ssm.iter_mut().enumerate() {
        for (blk, chunk) in state_b.chunks_mut(SCAN_BLOCK * n).enumerate() {
            tasks.push((bi, blk * SCAN_BLOCK, chunk));
        }
    }
    let run = |(bi, c0, state): &mut (usize, usize, &mut [f32])| -> (usize, usize, Vec<f32>) {
        let y = scan_block_dispatch(io, a_t, d_skip, *bi, *c0, state);
        (*bi, *c0, y)
    };
    let work = b * t * di * n;
    let parts: Vec<(usize, usize, Vec<f32>)> = if work >= 1 << 16 && tasks.len() > 1 {
        tasks.par_iter_mut().map(run).collect()
    } else {
        tasks.iter_mut().map(run).collect()
    };
    let mut y = vec![0f32; b * t * di];
    for (bi, c0, part) in parts {
        let width = part.len() / t.max(1);
        for ti in 0..t {
            let dst = (bi * t + ti) * di + c0;
            y[dst..dst + width].copy_from_slice(&part[ti * width..(ti + 1) * width]);
        }
    }
    y
}

/// Scans channels `[c0, c0 + state.len() / n)` of sequence `bi`; returns `y [t, width]`.
///
/// The loops run over channels innermost (state held as `[n, width]`), so they vectorise
/// with no reduction inside a vector; the sum over the state index keeps the reference order.
#[inline(always)]
fn scan_block(
    io: &ScanIo,
    a_t: &[f32],
    d_skip: &[f32],
    bi: usize,
    c0: usize,
    state: &mut [f32],
) -> Vec<f32> {
    let (t, di, n) = (io.frames, io.d_inner, io.d_state);
    let width = state.len() / n;
    let mut y = vec![0f32; t * width];
    // The block's state tile, [n, width].
    let st = state;
    let xd_row = io.dt_rank + 2 * n;
    let mut delta = vec![0f32; width];
    let mut du = vec![0f32; width];
    for ti in 0..t {
        let base = bi * t + ti;
        let row = &io.xd[base * xd_row + io.dt_rank..base * xd_row + xd_row];
        let (bm, cm) = row.split_at(n);
        let u = &io.u[base * di + c0..base * di + c0 + width];
        let dt = &io.dt[base * di + c0..base * di + c0 + width];
        for j in 0..width {
            delta[j] = softplus(dt[j]);
            du[j] = delta[j] * u[j];
        }
        let out = &mut y[ti * width..(ti + 1) * width];
        for k in 0..n {
            let (bk, ck) = (bm[k], cm[k]);
            let ak = &a_t[k * di + c0..k * di + c0 + width];
            let sk = &mut st[k * width..(k + 1) * width];
            // Fixed 16-lane chunks: the compiler keeps these in vector registers (a plain
            // loop over the slices fell back to scalar code behind its overlap checks).
            let mut lanes = out
                .chunks_exact_mut(LANES)
                .zip(sk.chunks_exact_mut(LANES))
                .zip(ak.chunks_exact(LANES))
                .zip(delta.chunks_exact(LANES).zip(du.chunks_exact(LANES)));
            for (((o, s), a), (d, u)) in &mut lanes {
                let (o, s): (&mut [f32; LANES], &mut [f32; LANES]) = (
                    o.try_into().expect("lane chunk"),
                    s.try_into().expect("lane chunk"),
                );
                let (a, d, u): (&[f32; LANES], &[f32; LANES], &[f32; LANES]) = (
                    a.try_into().expect("lane chunk"),
                    d.try_into().expect("lane chunk"),
                    u.try_into().expect("lane chunk"),
                );
                for j in 0..LANES {
                    let v = fast_exp(d[j] * a[j]) * s[j] + u[j] * bk;
                    s[j] = v;
                    o[j] += v * ck;
                }
            }
            let done = width - width % LANES;
            for j in done..width {
                let v = fast_exp(delta[j] * ak[j]) * sk[j] + du[j] * bk;
                sk[j] = v;
                out[j] += v * ck;
            }
        }
        let z = &io.xz[base * 2 * di + di + c0..base * 2 * di + di + c0 + width];
        let dd = &d_skip[c0..c0 + width];
        for j in 0..width {
            out[j] = (out[j] + dd[j] * u[j]) * silu(z[j]);
        }
    }
    y
}

/// [`scan_block`] compiled for the widest vector unit the CPU has.
fn scan_block_dispatch(
    io: &ScanIo,
    a: &[f32],
    d_skip: &[f32],
    bi: usize,
    c0: usize,
    state: &mut [f32],
) -> Vec<f32> {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512(
            io: &ScanIo,
            a: &[f32],
            d: &[f32],
            bi: usize,
            c0: usize,
            s: &mut [f32],
        ) -> Vec<f32> {
            scan_block(io, a, d, bi, c0, s)
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2(
            io: &ScanIo,
            a: &[f32],
            d: &[f32],
            bi: usize,
            c0: usize,
            s: &mut [f32],
        ) -> Vec<f32> {
            scan_block(io, a, d, bi, c0, s)
        }
        if std::arch::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU supports the features the function was compiled for.
            return unsafe { avx512(io, a, d_skip, bi, c0, state) };
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            // SAFETY: as above.
            return unsafe { avx2(io, a, d_skip, bi, c0, state) };
        }
    }
    scan_block(io, a, d_skip, bi, c0, state)
}

/// `e^x` to about one ulp for `x` in `[-87, 88]` (clamped outside), branch-free so that loops
/// over it vectorise: `2^n e^r` with `r` in `[-ln2/2, ln2/2]` and a degree-6 Taylor polynomial.
#[inline(always)]
pub(crate) fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting rounds to an integer
    let x = x.clamp(-87.0, 88.0);
    let n = (x * LOG2E + ROUND) - ROUND;
    let r = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0 + r * (1.0 / 24.0 + r * (1.0 / 120.0 + r * (1.0 / 720.0))))));
    // SAFETY: n is an integer in [-126, 127] (x was clamped), representable as i32.
    let n_int: i32 = unsafe { n.to_int_unchecked() };
    let scale = f32::from_bits(((n_int + 127) as u32) << 23);
    p * scale
}

#[inline(always)]
fn silu(x: f32) -> f32 {
    x / (1.0 + fast_exp(-x))
}

/// PyTorch's softplus (beta 1, threshold 20) as `max(x, 0) + log1p(exp(-|x|))`, which equals
/// `x` in f32 above 20 and vectorises (no branch).
#[inline(always)]
fn softplus(x: f32) -> f32 {
    x.max(0.0) + fast_log1p(fast_exp(-x.abs()))
}

/// `ln(1 + y)` for `y` in `[0, 1]` to ~1e-8: `2 atanh(s)` with `s = y / (2 + y) <= 1/3`.
#[inline(always)]
fn fast_log1p(y: f32) -> f32 {
    let s = y / (2.0 + y);
    let s2 = s * s;
    let p = 1.0
        + s2 * (1.0 / 3.0
            + s2 * (1.0 / 5.0
                + s2 * (1.0 / 7.0 + s2 * (1.0 / 9.0 + s2 * (1.0 / 11.0 + s2 * (1.0 / 13.0))))));
    2.0 * s * p
}

/// mamba_ssm `GatedMLP` without biases: `fc2(a[:h] * silu(a[h:]))`, `a = fc1(x)`, hidden
/// rounded up to a multiple of 128.
#[derive(Clone, Debug)]
pub struct GatedMlp {
    fc1: Linear,
    fc2: Linear,
    hidden: usize,
}

impl GatedMlp {
    /// Hidden width actually used for a requested `d_intermediate`.
    pub fn hidden_for(d_intermediate: usize) -> usize {
        d_intermediate.div_ceil(128) * 128
    }

    /// Loads `fc1 [2h, d]` and `fc2 [d, h]` under `vb`.
    pub fn new(d: usize, d_intermediate: usize, vb: VarBuilder) -> Result<Self> {
        let hidden = Self::hidden_for(d_intermediate);
        Ok(Self {
            fc1: Linear::new(d, 2 * hidden, false, vb.pp("fc1"))?,
            fc2: Linear::new(hidden, d, false, vb.pp("fc2"))?,
            hidden,
        })
    }
}

impl Module for GatedMlp {
    /// `[..., d]` -> `[..., d]`.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let a = self.fc1.forward(x)?;
        let last = a.rank() - 1;
        let y = a.narrow(last, 0, self.hidden)?;
        let g = a.narrow(last, self.hidden, self.hidden)?;
        self.fc2.forward(&(y * candle_nn::ops::silu(&g)?)?)
    }
}

/// mamba_ssm `Block` (LayerNorm, Mamba1 mixer, LayerNorm, GatedMLP; no fused add-norm).
#[derive(Clone, Debug)]
pub struct MambaBlock {
    norm: LayerNorm,
    mixer: MambaMixer,
    norm2: LayerNorm,
    mlp: GatedMlp,
}

impl MambaBlock {
    /// Loads `norm`, `mixer`, `norm2`, `mlp` under `vb`.
    pub fn new(d: usize, d_intermediate: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: LayerNorm::new(d, NORM_EPS, vb.pp("norm"))?,
            mixer: MambaMixer::new(MambaConfig::new(d), vb.pp("mixer"))?,
            norm2: LayerNorm::new(d, NORM_EPS, vb.pp("norm2"))?,
            mlp: GatedMlp::new(d, d_intermediate, vb.pp("mlp"))?,
        })
    }

    /// The mixer's dimensions.
    pub fn mixer_config(&self) -> &MambaConfig {
        self.mixer.config()
    }

    /// `(hidden, residual)` -> `(hidden', residual')`, all `[batch, frames, d]`; `residual`
    /// None at the first block. Continues `state`.
    pub fn forward(
        &self,
        hidden: &Tensor,
        residual: Option<&Tensor>,
        state: &mut MambaState,
    ) -> Result<(Tensor, Tensor)> {
        let r1 = match residual {
            Some(r) => (hidden + r)?,
            None => hidden.clone(),
        };
        let m = self
            .mixer
            .forward_with_state(&self.norm.forward(&r1)?, state)?;
        let r2 = (m + r1)?;
        let h = self.mlp.forward(&self.norm2.forward(&r2)?)?;
        Ok((h, r2))
    }

    /// [`Self::forward`] for `n` sequences with separate batch-1 states.
    pub fn step_multi(
        &self,
        hidden: &Tensor,
        residual: Option<&Tensor>,
        states: &mut [&mut MambaState],
    ) -> Result<(Tensor, Tensor)> {
        let r1 = match residual {
            Some(r) => (hidden + r)?,
            None => hidden.clone(),
        };
        let m = self.mixer.step_multi(&self.norm.forward(&r1)?, states)?;
        let r2 = (m + r1)?;
        let h = self.mlp.forward(&self.norm2.forward(&r2)?)?;
        Ok((h, r2))
    }
}

/// [`run_blocks`] for `n` sequences with separate per-layer states (`states[i][l]`).
fn run_blocks_multi(
    layers: &[MambaBlock],
    x: &Tensor,
    states: &mut [&mut [MambaState]],
) -> Result<Tensor> {
    if states.iter().any(|s| s.len() != layers.len()) {
        candle_core::bail!("expected {} Mamba layer states per sequence", layers.len());
    }
    let mut hidden = x.clone();
    let mut residual: Option<Tensor> = None;
    for (l, layer) in layers.iter().enumerate() {
        let mut ls: Vec<&mut MambaState> = states.iter_mut().map(|s| &mut s[l]).collect();
        let (h, r) = layer.step_multi(&hidden, residual.as_ref(), &mut ls)?;
        hidden = h;
        residual = Some(r);
    }
    match residual {
        Some(r) => hidden + r,
        None => Ok(hidden),
    }
}

/// Runs blocks over `x` from `residual = None` and returns `hidden + residual`.
fn run_blocks(layers: &[MambaBlock], x: &Tensor, states: &mut [MambaState]) -> Result<Tensor> {
    if states.len() != layers.len() {
        candle_core::bail!(
            "expected {} Mamba layer states, got {}",
            layers.len(),
            states.len()
        );
    }
    let mut hidden = x.clone();
    let mut residual: Option<Tensor> = None;
    for (layer, state) in layers.iter().zip(states.iter_mut()) {
        let (h, r) = layer.forward(&hidden, residual.as_ref(), state)?;
        hidden = h;
        residual = Some(r);
    }
    match residual {
        Some(r) => hidden + r,
        None => Ok(hidden),
    }
}

fn zero_states(layers: &[MambaBlock], batch: usize) -> Vec<MambaState> {
    layers
        .iter()
        .map(|l| MambaState::zeros(l.mixer_config(), batch))
        .collect()
}

/// MambaTalk's `MambaScan`: blocks of width `in_dim`, `norm_f`, `out: Linear(in_dim, out_dim)`.
#[derive(Clone, Debug)]
pub struct MambaScan {
    layers: Vec<MambaBlock>,
    norm_f: LayerNorm,
    out: Linear,
}

impl MambaScan {
    /// Loads `layers.{i}`, `norm_f`, `out` under `vb`.
    pub fn new(
        in_dim: usize,
        out_dim: usize,
        n_layer: usize,
        d_intermediate: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let layers = (0..n_layer)
            .map(|i| MambaBlock::new(in_dim, d_intermediate, vb.pp(format!("layers.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            layers,
            norm_f: LayerNorm::new(in_dim, NORM_EPS, vb.pp("norm_f"))?,
            out: Linear::new(in_dim, out_dim, true, vb.pp("out"))?,
        })
    }

    /// Fresh per-layer states for `batch` sequences.
    pub fn zero_states(&self, batch: usize) -> Vec<MambaState> {
        zero_states(&self.layers, batch)
    }

    /// `x [batch, frames, in_dim]` -> `[batch, frames, out_dim]` from the zero state.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut states = self.zero_states(x.dim(0)?);
        self.forward_with_state(x, &mut states)
    }

    /// Continues `states` (one per layer) with the chunk `x [batch, frames, in_dim]`.
    pub fn forward_with_state(&self, x: &Tensor, states: &mut [MambaState]) -> Result<Tensor> {
        let h = run_blocks(&self.layers, x, states)?;
        self.out.forward(&self.norm_f.forward(&h)?)
    }

    /// One chunk of `n` sequences with separate states (`states[i]`: sequence `i`'s per-layer
    /// batch-1 states): `x [n, frames, in_dim]` -> `[n, frames, out_dim]`.
    pub fn step_multi(&self, x: &Tensor, states: &mut [&mut [MambaState]]) -> Result<Tensor> {
        let h = run_blocks_multi(&self.layers, x, states)?;
        self.out.forward(&self.norm_f.forward(&h)?)
    }
}

/// MambaTalk's `MambaModel`: a 1-layer self-attention encoder (8 heads, post-norm), blocks,
/// `norm_f`; no output Linear. Non-causal because of the attention.
#[derive(Clone, Debug)]
pub struct MambaModel {
    attention: TransformerEncoderLayer,
    layers: Vec<MambaBlock>,
    norm_f: LayerNorm,
}

impl MambaModel {
    /// Loads `attention.layers.0`, `layers.{i}`, `norm_f` under `vb`.
    pub fn new(
        d_model: usize,
        n_layer: usize,
        d_intermediate: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let attention =
            TransformerEncoderLayer::new(d_model, 8, d_model, vb.pp("attention.layers.0"))?;
        let layers = (0..n_layer)
            .map(|i| MambaBlock::new(d_model, d_intermediate, vb.pp(format!("layers.{i}"))))
            .collect::<Result<_>>()?;
        Ok(Self {
            attention,
            layers,
            norm_f: LayerNorm::new(d_model, NORM_EPS, vb.pp("norm_f"))?,
        })
    }

    /// `x [batch, frames, d]` -> `[batch, frames, d]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_span(x, AttentionSpan::Full)
    }

    /// Whole sequences from the zero state with the attention over `span`.
    pub fn forward_span(&self, x: &Tensor, span: AttentionSpan) -> Result<Tensor> {
        let h = self.attention.forward_span(x, span)?;
        let mut states = zero_states(&self.layers, x.dim(0)?);
        let h = run_blocks(&self.layers, &h, &mut states)?;
        self.norm_f.forward(&h)
    }

    /// Fresh per-layer states of one stream.
    pub fn zero_states(&self) -> Vec<MambaState> {
        zero_states(&self.layers, 1)
    }

    /// One causal streaming step of `n` sessions: `x [n, 1, d]` -> `[n, 1, d]`.
    pub fn step_multi(
        &self,
        x: &Tensor,
        caches: &mut [&mut KvCache],
        states: &mut [&mut [MambaState]],
    ) -> Result<Tensor> {
        let (n, _, d) = x.dims3()?;
        let h = self
            .attention
            .step(&x.reshape((n, d))?, caches)?
            .reshape((n, 1, d))?;
        let h = run_blocks_multi(&self.layers, &h, states)?;
        self.norm_f.forward(&h)
    }
}

#[cfg(test)]
mod tests {
    use super::fast_exp;

    #[test]
    fn softplus_matches_the_reference_formula() {
        for i in -4000..4000 {
            let x = i as f32 * 0.01;
            let reference = if x > 20.0 {
                x as f64
            } else {
                (x as f64).exp().ln_1p()
            };
            let err = (super::softplus(x) as f64 - reference).abs() / reference.max(1e-30);
            assert!(err < 1e-6, "softplus({x}) off by {err:e}");
        }
    }

    #[test]
    fn fast_exp_is_accurate_to_about_an_ulp() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let exact = (x as f64).exp();
            let rel = ((fast_exp(x) as f64 - exact) / exact).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst:e}");
        assert_eq!(fast_exp(0.0), 1.0);
        assert!(fast_exp(-1e4) >= 0.0 && fast_exp(-1e4) < 1e-37);
    }
}
