//! Command-line options every node shares, and the translation of ROS 2's
//! `--ros-args` syntax (what `ros2 run` / `ros2 launch` pass) into them.

use crate::params::ParamSources;
use crate::ros::{fully_qualified, normalize_namespace, DdsOptions, DEFAULT_NAMESPACE};
use clap::Args;
use std::path::PathBuf;

/// Options of every lkmrl node.
#[derive(Debug, Clone, Args)]
pub struct CommonArgs {
    /// ROS 2 parameter file (`<node>: ros__parameters: {...}`); repeatable,
    /// applied in order.
    #[arg(long = "params-file", value_name = "PATH")]
    pub params_files: Vec<PathBuf>,

    /// Parameter override `NAME:=VALUE` (value parsed as YAML); repeatable,
    /// applied after the files.
    #[arg(short = 'p', long = "param", value_name = "NAME:=VALUE")]
    pub params: Vec<String>,

    /// Node namespace.
    #[arg(long, default_value = DEFAULT_NAMESPACE, value_name = "NS")]
    pub namespace: String,

    /// Topic remapping `FROM:=TO` (or `NODE:FROM:=TO`), as ROS 2's
    /// `--ros-args -r`: names relative to the namespace, absolute or `~/`;
    /// repeatable, the first matching rule wins.
    #[arg(long = "remap", value_name = "FROM:=TO")]
    pub remaps: Vec<String>,

    /// Node name (default: the node's own, e.g. `policy`).
    #[arg(long = "node-name", value_name = "NAME")]
    pub node_name: Option<String>,

    /// DDS domain (default: $ROS_DOMAIN_ID, else 0).
    #[arg(long = "domain-id", value_name = "ID")]
    pub domain_id: Option<u16>,

    /// Use the loopback interface only (discovery and data stay on this
    /// machine); also on when $LKMRL_LOOPBACK_ONLY=1.
    #[arg(long = "loopback-only")]
    pub loopback_only: bool,

    /// DDS Security enclave, e.g. `/lkmrl/policy` (used when
    /// $ROS_SECURITY_ENABLE=true; $ROS_SECURITY_ENCLAVE_OVERRIDE wins;
    /// default `/`). Files: $ROS_SECURITY_KEYSTORE/enclaves/<enclave>/.
    #[arg(long, value_name = "NAME")]
    pub enclave: Option<String>,

    /// Log filter for stdout (tracing EnvFilter syntax, e.g. `debug` or
    /// `info,lkmrl_nodes=debug`); $RUST_LOG wins when set.
    #[arg(long = "log-level", default_value = "info", value_name = "FILTER")]
    pub log_level: String,

    /// Do not publish log lines on /rosout.
    #[arg(long = "no-rosout")]
    pub no_rosout: bool,

    /// Print the effective parameters as a parameter file and exit.
    #[arg(long = "print-params")]
    pub print_params: bool,
}

impl CommonArgs {
    pub fn param_sources(&self) -> ParamSources {
        ParamSources {
            files: self.params_files.clone(),
            overrides: self.params.clone(),
        }
    }

    /// Namespace normalised to start with `/` and not end with one.
    pub fn namespace(&self) -> String {
        normalize_namespace(&self.namespace)
    }

    pub fn node_name<'a>(&'a self, default: &'a str) -> &'a str {
        self.node_name.as_deref().unwrap_or(default)
    }

    /// Fully qualified node name, e.g. `/lkmrl/policy`.
    pub fn fqn(&self, default_name: &str) -> String {
        fully_qualified(&self.namespace(), self.node_name(default_name))
    }

    pub fn dds_options(&self) -> anyhow::Result<DdsOptions> {
        let env_loopback = std::env::var("LKMRL_LOOPBACK_ONLY")
            .map(|v| v == "1" || v.eq_ignore_ascii_case("true"))
            .unwrap_or(false);
        DdsOptions::resolve(
            self.domain_id,
            self.loopback_only || env_loopback,
            self.enclave.as_deref(),
        )
    }
}

/// Rewrites ROS 2 arguments into our options so the nodes can be started by
/// `ros2 launch` / `ros2 run`:
///
/// | ROS 2 | ours |
/// |---|---|
/// | `--ros-args`, `--` (closing it) | dropped |
/// | `-r __ns:=/x`, `--remap __ns:=/x` | `--namespace /x` |
/// | `-r __node:=n`, `-r __name:=n` | `--node-name n` |
/// | `-r from:=to`, `-r node:from:=to` (topics) | `--remap from:=to` (see [`crate::remap`]) |
/// | `--params-file f` | unchanged |
/// | `--enclave /e`, `-e /e` | `--enclave /e` |
/// | `-p a:=b`, `--param a:=b` | unchanged |
/// | `--log-level l` | unchanged (`--log-level name:=l` takes `l`) |
/// | `--enable-rosout-logs` / `--disable-rosout-logs` | dropped / `--no-rosout` |
/// | `--disable-stdout-logs`, `--enable-stdout-logs` | dropped |
pub fn translate_ros_args<I: IntoIterator<Item = String>>(args: I) -> Result<Vec<String>, String> {
    let mut out = Vec::new();
    let mut it = args.into_iter().peekable();
    let mut in_ros_args = false;
    if let Some(program) = it.next() {
        out.push(program);
    }
    while let Some(arg) = it.next() {
        match arg.as_str() {
            "--ros-args" => in_ros_args = true,
            "--" if in_ros_args => in_ros_args = false,
            "-r" | "--remap" => {
                let value = it
                    .next()
                    .ok_or_else(|| format!("`{arg}` needs a value FROM:=TO"))?;
                let (from, to) = value
                    .split_once(":=")
                    .ok_or_else(|| format!("bad remapping `{value}` (expected FROM:=TO)"))?;
                // A node-specific remapping `node:__ns:=...` applies to us too.
                let special = from.rsplit(':').next().unwrap_or(from);
                match special {
                    "__ns" => {
                        out.push("--namespace".into());
                        out.push(to.to_string());
                    }
                    "__node" | "__name" => {
                        out.push("--node-name".into());
                        out.push(to.to_string());
                    }
                    // Checked when the node starts (remap::Remappings::parse).
                    _ => {
                        out.push("--remap".into());
                        out.push(value.clone());
                    }
                }
            }
            "--log-level" => {
                let value = it.next().ok_or("`--log-level` needs a value")?;
                let level = value
                    .split_once(":=")
                    .map_or(value.as_str(), |(_, l)| l)
                    .to_lowercase();
                out.push("--log-level".into());
                out.push(level);
            }
            "-e" if in_ros_args => out.push("--enclave".into()),
            "--disable-rosout-logs" => out.push("--no-rosout".into()),
            "--enable-rosout-logs" | "--enable-stdout-logs" | "--disable-stdout-logs" => {}
            _ => out.push(arg),
        }
    }
    Ok(out)
}

/// The process arguments through [`translate_ros_args`]; exits with a
/// message (code 2, as clap does) when an argument is not UTF-8 or the ROS
/// arguments are malformed.
pub fn args_os() -> Vec<String> {
    let args = std::env::args_os().enumerate().map(|(i, a)| {
        a.into_string().map_err(|bad| {
            format!(
                "argument {i} ({:?}) is not valid UTF-8; names, paths and values must be",
                bad.to_string_lossy()
            )
        })
    });
    match args
        .collect::<Result<Vec<String>, String>>()
        .and_then(translate_ros_args)
    {
        Ok(args) => args,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }
}
