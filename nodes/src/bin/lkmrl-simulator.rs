//! `lkmrl-simulator`: the jaywalking scenario as a ROS 2 node.
//!
//! Publishes `observation` every step and `episode_status` (RUNNING during
//! an episode, the outcome at its end), subscribes `control_command` and
//! `pedestrian_belief` (for the belief-accuracy figure). Two modes:
//! - lock-step: publish step t, wait for the command of (episode, t); on
//!   timeout count a missed deadline and apply `default_action` (BRAKE);
//! - real-time: step at `rate_hz`, applying the latest command of the
//!   episode (held); a tick without the command of its step is a missed
//!   deadline.
//!
//! Prints one line per episode and an end-of-run summary table
//! (`--summary-json PATH` also writes it as JSON). See docs/nodes.md.

use clap::Parser;
use futures::stream::FusedStream;
use futures::{FutureExt, StreamExt};
use lkmrl_agent::PolicyNet;
use lkmrl_msgs::{ControlCommand, EpisodeStatus, Observation, PedestrianBelief};
use lkmrl_nodes::cli::{args_os, CommonArgs};
use lkmrl_nodes::config::{SimMode, SimulatorParams, SIMULATOR_NODE};
use lkmrl_nodes::report::{EpisodeRecord, Summary};
use lkmrl_nodes::runtime::{self, Startup};
use lkmrl_nodes::sim_core::{
    classify_command, command_action, pedestrian_agent, BeliefTally, CommandMatch, HeldCommand,
    ModelSchedule, SimCore,
};
use lkmrl_nodes::{models, ros, LkTopic};
use lkmrl_sim::{derive_seed, Action, ScenarioConfig};
use ros2_client::{MessageInfo, Node, Publisher, ReadResult};
use std::collections::BTreeMap;
use std::future::Future;
use std::path::PathBuf;
use std::pin::{pin, Pin};
use std::process::ExitCode;
use std::time::{Duration, Instant};

const PROGRAM: &str = "lkmrl-simulator";

/// LK-MRL simulator node (jaywalking scenario), lock-step or real-time.
///
/// Publishes `observation`, `episode_status`; subscribes `control_command`,
/// `pedestrian_belief` (relative to --namespace). Parameters (see
/// config/nodes.yaml, `--print-params`): mode, episodes, pedestrian_model,
/// mix_models, mix_order, seed, rate_hz, step_timeout_ms, default_action,
/// level1_pedestrian_model, scenario_file, qos_depth, wait_for_subscribers,
/// wait_for_command_publisher, start_timeout_s, start_delay_ms,
/// episode_gap_ms, status_period_steps, summary_json, final_drain_ms,
/// shutdown_linger_ms.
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

type CmdItem = ReadResult<(ControlCommand, MessageInfo)>;
type BeliefItem = ReadResult<(PedestrianBelief, MessageInfo)>;

enum Event {
    Command(ControlCommand, Instant),
    Deadline,
    Stop,
}

/// How an episode loop ended.
#[derive(PartialEq, Eq)]
enum EpisodeEnd {
    Finished,
    Interrupted,
}

/// The node's topics and the bookkeeping every loop shares.
struct Io<'a, C, B, S> {
    cmds: Pin<&'a mut C>,
    beliefs: Pin<&'a mut B>,
    stop: Pin<&'a mut S>,
    stopped: bool,
    obs_pub: &'a Publisher<Observation>,
    status_pub: &'a Publisher<EpisodeStatus>,
    /// True pedestrian model of every episode started.
    truth: BTreeMap<u32, String>,
    tallies: BTreeMap<u32, BeliefTally>,
    /// Commands for another episode than the current one.
    stray_commands: u64,
}

struct EpisodeSettings {
    mode: SimMode,
    timeout: Duration,
    period: Duration,
    default_action: Action,
    status_period: u32,
}

/// Counts a command that is not the one waited for.
fn stray(sim: &mut SimCore, cmd: &ControlCommand, m: CommandMatch, strays: &mut u64) {
    match m {
        CommandMatch::OtherEpisode => {
            *strays += 1;
            tracing::debug!(
                "ignoring command for episode {} step {} (current episode {})",
                cmd.episode_id,
                cmd.step,
                sim.episode_id
            );
        }
        CommandMatch::Late | CommandMatch::Early => {
            sim.note_command(cmd, None);
            tracing::debug!(
                "ignoring command for step {} of episode {} (current step {})",
                cmd.step,
                cmd.episode_id,
                sim.step_index()
            );
        }
        CommandMatch::Current => {}
    }
}

impl<C, B, S> Io<'_, C, B, S>
where
    C: FusedStream<Item = CmdItem>,
    B: FusedStream<Item = BeliefItem>,
    S: Future<Output = ()> + futures::future::FusedFuture,
{
    /// The next command, or the deadline, or a stop request; beliefs are
    /// tallied on the way.
    async fn next(&mut self, deadline: Instant) -> Event {
        if self.stopped {
            return Event::Stop;
        }
        let mut timer = FutureExt::fuse(smol::Timer::at(deadline));
        loop {
            futures::select_biased! {
                _ = self.stop.as_mut() => {
                    self.stopped = true;
                    return Event::Stop;
                }
                r = self.cmds.select_next_some() => match r {
                    Ok((cmd, _)) => return Event::Command(cmd, Instant::now()),
                    Err(e) => tracing::warn!("cannot read a control command: {e:?}"),
                },
                r = self.beliefs.select_next_some() => match r {
                    Ok((b, _)) => self.tally(&b),
                    Err(e) => tracing::warn!("cannot read a belief: {e:?}"),
                },
                _ = timer => return Event::Deadline,
            }
        }
    }

    fn tally(&mut self, b: &PedestrianBelief) {
        match self.truth.get(&b.episode_id) {
            Some(truth) => self.tallies.entry(b.episode_id).or_default().add(b, truth),
            None => tracing::debug!(
                "belief for unknown episode {} (step {}) ignored",
                b.episode_id,
                b.step
            ),
        }
    }

    /// Sleeps until `until`, still reading (and tallying / dropping) input.
    async fn pause(&mut self, until: Instant) -> bool {
        loop {
            match self.next(until).await {
                Event::Deadline => return true,
                Event::Stop => return false,
                Event::Command(cmd, _) => tracing::debug!(
                    "command for episode {} step {} between episodes ignored",
                    cmd.episode_id,
                    cmd.step
                ),
            }
        }
    }

    async fn publish_observation(&self, sim: &SimCore) -> Instant {
        let sent = Instant::now();
        ros::publish(self.obs_pub, LkTopic::Observation, sim.observation_msg()).await;
        sent
    }

    async fn publish_status(&self, sim: &SimCore) {
        ros::publish(self.status_pub, LkTopic::EpisodeStatus, sim.status_msg()).await;
    }

    async fn lockstep_episode(&mut self, sim: &mut SimCore, s: &EpisodeSettings) -> EpisodeEnd {
        loop {
            let step = sim.step_index();
            let sent = self.publish_observation(sim).await;
            let deadline = sent + s.timeout;
            let action = loop {
                match self.next(deadline).await {
                    Event::Command(cmd, at) => {
                        let m = classify_command(&cmd, sim.episode_id, step);
                        if m != CommandMatch::Current {
                            stray(sim, &cmd, m, &mut self.stray_commands);
                            continue;
                        }
                        let rtt = at.duration_since(sent).as_secs_f64() * 1e6;
                        sim.note_command(&cmd, Some(rtt));
                        match command_action(&cmd) {
                            Some(a) => break Some(a),
                            None => {
                                tracing::warn!(
                                    "episode {} step {step}: command has unknown action code {}; \
                                     applying {:?}",
                                    sim.episode_id,
                                    cmd.action,
                                    s.default_action
                                );
                                break None;
                            }
                        }
                    }
                    Event::Deadline => {
                        if sim.missed_deadlines == 0 {
                            tracing::warn!(
                                "episode {} step {step}: no command within {} ms; applying {:?} \
                                 (missed deadline; further ones this episode at debug level)",
                                sim.episode_id,
                                s.timeout.as_millis(),
                                s.default_action
                            );
                        } else {
                            tracing::debug!(
                                "episode {} step {step}: missed deadline",
                                sim.episode_id
                            );
                        }
                        break None;
                    }
                    Event::Stop => return EpisodeEnd::Interrupted,
                }
            };
            if action.is_none() {
                sim.missed_deadlines += 1;
            }
            if sim.step(action.unwrap_or(s.default_action)).is_some() {
                return EpisodeEnd::Finished;
            }
            if s.status_period > 0 && sim.step_index().is_multiple_of(s.status_period) {
                self.publish_status(sim).await;
            }
        }
    }

    async fn realtime_episode(&mut self, sim: &mut SimCore, s: &EpisodeSettings) -> EpisodeEnd {
        let mut held = HeldCommand::default();
        let mut sent = self.publish_observation(sim).await;
        let mut next_tick = sent + s.period;
        loop {
            match self.next(next_tick).await {
                Event::Command(cmd, at) => {
                    let step = sim.step_index();
                    let m = classify_command(&cmd, sim.episode_id, step);
                    if m == CommandMatch::Current {
                        let rtt = at.duration_since(sent).as_secs_f64() * 1e6;
                        sim.note_command(&cmd, Some(rtt));
                    } else {
                        stray(sim, &cmd, m, &mut self.stray_commands);
                    }
                    if m != CommandMatch::OtherEpisode && !held.offer(&cmd, sim.episode_id) {
                        tracing::debug!("command with action code {} not held", cmd.action);
                    }
                }
                Event::Deadline => {
                    let step = sim.step_index();
                    let (action, on_time) = held.at_tick(sim.episode_id, step, s.default_action);
                    if !on_time {
                        sim.missed_deadlines += 1;
                        tracing::debug!(
                            "episode {} step {step}: no command for this step by the tick; \
                             applying {action:?}",
                            sim.episode_id
                        );
                    }
                    if sim.step(action).is_some() {
                        return EpisodeEnd::Finished;
                    }
                    let now = Instant::now();
                    next_tick += s.period;
                    if next_tick + s.period < now {
                        tracing::warn!(
                            "real-time loop is {} ms behind; skipping ahead",
                            (now - next_tick).as_millis()
                        );
                        next_tick = now + s.period;
                    }
                    sent = self.publish_observation(sim).await;
                    if s.status_period > 0 && sim.step_index().is_multiple_of(s.status_period) {
                        self.publish_status(sim).await;
                    }
                }
                Event::Stop => return EpisodeEnd::Interrupted,
            }
        }
    }

    /// Waits until `want_readers` observation subscribers and (lock-step) a
    /// command publisher matched. `Ok(false)` when stopped meanwhile.
    async fn wait_for_peers(
        &mut self,
        node: &Node,
        namespace: &str,
        p: &SimulatorParams,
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
            if !self.pause(Instant::now() + Duration::from_millis(50)).await {
                return Ok(false);
            }
        }
    }
}

struct Prepared {
    scenario: ScenarioConfig,
    level1: Option<PolicyNet>,
    schedule: ModelSchedule,
}

fn prepare(p: &SimulatorParams) -> anyhow::Result<Prepared> {
    let scenario = models::load_scenario(&p.scenario_file)?;
    let level1 = if p.uses_level1() {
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
    let schedule = ModelSchedule::new(&p.pedestrian_model, &p.mix_models, p.mix_order, p.seed);
    // Every model the schedule can pick must build now, not mid-run.
    let used: Vec<&String> = if p.pedestrian_model == "mix" {
        p.mix_models.iter().collect()
    } else {
        vec![&p.pedestrian_model]
    };
    for m in used {
        pedestrian_agent(m, &scenario, level1.as_ref())?;
    }
    Ok(Prepared {
        scenario,
        level1,
        schedule,
    })
}

fn run(startup: Startup<SimulatorParams>) -> anyhow::Result<()> {
    let p = startup.params.clone();
    let prepared = prepare(&p)?;
    let executor = smol::LocalExecutor::new();
    let (context, mut node) = startup.create_node()?;
    let depth = p.qos_depth;
    let obs_pub = ros::create_publisher::<Observation>(&mut node, LkTopic::Observation, depth)?;
    let status_pub =
        ros::create_publisher::<EpisodeStatus>(&mut node, LkTopic::EpisodeStatus, depth)?;
    let cmd_sub =
        ros::create_subscription::<ControlCommand>(&mut node, LkTopic::ControlCommand, depth)?;
    let belief_sub =
        ros::create_subscription::<PedestrianBelief>(&mut node, LkTopic::PedestrianBelief, depth)?;
    let shutdown = startup.shutdown.clone();
    let namespace = startup.namespace.clone();
    let refs = (
        &obs_pub,
        &status_pub,
        &cmd_sub,
        &belief_sub,
        &prepared,
        &p,
        namespace.as_str(),
    );

    let result = runtime::run_node(&executor, &mut node, move |node| async move {
        let (obs_pub, status_pub, cmd_sub, belief_sub, prepared, p, namespace) = refs;
        let cmds = pin!(cmd_sub.async_stream());
        let beliefs = pin!(belief_sub.async_stream());
        let stop = pin!(shutdown.wait().fuse());
        let mut io = Io {
            cmds,
            beliefs,
            stop,
            stopped: false,
            obs_pub,
            status_pub,
            truth: BTreeMap::new(),
            tallies: BTreeMap::new(),
            stray_commands: 0,
        };
        if p.wait_for_subscribers > 0 || p.mode == SimMode::Lockstep && p.wait_for_command_publisher
        {
            if !io.wait_for_peers(node, namespace, p).await? {
                tracing::info!("stopped before the first episode");
                return Ok(());
            }
            if !io
                .pause(Instant::now() + Duration::from_millis(p.start_delay_ms))
                .await
            {
                return Ok(());
            }
        }
        let settings = EpisodeSettings {
            mode: p.mode,
            timeout: Duration::from_millis(p.step_timeout_ms),
            period: Duration::from_secs_f64(1.0 / p.rate_hz),
            default_action: p.default_action.action(),
            status_period: p.status_period_steps,
        };
        tracing::info!(
            "{} mode, {} episodes of {}{}",
            p.mode.name(),
            if p.episodes == 0 {
                "unlimited".to_string()
            } else {
                p.episodes.to_string()
            },
            p.pedestrian_model,
            if p.pedestrian_model == "mix" {
                format!(" {:?} ({:?})", p.mix_models, p.mix_order)
            } else {
                String::new()
            }
        );
        let mut sim = SimCore::new(&prepared.scenario);
        let mut records: Vec<EpisodeRecord> = Vec::new();
        let started = Instant::now();
        let mut episode: u32 = 0;
        while p.episodes == 0 || episode < p.episodes {
            let model = prepared.schedule.model(episode).to_string();
            let seed = derive_seed(p.seed, episode as u64);
            let ped = pedestrian_agent(&model, &prepared.scenario, prepared.level1.as_ref())?;
            sim.begin(episode, seed, &model, ped);
            io.truth.insert(episode, model);
            io.publish_status(&sim).await;
            let end = match settings.mode {
                SimMode::Lockstep => io.lockstep_episode(&mut sim, &settings).await,
                SimMode::Realtime => io.realtime_episode(&mut sim, &settings).await,
            };
            // The final status (the outcome; RUNNING when interrupted).
            io.publish_status(&sim).await;
            let mut record = sim.finish_record();
            if let Some(t) = io.tallies.get(&episode) {
                t.apply_to(&mut record);
            }
            tracing::info!("{}", record.line());
            records.push(record);
            episode += 1;
            if end == EpisodeEnd::Interrupted {
                tracing::info!("stop requested: episode {} interrupted", episode - 1);
                break;
            }
            if p.episode_gap_ms > 0
                && !io
                    .pause(Instant::now() + Duration::from_millis(p.episode_gap_ms))
                    .await
            {
                break;
            }
        }
        let wall = started.elapsed().as_secs_f64();
        // Late beliefs/commands of the last steps.
        if !io.stopped && p.final_drain_ms > 0 {
            io.pause(Instant::now() + Duration::from_millis(p.final_drain_ms))
                .await;
        }
        for r in &mut records {
            if let Some(t) = io.tallies.get(&r.episode_id) {
                t.apply_to(r);
            }
        }
        if io.stray_commands > 0 {
            tracing::info!(
                "{} commands for other episodes were ignored",
                io.stray_commands
            );
        }
        let summary = Summary::new(p.mode.name(), wall, records);
        println!("\n{}", summary.table());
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
    });
    startup.rosout.detach();
    drop(obs_pub);
    drop(status_pub);
    drop(cmd_sub);
    drop(belief_sub);
    // Node first (its drop signals the still existing spinner), then the
    // executor with the spinner's endpoints, then the participant.
    drop(node);
    drop(executor);
    drop(context);
    result
}
