//! ROS 2 style parameters: a YAML parameter file in the `--ros-args
//! --params-file` format plus `-p name:=value` overrides, parsed into a serde
//! struct.
//!
//! ```yaml
//! /**:                      # every node
//!   ros__parameters:
//!     qos_depth: 10
//! policy:                   # or /lkmrl/policy, /**/policy, /lkmrl/*
//!   ros__parameters:
//!     base_policy_model: models/level1_car
//!     cola:                 # nested maps are the dotted names `cola.alpha`, ...
//!       alpha: 0.001
//! ```
//!
//! Rules (those of rcl's parameter parser, where they apply):
//! - a top-level key selects nodes by fully qualified name; `*` matches one
//!   name token, `**` any number; a missing leading `/` is allowed;
//!   entries are applied in file order, later ones win; several files are
//!   applied in the order given, then the `-p` overrides;
//! - a value from `-p` is parsed as YAML (`3` integer, `3.0` double, `true`
//!   bool, `[a, b]` list, anything else a string);
//! - every parameter must be one the node declares (its defaults): an unknown
//!   name is an error naming it and the file, never silently ignored;
//! - an integer is accepted where a double is expected, and a scalar where a
//!   string is expected; other type mismatches are errors.

use serde::{de::DeserializeOwned, Serialize};
use serde_yaml::{Mapping, Value};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Flat parameter set: dotted name → value (leaves only; lists are leaves).
pub type FlatParams = BTreeMap<String, Value>;

/// Why parameters were refused.
#[derive(Debug, thiserror::Error)]
pub enum ParamError {
    #[error("cannot read parameter file {}: {source}", path.display())]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot parse parameter file {}: {source}", path.display())]
    Parse {
        path: PathBuf,
        source: serde_yaml::Error,
    },
    #[error("parameter file {}: {reason}", path.display())]
    Layout { path: PathBuf, reason: String },
    #[error("bad parameter override `{arg}`: {reason} (expected NAME:=VALUE)")]
    Override { arg: String, reason: String },
    #[error("unknown parameter `{name}` for node {node} (from {origin}){hint}")]
    Unknown {
        name: String,
        node: String,
        origin: String,
        hint: String,
    },
    #[error("parameter `{name}` of node {node} (from {origin}): expected {expected}, got {found}")]
    Type {
        name: String,
        node: String,
        origin: String,
        expected: String,
        found: String,
    },
    #[error("invalid parameters for node {node}: {reason}")]
    Invalid { node: String, reason: String },
}

/// Parameter structs check their values after parsing.
pub trait Validate {
    /// `Err(reason)` names the parameter and what is wrong with it.
    fn validate(&self) -> Result<(), String> {
        Ok(())
    }
}

/// Where the parameters of a node come from.
#[derive(Debug, Clone, Default)]
pub struct ParamSources {
    /// Parameter files, applied in order.
    pub files: Vec<PathBuf>,
    /// `NAME:=VALUE` overrides, applied after the files.
    pub overrides: Vec<String>,
}

/// The result of [`load`]: the typed parameters and the flat effective set.
#[derive(Debug, Clone)]
pub struct Loaded<T> {
    pub params: T,
    /// Every parameter with its effective value (defaults included).
    pub flat: FlatParams,
    /// Which file entries applied to this node (`file: key`), for the log.
    pub matched_entries: Vec<String>,
    /// Names set from outside the defaults (files or overrides).
    pub set_names: Vec<String>,
}

/// Loads the parameters of the node `fqn` (e.g. `/lkmrl/policy`).
pub fn load<T>(fqn: &str, sources: &ParamSources) -> Result<Loaded<T>, ParamError>
where
    T: Serialize + DeserializeOwned + Default + Validate,
{
    let defaults = flatten_value(
        &serde_yaml::to_value(T::default()).expect("parameter defaults always serialise"),
    );
    let mut flat = defaults.clone();
    let mut matched_entries = Vec::new();
    let mut set_names = Vec::new();

    for path in &sources.files {
        let text = std::fs::read_to_string(path).map_err(|source| ParamError::Read {
            path: path.clone(),
            source,
        })?;
        let origin = path.display().to_string();
        for (key, params) in node_entries(&text, path, fqn)? {
            matched_entries.push(format!("{origin}: {key}"));
            for (name, value) in params {
                let value = check_one(&defaults, fqn, &origin, &name, value)?;
                set_names.push(name.clone());
                flat.insert(name, value);
            }
        }
    }
    for arg in &sources.overrides {
        let (name, value) = parse_override(arg)?;
        let value = check_one(&defaults, fqn, "-p", &name, value)?;
        set_names.push(name.clone());
        flat.insert(name, value);
    }
    let params: T = serde_yaml::from_value(unflatten(&flat)).map_err(|e| ParamError::Invalid {
        node: fqn.to_string(),
        reason: e.to_string(),
    })?;
    params.validate().map_err(|reason| ParamError::Invalid {
        node: fqn.to_string(),
        reason,
    })?;
    set_names.sort();
    set_names.dedup();
    Ok(Loaded {
        params,
        flat,
        matched_entries,
        set_names,
    })
}

/// Parses `NAME:=VALUE` (the value as YAML, like rcl does).
pub fn parse_override(arg: &str) -> Result<(String, Value), ParamError> {
    let bad = |reason: &str| ParamError::Override {
        arg: arg.to_string(),
        reason: reason.to_string(),
    };
    let (name, value) = arg.split_once(":=").ok_or_else(|| bad("no `:=`"))?;
    let name = name.trim();
    if name.is_empty() {
        return Err(bad("empty name"));
    }
    let value = if value.trim().is_empty() {
        Value::String(String::new())
    } else {
        serde_yaml::from_str::<Value>(value).map_err(|e| bad(&format!("value is not YAML: {e}")))?
    };
    if matches!(value, Value::Mapping(_) | Value::Tagged(_)) {
        return Err(bad("the value must be a scalar or a list"));
    }
    Ok((name.to_string(), value))
}

/// The `ros__parameters` of every top-level entry of a parameter file that
/// selects `fqn`, flattened, in file order.
pub fn node_entries(
    text: &str,
    path: &Path,
    fqn: &str,
) -> Result<Vec<(String, FlatParams)>, ParamError> {
    let layout = |reason: String| ParamError::Layout {
        path: path.to_path_buf(),
        reason,
    };
    let root: Value = serde_yaml::from_str(text).map_err(|source| ParamError::Parse {
        path: path.to_path_buf(),
        source,
    })?;
    let root = match root {
        Value::Null => return Ok(Vec::new()),
        Value::Mapping(m) => m,
        other => {
            return Err(layout(format!(
                "the top level must map node names to `ros__parameters`, found {}",
                kind(&other)
            )))
        }
    };
    let mut out = Vec::new();
    for (key, entry) in root {
        let key = match key {
            Value::String(s) => s,
            other => return Err(layout(format!("node key {other:?} is not a string"))),
        };
        let Value::Mapping(entry) = entry else {
            return Err(layout(format!(
                "`{key}` must contain `ros__parameters:`, found {}",
                kind(&entry)
            )));
        };
        let mut params = None;
        for (k, v) in entry {
            match k.as_str() {
                Some("ros__parameters") => params = Some(v),
                _ => {
                    return Err(layout(format!(
                        "`{key}` may only contain `ros__parameters`, found `{}`",
                        scalar_text(&k)
                    )))
                }
            }
        }
        let params = params.ok_or_else(|| layout(format!("`{key}` has no `ros__parameters`")))?;
        if !node_pattern_matches(&key, fqn) {
            continue;
        }
        let flat = match params {
            Value::Null => FlatParams::new(),
            Value::Mapping(_) => flatten_value(&params),
            other => {
                return Err(layout(format!(
                    "`{key}.ros__parameters` must be a mapping, found {}",
                    kind(&other)
                )))
            }
        };
        out.push((key, flat));
    }
    Ok(out)
}

/// Does a parameter-file node key (`/**`, `policy`, `/lkmrl/*`, ...) select
/// the node with fully qualified name `fqn`?
pub fn node_pattern_matches(pattern: &str, fqn: &str) -> bool {
    let pat: Vec<&str> = pattern.split('/').filter(|t| !t.is_empty()).collect();
    let name: Vec<&str> = fqn.split('/').filter(|t| !t.is_empty()).collect();
    // A bare node name (no slash) matches the node in any namespace, as a
    // relative name resolved in the node's own namespace would.
    if !pattern.contains('/') {
        return name.last() == Some(&pattern) || pattern == "**";
    }
    fn go(p: &[&str], n: &[&str]) -> bool {
        match p.split_first() {
            None => n.is_empty(),
            Some((&"**", rest)) => (0..=n.len()).any(|k| go(rest, &n[k..])),
            Some((tok, rest)) => match n.split_first() {
                Some((ntok, nrest)) => (*tok == "*" || tok == ntok) && go(rest, nrest),
                None => false,
            },
        }
    }
    go(&pat, &name)
}

/// Flattens nested mappings into dotted names; lists and scalars are leaves.
pub fn flatten_value(value: &Value) -> FlatParams {
    fn walk(prefix: &str, value: &Value, out: &mut FlatParams) {
        match value {
            Value::Mapping(m) if !m.is_empty() || prefix.is_empty() => {
                for (k, v) in m {
                    let k = scalar_text(k);
                    let name = if prefix.is_empty() {
                        k
                    } else {
                        format!("{prefix}.{k}")
                    };
                    walk(&name, v, out);
                }
            }
            other => {
                out.insert(prefix.to_string(), other.clone());
            }
        }
    }
    let mut out = FlatParams::new();
    walk("", value, &mut out);
    out
}

/// Inverse of [`flatten_value`].
pub fn unflatten(flat: &FlatParams) -> Value {
    let mut root = Mapping::new();
    for (name, value) in flat {
        let mut node = &mut root;
        let mut parts = name.split('.').peekable();
        while let Some(part) = parts.next() {
            let key = Value::String(part.to_string());
            if parts.peek().is_none() {
                node.insert(key, value.clone());
            } else {
                let entry = node
                    .entry(key)
                    .or_insert_with(|| Value::Mapping(Mapping::new()));
                if !entry.is_mapping() {
                    *entry = Value::Mapping(Mapping::new());
                }
                node = entry.as_mapping_mut().expect("just made a mapping");
            }
        }
    }
    Value::Mapping(root)
}

/// The effective parameters as a parameter file for this node.
pub fn to_params_file(node_key: &str, flat: &FlatParams) -> String {
    let mut inner = Mapping::new();
    inner.insert("ros__parameters".into(), unflatten(flat));
    let mut root = Mapping::new();
    root.insert(node_key.into(), Value::Mapping(inner));
    serde_yaml::to_string(&Value::Mapping(root)).expect("parameters always serialise")
}

fn check_one(
    defaults: &FlatParams,
    node: &str,
    origin: &str,
    name: &str,
    value: Value,
) -> Result<Value, ParamError> {
    let Some(default) = defaults.get(name) else {
        return Err(ParamError::Unknown {
            name: name.to_string(),
            node: node.to_string(),
            origin: origin.to_string(),
            hint: unknown_hint(defaults, name),
        });
    };
    let mismatch = |expected: &str, value: &Value| ParamError::Type {
        name: name.to_string(),
        node: node.to_string(),
        origin: origin.to_string(),
        expected: expected.to_string(),
        found: format!("{} `{}`", kind(value), scalar_text(value)),
    };
    Ok(match (default, value) {
        // An optional parameter (default null) takes any value.
        (Value::Null, v) => v,
        (Value::Bool(_), v @ Value::Bool(_)) => v,
        (Value::Number(d), Value::Number(n)) => {
            if d.is_f64() || n.is_i64() || n.is_u64() {
                Value::Number(n)
            } else {
                return Err(mismatch("an integer", &Value::Number(n)));
            }
        }
        (Value::String(_), v @ Value::String(_)) => v,
        (Value::String(_), v @ (Value::Number(_) | Value::Bool(_))) => {
            Value::String(scalar_text(&v))
        }
        (Value::Sequence(_), v @ Value::Sequence(_)) => v,
        (Value::Sequence(_), Value::Null) => Value::Sequence(Vec::new()),
        (d, v) => return Err(mismatch(&kind(d), &v)),
    })
}

fn unknown_hint(defaults: &FlatParams, name: &str) -> String {
    let leaf = name.rsplit('.').next().unwrap_or(name);
    let mut close: Vec<&str> = defaults
        .keys()
        .filter(|k| {
            let kl = k.rsplit('.').next().unwrap_or(k);
            kl == leaf || edit_distance(k, name) <= 2 || k.starts_with(&format!("{name}."))
        })
        .map(String::as_str)
        .collect();
    close.truncate(5);
    let mut hint = String::new();
    if !close.is_empty() {
        let _ = write!(hint, "; did you mean {}?", close.join(", "));
    }
    let _ = write!(
        hint,
        " (known: {})",
        defaults.keys().cloned().collect::<Vec<_>>().join(", ")
    );
    hint
}

fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut cur = vec![i + 1; b.len() + 1];
        for (j, cb) in b.iter().enumerate() {
            cur[j + 1] = (prev[j] + usize::from(ca != *cb))
                .min(prev[j + 1] + 1)
                .min(cur[j] + 1);
        }
        prev = cur;
    }
    prev[b.len()]
}

fn kind(value: &Value) -> String {
    match value {
        Value::Null => "null".into(),
        Value::Bool(_) => "a bool".into(),
        Value::Number(n) if n.is_f64() => "a double".into(),
        Value::Number(_) => "an integer".into(),
        Value::String(_) => "a string".into(),
        Value::Sequence(_) => "a list".into(),
        Value::Mapping(_) => "a mapping".into(),
        Value::Tagged(_) => "a tagged value".into(),
    }
}

fn scalar_text(value: &Value) -> String {
    match value {
        Value::String(s) => s.clone(),
        Value::Bool(b) => b.to_string(),
        Value::Number(n) => n.to_string(),
        Value::Null => "~".into(),
        other => serde_yaml::to_string(other)
            .unwrap_or_default()
            .trim()
            .to_string(),
    }
}

/// A flat value as a ROS 2 parameter value (for `ros2 param list/get`).
pub fn to_ros_parameter(value: &Value) -> ros2_client::ParameterValue {
    use ros2_client::ParameterValue as P;
    match value {
        Value::Null => P::NotSet,
        Value::Bool(b) => P::Boolean(*b),
        Value::Number(n) if n.is_f64() => P::Double(n.as_f64().unwrap_or(f64::NAN)),
        Value::Number(n) => P::Integer(n.as_i64().unwrap_or(i64::MAX)),
        Value::String(s) => P::String(s.clone()),
        Value::Sequence(items) => {
            if items.iter().all(Value::is_bool) {
                P::BooleanArray(items.iter().filter_map(Value::as_bool).collect())
            } else if items.iter().all(|v| v.is_i64()) {
                P::IntegerArray(items.iter().filter_map(Value::as_i64).collect())
            } else if items.iter().all(Value::is_number) {
                P::DoubleArray(items.iter().filter_map(Value::as_f64).collect())
            } else {
                P::StringArray(items.iter().map(scalar_text).collect())
            }
        }
        other => P::String(scalar_text(other)),
    }
}
