//! `lkmrl-vehicle-bridge`: a vehicle stack's standard messages in and out.
//! Odometry and an object list (Autoware `PredictedObjects` or vision_msgs
//! `Detection3DArray`) become the suite's `scene`; the policy's
//! `control_command` becomes `autoware_control_msgs/Control` or
//! `ackermann_msgs/AckermannDriveStamped`. Stale, missing or bad inputs and
//! a silent policy give the bridge's own brake command. The logic is
//! `lkmrl_nodes::bridge_core`; a managed (lifecycle) node with
//! `/diagnostics`, like inference and policy. See docs/vehicle.md.

use clap::Parser;
use futures::stream;
use futures::{FutureExt, StreamExt};
use lkmrl_msgs::ackermann_msgs::AckermannDriveStamped;
use lkmrl_msgs::autoware_control_msgs::Control;
use lkmrl_msgs::autoware_perception_msgs::PredictedObjects;
use lkmrl_msgs::nav_msgs::{Odometry, Path};
use lkmrl_msgs::vision_msgs::Detection3DArray;
use lkmrl_msgs::{ControlCommand, Observation, Scene};
use lkmrl_nodes::bridge_core::{
    self, BridgeCore, BridgeEvent, BridgeParams, ObjectList, VehicleCommand, BRIDGE_NODE,
};
use lkmrl_nodes::cli::{args_os, CommonArgs};
use lkmrl_nodes::diagnostics::BridgeDiagnostics;
use lkmrl_nodes::lifecycle::{self, Managed};
use lkmrl_nodes::logging::LogBudget;
use lkmrl_nodes::managed::{LifecycleServer, ManagedNode};
use lkmrl_nodes::runtime::{self, Startup};
use lkmrl_nodes::{ros, LkTopic};
use ros2_client::Publisher;
use std::pin::pin;
use std::process::ExitCode;
use std::time::{Duration, Instant};

const PROGRAM: &str = "lkmrl-vehicle-bridge";

/// LK-MRL vehicle bridge: Odometry + PredictedObjects or Detection3DArray
/// in, `scene` out; `control_command` in, Control or AckermannDriveStamped out.
///
/// Parameters: config/vehicle_bridge.yaml documents each (`--print-params`
/// prints the effective set). Topics remap with `--ros-args -r from:=to`.
#[derive(Debug, Parser)]
#[command(name = PROGRAM, version)]
struct Cli {
    #[command(flatten)]
    common: CommonArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse_from(args_os());
    runtime::main::<BridgeParams>(PROGRAM, &cli.common, BRIDGE_NODE, run)
}

/// The vehicle's command topic, of the type `output_type` names.
enum Output {
    Control(Publisher<Control>, String),
    Ackermann(Publisher<AckermannDriveStamped>, String, String),
}

impl Output {
    async fn send(&self, cmd: VehicleCommand) -> bool {
        let header = ros::header_now("");
        match self {
            Output::Control(publisher, topic) => {
                ros::publish_to(publisher, topic, cmd.to_control(header.stamp)).await
            }
            Output::Ackermann(publisher, topic, frame) => {
                let header = lkmrl_msgs::Header::new(header.stamp, frame.as_str());
                ros::publish_to(publisher, topic, cmd.to_ackermann(header)).await
            }
        }
    }
}

fn log_events(core: &mut BridgeCore) {
    for event in core.drain_events() {
        match event {
            BridgeEvent::Recovered => tracing::info!("{event}"),
            _ => tracing::warn!("{event}"),
        }
    }
}

fn run(startup: Startup<BridgeParams>) -> anyhow::Result<()> {
    let p = startup.params.clone();
    let configure_params = p.clone();
    let mut managed = Managed::new(Box::new(move || bridge_core::configure(&configure_params)));
    if p.autostart {
        managed.autostart(lifecycle::now_ns())?;
    } else {
        tracing::info!("autostart off: unconfigured until change_state configure, activate");
    }
    let origin = Instant::now();
    let mut handle = startup.create_node()?;
    let node = handle.node_mut();
    let (ns, depth, t) = (startup.namespace.as_str(), p.qos_depth, &p.topics);
    let odom_sub = ros::create_topic_subscription::<Odometry>(node, ns, &t.odometry, depth)?;
    let (autoware_sub, vision_sub) = match p.objects_type.as_str() {
        "vision" => (
            None,
            Some(ros::create_topic_subscription::<Detection3DArray>(
                node, ns, &t.objects, depth,
            )?),
        ),
        _ => (
            Some(ros::create_topic_subscription::<PredictedObjects>(
                node, ns, &t.objects, depth,
            )?),
            None,
        ),
    };
    let path_sub = (!t.path.is_empty())
        .then(|| ros::create_topic_subscription::<Path>(node, ns, &t.path, depth))
        .transpose()?;
    let cmd_sub = ros::create_subscription::<ControlCommand>(node, LkTopic::ControlCommand, depth)?;
    let scene_pub = ros::create_publisher::<Scene>(node, LkTopic::Scene, depth)?;
    let obs_pub = ros::create_publisher::<Observation>(node, LkTopic::Observation, depth)?;
    let output = match p.output_type.as_str() {
        "ackermann" => Output::Ackermann(
            ros::create_topic_publisher(node, ns, &t.ackermann, depth)?,
            t.ackermann.clone(),
            p.command_frame_id.clone(),
        ),
        _ => Output::Control(
            ros::create_topic_publisher(node, ns, &t.control, depth)?,
            t.control.clone(),
        ),
    };
    let lifecycle = LifecycleServer::create(node, &startup.fqn, "commands")?;
    let reporter = BridgeDiagnostics::new(&startup.fqn, &p.diagnostics);
    let mut mn = ManagedNode::create(node, &lifecycle, managed, reporter, p.autostart)?;
    let period = Duration::from_secs_f64(p.diagnostics.period_s);
    // Checked every 25 ms: the fallback starts within that of its cause.
    let check_period = Duration::from_millis(25);
    let shutdown = startup.shutdown.clone();
    let (mn, lifecycle, output) = (&mut mn, &lifecycle, &output);
    let (odom_ref, cmd_ref, scene_ref, obs_ref) = (&odom_sub, &cmd_sub, &scene_pub, &obs_pub);
    let (autoware_ref, vision_ref, path_ref) = (&autoware_sub, &vision_sub, &path_sub);

    handle.run(move |_node| async move {
        mn.start(lifecycle).await;
        let mut requests = pin!(lifecycle.requests());
        let mut ticks = StreamExt::fuse(smol::Timer::interval(period));
        let mut checks = StreamExt::fuse(smol::Timer::interval(check_period));
        let mut odometry = pin!(odom_ref.async_stream());
        let mut commands = pin!(cmd_ref.async_stream());
        let mut objects = match (autoware_ref, vision_ref) {
            (Some(s), _) => s
                .async_stream()
                .map(|r| r.map(|(m, _)| ObjectList::Autoware(m)))
                .boxed_local(),
            (_, Some(s)) => s
                .async_stream()
                .map(|r| r.map(|(m, _)| ObjectList::Vision(m)))
                .boxed_local(),
            _ => stream::pending().boxed_local(),
        }
        .fuse();
        let mut paths = match path_ref {
            Some(s) => s.async_stream().boxed_local(),
            None => stream::pending().boxed_local(),
        }
        .fuse();
        let mut stop = pin!(shutdown.wait().fuse());
        let mut bad_input = LogBudget::per_second(5);
        let mut refused = |what: &str, e: &dyn std::fmt::Display| {
            bad_input.warn(format_args!("{what}: {e}"));
        };
        loop {
            let (mut out, mut scene): (Option<VehicleCommand>, Option<Scene>) = (None, None);
            futures::select_biased! {
                _ = stop => break,
                r = requests.select_next_some() => {
                    if mn.on_request(lifecycle, r).await {
                        break;
                    }
                }
                _ = ticks.select_next_some() => mn.on_tick(origin.elapsed()).await,
                r = odometry.select_next_some() => match (r, mn.managed.active_mut()) {
                    (Ok((msg, _)), Some(core)) => match core.on_odometry(&msg, origin.elapsed()) {
                        Ok(s) => scene = s,
                        Err(e) => refused("odometry", &e),
                    },
                    (Err(e), _) => refused("cannot read odometry", &format!("{e:?}")),
                    (_, None) => mn.ignore_input("odometry"),
                },
                r = objects.select_next_some() => match (r, mn.managed.active_mut()) {
                    (Ok(msg), Some(core)) => match core.on_objects(&msg, origin.elapsed()) {
                        Ok(s) => scene = s,
                        Err(e) => refused("objects", &e),
                    },
                    (Err(e), _) => refused("cannot read objects", &format!("{e:?}")),
                    (_, None) => mn.ignore_input("objects"),
                },
                r = paths.select_next_some() => match (r, mn.managed.active_mut()) {
                    (Ok((msg, _)), Some(core)) => {
                        if let Err(e) = core.on_path(&msg) {
                            refused("path", &e);
                        }
                    }
                    (Err(e), _) => refused("cannot read a path", &format!("{e:?}")),
                    (_, None) => mn.ignore_input("paths"),
                },
                r = commands.select_next_some() => match (r, mn.managed.active_mut()) {
                    (Ok((cmd, _)), Some(core)) => out = core.on_command(&cmd, origin.elapsed()),
                    (Err(e), _) => refused("cannot read a command", &format!("{e:?}")),
                    (_, None) => mn.ignore_input("policy commands"),
                },
                _ = checks.select_next_some() => {
                    if let Some(core) = mn.managed.active_mut() {
                        out = core.tick(origin.elapsed());
                    }
                }
            }
            if let (Some(core), Some(scene)) = (mn.managed.active_mut(), scene) {
                // The scene first: the policy decides on whichever comes first.
                let observation = core.observation_for(&scene);
                let mut sent = ros::publish(scene_ref, LkTopic::Scene, scene).await;
                if let Some(o) = observation {
                    sent &= ros::publish(obs_ref, LkTopic::Observation, o).await;
                }
                if !sent {
                    mn.reporter.load.record_unpublished();
                }
            }
            if let Some(core) = mn.managed.active_mut() {
                log_events(core);
            }
            if let Some(cmd) = out {
                if !output.send(cmd).await {
                    mn.reporter.load.record_unpublished();
                }
            }
        }
        if let Some(core) = mn.managed.core() {
            let c = core.counts();
            tracing::info!(
                "stopping: {} scenes, {} commands forwarded, {} fallback commands",
                c.scenes,
                c.commands,
                c.fallback_commands
            );
        }
        mn.finish(origin.elapsed()).await;
        Ok(())
    })
}
