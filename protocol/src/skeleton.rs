//! The SMPL-X skeleton as seen on the wire: joint, expression and contact names, and
//! [`MotionFrame`], the canonical (axis-angle) content of one output frame.
//!
//! SMPL-X has 55 pose joints: 0–21 body (0 is the root/pelvis), 22 jaw, 23–24 eyes,
//! 25–39 left hand, 40–54 right hand. The names and their order are those of the
//! reference `smplx` package and are sent once, in `ready.joint_names`.

/// Number of SMPL-X pose joints.
pub const NUM_JOINTS: usize = 55;
/// Number of joints in the `body` channel group (0–24: body, jaw, eyes).
pub const NUM_BODY_JOINTS: usize = 25;
/// Number of joints in the `hands` channel group (25–54).
pub const NUM_HAND_JOINTS: usize = 30;
/// Number of expression coefficients (the `face` channel group).
pub const NUM_EXPRESSIONS: usize = 100;
/// Number of foot-contact values (the `contacts` channel group).
pub const NUM_CONTACTS: usize = 4;

/// The 55 SMPL-X joint names, in pose order.
pub const JOINT_NAMES: [&str; NUM_JOINTS] = [
    "pelvis",
    "left_hip",
    "right_hip",
    "spine1",
    "left_knee",
    "right_knee",
    "spine2",
    "left_ankle",
    "right_ankle",
    "spine3",
    "left_foot",
    "right_foot",
    "neck",
    "left_collar",
    "right_collar",
    "head",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "jaw",
    "left_eye_smplhf",
    "right_eye_smplhf",
    "left_index1",
    "left_index2",
    "left_index3",
    "left_middle1",
    "left_middle2",
    "left_middle3",
    "left_pinky1",
    "left_pinky2",
    "left_pinky3",
    "left_ring1",
    "left_ring2",
    "left_ring3",
    "left_thumb1",
    "left_thumb2",
    "left_thumb3",
    "right_index1",
    "right_index2",
    "right_index3",
    "right_middle1",
    "right_middle2",
    "right_middle3",
    "right_pinky1",
    "right_pinky2",
    "right_pinky3",
    "right_ring1",
    "right_ring2",
    "right_ring3",
    "right_thumb1",
    "right_thumb2",
    "right_thumb3",
];

/// The VRM 1.0 humanoid bone of each SMPL-X joint, in pose order (see [`crate::vrm`]).
///
/// SMPL-X "left" joints sit at +X, which is the character's left in VRM 1.0 (the model faces
/// +Z), so left maps to left. All 55 joints have a bone and the VRM parent of each bone is
/// the bone of the SMPL-X parent, so a joint's local rotation is the normalized bone's local
/// rotation unchanged. The eyes (`leftEye`, `rightEye`) are bones of the stream's `vrm` group;
/// a VRM Animation file carries them as its `lookAt` node instead, never as bones.
pub const VRM_BONE_NAMES: [&str; NUM_JOINTS] = [
    "hips",
    "leftUpperLeg",
    "rightUpperLeg",
    "spine",
    "leftLowerLeg",
    "rightLowerLeg",
    "chest",
    "leftFoot",
    "rightFoot",
    "upperChest",
    "leftToes",
    "rightToes",
    "neck",
    "leftShoulder",
    "rightShoulder",
    "head",
    "leftUpperArm",
    "rightUpperArm",
    "leftLowerArm",
    "rightLowerArm",
    "leftHand",
    "rightHand",
    "jaw",
    "leftEye",
    "rightEye",
    "leftIndexProximal",
    "leftIndexIntermediate",
    "leftIndexDistal",
    "leftMiddleProximal",
    "leftMiddleIntermediate",
    "leftMiddleDistal",
    "leftLittleProximal",
    "leftLittleIntermediate",
    "leftLittleDistal",
    "leftRingProximal",
    "leftRingIntermediate",
    "leftRingDistal",
    "leftThumbMetacarpal",
    "leftThumbProximal",
    "leftThumbDistal",
    "rightIndexProximal",
    "rightIndexIntermediate",
    "rightIndexDistal",
    "rightMiddleProximal",
    "rightMiddleIntermediate",
    "rightMiddleDistal",
    "rightLittleProximal",
    "rightLittleIntermediate",
    "rightLittleDistal",
    "rightRingProximal",
    "rightRingIntermediate",
    "rightRingDistal",
    "rightThumbMetacarpal",
    "rightThumbProximal",
    "rightThumbDistal",
];

/// Joint indices of the two eyes (`left_eye_smplhf`, `right_eye_smplhf`).
pub const EYE_JOINTS: [usize; 2] = [23, 24];

/// Index of the jaw joint.
pub const JAW_JOINT: usize = 22;

/// Index of the head joint.
pub const HEAD_JOINT: usize = 15;

/// Parent of each joint in the SMPL-X kinematic tree (`-1` for the root), in pose
/// order. Each rotation is relative to its parent joint's frame.
pub const JOINT_PARENTS: [i8; NUM_JOINTS] = [
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, // body
    15, 15, 15, // jaw, eyes
    20, 25, 26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38, // left hand
    21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49, 50, 21, 52, 53, // right hand
];

/// The parent of joint `joint`, `None` for the root or an out-of-range index.
pub fn joint_parent(joint: usize) -> Option<usize> {
    JOINT_PARENTS
        .get(joint)
        .and_then(|&p| usize::try_from(p).ok())
}

/// Names of the foot-contact values, in order: probability (0–1) that the joint
/// touches the ground.
pub const CONTACT_NAMES: [&str; NUM_CONTACTS] =
    ["left_ankle", "right_ankle", "left_foot", "right_foot"];

/// The expression coefficient names `expr_000` … `expr_099`.
pub fn expression_names() -> Vec<String> {
    (0..NUM_EXPRESSIONS)
        .map(|i| format!("expr_{i:03}"))
        .collect()
}

/// [`JOINT_NAMES`] as owned strings (the content of `ready.joint_names`).
pub fn joint_names() -> Vec<String> {
    JOINT_NAMES.iter().map(|s| (*s).to_owned()).collect()
}

/// [`VRM_BONE_NAMES`] as owned strings (the content of `ready.vrm_bone_names`).
pub fn vrm_bone_names() -> Vec<String> {
    VRM_BONE_NAMES.iter().map(|s| (*s).to_owned()).collect()
}

/// [`CONTACT_NAMES`] as owned strings (the content of `ready.contact_names`).
pub fn contact_names() -> Vec<String> {
    CONTACT_NAMES.iter().map(|s| (*s).to_owned()).collect()
}

/// Everything the model produces for one frame, before selection and rotation
/// encoding by a [`FrameLayout`](crate::FrameLayout).
///
/// The default value is the rest pose: zero rotations, expressions, translation,
/// contacts and joint positions.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionFrame {
    /// Axis-angle rotation of each of the 55 joints, relative to its parent (joint 0:
    /// global orientation of the root).
    pub pose: [[f32; 3]; NUM_JOINTS],
    /// The 100 expression coefficients.
    pub expression: [f32; NUM_EXPRESSIONS],
    /// Root translation in metres.
    pub trans: [f32; 3],
    /// Foot-contact probabilities, in [`CONTACT_NAMES`] order.
    pub contacts: [f32; NUM_CONTACTS],
    /// World-space joint positions in metres (after translation).
    pub joint_positions: [[f32; 3]; NUM_JOINTS],
    /// Position of the hips (the pelvis joint) in metres, in SMPL-X space shifted so that
    /// the ground is the plane y = 0 (the `vrm` group's hips translation, see
    /// [`crate::vrm`]).
    pub hips: [f32; 3],
}

impl Default for MotionFrame {
    fn default() -> Self {
        MotionFrame {
            pose: [[0.0; 3]; NUM_JOINTS],
            expression: [0.0; NUM_EXPRESSIONS],
            trans: [0.0; 3],
            contacts: [0.0; NUM_CONTACTS],
            joint_positions: [[0.0; 3]; NUM_JOINTS],
            hips: [0.0; 3],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parents_precede_children() {
        assert_eq!(joint_parent(0), None);
        assert_eq!(joint_parent(NUM_JOINTS), None);
        for j in 1..NUM_JOINTS {
            let p = joint_parent(j);
            assert!(p.is_some_and(|p| p < j), "joint {j}");
        }
        assert_eq!(JOINT_NAMES[joint_parent(22).unwrap_or(0)], "head");
        assert_eq!(JOINT_NAMES[joint_parent(25).unwrap_or(0)], "left_wrist");
        assert_eq!(JOINT_NAMES[joint_parent(40).unwrap_or(0)], "right_wrist");
        assert_eq!(expression_names()[99], "expr_099");
    }

    #[test]
    fn vrm_bones_follow_the_joint_table() {
        // Each bone's side is its joint's side; SMPL-X left is +X, VRM 1.0 left is +X.
        for (joint, bone) in JOINT_NAMES.iter().zip(VRM_BONE_NAMES) {
            assert_eq!(
                joint.starts_with("left_"),
                bone.starts_with("left"),
                "{joint}"
            );
            assert_eq!(
                joint.starts_with("right_"),
                bone.starts_with("right"),
                "{joint}"
            );
        }
        let mut unique = VRM_BONE_NAMES.to_vec();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), NUM_JOINTS);
        assert_eq!(VRM_BONE_NAMES[JAW_JOINT], "jaw");
        assert_eq!(JOINT_NAMES[HEAD_JOINT], "head");
        assert_eq!(
            EYE_JOINTS.map(|j| VRM_BONE_NAMES[j]),
            ["leftEye", "rightEye"]
        );
    }
}
