//! Strict weight loading: every failure names the weight and the shapes involved.

use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use mambatalk_model::ModelError;
use mambatalk_model::vq::{VqConfig, VqVae};
use mambatalk_model::weights::Weights;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures")
}

fn face_weights() -> Weights {
    Weights::from_pytorch(
        fixtures().join("vqvae_face_official_format.bin"),
        &Device::Cpu,
    )
    .expect("official .bin")
}

const FACE: VqConfig = VqConfig {
    layers: 2,
    width: 256,
    dims: 106,
    codebook: 256,
    beta: 1.0,
    causal: false,
};

fn build(w: &Weights) -> Result<VqVae, ModelError> {
    w.build(DType::F32, &Device::Cpu, |vb| VqVae::new(FACE, vb))
}

#[test]
fn official_bin_loads_strictly() {
    build(&face_weights()).expect("the official checkpoint has exactly the module's weights");
}

#[test]
fn missing_weight_is_named() {
    let mut map = std::collections::HashMap::new();
    let w = face_weights();
    for name in w.names().into_iter().filter(|n| n != "decoder.main.4.bias") {
        map.insert(name.clone(), w.get(&name).expect("present").clone());
    }
    match build(&Weights::from_map(map)) {
        Err(ModelError::MissingWeight { name, expected }) => {
            assert_eq!(name, "decoder.main.4.bias");
            assert_eq!(expected, vec![106]);
        }
        other => panic!("expected MissingWeight, got {other:?}"),
    }
}

#[test]
fn unexpected_weight_is_named() {
    let mut w = face_weights();
    w.insert(
        "decoder.main.8.weight",
        Tensor::zeros((3, 3), DType::F32, &Device::Cpu).expect("zeros"),
    );
    match build(&w) {
        Err(e @ ModelError::UnexpectedWeights { .. }) => {
            assert!(e.to_string().contains("decoder.main.8.weight"), "{e}")
        }
        other => panic!("expected UnexpectedWeights, got {other:?}"),
    }
}

#[test]
fn shape_mismatch_names_expected_and_found() {
    let mut w = face_weights();
    w.insert(
        "quantizer.embedding.weight",
        Tensor::zeros((128, 256), DType::F32, &Device::Cpu).expect("zeros"),
    );
    match build(&w) {
        Err(ModelError::ShapeMismatch {
            name,
            expected,
            found,
        }) => {
            assert_eq!(name, "quantizer.embedding.weight");
            assert_eq!(expected, vec![256, 256]);
            assert_eq!(found, vec![128, 256]);
        }
        other => panic!("expected ShapeMismatch, got {other:?}"),
    }
}

#[test]
fn unreadable_checkpoint_is_a_file_error() {
    let dir = std::env::temp_dir().join(format!("mambatalk-weights-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let bad = dir.join("broken.bin");
    std::fs::write(&bad, b"not a zip archive").expect("write");
    assert!(matches!(
        Weights::from_pytorch(&bad, &Device::Cpu),
        Err(ModelError::File { .. })
    ));
    let bad_st = dir.join("broken.safetensors");
    std::fs::write(&bad_st, b"\x05\x00\x00\x00\x00\x00\x00\x00{...}").expect("write");
    assert!(matches!(
        Weights::from_safetensors(&bad_st, &Device::Cpu),
        Err(ModelError::File { .. })
    ));
    assert!(matches!(
        Weights::from_file(dir.join("weights.onnx"), &Device::Cpu),
        Err(ModelError::File { .. })
    ));
    std::fs::remove_dir_all(&dir).ok();
}

/// Safetensors and the official `.bin` of the same weights build identical models.
#[test]
fn safetensors_round_trip_equals_the_bin() {
    let w = face_weights();
    let dir = std::env::temp_dir().join(format!("mambatalk-weights-rt-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp dir");
    let path = dir.join("face.safetensors");
    let map: std::collections::HashMap<String, Tensor> = w
        .names()
        .into_iter()
        .map(|n| (n.clone(), w.get(&n).expect("present").clone()))
        .collect();
    candle_core::safetensors::save(&map, &path).expect("save");
    let a = build(&w).expect("bin");
    let b = build(&Weights::from_file(&path, &Device::Cpu).expect("load")).expect("safetensors");
    let x = Tensor::randn(0f32, 1.0, (1, 16, 106), &Device::Cpu).expect("input");
    let diff = (a.forward(&x).expect("a").rec_pose - b.forward(&x).expect("b").rec_pose)
        .expect("sub")
        .abs()
        .expect("abs")
        .max_all()
        .expect("max");
    assert_eq!(diff.to_scalar::<f32>().expect("scalar"), 0.0);
    std::fs::remove_dir_all(&dir).ok();
}
