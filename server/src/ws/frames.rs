//! Model frames as protocol frames: [`motion_frame`] converts one, [`frame_batch`] encodes a
//! run of consecutive frames as one `frames` batch. The websocket and `POST /v1/generate`
//! share both.

use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::stream::session::Frame;
use mambatalk_protocol::{
    ChannelSet, FrameBatch, FrameLayout, MotionFrame, NUM_EXPRESSIONS, NUM_JOINTS,
};
use thiserror::Error;

/// Most frames per batch message.
pub const MAX_BATCH: usize = 300;

// A model frame's pose is a fixed-size array of the model's axis-angle width; the protocol's
// joint table must have exactly that many values (the two crates keep their own copies).
const _: () = assert!(mambatalk_model::skeleton::POSE_AA_DIMS == 3 * NUM_JOINTS);

/// Why model frames could not be converted to protocol frames.
#[derive(Debug, Error)]
pub enum FrameError {
    /// The protocol refused the batch.
    #[error("frame encoding: {0}")]
    Encoding(String),
}

/// The skeleton the frames of `channels` need: joint positions and the VRM hips are computed
/// from the built-in SMPL-X skeleton; no skeleton when neither group is on.
pub fn skeleton_for(channels: ChannelSet) -> Option<Skeleton> {
    (channels.joint_positions || channels.vrm).then(Skeleton::default_smplx)
}

/// Height (m) of the ground below `skeleton`: the lowest joint of its rest pose (the toe
/// joints; PROTOCOL §6.3).
pub fn ground_height(skeleton: &Skeleton) -> f32 {
    skeleton
        .rest()
        .iter()
        .map(|p| p[1])
        .fold(f32::INFINITY, f32::min)
}

/// The pelvis position (m) with `trans` (m), SMPL-X axes, in the model's world, whose floor is
/// its training data's at y = 0 (BEAT2's standing `trans.y` of about 1.3 m puts the feet
/// there): the hips translation of the `vrm` group and of the `.vrma` files.
pub fn hips_position(skeleton: &Skeleton, trans: [f32; 3]) -> [f32; 3] {
    let pelvis = skeleton.rest().first().copied().unwrap_or([0.0; 3]);
    [
        pelvis[0] + trans[0],
        pelvis[1] + trans[1],
        pelvis[2] + trans[2],
    ]
}

/// The rest pose's pelvis standing on the ground of [`ground_height`] (about
/// `(0.0031, 0.9354, 0.0120)` m): the `.vrma` hips node's rest translation, which players
/// scale an avatar's hips motion by.
pub fn rest_hips_above_ground(skeleton: &Skeleton) -> [f32; 3] {
    let pelvis = skeleton.rest().first().copied().unwrap_or([0.0; 3]);
    [pelvis[0], pelvis[1] - ground_height(skeleton), pelvis[2]]
}

/// A model frame as the protocol's [`MotionFrame`]: pose (`NUM_JOINTS` axis-angle triples,
/// radians), expressions (at most `NUM_EXPRESSIONS`, the rest zero), translation (metres) and
/// contacts; joint positions (metres, forward kinematics of `skeleton`) and the VRM hips
/// ([`hips_position`]) only when a skeleton is given.
pub fn motion_frame(f: &Frame, skeleton: Option<&Skeleton>) -> MotionFrame {
    let mut out = MotionFrame::default();
    for (j, aa) in f.poses.chunks_exact(3).enumerate() {
        out.pose[j] = [aa[0], aa[1], aa[2]];
    }
    if let Some(s) = skeleton {
        for (dst, p) in out
            .joint_positions
            .iter_mut()
            .zip(s.forward(&f.poses, f.trans))
        {
            *dst = p;
        }
        out.hips = hips_position(s, f.trans);
    }
    let n = f.expressions.len().min(NUM_EXPRESSIONS);
    out.expression[..n].copy_from_slice(&f.expressions[..n]);
    out.trans = f.trans;
    out.contacts = f.contacts;
    out
}

/// Frames `first..first + frames.len()` as one batch in `layout`, time codes at the client's
/// `sample_rate` (Hz).
pub fn frame_batch(
    first: u64,
    frames: &[Frame],
    layout: FrameLayout,
    sample_rate: u32,
    skeleton: Option<&Skeleton>,
) -> Result<FrameBatch, FrameError> {
    let motion: Vec<MotionFrame> = frames.iter().map(|f| motion_frame(f, skeleton)).collect();
    FrameBatch::from_motion(first, layout, sample_rate, &motion)
        .map_err(|e| FrameError::Encoding(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame() -> Frame {
        Frame {
            index: 7,
            time_code: 3733,
            poses: [0.1; 3 * NUM_JOINTS],
            expressions: vec![0.2; 3],
            trans: [0.0, 1.0, 2.0],
            contacts: [0.0; 4],
        }
    }

    #[test]
    fn expressions_are_zero_padded() {
        let m = motion_frame(&frame(), None);
        assert!(m.pose.iter().flatten().all(|&v| v == 0.1));
        assert_eq!(&m.expression[..3], &[0.2; 3]);
        assert!(m.expression[3..].iter().all(|&e| e == 0.0));
        assert_eq!(m.trans, [0.0, 1.0, 2.0]);
    }
}
