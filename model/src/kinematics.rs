//! Forward kinematics of the SMPL-X skeleton: 55 joint positions from axis-angle poses and a
//! global translation, and the foot-contact labels derived from them
//! (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py#L277-L322).
//!
//! The kinematic chain is the one of `smplx.lbs` for joints only: with rest joints `J` (the
//! joint regressor applied to the shaped template mesh), global rotations
//! `G_j = G_parent(j) · R(pose_j)` and positions `p_j = p_parent + G_parent · (J_j - J_parent)`,
//! root `p_0 = J_0 + trans`. For zero betas this equals smplx's first 55 `joints` rows. Pose
//! correctives and expressions move vertices, not these joints; betas move them through `J`.
//!
//! # The built-in skeleton
//!
//! [`Skeleton::default_smplx`] uses a table of the SMPL-X rest joints (`J_regressor ·
//! v_template`, zero betas, i.e. the neutral body of the model file the values came from), y up,
//! metres, in the model's own frame (not re-centred: the pelvis sits at about
//! (0.003, -0.351, 0.012), as in smplx, so BEAT2 `trans` applies unchanged). Provenance: the
//! 55 × 3 values are rounded to 0.1 mm from the rest-pose skeleton vendored in public
//! Apache-2.0 code (a numpy SMPL-X forward-kinematics module of the GEAR-SONIC teleoperation
//! path, copyright HuggingFace 2025, array `_SKELETON_J`); its 22 body joints agree within
//! 0.1 mm with the `SMPLX_REST_WORLD` table ("from J_regressor @ v_template") of kimodo's
//! `web/src/rigs.js`, and its pelvis with the SMPL-X rest pelvis (0.00312, -0.35141, 0.01204)
//! quoted in other public code. Which SMPL-X release and gender it was computed from is not
//! stated there; treat it as approximate (a few millimetres to centimetres from a given
//! model file, more for other body shapes). No model data beyond this rounded table is
//! included. For exact joints, load an SMPL-X model file with [`Skeleton::from_smplx_npz`].
//!
//! The default hand mean is zero (as `flat_hand_mean=True`); a model file brings its own mean
//! hand pose, which [`Skeleton::forward`] adds to the hand joints as smplx does by default.

use std::path::Path;

use crate::data::npz::Npz;
use crate::data::{ArrayIssue, DataError};
use crate::error::{ModelError, Result};
use crate::rotation::{Mat3, axis_angle_to_matrix};
use crate::skeleton::{
    CONTACT_JOINTS, HAND_JOINTS, NUM_CONTACTS, NUM_JOINTS, PARENTS, POSE_AA_DIMS,
};

/// Per-frame joint displacement (m) below which a foot joint counts as in contact
/// (0.01 m per frame = 0.3 m/s at 30 fps).
pub const CONTACT_THRESHOLD_M: f32 = 0.01;

/// Axis-angle values of the hand mean pose: 15 joints per hand × 3.
pub const HAND_MEAN_DIMS: usize = 3 * HAND_JOINTS.len();

/// Approximate SMPL-X rest joint positions (m, y up, model frame), see the module docs.
#[rustfmt::skip]
const DEFAULT_REST: [[f32; 3]; NUM_JOINTS] = [
    [ 0.0031, -0.3514,  0.0120], //  0 pelvis
    [ 0.0613, -0.4442, -0.0140], //  1 left_hip
    [-0.0601, -0.4553, -0.0092], //  2 right_hip
    [ 0.0004, -0.2415, -0.0156], //  3 spine1
    [ 0.1160, -0.8229, -0.0234], //  4 left_knee
    [-0.1044, -0.8177, -0.0260], //  5 right_knee
    [ 0.0098, -0.1097, -0.0215], //  6 spine2
    [ 0.0726, -1.2260, -0.0552], //  7 left_ankle
    [-0.0889, -1.2284, -0.0462], //  8 right_ankle
    [-0.0015, -0.0574,  0.0069], //  9 spine3
    [ 0.1198, -1.2840,  0.0630], // 10 left_foot
    [-0.1277, -1.2868,  0.0728], // 11 right_foot
    [-0.0137,  0.1077, -0.0247], // 12 neck
    [ 0.0448,  0.0275, -0.0003], // 13 left_collar
    [-0.0492,  0.0269, -0.0065], // 14 right_collar
    [ 0.0111,  0.2682, -0.0040], // 15 head
    [ 0.1641,  0.0852, -0.0158], // 16 left_shoulder
    [-0.1518,  0.0804, -0.0191], // 17 right_shoulder
    [ 0.4182,  0.0131, -0.0582], // 18 left_elbow
    [-0.4229,  0.0439, -0.0456], // 19 right_elbow
    [ 0.6702,  0.0363, -0.0607], // 20 left_wrist
    [-0.6722,  0.0394, -0.0609], // 21 right_wrist
    [-0.0047,  0.2677, -0.0096], // 22 jaw
    [ 0.0316,  0.3108,  0.0622], // 23 left_eye_smplhf
    [-0.0316,  0.3108,  0.0622], // 24 right_eye_smplhf
    [ 0.7721,  0.0276, -0.0413], // 25 left_index1
    [ 0.8040,  0.0298, -0.0383], // 26 left_index2
    [ 0.8266,  0.0275, -0.0383], // 27 left_index3
    [ 0.7796,  0.0300, -0.0647], // 28 left_middle1
    [ 0.8102,  0.0308, -0.0687], // 29 left_middle2
    [ 0.8337,  0.0288, -0.0728], // 30 left_middle3
    [ 0.7542,  0.0218, -0.1044], // 31 left_pinky1
    [ 0.7697,  0.0206, -0.1164], // 32 left_pinky2
    [ 0.7852,  0.0190, -0.1277], // 33 left_pinky3
    [ 0.7676,  0.0270, -0.0880], // 34 left_ring1
    [ 0.7957,  0.0285, -0.0933], // 35 left_ring2
    [ 0.8185,  0.0271, -0.1004], // 36 left_ring3
    [ 0.7108,  0.0183, -0.0351], // 37 left_thumb1
    [ 0.7278,  0.0193, -0.0101], // 38 left_thumb2
    [ 0.7484,  0.0142,  0.0054], // 39 left_thumb3
    [-0.7721,  0.0276, -0.0413], // 40 right_index1
    [-0.8040,  0.0298, -0.0383], // 41 right_index2
    [-0.8266,  0.0275, -0.0383], // 42 right_index3
    [-0.7796,  0.0300, -0.0647], // 43 right_middle1
    [-0.8102,  0.0308, -0.0687], // 44 right_middle2
    [-0.8337,  0.0288, -0.0728], // 45 right_middle3
    [-0.7542,  0.0218, -0.1044], // 46 right_pinky1
    [-0.7697,  0.0206, -0.1164], // 47 right_pinky2
    [-0.7852,  0.0190, -0.1277], // 48 right_pinky3
    [-0.7676,  0.0270, -0.0880], // 49 right_ring1
    [-0.7957,  0.0285, -0.0933], // 50 right_ring2
    [-0.8185,  0.0271, -0.1004], // 51 right_ring3
    [-0.7108,  0.0183, -0.0351], // 52 right_thumb1
    [-0.7278,  0.0193, -0.0101], // 53 right_thumb2
    [-0.7484,  0.0142,  0.0054], // 54 right_thumb3
];

/// A skeleton for forward kinematics: the SMPL-X kinematic tree, rest joint positions and the
/// mean hand pose.
#[derive(Clone, Debug, PartialEq)]
pub struct Skeleton {
    /// Parent of each joint, `-1` for the root; every parent precedes its children.
    parents: [i32; NUM_JOINTS],
    /// Rest joint positions `[55][3]` (m), SMPL-X joint order.
    rest: Vec<[f32; 3]>,
    /// `[90]` axis-angle added to joints 25..54 (left hand then right hand), like smplx with
    /// `flat_hand_mean=False`; zeros for the built-in skeleton.
    hand_mean: Vec<f32>,
}

impl Default for Skeleton {
    fn default() -> Self {
        Self::default_smplx()
    }
}

impl Skeleton {
    /// The built-in approximate SMPL-X skeleton (zero betas, flat hand mean); see the module
    /// docs for the table's provenance.
    pub fn default_smplx() -> Self {
        Self {
            parents: PARENTS,
            rest: DEFAULT_REST.to_vec(),
            hand_mean: vec![0.0; HAND_MEAN_DIMS],
        }
    }

    /// A skeleton with the SMPL-X tree and the given rest joints (`[55]`) and hand mean
    /// (`[90]`).
    ///
    /// # Errors
    /// [`ModelError::Input`] on wrong lengths or non-finite values.
    pub fn new(rest: Vec<[f32; 3]>, hand_mean: Vec<f32>) -> Result<Self> {
        if rest.len() != NUM_JOINTS || hand_mean.len() != HAND_MEAN_DIMS {
            return Err(ModelError::Input(format!(
                "a skeleton needs {NUM_JOINTS} rest joints and {HAND_MEAN_DIMS} hand-mean values, got {} and {}",
                rest.len(),
                hand_mean.len()
            )));
        }
        if !rest
            .iter()
            .flatten()
            .chain(&hand_mean)
            .all(|v| v.is_finite())
        {
            return Err(ModelError::Input("skeleton values must be finite".into()));
        }
        Ok(Self {
            parents: PARENTS,
            rest,
            hand_mean,
        })
    }

    /// Reads an SMPL-X model file (`.npz`, e.g. `SMPLX_NEUTRAL_2020.npz`) and computes the rest
    /// joints `J_regressor · (v_template + shapedirs · betas)` for the first 55 joints.
    ///
    /// Entries used: `v_template [V, 3]`, `shapedirs [V, 3, S]` (only when `betas` is given),
    /// `J_regressor [J >= 55, V]` (dense), `kintree_table [2, J]` (row 0 = parents),
    /// `hands_meanl [45]`, `hands_meanr [45]`; any float or integer dtype. As in smplx, the
    /// shape space is the first 300 components when `S >= 300` (the rest are expression
    /// directions) and the first 10 otherwise; extra betas beyond it are ignored.
    ///
    /// # Errors
    /// [`ModelError::File`] naming the file and the missing key, wrong shape, non-numeric
    /// entry (e.g. a `J_regressor` pickled as a scipy sparse matrix) or inconsistent tree.
    pub fn from_smplx_npz(path: impl AsRef<Path>, betas: Option<&[f32]>) -> Result<Self> {
        let path = path.as_ref();
        let mut npz = Npz::open(path).map_err(|e| match e {
            DataError::Read { reason, .. } => ModelError::file(path, reason),
            e => e.into(),
        })?;
        let err = |issue: ArrayIssue| ModelError::file(path, issue);
        let template = npz.require("v_template", &[None, Some(3)]).map_err(err)?;
        let n_verts = template.shape[0];
        let regressor = npz
            .require("J_regressor", &[None, Some(n_verts)])
            .map_err(err)?;
        let n_joints = regressor.shape[0];
        if n_joints < NUM_JOINTS {
            return Err(ModelError::file(
                path,
                format!("`J_regressor` has {n_joints} joints, expected at least {NUM_JOINTS}"),
            ));
        }
        let kintree = npz
            .require("kintree_table", &[Some(2), Some(n_joints)])
            .map_err(err)?;
        let left = npz
            .require("hands_meanl", &[Some(HAND_MEAN_DIMS / 2)])
            .map_err(err)?;
        let right = npz
            .require("hands_meanr", &[Some(HAND_MEAN_DIMS / 2)])
            .map_err(err)?;

        // Shaped template v = v_template + shapedirs[:, :, :k] · betas[:k].
        let mut verts = template.data;
        shape_template(&mut npz, &mut verts, n_verts, betas, path)?;

        let mut rest = vec![[0f32; 3]; NUM_JOINTS];
        for (j, joint) in rest.iter_mut().enumerate() {
            let weights = &regressor.data[j * n_verts..(j + 1) * n_verts];
            for (w, v) in weights.iter().zip(verts.chunks_exact(3)) {
                if *w != 0.0 {
                    for k in 0..3 {
                        joint[k] += w * v[k];
                    }
                }
            }
        }

        let mut parents = [0i32; NUM_JOINTS];
        for (j, p) in parents.iter_mut().enumerate() {
            let raw = kintree.data[j];
            *p = if j == 0 {
                -1
            } else if raw >= 0.0 && (raw as usize) < j && raw.fract() == 0.0 {
                raw as i32
            } else {
                return Err(ModelError::file(
                    path,
                    format!(
                        "`kintree_table` gives joint {j} the parent {raw}; parents must precede their children"
                    ),
                ));
            };
        }
        let mut hand_mean = left.data;
        hand_mean.extend_from_slice(&right.data);
        Ok(Self {
            parents,
            rest,
            hand_mean,
        })
    }

    /// Parent of each joint (`-1` for the root).
    pub fn parents(&self) -> &[i32; NUM_JOINTS] {
        &self.parents
    }

    /// Rest joint positions `[55][3]` (m).
    pub fn rest(&self) -> &[[f32; 3]] {
        &self.rest
    }

    /// Mean hand pose `[90]` added to joints 25..54.
    pub fn hand_mean(&self) -> &[f32] {
        &self.hand_mean
    }

    /// Global joint positions of one frame.
    ///
    /// Shapes: `pose_aa [165]` (55 joints × axis-angle, SMPL-X order), `trans [3]` (m) ->
    /// `[55][3]` (m).
    ///
    /// # Panics
    /// If `pose_aa` is not 165 long ([`Skeleton::forward_batch`] checks instead).
    pub fn forward(&self, pose_aa: &[f32], trans: [f32; 3]) -> Vec<[f32; 3]> {
        assert_eq!(
            pose_aa.len(),
            POSE_AA_DIMS,
            "a pose has 165 axis-angle values"
        );
        let first_hand = HAND_JOINTS[0];
        let mut rot: Vec<Mat3> = Vec::with_capacity(NUM_JOINTS);
        let mut pos: Vec<[f32; 3]> = Vec::with_capacity(NUM_JOINTS);
        for j in 0..NUM_JOINTS {
            let mut aa = [pose_aa[3 * j], pose_aa[3 * j + 1], pose_aa[3 * j + 2]];
            if j >= first_hand {
                for (k, a) in aa.iter_mut().enumerate() {
                    *a += self.hand_mean[3 * (j - first_hand) + k];
                }
            }
            let local = axis_angle_to_matrix(aa);
            match usize::try_from(self.parents[j]) {
                Ok(p) => {
                    let bone = sub(self.rest[j], self.rest[p]);
                    pos.push(add(pos[p], mat_vec(&rot[p], bone)));
                    rot.push(mat_mul(&rot[p], &local));
                }
                Err(_) => {
                    pos.push(add(self.rest[j], trans));
                    rot.push(local);
                }
            }
        }
        pos
    }

    /// Global joint positions of a sequence.
    ///
    /// Shapes: `poses [frames, 165]`, `trans [frames, 3]` -> `[frames, 55, 3]` (m).
    ///
    /// # Errors
    /// [`ModelError::Input`] if the lengths are not `165 T` and `3 T` for one `T`.
    pub fn forward_batch(&self, poses: &[f32], trans: &[f32]) -> Result<Vec<f32>> {
        let frames = poses.len() / POSE_AA_DIMS;
        if poses.len() != frames * POSE_AA_DIMS || trans.len() != 3 * frames {
            return Err(ModelError::Input(format!(
                "forward_batch needs poses [T, 165] and trans [T, 3], got {} and {} values",
                poses.len(),
                trans.len()
            )));
        }
        let mut out = Vec::with_capacity(frames * NUM_JOINTS * 3);
        for (pose, t) in poses.chunks_exact(POSE_AA_DIMS).zip(trans.chunks_exact(3)) {
            out.extend(self.forward(pose, [t[0], t[1], t[2]]).into_iter().flatten());
        }
        Ok(out)
    }
}

/// Adds the shape blend `shapedirs[:, :, :k] · betas[:k]` to the template `verts` (no-op
/// without betas).
fn shape_template(
    npz: &mut Npz,
    verts: &mut [f32],
    n_verts: usize,
    betas: Option<&[f32]>,
    path: &Path,
) -> Result<()> {
    if let Some(betas) = betas.filter(|b| !b.is_empty()) {
        if let Some(i) = betas.iter().position(|b| !b.is_finite()) {
            return Err(ModelError::Input(format!("betas[{i}] is not finite")));
        }
        let dirs = npz
            .require("shapedirs", &[Some(n_verts), Some(3), None])
            .map_err(|issue| ModelError::file(path, issue))?;
        let s = dirs.shape[2];
        let shape_space = if s >= 300 { 300 } else { s.min(10) };
        let k = betas.len().min(shape_space);
        if k > 0 {
            for (v, row) in verts.iter_mut().zip(dirs.data.chunks_exact(s)) {
                *v += row[..k]
                    .iter()
                    .zip(&betas[..k])
                    .map(|(d, b)| d * b)
                    .sum::<f32>();
            }
        }
    }
    Ok(())
}

/// Foot-contact labels (kkakkkka/MambaTalk@b3c30e4c2284c13e0672f17e3a5f4cdc02abba55:dataloaders/beat_sep_lower.py#L277-L322) of joints (7, 8, 10, 11) = left ankle, right ankle,
/// left foot, right foot: `v[t] = |p[t+1] - p[t]|` for `t < T-1`, `v[T-1] = 0`; contact is
/// `1.0` when `v < 0.01` m, else `0.0`. The last frame is therefore always in contact.
///
/// Shapes: `positions [frames, 55, 3]` -> `[frames, 4]`.
///
/// # Panics
/// If `positions` holds fewer than `frames × 165` values.
pub fn foot_contacts(positions: &[f32], frames: usize) -> Vec<f32> {
    assert!(
        positions.len() >= frames * NUM_JOINTS * 3,
        "positions must be [frames, 55, 3]"
    );
    let at = |t: usize, j: usize| -> [f32; 3] {
        let o = (t * NUM_JOINTS + j) * 3;
        [positions[o], positions[o + 1], positions[o + 2]]
    };
    let mut out = Vec::with_capacity(frames * NUM_CONTACTS);
    for t in 0..frames {
        for &j in &CONTACT_JOINTS {
            let speed = if t + 1 < frames {
                norm(sub(at(t + 1, j), at(t, j)))
            } else {
                0.0
            };
            out.push(if speed < CONTACT_THRESHOLD_M {
                1.0
            } else {
                0.0
            });
        }
    }
    out
}

fn add(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn norm(a: [f32; 3]) -> f32 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

fn mat_vec(m: &Mat3, v: [f32; 3]) -> [f32; 3] {
    [0, 1, 2].map(|r| m[r][0] * v[0] + m[r][1] * v[1] + m[r][2] * v[2])
}

fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    [0, 1, 2].map(|r| [0, 1, 2].map(|c| a[r][0] * b[0][c] + a[r][1] * b[1][c] + a[r][2] * b[2][c]))
}
