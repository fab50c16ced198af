//! Training data: takes loaded into clips with their front-end features, the split into
//! training, validation and test spans, windows, the word vocabulary, and the per-step word
//! dropout and feature augmentation.

use std::ops::Range;

use anyhow::{Context, Result, bail};
use candle_core::Tensor;
use mambatalk_model::config::ModelConfig;
use mambatalk_model::data::beat2::{Beat2, LoadOptions, Split};
use mambatalk_model::stream::frontend::FrontEnd;
use mambatalk_model::train::batch::{Clip, Rng, WindowRef, window_starts};

use crate::RNG_AUGMENT;
use crate::args::Args;

/// Training data: clips and windows.
pub(crate) struct Data {
    pub(crate) clips: Vec<Clip>,
    pub(crate) train: Vec<WindowRef>,
    pub(crate) val: Vec<WindowRef>,
    pub(crate) val_len: usize,
    /// Training frames, for the feature statistics.
    pub(crate) train_ranges: Vec<(usize, Range<usize>)>,
    /// `--words`: the vocabulary (ids from 4), from the training spans' TextGrids.
    pub(crate) vocab: Vec<String>,
}

pub(crate) fn list_ids(ds: &Beat2) -> Result<Vec<String>> {
    let dir = ds.root().join("smplxflame_30");
    let mut ids: Vec<String> = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            e.path()
                .file_name()
                .and_then(|n| n.to_str())
                .and_then(|n| n.strip_suffix(".npz"))
                .map(str::to_owned)
        })
        .filter(|id| ds.wav_path(id).exists())
        .collect();
    ids.sort();
    Ok(ids)
}

/// The takes to train and validate on: `--ids` / `--val-ids`, else the dataset's split file,
/// else every take for training and none for validation (validation takes that are also
/// training takes are dropped).
fn split_ids(args: &Args, ds: &Beat2) -> Result<(Vec<String>, Vec<String>)> {
    let split = ds.split_path().exists().then(|| ds.split()).transpose()?;
    let exists = |id: &String| ds.npz_path(id).exists() && ds.wav_path(id).exists();
    let of_split = |which: Split| -> Option<Vec<String>> {
        split.as_ref().map(|split| {
            split
                .iter()
                .filter(|e| e.split == which)
                .map(|e| e.id.clone())
                .filter(exists)
                .collect()
        })
    };
    let train_ids: Vec<String> = if !args.ids.is_empty() {
        args.ids.clone()
    } else if let Some(ids) = of_split(Split::Train) {
        ids
    } else {
        list_ids(ds)?
    };
    let mut val_ids: Vec<String> = if !args.val_ids.is_empty() {
        args.val_ids.clone()
    } else {
        of_split(Split::Val).unwrap_or_default()
    };
    val_ids.retain(|id| !train_ids.contains(id));
    if train_ids.is_empty() {
        bail!("no training takes in {}", args.data.display());
    }
    Ok((train_ids, val_ids))
}

/// Frame ranges of clips: `(clip index, frames)`.
type Ranges = Vec<(usize, Range<usize>)>;

/// Windows of `length` frames every `stride` frames over each `(clip, range)`.
fn windows_of(ranges: &[(usize, Range<usize>)], length: usize, stride: usize) -> Vec<WindowRef> {
    ranges
        .iter()
        .flat_map(|(c, r)| {
            window_starts(r.clone(), length, stride)
                .into_iter()
                .map(|start| WindowRef { clip: *c, start })
        })
        .collect()
}

/// Clips and the training / validation frame ranges of each. Without validation takes, the
/// last `--val-seconds` before the `--test-seconds` of each training take are validation.
fn load_clips(
    args: &Args,
    ds: &Beat2,
    front_end: &FrontEnd,
    window: usize,
    log: &dyn Fn(String),
) -> Result<(Vec<Clip>, Ranges, Ranges)> {
    let (train_ids, val_ids) = split_ids(args, ds)?;
    let opts = LoadOptions {
        skip_bad: true,
        ..Default::default()
    };
    let max_frames = args.max_seconds.map(|s| (s * 30.0).round() as usize);
    let (mut clips, mut train_ranges, mut val_ranges) = (Vec::new(), Vec::new(), Vec::new());
    let loaded = ds.load(&train_ids, &opts)?;
    for s in &loaded.skipped {
        log(format!("skipped {}: {}", s.id, s.error));
    }
    let hold_out = val_ids.is_empty();
    let val_frames = (args.val_seconds.max(0.0) * 30.0).round() as usize;
    let test_frames = (args.test_seconds.max(0.0) * 30.0).round() as usize;
    for seq in loaded.sequences {
        let clip = Clip::new(seq, front_end, max_frames);
        let n = clip.frames.saturating_sub(test_frames);
        let idx = clips.len();
        if hold_out && val_frames > 0 && n >= val_frames + window {
            train_ranges.push((idx, 0..n - val_frames));
            val_ranges.push((idx, n - val_frames..n));
        } else {
            train_ranges.push((idx, 0..n));
        }
        clips.push(clip);
    }
    if !hold_out {
        let loaded = ds.load(&val_ids, &opts)?;
        for s in &loaded.skipped {
            log(format!("skipped validation take {}: {}", s.id, s.error));
        }
        for seq in loaded.sequences {
            let clip = Clip::new(seq, front_end, max_frames);
            val_ranges.push((clips.len(), 0..clip.frames));
            clips.push(clip);
        }
    }
    Ok((clips, train_ranges, val_ranges))
}

/// Loads the training data: clips, windows of `window` frames every `stride` for training,
/// non-overlapping validation windows of the shortest validation range (at most `window`),
/// and with `--words` the vocabulary (`known_words` when resuming).
pub(crate) fn load_data(
    args: &Args,
    front_end: &FrontEnd,
    window: usize,
    stride: usize,
    known_words: &[String],
    log: &dyn Fn(String),
) -> Result<Data> {
    let ds = Beat2::new(&args.data);
    let (mut clips, train_ranges, val_ranges) = load_clips(args, &ds, front_end, window, log)?;
    let vocab = if args.words {
        word_ids(&ds, &mut clips, &train_ranges, known_words)?
    } else {
        Vec::new()
    };
    let mut train = windows_of(&train_ranges, window, stride);
    let sped = speed_clips(args, front_end, &mut clips, &train_ranges)?;
    if !sped.is_empty() {
        let frames: usize = sped.iter().map(|(_, r)| r.len()).sum();
        log(format!(
            "speeds {:?}: {} sped training spans, {frames} frames",
            args.speeds,
            sped.len()
        ));
        train.extend(windows_of(&sped, window, stride));
    }
    if train.is_empty() {
        bail!("no training window of {window} frames fits the training takes");
    }
    let val_len = val_ranges
        .iter()
        .map(|(_, r)| r.len())
        .filter(|&l| l >= 8)
        .min()
        .unwrap_or(0)
        .min(window);
    let val = if val_len == 0 {
        vec![]
    } else {
        windows_of(&val_ranges, val_len, val_len)
    };
    Ok(Data {
        clips,
        train,
        val,
        val_len,
        train_ranges,
        vocab,
    })
}

/// `--speeds`: every training span again at each factor (audio and motion together), as new
/// clips after the takes; returns their training ranges (whole clips). Their words are the
/// source frames' ids, so this runs after [`word_ids`]. The feature statistics stay those of
/// the takes as recorded.
fn speed_clips(
    args: &Args,
    front_end: &FrontEnd,
    clips: &mut Vec<Clip>,
    train_ranges: &[(usize, Range<usize>)],
) -> Result<Ranges> {
    use mambatalk_model::train::speed::speed_sequence;
    let mut ranges = Vec::new();
    for &factor in &args.speeds {
        for (c, r) in train_ranges {
            let seq = speed_sequence(&clips[*c].seq, r.clone(), factor)
                .with_context(|| format!("--speeds {factor} on {}", clips[*c].seq.id))?;
            let clip = Clip::new(seq, front_end, None);
            ranges.push((clips.len(), 0..clip.frames));
            clips.push(clip);
        }
    }
    Ok(ranges)
}

/// `--words`: builds the vocabulary from the words of the training spans (in order of first
/// appearance; `known` instead when resuming a word model) and sets every clip's per-frame
/// ids: the first interval holding the frame's instant gives its word, silence and frames
/// outside every interval are PAD, words outside the vocabulary UNK.
pub(crate) fn word_ids(
    ds: &Beat2,
    clips: &mut [Clip],
    train_ranges: &[(usize, Range<usize>)],
    known: &[String],
) -> Result<Vec<String>> {
    use mambatalk_model::data::textgrid::TextGrid;
    use mambatalk_model::data::vocab::{PAD, UNK};
    let fps = 30.0;
    let mut grids = Vec::with_capacity(clips.len());
    for clip in clips.iter() {
        let path = ds.textgrid_path(&clip.seq.id);
        grids.push(if path.exists() {
            Some(TextGrid::read(&path)?)
        } else {
            None
        });
    }
    let mut vocab: Vec<String> = known.to_vec();
    if vocab.is_empty() {
        for (c, r) in train_ranges {
            let Some(tier) = grids[*c].as_ref().and_then(|g| g.tiers.first()) else {
                continue;
            };
            for iv in &tier.intervals {
                let w = iv.text.trim().to_lowercase();
                if !w.is_empty()
                    && iv.xmax > r.start as f64 / fps
                    && iv.xmin < r.end as f64 / fps
                    && !vocab.contains(&w)
                {
                    vocab.push(w);
                }
            }
        }
    }
    if vocab.is_empty() {
        bail!("--words: no words in the training spans (no textgrid/<id>.TextGrid?)");
    }
    let index: std::collections::HashMap<&str, u32> = vocab
        .iter()
        .enumerate()
        .map(|(i, w)| (w.as_str(), i as u32 + 4))
        .collect();
    for (clip, grid) in clips.iter_mut().zip(&grids) {
        let tier = grid.as_ref().and_then(|g| g.tiers.first());
        clip.seq.words = (0..clip.seq.words.len())
            .map(|i| {
                let t = i as f64 / fps;
                match tier.and_then(|tier| {
                    tier.intervals
                        .iter()
                        .find(|iv| iv.xmin <= t && t <= iv.xmax)
                }) {
                    Some(iv) if iv.text.trim().is_empty() => PAD,
                    Some(iv) => index
                        .get(iv.text.trim().to_lowercase().as_str())
                        .copied()
                        .unwrap_or(UNK),
                    None => PAD,
                }
            })
            .collect();
    }
    Ok(vocab)
}

/// Stage-2 word dropout on `words [b, t]` (u32): with probability `none` a window loses
/// every word (PAD), otherwise each word (a run of equal non-PAD ids) becomes UNK with
/// probability `unk`.
pub(crate) fn drop_words(words: &Tensor, unk: f64, none: f64, rng: &mut Rng) -> Result<Tensor> {
    use mambatalk_model::data::vocab::{PAD, UNK};
    let (b, t) = words.dims2()?;
    let mut w = words.flatten_all()?.to_vec1::<u32>()?;
    for row in w.chunks_exact_mut(t) {
        if rng.uniform_f64() < none {
            row.fill(PAD);
            continue;
        }
        let mut i = 0;
        while i < t {
            let id = row[i];
            let mut j = i + 1;
            while j < t && row[j] == id {
                j += 1;
            }
            if id != PAD && rng.uniform_f64() < unk {
                row[i..j].fill(UNK);
            }
            i = j;
        }
    }
    Ok(Tensor::from_vec(w, (b, t), words.device())?)
}

/// Stage-2 feature augmentation (`--augment`) of `audio [b, t, dims]`, one seeded stream per
/// window of the step.
pub(crate) fn augment_audio(
    audio: &Tensor,
    args: &Args,
    cfg: &ModelConfig,
    step: usize,
) -> Result<Tensor> {
    let front = cfg.front_end();
    let (b, t, d) = audio.dims3()?;
    let mut v = audio.flatten_all()?.to_vec1::<f32>()?;
    mambatalk_model::train::augment::Augment::with_rooms(args.augment, args.augment_rooms).batch(
        &mut v,
        b,
        &front,
        args.seed,
        &[2, RNG_AUGMENT, step as u64],
    );
    Ok(Tensor::from_vec(v, (b, t, d), audio.device())?)
}
