//! The simulator node's logic without DDS: episodes of the sim crate's
//! scenario with a configured pedestrian, the command bookkeeping of both
//! modes, the per-episode record, and [`SimRun`] — the whole run as a
//! state machine the binary drives with received messages and deadlines
//! (and tests drive without DDS).

use crate::config::{MixOrder, PedModel, SimMode, SimulatorParams};
use crate::report::{EpisodeOutcome, EpisodeRecord, Summary, SummaryBuilder};
use lkmrl_agent::{ActionSelection, PolicyAgent, PolicyNet};
use lkmrl_msgs::{
    ControlCommand, EpisodeStatus, Header, Observation as ObservationMsg, PedestrianBelief, Time,
};
use lkmrl_sim::{
    derive_seed, Action, Agent, Env, Level0Pedestrian, Observation, Outcome, PedestrianType,
    ScenarioConfig, SimRng,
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
}

/// Builds the pedestrian agent of a model.
pub fn pedestrian_agent(
    model: PedModel,
    scenario: &ScenarioConfig,
    level1: Option<&PolicyNet>,
) -> anyhow::Result<Box<dyn Agent>> {
    match model.level0() {
        Some(kind) => Ok(Box::new(Level0Pedestrian::new(kind, scenario))),
        None => {
            let net = level1
                .ok_or_else(|| anyhow::anyhow!("pedestrian model level1 needs its model file"))?;
            Ok(Box::new(PolicyAgent::new(
                net.clone(),
                model.name(),
                ActionSelection::Sample,
            )))
        }
    }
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

/// Real-time mode: the command applied at a tick (latest command held).
#[derive(Debug, Clone, Default)]
pub struct HeldCommand {
    latest: Option<(u32, u32, Action)>,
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
            Some((e, s, _)) if e == episode && s > cmd.step => false,
            _ => {
                self.latest = Some((episode, cmd.step, action));
                true
            }
        }
    }

    /// At the tick ending step `step`: the action to apply and whether the
    /// command for `step` itself arrived in time (else a missed deadline).
    pub fn at_tick(&self, episode: u32, step: u32, default: Action) -> (Action, bool) {
        match self.latest {
            Some((e, s, a)) if e == episode => (a, s == step),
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
    env: Env,
    pedestrian: Box<dyn Agent>,
    rng: SimRng,
    pub episode_id: u32,
    pub seed: u64,
    pub model: PedModel,
    observation: Observation,
    outcome: Option<Outcome>,
    pub missed_deadlines: u32,
    pub record: EpisodeRecord,
    sim_time_ns: i64,
}

impl SimCore {
    pub fn new(scenario: &ScenarioConfig) -> Self {
        let env = Env::new(scenario);
        Self {
            scenario: scenario.clone(),
            observation: env.observation(),
            env,
            pedestrian: Box::new(Level0Pedestrian::new(PedestrianType::Type1, scenario)),
            rng: SimRng::seed_from_u64(0),
            episode_id: 0,
            seed: 0,
            model: PedModel::Level0Type1,
            outcome: None,
            missed_deadlines: 0,
            record: EpisodeRecord::default(),
            sim_time_ns: 0,
        }
    }

    pub fn scenario(&self) -> &ScenarioConfig {
        &self.scenario
    }

    /// Starts episode `episode_id` (seeded `seed`) with `pedestrian`.
    pub fn begin(
        &mut self,
        episode_id: u32,
        seed: u64,
        model: PedModel,
        mut pedestrian: Box<dyn Agent>,
    ) {
        pedestrian.reset();
        self.pedestrian = pedestrian;
        self.rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
        self.observation = self.env.reset(seed);
        self.episode_id = episode_id;
        self.seed = seed;
        self.model = model;
        self.outcome = None;
        self.missed_deadlines = 0;
        self.sim_time_ns = 0;
        self.record = EpisodeRecord {
            episode_id,
            seed,
            pedestrian_model: model.name().to_string(),
            ..EpisodeRecord::default()
        };
    }

    /// Current step (0 after `begin`).
    pub fn step_index(&self) -> u32 {
        self.env.steps()
    }

    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    pub fn observation(&self) -> &Observation {
        &self.observation
    }

    /// Applies the car's action (the pedestrian acts on the same
    /// observation) and returns the outcome if the episode ended.
    pub fn step(&mut self, car: Action) -> Option<Outcome> {
        if self.outcome.is_some() {
            return self.outcome;
        }
        let ped = self.pedestrian.act(&self.observation, &mut self.rng);
        let result = self.env.step(car, ped.action);
        self.observation = self.env.observation();
        self.sim_time_ns += (self.scenario.dt as f64 * 1e9).round() as i64;
        self.outcome = result.outcome;
        self.outcome
    }

    fn header(&self) -> Header {
        // Simulation time since the episode start; frame along the road.
        Header::new(Time::from_nanos(self.sim_time_ns), "road")
    }

    /// The observation message of the current step.
    pub fn observation_msg(&self) -> ObservationMsg {
        ObservationMsg::from_values(
            self.header(),
            self.episode_id,
            self.step_index(),
            &self.observation,
        )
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
            self.env.steps() as f32 * self.scenario.dt
        } else {
            f32::NAN
        };
        let min_distance = if self.outcome == Some(Outcome::Collision) {
            0.0
        } else {
            self.env.min_clearance().max(0.0)
        };
        EpisodeStatus {
            header: self.header(),
            episode_id: self.episode_id,
            step: self.step_index(),
            outcome,
            car_return: self.env.car_return(),
            ped_return: self.env.pedestrian_return(),
            time_to_destination: ttd,
            mean_car_speed: self.env.mean_car_speed(),
            min_distance,
            pedestrian_model: self.model.name().to_string(),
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
        r.missed_deadlines = self.missed_deadlines;
        r.clone()
    }
}

/// Belief messages seen per episode (they may arrive after the episode's
/// record was closed; merged at the end).
#[derive(Debug, Clone, Default)]
pub struct BeliefTally {
    pub beliefs: u32,
    pub correct: u32,
    pub last: Option<(u32, String)>,
}

impl BeliefTally {
    pub fn add(&mut self, msg: &PedestrianBelief, truth: &str) {
        self.beliefs += 1;
        if msg.most_likely == truth {
            self.correct += 1;
        }
        if self.last.as_ref().is_none_or(|(s, _)| msg.step >= *s) {
            self.last = Some((msg.step, msg.most_likely.clone()));
        }
    }

    pub fn apply_to(&self, record: &mut EpisodeRecord) {
        record.beliefs = self.beliefs;
        record.beliefs_correct = self.correct;
        record.final_belief = self.last.as_ref().map(|(_, m)| m.clone());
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
    Observation(ObservationMsg),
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
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimProgress {
    /// Episodes that ended (interrupted ones included).
    pub episodes_completed: u64,
    pub collisions: u64,
    pub arrivals: u64,
    pub timeouts: u64,
    /// Missed deadlines of every episode, the running one included.
    pub missed_deadlines: u64,
    /// (episode, step, true pedestrian model) while an episode runs.
    pub current: Option<(u32, u32, PedModel)>,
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
    held: HeldCommand,
    phase: Phase,
    /// Index of the episode in progress (or the next one).
    episode: u32,
    /// Episodes closed recently, not yet in the summary: their beliefs may
    /// still arrive ([`LATE_BELIEF_EPISODES`]).
    pending: VecDeque<EpisodeRecord>,
    summary: SummaryBuilder,
    /// True model of the episodes still taking beliefs.
    truth: BTreeMap<u32, PedModel>,
    tallies: BTreeMap<u32, BeliefTally>,
    other_episode_commands: u64,
    /// When the last episode ended (before the drain).
    episodes_ended_at: Option<Duration>,
    /// Totals of the closed episodes.
    closed: SimProgress,
}

impl SimRun {
    /// Checks that every model the schedule can pick builds (a missing
    /// level-1 model fails here, not mid-run).
    pub fn new(
        p: &SimulatorParams,
        scenario: ScenarioConfig,
        level1: Option<PolicyNet>,
    ) -> anyhow::Result<Self> {
        let models = p.models();
        for &m in &models {
            pedestrian_agent(m, &scenario, level1.as_ref())?;
        }
        Ok(Self {
            settings: RunSettings::from_params(p),
            schedule: ModelSchedule::new(models, p.mix_order, p.seed),
            sim: SimCore::new(&scenario),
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
        let mut p = self.closed;
        if let Phase::Stepping { .. } = self.phase {
            p.missed_deadlines += u64::from(self.sim.missed_deadlines);
            p.current = Some((self.sim.episode_id, self.sim.step_index(), self.sim.model));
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
        let seed = derive_seed(self.settings.seed, k as u64);
        // Checked in `new`: every scheduled model builds.
        let ped = match pedestrian_agent(model, &self.scenario, self.level1.as_ref()) {
            Ok(p) => p,
            Err(e) => {
                out.push(Output::Log(tracing::Level::ERROR, format!("{e:#}")));
                self.phase = Phase::Done;
                return;
            }
        };
        self.sim.begin(k, seed, model, ped);
        self.held.clear();
        self.truth.insert(k, model);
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
        out.push(Output::Observation(self.sim.observation_msg()));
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
                let action = command_action(cmd).unwrap_or_else(|| {
                    let level = if self.sim.record.unknown_actions <= 1 {
                        tracing::Level::WARN
                    } else {
                        tracing::Level::DEBUG
                    };
                    out.push(Output::Log(
                        level,
                        format!(
                            "episode {} step {step}: command has unknown action code {}; applying {} \
                             (a missed deadline; further ones this episode at debug level)",
                            self.sim.episode_id,
                            cmd.action,
                            self.settings.default_action.car_command_name()
                        ),
                    ));
                    self.sim.missed_deadlines += 1;
                    self.settings.default_action
                });
                self.advance(action, now, out);
            }
            SimMode::Lockstep => {}
        }
    }

    /// A received belief (tallied against the episode's true model).
    pub fn on_belief(&mut self, b: &PedestrianBelief) {
        if let Some(truth) = self.truth.get(&b.episode_id) {
            self.tallies
                .entry(b.episode_id)
                .or_default()
                .add(b, truth.name());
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
