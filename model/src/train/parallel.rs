//! Data-parallel training steps: a batch split into shards along its windows, each shard's
//! loss and gradients computed on its own thread, the gradients summed into the full batch's.
//!
//! Every loss term of both stages is a mean over the batch's windows (and over frames and
//! channels, which all windows have alike), so with `w_i = len_i / len` the full-batch loss is
//! `sum_i w_i L_i` and its gradient `sum_i w_i grad L_i`: the shards reproduce the full-batch
//! loss, terms and gradients up to the order of float sums. Nothing in either stage couples the
//! windows of a batch (no batch statistics; the quantizer's perplexity is a report, not a term).
//!
//! Each worker runs candle single-threaded (the binary sets `CANDLE_NUM_THREADS=1` and
//! `RAYON_NUM_THREADS=1`): two cores then run two independent op streams instead of
//! synchronising every element-wise op and product at candle's barrier.

use std::ops::Range;

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};
use rayon::prelude::*;

use super::batch::Batch;
use super::losses::LossTerms;

/// `n` contiguous ranges covering `0..len`, sizes differing by at most one (the first ones
/// larger); fewer when `len < n`, one when `n <= 1`.
pub fn shard_ranges(len: usize, n: usize) -> Vec<Range<usize>> {
    let n = n.clamp(1, len.max(1));
    let (base, extra) = (len / n, len % n);
    let mut start = 0;
    (0..n)
        .map(|i| {
            let size = base + usize::from(i < extra);
            let r = start..start + size;
            start += size;
            r
        })
        .collect()
}

impl Batch {
    /// Windows `range` of the batch (contiguous copies, so a shard owns its storage).
    pub fn shard(&self, range: Range<usize>) -> Result<Batch> {
        let cut = |t: &Tensor| t.narrow(0, range.start, range.len())?.contiguous();
        Ok(Batch {
            parts: [
                cut(&self.parts[0])?,
                cut(&self.parts[1])?,
                cut(&self.parts[2])?,
                cut(&self.parts[3])?,
            ],
            motion: cut(&self.motion)?,
            trans: cut(&self.trans)?,
            contacts: cut(&self.contacts)?,
            audio: cut(&self.audio)?,
            words: cut(&self.words)?,
            speakers: cut(&self.speakers)?,
        })
    }
}

/// `f(shard, range)` for every shard of [`shard_ranges`]`(batch.len(), workers)`, run as
/// tasks of rayon's global pool, in shard order (e.g. validation losses without gradients).
/// With one shard `f` sees `batch` itself.
pub fn sharded_map<T, F>(batch: &Batch, workers: usize, f: F) -> Result<Vec<T>>
where
    T: Send,
    F: Fn(&Batch, Range<usize>) -> Result<T> + Sync,
{
    let total = batch.len();
    let ranges = shard_ranges(total, workers);
    if ranges.len() == 1 {
        return Ok(vec![f(batch, 0..total)?]);
    }
    let outs: Vec<Result<T>> = ranges
        .into_par_iter()
        .map(|r| f(&batch.shard(r.clone())?, r))
        .collect();
    outs.into_iter().collect()
}

/// What one data-parallel step computed.
#[derive(Debug)]
pub struct ShardedStep {
    /// The full batch's loss (`sum_i w_i L_i`).
    pub loss: f32,
    /// `(name, weight * value)` of every term, combined over the shards as the loss is.
    pub terms: Vec<(String, f32)>,
    /// The full batch's gradient of every variable of `vars` that has one.
    pub grads: GradStore,
}

/// One shard's result before combination.
struct ShardOut {
    loss: f32,
    terms: Vec<(String, f32)>,
    grads: GradStore,
}

fn run_shard<F>(batch: &Batch, range: Range<usize>, total: usize, loss_fn: &F) -> Result<ShardOut>
where
    F: Fn(&Batch, Range<usize>) -> Result<LossTerms>,
{
    let single = range.len() == total;
    let shard = if single {
        batch.clone()
    } else {
        batch.shard(range.clone())?
    };
    let w = range.len() as f64 / total as f64;
    let terms = loss_fn(&shard, range)?;
    let loss = terms.total()?;
    // A single shard keeps the unsharded graph exactly (no scaling op).
    let scaled = if single { loss } else { (loss * w)? };
    let value = scaled.to_scalar::<f32>()?;
    let grads = if value.is_finite() {
        scaled.backward()?
    } else {
        // The caller reports the non-finite loss; no gradient is needed.
        GradStore::default()
    };
    let terms = terms
        .values()?
        .into_iter()
        .map(|(k, v)| (k, if single { v } else { (v as f64 * w) as f32 }))
        .collect();
    Ok(ShardOut {
        loss: value,
        terms,
        grads,
    })
}

/// The loss and gradients of `batch` computed on `workers` threads, each on one shard of
/// [`shard_ranges`]`(batch.len(), workers)`: `loss_fn(shard, range)` is the loss terms of the
/// shard holding windows `range` of `batch` (`range` lets it cut per-batch inputs such as a
/// mask drawn for the whole batch). With one shard this is `loss_fn(batch, 0..len)` and its
/// `backward()`, unchanged. The gradients of `vars` are summed over the shards.
pub fn sharded_step<F>(
    batch: &Batch,
    workers: usize,
    vars: &[Var],
    loss_fn: F,
) -> Result<ShardedStep>
where
    F: Fn(&Batch, Range<usize>) -> Result<LossTerms> + Sync,
{
    let total = batch.len();
    let ranges = shard_ranges(total, workers);
    // The shards are tasks of rayon's global pool (the binary sizes it to the workers): a
    // worker's own `rayon::join`s (the generator's independent branches) then run on it or are
    // stolen by an idle worker, never queued behind the other worker's.
    let outs: Vec<Result<ShardOut>> = ranges
        .into_par_iter()
        .map(|r| run_shard(batch, r, total, &loss_fn))
        .collect();
    let outs = outs.into_iter().collect::<Result<Vec<_>>>()?;
    combine(outs, vars, workers)
}

/// Sums the shards' losses, terms and gradients (the gradient sums split over `workers`
/// threads by variable).
fn combine(mut outs: Vec<ShardOut>, vars: &[Var], workers: usize) -> Result<ShardedStep> {
    if outs.len() == 1 {
        let out = outs.remove(0);
        return Ok(ShardedStep {
            loss: out.loss,
            terms: out.terms,
            grads: out.grads,
        });
    }
    let loss = outs.iter().map(|o| o.loss as f64).sum::<f64>() as f32;
    let mut terms = outs[0].terms.clone();
    for o in &outs[1..] {
        for ((_, acc), (_, v)) in terms.iter_mut().zip(&o.terms) {
            *acc = (*acc as f64 + *v as f64) as f32;
        }
    }
    let stores: Vec<&GradStore> = outs.iter().map(|o| &o.grads).collect();
    let sum_one = |v: &Var| -> Result<Option<Tensor>> {
        let mut acc: Option<Tensor> = None;
        for g in stores.iter().filter_map(|s| s.get(v.as_tensor())) {
            acc = Some(match acc {
                Some(a) => (a + g)?,
                None => g.clone(),
            });
        }
        Ok(acc)
    };
    let chunk = vars.len().div_ceil(workers.max(1)).max(1);
    let sums: Vec<Result<Vec<(usize, Tensor)>>> = vars
        .par_chunks(chunk)
        .enumerate()
        .map(|(c, vs)| {
            let mut out = Vec::with_capacity(vs.len());
            for (i, v) in vs.iter().enumerate() {
                if let Some(g) = sum_one(v)? {
                    out.push((c * chunk + i, g));
                }
            }
            Ok(out)
        })
        .collect();
    let mut grads = GradStore::default();
    for part in sums {
        for (i, g) in part? {
            grads.insert(vars[i].as_tensor(), g);
        }
    }
    Ok(ShardedStep { loss, terms, grads })
}
