//! Training maths for the `stream` model: the two stages' losses on a [`batch::Batch`], the
//! optimiser, seeded initialisation. The loop itself (epochs, checkpoints, progress) lives in
//! the `mambatalk-train` binary.
//!
//! * [`batch`]: seeded [`batch::Rng`], [`batch::Clip`] (a take with its front-end features),
//!   windows, [`batch::Batch`] assembly, the stage-2 masks and mask-ratio schedule.
//! * [`augment`]: stage-2 feature augmentation (voice warp, microphone colour, noise, gain).
//! * [`losses`]: stage-1 losses of the part VQ-VAEs and the global-motion autoencoder,
//!   stage-2 latent MSE + code NLL, the geodesic rotation distance, codebook usage.
//! * [`optim`]: Adam with saveable moments and global gradient-norm clipping.
//! * [`init`]: the reference's initialisation, drawn from a seed.
//! * [`parallel`]: data-parallel steps (batch shards on threads, gradients summed).
//! * [`speed`]: speed perturbation of a training span, audio and motion together.
//!
//! Stage 1 trains the five networks `face.`, `upper.`, `hands.`, `lower.`, `global.`
//! ([`stage1_loss`]); stage 2 trains `generator.` against codes and latents of the frozen
//! part VQ-VAEs ([`part_targets`], [`stage2_loss`]). Both build their networks from one
//! `VarMap` with the prefixes of [`crate::stream::session::NETWORKS`], so `VarMap::save` writes
//! exactly the checkpoint [`crate::stream::session::StreamModel::from_weights`] loads.

pub mod augment;
pub mod batch;
pub mod init;
pub mod losses;
pub mod optim;
pub mod parallel;
pub mod speed;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::config::ModelConfig;
use crate::generator::Generator;
use crate::skeleton::Part;
use crate::vq::{Vae, VqVae};
use batch::{Batch, Rng};
use losses::{LossTerms, PartTargets};

/// The five stage-1 networks, built under the stream checkpoint's prefixes.
#[derive(Clone, Debug)]
pub struct VqNets {
    pub face: VqVae,
    pub upper: VqVae,
    pub hands: VqVae,
    pub lower: VqVae,
    pub global: Vae,
}

impl VqNets {
    /// Builds `face.`, `upper.`, `hands.`, `lower.` and `global.` under `vb` (the same
    /// variables [`crate::stream::session::StreamModel::from_var_builder`] uses).
    pub fn new(cfg: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            face: VqVae::new(cfg.face, vb.pp("face"))?,
            upper: VqVae::new(cfg.upper, vb.pp("upper"))?,
            hands: VqVae::new(cfg.hands, vb.pp("hands"))?,
            lower: VqVae::new(cfg.lower, vb.pp("lower"))?,
            global: Vae::new(cfg.global, vb.pp("global"))?,
        })
    }

    /// The VQ-VAE of `part`.
    pub fn part(&self, part: Part) -> &VqVae {
        match part {
            Part::Face => &self.face,
            Part::Upper => &self.upper,
            Part::Hands => &self.hands,
            Part::Lower => &self.lower,
        }
    }
}

/// Stage-1 options.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stage1Options {
    /// Feed the ground-truth contacts to the global-motion autoencoder (`[57:61]` of its
    /// input). The reference trains it with zeros there but feeds decoded contacts at test
    /// time (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:aelower_trainer.py#L98-L100 against
    /// mambatalk_trainer.py#L560-L563); the stream model feeds decoded contacts, so training with
    /// contacts matches inference. False reproduces the reference.
    pub global_contacts: bool,
}

impl Default for Stage1Options {
    fn default() -> Self {
        Self {
            global_contacts: true,
        }
    }
}

/// What a stage-1 step computes.
#[derive(Clone, Debug)]
pub struct Stage1Output {
    /// Terms `face.geo`, ..., `global.pos` (weighted sum = the loss).
    pub terms: LossTerms,
    /// Code indices of each part (order of [`Part::ALL`]), `[B * T]` u32.
    pub codes: [Tensor; 4],
    /// Per-batch perplexity of each part's codes.
    pub perplexity: [f32; 4],
}

/// The global-motion autoencoder's input from the lower part vector `[B, T, 61]`: leg 6D,
/// zero translation, contacts (or zeros, see [`Stage1Options::global_contacts`]).
pub fn global_input(lower: &Tensor, contacts: bool) -> Result<Tensor> {
    let (b, t, _) = lower.dims3()?;
    let zeros = Tensor::zeros((b, t, 3), lower.dtype(), lower.device())?;
    let c = if contacts {
        lower.narrow(2, 57, 4)?
    } else {
        Tensor::zeros((b, t, 4), lower.dtype(), lower.device())?
    };
    Tensor::cat(&[&lower.narrow(2, 0, 54)?, &zeros, &c], 2)
}

/// The stage-1 loss of all five networks on one batch (see [`losses`] for the terms).
pub fn stage1_loss(nets: &VqNets, batch: &Batch, opts: &Stage1Options) -> Result<Stage1Output> {
    let mut terms = LossTerms::default();
    let mut codes = Vec::with_capacity(4);
    let mut perplexity = [0f32; 4];
    for (k, part) in Part::ALL.iter().enumerate() {
        let vq = nets.part(*part);
        let gt = batch.part(*part);
        let z = vq.encode(gt)?;
        let q = vq.quantizer().forward(&z)?;
        let rec = vq.decode_latent(&q.z_q)?;
        terms.extend_scaled(
            part.name(),
            1.0,
            losses::part_vq_loss(*part, &rec, gt, &q.embedding_loss)?,
        );
        codes.push(q.indices);
        perplexity[k] = q.perplexity.to_scalar::<f32>()?;
    }
    let g_out = nets.global.forward(&global_input(
        batch.part(Part::Lower),
        opts.global_contacts,
    )?)?;
    terms.extend_scaled(
        "global",
        1.0,
        losses::global_vae_loss(&g_out, &batch.trans, &batch.contacts)?,
    );
    let codes: [Tensor; 4] = codes
        .try_into()
        .map_err(|_| candle_core::Error::Msg("four parts".into()))?;
    Ok(Stage1Output {
        terms,
        codes,
        perplexity,
    })
}

/// Stage-2 targets from the frozen part VQ-VAEs: per part (order of [`Part::ALL`]) the
/// codes of the ground truth (`map2index`) and their codebook vectors (`map2latent`),
/// detached from every variable.
pub fn part_targets(nets: &VqNets, batch: &Batch) -> Result<[PartTargets; 4]> {
    let t = |p: Part| -> Result<PartTargets> {
        let vq = nets.part(p);
        let index = vq.map2index(&batch.part(p).detach())?;
        let latent = vq.quantizer().get_codebook_entry(&index)?.detach();
        Ok(PartTargets { index, latent })
    };
    Ok([
        t(Part::Face)?,
        t(Part::Upper)?,
        t(Part::Hands)?,
        t(Part::Lower)?,
    ])
}

/// Stage-2 options (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:mambatalk_trainer.py#L189-L268, `_g_training`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stage2Options {
    /// Weight of each part's latent MSE (3).
    pub latent_weight: f64,
    /// NLL weights of the seeded pass, face / upper / hands / lower (`[0, 1, 1, 1]`).
    pub seeded_cls: [f64; 4],
    /// NLL weights of a masked pass (`[1, 1, 1, 1]`: unweighted, face included).
    pub masked_cls: [f64; 4],
    /// Weight of the masked pass. The reference runs it twice (passes 2 and 3 differ only
    /// by dropout, which this model does not have), so by default it is computed once and
    /// counted twice: the same value and gradient.
    pub masked_passes: f64,
    /// Probability that one element of the motion input is replaced by the learnable query
    /// in the masked pass ([`batch::mask_ratio`]).
    pub mask_ratio: f64,
    /// Weight of the jaw head's term in the seeded pass (not in the reference; 0 = off):
    /// [`losses::jaw_loss`] of the head's 6D jaw against the ground truth's. Needs a
    /// generator with a jaw head ([`crate::generator::StreamOptions::jaw_head`]).
    pub jaw_weight: f64,
}

impl Default for Stage2Options {
    fn default() -> Self {
        Self {
            latent_weight: 3.0,
            seeded_cls: [0.0, 1.0, 1.0, 1.0],
            masked_cls: [1.0; 4],
            masked_passes: 2.0,
            mask_ratio: 0.05,
            jaw_weight: 0.0,
        }
    }
}

/// The stage-2 loss of one batch: the seeded pass (motion visible on the first `pre_frames`
/// frames only) and the masked pass (each motion element hidden with probability
/// `opts.mask_ratio`, drawn from `rng`). Both share one speech encoding. Words are the
/// batch's (PAD without transcripts).
pub fn stage2_loss(
    generator: &Generator,
    targets: &[PartTargets; 4],
    batch: &Batch,
    opts: &Stage2Options,
    rng: &mut Rng,
) -> Result<LossTerms> {
    let mask = stage2_mask(
        batch.len(),
        batch.frames(),
        opts,
        rng,
        batch.motion.device(),
    )?;
    stage2_loss_masked(generator, targets, batch, opts, mask.as_ref())
}

/// The masked pass's mask of a `[b, t]` batch drawn from `rng` as [`stage2_loss`] draws it
/// (`None`, drawing nothing, when the options have no masked pass).
pub fn stage2_mask(
    b: usize,
    t: usize,
    opts: &Stage2Options,
    rng: &mut Rng,
    dev: &candle_core::Device,
) -> Result<Option<Tensor>> {
    if opts.masked_passes > 0.0 {
        Ok(Some(batch::random_mask(b, t, opts.mask_ratio, rng, dev)?))
    } else {
        Ok(None)
    }
}

/// [`stage2_loss`] with the masked pass's mask given (`[b, t, 337]`, e.g. a shard's rows of
/// [`stage2_mask`] of the whole batch; required when `opts.masked_passes > 0`).
pub fn stage2_loss_masked(
    generator: &Generator,
    targets: &[PartTargets; 4],
    batch: &Batch,
    opts: &Stage2Options,
    mask: Option<&Tensor>,
) -> Result<LossTerms> {
    let (b, t) = (batch.len(), batch.frames());
    let dev = batch.motion.device();
    let pre = generator.config().pre_frames;
    let speech = generator.encode_speech(&batch.audio, &batch.words)?;
    let mut terms = LossTerms::default();
    let seeded = generator.forward_speech(
        &speech,
        &batch.speakers,
        &batch.motion,
        &batch::seed_mask(b, t, pre, dev)?,
    )?;
    terms.extend_scaled(
        "seeded",
        1.0,
        losses::generator_pass(&seeded, targets, opts.latent_weight, opts.seeded_cls)?,
    );
    if opts.jaw_weight > 0.0 {
        let Some(jaw) = &seeded.jaw else {
            candle_core::bail!("a jaw term for a generator without a jaw head");
        };
        terms.push(
            "seeded.jaw",
            opts.jaw_weight,
            losses::jaw_loss(jaw, batch.part(Part::Face))?,
        );
    }
    if opts.masked_passes > 0.0 {
        let Some(mask) = mask else {
            candle_core::bail!("a stage-2 masked pass without its mask");
        };
        let masked = generator.forward_speech(&speech, &batch.speakers, &batch.motion, mask)?;
        terms.extend_scaled(
            "masked",
            opts.masked_passes,
            losses::generator_pass(&masked, targets, opts.latent_weight, opts.masked_cls)?,
        );
    }
    Ok(terms)
}

/// Dead-code revival (not in the reference, which has none): the codes of `codebook`
/// `[K, W]` that `usage` never saw are replaced by encoder outputs drawn at random (with
/// `rng`) from `z` `[N, W]`. Returns the new codebook and how many codes were replaced.
pub fn revive_codes(
    codebook: &Tensor,
    usage: &losses::CodebookUsage,
    z: &Tensor,
    rng: &mut Rng,
) -> Result<(Tensor, usize)> {
    let (k, w) = codebook.dims2()?;
    let n = z.dim(0)?;
    if n == 0 || usage.counts.len() != k {
        return Ok((codebook.clone(), 0));
    }
    let mut rows = codebook
        .detach()
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let zs = z
        .detach()
        .to_dtype(candle_core::DType::F32)?
        .flatten_all()?
        .to_vec1::<f32>()?;
    let mut revived = 0;
    for (code, &count) in usage.counts.iter().enumerate() {
        if count == 0 {
            let r = rng.below(n);
            rows[code * w..(code + 1) * w].copy_from_slice(&zs[r * w..(r + 1) * w]);
            revived += 1;
        }
    }
    Ok((
        Tensor::from_vec(rows, (k, w), codebook.device())?.to_dtype(codebook.dtype())?,
        revived,
    ))
}

/// A reduced `stream` model of the default block structure: generator width `hidden`
/// (audio features too, motion features half of it), codebooks of `codebook` codes of
/// `codebook` dims. For tests and quick experiments.
pub fn small_stream_config(hidden: usize, codebook: usize) -> ModelConfig {
    let mut cfg = ModelConfig::default_stream();
    let g = &mut cfg.generator;
    g.hidden_size = hidden;
    g.audio_f = hidden;
    g.motion_f = (hidden / 2).max(1);
    g.vae_codebook_size = codebook;
    g.word_dims = 16;
    for vq in [
        &mut cfg.face,
        &mut cfg.upper,
        &mut cfg.hands,
        &mut cfg.lower,
    ] {
        vq.width = codebook;
        vq.codebook = codebook;
    }
    cfg.global.width = codebook;
    cfg
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    use super::*;
    use crate::stream::session::StreamModel;

    fn values(varmap: &VarMap) -> Vec<(String, Vec<f32>)> {
        let data = varmap.data().lock().unwrap();
        let mut v: Vec<(String, Vec<f32>)> = data
            .iter()
            .map(|(k, t)| {
                (
                    k.clone(),
                    t.as_tensor()
                        .flatten_all()
                        .unwrap()
                        .to_vec1::<f32>()
                        .unwrap(),
                )
            })
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Every variable of a stream model has a rule, and the same seed gives the same values
    /// whatever candle drew on creation.
    #[test]
    fn seeded_init_covers_every_variable_and_is_deterministic() {
        let dev = Device::Cpu;
        let cfg = small_stream_config(32, 16);
        let maps: Vec<VarMap> = (0..2)
            .map(|_| {
                let vm = VarMap::new();
                StreamModel::from_var_builder(
                    cfg.clone(),
                    VarBuilder::from_varmap(&vm, DType::F32, &dev),
                )
                .unwrap();
                let n = init::init_var_map(&vm, 5, |_| true).unwrap();
                assert_eq!(n, vm.all_vars().len());
                vm
            })
            .collect();
        let (a, b) = (values(&maps[0]), values(&maps[1]));
        assert_eq!(a, b);
        let get = |name: &str| {
            a.iter()
                .find(|(k, _)| k == name)
                .map(|(_, v)| v.clone())
                .unwrap_or_else(|| panic!("{name}"))
        };
        let a_log = get("generator.local_scan.face_scan.layers.0.mixer.A_log");
        assert!((a_log[1] - 2f32.ln()).abs() < 1e-6 && a_log[0] == 0.0);
        assert!(
            get("generator.local_scan.upper_scan.layers.0.mixer.in_proj.weight")
                .iter()
                .any(|&x| x != 0.0)
        );
        assert!(get("face.encoder.main.0.bias").iter().all(|&x| x == 0.0));
        assert!(
            get("generator.global_scan.out.bias")
                .iter()
                .any(|&x| x != 0.0)
        );
        assert!(
            get("generator.global_scan.body_scan.out.bias")
                .iter()
                .all(|&x| x == 0.0)
        );
        let other = VarMap::new();
        StreamModel::from_var_builder(cfg, VarBuilder::from_varmap(&other, DType::F32, &dev))
            .unwrap();
        init::init_var_map(&other, 6, |_| true).unwrap();
        assert_ne!(values(&other), a);
    }
}
