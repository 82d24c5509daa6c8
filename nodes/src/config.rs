//! The parameters of the three nodes (`config/nodes.yaml` documents every
//! one). Names are ROS 2 parameter names; nested structs are dotted names
//! (`cola.alpha`).

use crate::params::Validate;
use crate::ros::DEFAULT_QOS_DEPTH;
use lkmrl_sim::PedestrianType;
use serde::{Deserialize, Serialize};

/// Default node names.
pub const SIMULATOR_NODE: &str = "simulator";
pub const INFERENCE_NODE: &str = "inference";
pub const POLICY_NODE: &str = "policy";

/// Default model locations (the trainer's shipped models; stems, the
/// `.safetensors` + `.json` pair is found from them).
pub const DEFAULT_LEVEL1_CAR: &str = "models/level1_car";
pub const DEFAULT_LEVEL2_CAR: &str = "models/level2_car";
pub const DEFAULT_LEVEL1_PEDESTRIAN: &str = "models/level1_pedestrian";
pub const DEFAULT_COLA_BUFFER: &str = "models/cola_buffer.safetensors";

/// Name of the level-1 pedestrian model everywhere.
pub const LEVEL1: &str = "level1";

/// A pedestrian model the simulator runs and the belief weighs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PedModel {
    Level0Type1,
    Level0Type2,
    Level0Type3,
    /// The trained level-1 pedestrian (needs its model file).
    Level1,
}

impl PedModel {
    pub const ALL: [PedModel; 4] = [
        PedModel::Level0Type1,
        PedModel::Level0Type2,
        PedModel::Level0Type3,
        PedModel::Level1,
    ];

    /// The name in configs, messages and reports (`level0_type2`, `level1`).
    pub fn name(self) -> &'static str {
        match self.level0() {
            Some(t) => t.name(),
            None => LEVEL1,
        }
    }

    pub fn from_name(name: &str) -> Option<PedModel> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// The same model in the sim crate's terms (scene files name models so).
    pub fn sim_model(self) -> lkmrl_sim::PedestrianModel {
        match self.level0() {
            Some(t) => lkmrl_sim::PedestrianModel::Level0(t),
            None => lkmrl_sim::PedestrianModel::Level1,
        }
    }

    /// The scripted type, `None` for the level-1 pedestrian.
    pub fn level0(self) -> Option<PedestrianType> {
        match self {
            PedModel::Level0Type1 => Some(PedestrianType::Type1),
            PedModel::Level0Type2 => Some(PedestrianType::Type2),
            PedModel::Level0Type3 => Some(PedestrianType::Type3),
            PedModel::Level1 => None,
        }
    }
}

/// The pedestrian model names a simulator or filter knows.
pub fn known_pedestrian_models() -> Vec<&'static str> {
    PedModel::ALL.iter().map(|m| m.name()).collect()
}

/// Names of `models`, e.g. for a belief's hypotheses.
pub fn model_names(models: &[PedModel]) -> Vec<String> {
    models.iter().map(|m| m.name().to_string()).collect()
}

/// The simulator's `pedestrian_model`: one model for every episode, or
/// `mix` (the models of `mix_models`, in `mix_order`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum PedestrianChoice {
    Mix,
    Model(PedModel),
}

impl TryFrom<String> for PedestrianChoice {
    type Error = String;

    fn try_from(s: String) -> Result<Self, String> {
        if s == "mix" {
            return Ok(PedestrianChoice::Mix);
        }
        PedModel::from_name(&s)
            .map(PedestrianChoice::Model)
            .ok_or_else(|| {
                format!(
                    "unknown pedestrian model `{s}` (known: mix, {})",
                    known_pedestrian_models().join(", ")
                )
            })
    }
}

impl From<PedestrianChoice> for String {
    fn from(c: PedestrianChoice) -> String {
        match c {
            PedestrianChoice::Mix => "mix".into(),
            PedestrianChoice::Model(m) => m.name().into(),
        }
    }
}

fn positive(field: &str, v: f64) -> Result<(), String> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(format!("{field} must be a positive number, got {v}"))
    }
}

/// `diagnostics.*` of every node: the 1 Hz `/diagnostics` report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DiagnosticsParams {
    /// Seconds between two `diagnostic_msgs/DiagnosticArray` on `/diagnostics`.
    pub period_s: f64,
    /// `hardware_id` of every status; empty = the node's fully qualified name.
    pub hardware_id: String,
}

impl Default for DiagnosticsParams {
    fn default() -> Self {
        Self {
            period_s: 1.0,
            hardware_id: String::new(),
        }
    }
}

impl DiagnosticsParams {
    pub fn validate(&self) -> Result<(), String> {
        positive("diagnostics.period_s", self.period_s)
    }
}

/// `diagnostics.*` of the policy: the common ones and its thresholds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyDiagnosticsParams {
    pub period_s: f64,
    pub hardware_id: String,
    /// WARN when, in a period with decisions, the newest belief was older
    /// than this at the last decision (or any decision fell back to the
    /// uniform prior).
    pub belief_stale_warn_ms: u64,
    /// A decision slower than this (observation in → command out) is a
    /// missed deadline (WARN); 50 ms is one step at 20 Hz.
    pub deadline_ms: f64,
    /// WARN when the period's p99 decision latency exceeds this.
    pub latency_p99_warn_ms: f64,
}

impl Default for PolicyDiagnosticsParams {
    fn default() -> Self {
        let common = DiagnosticsParams::default();
        Self {
            period_s: common.period_s,
            hardware_id: common.hardware_id,
            belief_stale_warn_ms: 250,
            deadline_ms: 50.0,
            latency_p99_warn_ms: 10.0,
        }
    }
}

impl PolicyDiagnosticsParams {
    /// The settings every node has.
    pub fn common(&self) -> DiagnosticsParams {
        DiagnosticsParams {
            period_s: self.period_s,
            hardware_id: self.hardware_id.clone(),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        self.common().validate()?;
        positive("diagnostics.deadline_ms", self.deadline_ms)?;
        positive("diagnostics.latency_p99_warn_ms", self.latency_p99_warn_ms)
    }
}

/// How the simulator paces steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SimMode {
    /// Publishes step t, waits for the command of step t (or the timeout).
    #[serde(alias = "lock_step", alias = "lock-step")]
    Lockstep,
    /// Steps at `rate_hz` from the wall clock, holding the latest command for
    /// the steps it covers, then its plan's action.
    #[serde(alias = "real_time", alias = "real-time")]
    Realtime,
}

impl SimMode {
    pub fn name(self) -> &'static str {
        match self {
            SimMode::Lockstep => "lockstep",
            SimMode::Realtime => "realtime",
        }
    }
}

/// Order of the models of `pedestrian_model: mix`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MixOrder {
    /// Episode k uses `mix_models[k % len]`.
    Cycle,
    /// Each episode draws a model uniformly (from `seed`).
    Random,
}

/// The car action the simulator applies when no command is available in
/// time. `brake` (the default) is what a vehicle should do; the others exist
/// to test what a policy or the shield makes of a different fallback.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DefaultAction {
    Brake,
    Cruise,
    Accelerate,
}

impl DefaultAction {
    /// The parameter value (`brake`, ...).
    pub fn name(self) -> &'static str {
        match self {
            DefaultAction::Brake => "brake",
            DefaultAction::Cruise => "cruise",
            DefaultAction::Accelerate => "accelerate",
        }
    }

    pub fn action(self) -> lkmrl_sim::Action {
        match self {
            DefaultAction::Brake => lkmrl_sim::Action::Decelerate,
            DefaultAction::Cruise => lkmrl_sim::Action::Cruise,
            DefaultAction::Accelerate => lkmrl_sim::Action::Accelerate,
        }
    }
}

/// Parameters of `lkmrl-simulator`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SimulatorParams {
    /// `lockstep` or `realtime`.
    pub mode: SimMode,
    /// Episodes to run; 0 runs until stopped.
    pub episodes: u32,
    /// `level0_type1|2|3`, `level1` or `mix`.
    pub pedestrian_model: PedestrianChoice,
    /// The models `mix` chooses from.
    pub mix_models: Vec<PedModel>,
    /// `cycle` or `random`.
    pub mix_order: MixOrder,
    /// Base seed: episode k is seeded `derive_seed(seed, k)`.
    pub seed: u64,
    /// Step rate in real-time mode (the scenario's dt is 0.05 s = 20 Hz).
    pub rate_hz: f64,
    /// Lock-step: how long to wait for the command of a step.
    pub step_timeout_ms: u64,
    /// Action applied on a missed deadline (lock-step), or in real time
    /// before the first command of an episode.
    pub default_action: DefaultAction,
    /// Level-1 pedestrian model (stem or file); loaded only when used.
    pub level1_pedestrian_model: String,
    /// Scenario YAML (sim crate format); empty = the SPEC defaults.
    pub scenario_file: String,
    /// A protocol run (docs/protocol.md): the car test speed, km/h, of the
    /// scenario file's `test:` section (0 = not a protocol run). Episodes
    /// then come in pairs on the seeds `derive_seed(seed, r)`: the test at
    /// that speed, then the same road empty (the time-lost reference).
    pub test_speed_kmh: f32,
    /// History depth of every topic.
    pub qos_depth: usize,
    /// Observation subscribers to wait for before the first episode
    /// (2 = inference + policy); 0 starts at once.
    pub wait_for_subscribers: usize,
    /// Lock-step: also wait until a `control_command` publisher matched.
    pub wait_for_command_publisher: bool,
    /// Give up waiting for peers after this long (0 = wait forever).
    pub start_timeout_s: f64,
    /// Pause after peers matched, before the first observation (lets both
    /// sides of every reader/writer pair finish matching).
    pub start_delay_ms: u64,
    /// Pause between episodes.
    pub episode_gap_ms: u64,
    /// A RUNNING `episode_status` every this many steps (0 = only start/end).
    pub status_period_steps: u32,
    /// Write the end-of-run summary as JSON here (also `--summary-json`).
    pub summary_json: String,
    /// After the last episode: keep collecting late beliefs/commands this long.
    pub final_drain_ms: u64,
    /// Before exiting: keep the writers alive this long so reliable
    /// readers receive (and acknowledge) the final `episode_status`.
    pub shutdown_linger_ms: u64,
    /// After the summary, wait for the next `/diagnostics` report of each
    /// peer (inference, policy) and print it (the demo turns this on).
    pub print_peer_diagnostics: bool,
    pub diagnostics: DiagnosticsParams,
}

impl Default for SimulatorParams {
    fn default() -> Self {
        Self {
            mode: SimMode::Lockstep,
            episodes: 32,
            pedestrian_model: PedestrianChoice::Mix,
            mix_models: PedModel::ALL.to_vec(),
            mix_order: MixOrder::Cycle,
            seed: 0,
            rate_hz: 20.0,
            step_timeout_ms: 200,
            default_action: DefaultAction::Brake,
            level1_pedestrian_model: DEFAULT_LEVEL1_PEDESTRIAN.into(),
            scenario_file: String::new(),
            test_speed_kmh: 0.0,
            qos_depth: DEFAULT_QOS_DEPTH,
            wait_for_subscribers: 2,
            wait_for_command_publisher: true,
            start_timeout_s: 60.0,
            start_delay_ms: 500,
            episode_gap_ms: 0,
            status_period_steps: 20,
            summary_json: String::new(),
            final_drain_ms: 300,
            shutdown_linger_ms: 500,
            print_peer_diagnostics: false,
            diagnostics: DiagnosticsParams::default(),
        }
    }
}

impl SimulatorParams {
    /// The run in one line: mode, episodes, pedestrian model(s).
    pub fn run_description(&self) -> String {
        let episodes = match self.episodes {
            0 => "unlimited".to_string(),
            n => n.to_string(),
        };
        let mix = match self.pedestrian_model {
            PedestrianChoice::Mix => {
                format!(
                    " {:?} ({:?})",
                    model_names(&self.mix_models),
                    self.mix_order
                )
            }
            _ => String::new(),
        };
        format!(
            "{} mode, {episodes} episodes of {}{mix}",
            self.mode.name(),
            String::from(self.pedestrian_model)
        )
    }

    /// The models episodes can use.
    pub fn models(&self) -> Vec<PedModel> {
        match self.pedestrian_model {
            PedestrianChoice::Mix => self.mix_models.clone(),
            PedestrianChoice::Model(m) => vec![m],
        }
    }
}

impl Validate for SimulatorParams {
    fn validate(&self) -> Result<(), String> {
        if self.pedestrian_model == PedestrianChoice::Mix && self.mix_models.is_empty() {
            return Err("mix_models must not be empty when pedestrian_model is mix".into());
        }
        positive("rate_hz", self.rate_hz)?;
        if self.step_timeout_ms == 0 {
            return Err("step_timeout_ms must be at least 1".into());
        }
        if self.qos_depth == 0 {
            return Err("qos_depth must be at least 1".into());
        }
        if !(self.start_timeout_s.is_finite() && self.start_timeout_s >= 0.0) {
            return Err(format!(
                "start_timeout_s must be >= 0, got {}",
                self.start_timeout_s
            ));
        }
        validate_test_speed(self.test_speed_kmh)?;
        if self.test_speed_kmh > 0.0 && (self.episodes == 0 || !self.episodes.is_multiple_of(2)) {
            return Err(format!(
                "episodes must be even and at least 2 in a protocol run (test_speed_kmh {}: \
                 each run is the test and its empty road), got {}",
                self.test_speed_kmh, self.episodes
            ));
        }
        self.diagnostics.validate()
    }
}

/// Parameters of `lkmrl-inference`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct InferenceParams {
    /// Hypotheses of the filter, in message order.
    pub hypotheses: Vec<PedModel>,
    /// Level-1 pedestrian model, needed when `level1` is a hypothesis.
    pub level1_pedestrian_model: String,
    /// ε of the switching prior `mix(b) = (1-ε) b + ε/|H|`.
    pub switching_prior: f64,
    /// Smallest probability a hypothesis keeps.
    pub floor: f64,
    /// Per-track beliefs of scenes: `max_tracks` (most tracks with a belief
    /// at once), `keep_unseen_steps` (steps a track may go unseen before
    /// its belief is dropped).
    pub tracks: lkmrl_agent::TrackConfig,
    /// Scenario YAML (level-0 type parameters, the road scenes are checked
    /// against); empty = the SPEC defaults.
    pub scenario_file: String,
    /// A protocol run: the test speed of `scenario_file`, km/h (0 = none).
    pub test_speed_kmh: f32,
    pub qos_depth: usize,
    /// Configure and activate at start (as Nav2's lifecycle manager would);
    /// false: start unconfigured and wait for `change_state`.
    pub autostart: bool,
    pub diagnostics: DiagnosticsParams,
}

impl Default for InferenceParams {
    fn default() -> Self {
        Self {
            hypotheses: PedModel::ALL.to_vec(),
            level1_pedestrian_model: DEFAULT_LEVEL1_PEDESTRIAN.into(),
            switching_prior: 0.01,
            floor: 1e-4,
            tracks: lkmrl_agent::TrackConfig::default(),
            scenario_file: String::new(),
            test_speed_kmh: 0.0,
            qos_depth: DEFAULT_QOS_DEPTH,
            autostart: true,
            diagnostics: DiagnosticsParams::default(),
        }
    }
}

impl Validate for InferenceParams {
    fn validate(&self) -> Result<(), String> {
        if self.hypotheses.is_empty() {
            return Err("hypotheses must not be empty".into());
        }
        if !(0.0..=1.0).contains(&self.switching_prior) {
            return Err(format!(
                "switching_prior must be in [0, 1], got {}",
                self.switching_prior
            ));
        }
        if !(self.floor >= 0.0 && self.floor * (self.hypotheses.len() as f64) < 1.0) {
            return Err(format!(
                "floor must be in [0, 1/{}), got {}",
                self.hypotheses.len(),
                self.floor
            ));
        }
        if !(1..=MAX_TRACKS_PARAM).contains(&self.tracks.max_tracks) {
            return Err(format!(
                "tracks.max_tracks must be in [1, {MAX_TRACKS_PARAM}], got {}",
                self.tracks.max_tracks
            ));
        }
        if self.qos_depth == 0 {
            return Err("qos_depth must be at least 1".into());
        }
        validate_test_speed(self.test_speed_kmh)?;
        self.diagnostics.validate()
    }
}

/// `test_speed_kmh` of every node: 0 (no protocol run) or a positive speed
/// (whether the scenario file has it is checked when the file is loaded).
pub(crate) fn validate_test_speed(kmh: f32) -> Result<(), String> {
    if kmh.is_finite() && kmh >= 0.0 {
        Ok(())
    } else {
        Err(format!(
            "test_speed_kmh must be 0 (no protocol run) or a test speed of the scenario file, got {kmh}"
        ))
    }
}

/// Largest `tracks.max_tracks` (each track holds a copy of the filter and
/// its hypotheses' models).
pub const MAX_TRACKS_PARAM: usize = 256;

/// `cola.*` parameters of `lkmrl-policy`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ColaParams {
    /// COLA on (adapted actor) or off (the base policy as trained).
    pub enabled: bool,
    /// Step size α.
    pub alpha: f64,
    /// Lookahead window L, steps (must equal the buffer's).
    pub window_length: u32,
    /// Gradients per update, D.
    pub draws: usize,
    /// `belief` (draw types from the belief) or `argmax_votes` (the paper's
    /// fraction of most-likely votes over the window).
    pub mix_rule: lkmrl_agent::MixRule,
    /// Seed of the gradient draws (episode k uses `derive_seed(seed, k)`).
    pub seed: u64,
    /// COLA gradient buffer file.
    pub gradient_buffer: String,
}

impl Default for ColaParams {
    fn default() -> Self {
        Self {
            enabled: true,
            // Chosen on the validation seeds for the level-1 and the
            // level-2 car (docs/results/mode1.md, mode2.md); the paper's too.
            alpha: 1e-3,
            window_length: 10,
            draws: 200,
            mix_rule: lkmrl_agent::MixRule::Belief,
            seed: 0,
            gradient_buffer: DEFAULT_COLA_BUFFER.into(),
        }
    }
}

/// What proposes the car's actions.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BasePolicy {
    /// The learned network `base_policy_model` (with COLA if enabled).
    Network,
    /// The rule car: `rule.target_speed` within the braking envelope.
    Rule,
    /// The Autoware-style crosswalk car (`lkmrl_sim::AutowareStyleCar`,
    /// docs/protocol.md): `autoware.target_speed`.
    Autoware,
}

/// `safety.*` parameters of `lkmrl-policy`: the runtime safety shield.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SafetyParams {
    /// The shield on (default) or off. Off is for comparisons only: nothing
    /// then stops the policy from driving into a pedestrian.
    pub enabled: bool,
    /// Steps until a command is surely applied (1 = the next step).
    pub latency_steps: u32,
    /// Extra clearance around the crossing zone and the lane band, m.
    pub margin_m: f32,
    /// Slack of the pedestrian bounds check (m/s, m).
    pub tolerance: f32,
    /// Fastest a hidden pedestrian may step out from behind an occluder, km/h.
    pub phantom_speed_kmh: f32,
    /// Smallest radius of a hidden pedestrian, m.
    pub phantom_min_radius_m: f32,
}

impl Default for SafetyParams {
    fn default() -> Self {
        let d = lkmrl_agent::ShieldConfig::default();
        Self {
            enabled: true,
            latency_steps: d.latency_steps,
            margin_m: d.margin_m,
            tolerance: d.tolerance,
            phantom_speed_kmh: d.phantom_speed_kmh,
            phantom_min_radius_m: d.phantom_min_radius_m,
        }
    }
}

impl SafetyParams {
    /// The shield's settings, `None` when disabled.
    pub fn shield(&self) -> Option<lkmrl_agent::ShieldConfig> {
        self.enabled.then_some(lkmrl_agent::ShieldConfig {
            latency_steps: self.latency_steps,
            margin_m: self.margin_m,
            tolerance: self.tolerance,
            phantom_speed_kmh: self.phantom_speed_kmh,
            phantom_min_radius_m: self.phantom_min_radius_m,
        })
    }
}

/// `markers.*` parameters of `lkmrl-policy`: the scene and the decision as
/// a `visualization_msgs/MarkerArray` on `markers` (RViz, Foxglove).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MarkerParams {
    /// Publish the markers (on scenes; off: no publisher is created).
    pub enabled: bool,
    /// At most one array per this many ms (the scene of a decided step
    /// comes every 50 ms; viewers need far less).
    pub period_ms: u64,
}

impl Default for MarkerParams {
    fn default() -> Self {
        Self {
            enabled: true,
            period_ms: 100,
        }
    }
}

/// `rule.*` parameters of `lkmrl-policy` (used with `base_policy: rule`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RuleParams {
    /// Target speed, m/s.
    pub target_speed: f32,
    /// Margin of the rule's own braking envelope, m.
    pub margin_m: f32,
}

impl Default for RuleParams {
    fn default() -> Self {
        let d = lkmrl_sim::RuleCarConfig::default();
        Self {
            target_speed: d.target_speed,
            margin_m: d.margin,
        }
    }
}

impl RuleParams {
    pub fn config(&self) -> lkmrl_sim::RuleCarConfig {
        lkmrl_sim::RuleCarConfig {
            target_speed: self.target_speed,
            margin: self.margin_m,
        }
    }
}

/// `autoware.*` parameters of `lkmrl-policy` (with `base_policy:
/// autoware`); the car's other settings are the named constants of
/// `sim/src/autoware_car.rs`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AutowareParams {
    /// Speed when nothing is in the way (the map's speed limit), m/s.
    pub target_speed: f32,
}

impl Default for AutowareParams {
    fn default() -> Self {
        Self {
            target_speed: lkmrl_sim::AutowareStyleConfig::default().target_speed,
        }
    }
}

impl AutowareParams {
    pub fn config(&self) -> lkmrl_sim::AutowareStyleConfig {
        lkmrl_sim::AutowareStyleConfig {
            target_speed: self.target_speed,
            ..lkmrl_sim::AutowareStyleConfig::default()
        }
    }
}

/// Parameters of `lkmrl-policy`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyParams {
    /// `network` (the model below, with COLA if enabled), `rule` or
    /// `autoware`.
    pub base_policy: BasePolicy,
    /// Base car policy model: `models/level1_car` or `models/level2_car`.
    pub base_policy_model: String,
    /// `sample` (as trained; A3C policies are stochastic) or `greedy`.
    pub action_selection: lkmrl_agent::ActionSelection,
    /// How a network's proposals for several pedestrians of a scene make
    /// one: `most_restrictive` or `most_critical` (the agent crate's
    /// default; docs/design.md).
    pub combination: lkmrl_agent::Combination,
    /// Seed of action sampling (episode k uses `derive_seed(seed, k)`).
    pub seed: u64,
    /// Belief hypotheses COLA weighs (matched by name against the belief
    /// messages; the fallback prior is uniform over them).
    pub hypotheses: Vec<PedModel>,
    /// A belief received longer ago than this is stale → uniform prior.
    pub belief_timeout_ms: u64,
    /// A belief more than this many steps behind the observation (or for
    /// another episode) is stale → uniform prior.
    pub max_belief_lag_steps: u32,
    /// Before deciding on an observation, wait at most this long for the
    /// belief of the same step (the inference node computes it from the
    /// same observation); 0 decides on whatever belief is there.
    pub belief_wait_ms: u64,
    /// Scenario YAML (observation ranges of the safety gate); empty = SPEC defaults.
    pub scenario_file: String,
    /// A protocol run: the test speed of `scenario_file`, km/h (0 = none);
    /// the rule and Autoware-style cars then hold the test speed (as in
    /// `lkmrl-train protocol`) instead of their `target_speed`.
    pub test_speed_kmh: f32,
    pub qos_depth: usize,
    /// Configure and activate at start (as Nav2's lifecycle manager would);
    /// false: start unconfigured and wait for `change_state`.
    pub autostart: bool,
    pub cola: ColaParams,
    pub safety: SafetyParams,
    pub rule: RuleParams,
    pub markers: MarkerParams,
    pub autoware: AutowareParams,
    pub diagnostics: PolicyDiagnosticsParams,
}

impl Default for PolicyParams {
    fn default() -> Self {
        Self {
            base_policy: BasePolicy::Network,
            base_policy_model: DEFAULT_LEVEL1_CAR.into(),
            action_selection: lkmrl_agent::ActionSelection::Sample,
            combination: lkmrl_agent::ControllerConfig::default().combination,
            seed: 0,
            hypotheses: PedModel::ALL.to_vec(),
            belief_timeout_ms: 250,
            max_belief_lag_steps: 10,
            belief_wait_ms: 5,
            scenario_file: String::new(),
            test_speed_kmh: 0.0,
            qos_depth: DEFAULT_QOS_DEPTH,
            autostart: true,
            cola: ColaParams::default(),
            safety: SafetyParams::default(),
            rule: RuleParams::default(),
            markers: MarkerParams::default(),
            autoware: AutowareParams::default(),
            diagnostics: PolicyDiagnosticsParams::default(),
        }
    }
}

impl Validate for PolicyParams {
    fn validate(&self) -> Result<(), String> {
        if self.hypotheses.is_empty() {
            return Err("hypotheses must not be empty".into());
        }
        if self.belief_timeout_ms == 0 {
            return Err("belief_timeout_ms must be at least 1".into());
        }
        if self.belief_wait_ms >= self.belief_timeout_ms {
            return Err(format!(
                "belief_wait_ms ({}) must be below belief_timeout_ms ({}): a belief waited for \
                 that long is stale already",
                self.belief_wait_ms, self.belief_timeout_ms
            ));
        }
        if self.qos_depth == 0 {
            return Err("qos_depth must be at least 1".into());
        }
        let c = &self.cola;
        if !c.alpha.is_finite() {
            return Err(format!("cola.alpha must be finite, got {}", c.alpha));
        }
        if c.window_length == 0 {
            return Err("cola.window_length must be at least 1".into());
        }
        if c.draws == 0 {
            return Err("cola.draws must be at least 1".into());
        }
        if let Some(shield) = self.safety.shield() {
            let scenario = lkmrl_sim::ScenarioConfig::default();
            lkmrl_agent::Shield::new(&scenario, shield).map_err(|e| e.to_string())?;
        }
        if self.markers.period_ms == 0 {
            return Err("markers.period_ms must be at least 1".into());
        }
        positive("rule.target_speed", self.rule.target_speed as f64)?;
        positive("autoware.target_speed", self.autoware.target_speed as f64)?;
        validate_test_speed(self.test_speed_kmh)?;
        if !(self.rule.margin_m.is_finite() && self.rule.margin_m >= 0.0) {
            return Err(format!(
                "rule.margin_m must be >= 0, got {}",
                self.rule.margin_m
            ));
        }
        self.diagnostics.validate()
    }
}
