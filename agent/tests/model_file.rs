//! Model files: bit-exact round trip and refusal of every kind of bad file
//! with a message naming the file, the tensor and what was expected.

mod common;

use lkmrl_agent::layout::{ACTOR_PARAMS, CRITIC_PARAMS};
use lkmrl_agent::test_support;
use lkmrl_agent::{load_model, save_model, ModelMeta, ModelPaths, Normalization, PolicyNet, Role};
use safetensors::Dtype;
use serde_json::json;
use std::path::{Path, PathBuf};

fn meta() -> ModelMeta {
    let training = json!({"episodes": 1000, "lr": 1e-4})
        .as_object()
        .unwrap()
        .clone();
    let mut meta = ModelMeta::new("level1_car", Role::Car, 1, 42, training);
    meta.curve = Some("level1_car.curve.csv".into());
    meta
}

/// Saves the random network under `<test dir>/level1_car` and returns the stem.
fn saved(test: &str) -> (PathBuf, PolicyNet) {
    let stem = common::scratch_dir(test).join("level1_car");
    let net = test_support::random_net(7);
    save_model(&stem, &net, &meta()).unwrap();
    (stem, net)
}

fn load_error(path: &Path) -> String {
    load_model(path).unwrap_err().to_string()
}

#[test]
fn round_trip_is_bit_exact_from_any_file_of_the_pair() {
    let (stem, net) = saved("round_trip");
    let paths = ModelPaths::resolve(&stem);
    for path in [stem.clone(), paths.weights.clone(), paths.sidecar.clone()] {
        let (loaded, loaded_meta) = load_model(&path).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(loaded.actor_params()), bits(net.actor_params()));
        assert_eq!(bits(loaded.critic_params()), bits(net.critic_params()));
        assert_eq!(loaded.normalization(), net.normalization());
        assert_eq!(loaded_meta, meta());
    }
    let sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&paths.sidecar).unwrap()).unwrap();
    assert_eq!(sidecar["format"], "lkmrl-policy");
    assert_eq!(sidecar["format_version"], 1);
    assert_eq!(sidecar["role"], "car");
    assert_eq!(
        sidecar["architecture"],
        json!({"inputs": 12, "hidden": [64, 32], "actions": 3})
    );
    assert_eq!(
        sidecar["action_order"],
        json!(["decelerate", "cruise", "accelerate"])
    );
    assert_eq!(sidecar["library_version"], env!("CARGO_PKG_VERSION"));
}

#[test]
fn a_stem_with_dots_keeps_them() {
    let paths = ModelPaths::resolve("models/level1.v2");
    assert_eq!(paths.weights, Path::new("models/level1.v2.safetensors"));
    assert_eq!(paths.sidecar, Path::new("models/level1.v2.json"));
}

#[test]
fn missing_sidecar_is_refused() {
    let (stem, _) = saved("missing_sidecar");
    std::fs::remove_file(ModelPaths::resolve(&stem).sidecar).unwrap();
    let msg = load_error(&stem);
    assert!(
        msg.contains("level1_car.json: cannot read model sidecar"),
        "{msg}"
    );
}

#[test]
fn missing_weights_are_refused() {
    let (stem, _) = saved("missing_weights");
    std::fs::remove_file(ModelPaths::resolve(&stem).weights).unwrap();
    let msg = load_error(&stem);
    assert!(msg.contains("level1_car.safetensors: cannot read"), "{msg}");
}

/// Rewrites one sidecar field and returns the load error.
fn sidecar_error(test: &str, key: &str, value: serde_json::Value) -> String {
    let (stem, _) = saved(test);
    let path = ModelPaths::resolve(&stem).sidecar;
    let mut sidecar: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    sidecar[key] = value;
    std::fs::write(&path, sidecar.to_string()).unwrap();
    load_error(&stem)
}

#[test]
fn wrong_sidecar_fields_are_refused() {
    let msg = sidecar_error("version", "format_version", json!(2));
    assert!(
        msg.ends_with("level1_car.json: format_version is 2, this library reads 1"),
        "{msg}"
    );
    let msg = sidecar_error("format", "format", json!("onnx"));
    assert!(
        msg.contains("format is \"onnx\", expected \"lkmrl-policy\""),
        "{msg}"
    );
    let msg = sidecar_error(
        "arch",
        "architecture",
        json!({"inputs": 12, "hidden": [128], "actions": 3}),
    );
    assert!(msg.contains("architecture is"), "{msg}");
    let msg = sidecar_error(
        "order",
        "action_order",
        json!(["accelerate", "cruise", "decelerate"]),
    );
    assert!(msg.contains("action_order is"), "{msg}");
    let msg = sidecar_error("role", "role", json!("bicycle"));
    assert!(msg.contains("invalid model sidecar"), "{msg}");
    let msg = sidecar_error("training", "training", json!([1, 2]));
    assert!(msg.contains("invalid model sidecar"), "{msg}");
}

#[test]
fn unparsable_sidecar_is_refused() {
    let (stem, _) = saved("bad_json");
    std::fs::write(ModelPaths::resolve(&stem).sidecar, "{ not json").unwrap();
    assert!(load_error(&stem).contains("invalid model sidecar"));
}

/// Edits the weights file and returns the load error.
fn weights_error(
    test: &str,
    edit: impl FnOnce(&mut std::collections::BTreeMap<String, common::RawTensor>),
) -> String {
    let (stem, _) = saved(test);
    common::rewrite_tensors(&ModelPaths::resolve(&stem).weights, |t, _| edit(t));
    load_error(&stem)
}

#[test]
fn wrong_shape_names_tensor_and_both_shapes() {
    let msg = weights_error("shape", |t| {
        t.insert(
            "actor.fc2.weight".into(),
            (Dtype::F32, vec![32, 60], common::f32_bytes(&[0.1; 32 * 60])),
        );
    });
    assert!(
        msg.ends_with(
            "level1_car.safetensors: tensor actor.fc2.weight has shape [32, 60], expected [32, 64]"
        ),
        "{msg}"
    );
}

#[test]
fn nan_weight_is_refused() {
    let msg = weights_error("nan", |t| {
        let (_, _, bytes) = t.get_mut("critic.fc1.bias").unwrap();
        bytes[20..24].copy_from_slice(&f32::NAN.to_le_bytes());
    });
    assert!(
        msg.ends_with("tensor critic.fc1.bias element 5 is NaN, not finite"),
        "{msg}"
    );
}

#[test]
fn nan_in_a_saved_network_is_caught_on_load() {
    let stem = common::scratch_dir("nan_saved").join("m");
    let mut actor = vec![0.0; ACTOR_PARAMS];
    actor[3010] = f32::INFINITY;
    let net = PolicyNet::new(actor, vec![0.0; CRITIC_PARAMS], Normalization::identity()).unwrap();
    save_model(&stem, &net, &meta()).unwrap();
    let msg = load_error(&stem);
    assert!(
        msg.contains("tensor actor.out.bias element 2 is inf"),
        "{msg}"
    );
}

#[test]
fn missing_and_extra_tensors_are_refused() {
    let msg = weights_error("missing", |t| {
        t.remove("critic.out.bias");
    });
    assert!(msg.ends_with("tensor critic.out.bias is missing"), "{msg}");
    let msg = weights_error("extra", |t| {
        t.insert(
            "actor.fc3.weight".into(),
            (Dtype::F32, vec![1], common::f32_bytes(&[0.0])),
        );
    });
    assert!(msg.contains("unexpected tensor actor.fc3.weight"), "{msg}");
}

#[test]
fn wrong_dtype_is_refused() {
    let msg = weights_error("dtype", |t| {
        t.insert("norm.mean".into(), (Dtype::F64, vec![12], vec![0; 96]));
    });
    assert!(
        msg.contains("tensor norm.mean has dtype F64, expected F32"),
        "{msg}"
    );
}

#[test]
fn zero_std_is_refused() {
    let msg = weights_error("std", |t| {
        let mut std = [1.0f32; 12];
        std[2] = 0.0;
        t.insert(
            "norm.std".into(),
            (Dtype::F32, vec![12], common::f32_bytes(&std)),
        );
    });
    assert!(
        msg.contains("level1_car.safetensors: norm.std[2] = 0"),
        "{msg}"
    );
}

#[test]
fn truncated_weights_are_refused() {
    let (stem, _) = saved("truncated");
    let path = ModelPaths::resolve(&stem).weights;
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() - 100]).unwrap();
    let msg = load_error(&stem);
    assert!(
        msg.contains("level1_car.safetensors: not a valid safetensors file"),
        "{msg}"
    );
    std::fs::write(&path, &bytes[..4]).unwrap();
    assert!(load_error(&stem).contains("not a valid safetensors file"));
}
