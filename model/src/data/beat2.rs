//! The BEAT2 reader (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py, `CustomDataset`): sequences, the per-part
//! vectors fed to each model, training windows and mirror augmentation.
//!
//! A [`Sequence`] holds one take at 30 fps with its 16 kHz audio, foot contacts (computed with
//! [`crate::kinematics`] on the chosen [`Skeleton`], zero betas for the built-in one, where the
//! reference uses SMPL-X with the take's betas) and one word id per frame. Differences from the
//! reference cache builder: audio is not resampled through 22.05 kHz, and poses, expressions
//! and translations must have the same number of frames (a mismatch is an error, not trimmed).

use std::ops::Range;
use std::path::{Path, PathBuf};

mod mirror;
#[cfg(test)]
mod tests;

pub use mirror::{mirror_joints, mirror_poses};

use super::npz::Npz;
use super::textgrid::TextGrid;
use super::vocab::{PAD, Vocab, align_words};
use super::wav::read_wav_16k_mono;
use super::{ArrayIssue, DataError, Result};
use crate::kinematics::{Skeleton, foot_contacts};
use crate::pipeline::{FPS, SAMPLE_RATE};
use crate::rotation::axis_angle_to_rot6d;
use crate::skeleton::{
    MOTION_DIMS, NUM_CONTACTS, NUM_EXPRESSIONS, NUM_JOINTS, POSE_6D_DIMS, POSE_AA_DIMS, Part,
};

/// Training window length in frames (`pose_length`).
pub const WINDOW_LENGTH: usize = 64;
/// Training window stride in frames.
pub const WINDOW_STRIDE: usize = 20;
/// Number of speaker ids (`nn.Embedding(25, ...)`).
pub const NUM_SPEAKERS: u32 = 25;

/// A split of `train_test_split.csv`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Split {
    /// `train`
    Train,
    /// `val`
    Val,
    /// `test`
    Test,
    /// `additional`
    Additional,
}

impl Split {
    /// Parses the CSV `type` value.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "train" => Some(Split::Train),
            "val" => Some(Split::Val),
            "test" => Some(Split::Test),
            "additional" => Some(Split::Additional),
            _ => None,
        }
    }

    /// The CSV `type` value.
    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
            Split::Additional => "additional",
        }
    }
}

/// One row of `train_test_split.csv`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SplitEntry {
    /// Sequence id, e.g. `2_scott_0_1_1`.
    pub id: String,
    /// Its split.
    pub split: Split,
}

/// Reads a split CSV: a header naming the columns `id` and `type` (any order, other columns
/// ignored), then one row per sequence. Blank lines are skipped.
///
/// # Errors
/// [`DataError::Read`] if the file is missing, [`DataError::Split`] for a missing column, a
/// short row or an unknown type.
pub fn read_split_csv(path: impl AsRef<Path>) -> Result<Vec<SplitEntry>> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| DataError::Read {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let split_err = |line: usize, reason: String| DataError::Split {
        path: path.to_path_buf(),
        line,
        reason,
    };
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, header)) = lines.next() else {
        return Err(split_err(
            1,
            "empty file (expected a header `id,type`)".into(),
        ));
    };
    let columns: Vec<&str> = header
        .split(',')
        .map(|c| c.trim().trim_start_matches('\u{feff}'))
        .collect();
    let column = |name: &str| {
        columns
            .iter()
            .position(|c| *c == name)
            .ok_or_else(|| split_err(1, format!("no `{name}` column in the header `{header}`")))
    };
    let (id_col, type_col) = (column("id")?, column("type")?);
    let mut entries = Vec::new();
    for (i, line) in lines {
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        let (Some(id), Some(kind)) = (fields.get(id_col), fields.get(type_col)) else {
            return Err(split_err(
                i + 1,
                format!("expected {} columns, found {}", columns.len(), fields.len()),
            ));
        };
        let split = Split::parse(kind).ok_or_else(|| {
            split_err(
                i + 1,
                format!("unknown type `{kind}` (expected train, val, test or additional)"),
            )
        })?;
        entries.push(SplitEntry {
            id: (*id).to_owned(),
            split,
        });
    }
    Ok(entries)
}

/// The speaker number of an id (its first `_`-separated field: `2_scott_0_1_1` -> 2).
///
/// # Errors
/// [`DataError::BadId`] if that field is not a number.
pub fn speaker_number(id: &str) -> Result<u32> {
    let first = id.split('_').next().unwrap_or_default();
    first.parse().map_err(|_| DataError::BadId {
        id: id.to_owned(),
        reason: format!("`{first}` is not a speaker number"),
    })
}

/// The model's speaker id of a BEAT2 speaker number (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py#L226-L231: 30 -> 8, 28 -> 14,
/// 27 -> 19, then minus 1; speaker 2 "scott" -> 1); `None` outside `0..25`.
pub fn speaker_id(speaker: u32) -> Option<u32> {
    let s = match speaker {
        30 => 8,
        28 => 14,
        27 => 19,
        s => s,
    };
    (1..=NUM_SPEAKERS).contains(&s).then(|| s - 1)
}

/// The motion arrays of a BEAT2 `smplxflame_30` npz.
#[derive(Clone, Debug, PartialEq)]
pub struct SmplxMotion {
    /// Number of frames `N` (30 fps).
    pub frames: usize,
    /// `[N, 165]` axis-angle (rad), SMPL-X joint order.
    pub poses: Vec<f32>,
    /// `[N, 100]` FLAME expression coefficients.
    pub expressions: Vec<f32>,
    /// `[N, 3]` global translation (m).
    pub trans: Vec<f32>,
    /// `[B]` shape coefficients (300 in BEAT2; `[1, B]` is accepted too).
    pub betas: Vec<f32>,
}

/// Reads and checks a BEAT2 motion npz. Entries other than `poses`, `expressions`, `trans`,
/// `betas` and `mocap_frame_rate` (strings such as `gender`, `model`) are ignored.
///
/// # Errors
/// [`DataError::Read`] (not an npz), [`DataError::Array`] (missing key, wrong shape or dtype,
/// NaN/Inf), [`DataError::LengthMismatch`], [`DataError::FrameRate`] (present and not 30).
pub fn read_smplx_npz(path: impl AsRef<Path>) -> Result<SmplxMotion> {
    let mut npz = Npz::open(path)?;
    let poses = npz
        .require("poses", &[None, Some(POSE_AA_DIMS)])
        .map_err(|i| npz.error(i))?;
    let expressions = npz
        .require("expressions", &[None, Some(NUM_EXPRESSIONS)])
        .map_err(|i| npz.error(i))?;
    let trans = npz
        .require("trans", &[None, Some(3)])
        .map_err(|i| npz.error(i))?;
    let betas = npz
        .get("betas")
        .map_err(|i| npz.error(i))?
        .ok_or_else(|| npz.error(ArrayIssue::Missing("betas".into())))?;
    let betas_shape_ok = matches!(betas.shape.as_slice(), [n] if *n > 0)
        || matches!(betas.shape.as_slice(), [1, n] if *n > 0);
    if !betas_shape_ok {
        return Err(npz.error(ArrayIssue::Shape {
            key: "betas".into(),
            expected: "[B] or [1, B]".into(),
            found: betas.shape,
        }));
    }
    betas.check_finite("betas").map_err(|i| npz.error(i))?;
    if let Some(rate) = npz.get("mocap_frame_rate").map_err(|i| npz.error(i))?
        && rate.data != [FPS as f32]
    {
        return Err(DataError::FrameRate {
            path: npz.path().to_path_buf(),
            found: rate.data.first().copied().unwrap_or(f32::NAN),
        });
    }
    let frames = poses.shape[0];
    if frames == 0 {
        return Err(npz.error(ArrayIssue::Shape {
            key: "poses".into(),
            expected: "[N >= 1, 165]".into(),
            found: poses.shape,
        }));
    }
    let (n_expr, n_trans) = (expressions.shape[0], trans.shape[0]);
    if n_expr != frames || n_trans != frames {
        return Err(DataError::LengthMismatch {
            path: npz.path().to_path_buf(),
            poses: frames,
            expressions: n_expr,
            trans: n_trans,
        });
    }
    Ok(SmplxMotion {
        frames,
        poses: poses.data,
        expressions: expressions.data,
        trans: trans.data,
        betas: betas.data,
    })
}

/// One BEAT2 take, ready for training.
#[derive(Clone, Debug, PartialEq)]
pub struct Sequence {
    /// Sequence id, e.g. `2_scott_0_1_1`.
    pub id: String,
    /// Model speaker id in `0..25` ([`speaker_id`] of the id's speaker number).
    pub speaker_id: u32,
    /// `[frames, 165]` axis-angle (rad).
    pub poses_aa: Vec<f32>,
    /// `[frames, 100]` FLAME expressions.
    pub expressions: Vec<f32>,
    /// `[frames, 3]` global translation (m, absolute as in the npz).
    pub trans: Vec<f32>,
    /// `[B]` shape coefficients as stored.
    pub betas: Vec<f32>,
    /// `[frames, 4]` foot contacts (l_ankle, r_ankle, l_foot, r_foot), 0 or 1.
    pub contacts: Vec<f32>,
    /// `[samples]` 16 kHz audio in `[-1, 1]`.
    pub audio: Vec<f32>,
    /// `[frames]` word ids (all [`PAD`] without a TextGrid or vocabulary).
    pub words: Vec<u32>,
}

/// A training window: motion frames and the matching audio samples.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Window {
    /// Window number `i`.
    pub index: usize,
    /// Frames `[stride i, stride i + length)`.
    pub frames: Range<usize>,
    /// Audio samples `[floor(stride i · 16000 / 30), + floor(length · 16000 / 30))`.
    pub audio: Range<usize>,
}

impl Sequence {
    /// Number of motion frames.
    pub fn frames(&self) -> usize {
        self.poses_aa.len() / POSE_AA_DIMS
    }

    /// Usable whole seconds `S = min(frames / 30, samples / 16000)` (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py#L654-L675;
    /// expressions have as many frames as poses).
    pub fn usable_seconds(&self) -> usize {
        (self.frames() / FPS).min(self.audio.len() / SAMPLE_RATE)
    }

    /// Training windows over the first `30 S` frames (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py#L677-L729):
    /// `floor((30 S - length) / stride) + 1` of them, none when `30 S < length` or when
    /// `length` or `stride` is 0. Every range lies inside the motion and the audio.
    pub fn windows(&self, length: usize, stride: usize) -> Vec<Window> {
        let total = FPS * self.usable_seconds();
        if length == 0 || stride == 0 || total < length {
            return Vec::new();
        }
        let audio_len = length * SAMPLE_RATE / FPS;
        (0..(total - length) / stride + 1)
            .map(|index| {
                let start = index * stride;
                let audio_start = start * SAMPLE_RATE / FPS;
                Window {
                    index,
                    frames: start..start + length,
                    audio: audio_start..audio_start + audio_len,
                }
            })
            .collect()
    }

    /// The test sample: frames `[0, 30 S)` and audio `[0, 16000 S)`.
    pub fn test_window(&self) -> Window {
        let s = self.usable_seconds();
        Window {
            index: 0,
            frames: 0..FPS * s,
            audio: 0..SAMPLE_RATE * s,
        }
    }

    fn rot6d(&self, t: usize, j: usize) -> [f32; 6] {
        let a = &self.poses_aa[POSE_AA_DIMS * t + 3 * j..POSE_AA_DIMS * t + 3 * j + 3];
        axis_angle_to_rot6d([a[0], a[1], a[2]])
    }

    /// Full 6D pose. Shapes: `[frames.len(), 330]`.
    ///
    /// # Panics
    /// If `frames` reaches past the sequence (so do the other range methods).
    pub fn pose_6d(&self, frames: Range<usize>) -> Vec<f32> {
        let mut out = Vec::with_capacity(frames.len() * POSE_6D_DIMS);
        for t in frames {
            (0..NUM_JOINTS).for_each(|j| out.extend(self.rot6d(t, j)));
        }
        out
    }

    /// A part's VQ-VAE input (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:mambatalk_trainer.py#L119-L135): face 106 = jaw 6D + 100 expressions; upper 78
    /// = 13 joints 6D; hands 180 = 30 joints 6D; lower 61 = 9 joints 6D, trans, contacts.
    ///
    /// Shapes: `[frames.len(), part.vq_dims()]`.
    pub fn part(&self, part: Part, frames: Range<usize>) -> Vec<f32> {
        let mut out = Vec::with_capacity(frames.len() * part.vq_dims());
        for t in frames {
            part.joints()
                .iter()
                .for_each(|&j| out.extend(self.rot6d(t, j)));
            match part {
                Part::Face => out.extend_from_slice(
                    &self.expressions[NUM_EXPRESSIONS * t..NUM_EXPRESSIONS * (t + 1)],
                ),
                Part::Lower => {
                    out.extend_from_slice(&self.trans[3 * t..3 * t + 3]);
                    out.extend_from_slice(&self.contacts[NUM_CONTACTS * t..NUM_CONTACTS * (t + 1)]);
                }
                Part::Upper | Part::Hands => {}
            }
        }
        out
    }

    /// The generator's motion input (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:mambatalk_trainer.py#L155-L157): 6D pose (330), trans (3), contacts (4).
    ///
    /// Shapes: `[frames.len(), 337]`.
    pub fn motion(&self, frames: Range<usize>) -> Vec<f32> {
        let mut out = Vec::with_capacity(frames.len() * MOTION_DIMS);
        for t in frames {
            (0..NUM_JOINTS).for_each(|j| out.extend(self.rot6d(t, j)));
            out.extend_from_slice(&self.trans[3 * t..3 * t + 3]);
            out.extend_from_slice(&self.contacts[NUM_CONTACTS * t..NUM_CONTACTS * (t + 1)]);
        }
        out
    }

    /// The left/right mirror image across the sagittal plane (`x -> -x`): see [`mirror_poses`];
    /// translation x is negated and the contacts of the two sides swap. Expressions, betas,
    /// audio and words are kept (FLAME expressions are not mirrored).
    pub fn mirrored(&self) -> Sequence {
        let mut trans = self.trans.clone();
        trans.chunks_exact_mut(3).for_each(|t| t[0] = -t[0]);
        let contacts = self
            .contacts
            .chunks_exact(NUM_CONTACTS)
            .flat_map(|c| [c[1], c[0], c[3], c[2]])
            .collect();
        Sequence {
            poses_aa: mirror_poses(&self.poses_aa),
            trans,
            contacts,
            ..self.clone()
        }
    }
}

/// Options of [`Beat2::load`].
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// Skeleton for the foot contacts (the built-in SMPL-X table by default).
    pub skeleton: Skeleton,
    /// Vocabulary for the words; `None` leaves every word [`PAD`] and does not read TextGrids.
    pub vocab: Option<Vocab>,
    /// Skip sequences whose files are bad (reported in [`Loaded::skipped`]) instead of failing.
    pub skip_bad: bool,
}

/// A sequence left out by [`Beat2::load`] with `skip_bad`, and why.
#[derive(Debug)]
pub struct Skipped {
    /// Sequence id.
    pub id: String,
    /// The problem.
    pub error: DataError,
}

/// What [`Beat2::load`] read.
#[derive(Debug, Default)]
pub struct Loaded {
    /// The sequences, in the order of the ids.
    pub sequences: Vec<Sequence>,
    /// Sequences skipped with `skip_bad`, in the order of the ids.
    pub skipped: Vec<Skipped>,
}

/// A BEAT2 dataset root (e.g. `BEAT2/beat_english_v2.0.0/`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Beat2 {
    root: PathBuf,
}

impl Beat2 {
    /// A dataset rooted at `root` (nothing is read yet).
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    /// The root directory.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `smplxflame_30/<id>.npz`
    pub fn npz_path(&self, id: &str) -> PathBuf {
        self.root.join("smplxflame_30").join(format!("{id}.npz"))
    }

    /// `wave16k/<id>.wav`
    pub fn wav_path(&self, id: &str) -> PathBuf {
        self.root.join("wave16k").join(format!("{id}.wav"))
    }

    /// `textgrid/<id>.TextGrid`
    pub fn textgrid_path(&self, id: &str) -> PathBuf {
        self.root.join("textgrid").join(format!("{id}.TextGrid"))
    }

    /// `train_test_split.csv`
    pub fn split_path(&self) -> PathBuf {
        self.root.join("train_test_split.csv")
    }

    /// All rows of the split file ([`read_split_csv`]).
    ///
    /// # Errors
    /// As [`read_split_csv`]; a missing split file is a [`DataError::Read`] naming it (pass
    /// an explicit id list to [`Beat2::load`] instead).
    pub fn split(&self) -> Result<Vec<SplitEntry>> {
        read_split_csv(self.split_path())
    }

    /// The ids of one split, in file order.
    ///
    /// # Errors
    /// As [`Beat2::split`].
    pub fn ids(&self, split: Split) -> Result<Vec<String>> {
        Ok(self
            .split()?
            .into_iter()
            .filter(|e| e.split == split)
            .map(|e| e.id)
            .collect())
    }

    /// Builds a vocabulary from the TextGrids of `ids` that exist ([`Vocab::build_from_textgrids`]).
    ///
    /// # Errors
    /// [`DataError::TextGrid`] / [`DataError::Read`] for a TextGrid that exists but is bad.
    pub fn build_vocab(&self, ids: &[impl AsRef<str>]) -> Result<Vocab> {
        let mut grids = Vec::new();
        for id in ids {
            let path = self.textgrid_path(id.as_ref());
            if path.exists() {
                grids.push(TextGrid::read(&path)?);
            }
        }
        Ok(Vocab::build_from_textgrids(&grids))
    }

    /// Loads one sequence: motion npz, WAV, optional TextGrid (words aligned with
    /// `opts.vocab`), foot contacts from `opts.skeleton`.
    ///
    /// # Errors
    /// [`DataError::BadId`] for an id without a known speaker, and every error of
    /// [`read_smplx_npz`], [`read_wav_16k_mono`] and [`TextGrid::read`] (a TextGrid without
    /// tiers is a [`DataError::TextGrid`]).
    pub fn load_sequence(&self, id: &str, opts: &LoadOptions) -> Result<Sequence> {
        let speaker = speaker_number(id)?;
        let speaker_id = speaker_id(speaker).ok_or_else(|| DataError::BadId {
            id: id.to_owned(),
            reason: format!("speaker {speaker} has no model speaker id"),
        })?;
        let motion = read_smplx_npz(self.npz_path(id))?;
        let audio = read_wav_16k_mono(self.wav_path(id))?;
        let tg_path = self.textgrid_path(id);
        let words = match &opts.vocab {
            Some(vocab) if tg_path.exists() => {
                let grid = TextGrid::read(&tg_path)?;
                let tier = grid.tiers.first().ok_or_else(|| DataError::TextGrid {
                    path: tg_path.clone(),
                    line: 1,
                    reason: "the TextGrid has no tiers".into(),
                })?;
                align_words(&tier.intervals, vocab, motion.frames)
            }
            _ => vec![PAD; motion.frames],
        };
        let positions: Vec<f32> = motion
            .poses
            .chunks_exact(POSE_AA_DIMS)
            .zip(motion.trans.chunks_exact(3))
            .flat_map(|(pose, t)| {
                opts.skeleton
                    .forward(pose, [t[0], t[1], t[2]])
                    .into_iter()
                    .flatten()
            })
            .collect();
        let contacts = foot_contacts(&positions, motion.frames);
        Ok(Sequence {
            id: id.to_owned(),
            speaker_id,
            poses_aa: motion.poses,
            expressions: motion.expressions,
            trans: motion.trans,
            betas: motion.betas,
            contacts,
            audio,
            words,
        })
    }

    /// Loads the given ids (e.g. `ids(Split::Train)?`, or an explicit list).
    ///
    /// # Errors
    /// The first sequence's error, unless `opts.skip_bad`, in which case bad sequences are
    /// listed in [`Loaded::skipped`] and this never fails.
    pub fn load(&self, ids: &[impl AsRef<str>], opts: &LoadOptions) -> Result<Loaded> {
        let mut loaded = Loaded::default();
        for id in ids {
            let id = id.as_ref();
            match self.load_sequence(id, opts) {
                Ok(seq) => loaded.sequences.push(seq),
                Err(error) if opts.skip_bad => loaded.skipped.push(Skipped {
                    id: id.to_owned(),
                    error,
                }),
                Err(error) => return Err(error),
            }
        }
        Ok(loaded)
    }
}
