//! Motion file encoders of `POST /v1/generate`: the BEAT2 `.npz` layout, a BVH of the
//! SMPL-X skeleton, and glTF binaries ([`gltf`]: the SMPL-X skeleton; [`vrma`]: VRM
//! Animation). Pure functions over model [`Frame`]s, no I/O.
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
use mambatalk_protocol::rotation::axis_angle_to_matrix_f64;
use npyz::WriterBuilder;
use thiserror::Error;

/// Frames per second of every export (`mocap_frame_rate`, BVH `Frame Time`).
pub const EXPORT_FPS: u32 = mambatalk_model::motion::FPS as u32;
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
    /// A glTF file needs at least one frame (an animation sampler needs a keyframe).
    #[error("no frames to animate")]
    Empty,
    /// The glTF JSON could not be serialised.
    #[error("glTF JSON: {0}")]
    Json(String),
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
    let order = bvh_order(skeleton.parents());
    let mut out = String::with_capacity(8192 + frames.len() * 1400);
    bvh_hierarchy(&mut out, skeleton, &order);
    bvh_motion(&mut out, frames, skeleton, &order);
    Ok(out)
}

/// The `HIERARCHY` section: the joints in `order` (joint, depth, has children), rest offsets
/// in metres, an end site on every leaf.
fn bvh_hierarchy(out: &mut String, skeleton: &Skeleton, order: &[(usize, usize, bool)]) {
    let parents = skeleton.parents();
    let rest = skeleton.rest();
    out.push_str("HIERARCHY\n");
    // Close the blocks of the joints we leave when going from depth `from` up to depth `to`.
    let close = |out: &mut String, from: usize, to: usize| {
        for d in (to..from).rev() {
            let _ = writeln!(out, "{}}}", "\t".repeat(d));
        }
    };
    let mut prev_depth: Option<usize> = None;
    for &(j, depth, has_children) in order {
        if let Some(p) = prev_depth {
            close(out, p + 1, depth);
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
        close(out, p + 1, 0);
    }
}

/// The `MOTION` section: one line per frame, root position (metres) then every joint's
/// ZYX Euler angles in degrees (hand poses with the skeleton's mean hand pose added),
/// unwrapped to stay continuous from frame to frame.
fn bvh_motion(
    out: &mut String,
    frames: &[Frame],
    skeleton: &Skeleton,
    order: &[(usize, usize, bool)],
) {
    let parents = skeleton.parents();
    let rest = skeleton.rest();
    let hand_mean = skeleton.hand_mean();
    let first_hand = NUM_JOINTS - hand_mean.len() / 3;
    let _ = writeln!(
        out,
        "MOTION\nFrames: {}\nFrame Time: {BVH_FRAME_TIME}",
        frames.len()
    );
    let mut previous: Vec<[f64; 3]> = vec![[0.0; 3]; NUM_JOINTS];
    for (k, f) in frames.iter().enumerate() {
        let mut line = String::with_capacity(1400);
        for &(j, _, _) in order {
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
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn vec3(v: [f32; 3]) -> String {
    format!("{:.6} {:.6} {:.6}", v[0], v[1], v[2])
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

pub mod gltf;
#[cfg(test)]
mod tests;
pub mod vrma;
