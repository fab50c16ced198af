//! Streaming of a `stream` generator: the per-session [`GeneratorState`] and
//! [`Generator::step`], which runs the text and audio fusion and then the
//! [`GlobalScan::step`](super::GlobalScan) and [`LocalScan::step`](super::LocalScan) of the
//! same blocks the whole-sequence pass uses.

use candle_core::{Result, Tensor};

use super::global::GlobalScanState;
use super::local::LocalScanState;
use super::{Generator, GeneratorOutput, Trace, fuse};
use crate::audio::{FrameEncoder, FrameEncoderState};
use crate::transformer::AttentionSpan;

/// Streaming state of one session of a `stream` generator: every conv buffer, KV window and
/// Mamba state of the network, and the frame counter. Its size is fixed by the config.
#[derive(Clone, Debug)]
pub struct GeneratorState {
    frame: usize,
    audio_face: FrameEncoderState,
    audio_body: FrameEncoderState,
    global: GlobalScanState,
    local: LocalScanState,
}

impl GeneratorState {
    /// Frames stepped so far.
    pub fn frame(&self) -> usize {
        self.frame
    }

    /// Bytes held (independent of the stream length).
    pub fn size_bytes(&self) -> usize {
        self.audio_face.size_bytes()
            + self.audio_body.size_bytes()
            + self.global.size_bytes()
            + self.local.size_bytes()
    }
}

/// One frame of one session for [`Generator::step`].
#[derive(Clone, Copy, Debug)]
pub struct StepInput<'a> {
    /// This frame's face audio encoding `[audio_f]` (from [`Generator::step_audio`]).
    pub audio_face: &'a [f32],
    /// This frame's body audio encoding `[audio_f]`.
    pub audio_body: &'a [f32],
    /// Word id (PAD = 0).
    pub word: u32,
    /// Speaker id.
    pub speaker: u32,
    /// Seed motion `[337]`, or None for the learnable query (every frame after the seeds).
    pub motion: Option<&'a [f32]>,
}

impl Generator {
    fn frame_encoders(&self) -> Result<(&FrameEncoder, &FrameEncoder)> {
        match (&self.audio_pre_encoder_face, &self.audio_pre_encoder_body) {
            (super::AudioEncoder::Frames(f), super::AudioEncoder::Frames(b)) => Ok((f, b)),
            _ => candle_core::bail!("only a `stream` generator can step"),
        }
    }

    /// Frames the audio encoders look ahead (0 for the official model, which cannot step).
    pub fn audio_lookahead(&self) -> usize {
        self.cfg.stream.as_ref().map_or(0, |o| o.audio_lookahead)
    }

    /// A fresh streaming state for one session (`stream` generators only).
    pub fn stream_state(&self) -> Result<GeneratorState> {
        let (fe, be) = self.frame_encoders()?;
        let AttentionSpan::Causal { window } = self.cfg.span() else {
            candle_core::bail!("only a `stream` generator can step")
        };
        let h = self.cfg.hidden_size;
        Ok(GeneratorState {
            frame: 0,
            audio_face: fe.stream_state()?,
            audio_body: be.stream_state()?,
            global: self.global_scan.stream_state(window, h)?,
            local: self.local_scan.stream_state(window, h),
        })
    }

    /// `frames` front-end frames for each of `n` sessions (`features [n, frames, dims]`,
    /// session-major, or None for the zero frames that flush the look-ahead at the end):
    /// returns the face and body audio encodings `[m, audio_f]` of the frames whose encoding
    /// became ready (each the frame `audio_lookahead()` back), and for each row its session's
    /// index. With `frames > 1` the sessions must be equally far into their streams
    /// ([`FrameEncoder::step_multi`]).
    pub fn step_audio(
        &self,
        features: Option<&[f32]>,
        frames: usize,
        states: &mut [&mut GeneratorState],
    ) -> Result<(Tensor, Tensor, Vec<usize>)> {
        let (fe, be) = self.frame_encoders()?;
        let dev = self.global_scan.device().clone();
        let mut fs: Vec<&mut FrameEncoderState> =
            states.iter_mut().map(|s| &mut s.audio_face).collect();
        let (face, idx) = fe.step_multi(features, frames, &mut fs, &dev)?;
        let mut bs: Vec<&mut FrameEncoderState> =
            states.iter_mut().map(|s| &mut s.audio_body).collect();
        let (body, idx_b) = be.step_multi(features, frames, &mut bs, &dev)?;
        if idx != idx_b {
            candle_core::bail!("face and body audio encoders disagree on readiness");
        }
        Ok((face, body, idx))
    }

    /// Advances `n` sessions (`n` = the states) by `frames` frames each, `inputs [n * frames]`
    /// session-major (the frames of session 0 in order, then session 1, ...). Batched:
    /// every projection is one GEMM over all `n * frames` rows; the conv buffers, attention
    /// windows and scans advance each session frame by frame. One frame of many live
    /// sessions (`frames = 1`) and many frames of one known clip (`n = 1`) are the same call.
    /// Returns the per-part outputs as `[n, frames, codebook]` tensors.
    pub fn step(
        &self,
        inputs: &[StepInput],
        states: &mut [&mut GeneratorState],
    ) -> Result<GeneratorOutput> {
        let n = states.len();
        if n == 0 || inputs.is_empty() || !inputs.len().is_multiple_of(n) {
            candle_core::bail!(
                "step needs the same number of frames for each state ({} inputs, {} states)",
                inputs.len(),
                n
            );
        }
        let t = inputs.len() / n;
        let dev = self.global_scan.device().clone();
        let ids = |f: &dyn Fn(&StepInput) -> u32| {
            Tensor::from_vec(inputs.iter().map(f).collect::<Vec<u32>>(), (n, t), &dev)
        };
        let speakers = ids(&|i| i.speaker)?;
        let (fusion_face, fusion_body) = self.step_fusion(inputs, n, t)?;
        let speaker_face = self.speaker_encoder_face.forward(&speakers)?; // [n, t, h]
        let speaker_body = self.speaker_encoder_body.forward(&speakers)?;
        let positions: Vec<usize> = states.iter().flat_map(|s| s.frame..s.frame + t).collect();
        let motion: Vec<Option<&[f32]>> = inputs.iter().map(|i| i.motion).collect();
        let mut global: Vec<&mut GlobalScanState> =
            states.iter_mut().map(|s| &mut s.global).collect();
        let (global_motion, global_features) = self.global_scan.step(
            &motion,
            &speaker_body,
            &fusion_face,
            &positions,
            &mut global,
        )?;
        let mut local: Vec<&mut LocalScanState> = states.iter_mut().map(|s| &mut s.local).collect();
        let out = self.local_scan.step(
            &global_motion,
            &global_features,
            &speaker_face,
            &speaker_body,
            &fusion_body,
            &positions,
            &mut local,
        )?;
        for s in states.iter_mut() {
            s.frame += t;
        }
        Ok(out)
    }

    /// The gated audio/text fusion of `inputs [n * frames]`: `(fusion_face, fusion_body)`, both
    /// `[n, frames, audio_f]` (frame by frame, no state).
    fn step_fusion(&self, inputs: &[StepInput], n: usize, t: usize) -> Result<(Tensor, Tensor)> {
        let af = self.cfg.audio_f;
        let dev = self.global_scan.device().clone();
        let ids = |f: &dyn Fn(&StepInput) -> u32| {
            Tensor::from_vec(inputs.iter().map(f).collect::<Vec<u32>>(), (n, t), &dev)
        };
        let words = ids(&|i| i.word)?;
        let rows = |audio_face: bool, w: usize| -> Result<Tensor> {
            let mut v = Vec::with_capacity(n * t * w);
            for i in inputs {
                let r = if audio_face {
                    i.audio_face
                } else {
                    i.audio_body
                };
                if r.len() != w {
                    candle_core::bail!("step input row of {} values, expected {w}", r.len());
                }
                v.extend_from_slice(r);
            }
            Tensor::from_vec(v, (n, t, w), &dev)
        };
        let audio_face = rows(true, af)?;
        let audio_body = rows(false, af)?;
        let (word_face, word_body) = self.encode_words(&words)?;
        let mut no_trace: Trace = None;
        let fusion_face = fuse(
            &self.at_attn_face,
            &word_face,
            &audio_face,
            &mut no_trace,
            "",
        )?;
        let fusion_body = fuse(
            &self.at_attn_body,
            &word_body,
            &audio_body,
            &mut no_trace,
            "",
        )?;
        Ok((fusion_face, fusion_body))
    }
}
