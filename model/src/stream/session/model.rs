//! [`StreamModel`]: the shared, immutable part of streaming (the [`Networks`] of a `stream`
//! configuration and the front-end plan), its latent choice and sampler noise, and the
//! whole-clip references [`StreamModel::stream_clip`] and [`StreamModel::offline`].

use super::*;

/// The shared, immutable part of streaming: the [`Networks`] of a `stream` configuration
/// and the front-end plan.
#[derive(Debug)]
pub struct StreamModel {
    pub(super) nets: Networks,
    pub(super) front_end: FrontEnd,
    /// The upper, hands, lower and face codebooks as `[codes * width]` rows, read once for
    /// [`CodeChoice::Soft`] / [`FaceChoice::Soft`] (which weight every row at every step).
    pub(super) books: [Vec<f32>; 4],
    /// The mean of the face codebook's rows `[width]`, f32 on the model's device (the centre of
    /// [`crate::generator::StreamOptions::face_spread`]).
    face_centre: Tensor,
    /// The jaw head's bias `[6]` (the centre of
    /// [`crate::generator::StreamOptions::jaw_gain`]); empty without a jaw head.
    jaw_centre: Vec<f32>,
}

impl StreamModel {
    /// Builds from one [`candle_nn::VarBuilder`] whose tensors are prefixed by the network
    /// names of [`NETWORKS`] (a `VarMap` for training, seeded weights for tests).
    pub fn from_var_builder(cfg: ModelConfig, vb: candle_nn::VarBuilder) -> Result<Self> {
        cfg.validate()?;
        if !cfg.is_stream() {
            return Err(ModelError::Config(
                "a stream model needs a generator with `stream` options".into(),
            ));
        }
        let front_end = FrontEnd::new(cfg.front_end())?;
        let nets = Networks::from_prefixed(cfg, &vb)?;
        let book = |vq: &VqVae| -> Result<Vec<f32>> {
            Ok(vq
                .quantizer()
                .codebook()
                .to_dtype(DType::F32)?
                .flatten_all()?
                .to_vec1::<f32>()?)
        };
        let face = book(&nets.face)?;
        let width = nets.face.quantizer().codebook().dim(1)?;
        let rows = face.len() / width.max(1);
        let mut face_centre = vec![0f32; width];
        for row in face.chunks_exact(width) {
            for (c, v) in face_centre.iter_mut().zip(row) {
                *c += v / rows as f32;
            }
        }
        let jaw_centre = match nets.generator.jaw_bias() {
            Some(b) => b.to_dtype(DType::F32)?.to_vec1::<f32>()?,
            None => Vec::new(),
        };
        Ok(Self {
            jaw_centre,
            books: [
                book(&nets.upper)?,
                book(&nets.hands)?,
                book(&nets.lower)?,
                face,
            ],
            face_centre: Tensor::from_vec(face_centre, width, &nets.device)?,
            nets,
            front_end,
        })
    }

    /// Loads a checkpoint strictly (every tensor used, every tensor present).
    pub fn from_weights(cfg: ModelConfig, weights: &Weights, device: &Device) -> Result<Self> {
        weights.build(DType::F32, device, |vb| {
            Self::from_var_builder(cfg, vb).map_err(|e| candle_core::Error::Msg(e.to_string()))
        })
    }

    /// Loads a checkpoint file (safetensors or PyTorch) strictly, with its configuration
    /// from the JSON sidecar beside it ([`ModelConfig::sidecar_path`]).
    pub fn from_checkpoint(path: &std::path::Path, device: &Device) -> Result<Self> {
        // A missing weights file is reported as such, not as its missing sidecar.
        if let Err(e) = std::fs::metadata(path) {
            return Err(ModelError::file(path, e));
        }
        let cfg = ModelConfig::read_sidecar(path)?;
        Self::from_weights(cfg, &Weights::from_file(path, device)?, device)
    }

    /// The configuration.
    pub fn config(&self) -> &ModelConfig {
        &self.nets.cfg
    }

    /// The generator.
    pub fn generator(&self) -> &Generator {
        &self.nets.generator
    }

    /// The front-end.
    pub fn front_end(&self) -> &FrontEnd {
        &self.front_end
    }

    /// Declared algorithmic latency: `(frames of audio look-ahead, extra samples)`. Frame `i`
    /// can be emitted once samples up to `frame_centre(i + frames) + samples` have arrived.
    pub fn latency(&self) -> (usize, usize) {
        (
            self.nets.generator.audio_lookahead(),
            self.front_end.config().lookahead_samples(),
        )
    }

    /// Output smoothing ([`crate::generator::StreamOptions::smoothing`]).
    pub fn smoothing(&self) -> f32 {
        self.nets
            .cfg
            .generator
            .stream
            .as_ref()
            .map_or(0.0, |s| s.smoothing.clamp(0.0, 0.99))
    }

    /// How body-part codes are chosen ([`CodeChoice`]).
    pub fn body_codes(&self) -> CodeChoice {
        self.nets
            .cfg
            .generator
            .stream
            .as_ref()
            .map_or_else(CodeChoice::default, |s| s.body_codes)
    }

    /// The declared look-ahead in 16 kHz samples: frame `i` is emitted once samples up to
    /// `frame_centre(i) + latency_samples()` have arrived. This is exactly the rule of
    /// [`Self::latency`] when its frames are a multiple of 3 (a whole number of samples
    /// apart at 30 fps, as for the default model's 3); otherwise it is the worst case over
    /// frames.
    pub fn latency_samples(&self) -> u64 {
        let (f, s) = self.latency();
        (f as u64 * SAMPLE_RATE).div_ceil(FPS) + s as u64
    }

    /// The declared latency in milliseconds ([`Self::latency_samples`] at 16 kHz).
    pub fn latency_ms(&self) -> f64 {
        self.latency_samples() as f64 * 1000.0 / SAMPLE_RATE as f64
    }
}

impl StreamModel {
    /// Latents `[rows * width]` of the face, upper body, hands and lower body from the
    /// generator's outputs (`[.., codes]` / `[.., width]` tensors with `rows` rows in all),
    /// chosen as the [`crate::generator::StreamOptions`] say. `noise` gives each row's
    /// sampler noise ([`SamplerNoise::at`]: `[3 * codes]`, or empty without noise); it is a
    /// function of the row's noise seed and frame index alone, so a row's latent does not
    /// depend on the batch or the chunking.
    pub(super) fn part_latents(
        &self,
        out: &crate::generator::GeneratorOutput,
        noise: &[Vec<f32>],
    ) -> Result<[Vec<f32>; 4]> {
        let opts = self.stream_options();
        let flat = |t: &Tensor| -> Result<Vec<f32>> { Ok(t.flatten_all()?.to_vec1::<f32>()?) };
        let nearest = |vq: &VqVae, rec: &Tensor| -> Result<Vec<f32>> {
            flat(
                &vq.quantizer()
                    .get_codebook_entry(&vq.quantizer().map2index(rec)?)?,
            )
        };
        let rec_face = self.spread_face(&out.rec_face, opts.face_spread)?;
        let face = match opts.face_codes {
            FaceChoice::Nearest => nearest(&self.nets.face, &rec_face)?,
            FaceChoice::Continuous => flat(&rec_face)?,
            FaceChoice::Soft => soft_latents(
                &self.books[FACE_NOISE_PART],
                &flat(&out.cls_face)?,
                noise,
                FACE_NOISE_PART,
                opts.temperature,
            ),
        };
        let body = |part: usize, vq: &VqVae, cls: &Tensor, rec: &Tensor| -> Result<Vec<f32>> {
            match opts.body_codes {
                CodeChoice::Classifier => {
                    flat(&vq.quantizer().get_codebook_entry(&cls.argmax(D::Minus1)?)?)
                }
                CodeChoice::Latent => nearest(vq, rec),
                CodeChoice::Continuous => flat(rec),
                CodeChoice::Soft => Ok(soft_latents(
                    &self.books[part],
                    &flat(cls)?,
                    noise,
                    part,
                    opts.temperature,
                )),
            }
        };
        Ok([
            face,
            body(0, &self.nets.upper, &out.cls_upper, &out.rec_upper)?,
            body(1, &self.nets.hands, &out.cls_hands, &out.rec_hands)?,
            body(2, &self.nets.lower, &out.cls_lower, &out.rec_lower)?,
        ])
    }

    /// Writes the jaw head's 6D rotations (`out.jaw`, one row of 6 per frame, widened by
    /// [`crate::generator::StreamOptions::jaw_gain`]) over the first six values (the jaw) of
    /// each decoded face row of `face` (`[rows * 106]`, the rows of `out` in order); leaves
    /// `face` as decoded for a model without a jaw head.
    pub(super) fn overwrite_jaw(
        &self,
        out: &crate::generator::GeneratorOutput,
        face: &mut [f32],
    ) -> Result<()> {
        let Some(jaw) = &out.jaw else {
            return Ok(());
        };
        let jaw = jaw.flatten_all()?.to_vec1::<f32>()?;
        let width = crate::skeleton::Part::Face.vq_dims();
        if jaw.len() / 6 != face.len() / width {
            return Err(ModelError::Input(format!(
                "jaw head rows {} differ from face rows {}",
                jaw.len() / 6,
                face.len() / width
            )));
        }
        let gain = self.stream_options().jaw_gain;
        for (row, j) in face.chunks_exact_mut(width).zip(jaw.chunks_exact(6)) {
            for ((r, &v), &c) in row[..6].iter_mut().zip(j).zip(&self.jaw_centre) {
                *r = c + gain * (v - c);
            }
        }
        Ok(())
    }

    /// `rec [.., width]` widened about the face codebook's centre by `spread`
    /// ([`crate::generator::StreamOptions::face_spread`]); itself when `spread` is 1.
    fn spread_face(&self, rec: &Tensor, spread: f32) -> Result<Tensor> {
        if spread == 1.0 {
            return Ok(rec.clone());
        }
        let centre = self.face_centre.to_dtype(rec.dtype())?;
        // c + s (z - c) = s z + (1 - s) c
        Ok(rec
            .affine(f64::from(spread), 0.0)?
            .broadcast_add(&centre.affine(f64::from(1.0 - spread), 0.0)?)?)
    }

    /// The stream options (the default configuration's for a model without them).
    pub(super) fn stream_options(&self) -> std::borrow::Cow<'_, crate::generator::StreamOptions> {
        match &self.nets.cfg.generator.stream {
            Some(o) => std::borrow::Cow::Borrowed(o),
            None => std::borrow::Cow::Owned(
                GeneratorConfig::stream_default()
                    .stream
                    .unwrap_or_else(|| unreachable!("the default is a stream config")),
            ),
        }
    }
}

/// The sampler-noise part (and [`StreamModel::books`] index) of the face: after the body's
/// upper (0), hands (1) and lower (2), so that adding it leaves the body's noise unchanged.
pub(super) const FACE_NOISE_PART: usize = 3;

/// [`CodeChoice::Soft`]: per row, `softmax((logits + noise) / temperature)` times `book`
/// (`[codes * width]`, the codebook of part `part`: 0 upper, 1 hands, 2 lower, 3 face).
/// `logits` is `[rows, codes]` row-major; `noise[row]` is `[parts * codes]` (empty or too
/// short: no noise).
pub(super) fn soft_latents(
    book: &[f32],
    logits: &[f32],
    noise: &[Vec<f32>],
    part: usize,
    temperature: f32,
) -> Vec<f32> {
    let k = logits.len() / noise.len().max(1);
    let w = book.len() / k.max(1);
    let temp = temperature.max(1e-3);
    let mut out = vec![0f32; noise.len() * w];
    let mut p = vec![0f32; k];
    for (r, n) in noise.iter().enumerate() {
        let l = &logits[r * k..(r + 1) * k];
        let n = n.get(part * k..(part + 1) * k);
        for (c, pc) in p.iter_mut().enumerate() {
            *pc = (l[c] + n.map_or(0.0, |n| n[c])) / temp;
        }
        let m = p.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0f32;
        for pc in p.iter_mut() {
            *pc = (*pc - m).exp();
            sum += *pc;
        }
        let z = &mut out[r * w..(r + 1) * w];
        for (pc, row) in p.iter().zip(book.chunks_exact(w)) {
            let a = pc / sum;
            if a > 1e-6 {
                for (zi, e) in z.iter_mut().zip(row) {
                    *zi += a * e;
                }
            }
        }
    }
    out
}

/// The sampler noise of one session ([`CodeChoice::Soft`], [`FaceChoice::Soft`]): for every
/// sampled part (the three body parts, then the face when it samples too) and code, a
/// smooth random function of the frame index with unit variance at its knots — independent
/// normal values every `noise_frames` frames (each a function of `(seed, part, code, knot)`
/// only), joined by smoothstep interpolation — times `noise`. The knot values in use are kept
/// so that each is drawn once; the result depends on nothing but the seed and the frame.
#[derive(Clone, Debug, Default)]
pub(super) struct SamplerNoise {
    /// The knot `j` whose values (and `j + 1`'s) `values` holds.
    pub(super) knot: Option<u64>,
    /// `[2][parts * codes]`: knot `j`, then knot `j + 1`.
    pub(super) values: Vec<f32>,
}

impl SamplerNoise {
    /// The noise of frame `frame` (`[parts * codes]`: 3 parts, or 4 when the face samples;
    /// empty when the model has no sampler noise).
    pub(super) fn at(&mut self, model: &StreamModel, seed: u64, frame: u64) -> Vec<f32> {
        let opts = model.stream_options();
        let face = opts.face_codes == FaceChoice::Soft;
        if (opts.body_codes != CodeChoice::Soft && !face) || opts.noise <= 0.0 {
            return Vec::new();
        }
        let codes = model.nets.cfg.generator.vae_codebook_size;
        let period = u64::from(opts.noise_frames.max(1));
        let (knot, off) = (frame / period, frame % period);
        let draw = |j: u64, out: &mut [f32]| {
            for (i, v) in out.iter_mut().enumerate() {
                let (part, code) = ((i / codes) as u64, (i % codes) as u64);
                *v = crate::rng::Rng::derive(seed, &[part + 1, code, j]).normal() as f32;
            }
        };
        let n = if face { 4 } else { 3 } * codes;
        if self.knot != Some(knot) {
            let mut values = vec![0f32; 2 * n];
            if self.knot == Some(knot.wrapping_sub(1)) && self.values.len() == 2 * n {
                values[..n].copy_from_slice(&self.values[n..]);
            } else {
                draw(knot, &mut values[..n]);
            }
            draw(knot + 1, &mut values[n..]);
            self.values = values;
            self.knot = Some(knot);
        }
        let s = off as f32 / period as f32;
        let s = s * s * (3.0 - 2.0 * s);
        let (a, b) = self.values.split_at(n);
        a.iter()
            .zip(b)
            .map(|(a, b)| opts.noise * (a + (b - a) * s))
            .collect()
    }
}

impl StreamModel {
    /// A fresh session with `cfg` over a whole clip of 16 kHz `pcm`, `words` sent first, fed
    /// in 0.1 s chunks and finished: every frame, as a live client streaming the clip gets
    /// them (with its words, unlike [`Self::offline`]).
    pub fn stream_clip(
        &self,
        cfg: SessionConfig,
        pcm: &[f32],
        words: &[Word],
    ) -> Result<Vec<Frame>> {
        let mut session = StreamSession::new(self, cfg)?;
        let mut frames = session.push_words(words)?;
        for chunk in pcm.chunks(SAMPLE_RATE as usize / 10) {
            frames.extend(session.push_pcm(chunk)?);
        }
        frames.extend(session.finish()?);
        Ok(frames)
    }

    /// The same causal model run on a whole clip at once (no state carried, every network
    /// over the full sequence): the reference a session of any chunking must equal.
    /// `pcm` is 16 kHz mono; words are PAD (no timings).
    pub fn offline(&self, pcm: &[f32], cfg: &SessionConfig) -> Result<Vec<Frame>> {
        let dev = &self.nets.device;
        let session = StreamSession::new(self, cfg.clone())?;
        let feats = self.front_end.clip_features(pcm);
        let dims = self.front_end.config().dims();
        let t = feats.len() / dims;
        if t == 0 {
            return Ok(vec![]);
        }
        let pre = self.nets.cfg.generator.pre_frames.min(t);
        let mut motion = vec![0f32; t * MOTION_DIMS];
        motion[..pre * MOTION_DIMS].copy_from_slice(&session.seed_rows[..pre * MOTION_DIMS]);
        let mut mask = vec![1f32; t * MOTION_DIMS];
        mask[..pre * MOTION_DIMS].fill(0.0);
        let audio = Tensor::from_vec(feats, (1, t, dims), dev)?;
        let words = Tensor::zeros((1, t), DType::U32, dev)?;
        let speakers = Tensor::full(cfg.speaker, (1, t), dev)?;
        let motion = Tensor::from_vec(motion, (1, t, MOTION_DIMS), dev)?;
        let mask = Tensor::from_vec(mask, (1, t, MOTION_DIMS), dev)?;
        let out = self
            .nets
            .generator
            .forward(&crate::generator::GeneratorInput {
                audio: &audio,
                words: &words,
                speakers: &speakers,
                motion: &motion,
                mask: &mask,
            })?;
        let mut cache = SamplerNoise::default();
        let noise: Vec<Vec<f32>> = (0..t as u64)
            .map(|k| cache.at(self, cfg.noise_seed, k))
            .collect();
        let [face_z, up_z, hd_z, lo_z] = self.part_latents(&out, &noise)?;
        let dec = |vq: &VqVae, z: Vec<f32>| -> Result<Vec<f32>> {
            let w = vq.quantizer().codebook().dim(1)?;
            Ok(vq
                .decode_latent(&Tensor::from_vec(z, (1, t, w), dev)?)?
                .flatten_all()?
                .to_vec1::<f32>()?)
        };
        let mut face = dec(&self.nets.face, face_z)?;
        self.overwrite_jaw(&out, &mut face)?;
        let up = dec(&self.nets.upper, up_z)?;
        let hd = dec(&self.nets.hands, hd_z)?;
        let lo = dec(&self.nets.lower, lo_z)?;
        let mut g_in = Vec::with_capacity(lo.len());
        for row in lo.chunks_exact(crate::skeleton::Part::Lower.vq_dims()) {
            global_input_row(row, &mut g_in);
        }
        let g = self
            .nets
            .global
            .forward(&Tensor::from_vec(
                g_in,
                (1, t, crate::skeleton::Part::Lower.vq_dims()),
                dev,
            )?)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let mut state = session.motion.clone();
        Ok((0..t)
            .map(|k| {
                let parts = Decoded::row([&face, &up, &hd, &lo, &g], k);
                state.frame(k as u64, &parts, cfg.intensity)
            })
            .collect())
    }
}
