//! Unit tests of the npz, BVH and glTF exports.

#![allow(clippy::unwrap_used)]

use super::*;

fn frame(index: u64, seed: f32) -> Frame {
    Frame {
        index,
        time_code: index * 1600 / 3,
        poses: std::array::from_fn(|i| ((i as f32 + seed) * 0.37).sin() * 1.2),
        expressions: (0..NUM_EXPRESSIONS)
            .map(|i| (i as f32 * 0.1 + seed).cos())
            .collect(),
        trans: [0.1 * seed, 0.9, -0.05],
        contacts: [1.0, 1.0, 0.0, 0.0],
    }
}

fn rot(axis: usize, deg: f64) -> [[f64; 3]; 3] {
    let (s, c) = deg.to_radians().sin_cos();
    match axis {
        0 => [[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]],
        1 => [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]],
        _ => [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
    }
}

fn mul(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let mut m = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            m[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

#[test]
fn euler_zyx_recomposes_the_rotation() {
    for k in 0..200 {
        let aa = [
            ((k * 7) as f32 * 0.13).sin() * 3.0,
            ((k * 3) as f32 * 0.29).cos() * 2.0,
            (k as f32 * 0.41).sin(),
        ];
        let m = axis_angle_to_matrix_f64(aa);
        let [z, y, x] = matrix_to_euler_zyx(&m);
        let back = mul(&mul(&rot(2, z), &rot(1, y)), &rot(0, x));
        for i in 0..3 {
            for j in 0..3 {
                assert!((back[i][j] - m[i][j]).abs() < 1e-6, "aa {aa:?}");
            }
        }
    }
    // Gimbal lock: y = ±90°.
    let m = mul(&rot(2, 30.0), &rot(1, 90.0));
    let [z, y, x] = matrix_to_euler_zyx(&m);
    let back = mul(&mul(&rot(2, z), &rot(1, y)), &rot(0, x));
    assert!((y - 90.0).abs() < 1e-6);
    assert!(
        back.iter()
            .flatten()
            .zip(m.iter().flatten())
            .all(|(a, b)| (a - b).abs() < 1e-6)
    );
}

#[test]
fn axis_angle_matches_the_model_rotation() {
    let aa = [0.3f32, -1.1, 0.7];
    let a = axis_angle_to_matrix_f64(aa);
    let b = mambatalk_model::rotation::axis_angle_to_matrix(aa);
    for i in 0..3 {
        for j in 0..3 {
            assert!((a[i][j] - f64::from(b[i][j])).abs() < 1e-5);
        }
    }
}

#[test]
fn unwrap_keeps_curves_continuous() {
    assert_eq!(unwrap_degrees(-179.0, 179.0), 181.0);
    assert_eq!(unwrap_degrees(179.0, -179.0), -181.0);
    assert_eq!(unwrap_degrees(10.0, 0.0), 10.0);
    assert_eq!(unwrap_degrees(10.0, 725.0), 730.0);
}

#[test]
fn bvh_has_the_smplx_hierarchy_and_one_line_per_frame() {
    let frames: Vec<Frame> = (0..5).map(|i| frame(i, i as f32)).collect();
    let text = bvh_smplx(&frames, &Skeleton::default_smplx()).unwrap();
    assert!(text.starts_with("HIERARCHY\nROOT pelvis\n{\n\tOFFSET 0.000000 0.000000 0.000000\n"));
    assert_eq!(text.matches("ROOT ").count(), 1);
    assert_eq!(text.matches("JOINT ").count(), NUM_JOINTS - 1);
    assert_eq!(text.matches('{').count(), text.matches('}').count());
    let (hierarchy, motion) = text.split_once("MOTION\n").unwrap();
    let channels: usize = hierarchy
        .lines()
        .filter_map(|l| l.trim().strip_prefix("CHANNELS "))
        .map(|c| {
            c.split_whitespace()
                .next()
                .unwrap()
                .parse::<usize>()
                .unwrap()
        })
        .sum();
    assert_eq!(channels, 6 + 3 * (NUM_JOINTS - 1));
    let mut lines = motion.lines();
    assert_eq!(lines.next(), Some("Frames: 5"));
    assert_eq!(lines.next(), Some("Frame Time: 0.0333333"));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(' ').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 5);
    assert!(
        rows.iter()
            .all(|r| r.len() == channels && r.iter().all(|v| v.is_finite()))
    );
    // Root position = rest pelvis + trans.
    let rest = Skeleton::default_smplx().rest()[0];
    assert!((rows[2][0] - f64::from(rest[0] + 0.2)).abs() < 1e-5);
    assert!((rows[2][1] - f64::from(rest[1] + 0.9)).abs() < 1e-5);
    // Every joint's ZYX channels recompose its axis-angle rotation.
    let order = bvh_order(Skeleton::default_smplx().parents());
    for (pos, &(j, _, _)) in order.iter().enumerate() {
        let at = if pos == 0 { 3 } else { 6 + 3 * (pos - 1) };
        let [z, y, x] = [rows[3][at], rows[3][at + 1], rows[3][at + 2]];
        let m = mul(&mul(&rot(2, z), &rot(1, y)), &rot(0, x));
        let p = &frames[3].poses;
        let want = axis_angle_to_matrix_f64([p[3 * j], p[3 * j + 1], p[3 * j + 2]]);
        assert!(
            m.iter()
                .flatten()
                .zip(want.iter().flatten())
                .all(|(a, b)| (a - b).abs() < 1e-3),
            "joint {j}"
        );
    }
}

#[test]
fn bvh_of_no_frames_is_valid() {
    let text = bvh_smplx(&[], &Skeleton::default_smplx()).unwrap();
    assert!(text.ends_with("MOTION\nFrames: 0\nFrame Time: 0.0333333\n"));
}

#[test]
fn npz_has_the_beat2_keys_shapes_and_dtypes() {
    let frames: Vec<Frame> = (0..7).map(|i| frame(i, i as f32 * 0.5)).collect();
    let bytes = npz_beat2(&frames).unwrap();
    let mut npz = npyz::npz::NpzArchive::new(Cursor::new(bytes)).unwrap();
    let mut names: Vec<String> = npz.array_names().map(str::to_owned).collect();
    names.sort();
    assert_eq!(
        names,
        [
            "betas",
            "expressions",
            "gender",
            "mocap_frame_rate",
            "model",
            "poses",
            "trans"
        ]
    );
    let poses = npz.by_name("poses").unwrap().unwrap();
    assert_eq!(poses.shape(), &[7, 165]);
    assert_eq!(poses.dtype().descr(), "'<f4'");
    let poses: Vec<f32> = poses.into_vec().unwrap();
    assert_eq!(&poses[165..330], &frames[1].poses[..]);
    let expr = npz.by_name("expressions").unwrap().unwrap();
    assert_eq!(expr.shape(), &[7, 100]);
    let expr: Vec<f64> = expr.into_vec().unwrap();
    assert_eq!(expr[100] as f32, frames[1].expressions[0]);
    let trans = npz.by_name("trans").unwrap().unwrap();
    assert_eq!(trans.shape(), &[7, 3]);
    assert_eq!(
        trans.into_vec::<f64>().unwrap()[3] as f32,
        frames[1].trans[0]
    );
    let betas = npz.by_name("betas").unwrap().unwrap();
    assert_eq!(betas.shape(), &[300]);
    assert!(betas.into_vec::<f32>().unwrap().iter().all(|&b| b == 0.0));
    let gender = npz.by_name("gender").unwrap().unwrap();
    assert_eq!(gender.shape(), &[] as &[u64]);
    assert_eq!(gender.into_vec::<String>().unwrap(), ["neutral"]);
    let model = npz.by_name("model").unwrap().unwrap();
    assert_eq!(model.into_vec::<String>().unwrap(), ["smplx2020"]);
    let rate = npz.by_name("mocap_frame_rate").unwrap().unwrap();
    assert_eq!(rate.into_vec::<i32>().unwrap(), [30]);
}

#[test]
fn bad_frames_are_errors_not_panics() {
    let mut f = frame(0, 0.0);
    f.expressions.pop();
    assert!(matches!(
        npz_beat2(&[f.clone()]),
        Err(ExportError::Shape {
            what: "expressions",
            ..
        })
    ));
    assert!(bvh_smplx(&[f], &Skeleton::default_smplx()).is_err());
    let mut f = frame(0, 0.0);
    f.trans[1] = f32::NAN;
    assert!(matches!(
        npz_beat2(&[f]),
        Err(ExportError::NonFinite { what: "trans", .. })
    ));
}

#[test]
fn glb_chunks_are_padded_to_four_bytes() {
    let out = gltf::glb(b"{}".to_vec(), vec![1, 2, 3, 4, 5]);
    assert_eq!(&out[..4], b"glTF");
    assert_eq!(out.len(), 12 + 8 + 4 + 8 + 8);
    assert_eq!(u32::from_le_bytes(out[8..12].try_into().unwrap()), 40);
    assert_eq!(&out[20..24], b"{}  ");
    assert_eq!(&out[32..40], &[1, 2, 3, 4, 5, 0, 0, 0]);
}

#[test]
fn gltf_exports_refuse_no_frames_and_bad_shapes() {
    let skeleton = Skeleton::default_smplx();
    assert!(matches!(
        gltf::glb_smplx(&[], &skeleton),
        Err(ExportError::Empty)
    ));
    assert!(matches!(
        vrma::vrma(&[], &skeleton),
        Err(ExportError::Empty)
    ));
    let mut bad = frame(0, 1.0);
    bad.trans[1] = f32::NAN;
    assert!(matches!(
        vrma::vrma(&[bad], &skeleton),
        Err(ExportError::NonFinite { .. })
    ));
    let frames = [frame(0, 1.0), frame(1, 2.0)];
    assert!(gltf::glb_smplx(&frames, &skeleton).is_ok());
    assert!(vrma::vrma(&frames, &skeleton).is_ok());
}

#[test]
fn vrma_bone_nodes_skip_the_eyes() {
    let nodes = vrma::bone_nodes();
    assert_eq!(nodes.iter().flatten().count(), 53);
    assert_eq!(nodes[0], Some(0));
    assert_eq!(nodes[23], None);
    assert_eq!(nodes[24], None);
    assert_eq!(nodes[25], Some(23));
    assert_eq!(nodes[54], Some(52));
}
