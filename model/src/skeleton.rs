//! The SMPL-X skeleton as BEAT2 and MambaTalk use it: 55 joints, their parents, the body-part
//! masks, and the per-part vector layouts fed to the VQ-VAEs and the generator.
//!
//! Axis-angle of joint `j` sits at `[3j, 3j+3)` of a 165-vector; its 6D at `[6j, 6j+6)` of a
//! 330-vector. Part selections keep joints in ascending index order.

/// Number of SMPL-X joints.
pub const NUM_JOINTS: usize = 55;
/// Axis-angle pose width (55 × 3).
pub const POSE_AA_DIMS: usize = 165;
/// 6D pose width (55 × 6).
pub const POSE_6D_DIMS: usize = 330;
/// Generator motion input: 6D pose, translation (3), foot contacts (4).
pub const MOTION_DIMS: usize = 337;
/// FLAME expression coefficients.
pub const NUM_EXPRESSIONS: usize = 100;
/// Foot-contact channels: left ankle, right ankle, left foot, right foot.
pub const NUM_CONTACTS: usize = 4;
/// Joints whose contacts are labelled (`l_ankle, r_ankle, l_foot, r_foot`).
pub const CONTACT_JOINTS: [usize; 4] = [7, 8, 10, 11];
/// The jaw joint (driven by the face model).
pub const JAW: usize = 22;

/// SMPL-X joint names in index order (BEAT2 `beat_smplx_joints`).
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

/// Parent of each joint (`-1` for the root), the SMPL-X kinematic tree.
pub const PARENTS: [i32; NUM_JOINTS] = [
    -1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 15, 15, 15, 20, 25,
    26, 20, 28, 29, 20, 31, 32, 20, 34, 35, 20, 37, 38, 21, 40, 41, 21, 43, 44, 21, 46, 47, 21, 49,
    50, 21, 52, 53,
];

/// The body parts MambaTalk models with one VQ-VAE each.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Part {
    /// Jaw (joint 22) + 100 expressions.
    Face,
    /// Spine, neck, head, collars, arms (13 joints).
    Upper,
    /// Fingers (30 joints).
    Hands,
    /// Pelvis, legs, feet (9 joints) + translation + contacts.
    Lower,
}

impl Part {
    /// All parts, in the order face, upper, hands, lower.
    pub const ALL: [Part; 4] = [Part::Face, Part::Upper, Part::Hands, Part::Lower];

    /// Joint indices of the part, ascending.
    pub fn joints(self) -> &'static [usize] {
        match self {
            Part::Face => &[JAW],
            Part::Upper => &UPPER_JOINTS,
            Part::Hands => &HAND_JOINTS,
            Part::Lower => &LOWER_JOINTS,
        }
    }

    /// Width of the part's VQ-VAE input vector: face 106, upper 78, hands 180, lower 61.
    pub fn vq_dims(self) -> usize {
        match self {
            Part::Face => 6 + NUM_EXPRESSIONS,
            Part::Lower => 6 * LOWER_JOINTS.len() + 3 + NUM_CONTACTS,
            p => 6 * p.joints().len(),
        }
    }

    /// Lower-case name (`face`, `upper`, `hands`, `lower`).
    pub fn name(self) -> &'static str {
        match self {
            Part::Face => "face",
            Part::Upper => "upper",
            Part::Hands => "hands",
            Part::Lower => "lower",
        }
    }
}

/// Upper-body joints (`beat_smplx_upper`).
pub const UPPER_JOINTS: [usize; 13] = [3, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19, 20, 21];
/// Lower-body joints (`beat_smplx_lower`).
pub const LOWER_JOINTS: [usize; 9] = [0, 1, 2, 4, 5, 7, 8, 10, 11];
/// Hand joints (`beat_smplx_hands`): 25..54.
pub const HAND_JOINTS: [usize; 30] = {
    let mut j = [0usize; 30];
    let mut i = 0;
    while i < 30 {
        j[i] = 25 + i;
        i += 1;
    }
    j
};
/// Eye joints, never generated (zero axis-angle).
pub const EYE_JOINTS: [usize; 2] = [23, 24];

/// Writes per-joint slices (`width` values per joint of `joints`) into `frame`.
pub fn scatter_joints(frame: &mut [f32], joints: &[usize], width: usize, values: &[f32]) {
    for (i, &j) in joints.iter().enumerate() {
        frame[width * j..width * (j + 1)].copy_from_slice(&values[width * i..width * (i + 1)]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parts_and_eyes_cover_every_joint_once() {
        let mut seen = [0; NUM_JOINTS];
        for p in Part::ALL {
            for &j in p.joints() {
                seen[j] += 1;
            }
        }
        for j in EYE_JOINTS {
            seen[j] += 1;
        }
        assert!(seen.iter().all(|&c| c == 1), "{seen:?}");
    }

    #[test]
    fn vq_dims_match_the_reference() {
        let dims: Vec<usize> = Part::ALL.iter().map(|p| p.vq_dims()).collect();
        assert_eq!(dims, vec![106, 78, 180, 61]);
    }

    #[test]
    fn parents_precede_children() {
        for (j, &p) in PARENTS.iter().enumerate().skip(1) {
            assert!((p as usize) < j);
        }
    }
}
