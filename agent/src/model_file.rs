//! Model files: `<stem>.safetensors` (F32 weights in the [`crate::layout`]
//! names plus `norm.mean`, `norm.std`) and a `<stem>.json` sidecar
//! ([`ModelMeta`]). Format described in `agent/MODEL_FORMAT.md`. Loading is
//! strict: anything the network would not run correctly with is refused
//! with a message naming the file and the tensor.

use crate::layout::{ParamTensor, ACTIONS, ACTOR_LAYOUT, CRITIC_LAYOUT, HIDDEN1, HIDDEN2, INPUTS};
use crate::tensor_file::{write_tensors, OwnedTensor, TensorFile, TensorFileError};
use crate::{NetworkError, Normalization, PolicyNet};
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};
use std::path::{Path, PathBuf};

/// `format` of every policy sidecar.
pub const MODEL_FORMAT: &str = "lkmrl-policy";
/// Sidecar layout version this library reads and writes.
pub const MODEL_FORMAT_VERSION: u32 = 1;
/// Action names in probability-vector order.
pub const ACTION_ORDER: [&str; ACTIONS] = ["decelerate", "cruise", "accelerate"];
const NORM_MEAN: &str = "norm.mean";
const NORM_STD: &str = "norm.std";

/// Which side of the scenario a policy drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Car,
    Pedestrian,
}

/// Network shape recorded in the sidecar.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Architecture {
    pub inputs: usize,
    pub hidden: Vec<usize>,
    pub actions: usize,
}

impl Architecture {
    /// The only architecture this library runs: 12 → [64, 32] → 3.
    pub fn supported() -> Self {
        Self {
            inputs: INPUTS,
            hidden: vec![HIDDEN1, HIDDEN2],
            actions: ACTIONS,
        }
    }
}

/// The JSON sidecar. Unknown extra fields are ignored; `format` and
/// `format_version` decide compatibility.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    pub format: String,
    pub format_version: u32,
    /// Version of `lkmrl-agent` that wrote the file.
    pub library_version: String,
    /// Stable model name, e.g. `level1_car`; the agent's name in reports.
    pub name: String,
    pub role: Role,
    /// Cognitive level k.
    pub level: u32,
    pub architecture: Architecture,
    pub action_order: Vec<String>,
    /// Seed of the training run.
    pub seed: u64,
    /// The trainer's configuration, free-form.
    pub training: Map<String, Value>,
    /// Training curve CSV, relative to the sidecar's directory.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub curve: Option<String>,
}

impl ModelMeta {
    /// A sidecar for this library's format and architecture.
    pub fn new(
        name: impl Into<String>,
        role: Role,
        level: u32,
        seed: u64,
        training: Map<String, Value>,
    ) -> Self {
        Self {
            format: MODEL_FORMAT.to_owned(),
            format_version: MODEL_FORMAT_VERSION,
            library_version: env!("CARGO_PKG_VERSION").to_owned(),
            name: name.into(),
            role,
            level,
            architecture: Architecture::supported(),
            action_order: ACTION_ORDER.map(str::to_owned).to_vec(),
            seed,
            training,
            curve: None,
        }
    }
}

/// Why a model could not be loaded or saved.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{}: cannot read model sidecar: {source}", path.display())]
    SidecarRead {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: invalid model sidecar: {source}", path.display())]
    SidecarParse {
        path: PathBuf,
        source: serde_json::Error,
    },
    #[error("{}: format is {found}, expected \"{MODEL_FORMAT}\"", path.display())]
    Format { path: PathBuf, found: String },
    #[error("{}: format_version is {found}, this library reads {MODEL_FORMAT_VERSION}", path.display())]
    Version { path: PathBuf, found: String },
    #[error("{}: architecture is {found:?}, expected {:?}", path.display(), Architecture::supported())]
    Architecture { path: PathBuf, found: Architecture },
    #[error("{}: action_order is {found:?}, expected {ACTION_ORDER:?}", path.display())]
    ActionOrder { path: PathBuf, found: Vec<String> },
    #[error("{}: cannot write: {source}", path.display())]
    Write {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Network { path: PathBuf, source: NetworkError },
    #[error(transparent)]
    Tensor(#[from] TensorFileError),
}

/// The two files of one model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ModelPaths {
    pub weights: PathBuf,
    pub sidecar: PathBuf,
}

impl ModelPaths {
    /// From the stem or either file of the pair (`x`, `x.safetensors`,
    /// `x.json`). Suffixes are appended, so a stem with dots stays intact.
    pub fn resolve(path: impl AsRef<Path>) -> Self {
        let path = path.as_ref();
        let stem = match path.extension().and_then(|e| e.to_str()) {
            Some("safetensors" | "json") => path.with_extension(""),
            _ => path.to_owned(),
        };
        let with_suffix = |suffix: &str| {
            let mut s = stem.clone().into_os_string();
            s.push(suffix);
            PathBuf::from(s)
        };
        Self {
            weights: with_suffix(".safetensors"),
            sidecar: with_suffix(".json"),
        }
    }
}

/// Every tensor of a model file: the actor's, the critic's, then the
/// normalisation.
fn all_tensor_names() -> Vec<&'static str> {
    ACTOR_LAYOUT
        .iter()
        .chain(CRITIC_LAYOUT.iter())
        .map(|t| t.name)
        .chain([NORM_MEAN, NORM_STD])
        .collect()
}

/// Writes `<stem>.safetensors` and `<stem>.json`.
pub fn save_model(
    path_stem: impl AsRef<Path>,
    net: &PolicyNet,
    meta: &ModelMeta,
) -> Result<ModelPaths, ModelError> {
    let paths = ModelPaths::resolve(path_stem);
    let layer = |t: &ParamTensor, params: &[f32]| OwnedTensor::f32(t.name, t.shape(), t.of(params));
    let norm = net.normalization();
    let tensors: Vec<OwnedTensor> = ACTOR_LAYOUT
        .iter()
        .map(|t| layer(t, net.actor_params()))
        .chain(CRITIC_LAYOUT.iter().map(|t| layer(t, net.critic_params())))
        .chain([
            OwnedTensor::f32(NORM_MEAN, &[INPUTS], norm.mean()),
            OwnedTensor::f32(NORM_STD, &[INPUTS], norm.std()),
        ])
        .collect();
    write_tensors(&paths.weights, &tensors, None)?;
    // The sidecar last and atomically (a sibling file renamed over it): a
    // process killed while saving leaves no sidecar rather than a partial
    // one, so "the sidecar exists" means "the model is complete" (what
    // `lkmrl-train all` checks before keeping a stage on a rerun).
    let json = serde_json::to_string_pretty(meta).expect("a sidecar always serialises");
    let tmp = paths.sidecar.with_extension("json.tmp");
    std::fs::write(&tmp, json + "\n")
        .and_then(|()| std::fs::rename(&tmp, &paths.sidecar))
        .map_err(|source| ModelError::Write {
            path: paths.sidecar.clone(),
            source,
        })?;
    Ok(paths)
}

/// Loads a model from its stem or either of its files, refusing anything
/// that does not match this library's format exactly.
pub fn load_model(path: impl AsRef<Path>) -> Result<(PolicyNet, ModelMeta), ModelError> {
    let paths = ModelPaths::resolve(path);
    let meta = read_sidecar(&paths.sidecar)?;
    let file = TensorFile::read(&paths.weights)?;
    let reader = file.parse()?;
    reader.expect_exactly(&all_tensor_names())?;
    let read_network = |layout: &[ParamTensor; 6]| -> Result<Vec<f32>, TensorFileError> {
        let mut flat = Vec::new();
        for t in layout {
            flat.extend(reader.finite_f32(t.name, t.shape())?);
        }
        Ok(flat)
    };
    let actor = read_network(&ACTOR_LAYOUT)?;
    let critic = read_network(&CRITIC_LAYOUT)?;
    let as_input = |v: Vec<f32>| -> [f32; INPUTS] { v.try_into().expect("shape checked") };
    let mean = as_input(reader.finite_f32(NORM_MEAN, &[INPUTS])?);
    let std = as_input(reader.finite_f32(NORM_STD, &[INPUTS])?);
    let network_error = |source| ModelError::Network {
        path: paths.weights.clone(),
        source,
    };
    let norm = Normalization::new(mean, std).map_err(network_error)?;
    let net = PolicyNet::new(actor, critic, norm).map_err(network_error)?;
    Ok((net, meta))
}

/// Reads the sidecar, checking format and version before the rest so an
/// old or foreign file gets that message rather than a missing-field one.
fn read_sidecar(path: &Path) -> Result<ModelMeta, ModelError> {
    let text = std::fs::read_to_string(path).map_err(|source| ModelError::SidecarRead {
        path: path.to_owned(),
        source,
    })?;
    let parse_error = |source| ModelError::SidecarParse {
        path: path.to_owned(),
        source,
    };
    let value: Value = serde_json::from_str(&text).map_err(parse_error)?;
    let field = |key: &str| {
        value
            .get(key)
            .map_or("missing".to_owned(), Value::to_string)
    };
    if value.get("format").and_then(Value::as_str) != Some(MODEL_FORMAT) {
        return Err(ModelError::Format {
            path: path.to_owned(),
            found: field("format"),
        });
    }
    if value.get("format_version").and_then(Value::as_u64) != Some(MODEL_FORMAT_VERSION.into()) {
        return Err(ModelError::Version {
            path: path.to_owned(),
            found: field("format_version"),
        });
    }
    let meta: ModelMeta = serde_json::from_value(value).map_err(parse_error)?;
    if meta.architecture != Architecture::supported() {
        return Err(ModelError::Architecture {
            path: path.to_owned(),
            found: meta.architecture,
        });
    }
    if meta.action_order != ACTION_ORDER {
        return Err(ModelError::ActionOrder {
            path: path.to_owned(),
            found: meta.action_order,
        });
    }
    Ok(meta)
}
