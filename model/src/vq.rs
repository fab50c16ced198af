//! Stage-1 motion priors: the per-part VQ-VAEs (`VQVAEConvZero`) and the global-motion
//! autoencoder (`VAEConvZero`), with `VQEncoderV5/V6`, `VQDecoderV5`, `ResBlock`, `Quantizer`.
//!
//! Temporal stride 1 everywhere: one latent (and one code) per frame. Sequences are
//! `[batch, frames, channels]` throughout (the convs run time-major).

use candle_core::{D, DType, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use crate::nn::{Conv1d, ConvState, leaky_relu};

/// LeakyReLU slope of the VQ encoders and decoders.
const SLOPE: f64 = 0.2;

/// Dimensions of one VQ-VAE / VAE (`vae_layer`, `vae_length`, `vae_test_dim`, codebook size).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct VqConfig {
    /// Number of conv stages (`vae_layer`): 2 for face / upper / hands, 4 for lower.
    pub layers: usize,
    /// Latent width (`vae_length`), 256 officially.
    pub width: usize,
    /// Input / output vector width (`vae_test_dim`).
    pub dims: usize,
    /// Codebook size; 0 for the plain autoencoder.
    pub codebook: usize,
    /// Commitment weight `beta` (`vae_quantizer_lambda`).
    pub beta: f64,
    /// Causal convolutions (left padding only), for streaming decoders. The official models
    /// are symmetric (false).
    #[serde(default)]
    pub causal: bool,
}

/// A k=3 stride-1 conv, symmetric (official) or causal.
fn conv3(c_in: usize, c_out: usize, causal: bool, vb: VarBuilder) -> Result<Conv1d> {
    let c = Conv1d::new(c_in, c_out, 3, 1, 1, vb)?;
    Ok(if causal { c.with_padding(2, 0) } else { c })
}

/// Streaming state of a stack of causal convs for one stream (one [`ConvState`] per conv).
#[derive(Clone, Debug, PartialEq)]
pub struct ConvStackState {
    convs: Vec<ConvState>,
}

impl ConvStackState {
    /// Bytes held.
    pub fn size_bytes(&self) -> usize {
        self.convs.iter().map(ConvState::size_bytes).sum()
    }
}

/// Steps conv number `j` of every stream's stack: `x [n, in]` -> `[n, out]`.
fn step_conv(
    conv: &Conv1d,
    j: usize,
    x: &[f32],
    states: &mut [&mut ConvStackState],
) -> Result<Vec<f32>> {
    let mut cs: Vec<&mut ConvState> = states.iter_mut().map(|s| &mut s.convs[j]).collect();
    let (y, ready) = conv.step_multi(x, &mut cs)?;
    if ready.iter().any(|r| !r) {
        candle_core::bail!("a causal conv stack cannot have warm-up frames");
    }
    Ok(y)
}

fn lrelu_in_place(v: &mut [f32]) {
    for x in v.iter_mut() {
        if *x < 0.0 {
            *x *= SLOPE as f32;
        }
    }
}

/// `ResBlock(c)`: `x + conv(lrelu(conv(x)))`, k=3, padding 1 (`model.0`, `model.2`).
#[derive(Clone, Debug)]
pub struct ResBlock {
    conv0: Conv1d,
    conv2: Conv1d,
}

impl ResBlock {
    /// Loads `model.0` and `model.2` under `vb`.
    pub fn new(c: usize, causal: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            conv0: conv3(c, c, causal, vb.pp("model.0"))?,
            conv2: conv3(c, c, causal, vb.pp("model.2"))?,
        })
    }

    fn convs(&self) -> [&Conv1d; 2] {
        [&self.conv0, &self.conv2]
    }

    /// Streaming step; uses convs `j` and `j + 1` of the stack states.
    fn step(&self, j: usize, x: &[f32], states: &mut [&mut ConvStackState]) -> Result<Vec<f32>> {
        let mut h = step_conv(&self.conv0, j, x, states)?;
        lrelu_in_place(&mut h);
        let mut y = step_conv(&self.conv2, j + 1, &h, states)?;
        for (a, b) in y.iter_mut().zip(x) {
            *a += b;
        }
        Ok(y)
    }
}

impl Module for ResBlock {
    /// `[batch, frames, c]` -> same.
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x + self
            .conv2
            .forward_time_major(&leaky_relu(&self.conv0.forward_time_major(x)?, SLOPE)?)?
    }
}

/// `VQEncoderV5` / `VQEncoderV6` (same code): `n` × `[Conv1d(k3), LeakyReLU, ResBlock]`.
#[derive(Clone, Debug)]
pub struct VqEncoder {
    stages: Vec<(Conv1d, ResBlock)>,
}

impl VqEncoder {
    /// Loads `main.{3i}` (conv) and `main.{3i+2}` (ResBlock) for `i < layers` under `vb`.
    pub fn new(
        layers: usize,
        in_dim: usize,
        width: usize,
        causal: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut stages = Vec::with_capacity(layers);
        for i in 0..layers {
            let c_in = if i == 0 { in_dim } else { width };
            stages.push((
                conv3(c_in, width, causal, vb.pp(format!("main.{}", 3 * i)))?,
                ResBlock::new(width, causal, vb.pp(format!("main.{}", 3 * i + 2)))?,
            ));
        }
        Ok(Self { stages })
    }

    /// A fresh streaming state (causal encoders only).
    pub fn stream_state(&self) -> Result<ConvStackState> {
        let mut convs = Vec::new();
        for (c, r) in &self.stages {
            convs.push(c.stream_state()?);
            for rc in r.convs() {
                convs.push(rc.stream_state()?);
            }
        }
        Ok(ConvStackState { convs })
    }

    /// One frame of `n` streams: `x [n, in_dim]` -> `[n, width]`.
    pub fn step_multi(&self, x: &[f32], states: &mut [&mut ConvStackState]) -> Result<Vec<f32>> {
        let mut h = x.to_vec();
        for (i, (conv, res)) in self.stages.iter().enumerate() {
            let mut y = step_conv(conv, 3 * i, &h, states)?;
            lrelu_in_place(&mut y);
            h = res.step(3 * i + 1, &y, states)?;
        }
        Ok(h)
    }

    /// `x [batch, frames, in_dim]` -> `[batch, frames, width]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let mut h = x.contiguous()?;
        for (conv, res) in &self.stages {
            h = res.forward(&leaky_relu(&conv.forward_time_major(&h)?, SLOPE)?)?;
        }
        Ok(h)
    }
}

/// `VQDecoderV5`: two ResBlocks, `n` × `[Conv1d(k3), LeakyReLU]` (widths `w..w, D`), then a
/// final `Conv1d(D, D, 3)`.
#[derive(Clone, Debug)]
pub struct VqDecoder {
    res: [ResBlock; 2],
    convs: Vec<Conv1d>,
    last: Conv1d,
}

impl VqDecoder {
    /// Loads `main.0`, `main.1` (ResBlocks), `main.{2+2i}` (convs) and `main.{2+2n}` under `vb`.
    pub fn new(
        layers: usize,
        width: usize,
        out_dim: usize,
        causal: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let res = [
            ResBlock::new(width, causal, vb.pp("main.0"))?,
            ResBlock::new(width, causal, vb.pp("main.1"))?,
        ];
        let mut convs = Vec::with_capacity(layers);
        for i in 0..layers {
            let c_out = if i + 1 == layers { out_dim } else { width };
            convs.push(conv3(
                width,
                c_out,
                causal,
                vb.pp(format!("main.{}", 2 + 2 * i)),
            )?);
        }
        let last = conv3(
            out_dim,
            out_dim,
            causal,
            vb.pp(format!("main.{}", 2 + 2 * layers)),
        )?;
        Ok(Self { res, convs, last })
    }

    /// A fresh streaming state (causal decoders only).
    pub fn stream_state(&self) -> Result<ConvStackState> {
        let mut convs = Vec::new();
        for r in &self.res {
            for c in r.convs() {
                convs.push(c.stream_state()?);
            }
        }
        for c in self.convs.iter().chain([&self.last]) {
            convs.push(c.stream_state()?);
        }
        Ok(ConvStackState { convs })
    }

    /// One latent frame of `n` streams: `z [n, width]` -> `[n, out_dim]`.
    pub fn step_multi(&self, z: &[f32], states: &mut [&mut ConvStackState]) -> Result<Vec<f32>> {
        let mut h = self.res[0].step(0, z, states)?;
        h = self.res[1].step(2, &h, states)?;
        for (i, c) in self.convs.iter().enumerate() {
            h = step_conv(c, 4 + i, &h, states)?;
            lrelu_in_place(&mut h);
        }
        step_conv(&self.last, 4 + self.convs.len(), &h, states)
    }

    /// `z [batch, frames, width]` -> `[batch, frames, out_dim]`.
    pub fn forward(&self, z: &Tensor) -> Result<Tensor> {
        let mut h = z.contiguous()?;
        for r in &self.res {
            h = r.forward(&h)?;
        }
        for c in &self.convs {
            h = leaky_relu(&c.forward_time_major(&h)?, SLOPE)?;
        }
        self.last.forward_time_major(&h)
    }
}

/// What [`Quantizer::forward`] returns.
#[derive(Clone, Debug)]
pub struct Quantized {
    /// `(1 + beta) * mean((z_q - z)^2)` (forward value of the reference loss), scalar.
    pub embedding_loss: Tensor,
    /// Straight-through quantised latents `[batch, frames, width]`.
    pub z_q: Tensor,
    /// Code indices `[batch * frames]` (u32).
    pub indices: Tensor,
    /// `exp(-sum p log(p + 1e-10))` of the code usage, scalar.
    pub perplexity: Tensor,
}

/// Nearest-neighbour codebook (`models/quantizer.py: Quantizer`, not EMA).
#[derive(Clone, Debug)]
pub struct Quantizer {
    embedding: Tensor,
    beta: f64,
}

impl Quantizer {
    /// Loads `embedding.weight [codes, width]` under `vb`.
    pub fn new(codes: usize, width: usize, beta: f64, vb: VarBuilder) -> Result<Self> {
        let bound = 1.0 / codes as f64;
        let embedding = vb.pp("embedding").get_with_hints(
            (codes, width),
            "weight",
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        )?;
        Ok(Self { embedding, beta })
    }

    /// The codebook `[codes, width]`.
    pub fn codebook(&self) -> &Tensor {
        &self.embedding
    }

    /// Nearest code per frame by `|z|^2 + |e|^2 - 2 z.e`: `z [batch, frames, width]` ->
    /// `[batch, frames]` (u32).
    pub fn map2index(&self, z: &Tensor) -> Result<Tensor> {
        let (b, t, c) = z.dims3()?;
        let zf = z.reshape((b * t, c))?;
        let zz = zf.sqr()?.sum_keepdim(1)?;
        let ee = self.embedding.sqr()?.sum(1)?.unsqueeze(0)?;
        let d = (zz.broadcast_add(&ee)? - (zf.matmul(&self.embedding.t()?)? * 2.0)?)?;
        d.argmin(D::Minus1)?.reshape((b, t))
    }

    /// Codebook rows of `indices [batch, frames]` -> `[batch, frames, width]`.
    pub fn get_codebook_entry(&self, indices: &Tensor) -> Result<Tensor> {
        let (b, t) = indices.dims2()?;
        let flat = indices.flatten_all()?.to_dtype(DType::U32)?;
        self.embedding
            .index_select(&flat, 0)?
            .reshape((b, t, self.embedding.dim(1)?))
    }

    /// Quantises `z [batch, frames, width]` (loss, straight-through latents, indices, perplexity).
    pub fn forward(&self, z: &Tensor) -> Result<Quantized> {
        let (b, t, _) = z.dims3()?;
        let idx = self.map2index(z)?;
        let zq = self.get_codebook_entry(&idx)?;
        let loss = ((&zq - z.detach())?.sqr()?.mean_all()?
            + ((zq.detach() - z)?.sqr()?.mean_all()? * self.beta)?)?;
        let z_q = (z + (&zq - z)?.detach())?;
        let indices = idx.flatten_all()?;
        let codes = self.embedding.dim(0)?;
        let mut counts = vec![0f32; codes];
        for i in indices.to_vec1::<u32>()? {
            counts[i as usize] += 1.0;
        }
        let n = (b * t) as f32;
        let entropy: f32 = counts
            .iter()
            .map(|&c| c / n)
            .map(|p| p * (p + 1e-10).ln())
            .sum();
        let perplexity = Tensor::new((-entropy).exp(), z.device())?;
        Ok(Quantized {
            embedding_loss: loss,
            z_q,
            indices,
            perplexity,
        })
    }
}

/// What [`VqVae::forward`] returns (the reference's dict).
#[derive(Clone, Debug)]
pub struct VqVaeOutput {
    /// Quantised latents `[batch, frames, width]`.
    pub poses_feat: Tensor,
    pub embedding_loss: Tensor,
    pub perplexity: Tensor,
    /// Reconstruction `[batch, frames, dims]`.
    pub rec_pose: Tensor,
}

/// `VQVAEConvZero`: encoder, quantizer, decoder (one code per frame).
#[derive(Clone, Debug)]
pub struct VqVae {
    cfg: VqConfig,
    encoder: VqEncoder,
    quantizer: Quantizer,
    decoder: VqDecoder,
}

impl VqVae {
    /// Loads `encoder`, `quantizer`, `decoder` under `vb`.
    pub fn new(cfg: VqConfig, vb: VarBuilder) -> Result<Self> {
        if cfg.codebook == 0 {
            candle_core::bail!("a VQ-VAE needs a codebook size > 0");
        }
        Ok(Self {
            cfg,
            encoder: VqEncoder::new(cfg.layers, cfg.dims, cfg.width, false, vb.pp("encoder"))?,
            quantizer: Quantizer::new(cfg.codebook, cfg.width, cfg.beta, vb.pp("quantizer"))?,
            decoder: VqDecoder::new(
                cfg.layers,
                cfg.width,
                cfg.dims,
                cfg.causal,
                vb.pp("decoder"),
            )?,
        })
    }

    /// The dimensions.
    pub fn config(&self) -> &VqConfig {
        &self.cfg
    }

    /// The quantizer.
    pub fn quantizer(&self) -> &Quantizer {
        &self.quantizer
    }

    /// `x [batch, frames, dims]` -> latents `[batch, frames, width]`.
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        self.encoder.forward(x)
    }

    /// `x [batch, frames, dims]` -> code indices `[batch, frames]`.
    pub fn map2index(&self, x: &Tensor) -> Result<Tensor> {
        self.quantizer.map2index(&self.encoder.forward(x)?)
    }

    /// `x [batch, frames, dims]` -> codebook vectors of its codes `[batch, frames, width]`.
    pub fn map2latent(&self, x: &Tensor) -> Result<Tensor> {
        self.quantizer.get_codebook_entry(&self.map2index(x)?)
    }

    /// Decodes code indices `[batch, frames]` -> `[batch, frames, dims]`.
    pub fn decode(&self, indices: &Tensor) -> Result<Tensor> {
        self.decoder
            .forward(&self.quantizer.get_codebook_entry(indices)?)
    }

    /// Decodes latents `[batch, frames, width]` (quantised or not) -> `[batch, frames, dims]`.
    pub fn decode_latent(&self, z: &Tensor) -> Result<Tensor> {
        self.decoder.forward(z)
    }

    /// The decoder.
    pub fn decoder(&self) -> &VqDecoder {
        &self.decoder
    }

    /// The full forward of the reference.
    pub fn forward(&self, x: &Tensor) -> Result<VqVaeOutput> {
        let q = self.quantizer.forward(&self.encoder.forward(x)?)?;
        let rec_pose = self.decoder.forward(&q.z_q)?;
        Ok(VqVaeOutput {
            poses_feat: q.z_q,
            embedding_loss: q.embedding_loss,
            perplexity: q.perplexity,
            rec_pose,
        })
    }
}

/// `VAEConvZero`: the same encoder and decoder without a quantizer (the global-motion model).
#[derive(Clone, Debug)]
pub struct Vae {
    encoder: VqEncoder,
    decoder: VqDecoder,
}

impl Vae {
    /// Loads `encoder` and `decoder` under `vb` (both causal when `cfg.causal`: the
    /// global-motion autoencoder runs at inference, encoder included).
    pub fn new(cfg: VqConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            encoder: VqEncoder::new(
                cfg.layers,
                cfg.dims,
                cfg.width,
                cfg.causal,
                vb.pp("encoder"),
            )?,
            decoder: VqDecoder::new(
                cfg.layers,
                cfg.width,
                cfg.dims,
                cfg.causal,
                vb.pp("decoder"),
            )?,
        })
    }

    /// `x [batch, frames, dims]` -> latents `[batch, frames, width]`.
    pub fn encode(&self, x: &Tensor) -> Result<Tensor> {
        self.encoder.forward(x)
    }

    /// `x [batch, frames, dims]` -> reconstruction `[batch, frames, dims]`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.decoder.forward(&self.encoder.forward(x)?)
    }

    /// The encoder.
    pub fn encoder(&self) -> &VqEncoder {
        &self.encoder
    }

    /// The decoder.
    pub fn decoder(&self) -> &VqDecoder {
        &self.decoder
    }
}
