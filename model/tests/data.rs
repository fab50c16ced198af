//! The BEAT2 reader on the real sample take (`tests/data/beat2/`, speaker 2 "scott") laid out
//! in a temporary dataset root, and one named test per kind of malformed file.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use mambatalk_model::ModelError;
use mambatalk_model::data::beat2::{
    self, Beat2, LoadOptions, Sequence, Split, WINDOW_LENGTH, WINDOW_STRIDE, mirror_joints,
    mirror_poses,
};
use mambatalk_model::data::textgrid::TextGrid;
use mambatalk_model::data::vocab::{PAD, UNK, Vocab};
use mambatalk_model::data::wav::read_wav_16k_mono;
use mambatalk_model::data::{ArrayIssue, DataError};
use mambatalk_model::kinematics::{HAND_MEAN_DIMS, Skeleton};
use mambatalk_model::skeleton::{MOTION_DIMS, NUM_JOINTS, POSE_6D_DIMS, Part};
use npyz::WriterBuilder;

const ID: &str = "2_scott_0_1_1";
const SAMPLE_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data/beat2");

/// A fresh, empty dataset root with the BEAT2 sub-directories.
fn root(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mambatalk-data-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    for sub in ["smplxflame_30", "wave16k", "textgrid"] {
        std::fs::create_dir_all(dir.join(sub)).unwrap();
    }
    dir
}

/// Links (or copies) a file of the real sample into a dataset root.
fn link(from: &str, to: &Path) {
    let src = Path::new(SAMPLE_DIR).join(from);
    #[cfg(unix)]
    if std::os::unix::fs::symlink(&src, to).is_ok() {
        return;
    }
    std::fs::copy(&src, to).unwrap();
}

/// A dataset root holding the real take, a split file and a hand-written TextGrid.
fn real_root(name: &str) -> (PathBuf, Beat2) {
    let dir = root(name);
    let ds = Beat2::new(&dir);
    link(&format!("{ID}.npz"), &ds.npz_path(ID));
    link(&format!("{ID}.wav"), &ds.wav_path(ID));
    std::fs::write(
        ds.split_path(),
        format!("id,type\n{ID},train\n2_scott_0_1_2,test\n\n"),
    )
    .unwrap();
    std::fs::write(ds.textgrid_path(ID), TEXTGRID).unwrap();
    (dir, ds)
}

/// Word tier of the hand-written alignment (long format); it ends at 60 s.
const TEXTGRID: &str = r#"File type = "ooTextFile"
Object class = "TextGrid"

xmin = 0 
xmax = 60 
tiers? <exists> 
size = 1 
item []: 
    item [1]:
        class = "IntervalTier" 
        name = "words" 
        xmin = 0 
        xmax = 60 
        intervals: size = 5 
        intervals [1]:
            xmin = 0 
            xmax = 0.5 
            text = "" 
        intervals [2]:
            xmin = 0.5 
            xmax = 1 
            text = "hello" 
        intervals [3]:
            xmin = 1 
            xmax = 1.2 
            text = " " 
        intervals [4]:
            xmin = 1.2 
            xmax = 2 
            text = "world" 
        intervals [5]:
            xmin = 2 
            xmax = 60 
            text = "" 
"#;

fn load_real(name: &str, vocab: Option<Vocab>) -> (PathBuf, Sequence) {
    let (dir, ds) = real_root(name);
    let opts = LoadOptions {
        vocab,
        ..LoadOptions::default()
    };
    let seq = ds.load_sequence(ID, &opts).unwrap();
    (dir, seq)
}

/// The real take loads with its documented sizes and speaker id; contacts are labels.
#[test]
fn loads_the_real_sample() {
    let (dir, seq) = load_real("real", None);
    assert_eq!(seq.id, ID);
    assert_eq!(seq.frames(), 1906);
    assert_eq!(seq.poses_aa.len(), 1906 * 165);
    assert_eq!(seq.expressions.len(), 1906 * 100);
    assert_eq!(seq.trans.len(), 1906 * 3);
    assert_eq!(seq.betas.len(), 300);
    assert_eq!(seq.speaker_id, 1);
    let seconds = seq.audio.len() as f64 / 16000.0;
    assert!((seconds - 64.1).abs() < 0.01, "{seconds} s");
    assert!(seq.audio.iter().all(|s| s.abs() <= 1.0));
    assert_eq!(seq.contacts.len(), 1906 * 4);
    assert!(seq.contacts.iter().all(|&c| c == 0.0 || c == 1.0));
    let on = seq.contacts.iter().filter(|&&c| c == 1.0).count();
    assert!(
        on > 0 && on < seq.contacts.len(),
        "{on} of {} in contact",
        seq.contacts.len()
    );
    assert!(
        seq.words.iter().all(|&w| w == PAD),
        "no vocabulary: every word is PAD"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

/// Windows: S = min(1906/30, 1025558/16000) = 63 s, (1890 - 64) / 20 + 1 = 92 windows.
#[test]
fn windows_follow_the_formula() {
    let (dir, seq) = load_real("windows", None);
    assert_eq!(seq.usable_seconds(), 63);
    let windows = seq.windows(WINDOW_LENGTH, WINDOW_STRIDE);
    assert_eq!(windows.len(), (30 * 63 - 64) / 20 + 1);
    assert_eq!(windows.len(), 92);
    assert_eq!(windows[0].frames, 0..64);
    assert_eq!(windows[0].audio, 0..34133);
    assert_eq!(windows[1].audio, 10666..10666 + 34133);
    assert_eq!(windows[3].audio.start, 32000);
    let last = windows.last().unwrap();
    assert_eq!(last.frames, 1820..1884);
    assert_eq!(last.audio.start, 1820 * 16000 / 30);
    assert!(last.frames.end <= seq.frames() && last.audio.end <= seq.audio.len());
    assert_eq!(seq.windows(64, 60).len(), (1890 - 64) / 60 + 1);
    assert!(seq.windows(2000, 20).is_empty());
    let test = seq.test_window();
    assert_eq!((test.frames, test.audio), (0..1890, 0..1_008_000));
    std::fs::remove_dir_all(dir).unwrap();
}

/// Part vectors have the widths of kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:mambatalk_trainer.py#L119-L157 and carry trans and contacts where they should.
#[test]
fn part_vectors_have_the_reference_shapes() {
    let (dir, seq) = load_real("parts", None);
    let w = &seq.windows(WINDOW_LENGTH, WINDOW_STRIDE)[5];
    let n = w.frames.len();
    for (part, dims) in [
        (Part::Face, 106),
        (Part::Upper, 78),
        (Part::Hands, 180),
        (Part::Lower, 61),
    ] {
        assert_eq!(seq.part(part, w.frames.clone()).len(), n * dims, "{part:?}");
    }
    let pose = seq.pose_6d(w.frames.clone());
    let motion = seq.motion(w.frames.clone());
    let lower = seq.part(Part::Lower, w.frames.clone());
    let face = seq.part(Part::Face, w.frames.clone());
    assert_eq!(pose.len(), n * POSE_6D_DIMS);
    assert_eq!(motion.len(), n * MOTION_DIMS);
    for (i, t) in w.frames.clone().enumerate() {
        let m = &motion[i * 337..(i + 1) * 337];
        assert_eq!(&m[..330], &pose[i * 330..(i + 1) * 330]);
        assert_eq!(&m[330..333], &seq.trans[3 * t..3 * t + 3]);
        assert_eq!(&m[333..], &seq.contacts[4 * t..4 * t + 4]);
        let l = &lower[i * 61..(i + 1) * 61];
        assert_eq!(&l[..6], &m[..6], "pelvis first");
        assert_eq!(&l[54..57], &seq.trans[3 * t..3 * t + 3]);
        assert_eq!(&l[57..], &seq.contacts[4 * t..4 * t + 4]);
        let f = &face[i * 106..(i + 1) * 106];
        assert_eq!(&f[..6], &m[6 * 22..6 * 23], "jaw 6D");
        assert_eq!(&f[6..], &seq.expressions[100 * t..100 * (t + 1)]);
        // Each 6D block is two orthonormal rows.
        for d in pose[i * 330..(i + 1) * 330].chunks_exact(6) {
            let dot = d[0] * d[3] + d[1] * d[4] + d[2] * d[5];
            let (n1, n2) = (
                d[..3].iter().map(|v| v * v).sum::<f32>(),
                d[3..].iter().map(|v| v * v).sum::<f32>(),
            );
            assert!(dot.abs() < 1e-5 && (n1 - 1.0).abs() < 1e-5 && (n2 - 1.0).abs() < 1e-5);
        }
    }
    std::fs::remove_dir_all(dir).unwrap();
}

/// Words follow kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py#L536-L567: boundaries go to the earlier interval, " " is PAD, past-the-end
/// frames are UNK; the vocabulary indexes every mark, "" included.
#[test]
fn word_alignment_from_a_textgrid() {
    let (dir, ds) = real_root("words");
    let vocab = ds.build_vocab(&[ID, "2_scott_0_1_2"]).unwrap();
    // Every mark is indexed in order, " " included (it still aligns to PAD).
    assert_eq!(vocab.n_words(), 4 + 4);
    let (silence, hello, world) = (vocab.index(""), vocab.index("hello"), vocab.index("world"));
    assert_eq!((silence, hello, vocab.index(" "), world), (4, 5, 6, 7));
    let seq = ds
        .load_sequence(
            ID,
            &LoadOptions {
                vocab: Some(vocab.clone()),
                ..LoadOptions::default()
            },
        )
        .unwrap();
    assert_eq!(seq.words.len(), seq.frames());
    assert_eq!(seq.words[0], silence);
    assert_eq!(
        seq.words[15], silence,
        "t = 0.5 s is on the boundary: the earlier interval wins"
    );
    assert_eq!(seq.words[16], hello);
    assert_eq!(seq.words[30], hello);
    assert_eq!(seq.words[33], PAD, "the mark \" \" is PAD");
    assert_eq!(seq.words[40], world);
    assert_eq!(seq.words[100], silence);
    assert_eq!(
        seq.words[1800], silence,
        "t = 60 s is inside the last interval"
    );
    assert_eq!(seq.words[1801], UNK, "past the end of the alignment");

    // The vocabulary survives a JSON round trip through a file.
    let json = dir.join("vocab.json");
    vocab.to_json(&json).unwrap();
    assert_eq!(Vocab::from_json(&json).unwrap(), vocab);
    std::fs::write(&json, "{\"hello\": 1}").unwrap();
    assert!(matches!(
        Vocab::from_json(&json),
        Err(DataError::Vocab { .. })
    ));
    std::fs::remove_dir_all(dir).unwrap();
}

/// The split file selects ids; a missing or malformed split file is a clear error.
#[test]
fn split_file_and_explicit_ids() {
    let (dir, ds) = real_root("split");
    assert_eq!(ds.ids(Split::Train).unwrap(), vec![ID.to_owned()]);
    assert_eq!(
        ds.ids(Split::Test).unwrap(),
        vec!["2_scott_0_1_2".to_owned()]
    );
    assert!(ds.ids(Split::Val).unwrap().is_empty());
    std::fs::write(ds.split_path(), "type,id\ntrain,a\nholdout,b\n").unwrap();
    match ds.split() {
        Err(DataError::Split { line, reason, .. }) => {
            assert!(line == 3 && reason.contains("holdout"), "{line}: {reason}")
        }
        other => panic!("{other:?}"),
    }
    std::fs::write(ds.split_path(), "name,type\n").unwrap();
    assert!(matches!(ds.split(), Err(DataError::Split { line: 1, .. })));
    std::fs::remove_file(ds.split_path()).unwrap();
    let err = ds.ids(Split::Train).unwrap_err();
    assert!(
        matches!(&err, DataError::Read { path, .. } if path.ends_with("train_test_split.csv")),
        "{err}"
    );
    // Without a split file an explicit id list still loads.
    let loaded = ds.load(&[ID], &LoadOptions::default()).unwrap();
    assert_eq!(loaded.sequences.len(), 1);
    std::fs::remove_dir_all(dir).unwrap();
}

/// Mirroring twice is the identity, and on a symmetric skeleton the mirrored poses give the
/// mirrored joint positions (x -> -x, left <-> right); contacts swap sides.
#[test]
fn mirror_augmentation() {
    let (dir, seq) = load_real("mirror", None);
    let twice = seq.mirrored().mirrored();
    assert_eq!(twice, seq);

    let map = mirror_joints();
    let rest = Skeleton::default_smplx().rest().to_vec();
    let sym: Vec<[f32; 3]> = (0..NUM_JOINTS)
        .map(|j| {
            let (a, b) = (rest[j], rest[map[j]]);
            [
                (a[0] - b[0]) / 2.0,
                (a[1] + b[1]) / 2.0,
                (a[2] + b[2]) / 2.0,
            ]
        })
        .collect();
    let sk = Skeleton::new(sym, vec![0.0; HAND_MEAN_DIMS]).unwrap();
    let mirrored = seq.mirrored();
    for t in [0, 500, 1905] {
        let pose = &seq.poses_aa[t * 165..(t + 1) * 165];
        let tr = [seq.trans[3 * t], seq.trans[3 * t + 1], seq.trans[3 * t + 2]];
        let original = sk.forward(pose, tr);
        let m_tr = [
            mirrored.trans[3 * t],
            mirrored.trans[3 * t + 1],
            mirrored.trans[3 * t + 2],
        ];
        assert_eq!(m_tr, [-tr[0], tr[1], tr[2]]);
        let flipped = sk.forward(&mirrored.poses_aa[t * 165..(t + 1) * 165], m_tr);
        for j in 0..NUM_JOINTS {
            let o = original[map[j]];
            let f = flipped[j];
            assert!(
                (f[0] + o[0]).abs() < 1e-4
                    && (f[1] - o[1]).abs() < 1e-4
                    && (f[2] - o[2]).abs() < 1e-4,
                "frame {t} joint {j}"
            );
        }
        let (c, mc) = (
            &seq.contacts[4 * t..4 * t + 4],
            &mirrored.contacts[4 * t..4 * t + 4],
        );
        assert_eq!(mc, [c[1], c[0], c[3], c[2]]);
    }
    assert_eq!(mirror_poses(&seq.poses_aa[..165]), mirrored.poses_aa[..165]);
    assert_eq!(
        (mirrored.audio.len(), &mirrored.words, &mirrored.expressions),
        (seq.audio.len(), &seq.words, &seq.expressions)
    );
    std::fs::remove_dir_all(dir).unwrap();
}

// ---------------------------------------------------------------------------------------------
// Malformed files, on small synthetic takes.

/// One npz entry for the test writer.
enum Entry {
    F32(Vec<u64>, Vec<f32>),
    F64(Vec<u64>, Vec<f64>),
    I64(Vec<u64>, Vec<i64>),
    Str(&'static str),
}

fn write_npz(path: &Path, entries: &[(&str, Entry)]) {
    let mut npz = npyz::npz::NpzWriter::create(path).unwrap();
    let opts = npyz::zip::write::FileOptions::default;
    for (name, entry) in entries {
        match entry {
            Entry::F32(shape, data) => npz
                .array::<f32>(name, opts())
                .unwrap()
                .default_dtype()
                .shape(shape)
                .begin_nd()
                .unwrap()
                .extend(data.iter().copied())
                .unwrap(),
            Entry::F64(shape, data) => npz
                .array::<f64>(name, opts())
                .unwrap()
                .default_dtype()
                .shape(shape)
                .begin_nd()
                .unwrap()
                .extend(data.iter().copied())
                .unwrap(),
            Entry::I64(shape, data) => npz
                .array::<i64>(name, opts())
                .unwrap()
                .default_dtype()
                .shape(shape)
                .begin_nd()
                .unwrap()
                .extend(data.iter().copied())
                .unwrap(),
            Entry::Str(s) => {
                let dtype = npyz::DType::Plain(format!("<U{}", s.chars().count()).parse().unwrap());
                let mut w = npz
                    .array::<str>(name, opts())
                    .unwrap()
                    .dtype(dtype)
                    .shape(&[])
                    .begin_nd()
                    .unwrap();
                w.push(s).unwrap();
                w.finish().unwrap();
            }
        }
    }
}

const FRAMES: usize = 45;

/// A valid synthetic take of 45 frames, in BEAT2's dtypes.
fn good_npz() -> Vec<(&'static str, Entry)> {
    let n = FRAMES as u64;
    vec![
        ("betas", Entry::F32(vec![300], vec![0.1; 300])),
        (
            "expressions",
            Entry::F64(vec![n, 100], vec![0.0; FRAMES * 100]),
        ),
        (
            "trans",
            Entry::F64(
                vec![n, 3],
                (0..FRAMES * 3).map(|i| 0.001 * i as f64).collect(),
            ),
        ),
        ("model", Entry::Str("smplx2020")),
        ("gender", Entry::Str("neutral")),
        (
            "poses",
            Entry::F32(
                vec![n, 165],
                (0..FRAMES * 165)
                    .map(|i| ((i % 7) as f32 - 3.0) * 0.05)
                    .collect(),
            ),
        ),
        ("mocap_frame_rate", Entry::I64(vec![], vec![30])),
    ]
}

fn write_wav(path: &Path, spec: hound::WavSpec, samples: usize) {
    let mut w = hound::WavWriter::create(path, spec).unwrap();
    for i in 0..samples * spec.channels as usize {
        let x = (i as f32 * 0.01).sin() * 0.5;
        match spec.sample_format {
            hound::SampleFormat::Float => w.write_sample(x).unwrap(),
            hound::SampleFormat::Int => w
                .write_sample((x * ((1i64 << (spec.bits_per_sample - 1)) - 1) as f32) as i32)
                .unwrap(),
        }
    }
    w.finalize().unwrap();
}

const PCM16: hound::WavSpec = hound::WavSpec {
    channels: 1,
    sample_rate: 16000,
    bits_per_sample: 16,
    sample_format: hound::SampleFormat::Int,
};

/// A dataset root with the synthetic take `id` built from `entries` and a 2 s PCM16 WAV.
fn synthetic(ds: &Beat2, id: &str, entries: &[(&str, Entry)]) {
    write_npz(&ds.npz_path(id), entries);
    write_wav(&ds.wav_path(id), PCM16, 32000);
}

fn replace(
    mut entries: Vec<(&'static str, Entry)>,
    key: &str,
    entry: Entry,
) -> Vec<(&'static str, Entry)> {
    let slot = entries.iter_mut().find(|(k, _)| *k == key).unwrap();
    slot.1 = entry;
    entries
}

fn load_err(name: &str, entries: Vec<(&'static str, Entry)>) -> DataError {
    let dir = root(name);
    let ds = Beat2::new(&dir);
    synthetic(&ds, "3_solomon_0_1_1", &entries);
    let err = ds
        .load_sequence("3_solomon_0_1_1", &LoadOptions::default())
        .unwrap_err();
    assert!(
        err.to_string().contains("3_solomon_0_1_1"),
        "the error names the file: {err}"
    );
    std::fs::remove_dir_all(dir).unwrap();
    err
}

/// The synthetic take itself is fine (string entries and an integer frame rate included).
#[test]
fn synthetic_take_loads() {
    let dir = root("synthetic");
    let ds = Beat2::new(&dir);
    synthetic(&ds, "3_solomon_0_1_1", &good_npz());
    let seq = ds
        .load_sequence("3_solomon_0_1_1", &LoadOptions::default())
        .unwrap();
    assert_eq!(
        (seq.frames(), seq.audio.len(), seq.speaker_id),
        (FRAMES, 32000, 2)
    );
    assert_eq!(seq.usable_seconds(), 1);
    assert!(seq.windows(64, 20).is_empty());
    assert_eq!(seq.windows(30, 20).len(), 1);
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn missing_key_is_reported() {
    let entries: Vec<_> = good_npz()
        .into_iter()
        .filter(|(k, _)| *k != "expressions")
        .collect();
    let err = load_err("missing-key", entries);
    assert!(
        matches!(&err, DataError::Array { issue: ArrayIssue::Missing(k), .. } if k == "expressions"),
        "{err}"
    );
}

#[test]
fn wrong_shape_is_reported() {
    let entries = replace(
        good_npz(),
        "poses",
        Entry::F32(vec![FRAMES as u64, 160], vec![0.0; FRAMES * 160]),
    );
    let err = load_err("wrong-shape", entries);
    match &err {
        DataError::Array {
            issue:
                ArrayIssue::Shape {
                    key,
                    expected,
                    found,
                },
            ..
        } => {
            assert_eq!(
                (key.as_str(), expected.as_str(), found.as_slice()),
                ("poses", "[N, 165]", &[FRAMES, 160][..])
            );
        }
        other => panic!("{other}"),
    }
    let err = load_err(
        "wrong-shape-betas",
        replace(
            good_npz(),
            "betas",
            Entry::F32(vec![2, 150], vec![0.0; 300]),
        ),
    );
    assert!(
        matches!(&err, DataError::Array { issue: ArrayIssue::Shape { key, .. }, .. } if key == "betas"),
        "{err}"
    );
}

#[test]
fn wrong_dtype_is_reported() {
    let err = load_err(
        "wrong-dtype",
        replace(good_npz(), "trans", Entry::Str("oops")),
    );
    assert!(
        matches!(&err, DataError::Array { issue: ArrayIssue::Dtype { key, .. }, .. } if key == "trans"),
        "{err}"
    );
}

#[test]
fn nan_is_reported() {
    let mut poses = vec![0.0f32; FRAMES * 165];
    poses[170] = f32::NAN;
    let err = load_err(
        "nan",
        replace(
            good_npz(),
            "poses",
            Entry::F32(vec![FRAMES as u64, 165], poses),
        ),
    );
    assert!(
        matches!(&err, DataError::Array { issue: ArrayIssue::NonFinite { key, index: 170, .. }, .. } if key == "poses"),
        "{err}"
    );
    let mut trans = vec![0.0f64; FRAMES * 3];
    trans[4] = f64::INFINITY;
    let err = load_err(
        "inf",
        replace(
            good_npz(),
            "trans",
            Entry::F64(vec![FRAMES as u64, 3], trans),
        ),
    );
    assert!(
        matches!(
            &err,
            DataError::Array {
                issue: ArrayIssue::NonFinite { index: 4, .. },
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn length_mismatch_is_reported() {
    let err = load_err(
        "length",
        replace(
            good_npz(),
            "expressions",
            Entry::F64(vec![FRAMES as u64 - 1, 100], vec![0.0; (FRAMES - 1) * 100]),
        ),
    );
    assert!(
        matches!(
            err,
            DataError::LengthMismatch {
                poses: FRAMES,
                expressions: 44,
                trans: FRAMES,
                ..
            }
        ),
        "{err}"
    );
}

#[test]
fn wrong_frame_rate_is_reported() {
    let err = load_err(
        "fps",
        replace(
            good_npz(),
            "mocap_frame_rate",
            Entry::I64(vec![], vec![120]),
        ),
    );
    assert!(
        matches!(err, DataError::FrameRate { found: 120.0, .. }),
        "{err}"
    );
}

#[test]
fn not_an_npz_is_reported() {
    let dir = root("not-npz");
    let ds = Beat2::new(&dir);
    std::fs::write(ds.npz_path("4_lawrence_0_1_1"), b"PK but not really").unwrap();
    write_wav(&ds.wav_path("4_lawrence_0_1_1"), PCM16, 16000);
    let err = ds
        .load_sequence("4_lawrence_0_1_1", &LoadOptions::default())
        .unwrap_err();
    assert!(
        matches!(&err, DataError::Read { path, .. } if path.ends_with("4_lawrence_0_1_1.npz")),
        "{err}"
    );
    let err = ds
        .load_sequence("4_absent_0_1_1", &LoadOptions::default())
        .unwrap_err();
    assert!(matches!(err, DataError::Read { .. }), "{err}");
    std::fs::remove_dir_all(dir).unwrap();
}

fn wav_err(name: &str, write: impl FnOnce(&Path)) -> DataError {
    let dir = root(name);
    let ds = Beat2::new(&dir);
    write_npz(&ds.npz_path("3_solomon_0_1_1"), &good_npz());
    write(&ds.wav_path("3_solomon_0_1_1"));
    let err = ds
        .load_sequence("3_solomon_0_1_1", &LoadOptions::default())
        .unwrap_err();
    assert!(
        err.to_string().contains("3_solomon_0_1_1.wav"),
        "the error names the file: {err}"
    );
    std::fs::remove_dir_all(dir).unwrap();
    err
}

#[test]
fn wrong_sample_rate_is_reported() {
    let err = wav_err("rate", |p| {
        write_wav(
            p,
            hound::WavSpec {
                sample_rate: 22050,
                ..PCM16
            },
            22050,
        )
    });
    assert!(
        matches!(err, DataError::SampleRate { found: 22050, .. }),
        "{err}"
    );
}

#[test]
fn stereo_wav_is_reported() {
    let err = wav_err("stereo", |p| {
        write_wav(
            p,
            hound::WavSpec {
                channels: 2,
                ..PCM16
            },
            16000,
        )
    });
    assert!(matches!(err, DataError::Channels { found: 2, .. }), "{err}");
}

#[test]
fn corrupt_wav_is_reported() {
    let err = wav_err("corrupt", |p| {
        std::fs::write(p, b"RIFF\x10\x00\x00\x00WAVEjunkjunkjunk").unwrap()
    });
    assert!(matches!(err, DataError::Wav { .. }), "{err}");
    // A valid header whose data chunk is cut short.
    let err = wav_err("truncated", |p| {
        write_wav(p, PCM16, 16000);
        let bytes = std::fs::read(p).unwrap();
        std::fs::write(p, &bytes[..bytes.len() - 1001]).unwrap();
    });
    assert!(matches!(err, DataError::Wav { .. }), "{err}");
}

/// Every integer width and 32-bit float decode to `[-1, 1]` with the `2^-(bits-1)` scale.
#[test]
fn wav_sample_formats_are_normalised() {
    let dir = root("formats");
    let int = |bits| hound::WavSpec {
        bits_per_sample: bits,
        ..PCM16
    };
    let float = hound::WavSpec {
        bits_per_sample: 32,
        sample_format: hound::SampleFormat::Float,
        ..PCM16
    };
    for (name, spec, raw, expected) in [
        ("i8.wav", int(8), 64i64, 0.5f32),
        ("i16.wav", int(16), -16384, -0.5),
        ("i24.wav", int(24), 1 << 22, 0.5),
        ("i32.wav", int(32), -(1 << 30), -0.5),
        ("f32.wav", float, 0, 0.25),
    ] {
        let path = dir.join(name);
        let mut w = hound::WavWriter::create(&path, spec).unwrap();
        match spec.sample_format {
            hound::SampleFormat::Float => w.write_sample(expected).unwrap(),
            hound::SampleFormat::Int => w.write_sample(raw as i32).unwrap(),
        }
        w.write_sample(0i32).ok();
        w.finalize().unwrap();
        let x = read_wav_16k_mono(&path).unwrap();
        assert_eq!(x[0], expected, "{name}");
    }
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn bad_textgrid_is_reported() {
    let dir = root("textgrid");
    let ds = Beat2::new(&dir);
    synthetic(&ds, "3_solomon_0_1_1", &good_npz());
    let cut = &TEXTGRID[..TEXTGRID.find("intervals [4]").unwrap()];
    std::fs::write(ds.textgrid_path("3_solomon_0_1_1"), cut).unwrap();
    let opts = LoadOptions {
        vocab: Some(Vocab::new()),
        ..LoadOptions::default()
    };
    match ds.load_sequence("3_solomon_0_1_1", &opts).unwrap_err() {
        DataError::TextGrid { path, line, reason } => {
            assert!(path.ends_with("3_solomon_0_1_1.TextGrid"));
            assert!(
                line > 20 && reason.contains("unexpected end of file"),
                "{line}: {reason}"
            );
        }
        other => panic!("{other}"),
    }
    std::fs::write(
        ds.textgrid_path("3_solomon_0_1_1"),
        "File type = \"ooTextFile\"\nObject class = \"Pitch\"\n",
    )
    .unwrap();
    assert!(matches!(
        ds.load_sequence("3_solomon_0_1_1", &opts),
        Err(DataError::TextGrid { line: 2, .. })
    ));
    assert!(matches!(
        TextGrid::read(dir.join("absent.TextGrid")),
        Err(DataError::Read { .. })
    ));
    // Without a vocabulary the TextGrid is not read, so the take loads.
    assert!(
        ds.load_sequence("3_solomon_0_1_1", &LoadOptions::default())
            .is_ok()
    );
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn bad_id_is_reported() {
    let dir = root("ids");
    let ds = Beat2::new(&dir);
    for id in ["scott_0_1_1", "26_x_0_1_1"] {
        let err = ds.load_sequence(id, &LoadOptions::default()).unwrap_err();
        assert!(
            matches!(&err, DataError::BadId { id: bad, .. } if bad == id),
            "{err}"
        );
    }
    std::fs::remove_dir_all(dir).unwrap();
}

/// With `skip_bad`, bad takes are returned with their reasons and the good ones load; without
/// it the first bad take's error comes back.
#[test]
fn skip_bad_returns_the_reasons() {
    let (dir, ds) = real_root("skip");
    let mut poses = vec![0.0f32; FRAMES * 165];
    poses[0] = f32::INFINITY;
    synthetic(
        &ds,
        "3_solomon_0_1_1",
        &replace(
            good_npz(),
            "poses",
            Entry::F32(vec![FRAMES as u64, 165], poses),
        ),
    );
    synthetic(&ds, "4_lawrence_0_1_1", &good_npz());
    let ids = [ID, "3_solomon_0_1_1", "2_scott_0_1_2", "4_lawrence_0_1_1"];

    let opts = LoadOptions {
        skip_bad: true,
        ..LoadOptions::default()
    };
    let loaded = ds.load(&ids, &opts).unwrap();
    let good: Vec<&str> = loaded.sequences.iter().map(|s| s.id.as_str()).collect();
    assert_eq!(good, [ID, "4_lawrence_0_1_1"]);
    assert_eq!(loaded.skipped.len(), 2);
    assert_eq!(loaded.skipped[0].id, "3_solomon_0_1_1");
    assert!(matches!(
        loaded.skipped[0].error,
        DataError::Array {
            issue: ArrayIssue::NonFinite { .. },
            ..
        }
    ));
    assert_eq!(loaded.skipped[1].id, "2_scott_0_1_2");
    assert!(
        matches!(loaded.skipped[1].error, DataError::Read { .. }),
        "missing files"
    );

    let err = ds.load(&ids, &LoadOptions::default()).unwrap_err();
    assert!(matches!(
        err,
        DataError::Array {
            issue: ArrayIssue::NonFinite { .. },
            ..
        }
    ));
    // At the crate boundary it is a ModelError.
    let err: ModelError = err.into();
    assert!(
        matches!(err, ModelError::Data(_)) && err.to_string().contains("3_solomon_0_1_1.npz"),
        "{err}"
    );
    std::fs::remove_dir_all(dir).unwrap();
}

/// The motion reader alone gives the arrays of the real take.
#[test]
fn motion_npz_reader() {
    let m = beat2::read_smplx_npz(Path::new(SAMPLE_DIR).join(format!("{ID}.npz"))).unwrap();
    assert_eq!(
        (
            m.frames,
            m.poses.len(),
            m.expressions.len(),
            m.trans.len(),
            m.betas.len()
        ),
        (1906, 1906 * 165, 190_600, 5718, 300)
    );
    assert!(
        (m.trans[1] - 1.288).abs() < 1e-3,
        "absolute trans y {}",
        m.trans[1]
    );
}
