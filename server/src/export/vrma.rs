//! `format=vrma`: VRM Animation 1.0 (a GLB with the `VRMC_vrm_animation` extension,
//! `specVersion` `"1.0"`).
//!
//! - **Humanoid**: one node per VRM bone of [`VRM_BONE_NAMES`] except the eyes (53 nodes, named
//!   as the bones, in SMPL-X joint order), the SMPL-X tree as the hierarchy, listed in
//!   `humanoid.humanBones.<bone>.node`. Rest pose: no rotation anywhere (world-aligned frames,
//!   facing +Z as the spec requires), translations the rest-pose bone vectors of the built-in
//!   SMPL-X skeleton; the root `hips` node sits at the rest pelvis above the ground (y = 0 is
//!   the lowest rest joint, PROTOCOL §6.3). The SMPL-X zero pose is close to, not exactly, the
//!   VRM T-pose (its arms slope about 16° down): a player that retargets by rest rotations, as
//!   three-vrm-animation does, applies each joint's SMPL-X local rotation unchanged to the
//!   normalized bone.
//! - **Animation**: one, 30 fps, `LINEAR`: a `rotation` channel per bone node (SMPL-X local
//!   rotation, mean hand pose added, quaternion `x, y, z, w`) and a `translation` channel on
//!   `hips` (the pelvis in the model's world, whose floor is at y = 0, metres, SMPL-X axes).
//! - **Expressions**: a root node `aa` (`expressions.preset.aa.node`) whose translation x is the
//!   `aa` weight ([`aa_weight`] of the jaw); no other preset (PROTOCOL §6.3 says why).
//! - **LookAt**: a root node `lookAt` (`lookAt.node`) whose rotation is the gaze: the mean of the
//!   two SMPL-X eye rotations (axis-angle averaged); `offsetFromHeadBone` is the rest midpoint
//!   of the eyes relative to the head. The eyes are never bones here.
//!
//! VRM 0.x targets face −Z; the player converts (three-vrm-animation does, from the model's
//! meta version), the file is always VRM 1.0.

use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::stream::session::Frame;
use mambatalk_protocol::skeleton::{EYE_JOINTS, HEAD_JOINT, JAW_JOINT, NUM_JOINTS, VRM_BONE_NAMES};
use mambatalk_protocol::vrm::aa_weight;
use serde_json::{Map, Value, json};

use super::gltf::{Animation, Builder, GENERATOR, local_rotation, rest_offset, rotation_track};
use super::{ExportError, check_frames};
use crate::ws::frames::{hips_position, rest_hips_above_ground};

/// The extension name.
pub const VRMA_EXTENSION: &str = "VRMC_vrm_animation";
/// Its `specVersion`.
pub const VRMA_SPEC_VERSION: &str = "1.0";

/// The node index of each SMPL-X joint in the file (`None` for the eyes).
pub fn bone_nodes() -> [Option<usize>; NUM_JOINTS] {
    let mut nodes = [None; NUM_JOINTS];
    let mut next = 0;
    for (j, node) in nodes.iter_mut().enumerate() {
        if !EYE_JOINTS.contains(&j) {
            *node = Some(next);
            next += 1;
        }
    }
    nodes
}

/// Encodes frames as a VRM Animation (module docs).
///
/// Shapes: `frames [T ≥ 1]` (each `poses [165]`, `expressions`, `trans [3]`) -> a GLB with 55
/// nodes (53 bones, `aa`, `lookAt`) and one animation of 56 channels over `T` keyframes.
pub fn vrma(frames: &[Frame], skeleton: &Skeleton) -> Result<Vec<u8>, ExportError> {
    check_frames(frames)?;
    if frames.is_empty() {
        return Err(ExportError::Empty);
    }
    let nodes_of = bone_nodes();
    let bones = nodes_of.iter().flatten().count();
    let (aa_node, look_node) = (bones, bones + 1);
    let mut b = Builder::default();
    let mut animation = Animation::new(&mut b, frames.len());

    let hips: Vec<f32> = frames
        .iter()
        .flat_map(|f| hips_position(skeleton, f.trans))
        .collect();
    let hips = b.floats(&hips, "VEC3", 3, false);
    animation.track(hips, 0, "translation");
    for (j, node) in nodes_of.iter().enumerate() {
        if let Some(node) = *node {
            let track = rotation_track(&mut b, frames, |f| local_rotation(f, skeleton, j));
            animation.track(track, node, "rotation");
        }
    }
    let aa: Vec<f32> = frames
        .iter()
        .flat_map(|f| [aa_weight(local_rotation(f, skeleton, JAW_JOINT)), 0.0, 0.0])
        .collect();
    let aa = b.floats(&aa, "VEC3", 3, false);
    animation.track(aa, aa_node, "translation");
    let gaze = rotation_track(&mut b, frames, |f| {
        let [l, r] = EYE_JOINTS.map(|j| local_rotation(f, skeleton, j));
        [0, 1, 2].map(|k| 0.5 * (l[k] + r[k]))
    });
    animation.track(gaze, look_node, "rotation");

    let root = json!({
        "asset": {"version": "2.0", "generator": GENERATOR},
        "extensionsUsed": [VRMA_EXTENSION],
        "extensions": {VRMA_EXTENSION: extension(skeleton, &nodes_of, aa_node, look_node)},
        "scene": 0,
        "scenes": [{"name": "vrma", "nodes": [0, aa_node, look_node]}],
        "nodes": nodes(skeleton, &nodes_of),
        "animations": [animation.into_json()],
    });
    b.into_glb(root)
}

/// The bone nodes (rest translations, children), then `aa` and `lookAt`.
fn nodes(skeleton: &Skeleton, nodes_of: &[Option<usize>; NUM_JOINTS]) -> Vec<Value> {
    let parents = skeleton.parents();
    let mut nodes = Vec::with_capacity(NUM_JOINTS);
    for (j, node) in nodes_of.iter().enumerate() {
        if node.is_none() {
            continue;
        }
        let children: Vec<usize> = (0..NUM_JOINTS)
            .filter(|&c| usize::try_from(parents[c]).ok() == Some(j))
            .filter_map(|c| nodes_of[c])
            .collect();
        let translation = if j == 0 {
            rest_hips_above_ground(skeleton)
        } else {
            rest_offset(skeleton, j)
        };
        let mut n = json!({"name": VRM_BONE_NAMES[j], "translation": translation});
        if !children.is_empty() {
            n["children"] = json!(children);
        }
        nodes.push(n);
    }
    nodes.push(json!({"name": "aa"}));
    nodes.push(json!({"name": "lookAt"}));
    nodes
}

/// The `VRMC_vrm_animation` object.
fn extension(
    skeleton: &Skeleton,
    nodes_of: &[Option<usize>; NUM_JOINTS],
    aa_node: usize,
    look_node: usize,
) -> Value {
    let mut human_bones = Map::new();
    for (j, node) in nodes_of.iter().enumerate() {
        if let Some(node) = node {
            human_bones.insert(VRM_BONE_NAMES[j].to_owned(), json!({ "node": node }));
        }
    }
    let rest = skeleton.rest();
    let offset: [f32; 3] = [0, 1, 2]
        .map(|k| 0.5 * (rest[EYE_JOINTS[0]][k] + rest[EYE_JOINTS[1]][k]) - rest[HEAD_JOINT][k]);
    json!({
        "specVersion": VRMA_SPEC_VERSION,
        "humanoid": {"humanBones": human_bones},
        "expressions": {"preset": {"aa": {"node": aa_node}}},
        "lookAt": {"node": look_node, "offsetFromHeadBone": offset},
    })
}
