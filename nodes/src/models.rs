//! Loading what the nodes run: policy models, the COLA gradient buffer, the
//! scenario. Every failure names the file and what is wrong, and a node
//! refuses to start on it (before joining the DDS network).

use anyhow::Context as _;
use lkmrl_agent::{load_model, GradientBuffer, ModelMeta, ModelPaths, PolicyNet, Role};
use lkmrl_sim::ScenarioConfig;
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
