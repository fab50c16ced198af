//! VRM 1.0 humanoid output: the content of the `vrm` channel group (PROTOCOL §6.3) and the
//! conventions shared with the server's `.vrma` files.
//!
//! SMPL-X model space (+Y up, the character faces +Z, its left at +X, every rest frame aligned
//! with the world) is VRM 1.0 model space with three-vrm's *normalized* bones (identity rest
//! rotations, world-aligned). So the local rotation of SMPL-X joint `j` is the local rotation
//! of the normalized bone [`VRM_BONE_NAMES`]`[j]`, unchanged (joint 0, the global orientation,
//! is the `hips` rotation). The bone hierarchy of VRM 1.0 is the SMPL-X tree.
//!
//! **VRM 0.x** models face −Z. Their rotations are `(−x, y, −z, w)` and their hips translation
//! `(−x, y, −z)` of the VRM 1.0 values ([`to_vrm0_rotation`], [`to_vrm0_translation`]). The
//! server never applies this: the `vrm` group and the `.vrma` files are always VRM 1.0 (a
//! VRMA player such as three-vrm-animation converts for 0.x models itself); a stream client
//! driving a 0.x model applies it.
//!
//! **Ground.** The hips translation is the pelvis position with the ground at y = 0: the
//! ground is the height of the lowest joint of the skeleton's rest pose (the toe joints),
//! so the SMPL-X sole sits a couple of centimetres below it. X and Z are SMPL-X's.
//!
//! **Expressions.** Only `aa` is sent, from the jaw: [`aa_weight`]. FLAME expression
//! coefficients have no calibrated eye-closure axis, so `blink` (and `blinkLeft`,
//! `blinkRight`) are never sent; neither are the other visemes (`ih`, `ou`, `ee`, `oh`: the
//! jaw angle alone does not tell them apart), the emotions (`happy`, `angry`, `sad`,
//! `relaxed`, `surprised`: no calibrated mapping from the coefficients) and the `look*`
//! presets (gaze is the eye bones, or the `lookAt` node of a `.vrma`).

use crate::rotation::axis_angle_to_quaternion;
use crate::skeleton::{JAW_JOINT, MotionFrame, NUM_JOINTS};

pub use crate::skeleton::{VRM_BONE_NAMES, vrm_bone_names};

/// The VRM expression presets the server sends, in the order of the `vrm` group.
pub const VRM_EXPRESSION_NAMES: [&str; 1] = ["aa"];
/// Jaw opening (radians) at which `aa` reaches 1.
pub const JAW_OPEN_FULL_RAD: f32 = 0.25;
/// Items of the `vrm` group: 55 bone rotations, the hips translation, the expressions.
pub const VRM_GROUP_ITEMS: usize = NUM_JOINTS + 2;
/// Floats per item of the `vrm` group.
pub const VRM_GROUP_COMPONENTS: usize = 4;
/// Item of the `vrm` group holding the hips translation `x, y, z, 0`.
pub const VRM_HIPS_ITEM: usize = NUM_JOINTS;
/// Item of the `vrm` group holding the expression weights (zero-padded to 4).
pub const VRM_EXPRESSIONS_ITEM: usize = NUM_JOINTS + 1;

/// [`VRM_EXPRESSION_NAMES`] as owned strings (the content of `ready.vrm_expression_names`).
pub fn vrm_expression_names() -> Vec<String> {
    VRM_EXPRESSION_NAMES
        .iter()
        .map(|s| (*s).to_owned())
        .collect()
}

/// How far the jaw is open, radians: the downward pitch of the jaw's forward axis.
///
/// `jaw` is the jaw joint's axis-angle rotation relative to the head (radians). The forward
/// axis `+Z` rotated by it is `v`; the opening is `atan2(−v.y, v.z)` (positive: chin down,
/// which in SMPL-X is a positive rotation about +X).
pub fn jaw_opening(jaw: [f32; 3]) -> f32 {
    let [w, x, y, z] = axis_angle_to_quaternion(jaw).map(f64::from);
    // Third column of the rotation matrix of the unit quaternion: R · (0, 0, 1).
    let vy = 2.0 * (y * z - w * x);
    let vz = 1.0 - 2.0 * (x * x + y * y);
    (-vy).atan2(vz) as f32
}

/// The `aa` weight of a jaw rotation (axis-angle, radians): `clamp(opening / 0.25 rad, 0, 1)`
/// with the opening of [`jaw_opening`].
pub fn aa_weight(jaw: [f32; 3]) -> f32 {
    (jaw_opening(jaw) / JAW_OPEN_FULL_RAD).clamp(0.0, 1.0)
}

/// The expression weights of a frame, in [`VRM_EXPRESSION_NAMES`] order, each in `[0, 1]`.
pub fn expression_weights(frame: &MotionFrame) -> [f32; VRM_EXPRESSION_NAMES.len()] {
    [aa_weight(frame.pose[JAW_JOINT])]
}

/// A VRM 1.0 bone rotation `[w, x, y, z]` as the VRM 0.x model's `[w, −x, y, −z]` (the model
/// faces −Z: a half turn about Y).
pub fn to_vrm0_rotation(q: [f32; 4]) -> [f32; 4] {
    [q[0], -q[1], q[2], -q[3]]
}

/// A VRM 1.0 hips translation `[x, y, z]` (metres) as the VRM 0.x model's `[−x, y, −z]`.
pub fn to_vrm0_translation(t: [f32; 3]) -> [f32; 3] {
    [-t[0], t[1], -t[2]]
}

/// Appends the `vrm` group of `frame` to `out`: 57 items of 4 floats, 228 floats.
///
/// Items 0–54: the rotation of bone [`VRM_BONE_NAMES`]`[j]` as a unit quaternion
/// `w, x, y, z` (`w ≥ 0`), the SMPL-X local rotation of joint `j`; item 55: the hips
/// translation `x, y, z` (metres, ground at y = 0) and `0`; item 56: the expression weights
/// ([`expression_weights`]) padded with zeros to 4.
pub fn encode_vrm(frame: &MotionFrame, out: &mut Vec<f32>) {
    for aa in &frame.pose {
        out.extend_from_slice(&axis_angle_to_quaternion(*aa));
    }
    out.extend_from_slice(&frame.hips);
    out.push(0.0);
    let weights = expression_weights(frame);
    out.extend_from_slice(&weights);
    out.extend(std::iter::repeat_n(
        0.0,
        VRM_GROUP_COMPONENTS - weights.len(),
    ));
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn aa_follows_the_jaw_opening() {
        assert_eq!(aa_weight([0.0; 3]), 0.0);
        assert!((aa_weight([0.125, 0.0, 0.0]) - 0.5).abs() < 1e-5);
        assert_eq!(aa_weight([0.6, 0.0, 0.0]), 1.0);
        // Closing past rest and sideways motion do not open the mouth.
        assert_eq!(aa_weight([-0.2, 0.0, 0.0]), 0.0);
        assert!(aa_weight([0.0, 0.3, 0.0]).abs() < 1e-6);
    }

    #[test]
    fn the_group_has_its_documented_shape() {
        let mut frame = MotionFrame::default();
        frame.pose[JAW_JOINT] = [0.25, 0.0, 0.0];
        frame.hips = [0.1, 0.9, -0.2];
        let mut out = Vec::new();
        encode_vrm(&frame, &mut out);
        assert_eq!(out.len(), VRM_GROUP_ITEMS * VRM_GROUP_COMPONENTS);
        assert_eq!(&out[..4], &[1.0, 0.0, 0.0, 0.0]);
        let hips = VRM_HIPS_ITEM * 4;
        assert_eq!(&out[hips..hips + 4], &[0.1, 0.9, -0.2, 0.0]);
        let expr = VRM_EXPRESSIONS_ITEM * 4;
        assert!((out[expr] - 1.0).abs() < 1e-5);
        assert_eq!(&out[expr + 1..], &[0.0; 3]);
    }

    #[test]
    fn vrm0_is_a_half_turn_about_y() {
        assert_eq!(
            to_vrm0_rotation([0.9, 0.1, 0.2, 0.3]),
            [0.9, -0.1, 0.2, -0.3]
        );
        assert_eq!(to_vrm0_translation([0.1, 0.9, 0.2]), [-0.1, 0.9, -0.2]);
    }
}
