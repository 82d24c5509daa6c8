//! The car's decision: one function for every path that drives the car —
//! the policy node, the trainer's evaluations, bag playback and the demo.
//!
//! scene → input gate → proposal (network adapted by COLA, or a scripted
//! car such as the rule car) → action selection → safety shield → action.
//!
//! With several pedestrians the networks (trained on the paper's single
//! pedestrian) see each one as the paper's pedestrian
//! ([`SceneView::observation`]); [`Combination`] says how their proposals
//! make one, and COLA adapts from the belief about the most critical
//! pedestrian. The shield judges the whole scene. `docs/design.md` has the
//! measured choice.

use crate::{
    actor_probabilities_batch, ActionSelection, Beliefs, ColaAdapter, ObservationBounds,
    ObservationError, PolicyNet, Shield, ShieldConfig, ShieldError, ShieldReason,
};
use lkmrl_sim::{
    derive_seed, one_hot, Action, ActionProbs, Envelope, Observation, Plan, ScenarioConfig,
    SceneCar, SceneView, SimRng,
};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::fmt;

/// What proposes the car's action.
// One per controller, built once: the size of the COLA variant is no cost.
#[allow(clippy::large_enum_variant)]
pub enum CarPolicy {
    /// A learned actor, adapted online by COLA when an adapter is given.
    Network {
        net: PolicyNet,
        cola: Option<ColaAdapter>,
    },
    /// A scripted car from the sim crate: the rule car
    /// ([`lkmrl_sim::RuleCar`]) or the paper's level-0 car. It picks its
    /// own action (the action selection does not apply).
    Scripted(Box<dyn SceneCar + Send>),
}

impl fmt::Debug for CarPolicy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CarPolicy::Network { cola, .. } => f
                .debug_struct("Network")
                .field("cola", &cola.is_some())
                .finish(),
            CarPolicy::Scripted(agent) => f.debug_tuple("Scripted").field(&agent.name()).finish(),
        }
    }
}

/// How a network's proposals for several pedestrians make one action.
/// The default, *most critical*, is the one measured better on the
/// validation seeds (`docs/results/scenes.md`, `docs/design.md`); with one
/// pedestrian (or none) both rules are the same decision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Combination {
    /// Each pedestrian's proposal is drawn; the most cautious one wins
    /// (BRAKE before CRUISE before ACCELERATE).
    MostRestrictive,
    /// Only the most critical pedestrian's proposal counts (smallest time
    /// to conflict, see [`CarController::critical`]).
    #[default]
    MostCritical,
}

impl Combination {
    pub fn name(self) -> &'static str {
        match self {
            Combination::MostRestrictive => "most_restrictive",
            Combination::MostCritical => "most_critical",
        }
    }
}

/// Settings of a [`CarController`] besides its policy.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerConfig {
    pub selection: ActionSelection,
    /// Action sampling: episode k uses `derive_seed(seed, k)`.
    pub seed: u64,
    /// COLA's gradient draws: episode k uses `derive_seed(cola_seed, k)`.
    pub cola_seed: u64,
    /// The safety shield; `None` drives unshielded (for comparisons only).
    pub shield: Option<ShieldConfig>,
    /// How several pedestrians' proposals combine.
    pub combination: Combination,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            selection: ActionSelection::Sample,
            seed: 0,
            cola_seed: 0,
            shield: Some(ShieldConfig::default()),
            combination: Combination::default(),
        }
    }
}

/// Why the applied action is not the policy's proposal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Override {
    /// The observation was refused before the policy saw it: BRAKE.
    InvalidObservation(ObservationError),
    /// A scene message was refused before the policy saw it (by its
    /// reader, e.g. the policy node, through [`CarController::refuse`]): BRAKE.
    InvalidScene(SceneFault),
    /// The policy produced non-finite probabilities: BRAKE (through the
    /// shield, which may keep the car clearing the crossing instead).
    NonFiniteProbabilities,
    /// The safety shield replaced the proposal.
    Shield(ShieldReason),
    /// The observation is older than one already decided on (a step of the
    /// current episode before the latest, or a step of an episode already
    /// left): BRAKE, and nothing in the controller changes. Raised by the
    /// node's core, which sees the message order.
    OutOfOrder {
        episode: u32,
        step: u32,
        latest_episode: u32,
        latest_step: u32,
    },
}

/// What was wrong with a scene message (an object list from outside).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SceneFault {
    /// The message field, e.g. `pedestrians[].motion`, `destination_x`.
    pub field: &'static str,
    /// The entry of an array field (a pedestrian, an occluder): shown in
    /// place of the field's `[]`.
    pub index: Option<usize>,
    pub value: f64,
    pub problem: SceneProblem,
}

/// Why a scene field was refused.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SceneProblem {
    /// NaN or infinite.
    NonFinite,
    /// None of the field's codes.
    UnknownCode,
    /// Other than it must be: a road constant of another scenario than the
    /// one decided in, a pedestrian off its own line.
    Differs { expected: f32 },
    /// Not above `bound` (a radius, an occluder's extent).
    NotAbove { bound: f32 },
    /// More entries than the reader keeps.
    TooMany { max: usize },
}

impl fmt::Display for SceneFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.index {
            Some(i) => f.write_str(&self.field.replacen("[]", &format!("[{i}]"), 1))?,
            None => f.write_str(self.field)?,
        }
        match self.problem {
            SceneProblem::NonFinite => write!(f, " is {}, not a finite number", self.value),
            SceneProblem::UnknownCode => write!(f, " = {} is not one of its codes", self.value),
            SceneProblem::Differs { expected } => {
                write!(f, " = {}, expected {expected}", self.value)
            }
            SceneProblem::NotAbove { bound } => {
                write!(f, " = {} must be above {bound}", self.value)
            }
            SceneProblem::TooMany { max } => {
                write!(f, " has {} entries, more than the {max} kept", self.value)
            }
        }
    }
}

impl Override {
    /// True for the shield's own overrides (not the input gate's).
    pub fn is_shield(&self) -> bool {
        matches!(self, Override::Shield(_))
    }

    /// True when a pedestrian was observed outside the assumed bounds.
    pub fn is_assumption_violation(&self) -> bool {
        matches!(self, Override::Shield(ShieldReason::AssumptionViolation(_)))
    }
}

impl fmt::Display for Override {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Override::InvalidObservation(e) => write!(f, "invalid observation: {e}; braking"),
            Override::InvalidScene(e) => write!(f, "invalid scene: {e}; braking"),
            Override::NonFiniteProbabilities => {
                write!(
                    f,
                    "policy produced non-finite action probabilities; braking"
                )
            }
            Override::Shield(r) => write!(f, "{r}"),
            Override::OutOfOrder {
                episode,
                step,
                latest_episode,
                latest_step,
            } => write!(
                f,
                "out-of-order observation (episode {episode} step {step}) after episode \
                 {latest_episode} step {latest_step}; braking, nothing adapted"
            ),
        }
    }
}

/// One decision.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarDecision {
    /// The action to apply.
    pub action: Action,
    /// The policy's choice before the shield (`None`: the input gate
    /// refused the observation and no policy ran).
    pub proposed: Option<Action>,
    /// The policy's action distribution (one-hot BRAKE when refused; with
    /// several pedestrians, the one whose proposal won).
    pub probs: ActionProbs,
    /// Why `action` differs from the proposal, if it was replaced.
    pub override_reason: Option<Override>,
    /// The shield's fallback plan the action keeps, when shielded.
    pub plan: Option<Plan>,
    /// COLA updates applied to the actor so far this episode.
    pub cola_updates: u32,
    /// Track of the most critical pedestrian (the one COLA adapts to).
    pub critical_track: Option<u32>,
}

impl CarDecision {
    /// BRAKE on an observation refused before any policy ran.
    pub fn refused(reason: Override, cola_updates: u32) -> Self {
        Self {
            action: Action::Decelerate,
            proposed: None,
            probs: one_hot(Action::Decelerate),
            override_reason: Some(reason),
            plan: None,
            cola_updates,
            critical_track: None,
        }
    }
}

/// The car's decision core. Call [`begin_episode`](CarController::begin_episode)
/// at each episode start and [`decide`](CarController::decide) every step.
/// Allocates nothing per decision (with up to the capacity its scratch was
/// built with; more pedestrians grow it once).
#[derive(Debug)]
pub struct CarController {
    policy: CarPolicy,
    config: ControllerConfig,
    scenario: ScenarioConfig,
    shield: Option<Shield>,
    /// Zones and bands for the criticality order (the shield's geometry).
    envelope: Envelope,
    bounds: ObservationBounds,
    rng: SimRng,
    cola_rng: SimRng,
    /// Per-pedestrian observations of the current step.
    observations: Vec<Observation>,
    /// The actor's distribution for each of the candidate observations.
    probs: Vec<ActionProbs>,
}

impl CarController {
    pub fn new(
        policy: CarPolicy,
        scenario: &ScenarioConfig,
        config: ControllerConfig,
    ) -> Result<Self, ShieldError> {
        let shield = config
            .shield
            .clone()
            .map(|c| Shield::new(scenario, c))
            .transpose()?;
        let margin = config.shield.as_ref().map_or(0.0, |c| c.margin_m);
        Ok(Self {
            policy,
            shield,
            envelope: Envelope::new(scenario, margin),
            bounds: ObservationBounds::from_scenario(scenario),
            rng: SimRng::seed_from_u64(config.seed),
            cola_rng: SimRng::seed_from_u64(config.cola_seed),
            scenario: scenario.clone(),
            observations: Vec::with_capacity(lkmrl_sim::MAX_PEDESTRIANS),
            probs: Vec::with_capacity(lkmrl_sim::MAX_PEDESTRIANS),
            config,
        })
    }

    pub fn policy(&self) -> &CarPolicy {
        &self.policy
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    pub fn scenario(&self) -> &ScenarioConfig {
        &self.scenario
    }

    pub fn shield(&self) -> Option<&Shield> {
        self.shield.as_ref()
    }

    /// See [`Shield::rename_track`] (nothing when unshielded).
    pub fn rename_pedestrian(&mut self, from: u32, to: u32) {
        if let Some(s) = self.shield.as_mut() {
            s.rename_track(from, to);
        }
    }

    /// The COLA adapter, when the policy has one.
    pub fn cola(&self) -> Option<&ColaAdapter> {
        match &self.policy {
            CarPolicy::Network { cola, .. } => cola.as_ref(),
            CarPolicy::Scripted(_) => None,
        }
    }

    /// Episode start: reseeds both generators from `episode`, puts COLA
    /// back to the base actor (a scripted car to its start) and clears the
    /// shield's held commands and memory.
    pub fn begin_episode(&mut self, episode: u64) {
        self.rng = SimRng::seed_from_u64(derive_seed(self.config.seed, episode));
        self.cola_rng = SimRng::seed_from_u64(derive_seed(self.config.cola_seed, episode));
        match &mut self.policy {
            CarPolicy::Network { cola: Some(c), .. } => c.reset(),
            CarPolicy::Network { cola: None, .. } => {}
            CarPolicy::Scripted(agent) => agent.reset(),
        }
        if let Some(s) = self.shield.as_mut() {
            s.reset();
        }
    }

    /// COLA updates applied to the actor so far this episode.
    pub fn cola_updates(&self) -> u32 {
        self.cola()
            .map_or(0, |c| c.stats().updates_applied.min(u32::MAX as u64) as u32)
    }

    /// Index (in `view.pedestrians`) of the most critical pedestrian: the
    /// smallest time to conflict, the later of the car's time to reach the
    /// pedestrian's conflict zone at its current speed (at least 0.5 m/s)
    /// and the pedestrian's time to reach the lane band at its top speed;
    /// pedestrians that can no longer conflict (or walkers beside the lane)
    /// come last. Ties: the first.
    pub fn critical(&self, view: &SceneView) -> Option<usize> {
        let car = self.envelope.car_point(view);
        let (_, top_speed) = self.envelope.pedestrian_speed_range();
        let time = |i: usize| -> f32 {
            let Some(reach) = self.envelope.observed(&view.pedestrians[i]) else {
                return f32::INFINITY;
            };
            if self.envelope.settled(&car, &reach) {
                return f32::INFINITY;
            }
            let (zone_lo, _) = reach.zone();
            let t_car = (zone_lo - car.x).max(0.0) / car.speed.max(0.5);
            let t_ped = self.envelope.distance_to_band(&reach) / top_speed;
            t_car.max(t_ped)
        };
        (0..view.pedestrians.len()).min_by(|&a, &b| time(a).total_cmp(&time(b)))
    }

    /// The action for the episode's step `step` in `view`, with `beliefs`
    /// over COLA's hypotheses per pedestrian of the view (same order; an
    /// empty or missing one, or one of another length, skips this step's
    /// COLA update).
    pub fn decide(
        &mut self,
        step: u32,
        view: &SceneView,
        beliefs: &(impl Beliefs + ?Sized),
    ) -> CarDecision {
        self.observations.clear();
        if view.pedestrians.is_empty() {
            self.observations.push(view.empty_road_observation());
        }
        for i in 0..view.pedestrians.len() {
            self.observations.push(view.observation(&self.scenario, i));
        }
        if let Some(e) = self
            .observations
            .iter()
            .find_map(|o| self.bounds.validate(o).err())
        {
            return self.refuse(Override::InvalidObservation(e));
        }
        let critical = self.critical(view);
        let (probs, proposed) = self.propose(step, view, critical, beliefs);
        let finite = probs.iter().all(|p| p.is_finite());
        let proposed = if finite { proposed } else { Action::Decelerate };
        let (action, plan, shield_reason) = match self.shield.as_mut() {
            Some(s) => {
                let v = s.filter(step, view, proposed);
                (v.action, v.plan, v.reason)
            }
            None => (proposed, None, None),
        };
        let override_reason = if !finite {
            Some(Override::NonFiniteProbabilities)
        } else {
            shield_reason.map(Override::Shield)
        };
        CarDecision {
            action,
            proposed: Some(proposed),
            probs,
            override_reason,
            plan,
            cola_updates: self.cola_updates(),
            critical_track: critical.map(|i| view.pedestrians[i].track),
        }
    }

    /// BRAKE for an input refused before any policy could read it (the
    /// input gate's refusals, a malformed scene message): the shield notes
    /// the BRAKE as issued, nothing else changes.
    pub fn refuse(&mut self, reason: Override) -> CarDecision {
        if let Some(s) = self.shield.as_mut() {
            s.note_issued(Action::Decelerate);
        }
        CarDecision::refused(reason, self.cola_updates())
    }

    /// The policy's distribution and proposal before the shield.
    fn propose(
        &mut self,
        step: u32,
        view: &SceneView,
        critical: Option<usize>,
        beliefs: &(impl Beliefs + ?Sized),
    ) -> (ActionProbs, Action) {
        // Observation index of the critical pedestrian (0 on an empty road).
        let focus = critical.unwrap_or(0);
        let actor = match &mut self.policy {
            CarPolicy::Scripted(agent) => {
                let d = agent.act(view, &mut self.rng);
                return (d.probs, d.action);
            }
            CarPolicy::Network { net, cola: None } => (net.actor_params(), net.normalization()),
            CarPolicy::Network { net, cola: Some(c) } => {
                let belief = critical.map_or(&[][..], |i| beliefs.of(i));
                if belief.len() == c.hypothesis_count() {
                    c.on_step(step, belief, &mut self.cola_rng);
                }
                (c.params(), net.normalization())
            }
        };
        let (params, norm) = actor;
        let selection = self.config.selection;
        let candidates: &[Observation] = match self.config.combination {
            Combination::MostCritical => &self.observations[focus..=focus],
            Combination::MostRestrictive => &self.observations,
        };
        self.probs.clear();
        self.probs
            .resize(candidates.len(), [0.0; lkmrl_sim::ACTION_COUNT]);
        actor_probabilities_batch(params, norm, candidates, &mut self.probs);
        let mut best: Option<(ActionProbs, Action)> = None;
        for &probs in &self.probs {
            if !probs.iter().all(|p| p.is_finite()) {
                return (probs, Action::Decelerate);
            }
            let a = selection.select(&probs, &mut self.rng);
            if best.is_none_or(|(_, b)| a.code() < b.code()) {
                best = Some((probs, a));
            }
        }
        best.expect("at least one observation")
    }
}
