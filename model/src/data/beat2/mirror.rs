//! Left-right mirroring of SMPL-X poses (the training augmentation of mirrored takes).

use crate::skeleton::{JOINT_NAMES, NUM_JOINTS, POSE_AA_DIMS};

/// For each joint, its mirror joint (`left_*` <-> `right_*` by name; centre joints map to
/// themselves).
pub fn mirror_joints() -> [usize; NUM_JOINTS] {
    std::array::from_fn(|j| {
        let name = JOINT_NAMES[j];
        let other = match (name.strip_prefix("left_"), name.strip_prefix("right_")) {
            (Some(rest), _) => format!("right_{rest}"),
            (_, Some(rest)) => format!("left_{rest}"),
            _ => return j,
        };
        JOINT_NAMES.iter().position(|n| *n == other).unwrap_or(j)
    })
}

/// Mirrors axis-angle poses across the sagittal plane `x -> -x`: joint `j` takes the pose of
/// its mirror joint with `(ax, ay, az) -> (ax, -ay, -az)` (a reflection `M` turns a rotation
/// `R(a, θ)` into `M R M = R(-M a, θ)`). With a mirror-symmetric rest skeleton this mirrors
/// every joint position; SMPL-X's left and right hand means are mirror images, so the
/// non-flat hand mean keeps it exact.
///
/// Shapes: `[frames, 165]` -> `[frames, 165]`.
pub fn mirror_poses(poses: &[f32]) -> Vec<f32> {
    let map = mirror_joints();
    let mut out = Vec::with_capacity(poses.len());
    for frame in poses.chunks_exact(POSE_AA_DIMS) {
        for &src in &map {
            out.extend_from_slice(&[frame[3 * src], -frame[3 * src + 1], -frame[3 * src + 2]]);
        }
    }
    out
}
