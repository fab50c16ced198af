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
use serde::{Deserialize, Serialize};

use crate::nn::{LayerNorm, Linear, with_f32};
use crate::transformer::{AttentionSpan, KvCache, TransformerEncoderLayer};

mod blocks;
mod diff;
#[cfg(test)]
mod tests;

use crate::kernels::scan::*;
pub use blocks::{GatedMlp, MambaBlock, MambaModel, MambaScan};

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

/// How a [`MambaMixer`] runs, fixed when it is built from its weights
/// ([`MambaMixer::new`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MixerMode {
    /// Frozen weights (a loaded checkpoint): the fused conv and scan kernels, over copies of
    /// the parameters taken at build time. An input that tracks gradients (a trained network
    /// upstream) still takes the differentiable formulation, so no gradient is dropped.
    Inference,
    /// Trainable weights (candle `Var`s, e.g. from a `VarMap`): every forward takes the
    /// differentiable formulation, which reads the parameters live; no copies are kept,
    /// because they would go stale at the first optimiser step.
    Training,
}

/// One Mamba1 mixer (`mamba_simple.Mamba`, `bias=False`, `conv_bias=True`).
#[derive(Clone, Debug)]
pub struct MambaMixer {
    cfg: MambaConfig,
    /// Kernels or differentiable formulation ([`MixerMode`]).
    mode: MixerMode,
    in_proj: Linear,
    x_proj: Linear,
    dt_proj: Linear,
    out_proj: Linear,
    /// [`MixerMode::Inference`]: `[d_conv, d_inner]` (tap-major, so the per-tap loop over
    /// channels is contiguous); empty in training.
    conv_w: Vec<f32>,
    /// [`MixerMode::Inference`]: `[d_inner]`; empty in training.
    conv_b: Vec<f32>,
    /// [`MixerMode::Inference`]: `A = -exp(A_log)`, transposed: `[d_state, d_inner]`; empty in
    /// training.
    a_t: Vec<f32>,
    /// [`MixerMode::Inference`]: `[d_inner]`; empty in training.
    d: Vec<f32>,
    /// The parameters as tensors (`conv1d.weight [di,1,k]`, `conv1d.bias [di]`, `A_log [di,n]`,
    /// `D [di]`) for the differentiable path.
    tensors: [Tensor; 4],
}

impl MambaMixer {
    /// Loads `in_proj`, `conv1d`, `x_proj`, `dt_proj`, `A_log`, `D`, `out_proj` under `vb`.
    /// The mode is [`MixerMode::Training`] when the parameters are trainable variables,
    /// [`MixerMode::Inference`] otherwise.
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
        let tensors = [conv_w, conv_b, a_log, d_skip];
        let mode = if tensors.iter().any(Tensor::track_op) {
            MixerMode::Training
        } else {
            MixerMode::Inference
        };
        let [conv_w, conv_b, a_log, d_skip] = &tensors;
        let (conv_w, conv_b, a_t, d) = match mode {
            MixerMode::Training => Default::default(),
            MixerMode::Inference => (
                conv_w
                    .reshape((di, k))?
                    .t()?
                    .contiguous()?
                    .flatten_all()?
                    .to_vec1()?,
                conv_b.to_vec1()?,
                a_log
                    .exp()?
                    .neg()?
                    .t()?
                    .contiguous()?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
                d_skip.to_vec1()?,
            ),
        };
        Ok(Self {
            cfg,
            mode,
            in_proj,
            x_proj,
            dt_proj,
            out_proj,
            conv_w,
            conv_b,
            a_t,
            d,
            tensors,
        })
    }

    /// The mixer's dimensions.
    pub fn config(&self) -> &MambaConfig {
        &self.cfg
    }

    /// How the mixer runs ([`MixerMode`]).
    pub fn mode(&self) -> MixerMode {
        self.mode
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
        if self.mode == MixerMode::Training || x.track_op() {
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
