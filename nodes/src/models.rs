//! Loading what the nodes run: policy models, the COLA gradient buffer, the
//! scenario. Every failure names the file and what is wrong; a managed node
//! then stays unconfigured (with `autostart`, refuses to start before
//! joining the DDS network). The content hashes of the loaded files go to
//! the diagnostics.

use crate::lifecycle::ModelFile;
use anyhow::Context as _;
use lkmrl_agent::{load_model, GradientBuffer, ModelMeta, ModelPaths, PolicyNet, Role};
use lkmrl_sim::ScenarioConfig;
use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::Path;

/// Loads the policy model at `path` (stem or either file) for `what`
/// (e.g. "base policy"), checking it drives `role`.
pub fn load_policy(path: &str, what: &str, role: Role) -> anyhow::Result<(PolicyNet, ModelMeta)> {
    let paths = ModelPaths::resolve(path);
    for file in [&paths.weights, &paths.sidecar] {
        if !file.is_file() {
            anyhow::bail!(
                "{what} model file {} does not exist (parameter value `{path}`; the trainer writes \
                 models/*, tests make some with `cargo run -p lkmrl-nodes --example make_test_models`)",
                file.display()
            );
        }
    }
    let (net, meta) =
        load_model(path).with_context(|| format!("cannot load {what} model `{path}`"))?;
    anyhow::ensure!(
        meta.role == role,
        "{what} model {} drives the {:?}, expected the {:?}",
        paths.sidecar.display(),
        meta.role,
        role
    );
    Ok((net, meta))
}

/// Loads the level-1 pedestrian model at `path` (the `level1_pedestrian_model`
/// parameter of the simulator and the inference node).
pub fn load_level1_pedestrian(path: &str) -> anyhow::Result<(PolicyNet, ModelMeta)> {
    load_policy(path, "level-1 pedestrian", Role::Pedestrian)
}

/// Loads the COLA gradient buffer.
pub fn load_buffer(path: &str) -> anyhow::Result<GradientBuffer> {
    anyhow::ensure!(
        Path::new(path).is_file(),
        "COLA gradient buffer file {path} does not exist (set cola.gradient_buffer, or \
         cola.enabled:=false to run the base policy)"
    );
    GradientBuffer::load(path).with_context(|| format!("cannot load COLA gradient buffer {path}"))
}

/// The scenario from `path`, or the SPEC defaults when empty.
pub fn load_scenario(path: &str) -> anyhow::Result<ScenarioConfig> {
    if path.trim().is_empty() {
        return Ok(ScenarioConfig::default());
    }
    ScenarioConfig::from_file(Path::new(path)).map_err(|e| anyhow::anyhow!("{e}"))
}

/// The scenario of a node: [`load_scenario`], or with `test_speed_kmh` > 0
/// (a protocol run, docs/protocol.md) the scene of that test speed of the
/// file's `test:` section — the same scene `lkmrl-train protocol` drives
/// (`ScenarioConfig::at_test_speed`). A file without a test section or a
/// speed not on its grid is refused, naming the file and the field.
pub fn load_node_scenario(path: &str, test_speed_kmh: f32) -> anyhow::Result<ScenarioConfig> {
    let scenario = load_scenario(path)?;
    if test_speed_kmh == 0.0 {
        return Ok(scenario);
    }
    anyhow::ensure!(
        !path.trim().is_empty(),
        "test_speed_kmh is {test_speed_kmh}, but no scenario_file names the protocol test \
         (e.g. scenarios/cpna-25.yaml)"
    );
    scenario
        .at_test_speed(test_speed_kmh)
        .map_err(|e| anyhow::anyhow!("{}", e.in_file(path)))
}

/// SHA-256 of a file's content, lower-case hex.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut chunk = vec![0u8; 1 << 16];
    loop {
        let n = file.read(&mut chunk)?;
        if n == 0 {
            break;
        }
        hasher.update(&chunk[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// One loaded file with its hash, labelled `label`.
pub fn model_file(label: &str, path: &Path) -> anyhow::Result<ModelFile> {
    let sha256 =
        sha256_file(path).with_context(|| format!("cannot hash {label} {}", path.display()))?;
    Ok(ModelFile {
        label: label.to_string(),
        path: path.to_path_buf(),
        sha256,
    })
}

/// The two files of the model pair given by `parameter` = `value` (stem or
/// either file), labelled `<parameter>.safetensors` and `<parameter>.json`.
pub fn model_pair_files(parameter: &str, value: &str) -> anyhow::Result<Vec<ModelFile>> {
    let paths = ModelPaths::resolve(value);
    Ok(vec![
        model_file(&format!("{parameter}.safetensors"), &paths.weights)?,
        model_file(&format!("{parameter}.json"), &paths.sidecar)?,
    ])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_of_known_content() {
        let dir = std::env::temp_dir().join(format!("lkmrl-sha-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("abc.bin");
        std::fs::write(&f, b"abc").unwrap();
        assert_eq!(
            sha256_file(&f).unwrap(),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
        let m = model_file("x", &f).unwrap();
        assert_eq!((m.label.as_str(), m.path.as_path()), ("x", f.as_path()));
        assert!(model_file("x", &dir.join("missing")).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
