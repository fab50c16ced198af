//! Motion file encoders of `POST /v1/generate`: the BEAT2 `.npz` layout and a BVH of the
//! SMPL-X skeleton. Pure functions over model [`Frame`]s, no I/O.
//!
//! # npz (BEAT2 layout)
//!
//! An uncompressed zip of `.npy` arrays, exactly the keys, shapes and dtypes of the BEAT2
//! `smplxflame_30` files, so `np.load` and the BEAT2 / EMAGE / MambaTalk renderers read it:
//!
//! | key                | dtype  | shape      | content                                   |
//! |--------------------|--------|------------|-------------------------------------------|
//! | `poses`            | `<f4`  | `[T, 165]` | SMPL-X axis-angle, 55 joints × 3 (radians) |
//! | `expressions`      | `<f8`  | `[T, 100]` | FLAME expression coefficients              |
//! | `trans`            | `<f8`  | `[T, 3]`   | global translation (metres)                |
//! | `betas`            | `<f4`  | `[300]`    | body shape: zeros (the neutral body)       |
//! | `model`            | `<U9`  | `()`       | `"smplx2020"`                              |
//! | `gender`           | `<U7`  | `()`       | `"neutral"`                                |
//! | `mocap_frame_rate` | `<i4`  | `()`       | `30`                                       |
//!
//! # BVH
//!
//! The 55-joint SMPL-X hierarchy (names and parents of [`mambatalk_model::skeleton`]) with the
//! rest offsets of a [`Skeleton`] (metres, y up, as SMPL-X). Joints are written depth-first,
//! children in ascending joint index; every leaf joint gets an `End Site` half its own bone
//! long. The root (`pelvis`) has `OFFSET 0 0 0` and the channels
//! `Xposition Yposition Zposition Zrotation Yrotation Xrotation`, its position being the
//! absolute pelvis position `rest[0] + trans`; every other joint has
//! `Zrotation Yrotation Xrotation`. Rotation channels are in degrees; the local rotation is
//! `R = Rz(z) · Ry(y) · Rx(x)` (intrinsic Z, then Y, then X; column vectors), which equals the
//! joint's SMPL-X axis-angle rotation (plus the skeleton's mean hand pose on the hands).
//! Angles are unwrapped frame to frame (multiples of 360° added) so that curves stay
//! continuous. `Frame Time: 0.0333333` (30 fps).

use std::fmt::Write as _;
use std::io::Cursor;

use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::skeleton::{JOINT_NAMES, NUM_EXPRESSIONS, NUM_JOINTS, POSE_AA_DIMS};
use mambatalk_model::stream::session::Frame;
use npyz::WriterBuilder;
use thiserror::Error;

/// Frames per second of every export (`mocap_frame_rate`, BVH `Frame Time`).
pub const EXPORT_FPS: u32 = 30;
/// Length of the BEAT2 `betas` vector.
pub const NUM_BETAS: usize = 300;
/// The BEAT2 `model` string.
pub const SMPLX_MODEL: &str = "smplx2020";
/// The BEAT2 `gender` string.
pub const SMPLX_GENDER: &str = "neutral";
/// The `Frame Time` line of the BVH files (seconds per frame, as most tools write 30 fps).
pub const BVH_FRAME_TIME: &str = "0.0333333";
/// The rotation channels of every BVH joint, in order.
pub const BVH_ROTATION_CHANNELS: &str = "Zrotation Yrotation Xrotation";

/// What can go wrong while encoding.
#[derive(Debug, Error)]
pub enum ExportError {
    /// A frame does not have the SMPL-X shape (165 pose values, 100 expressions).
    #[error("frame {index}: {what} has {found} values, expected {expected}")]
    Shape {
        /// Position of the frame in the sequence.
        index: usize,
        /// Which field.
        what: &'static str,
        /// Values expected.
        expected: usize,
        /// Values found.
        found: usize,
    },
    /// A value is NaN or infinite.
    #[error("frame {index}: a value of `{what}` is not finite")]
    NonFinite {
        /// Position of the frame in the sequence.
        index: usize,
        /// Which field.
        what: &'static str,
    },
    /// Writing the archive failed (only for impossible sizes: it is written to memory).
    #[error("npz writer: {0}")]
    Npz(#[from] std::io::Error),
    /// The zip container failed.
    #[error("zip writer: {0}")]
    Zip(String),
}

/// Checks that every frame has the SMPL-X shape and finite values.
fn check_frames(frames: &[Frame]) -> Result<(), ExportError> {
    for (index, f) in frames.iter().enumerate() {
        if f.poses.len() != POSE_AA_DIMS {
            return Err(ExportError::Shape {
                index,
                what: "poses",
                expected: POSE_AA_DIMS,
                found: f.poses.len(),
            });
        }
        if f.expressions.len() != NUM_EXPRESSIONS {
            return Err(ExportError::Shape {
                index,
                what: "expressions",
                expected: NUM_EXPRESSIONS,
                found: f.expressions.len(),
            });
        }
        for (what, values) in [
            ("poses", &f.poses[..]),
            ("expressions", &f.expressions[..]),
            ("trans", &f.trans[..]),
        ] {
            if values.iter().any(|v| !v.is_finite()) {
                return Err(ExportError::NonFinite { index, what });
            }
        }
    }
    Ok(())
}

/// Encodes frames as a BEAT2-layout `.npz` (see the module docs).
///
/// Shapes: `frames [T]` (each `poses [165]`, `expressions [100]`, `trans [3]`) -> the bytes of
/// a zip archive with `poses [T, 165]`, `expressions [T, 100]`, `trans [T, 3]`, `betas [300]`.
pub fn npz_beat2(frames: &[Frame]) -> Result<Vec<u8>, ExportError> {
    check_frames(frames)?;
    let t = frames.len() as u64;
    let options = npyz::zip::write::FileOptions::default()
        .compression_method(npyz::zip::CompressionMethod::Stored);
    let mut npz = npyz::npz::NpzWriter::new(Cursor::new(Vec::new()));

    let mut w = npz
        .array::<f32>("poses", options)?
        .default_dtype()
        .shape(&[t, POSE_AA_DIMS as u64])
        .begin_nd()?;
    w.extend(frames.iter().flat_map(|f| f.poses.iter().copied()))?;
    w.finish()?;

    let mut w = npz
        .array::<f64>("expressions", options)?
        .default_dtype()
        .shape(&[t, NUM_EXPRESSIONS as u64])
        .begin_nd()?;
    w.extend(
        frames
            .iter()
            .flat_map(|f| f.expressions.iter().map(|&v| f64::from(v))),
    )?;
    w.finish()?;

    let mut w = npz
        .array::<f64>("trans", options)?
        .default_dtype()
        .shape(&[t, 3])
        .begin_nd()?;
    w.extend(
        frames
            .iter()
            .flat_map(|f| f.trans.iter().map(|&v| f64::from(v))),
    )?;
    w.finish()?;

    let mut w = npz
        .array::<f32>("betas", options)?
        .default_dtype()
        .shape(&[NUM_BETAS as u64])
        .begin_nd()?;
    w.extend(std::iter::repeat_n(0.0f32, NUM_BETAS))?;
    w.finish()?;

    for (key, text) in [("model", SMPLX_MODEL), ("gender", SMPLX_GENDER)] {
        let dtype = unicode_dtype(text.chars().count())?;
        let mut w = npz
            .array::<str>(key, options)?
            .dtype(dtype)
            .shape(&[])
            .begin_nd()?;
        w.push(text)?;
        w.finish()?;
    }

    let mut w = npz
        .array::<i32>("mocap_frame_rate", options)?
        .default_dtype()
        .shape(&[])
        .begin_nd()?;
    w.push(&(EXPORT_FPS as i32))?;
    w.finish()?;

    let cursor = npz
        .zip_writer()
        .finish()
        .map_err(|e| ExportError::Zip(e.to_string()))?;
    Ok(cursor.into_inner())
}

/// The numpy dtype of a little-endian unicode string of `chars` code points (`<U{chars}`).
fn unicode_dtype(chars: usize) -> Result<npyz::DType, ExportError> {
    let type_str: npyz::TypeStr =
        format!("<U{chars}")
            .parse()
            .map_err(|e: npyz::ParseTypeStrError| {
                ExportError::Npz(std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    e.to_string(),
                ))
            })?;
    Ok(npyz::DType::Plain(type_str))
}

/// Joints in BVH (depth-first) order, each with its depth, and whether it has children.
fn bvh_order(parents: &[i32; NUM_JOINTS]) -> Vec<(usize, usize, bool)> {
    let children =
        |j: usize| (0..NUM_JOINTS).filter(move |&c| usize::try_from(parents[c]).ok() == Some(j));
    let mut order = Vec::with_capacity(NUM_JOINTS);
    // (joint, depth), popped from the back: push children in reverse to visit them ascending.
    let mut stack: Vec<(usize, usize)> = (0..NUM_JOINTS)
        .filter(|&j| parents[j] < 0)
        .rev()
        .map(|j| (j, 0))
        .collect();
    while let Some((j, depth)) = stack.pop() {
        let kids: Vec<usize> = children(j).collect();
        order.push((j, depth, !kids.is_empty()));
        stack.extend(kids.into_iter().rev().map(|c| (c, depth + 1)));
    }
    order
}

/// Encodes frames as a BVH file of the SMPL-X skeleton (see the module docs).
///
/// Shapes: `frames [T]` (each `poses [165]`, `trans [3]`) -> text with 55 joints and
/// `6 + 54 × 3 = 168` channels per frame line.
pub fn bvh_smplx(frames: &[Frame], skeleton: &Skeleton) -> Result<String, ExportError> {
    check_frames(frames)?;
    let parents = skeleton.parents();
    let rest = skeleton.rest();
    let hand_mean = skeleton.hand_mean();
    let first_hand = NUM_JOINTS - hand_mean.len() / 3;
    let order = bvh_order(parents);

    let mut out = String::with_capacity(8192 + frames.len() * 1400);
    out.push_str("HIERARCHY\n");
    // Close the blocks of the joints we leave when going from depth `from` up to depth `to`.
    let close = |out: &mut String, from: usize, to: usize| {
        for d in (to..from).rev() {
            let _ = writeln!(out, "{}}}", "\t".repeat(d));
        }
    };
    let mut prev_depth: Option<usize> = None;
    for &(j, depth, has_children) in &order {
        if let Some(p) = prev_depth {
            close(&mut out, p + 1, depth);
        }
        let indent = "\t".repeat(depth);
        let (keyword, offset, channels) = match usize::try_from(parents[j]) {
            Err(_) => (
                "ROOT",
                [0.0f32; 3],
                format!("6 Xposition Yposition Zposition {BVH_ROTATION_CHANNELS}"),
            ),
            Ok(p) => (
                "JOINT",
                sub(rest[j], rest[p]),
                format!("3 {BVH_ROTATION_CHANNELS}"),
            ),
        };
        let _ = writeln!(out, "{indent}{keyword} {}", JOINT_NAMES[j]);
        let _ = writeln!(out, "{indent}{{");
        let _ = writeln!(out, "{indent}\tOFFSET {}", vec3(offset));
        let _ = writeln!(out, "{indent}\tCHANNELS {channels}");
        if !has_children {
            // A leaf: an end site continuing its bone by half its length.
            let bone =
                usize::try_from(parents[j]).map_or([0.0, 0.1, 0.0], |p| sub(rest[j], rest[p]));
            let tip = [bone[0] * 0.5, bone[1] * 0.5, bone[2] * 0.5];
            let _ = writeln!(
                out,
                "{indent}\tEnd Site\n{indent}\t{{\n{indent}\t\tOFFSET {}\n{indent}\t}}",
                vec3(tip)
            );
        }
        prev_depth = Some(depth);
    }
    if let Some(p) = prev_depth {
        close(&mut out, p + 1, 0);
    }

    let _ = writeln!(
        out,
        "MOTION\nFrames: {}\nFrame Time: {BVH_FRAME_TIME}",
        frames.len()
    );
    let mut previous: Vec<[f64; 3]> = vec![[0.0; 3]; NUM_JOINTS];
    for (k, f) in frames.iter().enumerate() {
        let mut line = String::with_capacity(1400);
        for &(j, _, _) in &order {
            let mut aa = [f.poses[3 * j], f.poses[3 * j + 1], f.poses[3 * j + 2]];
            if j >= first_hand {
                for (i, a) in aa.iter_mut().enumerate() {
                    *a += hand_mean[3 * (j - first_hand) + i];
                }
            }
            let mut zyx = matrix_to_euler_zyx(&axis_angle_to_matrix_f64(aa));
            if k > 0 {
                for (angle, prev) in zyx.iter_mut().zip(previous[j]) {
                    *angle = unwrap_degrees(*angle, prev);
                }
            }
            previous[j] = zyx;
            if parents[j] < 0 {
                let p = [
                    rest[j][0] + f.trans[0],
                    rest[j][1] + f.trans[1],
                    rest[j][2] + f.trans[2],
                ];
                let _ = write!(line, "{:.6} {:.6} {:.6} ", p[0], p[1], p[2]);
            }
            let _ = write!(line, "{:.4} {:.4} {:.4} ", zyx[0], zyx[1], zyx[2]);
        }
        out.push_str(line.trim_end());
        out.push('\n');
    }
    Ok(out)
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn vec3(v: [f32; 3]) -> String {
    format!("{:.6} {:.6} {:.6}", v[0], v[1], v[2])
}

/// Axis-angle (radians, axis scaled by the angle) -> row-major rotation matrix (Rodrigues, f64).
pub fn axis_angle_to_matrix_f64(aa: [f32; 3]) -> [[f64; 3]; 3] {
    let v = [f64::from(aa[0]), f64::from(aa[1]), f64::from(aa[2])];
    let theta = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if theta < 1e-12 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let [x, y, z] = [v[0] / theta, v[1] / theta, v[2] / theta];
    let (s, c) = theta.sin_cos();
    let t = 1.0 - c;
    [
        [c + x * x * t, x * y * t - z * s, x * z * t + y * s],
        [y * x * t + z * s, c + y * y * t, y * z * t - x * s],
        [z * x * t - y * s, z * y * t + x * s, c + z * z * t],
    ]
}

/// Decomposes a rotation matrix as `R = Rz(z) · Ry(y) · Rx(x)`; returns `[z, y, x]` in degrees
/// (`y` in `[-90, 90]`; in gimbal lock, `x = 0`).
pub fn matrix_to_euler_zyx(m: &[[f64; 3]; 3]) -> [f64; 3] {
    let sy = (-m[2][0]).clamp(-1.0, 1.0);
    let y = sy.asin();
    let (z, x) = if sy.abs() < 1.0 - 1e-9 {
        (m[1][0].atan2(m[0][0]), m[2][1].atan2(m[2][2]))
    } else {
        // cos(y) = 0: only z ∓ x is defined; put it all in z.
        ((-m[0][1]).atan2(m[1][1]), 0.0)
    };
    [z.to_degrees(), y.to_degrees(), x.to_degrees()]
}

/// The angle equal to `angle` modulo 360° that is closest to `previous` (degrees).
pub fn unwrap_degrees(angle: f64, previous: f64) -> f64 {
    angle + 360.0 * ((previous - angle) / 360.0).round()
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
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
        assert!(
            text.starts_with("HIERARCHY\nROOT pelvis\n{\n\tOFFSET 0.000000 0.000000 0.000000\n")
        );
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
}
