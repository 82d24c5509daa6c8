//! The car's decision: one function for every path that drives the car —
//! the policy node, the trainer's evaluations, bag playback and the demo.
//!
//! observation → input gate → proposal (network adapted by COLA, or the
//! rule car) → action selection → safety shield → action.

use crate::{
    actor_probabilities, ActionSelection, ColaAdapter, ObservationBounds, ObservationError,
    PolicyNet, Shield, ShieldConfig, ShieldError, ShieldReason,
};
use lkmrl_sim::{
    derive_seed, one_hot, Action, ActionProbs, Agent, Observation, Plan, ScenarioConfig, SimRng,
};
use rand::SeedableRng;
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
    Scripted(Box<dyn Agent + Send>),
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
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self {
            selection: ActionSelection::Sample,
            seed: 0,
            cola_seed: 0,
            shield: Some(ShieldConfig::default()),
        }
    }
}

/// Why the applied action is not the policy's proposal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Override {
    /// The observation was refused before the policy saw it: BRAKE.
    InvalidObservation(ObservationError),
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

impl Override {
    /// True for the shield's own overrides (not the input gate's).
    pub fn is_shield(&self) -> bool {
        matches!(self, Override::Shield(_))
    }

    /// True when the pedestrian was observed outside the assumed bounds.
    pub fn is_assumption_violation(&self) -> bool {
        matches!(self, Override::Shield(ShieldReason::AssumptionViolation(_)))
    }
}

impl fmt::Display for Override {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Override::InvalidObservation(e) => write!(f, "invalid observation: {e}; braking"),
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
    /// The policy's action distribution (one-hot BRAKE when refused).
    pub probs: ActionProbs,
    /// Why `action` differs from the proposal, if it was replaced.
    pub override_reason: Option<Override>,
    /// The shield's fallback plan the action keeps, when shielded.
    pub plan: Option<Plan>,
    /// COLA updates applied to the actor so far this episode.
    pub cola_updates: u32,
}

/// The car's decision core. Call [`begin_episode`](CarController::begin_episode)
/// at each episode start and [`decide`](CarController::decide) every step.
/// Allocates nothing per decision.
#[derive(Debug)]
pub struct CarController {
    policy: CarPolicy,
    config: ControllerConfig,
    shield: Option<Shield>,
    bounds: ObservationBounds,
    rng: SimRng,
    cola_rng: SimRng,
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
        Ok(Self {
            policy,
            shield,
            bounds: ObservationBounds::from_scenario(scenario),
            rng: SimRng::seed_from_u64(config.seed),
            cola_rng: SimRng::seed_from_u64(config.cola_seed),
            config,
        })
    }

    pub fn policy(&self) -> &CarPolicy {
        &self.policy
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    pub fn shield(&self) -> Option<&Shield> {
        self.shield.as_ref()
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
    /// shield's held commands.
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

    /// The action for `observation`, the episode's step `step`, with
    /// `belief` over COLA's hypotheses (ignored without COLA; a belief of
    /// another length skips this step's COLA update).
    pub fn decide(&mut self, step: u32, observation: &Observation, belief: &[f32]) -> CarDecision {
        if let Err(e) = self.bounds.validate(observation) {
            if let Some(s) = self.shield.as_mut() {
                s.note_issued(Action::Decelerate);
            }
            return CarDecision {
                action: Action::Decelerate,
                proposed: None,
                probs: one_hot(Action::Decelerate),
                override_reason: Some(Override::InvalidObservation(e)),
                plan: None,
                cola_updates: self.cola_updates(),
            };
        }
        let (probs, scripted) = match &mut self.policy {
            CarPolicy::Network { net, cola: None } => (net.probabilities(observation), None),
            CarPolicy::Network { net, cola: Some(c) } => {
                if belief.len() == c.hypothesis_count() {
                    c.on_step(step, belief, &mut self.cola_rng);
                }
                let probs = actor_probabilities(c.params(), net.normalization(), observation);
                (probs, None)
            }
            CarPolicy::Scripted(agent) => {
                let d = agent.act(observation, &mut self.rng);
                (d.probs, Some(d.action))
            }
        };
        let finite = probs.iter().all(|p| p.is_finite());
        let proposed = match scripted {
            _ if !finite => Action::Decelerate,
            Some(action) => action,
            None => self.config.selection.select(&probs, &mut self.rng),
        };
        let (action, plan, shield_reason) = match self.shield.as_mut() {
            Some(s) => {
                let v = s.filter(observation, proposed);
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
        }
    }
}
