//! Start-up shared by the node binaries: logging, parameters, signals, the
//! DDS participant and node, the executor running the spinner.

use crate::cli::CommonArgs;
use crate::logging::{self, RosoutHandle};
use crate::params::{self, FlatParams, Validate};
use crate::remap;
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
    remap::set_global(remap::Remappings::parse(&common.remaps)?);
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
    /// The node on its own participant, parameters declared, logging
    /// attached to its /rosout writer. Create publishers and subscriptions
    /// after it, so they are dropped before it.
    pub fn create_node(&self) -> anyhow::Result<NodeHandle> {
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
        let handle = NodeHandle::from_parts(context, node, Some(self.rosout.clone()));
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
        Ok(handle)
    }
}

/// A running node with its participant and the executor of its spinner.
/// Dropping it tears down in the one order that works — the fields drop in
/// declaration order: /rosout detached, the node (its drop signals the
/// spinner, which must still exist), the executor with the spinner task,
/// then the participant.
pub struct NodeHandle {
    _rosout: DetachRosout,
    node: Node,
    executor: smol::LocalExecutor<'static>,
    _context: Context,
}

/// Stops logging to /rosout when dropped (before the node goes).
struct DetachRosout(Option<RosoutHandle>);

impl Drop for DetachRosout {
    fn drop(&mut self) {
        if let Some(r) = &self.0 {
            r.detach();
        }
    }
}

impl NodeHandle {
    /// A node without parameters or /rosout (tools, examples): `name` in
    /// `namespace` on its own participant.
    pub fn create(dds: &DdsOptions, namespace: &str, name: &str) -> anyhow::Result<NodeHandle> {
        let context = ros::create_context(dds)?;
        let node = ros::create_node(&context, namespace, name, Vec::new(), false)?;
        Ok(NodeHandle::from_parts(context, node, None))
    }

    fn from_parts(context: Context, node: Node, rosout: Option<RosoutHandle>) -> NodeHandle {
        NodeHandle {
            _rosout: DetachRosout(rosout),
            node,
            executor: smol::LocalExecutor::new(),
            _context: context,
        }
    }

    /// For creating topics, publishers and subscriptions.
    pub fn node_mut(&mut self) -> &mut Node {
        &mut self.node
    }

    /// Runs `body` on the executor, which also runs the node's spinner
    /// (ros2-client does discovery, graph events and parameter services
    /// there), until `body` finishes.
    pub fn run<'n, F, T>(&'n mut self, body: impl FnOnce(&'n Node) -> F) -> anyhow::Result<T>
    where
        F: std::future::Future<Output = anyhow::Result<T>> + 'n,
    {
        let spinner = self
            .node
            .spinner()
            .map_err(|e| anyhow::anyhow!("cannot create the node spinner: {e:?}"))?;
        self.executor
            .spawn(async move {
                if let Err(e) = spinner.spin().await {
                    tracing::warn!("spinner stopped: {e:?}");
                }
            })
            .detach();
        let node: &'n Node = &self.node;
        smol::block_on(self.executor.run(body(node)))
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
    // Before any thread (logging, signal handler, DDS) starts.
    ros::prepare_environment();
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
