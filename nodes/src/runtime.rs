//! Start-up shared by the node binaries: logging, parameters, signals, the
//! DDS participant and node, the executor running the spinner.

use crate::cli::CommonArgs;
use crate::logging::{self, RosoutHandle};
use crate::params::{self, FlatParams, Validate};
use crate::ros::{self, DdsOptions};
use crate::shutdown::Shutdown;
use ros2_client::{Context, Node, Parameter};
use serde::{de::DeserializeOwned, Serialize};
use std::process::ExitCode;

/// Everything a node binary has before it joins the network.
pub struct Startup<P> {
    pub params: P,
    /// Effective parameters, flat (declared as ROS 2 parameters).
    pub flat: FlatParams,
    pub namespace: String,
    pub name: String,
    pub fqn: String,
    pub dds: DdsOptions,
    pub rosout: RosoutHandle,
    pub rosout_enabled: bool,
    pub shutdown: Shutdown,
}

/// Exit code for bad parameters or arguments.
pub const EXIT_USAGE: u8 = 2;
/// Exit code for any other start-up or run-time failure.
pub const EXIT_FAILURE: u8 = 1;

/// Logging, parameters and signals. `Ok(None)` when the binary only had to
/// print its parameters (`--print-params`). Errors are meant for
/// [`report_error`] with [`EXIT_USAGE`].
pub fn start<P>(common: &CommonArgs, default_name: &str) -> anyhow::Result<Option<Startup<P>>>
where
    P: Serialize + DeserializeOwned + Default + Validate,
{
    let name = common.node_name(default_name).to_string();
    let namespace = common.namespace();
    let fqn = common.fqn(default_name);
    let sources = common.param_sources();
    let loaded = params::load::<P>(&fqn, &sources)?;
    if common.print_params {
        print!("{}", params::to_params_file(&fqn, &loaded.flat));
        return Ok(None);
    }
    let rosout = logging::init(&common.log_level);
    if !sources.files.is_empty() && loaded.matched_entries.is_empty() {
        tracing::warn!(
            "no entry of the parameter file(s) {:?} applies to node {fqn}; using defaults",
            sources.files
        );
    }
    for entry in &loaded.matched_entries {
        tracing::debug!("parameters from {entry}");
    }
    let dds = common.dds_options()?;
    let shutdown = Shutdown::install()?;
    Ok(Some(Startup {
        params: loaded.params,
        flat: loaded.flat,
        namespace,
        name,
        fqn,
        dds,
        rosout,
        rosout_enabled: !common.no_rosout,
        shutdown,
    }))
}

impl<P> Startup<P> {
    /// The context (own participant) and the node, parameters declared,
    /// logging attached to its /rosout writer.
    pub fn create_node(&self) -> anyhow::Result<(Context, Node)> {
        let context = ros::create_context(&self.dds)?;
        let declared: Vec<Parameter> = self
            .flat
            .iter()
            .map(|(name, value)| Parameter {
                name: name.clone(),
                value: params::to_ros_parameter(value),
            })
            .collect();
        let node = ros::create_node(
            &context,
            &self.namespace,
            &self.name,
            declared,
            self.rosout_enabled,
        )?;
        self.rosout.attach(&node, &ros::logger_name(&self.fqn));
        tracing::info!(
            "node {} up (domain {}, {}; {} parameters)",
            self.fqn,
            self.dds.domain_id,
            if self.dds.loopback_only {
                "loopback only"
            } else {
                "all interfaces"
            },
            self.flat.len()
        );
        Ok((context, node))
    }
}

/// Prints a fatal error (with its causes) to stderr.
pub fn report_error(program: &str, e: &anyhow::Error) {
    eprintln!("{program}: error: {e:#}");
}

/// A node binary's `main` after argument parsing: [`start`], then `run`.
/// Exits with success after `--print-params`, [`EXIT_USAGE`] when start-up
/// fails and [`EXIT_FAILURE`] when `run` does (errors reported on stderr).
pub fn main<P>(
    program: &str,
    common: &CommonArgs,
    default_name: &str,
    run: impl FnOnce(Startup<P>) -> anyhow::Result<()>,
) -> ExitCode
where
    P: Serialize + DeserializeOwned + Default + Validate,
{
    match start::<P>(common, default_name) {
        Ok(Some(startup)) => exit_with(program, run(startup), EXIT_FAILURE),
        Ok(None) => ExitCode::SUCCESS,
        Err(e) => {
            report_error(program, &e);
            ExitCode::from(EXIT_USAGE)
        }
    }
}

/// Runs a node's body, mapping errors to exit codes.
pub fn exit_with(program: &str, result: anyhow::Result<()>, code_on_error: u8) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            report_error(program, &e);
            ExitCode::from(code_on_error)
        }
    }
}

/// Runs `body` on `executor`, which also runs the node's spinner
/// (ros2-client does discovery, graph events and parameter services there).
///
/// Declare the executor before the node so the node is dropped first: the
/// node's drop then signals a spinner that still exists (no "Cannot notify
/// spin task to stop" error), and the spinner task goes with the executor.
pub fn run_node<'n, F, T>(
    executor: &smol::LocalExecutor<'_>,
    node: &'n mut Node,
    body: impl FnOnce(&'n Node) -> F,
) -> anyhow::Result<T>
where
    F: std::future::Future<Output = anyhow::Result<T>> + 'n,
{
    let spinner = node
        .spinner()
        .map_err(|e| anyhow::anyhow!("cannot create the node spinner: {e:?}"))?;
    executor
        .spawn(async move {
            if let Err(e) = spinner.spin().await {
                tracing::warn!("spinner stopped: {e:?}");
            }
        })
        .detach();
    let node_ref: &'n Node = node;
    smol::block_on(executor.run(body(node_ref)))
}
