//! `POST /v1/generate?format=glb|vrma` through a real server on a loopback port (issue 13):
//! the files pass the Khronos glTF validator (`node tests/browser/validate_gltf.mjs`, npm
//! `gltf-validator`), their contents are what PROTOCOL §14.4 says (names, hierarchy, accessor
//! counts, 1/30 s times, unit quaternions, the `VRMC_vrm_animation` extension), and forward
//! kinematics of their nodes gives the server's `joint_positions` (the VRMA's shifted to the
//! ground of §6.3). The `vrm` group of the same request must carry the same values as the VRMA.
//!
//! The validator needs `node` and `npm ci --prefix tests/browser`. Without them that part prints
//! a skip note and passes, unless `MAMBATALK_REQUIRE_BROWSER=1` (CI), where it fails.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use mambatalk_protocol::skeleton::{EYE_JOINTS, JOINT_NAMES, JOINT_PARENTS, VRM_BONE_NAMES};
use mambatalk_protocol::vrm::{VRM_EXPRESSIONS_ITEM, VRM_HIPS_ITEM};
use mambatalk_protocol::{ChannelGroup, FrameBatch};
use mambatalk_tests::{TestServer, beat2_16k, test_config};
use serde_json::Value;

const SECONDS: f64 = 2.0;

/// A parsed GLB: its JSON and its BIN chunk.
struct Glb {
    json: Value,
    bin: Vec<u8>,
}

impl Glb {
    fn parse(bytes: &[u8]) -> Glb {
        let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap()) as usize;
        assert_eq!(&bytes[..4], b"glTF");
        assert_eq!(u32_at(4), 2, "GLB version");
        assert_eq!(u32_at(8), bytes.len(), "GLB length");
        let json_len = u32_at(12);
        assert_eq!(u32_at(16), 0x4E4F_534A, "JSON chunk");
        assert_eq!(json_len % 4, 0);
        let json = serde_json::from_slice(&bytes[20..20 + json_len]).unwrap();
        let bin_at = 20 + json_len;
        let bin_len = u32_at(bin_at);
        assert_eq!(u32_at(bin_at + 4), 0x004E_4942, "BIN chunk");
        assert_eq!(bin_at + 8 + bin_len, bytes.len());
        Glb {
            json,
            bin: bytes[bin_at + 8..].to_vec(),
        }
    }

    /// Accessor `i` as floats (tightly packed f32), and its count.
    fn floats(&self, i: usize) -> (Vec<f32>, usize) {
        let a = &self.json["accessors"][i];
        assert_eq!(a["componentType"], 5126);
        let view = &self.json["bufferViews"][a["bufferView"].as_u64().unwrap() as usize];
        let offset = view["byteOffset"].as_u64().unwrap_or(0) as usize;
        let len = view["byteLength"].as_u64().unwrap() as usize;
        let values = self.bin[offset..offset + len]
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        (values, a["count"].as_u64().unwrap() as usize)
    }

    /// `(node, path) -> values` of every channel of animation 0, checking the shared sampler
    /// input: `frames` times `i / 30` s, `LINEAR`.
    fn channels(&self, frames: usize) -> Vec<(usize, String, Vec<f32>)> {
        let anim = &self.json["animations"][0];
        let mut out = Vec::new();
        for c in anim["channels"].as_array().unwrap() {
            let s = &anim["samplers"][c["sampler"].as_u64().unwrap() as usize];
            assert_eq!(s["interpolation"], "LINEAR");
            let (times, n) = self.floats(s["input"].as_u64().unwrap() as usize);
            assert_eq!(n, frames);
            for (i, t) in times.iter().enumerate() {
                assert!((f64::from(*t) - i as f64 / 30.0).abs() < 1e-6, "time {i}");
            }
            let (values, count) = self.floats(s["output"].as_u64().unwrap() as usize);
            assert_eq!(count, frames, "accessor count = frames");
            let path = c["target"]["path"].as_str().unwrap().to_owned();
            let width = if path == "rotation" { 4 } else { 3 };
            assert_eq!(values.len(), width * frames);
            if path == "rotation" {
                for q in values.chunks_exact(4) {
                    let n: f32 = q.iter().map(|v| v * v).sum();
                    assert!((n.sqrt() - 1.0).abs() < 1e-5, "unit quaternion {q:?}");
                }
            }
            let node = c["target"]["node"].as_u64().unwrap() as usize;
            out.push((node, path, values));
        }
        out
    }
}

/// `q · v · q*` for a glTF quaternion `x, y, z, w`.
fn rotate(q: [f32; 4], v: [f32; 3]) -> [f32; 3] {
    let (u, w) = ([q[0], q[1], q[2]], q[3]);
    let cross = |a: [f32; 3], b: [f32; 3]| {
        [
            a[1] * b[2] - a[2] * b[1],
            a[2] * b[0] - a[0] * b[2],
            a[0] * b[1] - a[1] * b[0],
        ]
    };
    let t = cross(u, v).map(|c| 2.0 * c);
    let ut = cross(u, t);
    [0, 1, 2].map(|k| v[k] + w * t[k] + ut[k])
}

/// `a · b` for glTF quaternions.
fn mul(a: [f32; 4], b: [f32; 4]) -> [f32; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// World positions of every node at frame `k`: rest translations and rotations, overridden by
/// the animation's values at that frame.
fn forward_kinematics(
    glb: &Glb,
    channels: &[(usize, String, Vec<f32>)],
    k: usize,
) -> Vec<[f32; 3]> {
    let nodes = glb.json["nodes"].as_array().unwrap();
    let mut local_t: Vec<[f32; 3]> = nodes
        .iter()
        .map(|n| {
            let t = n["translation"].as_array();
            t.map_or([0.0; 3], |t| {
                [0, 1, 2].map(|i| t[i].as_f64().unwrap() as f32)
            })
        })
        .collect();
    let mut local_r = vec![[0.0, 0.0, 0.0, 1.0f32]; nodes.len()];
    for (node, path, values) in channels {
        match path.as_str() {
            "rotation" => local_r[*node] = values[4 * k..4 * k + 4].try_into().unwrap(),
            "translation" => local_t[*node] = values[3 * k..3 * k + 3].try_into().unwrap(),
            other => panic!("unexpected path {other}"),
        }
    }
    let mut parent = vec![None; nodes.len()];
    for (i, n) in nodes.iter().enumerate() {
        for c in n["children"].as_array().into_iter().flatten() {
            parent[c.as_u64().unwrap() as usize] = Some(i);
        }
    }
    let mut world_p = vec![[0.0f32; 3]; nodes.len()];
    let mut world_r = vec![[0.0, 0.0, 0.0, 1.0f32]; nodes.len()];
    // Parents precede children in both files.
    for i in 0..nodes.len() {
        match parent[i] {
            None => {
                world_p[i] = local_t[i];
                world_r[i] = local_r[i];
            }
            Some(p) => {
                assert!(p < i, "parent {p} after child {i}");
                let d = rotate(world_r[p], local_t[i]);
                world_p[i] = [0, 1, 2].map(|a| world_p[p][a] + d[a]);
                world_r[i] = mul(world_r[p], local_r[i]);
            }
        }
    }
    world_p
}

fn wav(samples: &[f32]) -> Vec<u8> {
    mambatalk_tests::wav_16k(samples, false)
}

async fn post(server: &TestServer, query: &str, body: &[u8]) -> reqwest::Response {
    let r = reqwest::Client::builder()
        .timeout(Duration::from_secs(300))
        .build()
        .unwrap()
        .post(server.http(&format!("/v1/generate{query}")))
        .header("content-type", "audio/wav")
        .body(body.to_vec())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status().as_u16(), 200, "{query}");
    r
}

/// The three responses for the same audio: the JSON batch (joint positions and the `vrm`
/// group), the GLB and the VRMA bytes.
async fn generate() -> (FrameBatch, Vec<u8>, Vec<u8>) {
    let server = TestServer::start(test_config()).await;
    let audio = wav(&beat2_16k(SECONDS));
    let json = post(
        &server,
        "?body=false&hands=false&face=false&trans=false&joint_positions=true&vrm=true",
        &audio,
    )
    .await
    .bytes()
    .await
    .unwrap();
    let json: Value = serde_json::from_slice(&json).unwrap();
    let names: Vec<&str> = json["vrm_bone_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(names, VRM_BONE_NAMES);
    assert_eq!(json["vrm_expression_names"], serde_json::json!(["aa"]));
    let batch = FrameBatch::from_json(&json["batch"].to_string()).unwrap();
    let mut files = Vec::new();
    for format in ["glb", "vrma"] {
        let r = post(&server, &format!("?format={format}"), &audio).await;
        assert_eq!(r.headers()["content-type"], "model/gltf-binary");
        let disposition = r.headers()["content-disposition"].to_str().unwrap();
        assert!(
            disposition.ends_with(&format!(".{format}\"")),
            "{disposition}"
        );
        files.push(r.bytes().await.unwrap().to_vec());
    }
    server.shutdown().await.unwrap();
    let vrma = files.pop().unwrap();
    let glb = files.pop().unwrap();
    (batch, glb, vrma)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn glb_and_vrma_files_are_valid_and_match_the_frames() {
    let (batch, glb_bytes, vrma_bytes) = generate().await;
    let frames = batch.count();
    assert_eq!(frames, (SECONDS * 30.0) as usize);
    check_glb(&Glb::parse(&glb_bytes), &batch);
    check_vrma(&Glb::parse(&vrma_bytes), &batch);
    validate(&[("motion.glb", &glb_bytes), ("motion.vrma", &vrma_bytes)]).await;
}

/// Joint positions of frame `k` of the batch.
fn joint_positions(batch: &FrameBatch, k: usize) -> Vec<[f32; 3]> {
    let g = batch.group(k, ChannelGroup::JointPositions).unwrap();
    g.chunks_exact(3).map(|p| [p[0], p[1], p[2]]).collect()
}

fn check_glb(glb: &Glb, batch: &FrameBatch) {
    let nodes = glb.json["nodes"].as_array().unwrap();
    let names: Vec<&str> = nodes.iter().map(|n| n["name"].as_str().unwrap()).collect();
    assert_eq!(names, JOINT_NAMES);
    assert!(glb.json.get("meshes").is_none(), "no mesh");
    assert_eq!(glb.json["skins"][0]["joints"].as_array().unwrap().len(), 55);
    let channels = glb.channels(batch.count());
    assert_eq!(channels.len(), 56);
    for k in [0, batch.count() / 2, batch.count() - 1] {
        let fk = forward_kinematics(glb, &channels, k);
        for (j, (a, b)) in fk.iter().zip(joint_positions(batch, k)).enumerate() {
            for ax in 0..3 {
                assert!(
                    (a[ax] - b[ax]).abs() < 1e-4,
                    "frame {k} joint {j}: {a:?} vs {b:?}"
                );
            }
        }
    }
    // The node tree is the SMPL-X tree.
    for (j, n) in nodes.iter().enumerate() {
        for c in n["children"].as_array().into_iter().flatten() {
            assert_eq!(JOINT_PARENTS[c.as_u64().unwrap() as usize], j as i8);
        }
    }
}

fn check_vrma(vrma: &Glb, batch: &FrameBatch) {
    let j = &vrma.json;
    assert!(
        j["extensionsUsed"]
            .as_array()
            .unwrap()
            .contains(&"VRMC_vrm_animation".into())
    );
    let ext = &j["extensions"]["VRMC_vrm_animation"];
    assert_eq!(ext["specVersion"], "1.0");
    let nodes = j["nodes"].as_array().unwrap();
    let bones = ext["humanoid"]["humanBones"].as_object().unwrap();
    assert_eq!(bones.len(), 53, "every bone but the eyes");
    // joint -> node, checking names and indices.
    let mut node_of = [None; 55];
    for (name, bone) in bones {
        let joint = VRM_BONE_NAMES.iter().position(|b| b == name);
        let joint = joint.unwrap_or_else(|| panic!("not a VRM bone: {name}"));
        assert!(!EYE_JOINTS.contains(&joint), "the eyes are never bones");
        let node = bone["node"].as_u64().unwrap() as usize;
        assert_eq!(nodes[node]["name"], name.as_str());
        assert!(
            nodes[node].get("rotation").is_none(),
            "identity rest rotation"
        );
        node_of[joint] = Some(node);
    }
    let aa_node = ext["expressions"]["preset"]["aa"]["node"].as_u64().unwrap() as usize;
    let look_node = ext["lookAt"]["node"].as_u64().unwrap() as usize;
    assert_eq!(nodes[aa_node]["name"], "aa");
    assert_eq!(nodes[look_node]["name"], "lookAt");
    assert_eq!(
        ext["lookAt"]["offsetFromHeadBone"]
            .as_array()
            .unwrap()
            .len(),
        3
    );

    let frames = batch.count();
    let channels = vrma.channels(frames);
    let hips = node_of[0].unwrap();
    for (node, path, values) in &channels {
        if path == "translation" {
            assert!(
                *node == hips || *node == aa_node,
                "translation on node {node}"
            );
        }
        for k in 0..frames {
            let vrm = batch.group(k, ChannelGroup::Vrm).unwrap();
            let expected: Vec<f32> = if *node == aa_node {
                let w = vrm[4 * VRM_EXPRESSIONS_ITEM];
                assert!((0.0..=1.0).contains(&w));
                vec![w, 0.0, 0.0]
            } else if *node == look_node {
                continue;
            } else if path == "translation" {
                vrm[4 * VRM_HIPS_ITEM..4 * VRM_HIPS_ITEM + 3].to_vec()
            } else {
                let joint = node_of.iter().position(|n| *n == Some(*node)).unwrap();
                // The vrm group's w, x, y, z is the file's x, y, z, w.
                let q = &vrm[4 * joint..4 * joint + 4];
                vec![q[1], q[2], q[3], q[0]]
            };
            let width = expected.len();
            let got = &values[width * k..width * (k + 1)];
            for (a, b) in got.iter().zip(&expected) {
                assert!(
                    (a - b).abs() < 1e-5,
                    "node {node} {path} frame {k}: {got:?} vs {expected:?}"
                );
            }
        }
    }
    // Forward kinematics equals the joint positions (the hips are the world pelvis, §6.3; the
    // offset below is 0 and stays in so that a shifted root would still be named).
    let ground = batch.group(0, ChannelGroup::JointPositions).unwrap()[1]
        - batch.group(0, ChannelGroup::Vrm).unwrap()[4 * VRM_HIPS_ITEM + 1];
    for k in [0, frames / 2, frames - 1] {
        let fk = forward_kinematics(vrma, &channels, k);
        for (joint, p) in joint_positions(batch, k).iter().enumerate() {
            let Some(node) = node_of[joint] else { continue };
            let expected = [p[0], p[1] - ground, p[2]];
            for ax in 0..3 {
                assert!(
                    (fk[node][ax] - expected[ax]).abs() < 1e-4,
                    "frame {k} joint {joint}"
                );
            }
        }
    }
}

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Runs the Khronos validator on the files; 0 errors each.
async fn validate(files: &[(&str, &[u8])]) {
    let root = repo_root();
    let missing = if !root
        .join("tests/browser/node_modules/gltf-validator/package.json")
        .exists()
    {
        Some("tests/browser/node_modules/gltf-validator is missing (npm ci --prefix tests/browser)")
    } else if std::process::Command::new("node")
        .arg("--version")
        .stdin(Stdio::null())
        .output()
        .map_or(true, |o| !o.status.success())
    {
        Some("node is not runnable")
    } else {
        None
    };
    if let Some(why) = missing {
        mambatalk_tests::skip_unless_required("the glTF validator", why);
        return;
    }
    let dir = std::env::temp_dir().join(format!("mambatalk-gltf-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut args = vec![root.join("tests/browser/validate_gltf.mjs")];
    for (name, bytes) in files {
        let path = dir.join(name);
        std::fs::write(&path, bytes).unwrap();
        args.push(path);
    }
    let out = tokio::time::timeout(
        Duration::from_secs(120),
        tokio::process::Command::new("node")
            .args(&args)
            .current_dir(&root)
            .stdin(Stdio::null())
            .kill_on_drop(true)
            .output(),
    )
    .await
    .expect("the validator timed out")
    .unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let stdout = String::from_utf8_lossy(&out.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "validator: {stdout}");
    let reports: Vec<Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(reports.len(), files.len());
    for r in reports {
        assert_eq!(r["errors"], 0, "{r}");
    }
}
