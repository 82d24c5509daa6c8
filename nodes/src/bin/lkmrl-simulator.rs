//! `lkmrl-simulator`: the jaywalking scenario — a street scene of the
//! scenario file's pedestrians and occluders — as a ROS 2 node.
//!
//! Publishes `scene` every step (every pedestrian, `observed` from line of
//! sight), the 12-value `observation` every step when the scene has one
//! pedestrian, and `episode_status` (RUNNING during an episode, the
//! outcome at its end); subscribes `control_command`, `pedestrian_belief`
//! and `pedestrian_beliefs` (for the belief-accuracy figure). Two modes:
//! - lock-step: publish step t, wait for the command of (episode, t); on
//!   timeout count a missed deadline and apply `default_action` (BRAKE);
//! - real-time: step at `rate_hz`, applying the latest command of the
//!   episode (held); a tick without the command of its step is a missed
//!   deadline.
//!
//! The run itself is `lkmrl_nodes::sim_core::SimRun` (tested without DDS);
//! this binary waits for its peers, feeds it messages and deadlines and
//! publishes what it outputs, then prints the per-episode lines and the
//! summary table (`--summary-json PATH` also writes it), and with
//! `print_peer_diagnostics` the next `/diagnostics` report of the inference
//! and policy nodes. An unmanaged node; reports on `/diagnostics` every
//! `diagnostics.period_s`. See docs/nodes.md.

use clap::Parser;
use futures::{FutureExt, StreamExt};
use lkmrl_msgs::{
    ControlCommand, DiagnosticArray, EpisodeStatus, Observation, PedestrianBelief,
    PedestrianBeliefArray, Scene, Time,
};
use lkmrl_nodes::cli::{args_os, CommonArgs};
use lkmrl_nodes::config::{SimMode, SimulatorParams, SIMULATOR_NODE};
use lkmrl_nodes::diagnostics::SimulatorDiagnostics;
use lkmrl_nodes::logging::LogBudget;
use lkmrl_nodes::runtime::{self, Startup};
use lkmrl_nodes::sim_core;
use lkmrl_nodes::sim_io::{peer_diagnostics, perform, wait_for_peers, SimDiagnostics, Writers};
use lkmrl_nodes::{managed, ros, LkTopic};
use std::path::PathBuf;
use std::pin::pin;
use std::process::ExitCode;
use std::time::{Duration, Instant};

const PROGRAM: &str = "lkmrl-simulator";

/// LK-MRL simulator node (jaywalking scenario, street scenes), lock-step or real-time.
///
/// Publishes `scene`, `observation` (scenes of one pedestrian),
/// `episode_status`; subscribes `control_command`, `pedestrian_belief`,
/// `pedestrian_beliefs` (relative to --namespace). A scene file is the
/// `scenario_file` with `pedestrians:` and `occluders:`. Parameters (see
/// config/nodes.yaml, `--print-params`): mode, episodes, pedestrian_model,
/// mix_models, mix_order, seed, rate_hz, step_timeout_ms, default_action,
/// level1_pedestrian_model, scenario_file, qos_depth, wait_for_subscribers,
/// wait_for_command_publisher, start_timeout_s, start_delay_ms,
/// episode_gap_ms, status_period_steps, summary_json, final_drain_ms,
/// shutdown_linger_ms, print_peer_diagnostics, diagnostics.{period_s,
/// hardware_id}.
#[derive(Debug, Parser)]
#[command(name = PROGRAM, version)]
struct Cli {
    #[command(flatten)]
    common: CommonArgs,
    /// Also write the end-of-run summary as JSON to PATH (overrides the
    /// `summary_json` parameter).
    #[arg(long = "summary-json", value_name = "PATH")]
    summary_json: Option<PathBuf>,
}

fn main() -> ExitCode {
    let cli = Cli::parse_from(args_os());
    runtime::main::<SimulatorParams>(PROGRAM, &cli.common, SIMULATOR_NODE, |mut startup| {
        if let Some(path) = cli.summary_json {
            startup.params.summary_json = path.display().to_string();
        }
        run(startup)
    })
}

fn run(startup: Startup<SimulatorParams>) -> anyhow::Result<()> {
    let p = startup.params.clone();
    let mut sim = sim_core::prepare(&p)?;
    let mut handle = startup.create_node()?;
    let depth = p.qos_depth;
    let node = handle.node_mut();
    let obs_pub = ros::create_publisher::<Observation>(node, LkTopic::Observation, depth)?;
    let scene_pub = ros::create_publisher::<Scene>(node, LkTopic::Scene, depth)?;
    let status_pub = ros::create_publisher::<EpisodeStatus>(node, LkTopic::EpisodeStatus, depth)?;
    let cmd_sub = ros::create_subscription::<ControlCommand>(node, LkTopic::ControlCommand, depth)?;
    let belief_sub =
        ros::create_subscription::<PedestrianBelief>(node, LkTopic::PedestrianBelief, depth)?;
    let beliefs_sub =
        ros::create_subscription::<PedestrianBeliefArray>(node, LkTopic::PedestrianBeliefs, depth)?;
    let diag_pub = managed::diagnostics_publisher(node)?;
    let peer_diag_sub = if p.print_peer_diagnostics {
        Some(ros::create_named_subscription::<DiagnosticArray>(
            node,
            "/",
            "diagnostics",
            ros::DEFAULT_QOS_DEPTH,
        )?)
    } else {
        None
    };
    let shutdown = startup.shutdown.clone();
    let namespace = startup.namespace.clone();
    let period = Duration::from_secs_f64(p.diagnostics.period_s);
    let reporter = SimulatorDiagnostics::new(&startup.fqn, &p.diagnostics);
    let writers = Writers {
        observation: &obs_pub,
        scene: &scene_pub,
        status: &status_pub,
    };
    let (sim, writers, cmd_sub, belief_sub, beliefs_sub, p) =
        (&mut sim, &writers, &cmd_sub, &belief_sub, &beliefs_sub, &p);
    let (diag_pub, peer_diag_sub) = (&diag_pub, &peer_diag_sub);

    handle.run(move |node| async move {
        let mut diag = SimDiagnostics::new(reporter, diag_pub, p, period);
        if p.wait_for_subscribers > 0 || p.mode == SimMode::Lockstep && p.wait_for_command_publisher
        {
            if !wait_for_peers(node, &namespace, p, &shutdown, &mut diag).await? {
                tracing::info!("stopped before the first episode");
                return Ok(());
            }
            // Lets both sides of every reader/writer pair finish matching.
            smol::Timer::after(Duration::from_millis(p.start_delay_ms)).await;
        }
        tracing::info!("{}", p.run_description());
        let mut commands = pin!(cmd_sub.async_stream());
        let mut beliefs = pin!(belief_sub.async_stream());
        let mut track_beliefs = pin!(beliefs_sub.async_stream());
        let mut ticks = StreamExt::fuse(smol::Timer::interval(period));
        let mut stop = pin!(shutdown.wait().fuse());
        let origin = Instant::now();
        let mut out = Vec::new();
        // Bad input is logged, but a flood of it only at this rate.
        let mut bad_input = LogBudget::per_second(5);
        sim.start(origin.elapsed(), &mut out);
        perform(&mut out, writers).await;
        while let Some(deadline) = sim.deadline() {
            let mut timer = FutureExt::fuse(smol::Timer::at(origin + deadline));
            futures::select_biased! {
                _ = stop => {
                    tracing::info!("stop requested");
                    sim.stop(origin.elapsed(), &mut out);
                }
                r = commands.select_next_some() => match r {
                    Ok((cmd, _)) => sim.on_command(&cmd, origin.elapsed(), &mut out),
                    Err(e) => bad_input.warn(format_args!("cannot read a control command: {e:?}")),
                },
                r = beliefs.select_next_some() => match r {
                    Ok((b, _)) => sim.on_belief(&b),
                    Err(e) => bad_input.warn(format_args!("cannot read a belief: {e:?}")),
                },
                r = track_beliefs.select_next_some() => match r {
                    Ok((b, _)) => sim.on_beliefs(&b),
                    Err(e) => bad_input.warn(format_args!("cannot read track beliefs: {e:?}")),
                },
                _ = ticks.select_next_some() => diag.publish("running", sim.progress()).await,
                _ = timer => sim.on_deadline(origin.elapsed(), &mut out),
            }
            perform(&mut out, writers).await;
        }
        let ended = Time::now();
        diag.publish("finished", sim.progress()).await;
        let wall = sim.episodes_ended_at().unwrap_or_else(|| origin.elapsed());
        let summary = sim.summary(wall.as_secs_f64());
        println!("\n{}", summary.table());
        if let Some(sub) = peer_diag_sub {
            let report = peer_diagnostics(sub, &namespace, period, ended).await;
            println!("/diagnostics of the peers after the run:\n{report}");
        }
        if !p.summary_json.is_empty() {
            summary.write_json(std::path::Path::new(&p.summary_json))?;
            tracing::info!("summary written to {}", p.summary_json);
        }
        // Keep the writers up so reliable readers get the final status.
        smol::Timer::after(Duration::from_millis(p.shutdown_linger_ms)).await;
        Ok(())
    })
}
