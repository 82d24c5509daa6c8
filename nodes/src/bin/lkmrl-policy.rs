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
use lkmrl_agent::{Override, ShieldReason};
use lkmrl_msgs::visualization_msgs::MarkerArray;
use lkmrl_msgs::{ControlCommand, Observation, PedestrianBelief, PedestrianBeliefArray, Scene};
use lkmrl_nodes::cli::{args_os, CommonArgs};
use lkmrl_nodes::config::{PolicyParams, POLICY_NODE};
use lkmrl_nodes::diagnostics::PolicyDiagnostics;
use lkmrl_nodes::diagnostics::PolicyDiagnostics as Reporter;
use lkmrl_nodes::lifecycle::{self, Managed};
use lkmrl_nodes::logging::LogBudget;
use lkmrl_nodes::managed::{LifecycleServer, ManagedNode};
use lkmrl_nodes::markers::{self, ShieldPicture, TrackLabel};
use lkmrl_nodes::newest_first::{NewestFirst, Turn};
use lkmrl_nodes::policy_core::{self, PolicyCore, PolicyDecision, PolicyEvent, Source};
use lkmrl_nodes::runtime::{self, Startup};
use lkmrl_nodes::{ros, LkTopic};
use ros2_client::{MessageInfo, ReadResult};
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

fn log_events(core: &mut PolicyCore, bad_input: &mut LogBudget) {
    for event in core.drain_events() {
        match event {
            PolicyEvent::FallbackStarted { episode, step, why } => tracing::warn!(
                "episode {episode} step {step}: {why}; falling back to the uniform prior \
                 (said once per episode), still commanding"
            ),
            PolicyEvent::BeliefRecovered { episode, step } => {
                tracing::info!("episode {episode} step {step}: fresh belief again")
            }
            PolicyEvent::FirstOverride {
                episode,
                step,
                action,
                reason,
            } => {
                let action = action.car_command_name();
                let line = format!(
                    "episode {episode} step {step}: {action} (safety override): {reason} \
                     (later ones of this kind this episode are counted, not logged)"
                );
                // The envelope braking for a pedestrian is the shield doing
                // its job; broken bounds are a warning; bad input an error.
                match reason {
                    Override::Shield(ShieldReason::Envelope { .. }) => tracing::info!("{line}"),
                    Override::Shield(_) => tracing::warn!("{line}"),
                    _ => {
                        if let Some(more) = bad_input.allow(Instant::now()) {
                            tracing::error!("{line}{more}")
                        }
                    }
                }
            }
        }
    }
}

/// Stores received per-track beliefs (a malformed array is refused with a warning).
fn take_beliefs(
    core: &mut PolicyCore,
    r: ReadResult<(PedestrianBeliefArray, MessageInfo)>,
    origin: Instant,
    bad_input: &mut LogBudget,
) {
    let problem = match r {
        Ok((b, _)) => match core.on_beliefs(&b, origin.elapsed()) {
            Ok(()) => return,
            Err(e) => format!("ignoring track beliefs: {e}"),
        },
        Err(e) => format!("cannot read track beliefs: {e:?}"),
    };
    if let Some(more) = bad_input.allow(Instant::now()) {
        tracing::warn!("{problem}{more}");
    }
}

/// What the loop keeps between decisions.
struct Loop {
    origin: Instant,
    decisions: u64,
    last_episode: Option<u32>,
    /// Bad input is logged, but a flood of it only at this rate.
    bad_input: LogBudget,
    /// The last command sent (for the markers; kept only with them on).
    last_command: Option<ControlCommand>,
}

/// The `markers` publisher (parameters `markers.*`): on a decided scene, at
/// most one array per period, after the command went out.
struct Markers {
    publisher: ros2_client::Publisher<MarkerArray>,
    period: Duration,
    last: Option<Instant>,
    array: MarkerArray,
}

impl Markers {
    async fn publish(
        &mut self,
        core: &PolicyCore,
        scene: &Scene,
        command: Option<&ControlCommand>,
    ) {
        let now = Instant::now();
        if self
            .last
            .is_some_and(|t| now.duration_since(t) < self.period)
        {
            return;
        }
        self.last = Some(now);
        let command = command.filter(|c| c.episode_id == scene.episode_id && c.step == scene.step);
        let mut reach = lkmrl_sim::ReachSet::new();
        let shield = core.controller().shield();
        // An assumption violation leaves no reach to draw (the command says why).
        let drawn = shield.is_some_and(|s| s.reach(core.scene_view(), &mut reach).is_ok());
        let picture = shield.filter(|_| drawn).map(|shield| ShieldPicture {
            shield,
            reach: &reach,
        });
        markers::scene_markers(
            scene,
            picture.as_ref(),
            |track| {
                core.track_label(track)
                    .map(|(most_likely, probability)| TrackLabel {
                        most_likely,
                        probability,
                    })
            },
            command,
            &mut self.array,
        );
        ros::publish_to(&self.publisher, "markers", std::mem::take(&mut self.array)).await;
    }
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
            match self.last_episode {
                Some(prev) if cmd.episode_id != prev.wrapping_add(1) => {
                    if let Some(more) = self.bad_input.allow(Instant::now()) {
                        tracing::info!(
                            "episode id {} after {prev} (not the next one): new \
                             episode, adapter reset{more}",
                            cmd.episode_id
                        );
                    }
                }
                _ => tracing::debug!("episode {}: adapter reset", cmd.episode_id),
            }
            self.last_episode = Some(cmd.episode_id);
        }
        cmd.decision_latency_us = received.elapsed().as_secs_f32() * 1e6;
        let latency_us = f64::from(cmd.decision_latency_us);
        if let Some(last) = &mut self.last_command {
            last.clone_from(&cmd);
        }
        ros::publish_counted(cmd_pub, LkTopic::ControlCommand, cmd, &mut reporter.load).await;
        reporter.record_decision(latency_us, received.duration_since(self.origin));
        self.decisions += 1;
        log_events(core, &mut self.bad_input);
    }
}

/// Stores a received belief (a malformed one is refused with a warning).
fn take_belief(
    core: &mut PolicyCore,
    r: ReadResult<(PedestrianBelief, MessageInfo)>,
    origin: Instant,
    bad_input: &mut LogBudget,
) {
    let problem = match r {
        Ok((b, _)) => match core.on_belief(&b, origin.elapsed()) {
            Ok(()) => return,
            Err(e) => format!("ignoring belief: {e}"),
        },
        Err(e) => format!("cannot read a belief: {e:?}"),
    };
    if let Some(more) = bad_input.allow(Instant::now()) {
        tracing::warn!("{problem}{more}");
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
    let belief_wait = Duration::from_millis(p.belief_wait_ms);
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
        true => Some(Markers {
            publisher: ros::create_named_publisher::<MarkerArray>(
                node,
                &startup.namespace,
                "markers",
                depth,
            )?,
            period: Duration::from_millis(p.markers.period_ms),
            last: None,
            array: MarkerArray::default(),
        }),
        false => None,
    };
    let lifecycle = LifecycleServer::create(node, &startup.fqn, "commands")?;
    let reporter = PolicyDiagnostics::new(&startup.fqn, &p.diagnostics);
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
            last_episode: None,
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
                            if let Some(more) = lp.bad_input.allow(Instant::now()) {
                                tracing::warn!("cannot read an observation: {e:?}{more}");
                            }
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
                        // Take any belief that is already waiting, then wait (at
                        // most belief_wait) for the belief of this very step.
                        while let Some(Some(r)) = beliefs.next().now_or_never() {
                            take_belief(core, r, origin, &mut lp.bad_input);
                        }
                        let until = received + belief_wait;
                        while !core.is_copy(Source::Observation, obs.episode_id, obs.step)
                            && !core.has_belief_for(obs.episode_id, obs.step)
                        {
                            let mut timer = FutureExt::fuse(smol::Timer::at(until));
                            futures::select_biased! {
                                r = beliefs.select_next_some() => take_belief(core, r, origin, &mut lp.bad_input),
                                _ = timer => break,
                            }
                        }
                        let answer = core.on_observation(&obs, received.duration_since(origin));
                        if let Some(decision) = answer.decision() {
                            let cmd = decision.to_command(&obs);
                            lp.send(core, &mut mn.reporter, cmd_pub, decision, cmd, received).await;
                        }
                    }
                    mn.reporter.load.record_superseded_total(waiting.superseded());
                }
                r = scenes.select_next_some() => {
                    let received = Instant::now();
                    let scene = match r {
                        Ok((scene, _info)) => scene,
                        Err(e) => {
                            if let Some(more) = lp.bad_input.allow(Instant::now()) {
                                tracing::warn!("cannot read a scene: {e:?}{more}");
                            }
                            continue;
                        }
                    };
                    let Some(core) = mn.managed.active_mut() else {
                        mn.ignore_input("scenes");
                        continue;
                    };
                    // The same wait, for the per-track beliefs of this step.
                    while let Some(Some(r)) = track_beliefs.next().now_or_never() {
                        take_beliefs(core, r, origin, &mut lp.bad_input);
                    }
                    let until = received + belief_wait;
                    while !core.is_copy(Source::Scene, scene.episode_id, scene.step)
                        && !core.has_beliefs_for(scene.episode_id, scene.step)
                    {
                        let mut timer = FutureExt::fuse(smol::Timer::at(until));
                        futures::select_biased! {
                            r = track_beliefs.select_next_some() => take_beliefs(core, r, origin, &mut lp.bad_input),
                            _ = timer => break,
                        }
                    }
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
                    Some(core) => take_beliefs(core, r, origin, &mut lp.bad_input),
                    None => mn.ignore_input("beliefs"),
                },
            }
        }
        match mn.managed.core() {
            Some(core) => {
                let c = core.counts();
                tracing::info!(
                    "stopping: {} decisions ({} on scenes, {} copies dropped), {} on the fallback \
                     prior, {} safety overrides ({} by the shield, {} assumption violations)",
                    lp.decisions,
                    c.scene_decisions,
                    c.copies_dropped,
                    c.fallback_steps,
                    c.safety_overrides,
                    c.shield_overrides,
                    c.assumption_violations
                );
            }
            None => tracing::info!(
                "stopping ({}): {} decisions",
                mn.managed.state().label(),
                lp.decisions
            ),
        }
        mn.finish(origin.elapsed()).await;
        Ok(())
    })
}
