//! glTF 2.0 binary (GLB) encoding: a small accessor builder, the GLB container, and the plain
//! skeleton animation of `format=glb`.
//!
//! # `format=glb`
//!
//! One node per SMPL-X joint (55, named as `ready.joint_names`, node index = joint index), the
//! SMPL-X tree as the node hierarchy, each node's rest `translation` the rest-pose bone vector
//! of the built-in skeleton (metres; the root `pelvis` at its absolute rest position), no rest
//! rotation. A skin lists the 55 joints (inverse bind matrices = the inverse rest transforms) so
//! that importers build an armature; there is no mesh (the SMPL-X mesh may not be
//! redistributed). One animation: a `rotation` channel per joint (the joint's SMPL-X local
//! rotation as a unit quaternion `x, y, z, w`, the skeleton's mean hand pose added on the
//! hands, as for BVH) and a `translation` channel on `pelvis` (`rest pelvis + trans`), all on
//! one time accessor `i / 30` s, `LINEAR` interpolation. Forward kinematics of the nodes gives
//! exactly the server's `joint_positions`.

use mambatalk_model::kinematics::Skeleton;
use mambatalk_model::skeleton::{JOINT_NAMES, NUM_JOINTS};
use mambatalk_model::stream::session::Frame;
use mambatalk_protocol::rotation::axis_angle_to_quaternion;
use serde_json::{Value, json};

use super::{EXPORT_FPS, ExportError, check_frames};

/// The `asset.generator` of every file.
pub const GENERATOR: &str = concat!("mambatalk-server ", env!("CARGO_PKG_VERSION"));
/// glTF component type of `f32`.
const FLOAT: u32 = 5126;
/// The GLB chunk types.
const CHUNK_JSON: u32 = 0x4E4F_534A;
const CHUNK_BIN: u32 = 0x004E_4942;

/// The binary buffer of a glTF file under construction, with its buffer views and accessors.
#[derive(Debug, Default)]
pub struct Builder {
    bin: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

impl Builder {
    /// Appends `values` (`count × width` floats) as a float accessor of type `kind`
    /// (`SCALAR`, `VEC3`, `VEC4` or `MAT4`, `width` floats each) with its own buffer view;
    /// `min`/`max` per component are written when `bounds` is set. Returns the accessor index.
    pub fn floats(&mut self, values: &[f32], kind: &str, width: usize, bounds: bool) -> usize {
        let offset = self.bin.len();
        for v in values {
            self.bin.extend_from_slice(&v.to_le_bytes());
        }
        self.views.push(json!({
            "buffer": 0,
            "byteOffset": offset,
            "byteLength": 4 * values.len(),
        }));
        let mut accessor = json!({
            "bufferView": self.views.len() - 1,
            "componentType": FLOAT,
            "count": values.len() / width.max(1),
            "type": kind,
        });
        if bounds {
            let mut min = vec![f32::INFINITY; width];
            let mut max = vec![f32::NEG_INFINITY; width];
            for item in values.chunks_exact(width.max(1)) {
                for (k, &v) in item.iter().enumerate() {
                    min[k] = min[k].min(v);
                    max[k] = max[k].max(v);
                }
            }
            accessor["min"] = json!(min);
            accessor["max"] = json!(max);
        }
        self.accessors.push(accessor);
        self.accessors.len() - 1
    }

    /// The GLB file of the glTF JSON `root` (without `buffers`, `bufferViews`, `accessors`,
    /// which are added from this builder).
    pub fn into_glb(self, mut root: Value) -> Result<Vec<u8>, ExportError> {
        root["buffers"] = json!([{ "byteLength": self.bin.len() }]);
        root["bufferViews"] = Value::Array(self.views);
        root["accessors"] = Value::Array(self.accessors);
        let json = serde_json::to_vec(&root).map_err(|e| ExportError::Json(e.to_string()))?;
        Ok(glb(json, self.bin))
    }
}

/// The GLB container: the 12-byte header (`glTF`, version 2, total length), the JSON chunk
/// padded with spaces and the BIN chunk padded with zeros, both to 4 bytes.
pub fn glb(mut json: Vec<u8>, mut bin: Vec<u8>) -> Vec<u8> {
    while !json.len().is_multiple_of(4) {
        json.push(b' ');
    }
    while !bin.len().is_multiple_of(4) {
        bin.push(0);
    }
    let total = 12 + 8 + json.len() + 8 + bin.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    for n in [total as u32, json.len() as u32, CHUNK_JSON] {
        out.extend_from_slice(&n.to_le_bytes());
    }
    out.extend_from_slice(&json);
    out.extend_from_slice(&(bin.len() as u32).to_le_bytes());
    out.extend_from_slice(&CHUNK_BIN.to_le_bytes());
    out.extend_from_slice(&bin);
    out
}

/// The one animation of an export: `LINEAR` samplers over the frame times, one channel each.
#[derive(Debug)]
pub struct Animation {
    time: usize,
    samplers: Vec<Value>,
    channels: Vec<Value>,
}

impl Animation {
    /// An animation of `frames` keyframes (`i / 30` s, an accessor of `b`).
    pub fn new(b: &mut Builder, frames: usize) -> Self {
        let time = b.floats(&frame_times(frames), "SCALAR", 1, true);
        Animation {
            time,
            samplers: Vec::new(),
            channels: Vec::new(),
        }
    }

    /// Animates `path` (`translation` or `rotation`) of `node` with the accessor `output`.
    pub fn track(&mut self, output: usize, node: usize, path: &str) {
        self.samplers
            .push(json!({"input": self.time, "output": output, "interpolation": "LINEAR"}));
        self.channels.push(
            json!({"sampler": self.samplers.len() - 1, "target": {"node": node, "path": path}}),
        );
    }

    /// The `animations` entry.
    pub fn into_json(self) -> Value {
        json!({"name": "motion", "samplers": self.samplers, "channels": self.channels})
    }
}

/// The times of `frames` frames, `i / 30` s.
pub fn frame_times(frames: usize) -> Vec<f32> {
    (0..frames)
        .map(|i| (i as f64 / f64::from(EXPORT_FPS)) as f32)
        .collect()
}

/// A glTF quaternion `x, y, z, w` of an axis-angle rotation (radians).
pub fn quaternion_xyzw(aa: [f32; 3]) -> [f32; 4] {
    let [w, x, y, z] = axis_angle_to_quaternion(aa);
    [x, y, z, w]
}

/// The local rotation (axis-angle, radians) of joint `joint` in `frame`, with the skeleton's
/// mean hand pose added on the hand joints (as forward kinematics does).
pub fn local_rotation(frame: &Frame, skeleton: &Skeleton, joint: usize) -> [f32; 3] {
    let mut aa = [0.0f32; 3];
    for (k, a) in aa.iter_mut().enumerate() {
        *a = frame.poses.get(3 * joint + k).copied().unwrap_or(0.0);
    }
    let hand_mean = skeleton.hand_mean();
    let first_hand = NUM_JOINTS - hand_mean.len() / 3;
    if let Some(h) = joint.checked_sub(first_hand) {
        for (k, a) in aa.iter_mut().enumerate() {
            *a += hand_mean.get(3 * h + k).copied().unwrap_or(0.0);
        }
    }
    aa
}

/// The rest translation of joint `j` relative to its parent (m); the root's is absolute.
pub fn rest_offset(skeleton: &Skeleton, j: usize) -> [f32; 3] {
    let rest = skeleton.rest();
    match usize::try_from(skeleton.parents()[j]) {
        Ok(p) => [
            rest[j][0] - rest[p][0],
            rest[j][1] - rest[p][1],
            rest[j][2] - rest[p][2],
        ],
        Err(_) => rest[j],
    }
}

/// The rotation accessor of one joint over `frames`: `[T]` quaternions `x, y, z, w`.
pub fn rotation_track(
    b: &mut Builder,
    frames: &[Frame],
    rotation: impl Fn(&Frame) -> [f32; 3],
) -> usize {
    let values: Vec<f32> = frames
        .iter()
        .flat_map(|f| quaternion_xyzw(rotation(f)))
        .collect();
    b.floats(&values, "VEC4", 4, false)
}

/// Encodes frames as the plain SMPL-X skeleton animation of `format=glb` (module docs).
///
/// Shapes: `frames [T ≥ 1]` (each `poses [165]`, `trans [3]`) -> a GLB with 55 nodes, one skin
/// and one animation of 56 channels over `T` keyframes.
pub fn glb_smplx(frames: &[Frame], skeleton: &Skeleton) -> Result<Vec<u8>, ExportError> {
    check_frames(frames)?;
    if frames.is_empty() {
        return Err(ExportError::Empty);
    }
    let parents = skeleton.parents();
    let rest = skeleton.rest();
    let mut b = Builder::default();
    let mut animation = Animation::new(&mut b, frames.len());
    let root_track: Vec<f32> = frames
        .iter()
        .flat_map(|f| (0..3).map(|k| rest[0][k] + f.trans[k]))
        .collect();
    let root = b.floats(&root_track, "VEC3", 3, false);
    animation.track(root, 0, "translation");
    for j in 0..NUM_JOINTS {
        let track = rotation_track(&mut b, frames, |f| local_rotation(f, skeleton, j));
        animation.track(track, j, "rotation");
    }
    let inverse_bind: Vec<f32> = rest
        .iter()
        .flat_map(|p| {
            let mut m = [0.0f32; 16];
            m[0] = 1.0;
            m[5] = 1.0;
            m[10] = 1.0;
            m[15] = 1.0;
            m[12] = -p[0];
            m[13] = -p[1];
            m[14] = -p[2];
            m
        })
        .collect();
    let inverse_bind = b.floats(&inverse_bind, "MAT4", 16, false);
    let nodes: Vec<Value> = (0..NUM_JOINTS)
        .map(|j| {
            let children: Vec<usize> = (0..NUM_JOINTS)
                .filter(|&c| usize::try_from(parents[c]).ok() == Some(j))
                .collect();
            let mut node = json!({"name": JOINT_NAMES[j], "translation": rest_offset(skeleton, j)});
            if !children.is_empty() {
                node["children"] = json!(children);
            }
            node
        })
        .collect();
    let root = json!({
        "asset": {"version": "2.0", "generator": GENERATOR},
        "scene": 0,
        "scenes": [{"name": "smplx", "nodes": [0]}],
        "nodes": nodes,
        "skins": [{"name": "smplx", "skeleton": 0, "joints": (0..NUM_JOINTS).collect::<Vec<_>>(), "inverseBindMatrices": inverse_bind}],
        "animations": [animation.into_json()],
    });
    b.into_glb(root)
}
