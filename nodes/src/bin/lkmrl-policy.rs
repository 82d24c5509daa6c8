//! `lkmrl-policy`: observation + latest pedestrian belief → control
//! command; scene + latest per-track beliefs → control command. One
//! command per (episode, step): of a step that comes on both topics (the
//! simulator publishes both for a scene of one pedestrian), the copy that
//! arrives second is dropped (counted).
//!
//! Runs the level-k base car policy (level 1 or 2), adapted online by COLA
//! from the belief (reset each episode), or the rule car. Safety: every
//! action passes the runtime safety shield (docs/safety.md); a non-finite
//! or out-of-range observation gets BRAKE with `safety_override`; a stale
//! or missing belief falls back to the uniform prior (warned once per
//! episode) and the node keeps commanding. Under load it decides the newest
//! observation of each episode (`newest_first`).
//!
//! A managed (lifecycle) node: configure loads the models, it commands only
//! while active (`autostart`, the default, configures and activates at
//! start); reports on `/diagnostics` every `diagnostics.period_s`. See
//! docs/nodes.md.

use clap::Parser;
use futures::{FutureExt, StreamExt};
use lkmrl_msgs::visualization_msgs::MarkerArray;
use lkmrl_msgs::{ControlCommand, Observation, PedestrianBelief, PedestrianBeliefArray, Scene};
use lkmrl_nodes::cli::{args_os, CommonArgs};
use lkmrl_nodes::config::{PolicyParams, POLICY_NODE};
use lkmrl_nodes::diagnostics::PolicyDiagnostics as Reporter;
use lkmrl_nodes::lifecycle::{self, Managed};
use lkmrl_nodes::logging::{EpisodeLog, LogBudget};
use lkmrl_nodes::managed::{LifecycleServer, ManagedNode};
use lkmrl_nodes::newest_first::{NewestFirst, Turn};
use lkmrl_nodes::policy_core::{self, PolicyCore, PolicyDecision};
use lkmrl_nodes::policy_io::{await_belief, log_policy_events, take_belief, MarkerPublisher};
use lkmrl_nodes::runtime::{self, Startup};
use lkmrl_nodes::{ros, LkTopic};
use std::pin::pin;
use std::process::ExitCode;
use std::time::{Duration, Instant};

const PROGRAM: &str = "lkmrl-policy";

/// LK-MRL policy node: level-k car policy with COLA online adaptation.
///
/// Subscribes `observation`, `pedestrian_belief`, `scene` and
/// `pedestrian_beliefs`, publishes `control_command` and `markers` (a
/// visualization_msgs/MarkerArray; all relative to --namespace). Parameters (see config/nodes.yaml, `--print-params`):
/// base_policy, base_policy_model, action_selection, combination, seed, hypotheses, belief_timeout_ms,
/// max_belief_lag_steps, belief_wait_ms, scenario_file, qos_depth,
/// autostart, cola.{enabled, alpha, window_length, draws, mix_rule, seed,
/// gradient_buffer}, safety.{enabled, latency_steps, margin_m, tolerance},
/// rule.{target_speed, margin_m}, markers.{enabled, period_ms}, diagnostics.{period_s, hardware_id,
/// belief_stale_warn_ms, deadline_ms, latency_p99_warn_ms}. Lifecycle
/// services under the node's name (change_state, get_state, ...).
#[derive(Debug, Parser)]
#[command(name = PROGRAM, version)]
struct Cli {
    #[command(flatten)]
    common: CommonArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse_from(args_os());
    runtime::main::<PolicyParams>(PROGRAM, &cli.common, POLICY_NODE, run)
}

/// What the loop keeps between decisions.
struct Loop {
    origin: Instant,
    decisions: u64,
    episodes: EpisodeLog,
    /// Bad input is logged, but a flood of it only at this rate.
    bad_input: LogBudget,
    /// The last command sent (for the markers; kept only with them on).
    last_command: Option<ControlCommand>,
}

impl Loop {
    /// Publishes the command of `decision` (answering an input received at
    /// `received`) and records it.
    async fn send(
        &mut self,
        core: &mut PolicyCore,
        reporter: &mut Reporter,
        cmd_pub: &ros2_client::Publisher<ControlCommand>,
        decision: PolicyDecision,
        mut cmd: ControlCommand,
        received: Instant,
    ) {
        if decision.new_episode {
            self.episodes.started(cmd.episode_id, &mut self.bad_input);
        }
        cmd.decision_latency_us = received.elapsed().as_secs_f32() * 1e6;
        let latency_us = f64::from(cmd.decision_latency_us);
        if let Some(last) = &mut self.last_command {
            last.clone_from(&cmd);
        }
        ros::publish_counted(cmd_pub, LkTopic::ControlCommand, cmd, &mut reporter.load).await;
        reporter.record_decision(latency_us, received.duration_since(self.origin));
        self.decisions += 1;
        log_policy_events(core, &mut self.bad_input);
    }
}

fn run(startup: Startup<PolicyParams>) -> anyhow::Result<()> {
    let p = startup.params.clone();
    let configure_params = p.clone();
    let mut managed = Managed::new(Box::new(move || policy_core::configure(&configure_params)));
    // With autostart the models load first: a missing or corrupt file
    // refuses start-up before the node joins the network.
    if p.autostart {
        managed.autostart(lifecycle::now_ns())?;
    } else {
        tracing::info!("autostart off: unconfigured until change_state configure, activate");
    }
    let origin = Instant::now();
    let mut handle = startup.create_node()?;
    let node = handle.node_mut();
    let depth = p.qos_depth;
    let obs_sub = ros::create_subscription::<Observation>(node, LkTopic::Observation, depth)?;
    let belief_sub =
        ros::create_subscription::<PedestrianBelief>(node, LkTopic::PedestrianBelief, depth)?;
    let scene_sub = ros::create_subscription::<Scene>(node, LkTopic::Scene, depth)?;
    let beliefs_sub =
        ros::create_subscription::<PedestrianBeliefArray>(node, LkTopic::PedestrianBeliefs, depth)?;
    let cmd_pub = ros::create_publisher::<ControlCommand>(node, LkTopic::ControlCommand, depth)?;
    let mut markers = match p.markers.enabled {
        true => Some(MarkerPublisher::new(
            ros::create_named_publisher::<MarkerArray>(node, &startup.namespace, "markers", depth)?,
            Duration::from_millis(p.markers.period_ms),
        )),
        false => None,
    };
    let lifecycle = LifecycleServer::create(node, &startup.fqn, "commands")?;
    let reporter = Reporter::new(&startup.fqn, &p.diagnostics);
    let mut mn = ManagedNode::create(node, &lifecycle, managed, reporter, p.autostart)?;
    let period = Duration::from_secs_f64(p.diagnostics.period_s);
    let shutdown = startup.shutdown.clone();
    let (mn, lifecycle, obs_sub_ref, belief_sub_ref, cmd_pub_ref) =
        (&mut mn, &lifecycle, &obs_sub, &belief_sub, &cmd_pub);
    let (scene_sub_ref, beliefs_sub_ref) = (&scene_sub, &beliefs_sub);

    handle.run(move |_node| async move {
        let (obs_sub, belief_sub, cmd_pub) = (obs_sub_ref, belief_sub_ref, cmd_pub_ref);
        let (scene_sub, beliefs_sub) = (scene_sub_ref, beliefs_sub_ref);
        mn.start(lifecycle).await;
        let mut requests = pin!(lifecycle.requests());
        let mut ticks = StreamExt::fuse(smol::Timer::interval(period));
        let mut observations = pin!(obs_sub.async_stream());
        let mut beliefs = pin!(belief_sub.async_stream());
        let mut scenes = pin!(scene_sub.async_stream());
        let mut track_beliefs = pin!(beliefs_sub.async_stream());
        let mut stop = pin!(shutdown.wait().fuse());
        let mut lp = Loop {
            origin,
            decisions: 0,
            episodes: EpisodeLog::new("adapter reset"),
            bad_input: LogBudget::per_second(5),
            last_command: markers.as_ref().map(|_| ControlCommand::default()),
        };
        let mut waiting = NewestFirst::default();
        loop {
            futures::select_biased! {
                _ = stop => break,
                r = requests.select_next_some() => {
                    if mn.on_request(lifecycle, r).await {
                        break;
                    }
                }
                _ = ticks.select_next_some() => mn.on_tick(origin.elapsed()).await,
                r = observations.select_next_some() => {
                    // Newest first: of what has arrived, the newest step of
                    // each episode is decided (the others are superseded:
                    // not decided, counted).
                    waiting.take_ready(
                        r,
                        || observations.next().now_or_never().flatten(),
                        |(obs, _info)| (obs.episode_id, (obs, Instant::now())),
                        |e| {
                            lp.bad_input.warn(format_args!("cannot read an observation: {e:?}"));
                        },
                    );
                    while let Some(turn) = waiting.next_turn() {
                        let Turn::Answer((obs, received)) = turn else {
                            continue;
                        };
                        let Some(core) = mn.managed.active_mut() else {
                            mn.ignore_input("observations");
                            continue;
                        };
                        // The belief of this very step, if it comes in time.
                        let step = (obs.episode_id, obs.step);
                        await_belief(core, &mut beliefs, step, received, origin, &mut lp.bad_input).await;
                        let answer = core.on_observation(&obs, received.duration_since(origin));
                        if let Some(decision) = answer.decision() {
                            let cmd = decision.to_command(&obs);
                            lp.send(core, &mut mn.reporter, cmd_pub, decision, cmd, received).await;
                        }
                    }
                    mn.reporter.load.record_superseded_totals(waiting.superseded(), 0);
                }
                r = scenes.select_next_some() => {
                    let received = Instant::now();
                    let scene = match r {
                        Ok((scene, _info)) => scene,
                        Err(e) => {
                            lp.bad_input.warn(format_args!("cannot read a scene: {e:?}"));
                            continue;
                        }
                    };
                    let Some(core) = mn.managed.active_mut() else {
                        mn.ignore_input("scenes");
                        continue;
                    };
                    // The same wait, for the per-track beliefs of this step.
                    let step = (scene.episode_id, scene.step);
                    await_belief(core, &mut track_beliefs, step, received, origin, &mut lp.bad_input).await;
                    let answer = core.on_scene(&scene, received.duration_since(origin));
                    if let Some(decision) = answer.decision() {
                        let cmd = decision.to_scene_command(&scene);
                        lp.send(core, &mut mn.reporter, cmd_pub, decision, cmd, received).await;
                    }
                    // A scene of a step decided from its observation too.
                    if let Some(m) = markers.as_mut() {
                        m.publish(core, &scene, lp.last_command.as_ref()).await;
                    }
                }
                r = beliefs.select_next_some() => match mn.managed.core_mut() {
                    Some(core) => take_belief(core, r, origin, &mut lp.bad_input),
                    None => mn.ignore_input("beliefs"),
                },
                r = track_beliefs.select_next_some() => match mn.managed.core_mut() {
                    Some(core) => take_belief(core, r, origin, &mut lp.bad_input),
                    None => mn.ignore_input("beliefs"),
                },
            }
        }
        match mn.managed.core() {
            Some(core) => tracing::info!("stopping: {}", core.counts()),
            None => tracing::info!("stopping ({}): {} decisions", mn.managed.state().label(), lp.decisions),
        }
        mn.finish(origin.elapsed()).await;
        Ok(())
    })
}
