//! Motion shared by both inference paths, the official windowed one ([`crate::pipeline`])
//! and streaming ([`crate::stream`]): the output [`Frame`], a clip of frames ([`Motion`]:
//! generated, or the seed frames a run starts from), the translation [`Integrator`], and the
//! conversions between decoded part vectors, axis-angle poses and generator motion rows.

use crate::error::{ModelError, Result};
use crate::rotation as rot;
use crate::skeleton::{
    HAND_JOINTS, LOWER_JOINTS, MOTION_DIMS, NUM_CONTACTS, NUM_EXPRESSIONS, POSE_6D_DIMS,
    POSE_AA_DIMS, UPPER_JOINTS, scatter_joints,
};
use crate::stream::frontend::frame_centre;

/// Motion frames per second.
pub const FPS: usize = 30;
/// Audio sample rate of the features.
pub const SAMPLE_RATE: usize = 16000;
/// One output frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    /// Frame index from the stream start.
    pub index: u64,
    /// Its instant in 16 kHz samples: `floor(index * 1600 / 3)`.
    pub time_code: u64,
    /// SMPL-X axis-angle, 55 joints of 3 (eyes zero).
    pub poses: [f32; POSE_AA_DIMS],
    /// `[100]` FLAME expression coefficients.
    pub expressions: Vec<f32>,
    /// Global translation (metres).
    pub trans: [f32; 3],
    /// Foot contacts (l_ankle, r_ankle, l_foot, r_foot).
    pub contacts: [f32; 4],
}

/// A clip of motion, `frames` rows each: generated, or the seed a run starts from (a seed's
/// first `pre_frames` rows of poses, translation and contacts make the generator's seed
/// rows; its expressions are not used).
#[derive(Clone, Debug, PartialEq)]
pub struct Motion {
    /// Number of frames.
    pub frames: usize,
    /// `[frames, 165]` SMPL-X axis-angle (eyes zero).
    pub poses: Vec<f32>,
    /// `[frames, 100]` FLAME expression coefficients.
    pub expressions: Vec<f32>,
    /// `[frames, 3]` global translation (metres).
    pub trans: Vec<f32>,
    /// `[frames, 4]` foot contacts as decoded by the lower VQ-VAE (l_ankle, r_ankle, l_foot, r_foot).
    pub contacts: Vec<f32>,
}

impl Motion {
    /// `frames` frames of the rest pose at the origin, neutral face, feet on the ground.
    pub fn rest(frames: usize) -> Self {
        Self {
            frames,
            poses: vec![0.0; frames * POSE_AA_DIMS],
            expressions: vec![0.0; frames * NUM_EXPRESSIONS],
            trans: vec![0.0; frames * 3],
            contacts: vec![1.0; frames * NUM_CONTACTS],
        }
    }

    /// Errors unless the motion holds `pre` frames of poses, translation and contacts (what a
    /// seed needs).
    pub(crate) fn check_seed(&self, pre: usize) -> Result<()> {
        if self.poses.len() < pre * POSE_AA_DIMS
            || self.trans.len() < 3 * pre
            || self.contacts.len() < NUM_CONTACTS * pre
        {
            return Err(ModelError::Input(format!(
                "the seed needs {pre} frames of poses, translation and contacts"
            )));
        }
        Ok(())
    }

    /// Frame 0's translation: as a seed, the origin of the integrated translation.
    pub(crate) fn origin(&self) -> [f32; 3] {
        [self.trans[0], self.trans[1], self.trans[2]]
    }

    /// Row `t` as the output [`Frame`] of index `index`.
    pub(crate) fn frame(&self, t: usize, index: u64) -> Frame {
        let mut poses = [0f32; POSE_AA_DIMS];
        poses.copy_from_slice(&self.poses[t * POSE_AA_DIMS..(t + 1) * POSE_AA_DIMS]);
        let c = &self.contacts[NUM_CONTACTS * t..NUM_CONTACTS * (t + 1)];
        Frame {
            index,
            time_code: frame_centre(index),
            poses,
            expressions: self.expressions[t * NUM_EXPRESSIONS..(t + 1) * NUM_EXPRESSIONS].to_vec(),
            trans: [
                self.trans[3 * t],
                self.trans[3 * t + 1],
                self.trans[3 * t + 2],
            ],
            contacts: [c[0], c[1], c[2], c[3]],
        }
    }
}

/// The global-motion VAE's input for one decoded lower row (`[61]`): re-orthonormalised leg
/// 6D, zero translation, the decoded contacts; appended to `out`.
pub(crate) fn global_input_row(lower: &[f32], out: &mut Vec<f32>) {
    for j in 0..LOWER_JOINTS.len() {
        out.extend_from_slice(&rot::matrix_to_rot6d(&rot::rot6d_to_matrix(six(
            &lower[6 * j..6 * j + 6]
        ))));
    }
    out.extend_from_slice(&[0.0; 3]);
    out.extend_from_slice(&lower[57..61]);
}

/// `velocity2position` one frame at a time: `p[0] = init`, `p[t] = p[t-1] + v[t-1] / 30` for
/// x and z (channels 54 and 56 of the global VAE's output), y = channel 55.
#[derive(Clone, Debug)]
pub(crate) struct Integrator {
    x: f32,
    z: f32,
    velocity: Option<[f32; 2]>,
}

impl Integrator {
    /// Starts at `init` (metres).
    pub(crate) fn new(init: [f32; 3]) -> Self {
        Self {
            x: init[0],
            z: init[2],
            velocity: None,
        }
    }

    /// The position of the next frame from the global VAE output row `row` (`[61]`).
    pub(crate) fn next(&mut self, row: &[f32]) -> [f32; 3] {
        if let Some([vx, vz]) = self.velocity {
            self.x += vx * (1.0 / FPS as f32);
            self.z += vz * (1.0 / FPS as f32);
        }
        self.velocity = Some([row[54], row[56]]);
        [self.x, row[55], self.z]
    }
}

pub(crate) fn six(v: &[f32]) -> [f32; 6] {
    [v[0], v[1], v[2], v[3], v[4], v[5]]
}

/// 165 axis-angle from decoded upper (78), hands (180) and lower (61, legs in `[0:54]`) 6D;
/// jaw and eyes zero.
pub(crate) fn assemble_pose(up: &[f32], hd: &[f32], lo: &[f32]) -> [f32; POSE_AA_DIMS] {
    let mut frame = [0f32; POSE_AA_DIMS];
    for (joints, six6) in [
        (&UPPER_JOINTS[..], up),
        (&HAND_JOINTS[..], hd),
        (&LOWER_JOINTS[..], &lo[..54]),
    ] {
        let aa: Vec<f32> = six6
            .chunks_exact(6)
            .flat_map(|d| rot::rot6d_to_axis_angle(six(d)))
            .collect();
        scatter_joints(&mut frame, joints, 3, &aa);
    }
    frame
}

/// 165 axis-angle -> 330 6D.
pub(crate) fn pose_to_6d(frame: &[f32]) -> Vec<f32> {
    frame
        .chunks_exact(3)
        .flat_map(|a| rot::axis_angle_to_rot6d([a[0], a[1], a[2]]))
        .collect()
}

/// Motion frames as generator motion rows `[frames, 337]`.
pub(crate) fn seed_motion(seed: &Motion, frames: usize) -> Vec<f32> {
    let mut rows = Vec::with_capacity(frames * MOTION_DIMS);
    for t in 0..frames {
        rows.extend_from_slice(&pose_to_6d(
            &seed.poses[t * POSE_AA_DIMS..(t + 1) * POSE_AA_DIMS],
        ));
        rows.extend_from_slice(&seed.trans[3 * t..3 * t + 3]);
        rows.extend_from_slice(&seed.contacts[NUM_CONTACTS * t..NUM_CONTACTS * (t + 1)]);
    }
    debug_assert_eq!(rows.len(), frames * (POSE_6D_DIMS + 3 + NUM_CONTACTS));
    rows
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn integration_uses_the_previous_frame_velocity() {
        let v = [30.0f32, 60.0, 90.0];
        let mut integrator = Integrator::new([1.0, 0.0, 0.0]);
        let x: Vec<f32> = v
            .iter()
            .map(|&vx| {
                let mut row = vec![0f32; 61];
                row[54] = vx;
                integrator.next(&row)[0]
            })
            .collect();
        assert_eq!(x, vec![1.0, 2.0, 4.0]);
    }
}
