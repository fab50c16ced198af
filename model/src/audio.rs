//! Audio encoders and feature channels of the official model.
//!
//! * [`WavEncoder`]: MambaTalk's strided 1-D ResNet over 16 kHz audio features
//!   (`models/layers.py`), `[batch, samples, channels] -> [batch, frames, out_dim]` with a hop
//!   of 540 samples. BatchNorm (eval) is folded into the convolutions at load time, and each
//!   block's first conv and its conv shortcut (same input, kernel, stride, padding) run as one
//!   convolution with twice the output channels.
//! * [`amplitude_envelope`], [`normalize_waveform`], [`official_features`]: the channels of
//!   kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py#L406-L438. The CTC channel needs wav2vec2, which this crate does not run: the caller
//!   supplies it (per-sample ids as floats) or passes zeros.

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use crate::nn::{BatchNorm, Conv1d, Linear, leaky_relu};

/// BatchNorm epsilon of the audio encoders.
const BN_EPS: f64 = 1e-5;
/// LeakyReLU slope of `BasicBlock` (PyTorch's default).
const BLOCK_SLOPE: f64 = 0.01;
/// Kernel size of every `BasicBlock` conv.
const KERNEL: usize = 15;

/// `BasicBlock(inp, out, 15, stride, first_dilation=pad, downsample)` in eval mode.
#[derive(Clone, Debug)]
pub struct BasicBlock {
    /// conv1 (+ bn1), and when the block has a conv shortcut, downsample (+ its BN) stacked
    /// after it along output channels.
    conv1: Conv1d,
    conv2: Conv1d,
    out_c: usize,
    has_downsample: bool,
}

impl BasicBlock {
    /// Loads `conv1`, `bn1`, `conv2`, `bn2` and optionally `downsample.{0,1}` under `vb`.
    pub fn new(
        in_c: usize,
        out_c: usize,
        stride: usize,
        pad: usize,
        downsample: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv1 = Conv1d::new(in_c, out_c, KERNEL, stride, pad, vb.pp("conv1"))?
            .fold_batch_norm(&BatchNorm::new(out_c, BN_EPS, vb.pp("bn1"))?)?;
        let conv2 = Conv1d::new(out_c, out_c, KERNEL, 1, KERNEL / 2, vb.pp("conv2"))?
            .fold_batch_norm(&BatchNorm::new(out_c, BN_EPS, vb.pp("bn2"))?)?;
        let conv1 = if downsample {
            let ds = Conv1d::new(in_c, out_c, KERNEL, stride, pad, vb.pp("downsample.0"))?
                .fold_batch_norm(&BatchNorm::new(out_c, BN_EPS, vb.pp("downsample.1"))?)?;
            stack_out_channels(&conv1, &ds)?
        } else {
            conv1
        };
        Ok(Self {
            conv1,
            conv2,
            out_c,
            has_downsample: downsample,
        })
    }
}

/// One conv computing both `a` and `b` (same input geometry), outputs `[a | b]` on channels.
fn stack_out_channels(a: &Conv1d, b: &Conv1d) -> Result<Conv1d> {
    let w = Tensor::cat(&[a.weight(), b.weight()], 0)?;
    let bias = Tensor::cat(&[a.bias(), b.bias()], 0)?;
    let (left, right) = a.padding();
    Ok(Conv1d::from_parts(w, bias, a.stride(), 0).with_padding(left, right))
}

impl BasicBlock {
    /// One sequence on raw memory: `x [t, in]` -> `([t', out], t')`, with the shortcut and
    /// both activations fused into the convolutions' output passes.
    fn forward_raw(&self, x: &[f32], t: usize) -> Result<(Vec<f32>, usize)> {
        let c = self.out_c;
        let in_c = x.len() / t.max(1);
        let (y, t1) = self
            .conv1
            .run_raw(x, t, in_c, |_, row, bias| row.copy_from_slice(bias))?;
        let width = if self.has_downsample { 2 * c } else { c };
        let mut main = Vec::with_capacity(t1 * c);
        for row in y.chunks_exact(width) {
            main.extend(row[..c].iter().map(|&v| lrelu(v)));
        }
        let shortcut: &[f32] = if self.has_downsample { &y } else { x };
        let (s_width, s_off) = if self.has_downsample {
            (2 * c, c)
        } else {
            (c, 0)
        };
        if !self.has_downsample && (t1 != t || in_c != c) {
            candle_core::bail!("identity shortcut needs matching shapes");
        }
        let (mut out, t2) = self.conv2.run_raw(&main, t1, c, |r, row, bias| {
            let sc = &shortcut[r * s_width + s_off..r * s_width + s_off + c];
            for ((o, b), s) in row.iter_mut().zip(bias).zip(sc) {
                *o = b + s;
            }
        })?;
        for v in out.iter_mut() {
            *v = lrelu(*v);
        }
        Ok((out, t2))
    }
}

#[inline]
fn lrelu(v: f32) -> f32 {
    if v >= 0.0 { v } else { v * BLOCK_SLOPE as f32 }
}

impl Module for BasicBlock {
    /// `x [batch, samples, in]` -> `[batch, samples', out]` (time-major).
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if !x.track_op() && x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
            let (b, t, _) = x.dims3()?;
            let mut out = Vec::new();
            let mut t_out = 0;
            crate::nn::with_f32(x, |xs| {
                let per = xs.len() / b.max(1);
                for bi in 0..b {
                    let (y, t2) = self.forward_raw(&xs[bi * per..(bi + 1) * per], t)?;
                    t_out = t2;
                    out.extend_from_slice(&y);
                }
                Ok::<(), candle_core::Error>(())
            })??;
            return Tensor::from_vec(out, (b, t_out, self.out_c), x.device());
        }
        let y = self.conv1.forward_time_major(x)?;
        let (main, shortcut) = if self.has_downsample {
            (
                y.narrow(2, 0, self.out_c)?,
                y.narrow(2, self.out_c, self.out_c)?,
            )
        } else {
            (y, x.clone())
        };
        let main = self
            .conv2
            .forward_time_major(&leaky_relu(&main, BLOCK_SLOPE)?)?;
        leaky_relu(&(main + shortcut)?, BLOCK_SLOPE)
    }
}

/// MambaTalk's `WavEncoder(out_dim, audio_in)`.
#[derive(Clone, Debug)]
pub struct WavEncoder {
    feat_extractor: Vec<BasicBlock>,
    multi_scale0: Vec<BasicBlock>,
    multi_scale1: BasicBlock,
    out: Linear,
}

impl WavEncoder {
    /// Loads `feat_extractor.{0..5}`, `multi_scale.0.{0,1}`, `multi_scale.1.0`, `out` under `vb`.
    /// Channel widths are `out_dim/4, out_dim/4, out_dim/2, out_dim`.
    pub fn new(out_dim: usize, audio_in: usize, vb: VarBuilder) -> Result<Self> {
        let (q, h, o) = (out_dim / 4, out_dim / 2, out_dim);
        let fe = vb.pp("feat_extractor");
        let feat_extractor = vec![
            BasicBlock::new(audio_in, q, 5, 1600, true, fe.pp("0"))?,
            BasicBlock::new(q, q, 6, 0, true, fe.pp("1"))?,
            BasicBlock::new(q, q, 1, 7, false, fe.pp("2"))?,
            BasicBlock::new(q, h, 6, 0, true, fe.pp("3"))?,
            BasicBlock::new(h, h, 1, 7, false, fe.pp("4"))?,
            BasicBlock::new(h, o, 3, 0, true, fe.pp("5"))?,
        ];
        let ms = vb.pp("multi_scale");
        let multi_scale0 = vec![
            BasicBlock::new(q, h, 6, 0, true, ms.pp("0.0"))?,
            BasicBlock::new(h, o, 3, 0, true, ms.pp("0.1"))?,
        ];
        let multi_scale1 = BasicBlock::new(h, o, 3, 0, true, ms.pp("1.0"))?;
        let out = Linear::new(3 * out_dim, out_dim, true, vb.pp("out"))?;
        Ok(Self {
            feat_extractor,
            multi_scale0,
            multi_scale1,
            out,
        })
    }

    /// Number of feature frames for `samples` input samples:
    /// `L1 = (L+3185)/5+1, L2 = (L1-15)/6+1, L3 = (L2-15)/6+1, T = (L3-15)/3+1` (floors).
    pub fn output_len(samples: usize) -> usize {
        let step = |l: usize, s: usize| if l >= KERNEL { (l - KERNEL) / s + 1 } else { 0 };
        let l1 = (samples + 3200 - KERNEL) / 5 + 1;
        step(step(step(l1, 6), 6), 3)
    }

    /// `audio [batch, samples, audio_in]` -> `[batch, frames, out_dim]`.
    pub fn forward(&self, audio: &Tensor) -> Result<Tensor> {
        let mut x = audio.contiguous()?;
        let mut scales = Vec::with_capacity(3);
        for (i, block) in self.feat_extractor.iter().enumerate() {
            x = block.forward(&x)?;
            if i == 2 {
                let mut m = x.clone();
                for b in &self.multi_scale0 {
                    m = b.forward(&m)?;
                }
                scales.push(m);
            } else if i == 4 {
                scales.push(self.multi_scale1.forward(&x)?);
            }
        }
        scales.push(x);
        self.out.forward(&Tensor::cat(&scales, 2)?)
    }
}

/// Amplitude envelope (channel 0): `env[i] = max_{0<=k<1024} |x[i+k]|` for `i <= L-1024`,
/// the last 1023 samples repeat `env[L-1024]`. A clip shorter than 1024 samples gets its
/// overall peak everywhere.
pub fn amplitude_envelope(x: &[f32]) -> Vec<f32> {
    const WIN: usize = 1024;
    let n = x.len();
    if n == 0 {
        return vec![];
    }
    if n < WIN {
        let peak = x.iter().fold(0f32, |m, v| m.max(v.abs()));
        return vec![peak; n];
    }
    // Sliding-window maximum with a monotone deque: O(n).
    let mut env = vec![0f32; n];
    let mut dq: std::collections::VecDeque<usize> = std::collections::VecDeque::new();
    for j in 0..n {
        let v = x[j].abs();
        while dq.back().is_some_and(|&b| x[b].abs() <= v) {
            dq.pop_back();
        }
        dq.push_back(j);
        if j + 1 >= WIN {
            let i = j + 1 - WIN;
            while dq.front().is_some_and(|&f| f < i) {
                dq.pop_front();
            }
            env[i] = dq.front().map(|&f| x[f].abs()).unwrap_or(0.0);
        }
    }
    let last = env[n - WIN];
    for v in env.iter_mut().skip(n - WIN + 1) {
        *v = last;
    }
    env
}

/// Whole-file waveform normalisation of the wav2vec2 processor (channel 2):
/// `(x - mean) / sqrt(var + 1e-7)` (population variance).
pub fn normalize_waveform(x: &[f32]) -> Vec<f32> {
    if x.is_empty() {
        return vec![];
    }
    let n = x.len() as f64;
    let mean = x.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = x.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let inv = 1.0 / (var + 1e-7).sqrt();
    x.iter()
        .map(|&v| ((v as f64 - mean) * inv) as f32)
        .collect()
}

/// The official audio features `[samples, 3] = [envelope, ctc_id, normalised wave]` of 16 kHz
/// mono audio, row-major. `ctc_ids` are per-sample wav2vec2-CTC argmax ids as floats (0..31),
/// the same length as `x`; `None` fills the channel with zeros (the CTC blank id).
pub fn official_features(x: &[f32], ctc_ids: Option<&[f32]>) -> crate::Result<Vec<f32>> {
    if let Some(c) = ctc_ids
        && c.len() != x.len()
    {
        return Err(crate::ModelError::Input(format!(
            "CTC channel has {} samples, audio has {}",
            c.len(),
            x.len()
        )));
    }
    let env = amplitude_envelope(x);
    let wave = normalize_waveform(x);
    let mut out = Vec::with_capacity(3 * x.len());
    for i in 0..x.len() {
        out.extend_from_slice(&[env[i], ctc_ids.map_or(0.0, |c| c[i]), wave[i]]);
    }
    Ok(out)
}

/// The `stream` configuration's audio encoder: causal convolutions over the 30 fps
/// front-end features ([`crate::stream::frontend`]), `[batch, frames, features]` ->
/// `[batch, frames, out_dim]`, one output per input frame.
///
/// `norm.{mean,std}` (fixed dataset statistics) normalise the features; `conv0` (kernel
/// `lookahead + 3`: two past frames, the current one and `lookahead` future ones) and
/// `layers - 1` residual causal k=3 convs (`convs.{i}`) with LeakyReLU(0.2) follow; `out` is a
/// Linear. The right context of `conv0` is the encoder's whole look-ahead.
#[derive(Clone, Debug)]
pub struct FrameEncoder {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
    conv0: Conv1d,
    convs: Vec<Conv1d>,
    out: Linear,
}

/// Streaming state of a [`FrameEncoder`] for one stream.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameEncoderState {
    convs: Vec<crate::nn::ConvState>,
}

impl FrameEncoderState {
    /// Bytes held.
    pub fn size_bytes(&self) -> usize {
        self.convs.iter().map(|c| c.size_bytes()).sum()
    }
}

const FRAME_SLOPE: f32 = 0.2;

impl FrameEncoder {
    /// Loads `norm.{mean,std}`, `conv0`, `convs.{i}`, `out` under `vb`.
    pub fn new(
        features: usize,
        out_dim: usize,
        layers: usize,
        lookahead: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mean = vb
            .pp("norm")
            .get_with_hints(features, "mean", candle_nn::Init::Const(0.0))?
            .to_vec1::<f32>()?;
        let std = vb
            .pp("norm")
            .get_with_hints(features, "std", candle_nn::Init::Const(1.0))?
            .to_vec1::<f32>()?;
        let inv_std = std.iter().map(|s| 1.0 / s.max(1e-6)).collect();
        let conv0 = Conv1d::new(features, out_dim, lookahead + 3, 1, 0, vb.pp("conv0"))?
            .with_padding(2, lookahead);
        let convs = (0..layers.saturating_sub(1))
            .map(|i| {
                Ok(
                    Conv1d::new(out_dim, out_dim, 3, 1, 0, vb.pp(format!("convs.{i}")))?
                        .with_padding(2, 0),
                )
            })
            .collect::<Result<_>>()?;
        let out = Linear::new(out_dim, out_dim, true, vb.pp("out"))?;
        Ok(Self {
            mean,
            inv_std,
            conv0,
            convs,
            out,
        })
    }

    /// Frames of look-ahead (the output lags the input by this much when streaming).
    pub fn lookahead(&self) -> usize {
        self.conv0.lookahead()
    }

    fn normalise(&self, x: &mut [f32]) {
        let f = self.mean.len();
        for row in x.chunks_exact_mut(f) {
            for ((v, m), s) in row.iter_mut().zip(&self.mean).zip(&self.inv_std) {
                *v = (*v - m) * s;
            }
        }
    }

    /// Whole sequences: `x [batch, frames, features]` -> `[batch, frames, out_dim]` (zeros
    /// past the end stand in for the look-ahead of the last frames).
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, t, f) = x.dims3()?;
        let mut v = x
            .flatten_all()?
            .to_dtype(candle_core::DType::F32)?
            .to_vec1::<f32>()?;
        self.normalise(&mut v);
        let mut h = self
            .conv0
            .forward_time_major(&Tensor::from_vec(v, (b, t, f), x.device())?)?;
        h = leaky_relu(&h, FRAME_SLOPE as f64)?;
        for c in &self.convs {
            h = (&h + leaky_relu(&c.forward_time_major(&h)?, FRAME_SLOPE as f64)?)?;
        }
        self.out.forward(&h)
    }

    /// A fresh streaming state.
    pub fn stream_state(&self) -> Result<FrameEncoderState> {
        let convs = std::iter::once(&self.conv0)
            .chain(&self.convs)
            .map(|c| c.stream_state())
            .collect::<Result<_>>()?;
        Ok(FrameEncoderState { convs })
    }

    /// `frames` input frames for each of `n` streams: `x [n, frames, features]` (raw
    /// front-end features, stream-major; or `None` for the zero frames that flush the
    /// look-ahead at the end of a stream). Returns the encodings `[m, out_dim]` of the frames
    /// whose output became ready, and for each of those rows its stream's index: a stream's
    /// output is its frame `lookahead()` steps back, and nothing comes out during its first
    /// `lookahead()` steps. With `frames > 1`, all streams must be equally far past that
    /// warm-up (one stream, or streams that started together).
    pub fn step_multi(
        &self,
        x: Option<&[f32]>,
        frames: usize,
        states: &mut [&mut FrameEncoderState],
        device: &candle_core::Device,
    ) -> Result<(Tensor, Vec<usize>)> {
        let n = states.len();
        let f = self.mean.len();
        let v = match x {
            Some(x) => {
                let mut v = x.to_vec();
                self.normalise(&mut v);
                v
            }
            // Zeros in the normalised domain, as the whole-sequence padding.
            None => vec![0.0; n * frames * f],
        };
        if v.len() != n * frames * f {
            candle_core::bail!(
                "audio encoder step: {} values for {n} streams of {frames} frames",
                v.len()
            );
        }
        let mut cs: Vec<&mut crate::nn::ConvState> =
            states.iter_mut().map(|s| &mut s.convs[0]).collect();
        let (h, ready) = self.conv0.step_multi(&v, &mut cs)?;
        let c = self.conv0.out_channels();
        let rows: Vec<usize> = (0..n * frames).filter(|&r| ready[r]).collect();
        let idx: Vec<usize> = rows.iter().map(|&r| r / frames).collect();
        // Ready rows per stream: all streams that output anything must output alike.
        let mut per_stream = vec![0usize; n];
        for &i in &idx {
            per_stream[i] += 1;
        }
        let mut counts = per_stream.iter().filter(|&&c| c > 0);
        if let Some(first) = counts.next()
            && counts.any(|c| c != first)
        {
            candle_core::bail!("audio encoder streams stepped together must be equally warm");
        }
        let mut h: Vec<f32> = rows
            .iter()
            .flat_map(|&r| {
                h[r * c..(r + 1) * c]
                    .iter()
                    .map(|&v| if v < 0.0 { v * FRAME_SLOPE } else { v })
            })
            .collect();
        if !rows.is_empty() {
            for (j, conv) in self.convs.iter().enumerate() {
                let mut cs: Vec<&mut crate::nn::ConvState> = states
                    .iter_mut()
                    .zip(&per_stream)
                    .filter(|(_, c)| **c > 0)
                    .map(|(s, _)| &mut s.convs[j + 1])
                    .collect();
                let (mut y, _) = conv.step_multi(&h, &mut cs)?;
                for (a, b) in y.iter_mut().zip(&h) {
                    *a = if *a < 0.0 { *a * FRAME_SLOPE } else { *a } + b;
                }
                h = y;
            }
        }
        let out = self
            .out
            .forward(&Tensor::from_vec(h, (idx.len(), c), device)?)?;
        Ok((out, idx))
    }
}
