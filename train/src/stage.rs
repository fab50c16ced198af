//! One training stage: the step loop (batches, word dropout, augmentation, loss, clipping,
//! Adam), validation, stage-1 codebook revival, history lines and checkpoints.

use std::io::Write;
use std::time::Instant;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use candle_nn::VarMap;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use mambatalk_model::config::ModelConfig;
use mambatalk_model::skeleton::Part;
use mambatalk_model::train::batch::{Batch, Rng, WindowRef, mask_ratio};
use mambatalk_model::train::losses::CodebookUsage;
use mambatalk_model::train::optim::{Adam, AdamConfig, clip_grad_norm};
use mambatalk_model::train::parallel::{sharded_map, sharded_step};
use mambatalk_model::train::{
    Stage1Options, Stage2Options, part_targets, revive_codes, stage1_loss, stage2_loss_masked,
    stage2_mask,
};
use rayon::prelude::*;

use crate::args::Args;
use crate::checkpoint::{
    HISTORY_FILE, Nets, OPTIMIZER_FILE, State, save_checkpoint, stage_vars, truncate_history,
};
use crate::data::{Data, augment_audio, drop_words};
use crate::summary::{StageSummary, Usage};
use crate::{RNG_MASK, RNG_ORDER, RNG_REVIVE, RNG_VAL_MASK, RNG_WORDS};

/// Everything one stage needs.
pub(crate) struct Ctx<'a> {
    pub(crate) args: &'a Args,
    pub(crate) cfg: &'a ModelConfig,
    pub(crate) dev: &'a Device,
    pub(crate) data: &'a Data,
    pub(crate) window: usize,
    pub(crate) stride: usize,
    pub(crate) pad: Vec<f32>,
    pub(crate) lookahead: usize,
    /// Data-parallel shards per training step (`--workers`).
    pub(crate) workers: usize,
    pub(crate) log: &'a dyn Fn(String),
}

impl Ctx<'_> {
    fn batch(&self, windows: &[WindowRef], length: usize) -> Result<Batch> {
        Ok(Batch::new(
            &self.data.clips,
            windows,
            length,
            self.lookahead,
            &self.pad,
            self.dev,
        )?)
    }

    fn steps_per_epoch(&self) -> usize {
        (self.data.train.len() / self.args.batch.max(1)).max(1)
    }

    fn batch_size(&self) -> usize {
        self.args.batch.clamp(1, self.data.train.len())
    }

    fn total_steps(&self) -> usize {
        let by_epochs = self.args.epochs * self.steps_per_epoch();
        self.args.max_steps.map_or(by_epochs, |m| m.min(by_epochs))
    }

    /// The windows of `step`: epoch `step / spe`'s seeded permutation, chunk `step % spe`.
    fn step_windows(
        &self,
        stage: u8,
        step: usize,
        perm: &mut Option<(usize, Vec<usize>)>,
    ) -> Vec<WindowRef> {
        let spe = self.steps_per_epoch();
        let (epoch, k) = (step / spe, step % spe);
        if perm.as_ref().is_none_or(|(e, _)| *e != epoch) {
            let mut p: Vec<usize> = (0..self.data.train.len()).collect();
            Rng::derive(self.args.seed, &[stage as u64, RNG_ORDER, epoch as u64]).shuffle(&mut p);
            *perm = Some((epoch, p));
        }
        let b = self.batch_size();
        let p = perm.as_ref().map(|(_, p)| p.as_slice()).unwrap_or_default();
        p[k * b..(k + 1) * b]
            .iter()
            .map(|&i| self.data.train[i])
            .collect()
    }
}

pub(crate) fn stage2_options(ctx: &Ctx, epoch: usize) -> Stage2Options {
    let defaults = Stage2Options::default();
    let mut seeded_cls = defaults.seeded_cls;
    seeded_cls[0] = ctx.args.face_nll;
    Stage2Options {
        mask_ratio: mask_ratio(epoch, ctx.args.mask_epochs),
        masked_passes: ctx.args.masked_weight,
        seeded_cls,
        jaw_weight: ctx.args.jaw_weight,
        ..defaults
    }
}

/// Stage 1, epoch end: codes no frame of a seeded sample of training windows chose are reset
/// to encoder outputs of that sample ([`revive_codes`]). Depends only on the weights, the
/// seed and the epoch, so resumed runs revive identically. Returns the codes reset per part.
/// The four parts are encoded in parallel; the draws stay in part order.
pub(crate) fn revive(ctx: &Ctx, nets: &Nets, varmap: &VarMap, epoch: usize) -> Result<[usize; 4]> {
    let mut rng = Rng::derive(ctx.args.seed, &[1, RNG_REVIVE, epoch as u64]);
    let mut order: Vec<usize> = (0..ctx.data.train.len()).collect();
    rng.shuffle(&mut order);
    let windows: Vec<WindowRef> = order
        .iter()
        .take(2 * ctx.batch_size())
        .map(|&i| ctx.data.train[i])
        .collect();
    let batch = ctx.batch(&windows, ctx.window)?;
    let encoded: Vec<candle_core::Result<(candle_core::Tensor, CodebookUsage)>> = Part::ALL
        .par_iter()
        .map(|part| {
            let vq = nets.vq.part(*part);
            let z = vq.encode(batch.part(*part))?.detach();
            let mut usage = CodebookUsage::new(vq.quantizer().codebook().dim(0)?);
            usage.add(&vq.quantizer().map2index(&z)?)?;
            Ok((z, usage))
        })
        .collect();
    let mut counts = [0usize; 4];
    for (k, (part, enc)) in Part::ALL.iter().zip(encoded).enumerate() {
        let (z, usage) = enc?;
        let vq = nets.vq.part(*part);
        let (b, t, w) = z.dims3()?;
        let (codebook, n) = revive_codes(
            vq.quantizer().codebook(),
            &usage,
            &z.reshape((b * t, w))?,
            &mut rng,
        )?;
        if n > 0 {
            let name = format!("{}.quantizer.embedding.weight", part.name());
            let data = varmap
                .data()
                .lock()
                .map_err(|_| anyhow::anyhow!("poisoned var map"))?;
            data.get(&name)
                .with_context(|| format!("no variable {name}"))?
                .set(&codebook)?;
        }
        counts[k] = n;
    }
    Ok(counts)
}

/// Mean loss over the validation windows (and stage-1 code usage).
pub(crate) fn validate(
    ctx: &Ctx,
    nets: &Nets,
    stage: u8,
    epoch: usize,
) -> Result<Option<(f64, Vec<Usage>)>> {
    if ctx.data.val.is_empty() {
        return Ok(None);
    }
    let mut usage: [CodebookUsage; 4] =
        std::array::from_fn(|_| CodebookUsage::new(ctx.cfg.generator.vae_codebook_size));
    let (mut sum, mut n) = (0f64, 0usize);
    for (i, chunk) in ctx.data.val.chunks(ctx.args.batch.max(1)).enumerate() {
        let batch = ctx.batch(chunk, ctx.data.val_len)?;
        let mut rng = Rng::derive(ctx.args.seed, &[stage as u64, RNG_VAL_MASK, i as u64]);
        // The chunk's mask is drawn whole (as unsharded), then cut per shard.
        let opts2 = stage2_options(ctx, epoch);
        let mask = if stage == 2 {
            stage2_mask(batch.len(), batch.frames(), &opts2, &mut rng, ctx.dev)?
        } else {
            None
        };
        let shards = sharded_map(&batch, ctx.workers, |shard, range| {
            let (terms, codes) = shard_loss(nets, stage, shard, &range, mask.as_ref(), &opts2)?;
            Ok((terms.total()?.to_scalar::<f32>()?, range.len(), codes))
        })?;
        for (loss, len, codes) in shards {
            sum += loss as f64 * len as f64;
            if let Some(codes) = codes {
                for (u, c) in usage.iter_mut().zip(&codes) {
                    u.add(c)?;
                }
            }
        }
        n += chunk.len();
    }
    let usage = if stage == 1 {
        Part::ALL
            .iter()
            .zip(&usage)
            .map(|(p, u)| Usage {
                part: p.name(),
                used: u.used(),
                dead: u.dead(),
                perplexity: u.perplexity(),
            })
            .collect()
    } else {
        vec![]
    };
    Ok(Some((sum / n.max(1) as f64, usage)))
}

/// What one stage invocation has recorded so far.
#[derive(Default)]
struct Record {
    losses: Vec<f32>,
    val_losses: Vec<(usize, f64)>,
    usage: Vec<Usage>,
    /// Sum and count of the training losses of the current epoch.
    epoch_loss: (f64, usize),
    validated: bool,
}

impl Record {
    fn into_summary(
        self,
        stage: u8,
        steps: std::ops::Range<usize>,
        steps_per_epoch: usize,
        t0: Instant,
    ) -> StageSummary {
        StageSummary {
            stage,
            start_step: steps.start,
            end_step: steps.end,
            steps_per_epoch,
            losses: self.losses,
            val_losses: self.val_losses,
            usage: self.usage,
            seconds: t0.elapsed().as_secs_f64(),
        }
    }

    /// Records a step's loss and writes its history line.
    fn step(
        &mut self,
        hist: &mut std::fs::File,
        (stage, step, epoch): (u8, usize, usize),
        loss: f32,
        grad_norm: f64,
        terms: serde_json::Map<String, serde_json::Value>,
    ) -> Result<()> {
        self.losses.push(loss);
        self.epoch_loss = (self.epoch_loss.0 + loss as f64, self.epoch_loss.1 + 1);
        writeln!(
            hist,
            "{}",
            serde_json::json!({ "stage": stage, "step": step, "epoch": epoch, "loss": loss, "grad_norm": grad_norm, "terms": terms })
        )?;
        Ok(())
    }
}

/// The stage's Adam over its variables, with the moments of a resumed run restored.
fn optimiser(
    ctx: &Ctx,
    stage: u8,
    varmap: &VarMap,
    lr: f64,
    resume: Option<&State>,
) -> Result<Adam> {
    let mut adam = Adam::from_var_map(
        varmap,
        |n| stage_vars(stage, n),
        AdamConfig {
            lr,
            ..Default::default()
        },
    )?;
    let start = resume.map_or(0, |s| s.step);
    if resume.is_some() {
        adam.load(ctx.args.out.join(OPTIMIZER_FILE))
            .context("restoring the optimiser")?;
        if adam.steps() as usize != start {
            bail!(
                "the optimiser has {} steps, the state {start}",
                adam.steps()
            );
        }
    }
    Ok(adam)
}

/// The progress bar of `steps` steps (hidden with `--quiet`).
fn progress_bar(quiet: bool, stage: u8, steps: usize) -> Result<ProgressBar> {
    let pb = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::with_draw_target(Some(steps as u64), ProgressDrawTarget::stderr())
    };
    pb.set_style(
        ProgressStyle::with_template("{prefix} [{bar:30}] {pos}/{len} {msg} (ETA {eta})")
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .progress_chars("=> "),
    );
    pb.set_prefix(format!("stage {stage}"));
    Ok(pb)
}

/// The loss terms of the shard `shard` (rows `range` of its batch) of a training step or a
/// validation chunk, with stage 1's chosen codes (`[B * T]` per part); `mask` is the stage-2
/// mask drawn for the whole batch.
fn shard_loss(
    nets: &Nets,
    stage: u8,
    shard: &Batch,
    range: &std::ops::Range<usize>,
    mask: Option<&candle_core::Tensor>,
    opts2: &Stage2Options,
) -> candle_core::Result<(
    mambatalk_model::train::losses::LossTerms,
    Option<[candle_core::Tensor; 4]>,
)> {
    if stage == 1 {
        let out = stage1_loss(&nets.vq, shard, &Stage1Options::default())?;
        return Ok((out.terms, Some(out.codes)));
    }
    let targets = part_targets(&nets.vq, shard)?;
    let mask = cut_mask(mask, range)?;
    let terms = stage2_loss_masked(
        nets.model.generator(),
        &targets,
        shard,
        opts2,
        mask.as_ref(),
    )?;
    Ok((terms, None))
}

/// Rows `range` of a mask drawn for a whole batch (itself when the range is the batch).
fn cut_mask(
    mask: Option<&candle_core::Tensor>,
    range: &std::ops::Range<usize>,
) -> candle_core::Result<Option<candle_core::Tensor>> {
    match mask {
        Some(m) if range.len() == m.dim(0)? => Ok(Some(m.clone())),
        Some(m) => Ok(Some(m.narrow(0, range.start, range.len())?.contiguous()?)),
        None => Ok(None),
    }
}

/// One optimiser step: the step's batch (with word dropout and augmentation in stage 2), its
/// loss, gradients clipped in stage 2, Adam. Returns the loss, the gradient norm before
/// clipping and the loss terms.
fn train_step(
    ctx: &Ctx,
    nets: &Nets,
    stage: u8,
    step: usize,
    perm: &mut Option<(usize, Vec<usize>)>,
    adam: &mut Adam,
    vars: &[candle_core::Var],
) -> Result<(f32, f64, serde_json::Map<String, serde_json::Value>)> {
    let args = ctx.args;
    let epoch = step / ctx.steps_per_epoch();
    let windows = ctx.step_windows(stage, step, perm);
    let mut batch = ctx.batch(&windows, ctx.window)?;
    if stage == 2 && args.words {
        let mut wr = Rng::derive(args.seed, &[stage as u64, RNG_WORDS, step as u64]);
        batch.words = drop_words(&batch.words, args.word_unk, args.word_none, &mut wr)?;
    }
    if stage == 2 && args.augment > 0.0 {
        batch.audio = augment_audio(&batch.audio, args, ctx.cfg, step)?;
    }
    let mut rng = Rng::derive(args.seed, &[stage as u64, RNG_MASK, step as u64]);
    let opts2 = stage2_options(ctx, epoch);
    // The masked pass's mask is drawn for the whole batch (as unsharded), then cut per shard.
    let mask = if stage == 2 {
        stage2_mask(batch.len(), batch.frames(), &opts2, &mut rng, ctx.dev)?
    } else {
        None
    };
    let out = sharded_step(&batch, ctx.workers, vars, |shard, range| {
        Ok(shard_loss(nets, stage, shard, &range, mask.as_ref(), &opts2)?.0)
    })?;
    let loss_value = out.loss;
    if !loss_value.is_finite() {
        bail!("stage {stage} step {step}: the loss is {loss_value}");
    }
    let mut grads = out.grads;
    let clip = if stage == 2 { args.clip } else { 0.0 };
    let grad_norm = clip_grad_norm(
        &mut grads,
        vars.iter(),
        if clip > 0.0 { clip } else { f64::INFINITY },
    )?;
    adam.step(&grads)?;
    let terms_json = out
        .terms
        .into_iter()
        .map(|(k, v)| (k, serde_json::json!(v)))
        .collect();
    Ok((loss_value, grad_norm, terms_json))
}

/// `--save-every`: the weights after `steps` steps as `OUT/steps/step_<steps>.safetensors`.
fn save_step(ctx: &Ctx, varmap: &VarMap, steps: usize) -> Result<()> {
    let dir = ctx.args.out.join("steps");
    std::fs::create_dir_all(&dir)?;
    let path = dir.join(format!("step_{steps}.safetensors"));
    varmap.save(&path)?;
    std::fs::write(
        ModelConfig::sidecar_path(&path),
        serde_json::to_string_pretty(ctx.cfg)?,
    )?;
    Ok(())
}

/// End of an epoch (or of the run) after `step`: stage-1 codebook revival, validation, the
/// log line, the history's validation line and the checkpoint.
#[allow(clippy::too_many_arguments)]
fn epoch_end(
    ctx: &Ctx,
    stage: u8,
    step: usize,
    (varmap, nets, adam): (&VarMap, &Nets, &Adam),
    hist: &mut std::fs::File,
    state: &mut State,
    record: &mut Record,
    say: &dyn Fn(String),
) -> Result<()> {
    let args = ctx.args;
    let epoch = step / ctx.steps_per_epoch();
    let full_epoch = (step + 1).is_multiple_of(ctx.steps_per_epoch());
    let (sum, n) = record.epoch_loss;
    let mut line = format!(
        "stage {stage} epoch {} step {}: train {:.4}",
        epoch + 1,
        step + 1,
        sum / n.max(1) as f64
    );
    if stage == 1 && full_epoch && !args.no_revive_codes {
        let n = revive(ctx, nets, varmap, epoch)?;
        line.push_str(&format!(", revived codes {n:?}"));
    }
    if let Some((val, u)) = validate(ctx, nets, stage, epoch)? {
        line.push_str(&format!(", validation {val:.4}"));
        for x in &u {
            line.push_str(&format!(
                ", {} {}/{} codes (ppl {:.1})",
                x.part,
                x.used,
                x.used + x.dead,
                x.perplexity
            ));
        }
        record.val_losses.push((step + 1, val));
        writeln!(
            hist,
            "{}",
            serde_json::json!({ "stage": stage, "step": step, "epoch": epoch, "val_loss": val })
        )?;
        state.val_loss = Some(val);
        record.usage = u;
    }
    say(line);
    record.epoch_loss = (0.0, 0);
    save_checkpoint(&args.out, varmap, ctx.cfg, adam, state)?;
    record.validated = true;
    Ok(())
}

/// The history file with the lines of this stage from `start` on removed (a resumed run
/// writes them again), open for appending.
fn open_history(out: &std::path::Path, stage: u8, start: usize) -> Result<std::fs::File> {
    let history = out.join(HISTORY_FILE);
    truncate_history(&history, stage, start)?;
    Ok(std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&history)?)
}

/// `state.json` of a stage at step `start`.
fn start_state(ctx: &Ctx, stage: u8, start: usize, resume: Option<&State>) -> State {
    State {
        stage,
        step: start,
        epoch: start / ctx.steps_per_epoch(),
        seed: ctx.args.seed,
        batch: ctx.args.batch,
        window: ctx.window,
        stride: ctx.stride,
        val_loss: resume.and_then(|s| s.val_loss),
    }
}

/// Runs one stage from `start` (a resumed state of this stage, or a fresh start).
pub(crate) fn run_stage(
    ctx: &Ctx,
    stage: u8,
    varmap: &VarMap,
    nets: &Nets,
    resume: Option<&State>,
) -> Result<StageSummary> {
    let args = ctx.args;
    let lr = args.lr.unwrap_or(if stage == 1 { 1.5e-4 } else { 2.5e-4 });
    let mut adam = optimiser(ctx, stage, varmap, lr, resume)?;
    let start = resume.map_or(0, |s| s.step);
    let mut hist = open_history(&args.out, stage, start)?;
    let spe = ctx.steps_per_epoch();
    let total = ctx.total_steps();
    let vars: Vec<candle_core::Var> = adam.vars().map(|(_, v)| v.clone()).collect();
    let pb = progress_bar(args.quiet, stage, total - start.min(total))?;
    let say = |s: String| pb.suspend(|| (ctx.log)(s));
    say(format!(
        "stage {stage}: {} windows, {spe} steps per epoch, steps {start}..{total}, lr {lr:e}",
        ctx.data.train.len()
    ));
    let t0 = Instant::now();
    let mut record = Record::default();
    let mut perm = None;
    let mut state = start_state(ctx, stage, start, resume);
    if stage == 1 && !args.no_revive_codes && start == 0 && total > 0 {
        // Codebooks start on encoder outputs: random codes far from the data never win.
        let n = revive(ctx, nets, varmap, usize::MAX)?;
        say(format!(
            "stage 1: codebooks started on encoder outputs ({n:?} codes replaced)"
        ));
    }
    for step in start..total {
        let epoch = step / spe;
        adam.set_lr(if args.lr_decay_epoch.is_some_and(|d| epoch >= d) {
            lr * 0.1
        } else {
            lr
        });
        let (loss_value, grad_norm, terms) =
            train_step(ctx, nets, stage, step, &mut perm, &mut adam, &vars)?;
        record.step(
            &mut hist,
            (stage, step, epoch),
            loss_value,
            grad_norm,
            terms,
        )?;
        pb.inc(1);
        pb.set_message(format!("epoch {} loss {loss_value:.4}", epoch + 1));
        state.step = step + 1;
        state.epoch = (step + 1) / spe;
        if args
            .save_every
            .is_some_and(|k| k > 0 && (step + 1).is_multiple_of(k))
        {
            save_step(ctx, varmap, step + 1)?;
        }
        if (step + 1).is_multiple_of(spe) || step + 1 == total {
            let nets_adam = (varmap, nets, &adam);
            epoch_end(
                ctx,
                stage,
                step,
                nets_adam,
                &mut hist,
                &mut state,
                &mut record,
                &say,
            )?;
        }
    }
    hist.flush()?;
    pb.finish_and_clear();
    if !record.validated && start >= total {
        say(format!("stage {stage}: already at step {start} of {total}"));
    }
    Ok(record.into_summary(stage, start..total.max(start), spe, t0))
}
