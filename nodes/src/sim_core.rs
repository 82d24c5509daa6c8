//! The simulator node's logic without DDS: episodes of the sim crate's
//! scenario with a configured pedestrian, the command bookkeeping of both
//! modes, and the per-episode record.

use crate::config::{MixOrder, LEVEL1};
use crate::report::EpisodeRecord;
use lkmrl_agent::{ActionSelection, PolicyAgent, PolicyNet};
use lkmrl_msgs::{
    ControlCommand, EpisodeStatus, Header, Observation as ObservationMsg, PedestrianBelief, Time,
};
use lkmrl_sim::{
    derive_seed, Action, Agent, Env, Level0Pedestrian, Observation, Outcome, PedestrianType,
    ScenarioConfig, SimRng,
};
use rand::{Rng, SeedableRng};

/// Which pedestrian model each episode uses.
#[derive(Debug, Clone)]
pub struct ModelSchedule {
    models: Vec<String>,
    order: MixOrder,
    seed: u64,
}

impl ModelSchedule {
    /// `model` is a model name or `mix` (then `mix_models` in `order`).
    pub fn new(model: &str, mix_models: &[String], order: MixOrder, seed: u64) -> Self {
        let models = if model == "mix" {
            mix_models.to_vec()
        } else {
            vec![model.to_string()]
        };
        Self {
            models,
            order,
            seed,
        }
    }

    /// The model of episode `k`.
    pub fn model(&self, k: u32) -> &str {
        let i = match self.order {
            MixOrder::Cycle => k as usize % self.models.len(),
            MixOrder::Random => {
                let mut rng = SimRng::seed_from_u64(derive_seed(self.seed ^ 0x6d69_7800, k as u64));
                rng.random_range(0..self.models.len())
            }
        };
        &self.models[i]
    }
}

/// Builds the pedestrian agent for a model name.
pub fn pedestrian_agent(
    name: &str,
    scenario: &ScenarioConfig,
    level1: Option<&PolicyNet>,
) -> anyhow::Result<Box<dyn Agent>> {
    if name == LEVEL1 {
        let net = level1
            .ok_or_else(|| anyhow::anyhow!("pedestrian model level1 needs its model file"))?;
        return Ok(Box::new(PolicyAgent::new(
            net.clone(),
            LEVEL1,
            ActionSelection::Sample,
        )));
    }
    let kind = PedestrianType::from_name(name)
        .ok_or_else(|| anyhow::anyhow!("unknown pedestrian model `{name}`"))?;
    Ok(Box::new(Level0Pedestrian::new(kind, scenario)))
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
    pub model: String,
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
            model: String::new(),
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
        model: &str,
        mut pedestrian: Box<dyn Agent>,
    ) {
        pedestrian.reset();
        self.pedestrian = pedestrian;
        self.rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
        self.observation = self.env.reset(seed);
        self.episode_id = episode_id;
        self.seed = seed;
        self.model = model.to_string();
        self.outcome = None;
        self.missed_deadlines = 0;
        self.sim_time_ns = 0;
        self.record = EpisodeRecord {
            episode_id,
            seed,
            pedestrian_model: model.to_string(),
            outcome: "running".into(),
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
            pedestrian_model: self.model.clone(),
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
            None => "interrupted",
            Some(Outcome::Collision) => "collision",
            Some(Outcome::Arrived) => "arrived",
            Some(Outcome::Timeout) => "timeout",
        }
        .into();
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
