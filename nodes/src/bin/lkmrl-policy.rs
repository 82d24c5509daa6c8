//! `lkmrl-policy`: observation + latest pedestrian belief → control command.
//!
//! Runs the level-k base car policy (level 1 or 2), adapted online by COLA
//! from the belief (reset each episode). Safety: a non-finite or
//! out-of-range observation gets BRAKE with `safety_override`; a stale or
//! missing belief falls back to the uniform prior (warned once per episode)
//! and the node keeps commanding. See docs/nodes.md.

use clap::Parser;
use futures::{FutureExt, StreamExt};
use lkmrl_agent::{ColaAdapter, ColaConfig, ObservationBounds, Role};
use lkmrl_msgs::{ControlCommand, Observation, PedestrianBelief};
use lkmrl_nodes::cli::{args_os, CommonArgs};
use lkmrl_nodes::config::{PolicyParams, POLICY_NODE};
use lkmrl_nodes::policy_core::{PolicyCore, PolicyCoreConfig, PolicyEvent};
use lkmrl_nodes::runtime::{self, Startup};
use lkmrl_nodes::{models, ros, LkTopic};
use std::pin::pin;
use std::process::ExitCode;
use std::time::{Duration, Instant};

const PROGRAM: &str = "lkmrl-policy";

/// LK-MRL policy node: level-k car policy with COLA online adaptation.
///
/// Subscribes `observation` and `pedestrian_belief`, publishes
/// `control_command` (all relative to --namespace). Parameters (see
/// config/nodes.yaml, `--print-params`): base_policy_model,
/// action_selection, seed, hypotheses, belief_timeout_ms,
/// max_belief_lag_steps, scenario_file, qos_depth, cola.{enabled, alpha,
/// window_length, draws, mix_rule, seed, gradient_buffer}.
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

fn build_core(p: &PolicyParams) -> anyhow::Result<PolicyCore> {
    let scenario = models::load_scenario(&p.scenario_file)?;
    let (net, meta) = models::load_policy(&p.base_policy_model, "base policy", Role::Car)?;
    tracing::info!(
        "base policy {} (level {}, seed {}) from {}",
        meta.name,
        meta.level,
        meta.seed,
        p.base_policy_model
    );
    let cola = if p.cola.enabled {
        let buffer = models::load_buffer(&p.cola.gradient_buffer)?;
        let config = ColaConfig {
            alpha: p.cola.alpha as f32,
            window_length: p.cola.window_length,
            draws: p.cola.draws,
            mix_rule: p.cola.mix_rule,
            seed: p.cola.seed,
        };
        let adapter =
            ColaAdapter::new(net.actor_params(), buffer, &p.hypotheses, config).map_err(|e| {
                anyhow::anyhow!("cannot use COLA buffer {}: {e}", p.cola.gradient_buffer)
            })?;
        if adapter.buffer().source_model() != meta.name {
            tracing::warn!(
                "COLA buffer {} was made for model `{}`, base policy is `{}`",
                p.cola.gradient_buffer,
                adapter.buffer().source_model(),
                meta.name
            );
        }
        tracing::info!(
            "COLA on: alpha {}, L {}, D {}, mix {:?}, buffer {} ({} hypotheses)",
            p.cola.alpha,
            p.cola.window_length,
            p.cola.draws,
            p.cola.mix_rule,
            p.cola.gradient_buffer,
            adapter.buffer().hypotheses().len()
        );
        Some(adapter)
    } else {
        tracing::info!("COLA off: base policy as trained");
        None
    };
    Ok(PolicyCore::new(
        net,
        cola,
        p.hypotheses.clone(),
        ObservationBounds::from_scenario(&scenario),
        PolicyCoreConfig {
            selection: p.action_selection,
            seed: p.seed,
            cola_seed: p.cola.seed,
            belief_timeout: Duration::from_millis(p.belief_timeout_ms),
            max_belief_lag_steps: p.max_belief_lag_steps,
        },
    ))
}

fn log_events(core: &mut PolicyCore) {
    for event in core.take_events() {
        match event {
            PolicyEvent::FallbackStarted { episode, step, why } => tracing::warn!(
                "episode {episode} step {step}: {why}; falling back to the uniform prior \
                 (said once per episode), still commanding"
            ),
            PolicyEvent::BeliefRecovered { episode, step } => {
                tracing::info!("episode {episode} step {step}: fresh belief again")
            }
            PolicyEvent::SafetyOverride {
                episode,
                step,
                reason,
            } => {
                tracing::error!("episode {episode} step {step}: BRAKE (safety override): {reason}")
            }
            PolicyEvent::BadBelief { reason } => tracing::warn!("ignoring belief: {reason}"),
        }
    }
}

fn run(startup: Startup<PolicyParams>) -> anyhow::Result<()> {
    let p = startup.params.clone();
    // Models first: a missing or corrupt file refuses start-up before the
    // node joins the network.
    let mut core = build_core(&p)?;
    let executor = smol::LocalExecutor::new();
    let (context, mut node) = startup.create_node()?;
    let depth = p.qos_depth;
    let obs_sub = ros::create_subscription::<Observation>(&mut node, LkTopic::Observation, depth)?;
    let belief_sub =
        ros::create_subscription::<PedestrianBelief>(&mut node, LkTopic::PedestrianBelief, depth)?;
    let cmd_pub =
        ros::create_publisher::<ControlCommand>(&mut node, LkTopic::ControlCommand, depth)?;
    let shutdown = startup.shutdown.clone();
    let (core, obs_sub_ref, belief_sub_ref, cmd_pub_ref) =
        (&mut core, &obs_sub, &belief_sub, &cmd_pub);

    let result = runtime::run_node(&executor, &mut node, move |_node| async move {
        let (obs_sub, belief_sub, cmd_pub) = (obs_sub_ref, belief_sub_ref, cmd_pub_ref);
        let mut observations = pin!(obs_sub.async_stream());
        let mut beliefs = pin!(belief_sub.async_stream());
        let mut stop = pin!(shutdown.wait().fuse());
        let mut decisions: u64 = 0;
        let mut last_episode: Option<u32> = None;
        loop {
            futures::select_biased! {
                _ = stop => break,
                r = observations.select_next_some() => {
                    let received = Instant::now();
                    let obs = match r {
                        Ok((obs, _info)) => obs,
                        Err(e) => {
                            tracing::warn!("cannot read an observation: {e:?}");
                            continue;
                        }
                    };
                    // Take any belief that is already waiting before deciding.
                    while let Some(Some(Ok((b, _)))) = beliefs.next().now_or_never() {
                        let _ = core.on_belief(&b, Instant::now());
                    }
                    let decision = core.decide(&obs, received);
                    if decision.new_episode {
                        match last_episode {
                            Some(prev) if obs.episode_id != prev.wrapping_add(1) => tracing::info!(
                                "episode id {} after {prev} (not the next one): new episode, \
                                 adapter reset",
                                obs.episode_id
                            ),
                            _ => tracing::debug!("episode {}: adapter reset", obs.episode_id),
                        }
                        last_episode = Some(obs.episode_id);
                    }
                    let mut cmd = decision.to_command(&obs);
                    cmd.decision_latency_us = received.elapsed().as_secs_f32() * 1e6;
                    ros::publish(cmd_pub, LkTopic::ControlCommand, cmd).await;
                    decisions += 1;
                    log_events(core);
                }
                r = beliefs.select_next_some() => {
                    match r {
                        Ok((b, _)) => { let _ = core.on_belief(&b, Instant::now()); }
                        Err(e) => tracing::warn!("cannot read a belief: {e:?}"),
                    }
                    log_events(core);
                }
            }
        }
        tracing::info!(
            "stopping: {decisions} decisions, {} on the fallback prior",
            core.fallback_steps()
        );
        Ok(())
    });
    startup.rosout.detach();
    drop(cmd_pub);
    drop(obs_sub);
    drop(belief_sub);
    // Node first (its drop signals the still existing spinner), then the
    // executor with the spinner's endpoints, then the participant.
    drop(node);
    drop(executor);
    drop(context);
    result
}
