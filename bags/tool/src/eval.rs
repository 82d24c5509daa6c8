//! Bag playback evaluation (`lkmrl-bag eval`): the recorded observations
//! go, offline and without DDS, through the same decision code the nodes
//! run (lkmrl-agent's belief filter, policy network and COLA adapter), and
//! the result is compared with what was recorded:
//!
//! - decisions (action counts) and agreement with the recorded commands
//!   (same action; total-variation distance of the action probabilities);
//! - the belief over time against the true pedestrian model reported in
//!   `episode_status` (accuracy of the most likely hypothesis, probability
//!   of the truth), for the replayed and for the recorded belief;
//! - safety margins from the observation values and the scenario geometry:
//!   minimum car–pedestrian clearance and minimum time to collision;
//! - COLA updates applied (replayed, and recorded in the commands).
//!
//! Output: `report.md`, `summary.json` and PNG plots in the output folder.

mod plots;
mod report;

pub use report::{EpisodeEval, EvalReport};

use crate::topics::topic_name;
use anyhow::{bail, Context as _, Result};
use lkmrl_agent::{load_model, ModelPaths};
use lkmrl_bags::BagReader;
use lkmrl_msgs::{ControlCommand, EpisodeStatus, Observation, PedestrianBelief, RosMessage};
use lkmrl_nodes::config::{
    known_pedestrian_models, BasePolicy, InferenceParams, PolicyParams, LEVEL1, POLICY_NODE,
};
use lkmrl_nodes::inference_core::{self, InferenceCore};
use lkmrl_nodes::params::{self, ParamSources};
use lkmrl_nodes::policy_core::{self, PolicyCore};
use lkmrl_nodes::ros::LkTopic;
use lkmrl_sim::{Action, ScenarioConfig};
use report::{markdown, StepTrace};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Decodes a known lkmrl_msgs payload into JSON (`None` for other types).
pub fn decode_to_json(type_name: &str, data: &[u8]) -> Option<Result<serde_json::Value>> {
    fn go<T: RosMessage>(data: &[u8]) -> Result<serde_json::Value> {
        let m: T = lkmrl_msgs::from_cdr(data)?;
        Ok(serde_json::to_value(&m)?)
    }
    match lkmrl_bags::types::normalize_type_name(type_name).as_str() {
        t if t == Observation::ROS_TYPE => Some(go::<Observation>(data)),
        t if t == PedestrianBelief::ROS_TYPE => Some(go::<PedestrianBelief>(data)),
        t if t == ControlCommand::ROS_TYPE => Some(go::<ControlCommand>(data)),
        t if t == EpisodeStatus::ROS_TYPE => Some(go::<EpisodeStatus>(data)),
        _ => None,
    }
}

/// Options of `lkmrl-bag eval`. The replay runs the policy node's own core
/// built from the policy node's parameters: the defaults, then
/// `--params-file`, then the shortcuts below, then `-p`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct EvalCliOptions {
    /// Policy node parameter file(s) (`policy: ros__parameters: ...`, e.g.
    /// config/nodes.yaml); repeatable.
    #[arg(long = "params-file", value_name = "PATH")]
    pub params_files: Vec<PathBuf>,
    /// Policy node parameter override `NAME:=VALUE`; repeatable, applied last.
    #[arg(short = 'p', long = "param", value_name = "NAME:=VALUE")]
    pub params: Vec<String>,
    /// Car policy model (stem or file) to evaluate, or `rule` for the rule
    /// car (`base_policy_model` / `base_policy`; default models/level1_car).
    #[arg(long)]
    pub policy: Option<String>,
    /// Level-1 pedestrian model for the "level1" hypothesis; when the file
    /// does not exist the belief covers the level-0 types only (warned).
    #[arg(long, default_value = "models/level1_pedestrian")]
    pub pedestrian_model: PathBuf,
    /// COLA gradient buffer (`cola.gradient_buffer`).
    #[arg(long)]
    pub cola_buffer: Option<PathBuf>,
    /// Evaluate the base policy without COLA adaptation (`cola.enabled:=false`).
    #[arg(long)]
    pub no_cola: bool,
    /// COLA step size α (`cola.alpha`; a finite number).
    #[arg(long, value_parser = crate::args::finite, allow_negative_numbers = true)]
    pub cola_alpha: Option<f64>,
    /// COLA draws D per update (`cola.draws`; 1 to 10^6).
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=crate::args::MAX_COLA_DRAWS))]
    pub cola_draws: Option<u64>,
    /// Seed of the action sampling and the COLA draws (`seed`, `cola.seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Replay without the safety shield (`safety.enabled:=false`; for
    /// comparisons only).
    #[arg(long)]
    pub no_shield: bool,
    /// Feed COLA the true type from episode_status (oracle mode) instead of the inferred belief.
    #[arg(long)]
    pub oracle: bool,
    /// Belief fed to the policy: `replayed` (the inference node's core on
    /// the recorded observations: evaluates inference + policy) or
    /// `recorded` (the recorded pedestrian_belief messages, in the order the
    /// policy node received them: reproduces the recorded commands).
    #[arg(long, value_enum, default_value_t = BeliefSource::Replayed)]
    pub belief_source: BeliefSource,
    /// Scenario YAML of the recording (default: the SPEC scenario).
    #[arg(long)]
    pub scenario: Option<PathBuf>,
    /// Output folder (default: <bag>_eval next to the bag).
    #[arg(short, long)]
    pub output: Option<PathBuf>,
    /// Draw per-episode plots for at most this many episodes.
    #[arg(long, default_value_t = 20)]
    pub max_plots: usize,
}

/// Which belief drives the policy during the replay.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BeliefSource {
    #[default]
    Replayed,
    Recorded,
}

/// Geometry needed for the safety margins.
#[derive(Debug, Clone)]
struct Geometry {
    scenario: ScenarioConfig,
    destination_x: f32,
    goal_y: f32,
    crossing_x: f32,
    lane_center_y: f32,
    half_length: f32,
    half_width: f32,
    radius: f32,
}

impl Geometry {
    fn new(cfg: &ScenarioConfig) -> Self {
        Geometry {
            scenario: cfg.clone(),
            destination_x: cfg.car.destination_x,
            goal_y: cfg.pedestrian.goal_y,
            crossing_x: cfg.pedestrian.crossing_x,
            lane_center_y: cfg.car.lane_center_y,
            half_length: 0.5 * cfg.car.length,
            half_width: 0.5 * cfg.car.width,
            radius: cfg.pedestrian.radius,
        }
    }

    /// Clearance (m) between the pedestrian disk and the car rectangle, as
    /// the simulator computes it, from `d_c` and `d_p`.
    fn clearance(&self, v: &[f32; 12]) -> f32 {
        lkmrl_sim::clearance(
            &self.scenario,
            self.destination_x - v[0],
            self.goal_y - v[1],
        )
    }

    /// Time to collision (s) at constant speeds: when the car's passage of
    /// the crossing line overlaps the pedestrian's presence in the car's
    /// corridor, the time until the conflict starts; `None` otherwise.
    fn ttc(&self, v: &[f32; 12]) -> Option<f32> {
        let car_x = self.destination_x - v[0];
        let ped_y = self.goal_y - v[1];
        let (vc, vp) = (v[2].max(0.0), v[3]);
        // Car: front reaches the disk, back leaves it.
        let front_gap = self.crossing_x - self.radius - (car_x + self.half_length);
        let back_gap = self.crossing_x + self.radius - (car_x - self.half_length);
        if back_gap < 0.0 {
            return None; // already past
        }
        let (c_in, c_out) = if front_gap <= 0.0 {
            (
                0.0,
                if vc > 0.0 {
                    back_gap / vc
                } else {
                    f32::INFINITY
                },
            )
        } else if vc > 0.0 {
            (front_gap / vc, back_gap / vc)
        } else {
            return None;
        };
        // Pedestrian: inside the corridor [lo, hi].
        let lo = self.lane_center_y - self.half_width - self.radius;
        let hi = self.lane_center_y + self.half_width + self.radius;
        let (p_in, p_out) = if ped_y >= lo && ped_y <= hi {
            let out = if vp > 0.0 {
                (hi - ped_y) / vp
            } else if vp < 0.0 {
                (ped_y - lo) / -vp
            } else {
                f32::INFINITY
            };
            (0.0, out)
        } else if ped_y < lo && vp > 0.0 {
            ((lo - ped_y) / vp, (hi - ped_y) / vp)
        } else if ped_y > hi && vp < 0.0 {
            ((ped_y - hi) / -vp, (ped_y - lo) / -vp)
        } else {
            return None;
        };
        let start = c_in.max(p_in);
        (start <= c_out.min(p_out)).then_some(start)
    }
}

/// The node cores the replay runs.
struct Replay {
    policy: PolicyCore,
    inference: InferenceCore,
    /// The policy model's name (`rule_car` for the rule car).
    name: String,
    shield: bool,
}

/// The parameters of the replayed policy and inference nodes.
fn node_params(o: &EvalCliOptions) -> Result<(PolicyParams, InferenceParams)> {
    let mut overrides = Vec::new();
    let mut set = |name: &str, value: String| overrides.push(format!("{name}:={value}"));
    match o.policy.as_deref() {
        Some("rule") => set("base_policy", "rule".into()),
        Some(model) => set("base_policy_model", yaml_string(model)),
        None => {}
    }
    if let Some(b) = &o.cola_buffer {
        set(
            "cola.gradient_buffer",
            yaml_string(&b.display().to_string()),
        );
    }
    if o.no_cola {
        set("cola.enabled", "false".into());
    }
    if let Some(a) = o.cola_alpha {
        set("cola.alpha", a.to_string());
    }
    if let Some(d) = o.cola_draws {
        set("cola.draws", d.to_string());
    }
    if let Some(seed) = o.seed {
        set("seed", seed.to_string());
        set("cola.seed", seed.to_string());
    }
    if o.no_shield {
        set("safety.enabled", "false".into());
    }
    let scenario_file = o
        .scenario
        .as_ref()
        .map(|p| p.display().to_string())
        .unwrap_or_default();
    set("scenario_file", yaml_string(&scenario_file));
    // Without the level-1 pedestrian model, both nodes drop that hypothesis.
    let ped = o.pedestrian_model.display().to_string();
    let level1 = ModelPaths::resolve(&o.pedestrian_model).weights.is_file()
        && ModelPaths::resolve(&o.pedestrian_model).sidecar.is_file();
    let hypotheses: Vec<String> = known_pedestrian_models()
        .into_iter()
        .filter(|h| level1 || *h != LEVEL1)
        .map(String::from)
        .collect();
    if !level1 {
        tracing::warn!(
            "level-1 pedestrian model {ped} not found: the belief covers the level-0 types only"
        );
        set("hypotheses", format!("[{}]", hypotheses.join(", ")));
    }
    overrides.extend(o.params.iter().cloned());
    let sources = ParamSources {
        files: o.params_files.clone(),
        overrides,
    };
    let policy = params::load::<PolicyParams>(&format!("/lkmrl/{POLICY_NODE}"), &sources)?.params;
    let inference = InferenceParams {
        hypotheses: policy.hypotheses.clone(),
        level1_pedestrian_model: ped,
        scenario_file: policy.scenario_file.clone(),
        ..InferenceParams::default()
    };
    Ok((policy, inference))
}

/// A string as a YAML scalar for a `-p` override.
fn yaml_string(s: &str) -> String {
    serde_json::to_string(s).expect("strings serialise")
}

fn build_replay(o: &EvalCliOptions) -> Result<Replay> {
    let (p, i) = node_params(o)?;
    let name = match p.base_policy {
        BasePolicy::Rule => "rule_car".to_string(),
        BasePolicy::Network => {
            let paths = ModelPaths::resolve(&p.base_policy_model);
            for f in [&paths.weights, &paths.sidecar] {
                if !f.is_file() {
                    bail!(
                        "policy model file {} does not exist (--policy {}; the trainer writes models/*)",
                        f.display(),
                        p.base_policy_model
                    );
                }
            }
            load_model(&p.base_policy_model)
                .with_context(|| format!("cannot load policy {}", p.base_policy_model))?
                .1
                .name
        }
    };
    Ok(Replay {
        policy: policy_core::build(&p)?,
        inference: inference_core::build(&i)?,
        name,
        shield: p.safety.enabled,
    })
}

#[derive(Default)]
struct EpisodeData {
    /// Log time of the episode's first observation: reports list episodes
    /// in recording order whatever the file's chunk order.
    first_seen: Option<u64>,
    observations: BTreeMap<u32, (u64, Observation)>,
    commands: BTreeMap<u32, (u64, ControlCommand)>,
    beliefs: BTreeMap<u32, PedestrianBelief>,
    last_status: Option<EpisodeStatus>,
}

/// The recorded streams, by episode in recording order, and every recorded
/// belief in arrival order.
struct Recording {
    episodes: Vec<(u32, EpisodeData)>,
    beliefs: Vec<(u64, PedestrianBelief)>,
    /// Log time the replay's clock starts at (the first message).
    origin: u64,
    /// Messages read (of the four lkmrl topics).
    messages: u64,
}

fn read_recording(bag_path: &Path) -> Result<Recording> {
    let bag = BagReader::open(bag_path)?;
    let [t_obs, t_cmd, t_bel, t_sta] = [
        LkTopic::Observation,
        LkTopic::ControlCommand,
        LkTopic::PedestrianBelief,
        LkTopic::EpisodeStatus,
    ]
    .map(topic_name);
    if bag.connection(&t_obs).is_none() {
        bail!(
            "{}: no {t_obs} topic to evaluate (topics: {})",
            bag_path.display(),
            bag.connections()
                .iter()
                .map(|c| c.topic.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let mut episodes: BTreeMap<u32, EpisodeData> = BTreeMap::new();
    let mut beliefs = Vec::new();
    let mut origin = u64::MAX;
    let topics: Vec<String> = [&t_obs, &t_cmd, &t_bel, &t_sta]
        .into_iter()
        .filter(|t| bag.connection(t).is_some())
        .cloned()
        .collect();
    let mut index = 0u64;
    bag.for_each_message::<anyhow::Error, _>(Some(&topics), |m| {
        index += 1;
        origin = origin.min(m.log_time);
        let topic = m.connection.topic.as_str();
        if topic == t_obs {
            let obs: Observation = bag.decode(m.connection, m.data, index)?;
            let e = episodes.entry(obs.episode_id).or_default();
            e.first_seen = Some(e.first_seen.map_or(m.log_time, |t| t.min(m.log_time)));
            e.observations.insert(obs.step, (m.log_time, obs));
        } else if topic == t_cmd {
            let c: ControlCommand = bag.decode(m.connection, m.data, index)?;
            episodes
                .entry(c.episode_id)
                .or_default()
                .commands
                .insert(c.step, (m.log_time, c));
        } else if topic == t_bel {
            let b: PedestrianBelief = bag.decode(m.connection, m.data, index)?;
            beliefs.push((m.log_time, b.clone()));
            episodes
                .entry(b.episode_id)
                .or_default()
                .beliefs
                .insert(b.step, b);
        } else if topic == t_sta {
            let s: EpisodeStatus = bag.decode(m.connection, m.data, index)?;
            let e = episodes.entry(s.episode_id).or_default();
            if e.last_status.as_ref().is_none_or(|p| p.step <= s.step) {
                e.last_status = Some(s);
            }
        }
        Ok(())
    })?;
    let mut ordered: Vec<(u32, EpisodeData)> = episodes
        .into_iter()
        .filter(|(_, e)| !e.observations.is_empty())
        .collect();
    ordered.sort_by_key(|(id, e)| (e.first_seen, *id));
    // Files may store chunks out of order; arrival order is log-time order.
    beliefs.sort_by_key(|(t, _)| *t);
    Ok(Recording {
        episodes: ordered,
        beliefs,
        origin: if origin == u64::MAX { 0 } else { origin },
        messages: index,
    })
}

/// The commands the policy node would have published for the bag's
/// observations with these options, in replay order (`decision_latency_us`
/// is 0: a replay has no wall-clock latency). This is what `eval` compares
/// with the recorded commands.
pub fn replay_commands(bag_path: &Path, o: &EvalCliOptions) -> Result<Vec<ControlCommand>> {
    let rec = read_recording(bag_path)?;
    let mut replay = build_replay(o)?;
    let geometry = Geometry::new(&load_scenario(o)?);
    let mut feed = BeliefFeed::default();
    let mut out = Vec::new();
    for (id, ep) in &rec.episodes {
        let (_, _, commands) =
            evaluate_episode(*id, ep, &rec, &mut feed, &mut replay, &geometry, o)?;
        out.extend(commands);
    }
    Ok(out)
}

fn load_scenario(o: &EvalCliOptions) -> Result<ScenarioConfig> {
    Ok(match &o.scenario {
        Some(p) => ScenarioConfig::from_file(p)?,
        None => ScenarioConfig::default(),
    })
}

/// Runs the evaluation and writes the report.
pub fn run_cli(bag_path: &Path, o: &EvalCliOptions) -> Result<EvalReport> {
    let scenario = load_scenario(o)?;
    let rec = read_recording(bag_path)?;
    let mut replay = build_replay(o)?;
    let geometry = Geometry::new(&scenario);
    let hypotheses = replay.policy.hypotheses().to_vec();

    let out_dir = match &o.output {
        Some(p) => p.clone(),
        None => {
            let name = bag_path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "bag".into());
            bag_path.with_file_name(format!("{name}_eval"))
        }
    };
    std::fs::create_dir_all(&out_dir)
        .with_context(|| format!("cannot create {}", out_dir.display()))?;

    let pb = indicatif::ProgressBar::new(rec.episodes.len() as u64);
    let mut results = Vec::new();
    let mut traces: Vec<(u32, Vec<StepTrace>, Option<usize>)> = Vec::new();
    let mut observations = 0usize;
    let mut feed = BeliefFeed::default();
    for (id, ep) in &rec.episodes {
        let (ev, trace, _) = evaluate_episode(*id, ep, &rec, &mut feed, &mut replay, &geometry, o)?;
        let truth = ev
            .true_model
            .as_ref()
            .and_then(|m| hypotheses.iter().position(|h| h == m));
        observations += ev.steps;
        results.push(ev);
        traces.push((*id, trace, truth));
        pb.inc(1);
    }
    pb.finish_and_clear();

    let mut plots = Vec::new();
    for (id, trace, truth) in traces.iter().take(o.max_plots) {
        let p = out_dir.join(format!("episode_{id:04}_belief.png"));
        plots::belief_plot(&p, *id, trace, &hypotheses, *truth)?;
        plots.push(p);
        let p = out_dir.join(format!("episode_{id:04}_safety.png"));
        plots::safety_plot(&p, *id, trace)?;
        plots.push(p);
    }
    if !results.is_empty() {
        let p = out_dir.join("agreement.png");
        plots::summary_plot(&p, &results)?;
        plots.push(p);
    }

    let weighted = |get: &dyn Fn(&EpisodeEval) -> Option<(f64, f64)>| -> Option<f64> {
        let (num, den) = results
            .iter()
            .filter_map(get)
            .fold((0.0, 0.0), |a, (v, w)| (a.0 + v * w, a.1 + w));
        (den > 0.0).then(|| num / den)
    };
    let report = EvalReport {
        bag: bag_path.to_path_buf(),
        output: out_dir.clone(),
        policy: replay.name.clone(),
        cola: replay.policy.cola_enabled(),
        shield: replay.shield,
        belief_source: if o.oracle {
            "oracle (true type from episode_status)".into()
        } else {
            match o.belief_source {
                BeliefSource::Replayed => "replayed (the inference node's core)".into(),
                BeliefSource::Recorded => {
                    "recorded (pedestrian_belief as the policy node received it)".into()
                }
            }
        },
        hypotheses: hypotheses.clone(),
        observations,
        messages: rec.messages,
        overall_agreement: weighted(&|e| e.agreement.map(|a| (a, e.commands_compared as f64))),
        overall_belief_accuracy: weighted(&|e| e.belief_accuracy.map(|a| (a, e.steps as f64))),
        min_clearance_m: results.iter().map(|e| e.min_clearance_m).reduce(f64::min),
        min_ttc_s: results.iter().filter_map(|e| e.min_ttc_s).reduce(f64::min),
        episodes: results,
        plots,
    };
    std::fs::write(out_dir.join("report.md"), markdown(&report))
        .with_context(|| format!("cannot write {}", out_dir.join("report.md").display()))?;
    std::fs::write(
        out_dir.join("summary.json"),
        serde_json::to_string_pretty(&report)? + "\n",
    )?;
    Ok(report)
}

/// A recorded belief's probabilities in `hypotheses` order (0 for missing ones).
fn reorder(b: &PedestrianBelief, hypotheses: &[String]) -> Vec<f32> {
    hypotheses
        .iter()
        .map(|h| {
            b.hypotheses
                .iter()
                .position(|x| x == h)
                .and_then(|i| b.probabilities.get(i).copied())
                .unwrap_or(0.0)
        })
        .collect()
}

fn argmax(p: &[f32]) -> usize {
    (1..p.len()).fold(0, |b, i| if p[i] > p[b] { i } else { b })
}

/// Position in the recording's belief list up to which beliefs were fed.
#[derive(Default)]
struct BeliefFeed {
    next: usize,
}

/// The belief message of the oracle: the true model, one-hot.
fn oracle_belief(obs: &Observation, hypotheses: &[String], truth: usize) -> PedestrianBelief {
    let mut probabilities = vec![0.0; hypotheses.len()];
    probabilities[truth] = 1.0;
    PedestrianBelief {
        header: obs.header.clone(),
        episode_id: obs.episode_id,
        step: obs.step,
        hypotheses: hypotheses.to_vec(),
        probabilities,
        most_likely: hypotheses[truth].clone(),
        oracle: true,
        ..PedestrianBelief::default()
    }
}

fn evaluate_episode(
    id: u32,
    ep: &EpisodeData,
    rec: &Recording,
    feed: &mut BeliefFeed,
    r: &mut Replay,
    g: &Geometry,
    o: &EvalCliOptions,
) -> Result<(EpisodeEval, Vec<StepTrace>, Vec<ControlCommand>)> {
    let hypotheses = r.policy.hypotheses().to_vec();
    let true_model = ep.last_status.as_ref().map(|s| s.pedestrian_model.clone());
    let truth = true_model
        .as_ref()
        .and_then(|m| hypotheses.iter().position(|h| h == m));
    let clock = |t: u64| Duration::from_nanos(t.saturating_sub(rec.origin));
    let mut trace = Vec::with_capacity(ep.observations.len());
    let mut commands = Vec::with_capacity(ep.observations.len());
    let mut decisions = [0u32; 3];
    let mut recorded = [0u32; 3];
    let (mut compared, mut agree, mut tv_sum) = (0u32, 0u32, 0.0f64);
    let (mut correct, mut rec_correct, mut rec_n) = (0usize, 0usize, 0usize);
    let (mut overrides, mut shield_overrides, mut recorded_overrides) = (0u32, 0u32, 0u32);
    let mut assumption_violations = 0u32;
    let mut min_clear = f64::INFINITY;
    let mut min_ttc: Option<f64> = None;
    // Steps in step order; log times (read from the file) need not follow.
    let t0 = ep.observations.values().map(|(t, _)| *t).min().unwrap_or(0);
    let t_last = ep.observations.values().map(|(t, _)| *t).max().unwrap_or(0);
    for (&step, (t, obs)) in &ep.observations {
        let v = obs.values();
        let rec_cmd = ep.commands.get(&step);
        // The inference node's belief on this observation (for accuracy,
        // and as the policy's belief when replayed).
        // Steps come sorted and unique here, so every one gets a belief.
        let Some(belief) = r.inference.on_observation(obs).0 else {
            continue;
        };
        let replayed_belief = reorder(&belief, &hypotheses);
        if o.oracle && truth.is_some() {
            let b = oracle_belief(obs, &hypotheses, truth.unwrap_or(0));
            r.policy.on_belief(&b, clock(*t))?;
        } else {
            match o.belief_source {
                BeliefSource::Replayed => r.policy.on_belief(&belief, clock(*t))?,
                BeliefSource::Recorded => {
                    // Everything the policy node had received when it
                    // answered (its command's log time), in arrival order.
                    let answered = rec_cmd.map_or(*t, |(tc, _)| *tc);
                    while let Some((tb, b)) = rec.beliefs.get(feed.next) {
                        if *tb > answered {
                            break;
                        }
                        // A malformed recorded belief is refused as the node did.
                        let _ = r.policy.on_belief(b, clock(*tb));
                        feed.next += 1;
                    }
                }
            }
        }
        let d = r.policy.decide(obs, clock(*t));
        let cmd = d.to_command(obs);
        let action = d.action();
        decisions[action.index()] += 1;
        if d.safety_override() {
            overrides += 1;
        }
        if d.decision.override_reason.is_some_and(|r| r.is_shield()) {
            shield_overrides += 1;
        }
        if d.decision
            .override_reason
            .is_some_and(|r| r.is_assumption_violation())
        {
            assumption_violations += 1;
        }
        if let Some((_, c)) = rec_cmd {
            compared += 1;
            if let Some(ra) = Action::from_code(c.action) {
                recorded[ra.index()] += 1;
                if ra == action {
                    agree += 1;
                }
            }
            if c.safety_override {
                recorded_overrides += 1;
            }
            let tv: f32 = (0..3)
                .map(|i| (cmd.action_probabilities[i] - c.action_probabilities[i]).abs())
                .sum::<f32>()
                * 0.5;
            tv_sum += tv as f64;
        }
        if let Some(tr) = truth {
            if argmax(&replayed_belief) == tr {
                correct += 1;
            }
        }
        let rec_belief = ep.beliefs.get(&step).map(|b| reorder(b, &hypotheses));
        if let (Some(tr), Some(b)) = (truth, ep.beliefs.get(&step)) {
            rec_n += 1;
            if b.most_likely == hypotheses[tr] {
                rec_correct += 1;
            }
        }
        let clearance = g.clearance(&v);
        let ttc = g.ttc(&v);
        min_clear = min_clear.min(clearance as f64);
        if let Some(x) = ttc {
            min_ttc = Some(min_ttc.map_or(x as f64, |m: f64| m.min(x as f64)));
        }
        trace.push(StepTrace {
            t: (*t - t0) as f64 / 1e9,
            belief: replayed_belief,
            recorded_belief: rec_belief,
            action: action.code(),
            recorded_action: rec_cmd.map(|(_, c)| c.action),
            clearance,
            ttc,
            speed: v[2],
        });
        commands.push(cmd);
    }
    let steps = ep.observations.len();
    let status = ep.last_status.as_ref();
    let outcome = match status.map(|s| s.outcome) {
        Some(EpisodeStatus::COLLISION) => "collision",
        Some(EpisodeStatus::ARRIVED) => "arrived",
        Some(EpisodeStatus::TIMEOUT) => "timeout",
        Some(_) | None => "running",
    };
    let final_true = truth.and_then(|t| trace.last().map(|s| s.belief[t] as f64));
    Ok((
        EpisodeEval {
            episode_id: id,
            steps,
            outcome: outcome.to_string(),
            true_model,
            decisions,
            recorded_decisions: recorded,
            commands_compared: compared,
            agreement: (compared > 0).then(|| agree as f64 / compared as f64),
            mean_probability_tv: (compared > 0).then(|| tv_sum / compared as f64),
            safety_overrides_recorded: recorded_overrides,
            shield_overrides,
            safety_overrides: overrides,
            assumption_violations,
            belief_accuracy: truth.map(|_| correct as f64 / steps.max(1) as f64),
            final_true_probability: final_true,
            recorded_belief_accuracy: (rec_n > 0).then(|| rec_correct as f64 / rec_n as f64),
            min_clearance_m: min_clear,
            min_ttc_s: min_ttc,
            cola_updates: commands.last().map_or(0, |c| c.cola_updates as u64),
            recorded_cola_updates: ep.commands.values().last().map(|(_, c)| c.cola_updates),
            recorded_min_distance_m: ep.last_status.as_ref().map(|s| s.min_distance as f64),
            duration_s: (t_last - t0) as f64 / 1e9,
        },
        trace,
        commands,
    ))
}
