//! Bag playback evaluation (`lkmrl-bag eval`): the recorded observations
//! and scenes go, offline and without DDS, through the same decision code
//! the nodes run (the inference and policy nodes' cores: lkmrl-agent's
//! belief filters, one per pedestrian track of a scene, the policy network,
//! COLA and the safety shield), and the result is compared with what was
//! recorded:
//!
//! - decisions (action counts) and agreement with the recorded commands
//!   (same action; total-variation distance of the action probabilities);
//! - the belief over time against the true pedestrian model reported in
//!   `episode_status` (accuracy of the most likely hypothesis, probability
//!   of the truth), for the replayed and for the recorded belief; in a
//!   scene, each seen track's belief against its pedestrian's model;
//! - safety margins from the observation values and the scenario geometry:
//!   minimum car–pedestrian clearance and minimum time to collision (in a
//!   scene: the clearance to the nearest pedestrian, seen or not);
//! - COLA updates applied (replayed, and recorded in the commands).
//!
//! A bag of a vehicle's own messages (odometry and an object list, no lkmrl
//! topics) is a drive: the vehicle bridge's core builds the scenes first
//! ([`drive`]), and the replayed commands are compared with the vehicle
//! commands recorded.
//!
//! Output: `report.md`, `summary.json` and PNG plots in the output folder.

mod drive;
mod plots;
mod report;

pub use drive::DriveEval;
pub use report::{EpisodeEval, EvalReport};

use crate::topics::topic_name;
use anyhow::{bail, Context as _, Result};
use lkmrl_agent::ModelPaths;
use lkmrl_bags::BagReader;
use lkmrl_msgs::{
    ControlCommand, EpisodeStatus, Observation, PedestrianBelief, PedestrianBeliefArray,
    RosMessage, Scene as SceneMsg, TrackBelief,
};
use lkmrl_nodes::bridge_core::{BridgeParams, BRIDGE_NODE};
use lkmrl_nodes::config::{
    known_pedestrian_models, BasePolicy, InferenceParams, PolicyParams, LEVEL1, POLICY_NODE,
};
use lkmrl_nodes::inference_core::{self, InferenceCore};
use lkmrl_nodes::params::{self, ParamSources};
use lkmrl_nodes::policy_core::{self, Answer, BeliefInput, PolicyCore, PolicyDecision, Source};
use lkmrl_nodes::ros::LkTopic;
use lkmrl_sim::obs;
use lkmrl_sim::{Action, Envelope, Observation as SimObservation, ScenarioConfig};
use lkmrl_stats::Proportion;
use report::{markdown, StepTrace};
use serde::Serialize;
use std::collections::{BTreeMap, BTreeSet};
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
        t if t == SceneMsg::ROS_TYPE => Some(go::<SceneMsg>(data)),
        t if t == PedestrianBeliefArray::ROS_TYPE => Some(go::<PedestrianBeliefArray>(data)),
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
    /// Vehicle bridge parameter override `NAME:=VALUE` for a drive bag
    /// (odometry and objects; the bridge's section of `--params-file` first);
    /// repeatable.
    #[arg(long = "bridge-param", value_name = "NAME:=VALUE")]
    pub bridge_params: Vec<String>,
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

/// The scenario geometry of the safety margins: positions and speeds from
/// an observation ([`Envelope::state`], the sim's `obs::*` indices), the
/// conflict zone and the lane band of the braking envelope without margin
/// (where the car body, grown by the pedestrian's radius, covers the
/// crossing line; where the pedestrian's disk reaches the car's lane).
#[derive(Debug, Clone)]
struct Geometry {
    scenario: ScenarioConfig,
    envelope: Envelope,
}

impl Geometry {
    fn new(cfg: &ScenarioConfig) -> Self {
        Geometry {
            scenario: cfg.clone(),
            envelope: Envelope::new(cfg, 0.0),
        }
    }

    /// Clearance (m) between the pedestrian disk and the car rectangle, as
    /// the simulator computes it.
    fn clearance(&self, v: &SimObservation) -> f32 {
        let s = self.envelope.state(v);
        lkmrl_sim::clearance(&self.scenario, s.car_x, s.ped_y)
    }

    /// Clearance, time to collision and car speed of a step: from the
    /// observation (the paper's one pedestrian), or from the scene (the
    /// nearest pedestrian, seen or not; no time to collision).
    fn margins(&self, input: &Input<'_>) -> (f32, Option<f32>, f32) {
        match input {
            Input::Observation(o) => {
                let v = o.values();
                (self.clearance(&v), self.ttc(&v), v[obs::CAR_SPEED])
            }
            Input::Scene(s) => {
                let clearance = s
                    .pedestrians
                    .iter()
                    .map(|p| lkmrl_sim::clearance_at(&self.scenario, s.car_x, p.x, p.y, p.radius))
                    .fold(f32::INFINITY, f32::min);
                (clearance, None, s.car_speed)
            }
        }
    }

    /// Time to collision (s) at constant speeds: when the car's passage
    /// through the conflict zone overlaps the pedestrian's presence in the
    /// lane band, the time until both are in; `None` otherwise.
    fn ttc(&self, v: &SimObservation) -> Option<f32> {
        let s = self.envelope.state(v);
        let (zone_lo, zone_hi) = self.envelope.zone();
        let (band_lo, band_hi) = self.envelope.band();
        let (vc, vp) = (s.car_speed.max(0.0), s.ped_speed);
        if s.car_x > zone_hi {
            return None; // already past
        }
        let (c_in, c_out) = if s.car_x >= zone_lo {
            (
                0.0,
                if vc > 0.0 {
                    (zone_hi - s.car_x) / vc
                } else {
                    f32::INFINITY
                },
            )
        } else if vc > 0.0 {
            ((zone_lo - s.car_x) / vc, (zone_hi - s.car_x) / vc)
        } else {
            return None;
        };
        let y = s.ped_y;
        let (p_in, p_out) = if (band_lo..=band_hi).contains(&y) {
            let out = if vp > 0.0 {
                (band_hi - y) / vp
            } else if vp < 0.0 {
                (y - band_lo) / -vp
            } else {
                f32::INFINITY
            };
            (0.0, out)
        } else if y < band_lo && vp > 0.0 {
            ((band_lo - y) / vp, (band_hi - y) / vp)
        } else if y > band_hi && vp < 0.0 {
            ((y - band_hi) / -vp, (y - band_lo) / -vp)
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
        test_speed_kmh: policy.test_speed_kmh,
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
        BasePolicy::Autoware => "autoware_style_car".to_string(),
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
            model_name(&paths.sidecar)?
        }
    };
    Ok(Replay {
        // The policy core loads (and checks) the model: the one load.
        policy: policy_core::build(&p)?,
        inference: inference_core::build(&i)?,
        name,
        shield: p.safety.enabled,
    })
}

/// The model name in a sidecar (its `name`), without loading the model.
fn model_name(sidecar: &Path) -> Result<String> {
    #[derive(serde::Deserialize)]
    struct Named {
        name: String,
    }
    let text = std::fs::read_to_string(sidecar)
        .with_context(|| format!("cannot read {}", sidecar.display()))?;
    let named: Named = serde_json::from_str(&text)
        .with_context(|| format!("cannot read the model name in {}", sidecar.display()))?;
    Ok(named.name)
}

#[derive(Default)]
struct EpisodeData {
    /// Log time of the episode's first observation or scene: reports list
    /// episodes in recording order whatever the file's chunk order.
    first_seen: Option<u64>,
    observations: BTreeMap<u32, (u64, Observation)>,
    scenes: BTreeMap<u32, (u64, SceneMsg)>,
    commands: BTreeMap<u32, (u64, ControlCommand)>,
    beliefs: BTreeMap<u32, PedestrianBelief>,
    last_status: Option<EpisodeStatus>,
}

impl EpisodeData {
    fn seen_at(&mut self, t: u64) {
        self.first_seen = Some(self.first_seen.map_or(t, |f| f.min(t)));
    }

    /// Every step with an input (observation or scene), in step order.
    fn steps(&self) -> BTreeSet<u32> {
        self.observations
            .keys()
            .chain(self.scenes.keys())
            .copied()
            .collect()
    }

    /// Log times of the inputs.
    fn input_times(&self) -> impl Iterator<Item = u64> + '_ {
        let obs = self.observations.values().map(|(t, _)| *t);
        obs.chain(self.scenes.values().map(|(t, _)| *t))
    }
}

/// The recorded streams, by episode in recording order, and every recorded
/// belief (single and per track) in arrival order.
struct Recording {
    episodes: Vec<(u32, EpisodeData)>,
    beliefs: Vec<(u64, PedestrianBelief)>,
    track_beliefs: Vec<(u64, PedestrianBeliefArray)>,
    /// Log time the replay's clock starts at (the first message).
    origin: u64,
    /// Messages read (of the six lkmrl topics).
    messages: u64,
}

fn read_recording(bag: &BagReader) -> Result<Recording> {
    let [t_obs, t_cmd, t_bel, t_sta, t_scene, t_beliefs] = [
        LkTopic::Observation,
        LkTopic::ControlCommand,
        LkTopic::PedestrianBelief,
        LkTopic::EpisodeStatus,
        LkTopic::Scene,
        LkTopic::PedestrianBeliefs,
    ]
    .map(topic_name);
    let mut episodes: BTreeMap<u32, EpisodeData> = BTreeMap::new();
    let mut beliefs = Vec::new();
    let mut track_beliefs = Vec::new();
    let mut origin = u64::MAX;
    let topics: Vec<String> = [&t_obs, &t_cmd, &t_bel, &t_sta, &t_scene, &t_beliefs]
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
            e.seen_at(m.log_time);
            e.observations.insert(obs.step, (m.log_time, obs));
        } else if topic == t_scene {
            let scene: SceneMsg = bag.decode(m.connection, m.data, index)?;
            let e = episodes.entry(scene.episode_id).or_default();
            e.seen_at(m.log_time);
            e.scenes.insert(scene.step, (m.log_time, scene));
        } else if topic == t_beliefs {
            let b: PedestrianBeliefArray = bag.decode(m.connection, m.data, index)?;
            track_beliefs.push((m.log_time, b));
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
        .filter(|(_, e)| !e.observations.is_empty() || !e.scenes.is_empty())
        .collect();
    ordered.sort_by_key(|(id, e)| (e.first_seen, *id));
    // Files may store chunks out of order; arrival order is log-time order.
    beliefs.sort_by_key(|(t, _)| *t);
    track_beliefs.sort_by_key(|(t, _)| *t);
    Ok(Recording {
        episodes: ordered,
        beliefs,
        track_beliefs,
        origin: if origin == u64::MAX { 0 } else { origin },
        messages: index,
    })
}

/// What a bag holds to evaluate: the suite's own topics, or a vehicle drive.
enum Bag {
    Suite(Recording),
    // Boxed: a reader is several times a recording's few vectors.
    Drive(Box<(BagReader, drive::DriveTopics, BridgeParams)>),
}

fn open_bag(bag_path: &Path, o: &EvalCliOptions) -> Result<Bag> {
    let bag = BagReader::open(bag_path)?;
    let [t_obs, t_scene] = [LkTopic::Observation, LkTopic::Scene].map(topic_name);
    if bag.connection(&t_obs).is_some() || bag.connection(&t_scene).is_some() {
        return Ok(Bag::Suite(read_recording(&bag)?));
    }
    let bridge = bridge_params(o)?;
    match drive::DriveTopics::find(&bag, &bridge)? {
        Some(topics) => Ok(Bag::Drive(Box::new((bag, topics, bridge)))),
        None => bail!(
            "{}: nothing to evaluate: no {t_obs} or {t_scene} topic, and no vehicle drive \
             (a nav_msgs/msg/Odometry topic and a PredictedObjects or Detection3DArray topic); \
             topics: {}",
            bag_path.display(),
            bag.connections()
                .iter()
                .map(|c| format!("{} ({})", c.topic, c.type_name))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// The vehicle bridge's parameters for a drive: defaults, the bridge's
/// section of `--params-file`, the scenario, then `--bridge-param`.
fn bridge_params(o: &EvalCliOptions) -> Result<BridgeParams> {
    let mut overrides = Vec::new();
    if let Some(p) = &o.scenario {
        overrides.push(format!(
            "scenario_file:={}",
            yaml_string(&p.display().to_string())
        ));
    }
    overrides.extend(o.bridge_params.iter().cloned());
    let sources = ParamSources {
        files: o.params_files.clone(),
        overrides,
    };
    Ok(params::load::<BridgeParams>(&format!("/lkmrl/{BRIDGE_NODE}"), &sources)?.params)
}

/// Every episode of the bag replayed: its results and plot traces, the
/// replayed commands in replay order, the drive's totals (a drive bag) and
/// the messages read.
struct Evaluated {
    episodes: Vec<(EpisodeEval, Vec<StepTrace>)>,
    commands: Vec<ControlCommand>,
    drive: Option<DriveEval>,
    messages: u64,
}

fn evaluate(
    bag: Bag,
    scenario: &ScenarioConfig,
    replay: &mut Replay,
    o: &EvalCliOptions,
) -> Result<Evaluated> {
    let geometry = Geometry::new(scenario);
    match bag {
        Bag::Suite(rec) => {
            let pb = indicatif::ProgressBar::new(rec.episodes.len() as u64);
            let mut feed = BeliefFeed::default();
            let mut episodes = Vec::new();
            let mut commands = Vec::new();
            for (id, ep) in &rec.episodes {
                let (ev, trace, c) =
                    evaluate_episode(*id, ep, &rec, &mut feed, replay, &geometry, o)?;
                episodes.push((ev, trace));
                commands.extend(c);
                pb.inc(1);
            }
            pb.finish_and_clear();
            Ok(Evaluated {
                episodes,
                commands,
                drive: None,
                messages: rec.messages,
            })
        }
        Bag::Drive(d) => {
            let (bag, topics, bridge) = *d;
            let d = drive::replay(&bag, &topics, bridge, scenario, replay, &geometry, o)?;
            Ok(Evaluated {
                episodes: d.episodes,
                commands: d.commands,
                drive: Some(d.eval),
                messages: d.messages,
            })
        }
    }
}

/// The commands the policy node would have published for the bag's
/// observations and scenes with these options, in replay order (`decision_latency_us`
/// is 0: a replay has no wall-clock latency). This is what `eval` compares
/// with the recorded commands.
pub fn replay_commands(bag_path: &Path, o: &EvalCliOptions) -> Result<Vec<ControlCommand>> {
    let bag = open_bag(bag_path, o)?;
    let mut replay = build_replay(o)?;
    Ok(evaluate(bag, &load_scenario(o)?, &mut replay, o)?.commands)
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
    let bag = open_bag(bag_path, o)?;
    let mut replay = build_replay(o)?;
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

    let evaluated = evaluate(bag, &scenario, &mut replay, o)?;
    let observations = evaluated.episodes.iter().map(|(e, _)| e.steps).sum();
    let (results, traces): (Vec<EpisodeEval>, Vec<Vec<StepTrace>>) =
        evaluated.episodes.into_iter().unzip();
    let mut plots = Vec::new();
    for (ev, trace) in results.iter().zip(&traces).take(o.max_plots) {
        let id = ev.episode_id;
        let truth = ev
            .true_model
            .as_ref()
            .and_then(|m| hypotheses.iter().position(|h| h == m));
        let p = out_dir.join(format!("episode_{id:04}_belief.png"));
        plots::belief_plot(&p, id, trace, &hypotheses, truth)?;
        plots.push(p);
        let p = out_dir.join(format!("episode_{id:04}_safety.png"));
        plots::safety_plot(&p, id, trace)?;
        plots.push(p);
    }
    if !results.is_empty() {
        let p = out_dir.join("agreement.png");
        plots::summary_plot(&p, &results)?;
        plots.push(p);
    }

    let pooled = |get: &dyn Fn(&EpisodeEval) -> Proportion| {
        results
            .iter()
            .map(get)
            .fold(Proportion::default(), Proportion::pooled)
    };
    let agreement =
        pooled(&|e| Proportion::new(e.commands_agreeing.into(), e.commands_compared.into()));
    let accuracy =
        pooled(&|e| Proportion::new(e.belief_correct_steps.into(), e.belief_steps.into()));
    let rate = |p: Proportion| (p.n > 0).then(|| p.rate());
    let interval = |p: Proportion| (p.n > 0).then(|| p.wilson95());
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
        messages: evaluated.messages,
        drive: evaluated.drive,
        overall_agreement: rate(agreement),
        overall_agreement_ci: interval(agreement),
        overall_belief_accuracy: rate(accuracy),
        overall_belief_accuracy_ci: interval(accuracy),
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
    reorder_probabilities(&b.hypotheses, &b.probabilities, hypotheses)
}

/// `probabilities` (of `names`) in `hypotheses` order (0 for missing ones).
fn reorder_probabilities(
    names: &[String],
    probabilities: &[f32],
    hypotheses: &[String],
) -> Vec<f32> {
    hypotheses
        .iter()
        .map(|h| {
            names
                .iter()
                .position(|x| x == h)
                .and_then(|i| probabilities.get(i).copied())
                .unwrap_or(0.0)
        })
        .collect()
}

fn argmax(p: &[f32]) -> usize {
    (1..p.len()).fold(0, |b, i| if p[i] > p[b] { i } else { b })
}

/// Positions in the recording's belief lists up to which beliefs were fed.
#[derive(Default)]
struct BeliefFeed {
    next: usize,
    next_tracks: usize,
}

impl BeliefFeed {
    /// Feeds the policy every recorded belief, single and per track, that
    /// had arrived by `by` (a log time), in arrival order (a malformed one
    /// is refused, as the node did).
    fn up_to(
        &mut self,
        by: u64,
        rec: &Recording,
        policy: &mut PolicyCore,
        clock: &dyn Fn(u64) -> Duration,
    ) {
        loop {
            let single = rec.beliefs.get(self.next).map(|(t, _)| *t);
            let tracks = rec.track_beliefs.get(self.next_tracks).map(|(t, _)| *t);
            // The earlier of the two next arrivals (the single belief first
            // on a tie); done when neither had arrived by `by`.
            let source = match (single, tracks) {
                (Some(ts), Some(tt)) if ts <= tt => Source::Observation,
                (_, Some(_)) => Source::Scene,
                _ => Source::Observation,
            };
            if !self.next_of(source, by, rec, policy, clock) {
                break;
            }
        }
    }

    /// Feeds the next recorded belief of the kind `source` reads, if it had
    /// arrived by `limit`; false when there is none.
    fn next_of(
        &mut self,
        source: Source,
        limit: u64,
        rec: &Recording,
        policy: &mut PolicyCore,
        clock: &dyn Fn(u64) -> Duration,
    ) -> bool {
        match source {
            Source::Observation => feed_next(&rec.beliefs, &mut self.next, limit, policy, clock),
            Source::Scene => feed_next(
                &rec.track_beliefs,
                &mut self.next_tracks,
                limit,
                policy,
                clock,
            ),
        }
    }
}

/// Stores `list[*next]` in the policy if it had arrived by `limit` (a
/// malformed one is refused, as the node did) and moves `next` on.
fn feed_next<M: BeliefInput>(
    list: &[(u64, M)],
    next: &mut usize,
    limit: u64,
    policy: &mut PolicyCore,
    clock: &dyn Fn(u64) -> Duration,
) -> bool {
    let Some((t, belief)) = list.get(*next).filter(|(t, _)| *t <= limit) else {
        return false;
    };
    let _ = belief.store(policy, clock(*t));
    *next += 1;
    true
}

/// The belief message of the oracle: the true model, one-hot.
fn oracle_belief(obs: &Observation, hypotheses: &[String], truth: usize) -> PedestrianBelief {
    let (probabilities, most_likely) = one_hot(hypotheses, truth);
    PedestrianBelief {
        header: obs.header.clone(),
        episode_id: obs.episode_id,
        step: obs.step,
        hypotheses: hypotheses.to_vec(),
        probabilities,
        most_likely,
        oracle: true,
        ..PedestrianBelief::default()
    }
}

/// The oracle's per-track beliefs of a scene: each observed pedestrian's
/// true model (`truths[track]`), one-hot.
fn oracle_beliefs(
    scene: &SceneMsg,
    hypotheses: &[String],
    truths: &[Option<usize>],
) -> PedestrianBeliefArray {
    let beliefs = scene
        .pedestrians
        .iter()
        .filter(|p| p.observed)
        .filter_map(|p| {
            let truth = truths.get(p.track_id as usize).copied().flatten()?;
            let (probabilities, most_likely) = one_hot(hypotheses, truth);
            Some(TrackBelief {
                track_id: p.track_id,
                hypotheses: hypotheses.to_vec(),
                probabilities,
                most_likely,
                seen: true,
                ..TrackBelief::default()
            })
        })
        .collect();
    PedestrianBeliefArray {
        header: scene.header.clone(),
        episode_id: scene.episode_id,
        step: scene.step,
        beliefs,
        ..PedestrianBeliefArray::default()
    }
}

fn one_hot(hypotheses: &[String], truth: usize) -> (Vec<f32>, String) {
    let mut probabilities = vec![0.0; hypotheses.len()];
    probabilities[truth] = 1.0;
    (probabilities, hypotheses[truth].clone())
}

/// The input a step was decided on.
#[derive(Clone, Copy)]
enum Input<'a> {
    Observation(&'a Observation),
    Scene(&'a SceneMsg),
}

impl Input<'_> {
    /// The policy core's input topic and the (episode, step) it brings.
    fn source(&self) -> (Source, (u32, u32)) {
        match self {
            Input::Observation(m) => (Source::Observation, (m.episode_id, m.step)),
            Input::Scene(m) => (Source::Scene, (m.episode_id, m.step)),
        }
    }
}

/// The true models of an episode from its `episode_status`: the single
/// pedestrian's (`pedestrian_model`), and per track (a scene's status lists
/// its pedestrians' models in track order, comma-separated).
struct Truth {
    name: Option<String>,
    single: Option<usize>,
    tracks: Vec<Option<usize>>,
}

impl Truth {
    fn of(ep: &EpisodeData, hypotheses: &[String]) -> Self {
        let name = ep.last_status.as_ref().map(|s| s.pedestrian_model.clone());
        let index = |m: &str| hypotheses.iter().position(|h| h == m);
        Truth {
            single: name.as_deref().and_then(index),
            tracks: name
                .as_deref()
                .map_or(Vec::new(), |m| m.split(',').map(index).collect()),
            name,
        }
    }
}

/// One step of the replay: the input decided on, the beliefs the inference
/// core gave for the step's inputs and the policy core's decision.
struct ReplayedStep<'a> {
    step: u32,
    input: Input<'a>,
    /// The replayed single belief in the policy's hypotheses order, else
    /// the first seen track's (the plots draw one belief).
    belief: Vec<f32>,
    /// The replayed per-track beliefs of a scene step.
    tracks: Option<PedestrianBeliefArray>,
    decision: PolicyDecision,
    command: ControlCommand,
}

/// Replays an episode's steps in step order through the inference and the
/// policy core, feeding the policy the beliefs `o` asks for: the oracle's
/// (the true models, one-hot), the replayed ones, or the recorded messages
/// in the order the policy node received them. A step that came on both
/// topics (a scene of one pedestrian) is decided on the input that arrived
/// first; the other is the copy the node dropped.
fn replay_episode(
    ep: &EpisodeData,
    rec: &Recording,
    feed: &mut BeliefFeed,
    r: &mut Replay,
    o: &EvalCliOptions,
    truth: &Truth,
    mut on_step: impl FnMut(ReplayedStep<'_>),
) -> Result<()> {
    for step in ep.steps() {
        if let Some(s) = replay_step(step, ep, rec, feed, r, o, truth)? {
            on_step(s);
        }
    }
    Ok(())
}

/// One step of [`replay_episode`]: the beliefs of the step's inputs, then
/// the policy's decision on the input that arrived first (`None` when the
/// policy core did not decide).
fn replay_step<'e>(
    step: u32,
    ep: &'e EpisodeData,
    rec: &Recording,
    feed: &mut BeliefFeed,
    r: &mut Replay,
    o: &EvalCliOptions,
    truth: &Truth,
) -> Result<Option<ReplayedStep<'e>>> {
    let hypotheses = r.policy.hypotheses().to_vec();
    let clock = |t: u64| Duration::from_nanos(t.saturating_sub(rec.origin));
    let obs = ep.observations.get(&step);
    let scene = ep.scenes.get(&step);
    // Steps come sorted and unique, so each input gets its beliefs once.
    let belief = obs.and_then(|(_, m)| r.inference.on_observation(m).0);
    let tracks = scene.and_then(|(_, m)| r.inference.on_scene(m).0);
    if o.oracle {
        if let (Some((t, m)), Some(tr)) = (obs, truth.single) {
            r.policy
                .on_belief(&oracle_belief(m, &hypotheses, tr), clock(*t))?;
        }
        if let Some((t, m)) = scene {
            let a = oracle_beliefs(m, &hypotheses, &truth.tracks);
            r.policy.on_beliefs(&a, clock(*t))?;
        }
    } else {
        match o.belief_source {
            BeliefSource::Replayed => {
                if let (Some(b), Some((t, _))) = (&belief, obs) {
                    r.policy.on_belief(b, clock(*t))?;
                }
                if let (Some(a), Some((t, _))) = (&tracks, scene) {
                    r.policy.on_beliefs(a, clock(*t))?;
                }
            }
            // Fed per input below, as the node received them.
            BeliefSource::Recorded => {}
        }
    }
    let recorded = !o.oracle && o.belief_source == BeliefSource::Recorded;
    // When the node answered this step (its command's log time).
    let answered = ep.commands.get(&step).map(|(tc, _)| *tc);
    // The inputs in the order the node received them.
    let mut inputs: Vec<(u64, Input<'_>)> = Vec::with_capacity(2);
    inputs.extend(obs.map(|(t, m)| (*t, Input::Observation(m))));
    inputs.extend(scene.map(|(t, m)| (*t, Input::Scene(m))));
    inputs.sort_by_key(|(t, _)| *t);
    let mut decided = None;
    for (t, input) in inputs {
        if recorded {
            // What had arrived with the input; then the node's belief
            // wait (the core's rule), which ended at its answer.
            feed.up_to(t, rec, &mut r.policy, &clock);
            let (source, at) = input.source();
            while let Some(until) = r.policy.belief_deadline(source, at.0, at.1, clock(t)) {
                let limit = answered.unwrap_or(rec.origin + until.as_nanos() as u64);
                if !feed.next_of(source, limit, rec, &mut r.policy, &clock) {
                    break;
                }
            }
        }
        let (answer, command) = match input {
            Input::Observation(m) => {
                let a = r.policy.on_observation(m, clock(t));
                (a, a.decision().map(|d| d.to_command(m)))
            }
            Input::Scene(m) => {
                let a = r.policy.on_scene(m, clock(t));
                (a, a.decision().map(|d| d.to_scene_command(m)))
            }
        };
        if let (Answer::Decided(d), Some(c), None) = (answer, command, &decided) {
            decided = Some((input, d, c));
        }
    }
    let Some((input, decision, command)) = decided else {
        return Ok(None);
    };
    let shown = match (&belief, &tracks) {
        (Some(b), _) => reorder(b, &hypotheses),
        (None, Some(a)) => a.beliefs.iter().find(|b| b.seen).map_or_else(
            || uniform(&hypotheses),
            |b| reorder_probabilities(&b.hypotheses, &b.probabilities, &hypotheses),
        ),
        (None, None) => uniform(&hypotheses),
    };
    Ok(Some(ReplayedStep {
        step,
        input,
        belief: shown,
        tracks,
        decision,
        command,
    }))
}

fn uniform(hypotheses: &[String]) -> Vec<f32> {
    vec![1.0 / hypotheses.len() as f32; hypotheses.len()]
}

/// The statistics of one episode's replay against its recording.
#[derive(Default)]
struct EpisodeStats {
    decisions: [u32; 3],
    recorded: [u32; 3],
    /// Replayed action = recorded action, over the steps with a command.
    agreement: Proportion,
    /// Total-variation distance of the action probabilities per compared step.
    tv: Vec<f64>,
    /// Most likely replayed hypothesis = the truth, over the steps.
    belief_correct: Proportion,
    /// Most likely recorded hypothesis = the truth, over recorded beliefs.
    recorded_belief_correct: Proportion,
    overrides: u32,
    shield_overrides: u32,
    assumption_violations: u32,
    recorded_overrides: u32,
    min_clearance: f64,
    min_ttc: Option<f64>,
    /// The true model's replayed probability at the last step.
    final_true: Option<f64>,
    cola_updates: u64,
}

impl EpisodeStats {
    fn new() -> Self {
        Self {
            min_clearance: f64::INFINITY,
            ..Self::default()
        }
    }

    fn add(
        &mut self,
        s: &ReplayedStep<'_>,
        ep: &EpisodeData,
        truth: &Truth,
        hypotheses: &[String],
        g: &Geometry,
    ) {
        let action = s.decision.action();
        self.decisions[action.index()] += 1;
        self.overrides += u32::from(s.decision.safety_override());
        self.shield_overrides += u32::from(
            s.decision
                .decision
                .override_reason
                .is_some_and(|r| r.is_shield()),
        );
        self.assumption_violations += u32::from(
            s.decision
                .decision
                .override_reason
                .is_some_and(|r| r.is_assumption_violation()),
        );
        if let Some((_, c)) = ep.commands.get(&s.step) {
            let same = Action::from_code(c.action).inspect(|ra| self.recorded[ra.index()] += 1)
                == Some(action);
            self.agreement = self.agreement.pooled(Proportion::new(u64::from(same), 1));
            self.recorded_overrides += u32::from(c.safety_override);
            let tv: f32 = (0..3)
                .map(|i| (s.command.action_probabilities[i] - c.action_probabilities[i]).abs())
                .sum::<f32>()
                * 0.5;
            self.tv.push(f64::from(tv));
        }
        let mut judge = |correct: bool| {
            self.belief_correct = self
                .belief_correct
                .pooled(Proportion::new(u64::from(correct), 1));
        };
        match (&s.tracks, truth.single) {
            // A scene of several pedestrians: each seen track's belief
            // against its pedestrian's model.
            (Some(a), None) => {
                for b in a.beliefs.iter().filter(|b| b.seen) {
                    if let Some(Some(tr)) = truth.tracks.get(b.track_id as usize) {
                        judge(b.most_likely == hypotheses[*tr]);
                    }
                }
            }
            (_, Some(tr)) => {
                judge(argmax(&s.belief) == tr);
                self.final_true = Some(f64::from(s.belief[tr]));
            }
            (None, None) => {}
        }
        if let Some(tr) = truth.single {
            if let Some(b) = ep.beliefs.get(&s.step) {
                let correct = b.most_likely == hypotheses[tr];
                self.recorded_belief_correct = self
                    .recorded_belief_correct
                    .pooled(Proportion::new(u64::from(correct), 1));
            }
        }
        let (clearance, ttc, _) = g.margins(&s.input);
        self.min_clearance = self.min_clearance.min(f64::from(clearance));
        if let Some(x) = ttc {
            self.min_ttc = Some(self.min_ttc.map_or(f64::from(x), |m| m.min(f64::from(x))));
        }
        self.cola_updates = u64::from(s.command.cola_updates);
    }

    fn finish(
        self,
        id: u32,
        ep: &EpisodeData,
        steps: usize,
        true_model: Option<String>,
        sim_duration_s: f64,
    ) -> EpisodeEval {
        let rate = |p: Proportion| (p.n > 0).then(|| p.rate());
        let status = ep.last_status.as_ref();
        let outcome = match status.map(|s| s.outcome) {
            Some(EpisodeStatus::COLLISION) => "collision",
            Some(EpisodeStatus::ARRIVED) => "arrived",
            Some(EpisodeStatus::TIMEOUT) => "timeout",
            Some(_) | None => "running",
        };
        let (first, last) = (
            ep.input_times().min().unwrap_or(0),
            ep.input_times().max().unwrap_or(0),
        );
        EpisodeEval {
            episode_id: id,
            steps,
            outcome: outcome.to_string(),
            true_model,
            decisions: self.decisions,
            recorded_decisions: self.recorded,
            commands_compared: self.agreement.n as u32,
            commands_agreeing: self.agreement.k as u32,
            agreement: rate(self.agreement),
            mean_probability_tv: (!self.tv.is_empty())
                .then(|| lkmrl_stats::mean(self.tv.iter().copied())),
            safety_overrides_recorded: self.recorded_overrides,
            shield_overrides: self.shield_overrides,
            safety_overrides: self.overrides,
            assumption_violations: self.assumption_violations,
            belief_accuracy: rate(self.belief_correct),
            belief_steps: self.belief_correct.n as u32,
            belief_correct_steps: self.belief_correct.k as u32,
            final_true_probability: self.final_true,
            recorded_belief_accuracy: rate(self.recorded_belief_correct),
            min_clearance_m: self.min_clearance,
            min_ttc_s: self.min_ttc,
            cola_updates: self.cola_updates,
            recorded_cola_updates: ep.commands.values().last().map(|(_, c)| c.cola_updates),
            recorded_min_distance_m: status.map(|s| s.min_distance as f64),
            duration_s: (last - first) as f64 / 1e9,
            sim_duration_s,
        }
    }
}

/// A replayed step as the plots draw it, at simulation time `step × dt`
/// since the episode's start (in lock-step the log time is wall time).
fn trace(s: &ReplayedStep<'_>, ep: &EpisodeData, g: &Geometry, hypotheses: &[String]) -> StepTrace {
    let (clearance, ttc, speed) = g.margins(&s.input);
    StepTrace {
        t: f64::from(s.step) * f64::from(g.scenario.dt),
        belief: s.belief.clone(),
        recorded_belief: ep.beliefs.get(&s.step).map(|b| reorder(b, hypotheses)),
        action: s.decision.action().code(),
        recorded_action: ep.commands.get(&s.step).map(|(_, c)| c.action),
        clearance,
        ttc,
        speed,
    }
}

/// One episode: the replay, its statistics, the plots' trace and the
/// replayed commands.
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
    let truth = Truth::of(ep, &hypotheses);
    let steps = ep.steps().len();
    let mut stats = EpisodeStats::new();
    let mut traces = Vec::with_capacity(steps);
    let mut commands = Vec::with_capacity(steps);
    replay_episode(ep, rec, feed, r, o, &truth, |s| {
        stats.add(&s, ep, &truth, &hypotheses, g);
        traces.push(trace(&s, ep, g, &hypotheses));
        commands.push(s.command);
    })?;
    let sim_duration_s = traces.last().map_or(0.0, |t| t.t);
    let eval = stats.finish(id, ep, steps, truth.name, sim_duration_s);
    Ok((eval, traces, commands))
}
