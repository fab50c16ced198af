//! [`OfficialSession`]: the official windowed inference run live, as features arrive.

use super::*;

/// The official model served live: the windowed inference of [`OfficialModel::infer`] run as
/// audio arrives. Window `i` runs once its 34112 feature samples (from `31980 i`) are in;
/// a frame is emitted once the codes [`DECODE_CONTEXT`] frames past it are known and it is
/// certain to be inside the official output length. Given the same features, the frames are
/// those of `infer` (the windows, seeds and decoding are the same computation).
///
/// Declared latency: see [`OfficialSession::latency_samples`] (about 2.8 s of audio).
#[derive(Debug)]
pub struct OfficialSession<'m> {
    model: &'m OfficialModel,
    speaker: u32,
    init_trans: [f32; 3],
    seed_rows: Vec<f32>,
    /// Feature rows `[n, 3]` from sample `f_start` on.
    features: Vec<f32>,
    f_start: usize,
    samples: usize,
    next_window: usize,
    codes: Codes,
    emitted: usize,
    integrator: Integrator,
    finished: bool,
}

impl<'m> OfficialSession<'m> {
    /// Starts a stream for `speaker` from `seed`.
    pub fn new(model: &'m OfficialModel, speaker: u32, seed: &Motion) -> Result<Self> {
        let pre = model.nets.cfg.generator.pre_frames;
        if speaker as usize >= NUM_SPEAKERS {
            return Err(ModelError::Input(format!(
                "speaker id {speaker} is out of range (0..{NUM_SPEAKERS})"
            )));
        }
        seed.check_seed(pre)?;
        let init_trans = seed.origin();
        Ok(Self {
            model,
            speaker,
            init_trans,
            seed_rows: seed_motion(seed, pre),
            features: Vec::new(),
            f_start: 0,
            samples: 0,
            next_window: 0,
            codes: Codes::default(),
            emitted: 0,
            integrator: Integrator::new(init_trans),
            finished: false,
        })
    }

    /// Samples of audio past a frame's instant needed before it is emitted (worst case over
    /// the frames of a window): the next window's audio plus the decoding context.
    pub fn latency_samples(&self) -> usize {
        let g = &self.model.nets.cfg.generator;
        let (len, pre) = (g.pose_length, g.pre_frames);
        let hop = len - pre;
        // Frame f needs the codes of f + DECODE_CONTEXT, kept by window w; the earliest frame
        // that waits for window w is the one DECODE_CONTEXT before its first new code.
        (0..4)
            .map(|w: usize| {
                let first_new = if w == 0 { 0 } else { hop * w + pre };
                let frame = first_new.saturating_sub(DECODE_CONTEXT);
                let audio_end =
                    w * hop * OFFICIAL_SAMPLES_PER_FRAME + len * OFFICIAL_SAMPLES_PER_FRAME;
                audio_end.saturating_sub(frame * SAMPLE_RATE / FPS)
            })
            .max()
            .unwrap_or(0)
    }

    /// Adds official feature rows (`[n, 3]`: envelope, CTC id, normalised wave, 16 kHz) and
    /// returns the frames that became ready.
    pub fn push_features(&mut self, rows: &[f32]) -> Result<Vec<Frame>> {
        if self.finished {
            return Err(ModelError::Input("features after finish".into()));
        }
        if !rows.len().is_multiple_of(3) {
            return Err(ModelError::Input(format!(
                "{} feature values are not rows of 3",
                rows.len()
            )));
        }
        if let Some(bad) = rows.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Input(format!("feature {bad} is not finite")));
        }
        self.features.extend_from_slice(rows);
        self.samples += rows.len() / 3;
        self.run()
    }

    /// Ends the stream: runs the remaining windows (clamped audio, as the reference) and
    /// returns every remaining frame of the official output length.
    pub fn finish(&mut self) -> Result<Vec<Frame>> {
        self.finished = true;
        self.run()
    }

    /// Output frames for the samples received so far.
    fn total_frames(&self) -> usize {
        let g = &self.model.nets.cfg.generator;
        official_output_frames(
            self.samples * FPS / SAMPLE_RATE,
            g.pose_length,
            g.pre_frames,
        )
    }

    fn run(&mut self) -> Result<Vec<Frame>> {
        let g = &self.model.nets.cfg.generator;
        let hop = g.pose_length - g.pre_frames;
        let total = self.total_frames();
        let rounds = if total == 0 {
            0
        } else {
            (total - g.pre_frames) / hop
        };
        self.run_windows(rounds)?;
        self.emit(total, rounds)
    }

    /// Runs every window up to `rounds` whose audio is in (all of them once finished).
    fn run_windows(&mut self, rounds: usize) -> Result<()> {
        let model = self.model;
        let g = &model.nets.cfg.generator;
        let (len, pre) = (g.pose_length, g.pre_frames);
        let hop = len - pre;
        let dev = &model.nets.device;
        let (mask, speakers) = model.window_constants(self.speaker)?;
        let words = Tensor::zeros((1, len), DType::U32, dev)?;
        while self.next_window < rounds {
            let i = self.next_window;
            let a0 = i * hop * OFFICIAL_SAMPLES_PER_FRAME;
            let a1 = (a0 + len * OFFICIAL_SAMPLES_PER_FRAME).min(self.samples);
            if a0 + len * OFFICIAL_SAMPLES_PER_FRAME > self.samples && !self.finished {
                break;
            }
            let audio = Tensor::from_slice(
                &self.features[(a0 - self.f_start) * 3..(a1 - self.f_start) * 3],
                (1, a1 - a0, 3),
                dev,
            )?;
            let speech = model.nets.generator.encode_speech(&audio, &words)?;
            let mut motion = vec![0f32; len * MOTION_DIMS];
            motion[..pre * MOTION_DIMS].copy_from_slice(&self.seed_rows);
            let motion = Tensor::from_vec(motion, (1, len, MOTION_DIMS), dev)?;
            let out = model
                .nets
                .generator
                .forward_speech(&speech, &speakers, &motion, &mask)?;
            let [up, hd, lo, fz] = model.window_codes(&out)?;
            let keep = if i == 0 { 0 } else { pre };
            let take = |t: &Tensor| -> Result<Vec<u32>> {
                Ok(t.narrow(1, keep, len - keep)?
                    .flatten_all()?
                    .to_vec1::<u32>()?)
            };
            self.codes.up.extend(take(&up)?);
            self.codes.hd.extend(take(&hd)?);
            self.codes.lo.extend(take(&lo)?);
            self.codes.face.extend(
                fz.narrow(1, keep, len - keep)?
                    .flatten_all()?
                    .to_vec1::<f32>()?,
            );
            self.seed_rows = model.next_seed(&up, &hd, &lo, self.init_trans, pre)?;
            self.next_window += 1;
            // Audio before the next window is no longer needed.
            let drop_to = (self.next_window * hop * OFFICIAL_SAMPLES_PER_FRAME).min(self.samples);
            self.features.drain(..(drop_to - self.f_start) * 3);
            self.f_start = drop_to;
        }
        Ok(())
    }

    /// Decodes and returns the frames whose codes are known with their decoding context.
    fn emit(&mut self, total: usize, rounds: usize) -> Result<Vec<Frame>> {
        let model = self.model;
        let known = self.codes.start + self.codes.up.len();
        let all_done = self.finished && self.next_window >= rounds;
        let limit = if all_done {
            total.min(known)
        } else {
            known.saturating_sub(DECODE_CONTEXT).min(total)
        };
        if limit <= self.emitted {
            return Ok(vec![]);
        }
        let s = self
            .emitted
            .saturating_sub(DECODE_CONTEXT)
            .max(self.codes.start);
        let m = model.decode_frames(
            &self.codes,
            s,
            known,
            self.emitted,
            limit,
            &mut self.integrator,
        )?;
        let first = self.emitted;
        self.emitted = limit;
        // Codes older than the left decoding context are no longer needed.
        let keep_from = self
            .emitted
            .saturating_sub(DECODE_CONTEXT)
            .max(self.codes.start);
        let k = model.nets.cfg.generator.vae_codebook_size;
        let cut = keep_from - self.codes.start;
        self.codes.up.drain(..cut);
        self.codes.hd.drain(..cut);
        self.codes.lo.drain(..cut);
        self.codes.face.drain(..cut * k);
        self.codes.start = keep_from;
        Ok((0..m.frames)
            .map(|t| m.frame(t, (first + t) as u64))
            .collect())
    }
}
