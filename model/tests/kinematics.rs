//! Forward kinematics on the built-in skeleton, foot contacts, and the SMPL-X model loader on
//! small synthetic npz files.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use mambatalk_model::ModelError;
use mambatalk_model::kinematics::{HAND_MEAN_DIMS, Skeleton, foot_contacts};
use mambatalk_model::rotation::axis_angle_to_matrix;
use mambatalk_model::skeleton::{NUM_JOINTS, PARENTS, POSE_AA_DIMS};
use npyz::WriterBuilder;

/// Deterministic uniform numbers in `[-1, 1)` (64-bit LCG).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f32 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((self.0 >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

fn dist(a: [f32; 3], b: [f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn close(a: [f32; 3], b: [f32; 3], tol: f32) -> bool {
    dist(a, b) < tol
}

/// A fresh scratch directory under the system temp dir.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!(
        "mambatalk-kinematics-{}-{name}",
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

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

const V: usize = 80;
const S: usize = 4;

/// A small fake SMPL-X model: each joint regresses from two vertices, `S` shape directions.
fn fake_model(rng: &mut Lcg) -> Vec<(&'static str, Entry)> {
    let template: Vec<f32> = (0..V * 3).map(|_| rng.next()).collect();
    let shapedirs: Vec<f64> = (0..V * 3 * S).map(|_| 0.01 * rng.next() as f64).collect();
    let mut regressor = vec![0.0f64; NUM_JOINTS * V];
    for j in 0..NUM_JOINTS {
        regressor[j * V + j] = 0.25;
        regressor[j * V + (j + 7) % V] = 0.75;
    }
    let mut kintree: Vec<i64> = PARENTS.iter().map(|&p| p as i64).collect();
    kintree.extend(0..NUM_JOINTS as i64);
    let hand = |rng: &mut Lcg| (0..45).map(|_| 0.2 * rng.next()).collect::<Vec<f32>>();
    vec![
        ("v_template", Entry::F32(vec![V as u64, 3], template)),
        (
            "shapedirs",
            Entry::F64(vec![V as u64, 3, S as u64], shapedirs),
        ),
        (
            "J_regressor",
            Entry::F64(vec![NUM_JOINTS as u64, V as u64], regressor),
        ),
        (
            "kintree_table",
            Entry::I64(vec![2, NUM_JOINTS as u64], kintree),
        ),
        ("hands_meanl", Entry::F32(vec![45], hand(rng))),
        ("hands_meanr", Entry::F32(vec![45], hand(rng))),
        ("gender", Entry::Str("neutral")),
    ]
}

fn f32s(entries: &[(&str, Entry)], key: &str) -> Vec<f32> {
    match &entries.iter().find(|(k, _)| *k == key).unwrap().1 {
        Entry::F32(_, d) => d.clone(),
        Entry::F64(_, d) => d.iter().map(|&v| v as f32).collect(),
        _ => unreachable!(),
    }
}

/// The zero pose puts every joint at its rest position plus the translation.
#[test]
fn zero_pose_gives_the_rest_table() {
    let sk = Skeleton::default_smplx();
    let trans = [0.5, -0.25, 2.0];
    let joints = sk.forward(&[0.0; POSE_AA_DIMS], trans);
    assert_eq!(joints.len(), NUM_JOINTS);
    for (j, (p, r)) in joints.iter().zip(sk.rest()).enumerate() {
        assert!(
            close(
                *p,
                [r[0] + trans[0], r[1] + trans[1], r[2] + trans[2]],
                1e-6
            ),
            "joint {j}"
        );
    }
    // The documented frame: pelvis near (0.003, -0.351, 0.012), head above, feet below.
    assert!(close(sk.rest()[0], [0.0031, -0.3514, 0.0120], 1e-4));
    assert!(sk.rest()[15][1] > 0.2 && sk.rest()[10][1] < -1.2);
}

/// A 90 degree root rotation about y rotates every joint about the pelvis.
#[test]
fn root_rotation_rotates_all_joints() {
    let sk = Skeleton::default_smplx();
    let mut pose = [0.0; POSE_AA_DIMS];
    pose[1] = std::f32::consts::FRAC_PI_2;
    let trans = [1.0, 0.0, -1.0];
    let joints = sk.forward(&pose, trans);
    let rest = sk.rest();
    for j in 0..NUM_JOINTS {
        let d = [
            rest[j][0] - rest[0][0],
            rest[j][1] - rest[0][1],
            rest[j][2] - rest[0][2],
        ];
        // R_y(90°) maps (x, y, z) to (z, y, -x).
        let expected = [
            rest[0][0] + d[2] + trans[0],
            rest[0][1] + d[1] + trans[1],
            rest[0][2] - d[0] + trans[2],
        ];
        assert!(
            close(joints[j], expected, 1e-5),
            "joint {j}: {:?} vs {expected:?}",
            joints[j]
        );
    }
    // The left wrist (x > 0 at rest) now points along -z.
    assert!(joints[20][2] - joints[0][2] < -0.6);
}

/// Random poses move joints but keep every bone length.
#[test]
fn bone_lengths_are_preserved_under_random_poses() {
    let sk = Skeleton::default_smplx();
    let rest = sk.rest();
    let mut rng = Lcg(7);
    for _ in 0..20 {
        let pose: Vec<f32> = (0..POSE_AA_DIMS).map(|_| 2.0 * rng.next()).collect();
        let trans = [rng.next(), rng.next(), rng.next()];
        let joints = sk.forward(&pose, trans);
        for j in 1..NUM_JOINTS {
            let p = sk.parents()[j] as usize;
            let (posed, unposed) = (dist(joints[j], joints[p]), dist(rest[j], rest[p]));
            assert!(
                (posed - unposed).abs() < 1e-5,
                "bone {p}->{j}: {posed} vs {unposed}"
            );
        }
    }
}

/// Every parent comes before its children, and the tree is the SMPL-X one.
#[test]
fn parents_precede_children() {
    let sk = Skeleton::default_smplx();
    assert_eq!(sk.parents(), &PARENTS);
    assert_eq!(sk.parents()[0], -1);
    for j in 1..NUM_JOINTS {
        assert!((0..j as i32).contains(&sk.parents()[j]), "joint {j}");
    }
}

/// `forward_batch` equals per-frame `forward` and rejects inconsistent lengths.
#[test]
fn batch_matches_single_frames() {
    let sk = Skeleton::default_smplx();
    let mut rng = Lcg(11);
    let poses: Vec<f32> = (0..3 * POSE_AA_DIMS).map(|_| rng.next()).collect();
    let trans: Vec<f32> = (0..9).map(|_| rng.next()).collect();
    let batch = sk.forward_batch(&poses, &trans).unwrap();
    assert_eq!(batch.len(), 3 * NUM_JOINTS * 3);
    for t in 0..3 {
        let single: Vec<f32> = sk
            .forward(
                &poses[t * 165..(t + 1) * 165],
                [trans[3 * t], trans[3 * t + 1], trans[3 * t + 2]],
            )
            .into_iter()
            .flatten()
            .collect();
        assert_eq!(&batch[t * 165..(t + 1) * 165], &single[..]);
    }
    assert!(matches!(
        sk.forward_batch(&poses, &trans[..6]),
        Err(ModelError::Input(_))
    ));
    assert!(matches!(
        sk.forward_batch(&poses[..100], &trans[..3]),
        Err(ModelError::Input(_))
    ));
}

/// Contacts follow the per-frame displacement of joints 7, 8, 10, 11 against 0.01 m.
#[test]
fn foot_contacts_on_a_hand_built_trajectory() {
    let frames = 5;
    let mut pos = vec![0.0f32; frames * NUM_JOINTS * 3];
    let set = |pos: &mut Vec<f32>, t: usize, j: usize, x: f32| pos[(t * NUM_JOINTS + j) * 3] = x;
    // Left ankle (7) moves 2 cm per frame until frame 2, then stops.
    for (t, x) in [0.0, 0.02, 0.04, 0.04, 0.04].into_iter().enumerate() {
        set(&mut pos, t, 7, x);
    }
    // Right foot (11) creeps 5 mm per frame: always in contact.
    for t in 0..frames {
        set(&mut pos, t, 11, 0.005 * t as f32);
    }
    // Left foot (10) jumps once, between frames 3 and 4; another joint moving is ignored.
    set(&mut pos, 4, 10, 0.5);
    for t in 0..frames {
        set(&mut pos, t, 20, t as f32);
    }
    let c = foot_contacts(&pos, frames);
    assert_eq!(c.len(), frames * 4);
    let column = |k: usize| (0..frames).map(|t| c[4 * t + k]).collect::<Vec<_>>();
    assert_eq!(column(0), [0.0, 0.0, 1.0, 1.0, 1.0], "left ankle");
    assert_eq!(column(1), [1.0; 5], "right ankle");
    assert_eq!(
        column(2),
        [1.0, 1.0, 1.0, 0.0, 1.0],
        "left foot; the last frame is always 1"
    );
    assert_eq!(column(3), [1.0; 5], "right foot");
}

/// The loader computes `J_regressor · (v_template + shapedirs · betas)` and reads the tree and
/// hand means; string entries are ignored.
#[test]
fn smplx_npz_loader_on_a_synthetic_model() {
    let dir = scratch("loader");
    let path = dir.join("model.npz");
    let mut rng = Lcg(3);
    let entries = fake_model(&mut rng);
    write_npz(&path, &entries);
    let (template, dirs) = (f32s(&entries, "v_template"), f32s(&entries, "shapedirs"));
    let betas = [0.5f32, -1.0, 2.0, 0.25, 9.0]; // one more than S: ignored
    let expected = |with_betas: bool| -> Vec<[f32; 3]> {
        let vert = |v: usize, k: usize| {
            let shape: f32 = if with_betas {
                (0..S).map(|s| dirs[(v * 3 + k) * S + s] * betas[s]).sum()
            } else {
                0.0
            };
            template[v * 3 + k] + shape
        };
        (0..NUM_JOINTS)
            .map(|j| [0, 1, 2].map(|k| 0.25 * vert(j, k) + 0.75 * vert((j + 7) % V, k)))
            .collect()
    };

    let sk = Skeleton::from_smplx_npz(&path, None).unwrap();
    for (a, b) in sk.rest().iter().zip(expected(false)) {
        assert!(close(*a, b, 1e-6));
    }
    let shaped = Skeleton::from_smplx_npz(&path, Some(&betas)).unwrap();
    for (a, b) in shaped.rest().iter().zip(expected(true)) {
        assert!(close(*a, b, 1e-5));
    }
    assert_eq!(shaped.parents(), &PARENTS);
    let mut hand_mean = f32s(&entries, "hands_meanl");
    hand_mean.extend(f32s(&entries, "hands_meanr"));
    assert_eq!(shaped.hand_mean(), &hand_mean[..]);
    assert_eq!(shaped.hand_mean().len(), HAND_MEAN_DIMS);

    // The hand mean is added to the finger joints: a zero pose bends the fingers, so the
    // fingertips leave their rest positions while the wrist does not move.
    let joints = shaped.forward(&[0.0; POSE_AA_DIMS], [0.0; 3]);
    assert!(close(joints[20], shaped.rest()[20], 1e-6));
    assert!(!close(joints[27], shaped.rest()[27], 1e-4));
    let flat = Skeleton::new(shaped.rest().to_vec(), vec![0.0; HAND_MEAN_DIMS]).unwrap();
    let mut pose = [0.0; POSE_AA_DIMS];
    pose[75..].copy_from_slice(&hand_mean);
    assert_eq!(flat.forward(&pose, [0.0; 3]), joints);
    std::fs::remove_dir_all(&dir).unwrap();
}

fn file_error(result: Result<Skeleton, ModelError>) -> String {
    match result {
        Err(ModelError::File { reason, .. }) => reason,
        other => panic!("expected a file error, got {other:?}"),
    }
}

/// A model file without `J_regressor` names the key.
#[test]
fn smplx_npz_missing_key() {
    let dir = scratch("missing");
    let path = dir.join("model.npz");
    let entries: Vec<_> = fake_model(&mut Lcg(5))
        .into_iter()
        .filter(|(k, _)| *k != "J_regressor")
        .collect();
    write_npz(&path, &entries);
    let reason = file_error(Skeleton::from_smplx_npz(&path, None));
    assert!(reason.contains("missing array `J_regressor`"), "{reason}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Wrong shapes are reported with the expected and found dimensions.
#[test]
fn smplx_npz_wrong_shape() {
    let dir = scratch("shape");
    let path = dir.join("model.npz");
    let mut entries = fake_model(&mut Lcg(5));
    entries[0].1 = Entry::F32(vec![V as u64, 2], vec![0.0; V * 2]);
    write_npz(&path, &entries);
    let reason = file_error(Skeleton::from_smplx_npz(&path, None));
    assert!(
        reason.contains("`v_template` has shape [80, 2], expected [N, 3]"),
        "{reason}"
    );

    let mut entries = fake_model(&mut Lcg(5));
    entries[2].1 = Entry::F64(vec![20, V as u64], vec![0.0; 20 * V]);
    write_npz(&path, &entries);
    let reason = file_error(Skeleton::from_smplx_npz(&path, None));
    assert!(reason.contains("20 joints"), "{reason}");

    let mut entries = fake_model(&mut Lcg(5));
    let mut bad_tree: Vec<i64> = PARENTS.iter().map(|&p| p as i64).collect();
    bad_tree[5] = 9;
    bad_tree.extend(0..NUM_JOINTS as i64);
    entries[3].1 = Entry::I64(vec![2, NUM_JOINTS as u64], bad_tree);
    write_npz(&path, &entries);
    let reason = file_error(Skeleton::from_smplx_npz(&path, None));
    assert!(reason.contains("joint 5"), "{reason}");
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A non-numeric `J_regressor` (as a pickled sparse matrix would be) and a non-npz file are
/// clear errors.
#[test]
fn smplx_npz_bad_dtype_and_not_an_npz() {
    let dir = scratch("dtype");
    let path = dir.join("model.npz");
    let mut entries = fake_model(&mut Lcg(5));
    entries[2].1 = Entry::Str("sparse");
    write_npz(&path, &entries);
    let reason = file_error(Skeleton::from_smplx_npz(&path, None));
    assert!(
        reason.contains("`J_regressor` has dtype `<U6`, expected a dense numeric array"),
        "{reason}"
    );

    let junk = dir.join("junk.npz");
    std::fs::write(&junk, b"definitely not a zip archive").unwrap();
    let reason = file_error(Skeleton::from_smplx_npz(&junk, None));
    assert!(reason.contains("not a readable npz"), "{reason}");
    assert!(matches!(
        Skeleton::from_smplx_npz(dir.join("absent.npz"), None),
        Err(ModelError::File { .. })
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Rotations are composed along the chain: rotating the left shoulder moves only its arm.
#[test]
fn a_local_rotation_moves_only_descendants() {
    let sk = Skeleton::default_smplx();
    let mut pose = [0.0; POSE_AA_DIMS];
    pose[3 * 16 + 2] = 0.7; // left shoulder about z
    let joints = sk.forward(&pose, [0.0; 3]);
    let rest = sk.forward(&[0.0; POSE_AA_DIMS], [0.0; 3]);
    let r = axis_angle_to_matrix([0.0, 0.0, 0.7]);
    let s = rest[16];
    for j in 0..NUM_JOINTS {
        let mut a = j;
        let mut below_shoulder = false;
        while a != 0 {
            if a == 16 && j != 16 {
                below_shoulder = true;
            }
            a = PARENTS[a] as usize;
        }
        if below_shoulder {
            let d = [rest[j][0] - s[0], rest[j][1] - s[1], rest[j][2] - s[2]];
            let e = [0, 1, 2].map(|k| s[k] + r[k][0] * d[0] + r[k][1] * d[1] + r[k][2] * d[2]);
            assert!(close(joints[j], e, 1e-5), "joint {j}");
        } else {
            assert!(close(joints[j], rest[j], 1e-7), "joint {j} should not move");
        }
    }
}
