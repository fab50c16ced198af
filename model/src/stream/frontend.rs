//! The causal audio front-end of the `stream` model: per-frame features on an exact 30 fps
//! grid.
//!
//! Frame `i` is the instant `i / 30 s`, i.e. 16 kHz sample `i * 1600 / 3`. Its features come
//! from the `n_fft` samples centred on `c_i = floor(i * 1600 / 3)` (computed from `i` each
//! time, so nothing drifts): `[c_i - n_fft/2, c_i + n_fft/2)`, zeros before the stream start
//! and, once the stream is finished, after its end. A frame is therefore ready as soon as
//! `n_fft / 2` samples past its instant have arrived (16 ms at `n_fft = 512`), and its features
//! depend on nothing else: any chunking of the input gives identical features.
//!
//! Features (`n_mels + 2` per frame): log mel energies of the Hann-windowed power spectrum
//! (HTK mel scale, triangular filters), the log mean energy, and the peak absolute amplitude
//! of the window (the official model's amplitude-envelope channel, bounded look-ahead). They
//! need no whole-file statistics; the model normalises them with fixed dataset statistics.

use std::collections::VecDeque;
use std::sync::Arc;

use realfft::{RealFftPlanner, RealToComplex};
use serde::{Deserialize, Serialize};

/// Samples per second of the front-end input (`crate::motion::SAMPLE_RATE`, as `u64`).
pub const SAMPLE_RATE: u64 = crate::motion::SAMPLE_RATE as u64;
/// Frames per second (`crate::motion::FPS`, as `u64`).
pub const FPS: u64 = crate::motion::FPS as u64;

/// Front-end dimensions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FrontEndConfig {
    /// FFT window (samples), even; half of it is the look-ahead.
    pub n_fft: usize,
    /// Mel bands.
    pub n_mels: usize,
    /// Lowest mel filter edge (Hz).
    pub f_min: f32,
    /// Highest mel filter edge (Hz), at most 8000.
    pub f_max: f32,
    /// Causal loudness normalisation of the features (absent: raw levels).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub level: Option<LevelConfig>,
}

impl Default for FrontEndConfig {
    fn default() -> Self {
        Self {
            n_fft: 512,
            n_mels: 40,
            f_min: 40.0,
            f_max: 7600.0,
            level: None,
        }
    }
}

/// Causal loudness normalisation: a peak follower of each frame's mean power (instant
/// attack, `release_db_per_s` decay, never below `floor_db`) sets a gain that brings the
/// followed level to `target_db`, at most `max_gain_db`. The log mel energies and the log
/// energy move by the gain, the peak amplitude by its square root: a voice recorded 20 dB
/// quieter gives the same features once its first syllable has been heard. All levels are
/// dB of mean power relative to a full-scale square wave.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LevelConfig {
    pub release_db_per_s: f32,
    pub floor_db: f32,
    pub target_db: f32,
    pub max_gain_db: f32,
}

impl Default for LevelConfig {
    fn default() -> Self {
        Self {
            release_db_per_s: 6.0,
            floor_db: -70.0,
            target_db: -20.0,
            max_gain_db: 30.0,
        }
    }
}

impl LevelConfig {
    /// The gain (natural log of a power ratio) for a frame of log mean power `log_power`,
    /// updating the followed level `level` (natural log; `None` before the first frame).
    pub fn gain(&self, level: &mut Option<f32>, log_power: f32) -> f32 {
        let db = 10.0 / std::f32::consts::LN_10;
        let floor = self.floor_db / db;
        let release = self.release_db_per_s / FPS as f32 / db;
        let l = level
            .map_or(log_power, |l| (l - release).max(log_power))
            .max(floor);
        *level = Some(l);
        (self.target_db / db - l).min(self.max_gain_db / db)
    }
}

impl FrontEndConfig {
    /// Features per frame.
    pub fn dims(&self) -> usize {
        self.n_mels + 2
    }

    /// Samples past a frame's instant needed before it can be computed.
    pub fn lookahead_samples(&self) -> usize {
        self.n_fft / 2
    }

    /// Centre frequency (Hz) of every mel band, lowest first.
    pub fn band_centres(&self) -> Vec<f32> {
        let (lo, hi) = (hz_to_mel(self.f_min), hz_to_mel(self.f_max));
        (1..=self.n_mels)
            .map(|j| mel_to_hz(lo + (hi - lo) * j as f32 / (self.n_mels + 1) as f32))
            .collect()
    }

    fn validate(&self) -> Result<(), String> {
        if self.n_fft < 64 || !self.n_fft.is_multiple_of(2) {
            return Err(format!("n_fft {} must be even and at least 64", self.n_fft));
        }
        if self.n_mels == 0 || !(0.0..self.f_max).contains(&self.f_min) || self.f_max > 8000.0 {
            return Err(format!(
                "mel bands {} over {}..{} Hz are invalid",
                self.n_mels, self.f_min, self.f_max
            ));
        }
        Ok(())
    }
}

/// Centre sample of frame `i`: `floor(i * 1600 / 3)`.
pub fn frame_centre(i: u64) -> u64 {
    i * (SAMPLE_RATE / 10) / (FPS / 10)
}

/// Frames covering `samples` samples: every instant `i / 30 s` before the end,
/// `ceil(samples * 30 / 16000)`.
pub fn frames_for_samples(samples: u64) -> u64 {
    (samples * FPS).div_ceil(SAMPLE_RATE)
}

/// The immutable part of the front-end: FFT plan, window, mel filters. Shared by sessions.
#[derive(Clone)]
pub struct FrontEnd {
    cfg: FrontEndConfig,
    fft: Arc<dyn RealToComplex<f32>>,
    window: Vec<f32>,
    /// Per mel band: first FFT bin and the filter weights from there.
    filters: Vec<(usize, Vec<f32>)>,
}

impl std::fmt::Debug for FrontEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FrontEnd")
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}

pub(crate) fn hz_to_mel(f: f32) -> f32 {
    2595.0 * (1.0 + f / 700.0).log10()
}

pub(crate) fn mel_to_hz(m: f32) -> f32 {
    700.0 * (10f32.powf(m / 2595.0) - 1.0)
}

impl FrontEnd {
    /// Plans the FFT and builds the filters.
    pub fn new(cfg: FrontEndConfig) -> crate::Result<Self> {
        cfg.validate().map_err(crate::ModelError::Config)?;
        let n = cfg.n_fft;
        let fft = RealFftPlanner::<f32>::new().plan_fft_forward(n);
        // Periodic Hann window.
        let window = (0..n)
            .map(|k| 0.5 - 0.5 * (std::f32::consts::TAU * k as f32 / n as f32).cos())
            .collect();
        let bins = n / 2 + 1;
        let (lo, hi) = (hz_to_mel(cfg.f_min), hz_to_mel(cfg.f_max));
        let points: Vec<f32> = (0..cfg.n_mels + 2)
            .map(|j| {
                mel_to_hz(lo + (hi - lo) * j as f32 / (cfg.n_mels + 1) as f32) * n as f32
                    / SAMPLE_RATE as f32
            })
            .collect();
        let filters = (0..cfg.n_mels)
            .map(|j| {
                let (l, c, r) = (points[j], points[j + 1], points[j + 2]);
                let first = l.ceil().max(0.0) as usize;
                let last = (r.floor() as usize).min(bins - 1);
                let w = (first..=last.max(first))
                    .map(|k| {
                        let f = k as f32;
                        if f <= c {
                            ((f - l) / (c - l)).max(0.0)
                        } else {
                            ((r - f) / (r - c)).max(0.0)
                        }
                    })
                    .collect();
                (first, w)
            })
            .collect();
        Ok(Self {
            cfg,
            fft,
            window,
            filters,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &FrontEndConfig {
        &self.cfg
    }

    /// Features of one window of `n_fft` samples, appended to `out`.
    pub fn features(&self, samples: &[f32], out: &mut Vec<f32>) {
        let n = self.cfg.n_fft;
        debug_assert_eq!(samples.len(), n);
        let mut input: Vec<f32> = samples
            .iter()
            .zip(&self.window)
            .map(|(x, w)| x * w)
            .collect();
        let mut spectrum = self.fft.make_output_vec();
        // The buffers have exactly the planned lengths, so the FFT cannot fail.
        if self.fft.process(&mut input, &mut spectrum).is_err() {
            out.extend(std::iter::repeat_n(0.0, self.cfg.dims()));
            return;
        }
        let power: Vec<f32> = spectrum
            .iter()
            .map(|c| (c.re * c.re + c.im * c.im) / n as f32)
            .collect();
        for (first, w) in &self.filters {
            let e: f32 = w.iter().zip(&power[*first..]).map(|(a, b)| a * b).sum();
            out.push((e + 1e-8).ln());
        }
        let energy = samples.iter().map(|x| x * x).sum::<f32>() / n as f32;
        out.push((energy + 1e-8).ln());
        out.push(samples.iter().fold(0f32, |m, x| m.max(x.abs())));
    }

    /// Features of every frame of a whole clip: `[frames, dims]` for
    /// [`frames_for_samples`] frames (the same values a stream of any chunking produces).
    pub fn clip_features(&self, pcm: &[f32]) -> Vec<f32> {
        let mut state = FrontEndState::default();
        let mut out = Vec::new();
        state.push(self, pcm, &mut out);
        state.finish(self, &mut out);
        out
    }
}

/// The per-stream part: buffered samples and the frame counter. Its size is bounded by
/// `n_fft + 534` samples whatever the stream length.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrontEndState {
    /// Samples from absolute index `start` on.
    buffer: VecDeque<f32>,
    start: u64,
    received: u64,
    next_frame: u64,
    finished: bool,
    /// [`LevelConfig`]: the followed level (natural log of mean power).
    level: Option<f32>,
}

impl FrontEndState {
    /// Total samples received.
    pub fn received(&self) -> u64 {
        self.received
    }

    /// Index of the next frame to compute.
    pub fn next_frame(&self) -> u64 {
        self.next_frame
    }

    /// Bytes held: the fixed-capacity sample buffer and the counters.
    pub fn size_bytes(&self) -> usize {
        self.buffer.capacity() * std::mem::size_of::<f32>() + std::mem::size_of::<Self>()
    }

    /// Adds 16 kHz samples and appends the features of every frame that became ready to
    /// `out` (`dims` values each); returns how many. Samples after `finish` are ignored.
    /// However large the chunk, the buffer never holds more than [`Self::capacity`] samples:
    /// the chunk is taken in pieces, frames emitted between them.
    pub fn push(&mut self, fe: &FrontEnd, mut pcm: &[f32], out: &mut Vec<f32>) -> usize {
        if self.finished {
            return 0;
        }
        let cap = Self::capacity(fe);
        if self.buffer.capacity() < cap {
            self.buffer.reserve_exact(cap - self.buffer.len());
        }
        let mut n = 0;
        while !pcm.is_empty() {
            let room = cap.saturating_sub(self.buffer.len()).max(1);
            let (now, rest) = pcm.split_at(room.min(pcm.len()));
            self.buffer.extend(now.iter().copied());
            self.received += now.len() as u64;
            n += self.drain(fe, out, self.received);
            pcm = rest;
        }
        n
    }

    /// Samples the buffer holds at most: one window plus one frame hop, rounded up.
    pub fn capacity(fe: &FrontEnd) -> usize {
        fe.cfg.n_fft + 1024
    }

    /// Ends the stream: computes the remaining frames (zeros after the end) up to
    /// [`frames_for_samples`] of the total, appended to `out`; returns how many.
    pub fn finish(&mut self, fe: &FrontEnd, out: &mut Vec<f32>) -> usize {
        if self.finished {
            return 0;
        }
        self.finished = true;
        let total = frames_for_samples(self.received);
        let mut n = 0;
        while self.next_frame < total {
            n += self.emit(fe, out);
        }
        n
    }

    /// Emits frames whose window ends at or before `available`.
    fn drain(&mut self, fe: &FrontEnd, out: &mut Vec<f32>, available: u64) -> usize {
        let half = fe.cfg.n_fft as u64 / 2;
        let mut n = 0;
        while frame_centre(self.next_frame) + half <= available {
            n += self.emit(fe, out);
        }
        n
    }

    fn emit(&mut self, fe: &FrontEnd, out: &mut Vec<f32>) -> usize {
        let n_fft = fe.cfg.n_fft;
        let half = n_fft as u64 / 2;
        let centre = frame_centre(self.next_frame);
        let mut window = vec![0f32; n_fft];
        for (k, w) in window.iter_mut().enumerate() {
            let pos = centre as i64 - half as i64 + k as i64;
            if pos >= self.start as i64
                && let Some(&v) = self.buffer.get((pos - self.start as i64) as usize)
            {
                *w = v;
            }
        }
        let at = out.len();
        fe.features(&window, out);
        if let Some(lc) = &fe.cfg.level {
            let dims = fe.cfg.dims();
            let f = &mut out[at..at + dims];
            let g = lc.gain(&mut self.level, f[dims - 2]);
            for v in &mut f[..dims - 1] {
                *v += g;
            }
            f[dims - 1] *= (0.5 * g).exp();
        }
        self.next_frame += 1;
        // Drop samples no later window needs.
        let keep_from = frame_centre(self.next_frame).saturating_sub(half);
        while self.start < keep_from && !self.buffer.is_empty() {
            self.buffer.pop_front();
            self.start += 1;
        }
        1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn speechy(n: usize) -> Vec<f32> {
        (0..n)
            .map(|i| {
                ((i as f32 * 0.031).sin() * (i as f32 * 0.0007).sin()
                    + 0.1 * (i as f32 * 0.9).cos())
                    * 0.3
            })
            .collect()
    }

    #[test]
    fn frame_grid_does_not_drift() {
        assert_eq!(frame_centre(0), 0);
        assert_eq!(frame_centre(3), 1600);
        assert_eq!(frame_centre(30 * 3600), 16000 * 3600);
        assert_eq!(frame_centre(1), 533);
        assert_eq!(frame_centre(2), 1066);
    }

    #[test]
    fn frame_count_covers_every_instant_before_the_end() {
        assert_eq!(frames_for_samples(0), 0);
        assert_eq!(frames_for_samples(1), 1);
        assert_eq!(frames_for_samples(16000), 30);
        assert_eq!(frames_for_samples(16001), 31);
        assert_eq!(frames_for_samples(534), 2);
    }

    #[test]
    fn any_chunking_gives_identical_features() {
        let fe = FrontEnd::new(FrontEndConfig::default()).expect("front-end");
        let x = speechy(16000 * 2 + 123);
        let whole = fe.clip_features(&x);
        assert_eq!(
            whole.len() as u64,
            frames_for_samples(x.len() as u64) * fe.config().dims() as u64
        );
        for chunk in [1usize, 7, 333, 1601, 320, 1600] {
            let mut st = FrontEndState::default();
            let mut out = Vec::new();
            for c in x.chunks(chunk) {
                st.push(&fe, c, &mut out);
            }
            st.finish(&fe, &mut out);
            assert_eq!(out, whole, "chunk {chunk}");
            assert!(st.size_bytes() < 64 * 1024);
        }
    }

    #[test]
    fn level_normalisation_removes_a_gain_and_keeps_chunking_invariance() {
        let fe = FrontEnd::new(FrontEndConfig {
            level: Some(LevelConfig::default()),
            ..FrontEndConfig::default()
        })
        .expect("front-end");
        let x = speechy(16000 * 3);
        let quiet: Vec<f32> = x.iter().map(|v| v * 0.1).collect();
        let (a, b) = (fe.clip_features(&x), fe.clip_features(&quiet));
        let dims = fe.config().dims();
        // After the first frames the two agree (the peak follower saw the same shape), but
        // for bands so weak that the log's 1e-8 floor matters in the quiet copy.
        for (fa, fb) in a.chunks_exact(dims).zip(b.chunks_exact(dims)).skip(10) {
            for (u, v) in fa.iter().zip(fb).filter(|(u, _)| **u > -9.0) {
                assert!((u - v).abs() < 1e-3 * (1.0 + u.abs()), "{u} vs {v}");
            }
        }
        let mut st = FrontEndState::default();
        let mut out = Vec::new();
        for c in x.chunks(777) {
            st.push(&fe, c, &mut out);
        }
        st.finish(&fe, &mut out);
        assert_eq!(out, a);
        // Digital silence is lifted by at most max_gain_db and stays finite.
        let z = fe.clip_features(&vec![0.0; 16000]);
        assert!(z.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_frame_waits_exactly_for_its_lookahead() {
        let fe = FrontEnd::new(FrontEndConfig::default()).expect("front-end");
        let mut st = FrontEndState::default();
        let mut out = Vec::new();
        // Frame 0 needs samples [-256, 256): ready after 256 samples, not before.
        assert_eq!(st.push(&fe, &vec![0.1; 255], &mut out), 0);
        assert_eq!(st.push(&fe, &[0.1], &mut out), 1);
        // Frame 1 (centre 533) needs 789 samples.
        assert_eq!(st.push(&fe, &vec![0.1; 789 - 257], &mut out), 0);
        assert_eq!(st.push(&fe, &[0.1], &mut out), 1);
    }
}
