//! The simulator node's logic without DDS: episodes of the sim crate's
//! street scene (the scenario file's pedestrians and occluders; the SPEC's
//! one jaywalker without them), each pedestrian with the model of the file
//! or of the episode schedule, the command bookkeeping of both modes, the
//! per-episode record, and [`SimRun`] — the whole run as a state machine
//! the binary drives with received messages and deadlines (and tests drive
//! without DDS).

use crate::config::{MixOrder, PedModel, SimMode, SimulatorParams};
use crate::report::{EpisodeOutcome, EpisodeRecord, Summary, SummaryBuilder};
use crate::scene_msg;
use lkmrl_agent::{ActionSelection, PolicyAgent, PolicyNet};
use lkmrl_msgs::{
    ControlCommand, EpisodeStatus, Header, Observation as ObservationMsg, PedestrianBelief,
    PedestrianBeliefArray, Scene as SceneMsg, Time,
};
use lkmrl_sim::{
    derive_seed, Action, Agent, Curb, Motion, Outcome, PedestrianModel, ScenarioConfig, Scene,
    ScenePedestrian, SceneSnapshot, SimRng, MAX_PEDESTRIANS,
};
use rand::{Rng, SeedableRng};
use std::collections::{BTreeMap, VecDeque};
use std::time::Duration;

/// Which pedestrian model each episode uses.
#[derive(Debug, Clone)]
pub struct ModelSchedule {
    models: Vec<PedModel>,
    order: MixOrder,
    seed: u64,
}

impl ModelSchedule {
    /// Episodes draw from `models` (one model: every episode) in `order`.
    pub fn new(models: Vec<PedModel>, order: MixOrder, seed: u64) -> Self {
        assert!(!models.is_empty(), "a schedule needs at least one model");
        Self {
            models,
            order,
            seed,
        }
    }

    /// The model of episode `k`.
    pub fn model(&self, k: u32) -> PedModel {
        let i = match self.order {
            MixOrder::Cycle => k as usize % self.models.len(),
            MixOrder::Random => {
                let mut rng = SimRng::seed_from_u64(derive_seed(self.seed ^ 0x6d69_7800, k as u64));
                rng.random_range(0..self.models.len())
            }
        };
        self.models[i]
    }

    pub fn models(&self) -> &[PedModel] {
        &self.models
    }
}

/// Builds the pedestrian agent of a model (the level-1 pedestrian needs
/// its network).
pub fn pedestrian_agent(
    model: PedestrianModel,
    scenario: &ScenarioConfig,
    level1: Option<&PolicyNet>,
) -> anyhow::Result<Box<dyn Agent>> {
    if model == PedestrianModel::Level1 {
        let net = level1
            .ok_or_else(|| anyhow::anyhow!("pedestrian model level1 needs its model file"))?;
        return Ok(Box::new(PolicyAgent::new(
            net.clone(),
            model.name(),
            ActionSelection::Sample,
        )));
    }
    // Every other model is the sim crate's own agent.
    match model.agent(scenario) {
        Some(agent) => Ok(agent),
        None => anyhow::bail!("pedestrian model {model} has no agent of its own"),
    }
}

/// The model of each pedestrian of `scenario`'s scene in an episode whose
/// schedule gives `scheduled`: its own from the scene file, else that one.
pub fn pedestrian_models(scenario: &ScenarioConfig, scheduled: PedModel) -> Vec<PedestrianModel> {
    ScenePedestrian::layout(scenario)
        .iter()
        .map(|p| p.model.unwrap_or(scheduled.sim_model()))
        .collect()
}

/// Whether any episode of `p` on `scenario` has a level-1 pedestrian (its
/// model file must then be loaded).
pub fn uses_level1(p: &SimulatorParams, scenario: &ScenarioConfig) -> bool {
    p.models()
        .into_iter()
        .any(|m| pedestrian_models(scenario, m).contains(&PedestrianModel::Level1))
}

/// `pedestrian_model` of a scene: the models in track order, joined by
/// commas (one name for the paper's single pedestrian).
pub fn models_name(models: &[PedestrianModel]) -> String {
    models
        .iter()
        .map(|m| m.name())
        .collect::<Vec<_>>()
        .join(",")
}

/// How a received command relates to the step the simulator waits on.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CommandMatch {
    /// For the current episode and step.
    Current,
    /// For an earlier step of this episode (arrived after its deadline).
    Late,
    /// For a later step (cannot happen with one simulator; ignored).
    Early,
    /// For another episode.
    OtherEpisode,
}

pub fn classify_command(cmd: &ControlCommand, episode: u32, step: u32) -> CommandMatch {
    if cmd.episode_id != episode {
        CommandMatch::OtherEpisode
    } else if cmd.step == step {
        CommandMatch::Current
    } else if cmd.step < step {
        CommandMatch::Late
    } else {
        CommandMatch::Early
    }
}

/// Decodes a command's action; `None` for an unknown code.
pub fn command_action(cmd: &ControlCommand) -> Option<Action> {
    Action::from_code(cmd.action)
}

/// The action a vehicle applies after the steps `cmd` covers: its plan's;
/// BRAKE for an unknown code, and for a sender that filled neither plan
/// field (`hold_steps` 0: its `plan_action` 0 would read as CRUISE).
pub fn plan_action(cmd: &ControlCommand) -> Action {
    match cmd.hold_steps {
        0 => Action::Decelerate,
        _ => Action::from_code(cmd.plan_action).unwrap_or(Action::Decelerate),
    }
}

/// Real-time mode: the command applied at a tick. The latest command holds
/// for the `hold_steps` steps it covers; after them its plan's action (the
/// one the shield verified it with) continues until a fresh command
/// arrives (docs/safety.md, "Commands that come late").
#[derive(Debug, Clone, Default)]
pub struct HeldCommand {
    latest: Option<Held>,
}

#[derive(Debug, Clone, Copy)]
struct Held {
    episode: u32,
    step: u32,
    action: Action,
    plan_action: Action,
    hold_steps: u32,
}

impl HeldCommand {
    /// Remembers `cmd` if it is for `episode` and not older than the one held.
    pub fn offer(&mut self, cmd: &ControlCommand, episode: u32) -> bool {
        let Some(action) = command_action(cmd) else {
            return false;
        };
        if cmd.episode_id != episode {
            return false;
        }
        match self.latest {
            Some(h) if h.episode == episode && h.step > cmd.step => false,
            _ => {
                self.latest = Some(Held {
                    episode,
                    step: cmd.step,
                    action,
                    plan_action: plan_action(cmd),
                    hold_steps: u32::from(cmd.hold_steps.max(1)),
                });
                true
            }
        }
    }

    /// At the tick ending step `step`: the action to apply and whether the
    /// command for `step` itself arrived in time (else a missed deadline).
    pub fn at_tick(&self, episode: u32, step: u32, default: Action) -> (Action, bool) {
        match self.latest {
            Some(h) if h.episode == episode => {
                let covered = step < h.step.saturating_add(h.hold_steps);
                (
                    if covered { h.action } else { h.plan_action },
                    h.step == step,
                )
            }
            _ => (default, false),
        }
    }

    pub fn clear(&mut self) {
        self.latest = None;
    }
}

/// One episode in progress.
pub struct SimCore {
    scenario: ScenarioConfig,
    scene: Scene,
    /// One agent per pedestrian of the scene, in track order.
    pedestrians: Vec<Box<dyn Agent>>,
    rng: SimRng,
    episode_id: u32,
    seed: u64,
    /// The schedule's model of this episode (pedestrians without one of
    /// their own in the scene file have it).
    model: PedModel,
    /// Each pedestrian's model, in track order.
    models: Vec<PedestrianModel>,
    snapshot: SceneSnapshot,
    outcome: Option<Outcome>,
    /// The scenario's road without pedestrians and parked vehicles (a
    /// protocol run's time-lost reference).
    empty_road: bool,
    missed_deadlines: u32,
    record: EpisodeRecord,
    sim_time_ns: i64,
}

/// `pedestrian_model` of an empty-road episode (a protocol run's
/// reference drive: no pedestrians).
pub const EMPTY_ROAD: &str = "empty_road";

impl SimCore {
    pub fn new(scenario: &ScenarioConfig) -> Self {
        Self::with_scene(scenario, Scene::new(scenario), false)
    }

    /// `scenario`'s road without pedestrians and parked vehicles — the
    /// empty road `lkmrl-train protocol` times the car on.
    pub fn empty_road(scenario: &ScenarioConfig) -> Self {
        let mut bare = scenario.clone();
        bare.occluders.clear();
        let scene = Scene::with_layout(&bare, Vec::new());
        Self::with_scene(&bare, scene, true)
    }

    fn with_scene(scenario: &ScenarioConfig, scene: Scene, empty_road: bool) -> Self {
        Self {
            scenario: scenario.clone(),
            pedestrians: Vec::with_capacity(scene.len()),
            models: Vec::with_capacity(scene.len()),
            scene,
            rng: SimRng::seed_from_u64(0),
            episode_id: 0,
            seed: 0,
            model: PedModel::Level0Type1,
            snapshot: SceneSnapshot::default(),
            outcome: None,
            empty_road,
            missed_deadlines: 0,
            record: EpisodeRecord::default(),
            sim_time_ns: 0,
        }
    }

    pub fn scenario(&self) -> &ScenarioConfig {
        &self.scenario
    }

    /// The scene (its pedestrians' and the car's states).
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Each pedestrian's model, in track order.
    pub fn models(&self) -> &[PedestrianModel] {
        &self.models
    }

    /// Starts episode `episode_id` (seeded `seed`) with one agent per
    /// pedestrian (`pedestrians[i]`: pedestrian i's model and agent;
    /// `model` is the schedule's).
    pub fn begin(
        &mut self,
        episode_id: u32,
        seed: u64,
        model: PedModel,
        pedestrians: Vec<(PedestrianModel, Box<dyn Agent>)>,
    ) {
        debug_assert_eq!(pedestrians.len(), self.scene.len());
        self.models.clear();
        self.pedestrians.clear();
        for (m, mut agent) in pedestrians {
            agent.reset();
            self.models.push(m);
            self.pedestrians.push(agent);
        }
        self.rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
        self.scene.reset(seed);
        self.episode_id = episode_id;
        self.seed = seed;
        self.model = model;
        self.outcome = None;
        self.missed_deadlines = 0;
        self.sim_time_ns = 0;
        self.record = EpisodeRecord {
            episode_id,
            seed,
            pedestrian_model: if self.empty_road {
                EMPTY_ROAD.into()
            } else {
                models_name(&self.models)
            },
            ..EpisodeRecord::default()
        };
    }

    /// Current step (0 after `begin`).
    pub fn step_index(&self) -> u32 {
        self.scene.steps()
    }

    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    /// Applies the car's action (each pedestrian acts on its own
    /// observation of the same step) and returns the outcome if the
    /// episode ended.
    pub fn step(&mut self, car: Action) -> Option<Outcome> {
        if self.outcome.is_some() {
            return self.outcome;
        }
        let mut actions = [Action::Cruise; MAX_PEDESTRIANS];
        for (i, agent) in self.pedestrians.iter_mut().enumerate() {
            actions[i] = agent.act(&self.scene.observation(i), &mut self.rng).action;
        }
        let result = self.scene.step(car, &actions[..self.pedestrians.len()]);
        self.sim_time_ns += (self.scenario.dt as f64 * 1e9).round() as i64;
        self.outcome = result.outcome;
        self.outcome
    }

    fn header(&self) -> Header {
        // Simulation time since the episode start; frame along the road.
        Header::new(Time::from_nanos(self.sim_time_ns), "road")
    }

    /// The 12-value observation message of the current step: only for the
    /// paper's scene, the one those values describe completely (one
    /// pedestrian crossing from the near curb on the scenario's crossing
    /// line, no larger than the scenario's pedestrian, no parked vehicles).
    /// In any other scene a policy deciding on them would not see the parked
    /// vehicles (nor the phantoms behind them), the line or the size: only
    /// the scene message is published.
    pub fn observation_msg(&self) -> Option<ObservationMsg> {
        let paper_scene = match self.scene.pedestrians() {
            [p] => {
                let spec = &self.scenario.pedestrian;
                p.motion
                    == (Motion::Crossing {
                        x: spec.crossing_x,
                        from: Curb::Near,
                    })
                    && p.radius <= spec.radius
                    && self.scene.occluders().is_empty()
            }
            _ => false,
        };
        paper_scene.then(|| {
            ObservationMsg::from_values(
                self.header(),
                self.episode_id,
                self.step_index(),
                &self.scene.observation(0),
            )
        })
    }

    /// The scene message of the current step: every pedestrian, `observed`
    /// as the car's front sees it.
    pub fn scene_msg(&mut self) -> SceneMsg {
        self.scene
            .snapshot_into(self.episode_id, &mut self.snapshot);
        scene_msg::scene_msg(&self.snapshot, &self.scenario, self.header())
    }

    /// The status message now (RUNNING, or the outcome once ended).
    pub fn status_msg(&self) -> EpisodeStatus {
        let outcome = match self.outcome {
            None => EpisodeStatus::RUNNING,
            Some(Outcome::Collision) => EpisodeStatus::COLLISION,
            Some(Outcome::Arrived) => EpisodeStatus::ARRIVED,
            Some(Outcome::Timeout) => EpisodeStatus::TIMEOUT,
        };
        let ttd = if self.outcome == Some(Outcome::Arrived) {
            self.scene.steps() as f32 * self.scenario.dt
        } else {
            f32::NAN
        };
        let min_distance = if self.outcome == Some(Outcome::Collision) {
            0.0
        } else {
            self.scene.min_clearance().max(0.0)
        };
        EpisodeStatus {
            header: self.header(),
            episode_id: self.episode_id,
            step: self.step_index(),
            outcome,
            car_return: self.scene.car_return(),
            ped_return: self.scene.pedestrian_returns().iter().sum(),
            time_to_destination: ttd,
            mean_car_speed: self.scene.mean_car_speed(),
            min_distance,
            pedestrian_model: self.record.pedestrian_model.clone(),
            missed_deadlines: self.missed_deadlines,
            safety_overrides: self.record.safety_overrides,
            shield_overrides: self.record.shield_overrides,
            assumption_violations: self.record.assumption_violations,
            belief_fallback_steps: self.record.belief_fallback_steps,
        }
    }

    /// Counts a command received for this episode.
    pub fn note_command(&mut self, cmd: &ControlCommand, round_trip_us: Option<f64>) {
        let r = &mut self.record;
        r.commands += 1;
        if command_action(cmd).is_none() {
            r.unknown_actions += 1;
        }
        r.cola_updates = r.cola_updates.max(cmd.cola_updates);
        if cmd.safety_override {
            r.safety_overrides += 1;
        }
        if matches!(
            cmd.override_kind,
            ControlCommand::OVERRIDE_SHIELD
                | ControlCommand::OVERRIDE_ASSUMPTION_VIOLATION
                | ControlCommand::OVERRIDE_NO_SAFE_ACTION
        ) {
            r.shield_overrides += 1;
        }
        if cmd.override_kind == ControlCommand::OVERRIDE_ASSUMPTION_VIOLATION {
            r.assumption_violations += 1;
        }
        if cmd.belief_fallback {
            r.belief_fallback_steps += 1;
        }
        if cmd.decision_latency_us.is_finite() && cmd.decision_latency_us >= 0.0 {
            r.decision_latency_us.push(cmd.decision_latency_us as f64);
        }
        if let Some(rtt) = round_trip_us {
            r.round_trip_us.push(rtt);
        }
    }

    /// The finished record (`interrupted` when the episode did not end).
    pub fn finish_record(&mut self) -> EpisodeRecord {
        let status = self.status_msg();
        let r = &mut self.record;
        r.outcome = match self.outcome {
            None => EpisodeOutcome::Interrupted,
            Some(o) => EpisodeOutcome::from(o),
        };
        r.steps = status.step;
        r.car_return = status.car_return as f64;
        r.ped_return = status.ped_return as f64;
        r.time_to_destination = status
            .time_to_destination
            .is_finite()
            .then_some(status.time_to_destination as f64);
        r.mean_car_speed = status.mean_car_speed as f64;
        r.min_distance = status.min_distance as f64;
        // km/h as the offline runner computes it (f32), for equal figures.
        r.impact_speed_kmh = (self.outcome == Some(Outcome::Collision))
            .then(|| (self.scene.car().speed * 3.6) as f64);
        let clearance = self.scene.min_clearance();
        r.min_clearance = clearance.is_finite().then_some(clearance as f64);
        r.missed_deadlines = self.missed_deadlines;
        r.clone()
    }
}

/// Room made for a model name in [`BeliefTally`] (the longest shipped
/// name, `adversary_greedy`, has 16 bytes).
pub const NAME_CAPACITY: usize = 32;

/// Belief messages seen per episode (they may arrive after the episode's
/// record was closed; merged at the end). Tallying a message allocates
/// nothing once the episode's first has been seen: the newest message's
/// names are copied into the buffers of the one before, made room for
/// [`NAME_CAPACITY`] bytes each (longer names grow them once).
#[derive(Debug, Clone, Default)]
pub struct BeliefTally {
    pub beliefs: u32,
    pub correct: u32,
    /// Step of the newest message and its most likely model per track
    /// (`-` for a track without a belief).
    last_step: Option<u32>,
    last: Vec<String>,
}

impl BeliefTally {
    /// A single pedestrian's belief against its `truth` model.
    pub fn add(&mut self, msg: &PedestrianBelief, truth: &str) {
        self.beliefs += 1;
        if msg.most_likely == truth {
            self.correct += 1;
        }
        if self.take_if_newest(msg.step) {
            self.set_last(1, |_| msg.most_likely.as_str());
        }
    }

    /// The beliefs of a scene: each seen track's against its pedestrian's
    /// model (`truth[track]`); the last is the tracks' most likely models in
    /// track order.
    pub fn add_tracks(&mut self, msg: &PedestrianBeliefArray, truth: &[String]) {
        for b in msg.beliefs.iter().filter(|b| b.seen) {
            self.beliefs += 1;
            if truth.get(b.track_id as usize) == Some(&b.most_likely) {
                self.correct += 1;
            }
        }
        if self.take_if_newest(msg.step) {
            self.set_last(truth.len(), |k| {
                msg.beliefs
                    .iter()
                    .find(|b| b.track_id as usize == k)
                    .map_or("-", |b| b.most_likely.as_str())
            });
        }
    }

    /// Whether `step` is the newest seen so far; if so, remembers it.
    fn take_if_newest(&mut self, step: u32) -> bool {
        let newest = self.last_step.is_none_or(|s| step >= s);
        if newest {
            self.last_step = Some(step);
        }
        newest
    }

    fn set_last<'a>(&mut self, tracks: usize, name: impl Fn(usize) -> &'a str) {
        self.last
            .resize_with(tracks, || String::with_capacity(NAME_CAPACITY));
        for (k, slot) in self.last.iter_mut().enumerate() {
            slot.clear();
            slot.push_str(name(k));
        }
    }

    /// The tallies into the episode's record; the final belief is joined
    /// like [`models_name`], so it equals the episode's `pedestrian_model`
    /// when every track's is right.
    pub fn apply_to(&self, record: &mut EpisodeRecord) {
        record.beliefs = self.beliefs;
        record.beliefs_correct = self.correct;
        record.final_belief = self.last_step.map(|_| self.last.join(","));
    }
}

/// The timing and episode settings of a run (from the parameters).
#[derive(Debug, Clone, PartialEq)]
pub struct RunSettings {
    pub mode: SimMode,
    /// Episodes to run; 0 runs until stopped.
    pub episodes: u32,
    /// Base seed: episode k is seeded `derive_seed(seed, k)`.
    pub seed: u64,
    /// Lock-step: how long to wait for the command of a step.
    pub step_timeout: Duration,
    /// Real time: the step period.
    pub period: Duration,
    pub default_action: Action,
    /// A RUNNING status every this many steps (0 = only start and end).
    pub status_period: u32,
    pub episode_gap: Duration,
    /// After the last episode: keep collecting late beliefs this long.
    pub final_drain: Duration,
}

impl RunSettings {
    pub fn from_params(p: &SimulatorParams) -> Self {
        Self {
            mode: p.mode,
            episodes: p.episodes,
            seed: p.seed,
            step_timeout: Duration::from_millis(p.step_timeout_ms),
            period: Duration::from_secs_f64(1.0 / p.rate_hz),
            default_action: p.default_action.action(),
            status_period: p.status_period_steps,
            episode_gap: Duration::from_millis(p.episode_gap_ms),
            final_drain: Duration::from_millis(p.final_drain_ms),
        }
    }
}

/// What the node must do after an event.
#[derive(Debug, Clone, PartialEq)]
pub enum Output {
    /// The 12-value observation (scenes of one pedestrian only).
    Observation(ObservationMsg),
    /// The scene of every step.
    Scene(SceneMsg),
    Status(EpisodeStatus),
    /// An episode ended (or was interrupted): log its line.
    EpisodeDone(EpisodeRecord),
    /// Something the log should say (missed deadline, a lagging real-time
    /// loop, a command with an unknown action code).
    Log(tracing::Level, String),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// Not started yet.
    Idle,
    /// An episode is running: the observation of the current step went out
    /// at `sent`; the step's command is due by `deadline` (lock-step) or the
    /// step ends at the tick `deadline` (real time).
    Stepping {
        sent: Duration,
        deadline: Duration,
    },
    /// Between two episodes until `until`.
    Gap {
        until: Duration,
    },
    /// After the last episode, reading late beliefs until `until`.
    Drain {
        until: Duration,
    },
    Done,
}

/// Counts of a run so far (for the diagnostics).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SimProgress {
    /// Episodes that ended (interrupted ones included).
    pub episodes_completed: u64,
    pub collisions: u64,
    pub arrivals: u64,
    pub timeouts: u64,
    /// Missed deadlines of every episode, the running one included.
    pub missed_deadlines: u64,
    /// (episode, step, true pedestrian models as in `pedestrian_model`)
    /// while an episode runs.
    pub current: Option<(u32, u32, String)>,
}

/// Closed episodes that still take late beliefs before they are folded into
/// the summary (a belief later than this is not counted).
pub const LATE_BELIEF_EPISODES: usize = 2;

/// The whole simulator run as a state machine: [`start`](SimRun::start),
/// then feed it every received command and belief and every passed
/// [`deadline`](SimRun::deadline), and publish what it outputs. Time is a
/// [`Duration`] since any fixed origin.
pub struct SimRun {
    settings: RunSettings,
    scenario: ScenarioConfig,
    level1: Option<PolicyNet>,
    schedule: ModelSchedule,
    sim: SimCore,
    /// A protocol run (`test_speed_kmh`): the other road of the episode
    /// pairs (test scene, empty road), swapped with `sim` per episode.
    other_road: Option<SimCore>,
    held: HeldCommand,
    phase: Phase,
    /// Index of the episode in progress (or the next one).
    episode: u32,
    /// Episodes closed recently, not yet in the summary: their beliefs may
    /// still arrive ([`LATE_BELIEF_EPISODES`]).
    pending: VecDeque<EpisodeRecord>,
    summary: SummaryBuilder,
    /// True model of each pedestrian of the episodes still taking beliefs.
    /// The true model names of each running episode's pedestrians.
    truth: BTreeMap<u32, Vec<String>>,
    tallies: BTreeMap<u32, BeliefTally>,
    other_episode_commands: u64,
    /// When the last episode ended (before the drain).
    episodes_ended_at: Option<Duration>,
    /// Totals of the closed episodes.
    closed: SimProgress,
}

impl SimRun {
    /// Checks that every model an episode can give a pedestrian builds (a
    /// missing level-1 model fails here, not mid-run).
    pub fn new(
        p: &SimulatorParams,
        scenario: ScenarioConfig,
        level1: Option<PolicyNet>,
    ) -> anyhow::Result<Self> {
        let models = p.models();
        for &m in &models {
            for model in pedestrian_models(&scenario, m) {
                pedestrian_agent(model, &scenario, level1.as_ref())?;
            }
        }
        Ok(Self {
            settings: RunSettings::from_params(p),
            schedule: ModelSchedule::new(models, p.mix_order, p.seed),
            sim: SimCore::new(&scenario),
            other_road: (p.test_speed_kmh > 0.0).then(|| SimCore::empty_road(&scenario)),
            scenario,
            level1,
            held: HeldCommand::default(),
            phase: Phase::Idle,
            episode: 0,
            pending: VecDeque::new(),
            summary: SummaryBuilder::default(),
            truth: BTreeMap::new(),
            tallies: BTreeMap::new(),
            other_episode_commands: 0,
            episodes_ended_at: None,
            closed: SimProgress::default(),
        })
    }

    /// When the last episode ended or was interrupted (the run's wall time
    /// without the final drain).
    pub fn episodes_ended_at(&self) -> Option<Duration> {
        self.episodes_ended_at
    }

    pub fn settings(&self) -> &RunSettings {
        &self.settings
    }

    /// Begins the first episode.
    pub fn start(&mut self, now: Duration, out: &mut Vec<Output>) {
        if self.phase == Phase::Idle {
            self.begin_episode(now, out);
        }
    }

    /// When the next deadline (command due, tick, end of a pause) is; `None`
    /// once done.
    pub fn deadline(&self) -> Option<Duration> {
        match self.phase {
            Phase::Stepping { deadline, .. } => Some(deadline),
            Phase::Gap { until } | Phase::Drain { until } => Some(until),
            Phase::Idle | Phase::Done => None,
        }
    }

    pub fn is_done(&self) -> bool {
        self.phase == Phase::Done
    }

    /// Totals so far, the running episode included.
    pub fn progress(&self) -> SimProgress {
        let mut p = self.closed.clone();
        if let Phase::Stepping { .. } = self.phase {
            p.missed_deadlines += u64::from(self.sim.missed_deadlines);
            p.current = Some((
                self.sim.episode_id,
                self.sim.step_index(),
                self.sim.record.pedestrian_model.clone(),
            ));
        }
        p
    }

    /// Commands received for an episode other than the current one.
    pub fn other_episode_commands(&self) -> u64 {
        self.other_episode_commands
    }

    fn more_episodes(&self) -> bool {
        self.settings.episodes == 0 || self.episode < self.settings.episodes
    }

    fn begin_episode(&mut self, now: Duration, out: &mut Vec<Output>) {
        let k = self.episode;
        let model = self.schedule.model(k);
        // A protocol run: run r is episode 2r on its test scene and 2r + 1
        // on the empty road, both seeded as the offline runner's run r.
        let (run, empty_road) = match &mut self.other_road {
            Some(other) => {
                if self.sim.empty_road != (k % 2 == 1) {
                    std::mem::swap(&mut self.sim, other);
                }
                (k / 2, self.sim.empty_road)
            }
            None => (k, false),
        };
        let seed = derive_seed(self.settings.seed, run as u64);
        let models = if empty_road {
            Vec::new()
        } else {
            pedestrian_models(&self.scenario, model)
        };
        // Checked in `new`: every model an episode can give builds.
        let agents: anyhow::Result<Vec<_>> = models
            .into_iter()
            .map(|m| {
                Ok((
                    m,
                    pedestrian_agent(m, &self.scenario, self.level1.as_ref())?,
                ))
            })
            .collect();
        let agents = match agents {
            Ok(a) => a,
            Err(e) => {
                out.push(Output::Log(tracing::Level::ERROR, format!("{e:#}")));
                self.phase = Phase::Done;
                return;
            }
        };
        self.sim.begin(k, seed, model, agents);
        self.held.clear();
        let names = self.sim.models().iter().map(|m| m.name().into_owned());
        self.truth.insert(k, names.collect());
        out.push(Output::Status(self.sim.status_msg()));
        self.publish_step(now, out, now + self.first_wait());
    }

    /// Lock-step: the command timeout; real time: one period.
    fn first_wait(&self) -> Duration {
        match self.settings.mode {
            SimMode::Lockstep => self.settings.step_timeout,
            SimMode::Realtime => self.settings.period,
        }
    }

    fn publish_step(&mut self, now: Duration, out: &mut Vec<Output>, deadline: Duration) {
        // A protocol run publishes scenes only: the policy then decides on
        // the scene view (parked vehicles included) the offline runner
        // decides on, not on the paper's 12 values of its one pedestrian.
        let protocol = self.other_road.is_some();
        if let Some(obs) = self.sim.observation_msg().filter(|_| !protocol) {
            out.push(Output::Observation(obs));
        }
        out.push(Output::Scene(self.sim.scene_msg()));
        self.phase = Phase::Stepping {
            sent: now,
            deadline,
        };
    }

    /// A received command.
    pub fn on_command(&mut self, cmd: &ControlCommand, now: Duration, out: &mut Vec<Output>) {
        let Phase::Stepping { sent, .. } = self.phase else {
            return; // between episodes or done: nothing waits for it
        };
        let step = self.sim.step_index();
        let m = classify_command(cmd, self.sim.episode_id, step);
        let rtt = (m == CommandMatch::Current).then(|| (now - sent).as_secs_f64() * 1e6);
        match m {
            CommandMatch::OtherEpisode => {
                self.other_episode_commands += 1;
                return;
            }
            CommandMatch::Late => {
                self.sim.record.late_commands += 1;
                self.sim.note_command(cmd, None);
            }
            CommandMatch::Early => {
                self.sim.record.early_commands += 1;
                self.sim.note_command(cmd, None);
            }
            CommandMatch::Current => self.sim.note_command(cmd, rtt),
        }
        match self.settings.mode {
            SimMode::Realtime => {
                self.held.offer(cmd, self.sim.episode_id);
            }
            SimMode::Lockstep if m == CommandMatch::Current => {
                let action = match command_action(cmd) {
                    Some(action) => action,
                    None => {
                        let default = self.settings.default_action;
                        let message = format!(
                            "command has unknown action code {}; applying {} (a missed deadline)",
                            cmd.action,
                            default.car_command_name()
                        );
                        self.count_missed_deadline(message, out);
                        default
                    }
                };
                self.advance(action, now, out);
            }
            SimMode::Lockstep => {}
        }
    }

    /// A received belief (tallied against the episode's true model; in
    /// scenes of several pedestrians the per-track beliefs are tallied).
    pub fn on_belief(&mut self, b: &PedestrianBelief) {
        if let Some([truth]) = self.truth.get(&b.episode_id).map(Vec::as_slice) {
            self.tallies.entry(b.episode_id).or_default().add(b, truth);
        }
    }

    /// Received per-track beliefs (tallied per track against each
    /// pedestrian's model, for scenes of other than one pedestrian: with
    /// one, the single belief is, as without scenes).
    pub fn on_beliefs(&mut self, b: &PedestrianBeliefArray) {
        match self.truth.get(&b.episode_id) {
            Some(truth) if truth.len() != 1 => {
                self.tallies
                    .entry(b.episode_id)
                    .or_default()
                    .add_tracks(b, truth);
            }
            _ => {}
        }
    }

    /// Counts a missed deadline of the current step and logs `message`
    /// about it: the episode's first at WARN, the others at DEBUG.
    fn count_missed_deadline(&mut self, message: String, out: &mut Vec<Output>) {
        self.sim.missed_deadlines += 1;
        let level = if self.sim.missed_deadlines == 1 {
            tracing::Level::WARN
        } else {
            tracing::Level::DEBUG
        };
        out.push(Output::Log(
            level,
            format!(
                "episode {} step {}: {message}",
                self.sim.episode_id,
                self.sim.step_index()
            ),
        ));
    }

    /// The deadline passed (call when `now >= deadline()`).
    pub fn on_deadline(&mut self, now: Duration, out: &mut Vec<Output>) {
        match self.phase {
            Phase::Stepping { deadline, .. } if now >= deadline => match self.settings.mode {
                SimMode::Lockstep => {
                    let message = format!(
                        "no command within {} ms; applying {} \
                         (missed deadline; further ones this episode at debug level)",
                        self.settings.step_timeout.as_millis(),
                        self.settings.default_action.car_command_name()
                    );
                    self.count_missed_deadline(message, out);
                    self.advance(self.settings.default_action, now, out);
                }
                SimMode::Realtime => {
                    let step = self.sim.step_index();
                    let (action, on_time) =
                        self.held
                            .at_tick(self.sim.episode_id, step, self.settings.default_action);
                    if !on_time {
                        let message = format!(
                            "no command for the step by its tick; applying {} (missed \
                             deadline; further ones this episode at debug level, all counted)",
                            action.car_command_name()
                        );
                        self.count_missed_deadline(message, out);
                    }
                    self.advance(action, now, out);
                }
            },
            Phase::Gap { until } if now >= until => self.begin_episode(now, out),
            Phase::Drain { until } if now >= until => self.phase = Phase::Done,
            _ => {}
        }
    }

    /// Applies the car's action for the current step, then publishes the
    /// next observation or ends the episode.
    fn advance(&mut self, action: Action, now: Duration, out: &mut Vec<Output>) {
        let previous_deadline = match self.phase {
            Phase::Stepping { deadline, .. } => deadline,
            _ => now,
        };
        if self.sim.step(action).is_some() {
            self.finish_episode(now, out);
            return;
        }
        let step = self.sim.step_index();
        if self.settings.status_period > 0 && step.is_multiple_of(self.settings.status_period) {
            out.push(Output::Status(self.sim.status_msg()));
        }
        let deadline = match self.settings.mode {
            SimMode::Lockstep => now + self.settings.step_timeout,
            SimMode::Realtime => {
                let period = self.settings.period;
                let next = previous_deadline + period;
                if next + period < now {
                    out.push(Output::Log(
                        tracing::Level::WARN,
                        format!(
                            "real-time loop is {} ms behind; skipping ahead",
                            (now - next).as_millis()
                        ),
                    ));
                    now + period
                } else {
                    next
                }
            }
        };
        self.publish_step(now, out, deadline);
    }

    fn finish_episode(&mut self, now: Duration, out: &mut Vec<Output>) {
        out.push(Output::Status(self.sim.status_msg()));
        self.close_record(out);
        self.episode += 1;
        if !self.more_episodes() {
            self.episodes_ended_at = Some(now);
        }
        self.phase = if !self.more_episodes() {
            if self.settings.final_drain > Duration::ZERO {
                Phase::Drain {
                    until: now + self.settings.final_drain,
                }
            } else {
                Phase::Done
            }
        } else if self.settings.episode_gap > Duration::ZERO {
            Phase::Gap {
                until: now + self.settings.episode_gap,
            }
        } else {
            self.begin_episode(now, out);
            return;
        };
    }

    fn close_record(&mut self, out: &mut Vec<Output>) {
        let mut record = self.sim.finish_record();
        let c = &mut self.closed;
        c.episodes_completed += 1;
        c.missed_deadlines += u64::from(record.missed_deadlines);
        match record.outcome {
            EpisodeOutcome::Collision => c.collisions += 1,
            EpisodeOutcome::Arrived => c.arrivals += 1,
            EpisodeOutcome::Timeout => c.timeouts += 1,
            EpisodeOutcome::Running | EpisodeOutcome::Interrupted => {}
        }
        if let Some(t) = self.tallies.get(&record.episode_id) {
            t.apply_to(&mut record);
        }
        out.push(Output::EpisodeDone(record.clone()));
        self.pending.push_back(record);
        while self.pending.len() > LATE_BELIEF_EPISODES {
            if let Some(mut r) = self.pending.pop_front() {
                if let Some(t) = self.tallies.remove(&r.episode_id) {
                    t.apply_to(&mut r);
                }
                self.truth.remove(&r.episode_id);
                self.summary.add(r);
            }
        }
    }

    /// Entries held for the summary and late beliefs; bounded however many
    /// episodes run (checked by the memory test).
    pub fn retained(&self) -> usize {
        self.pending.len() + self.truth.len() + self.tallies.len() + self.summary.retained()
    }

    /// A stop request: an episode in progress ends as interrupted (its
    /// RUNNING status goes out); no drain.
    pub fn stop(&mut self, now: Duration, out: &mut Vec<Output>) {
        if let Phase::Stepping { .. } = self.phase {
            out.push(Output::Status(self.sim.status_msg()));
            self.close_record(out);
        }
        self.episodes_ended_at.get_or_insert(now);
        self.phase = Phase::Done;
    }

    /// The summary so far (late beliefs included).
    pub fn summary(&self, wall_time_s: f64) -> Summary {
        let mut summary = self.summary.clone();
        for r in &self.pending {
            let mut r = r.clone();
            if let Some(t) = self.tallies.get(&r.episode_id) {
                t.apply_to(&mut r);
            }
            summary.add(r);
        }
        let mut s = summary.summary(self.settings.mode.name(), wall_time_s);
        s.other_episode_commands = self.other_episode_commands;
        s
    }
}

/// The run from the parameters: scenario, models (a missing or corrupt
/// file refuses start-up before the node joins the network).
pub fn prepare(p: &SimulatorParams) -> anyhow::Result<SimRun> {
    let scenario = crate::models::load_node_scenario(&p.scenario_file, p.test_speed_kmh)?;
    let level1 = if uses_level1(p, &scenario) {
        let (net, meta) = crate::models::load_level1_pedestrian(&p.level1_pedestrian_model)?;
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
