//! `lkmrl-inference`: observation → pedestrian-type belief, on every
//! observation (the agent crate's Bayesian filter over the configured
//! hypotheses; reset on each new episode id; under load the newest of each
//! episode, `newest_first`), and scene → one belief per pedestrian track
//! (`pedestrian_beliefs`; at most `tracks.max_tracks`, beyond it counted and
//! a WARN on `/diagnostics`; newest first under load too). A NaN/inf observation leaves the belief
//! unchanged (published with a `note`, logged); a duplicate gets the same
//! belief again, an older observation none.
//!
//! A managed (lifecycle) node: configure loads the level-1 pedestrian
//! model, it publishes beliefs only while active (`autostart`, the default,
//! configures and activates at start); reports on `/diagnostics` every
//! `diagnostics.period_s`. See docs/nodes.md.

use clap::Parser;
use futures::{FutureExt, StreamExt};
use lkmrl_msgs::{Observation, PedestrianBelief, PedestrianBeliefArray, Scene};
use lkmrl_nodes::cli::{args_os, CommonArgs};
use lkmrl_nodes::config::{InferenceParams, INFERENCE_NODE};
use lkmrl_nodes::diagnostics::InferenceDiagnostics;
use lkmrl_nodes::inference_core::{self, InferenceEvent};
use lkmrl_nodes::lifecycle::{self, Managed};
use lkmrl_nodes::logging::{EpisodeLog, LogBudget};
use lkmrl_nodes::managed::{LifecycleServer, ManagedNode};
use lkmrl_nodes::newest_first::{NewestFirst, Turn};
use lkmrl_nodes::runtime::{self, Startup};
use lkmrl_nodes::{ros, LkTopic};
use std::pin::pin;
use std::process::ExitCode;
use std::time::{Duration, Instant};

const PROGRAM: &str = "lkmrl-inference";

/// LK-MRL pedestrian-type inference node.
///
/// Subscribes `observation` and `scene`, publishes `pedestrian_belief` and
/// `pedestrian_beliefs` (relative to --namespace). Parameters (see
/// config/nodes.yaml, `--print-params`): hypotheses,
/// level1_pedestrian_model, switching_prior, floor, tracks.{max_tracks,
/// keep_unseen_steps}, scenario_file, qos_depth, autostart,
/// diagnostics.{period_s, hardware_id}.
/// Lifecycle services under the node's name (change_state, get_state, ...).
#[derive(Debug, Parser)]
#[command(name = PROGRAM, version)]
struct Cli {
    #[command(flatten)]
    common: CommonArgs,
}

fn main() -> ExitCode {
    let cli = Cli::parse_from(args_os());
    runtime::main::<InferenceParams>(PROGRAM, &cli.common, INFERENCE_NODE, run)
}

/// Logs what the core reported (bad input rate-limited by `bad_input`).
fn log_events(events: Vec<InferenceEvent>, episodes: &mut EpisodeLog, bad_input: &mut LogBudget) {
    for event in events {
        match event {
            InferenceEvent::NewEpisode { episode } => episodes.started(episode, bad_input),
            InferenceEvent::NonFinite {
                episode,
                step,
                reason,
            } => {
                if let Some(more) = bad_input.allow(Instant::now()) {
                    tracing::error!(
                        "episode {episode} step {step}: {reason}; belief not updated{more}"
                    );
                }
            }
            InferenceEvent::InvalidScene {
                episode,
                step,
                reason,
            } => {
                if let Some(more) = bad_input.allow(Instant::now()) {
                    tracing::error!(
                        "episode {episode} step {step}: {reason}; beliefs not updated{more}"
                    );
                }
            }
            InferenceEvent::TracksRefused {
                episode,
                step,
                refused,
                max_tracks,
            } => {
                if let Some(more) = bad_input.allow(Instant::now()) {
                    tracing::warn!(
                        "episode {episode} step {step}: {refused} pedestrian(s) without a belief: \
                         tracks.max_tracks ({max_tracks}) in use (counted, /diagnostics){more}"
                    );
                }
            }
            InferenceEvent::OutOfOrder {
                episode,
                step,
                latest: (e, s),
            } => {
                if let Some(more) = bad_input.allow(Instant::now()) {
                    tracing::warn!(
                        "episode {episode} step {step}: older than episode {e} step {s}, \
                         already answered; dropped{more}"
                    );
                }
            }
        }
    }
}

fn run(startup: Startup<InferenceParams>) -> anyhow::Result<()> {
    let p = startup.params.clone();
    let configure_params = p.clone();
    let mut managed = Managed::new(Box::new(move || {
        inference_core::configure(&configure_params)
    }));
    // With autostart the model loads first: a missing or corrupt file
    // refuses start-up before the node joins the network.
    if p.autostart {
        managed.autostart(lifecycle::now_ns())?;
    } else {
        tracing::info!("autostart off: unconfigured until change_state configure, activate");
    }
    let origin = Instant::now();
    let mut handle = startup.create_node()?;
    let node = handle.node_mut();
    let obs_sub = ros::create_subscription::<Observation>(node, LkTopic::Observation, p.qos_depth)?;
    let belief_pub =
        ros::create_publisher::<PedestrianBelief>(node, LkTopic::PedestrianBelief, p.qos_depth)?;
    let scene_sub = ros::create_subscription::<Scene>(node, LkTopic::Scene, p.qos_depth)?;
    let beliefs_pub = ros::create_publisher::<PedestrianBeliefArray>(
        node,
        LkTopic::PedestrianBeliefs,
        p.qos_depth,
    )?;
    let lifecycle = LifecycleServer::create(node, &startup.fqn, "beliefs")?;
    let reporter = InferenceDiagnostics::new(&startup.fqn, &p.diagnostics);
    let mut mn = ManagedNode::create(node, &lifecycle, managed, reporter, p.autostart)?;
    let period = Duration::from_secs_f64(p.diagnostics.period_s);
    let shutdown = startup.shutdown.clone();
    let (mn, lifecycle, obs_sub_ref, belief_pub_ref, scene_sub_ref, beliefs_pub_ref) = (
        &mut mn,
        &lifecycle,
        &obs_sub,
        &belief_pub,
        &scene_sub,
        &beliefs_pub,
    );

    handle.run(move |_node| async move {
        let (obs_sub, belief_pub) = (obs_sub_ref, belief_pub_ref);
        let (scene_sub, beliefs_pub) = (scene_sub_ref, beliefs_pub_ref);
        mn.start(lifecycle).await;
        let mut requests = pin!(lifecycle.requests());
        let mut ticks = StreamExt::fuse(smol::Timer::interval(period));
        let mut observations = pin!(obs_sub.async_stream());
        let mut scenes = pin!(scene_sub.async_stream());
        let mut stop = pin!(shutdown.wait().fuse());
        let mut count: u64 = 0;
        let mut waiting = NewestFirst::default();
        let mut waiting_scenes = NewestFirst::default();
        let mut episodes = EpisodeLog::new("belief reset to the prior");
        // Bad input is logged, but a flood of it only at this rate.
        let mut bad_input = LogBudget::per_second(5);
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
                    // each episode gets a belief; the others (superseded) only
                    // update the filter.
                    waiting.take_ready(
                        r,
                        || observations.next().now_or_never().flatten(),
                        |(obs, _info)| (obs.episode_id, obs),
                        |e| {
                            bad_input.warn(format_args!("cannot read an observation: {e:?}"));
                        },
                    );
                    while let Some(turn) = waiting.next_turn() {
                        let Some(core) = mn.managed.active_mut() else {
                            mn.ignore_input("observations");
                            continue;
                        };
                        let (belief, events) = match turn {
                            Turn::Answer(obs) => core.on_observation(&obs),
                            Turn::Superseded(obs) => (None, core.absorb(&obs)),
                        };
                        if let Some(belief) = belief {
                            let topic = LkTopic::PedestrianBelief;
                            let load = &mut mn.reporter.load;
                            count += u64::from(ros::publish_counted(belief_pub, topic, belief, load).await);
                        }
                        log_events(events, &mut episodes, &mut bad_input);
                    }
                }
                r = scenes.select_next_some() => {
                    // Newest first, as for observations: superseded scenes
                    // only update the tracks' filters.
                    waiting_scenes.take_ready(
                        r,
                        || scenes.next().now_or_never().flatten(),
                        |(scene, _info)| (scene.episode_id, scene),
                        |e| {
                            bad_input.warn(format_args!("cannot read a scene: {e:?}"));
                        },
                    );
                    while let Some(turn) = waiting_scenes.next_turn() {
                        let Some(core) = mn.managed.active_mut() else {
                            mn.ignore_input("scenes");
                            continue;
                        };
                        let (beliefs, events) = match turn {
                            Turn::Answer(scene) => core.on_scene(&scene),
                            Turn::Superseded(scene) => (None, core.absorb_scene(&scene)),
                        };
                        if let Some(beliefs) = beliefs {
                            let topic = LkTopic::PedestrianBeliefs;
                            let load = &mut mn.reporter.load;
                            count += u64::from(ros::publish_counted(beliefs_pub, topic, beliefs, load).await);
                        }
                        log_events(events, &mut episodes, &mut bad_input);
                    }
                }
            }
            // The newest-first queues' totals, for the next load report.
            let superseded = (waiting.superseded(), waiting_scenes.superseded());
            mn.reporter.load.record_superseded_totals(superseded.0, superseded.1);
        }
        tracing::info!("stopping after {count} beliefs");
        mn.finish(origin.elapsed()).await;
        Ok(())
    })
}
