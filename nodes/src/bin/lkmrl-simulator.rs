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
use lkmrl_nodes::config::{SimMode, SimulatorParams, INFERENCE_NODE, POLICY_NODE, SIMULATOR_NODE};
use lkmrl_nodes::diagnostics::{status_prefix, PeerReports, SimView, SimulatorDiagnostics};
use lkmrl_nodes::logging::LogBudget;
use lkmrl_nodes::runtime::{self, Startup};
use lkmrl_nodes::sim_core::{self, Output, SimProgress, SimRun};
use lkmrl_nodes::{managed, models, ros, LkTopic};
use ros2_client::{Node, Publisher, Subscription};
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

/// The run from the parameters: scenario, models (a missing or corrupt
/// file refuses start-up before the node joins the network).
fn prepare(p: &SimulatorParams) -> anyhow::Result<SimRun> {
    let scenario = models::load_node_scenario(&p.scenario_file, p.test_speed_kmh)?;
    let level1 = if sim_core::uses_level1(p, &scenario) {
        let (net, meta) = models::load_level1_pedestrian(&p.level1_pedestrian_model)?;
        tracing::info!(
            "level-1 pedestrian {} from {}",
            meta.name,
            p.level1_pedestrian_model
        );
        Some(net)
    } else {
        None
    };
    if !scenario.pedestrians.is_empty() || !scenario.occluders.is_empty() {
        tracing::info!(
            "scene {}: {} pedestrian(s), {} occluder(s)",
            p.scenario_file,
            scenario.pedestrians.len().max(1),
            scenario.occluders.len()
        );
    }
    SimRun::new(p, scenario, level1)
}

fn log(level: tracing::Level, line: &str) {
    match level {
        tracing::Level::ERROR => tracing::error!("{line}"),
        tracing::Level::WARN => tracing::warn!("{line}"),
        tracing::Level::INFO => tracing::info!("{line}"),
        _ => tracing::debug!("{line}"),
    }
}

/// The simulator's publishers.
struct Writers<'a> {
    observation: &'a Publisher<Observation>,
    scene: &'a Publisher<Scene>,
    status: &'a Publisher<EpisodeStatus>,
}

/// Publishes (and logs) what the run output.
async fn perform(out: &mut Vec<Output>, w: &Writers<'_>) {
    for o in out.drain(..) {
        match o {
            Output::Observation(m) => {
                ros::publish(w.observation, LkTopic::Observation, m).await;
            }
            Output::Scene(m) => {
                ros::publish(w.scene, LkTopic::Scene, m).await;
            }
            Output::Status(m) => {
                ros::publish(w.status, LkTopic::EpisodeStatus, m).await;
            }
            Output::EpisodeDone(r) => tracing::info!("{}", r.line()),
            Output::Log(level, line) => log(level, &line),
        }
    }
}

/// The simulator's `/diagnostics` reports.
struct SimDiagnostics<'a> {
    reporter: SimulatorDiagnostics,
    publisher: &'a Publisher<DiagnosticArray>,
    p: &'a SimulatorParams,
    period: Duration,
    last: Instant,
}

impl SimDiagnostics<'_> {
    /// Publishes a report now.
    async fn publish(&mut self, phase: &str, progress: SimProgress) {
        let status = self.reporter.report(&SimView {
            phase,
            mode: self.p.mode.name(),
            episodes_planned: self.p.episodes,
            step_timeout_ms: self.p.step_timeout_ms,
            default_action: self.p.default_action.name(),
            progress,
        });
        managed::publish_diagnostics(self.publisher, status).await;
        self.last = Instant::now();
    }

    /// Publishes a report when a period has passed since the last one.
    async fn tick(&mut self, phase: &str, progress: SimProgress) {
        if self.last.elapsed() >= self.period {
            self.publish(phase, progress).await;
        }
    }
}

/// After the run: the first `/diagnostics` report of the inference and
/// policy nodes stamped after `ended` (so its totals include the end),
/// waiting at most two of our periods plus half a second.
async fn peer_diagnostics(
    sub: &Subscription<DiagnosticArray>,
    namespace: &str,
    period: Duration,
    ended: Time,
) -> String {
    let expected = [INFERENCE_NODE, POLICY_NODE]
        .map(|n| status_prefix(&ros::fully_qualified(namespace, n)))
        .to_vec();
    let mut peers = PeerReports::new(expected);
    let mut arrays = pin!(sub.async_stream());
    let mut timer = FutureExt::fuse(smol::Timer::after(period * 2 + Duration::from_millis(500)));
    while !peers.complete() {
        futures::select_biased! {
            r = arrays.select_next_some() => match r {
                Ok((a, _)) if a.header.stamp.as_nanos() >= ended.as_nanos() => peers.offer(&a),
                Ok(_) => {}
                Err(e) => tracing::warn!("cannot read a diagnostics report: {e:?}"),
            },
            _ = timer => break,
        }
    }
    peers.render()
}

/// Waits until `p.wait_for_subscribers` observation subscribers and (in
/// lock-step) a command publisher matched. `Ok(false)` when stopped first.
async fn wait_for_peers(
    node: &Node,
    namespace: &str,
    p: &SimulatorParams,
    stop: &lkmrl_nodes::shutdown::Shutdown,
    diag: &mut SimDiagnostics<'_>,
) -> anyhow::Result<bool> {
    let want_cmd = p.mode == SimMode::Lockstep && p.wait_for_command_publisher;
    let obs_topic = LkTopic::Observation.full_name(namespace);
    let cmd_topic = LkTopic::ControlCommand.full_name(namespace);
    let started = Instant::now();
    let mut last_report = started;
    loop {
        // Discovered endpoints on the DDS topics (this node has no reader of
        // its own observations nor writer of commands, so all are remote).
        let readers = node.subscription_count(&obs_topic);
        let writers = node.publisher_count(&cmd_topic);
        if readers >= p.wait_for_subscribers && (!want_cmd || writers >= 1) {
            tracing::info!(
                "peers matched after {:.2} s: {readers} observation subscriber(s), {writers} \
                 command publisher(s)",
                started.elapsed().as_secs_f64()
            );
            return Ok(true);
        }
        if p.start_timeout_s > 0.0 && started.elapsed().as_secs_f64() > p.start_timeout_s {
            anyhow::bail!(
                "gave up after {} s waiting for peers: {readers}/{} observation subscribers, \
                 {writers} command publisher(s){} — start the inference and policy nodes \
                 (launch_scripts/run_nodes.sh) in the same domain and namespace, or set \
                 wait_for_subscribers:=0 / wait_for_command_publisher:=false",
                p.start_timeout_s,
                p.wait_for_subscribers,
                if want_cmd { " (need 1)" } else { "" }
            );
        }
        if last_report.elapsed() > Duration::from_secs(5) {
            last_report = Instant::now();
            tracing::info!(
                "waiting for peers: {readers}/{} observation subscribers, {writers} command \
                 publisher(s)",
                p.wait_for_subscribers
            );
        }
        if stop.requested() {
            return Ok(false);
        }
        diag.tick("waiting for peers", SimProgress::default()).await;
        smol::Timer::after(Duration::from_millis(50)).await;
    }
}

fn run(startup: Startup<SimulatorParams>) -> anyhow::Result<()> {
    let p = startup.params.clone();
    let mut sim = prepare(&p)?;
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
        let mut diag = SimDiagnostics {
            reporter,
            publisher: diag_pub,
            p,
            period,
            last: Instant::now(),
        };
        if p.wait_for_subscribers > 0 || p.mode == SimMode::Lockstep && p.wait_for_command_publisher
        {
            if !wait_for_peers(node, &namespace, p, &shutdown, &mut diag).await? {
                tracing::info!("stopped before the first episode");
                return Ok(());
            }
            // Lets both sides of every reader/writer pair finish matching.
            smol::Timer::after(Duration::from_millis(p.start_delay_ms)).await;
        }
        tracing::info!(
            "{} mode, {} episodes of {}{}",
            p.mode.name(),
            if p.episodes == 0 {
                "unlimited".to_string()
            } else {
                p.episodes.to_string()
            },
            String::from(p.pedestrian_model),
            if p.pedestrian_model == lkmrl_nodes::config::PedestrianChoice::Mix {
                format!(
                    " {:?} ({:?})",
                    lkmrl_nodes::config::model_names(&p.mix_models),
                    p.mix_order
                )
            } else {
                String::new()
            }
        );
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
                    Err(e) => {
                        if let Some(more) = bad_input.allow(Instant::now()) {
                            tracing::warn!("cannot read a control command: {e:?}{more}");
                        }
                    }
                },
                r = beliefs.select_next_some() => match r {
                    Ok((b, _)) => sim.on_belief(&b),
                    Err(e) => {
                        if let Some(more) = bad_input.allow(Instant::now()) {
                            tracing::warn!("cannot read a belief: {e:?}{more}");
                        }
                    }
                },
                r = track_beliefs.select_next_some() => match r {
                    Ok((b, _)) => sim.on_beliefs(&b),
                    Err(e) => {
                        if let Some(more) = bad_input.allow(Instant::now()) {
                            tracing::warn!("cannot read track beliefs: {e:?}{more}");
                        }
                    }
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
            let json = serde_json::to_string_pretty(&summary)?;
            std::fs::write(&p.summary_json, json + "\n").map_err(|e| {
                anyhow::anyhow!("cannot write the summary to {}: {e}", p.summary_json)
            })?;
            tracing::info!("summary written to {}", p.summary_json);
        }
        // Keep the writers up so reliable readers get the final status.
        smol::Timer::after(Duration::from_millis(p.shutdown_linger_ms)).await;
        Ok(())
    })
}
