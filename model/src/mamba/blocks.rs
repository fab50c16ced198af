//! The blocks around the mixer: [`GatedMlp`], [`MambaBlock`], [`MambaScan`] and
//! [`MambaModel`].

use super::*;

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
pub(super) fn run_blocks_multi(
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
pub(super) fn run_blocks(
    layers: &[MambaBlock],
    x: &Tensor,
    states: &mut [MambaState],
) -> Result<Tensor> {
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

pub(super) fn zero_states(layers: &[MambaBlock], batch: usize) -> Vec<MambaState> {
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

    /// Causal streaming steps of `n` sessions, `frames` frames each: `x [n, frames, d]` -> `[n, frames, d]`.
    pub fn step_multi(
        &self,
        x: &Tensor,
        caches: &mut [&mut KvCache],
        states: &mut [&mut [MambaState]],
    ) -> Result<Tensor> {
        let (n, t, d) = x.dims3()?;
        let h = self
            .attention
            .step(&x.reshape((n * t, d))?, caches)?
            .reshape((n, t, d))?;
        let h = run_blocks_multi(&self.layers, &h, states)?;
        self.norm_f.forward(&h)
    }
}
