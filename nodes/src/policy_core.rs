//! The policy node's decision logic, free of DDS so it is tested directly:
//! safety gate, belief freshness (fallback to the uniform prior), COLA
//! stepping and per-episode reset.

use lkmrl_agent::{
    actor_probabilities, ActionSelection, ColaAdapter, ObservationBounds, PolicyNet,
};
use lkmrl_msgs::{ControlCommand, Observation as ObservationMsg, PedestrianBelief};
use lkmrl_sim::{derive_seed, Action, ActionProbs, SimRng};
use rand::SeedableRng;
use std::time::{Duration, Instant};

/// Settings of [`PolicyCore`] besides the networks.
#[derive(Debug, Clone)]
pub struct PolicyCoreConfig {
    pub selection: ActionSelection,
    pub seed: u64,
    pub cola_seed: u64,
    pub belief_timeout: Duration,
    pub max_belief_lag_steps: u32,
}

/// Why the belief was not used for a decision.
#[derive(Debug, Clone, PartialEq)]
pub enum Staleness {
    /// No belief for this episode yet.
    Missing,
    /// The newest belief is for another episode.
    OtherEpisode { belief_episode: u32 },
    /// Received longer ago than the timeout.
    TooOld { age_ms: u64 },
    /// More than `max_belief_lag_steps` steps behind the observation.
    Behind { belief_step: u32, step: u32 },
}

impl std::fmt::Display for Staleness {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Staleness::Missing => write!(f, "no belief received for this episode"),
            Staleness::OtherEpisode { belief_episode } => {
                write!(f, "latest belief is for episode {belief_episode}")
            }
            Staleness::TooOld { age_ms } => write!(f, "latest belief is {age_ms} ms old"),
            Staleness::Behind { belief_step, step } => {
                write!(
                    f,
                    "latest belief is for step {belief_step}, observation is step {step}"
                )
            }
        }
    }
}

/// Which belief a decision used.
#[derive(Debug, Clone, PartialEq)]
pub enum BeliefUse {
    /// A fresh belief (step it was computed at).
    Fresh { step: u32 },
    /// Early in the episode, before any belief could arrive: the prior,
    /// silently (the filter starts from it too).
    Prior,
    /// The uniform prior because the belief is stale.
    Fallback(Staleness),
}

/// Something the node should log about a decision.
#[derive(Debug, Clone, PartialEq)]
pub enum PolicyEvent {
    /// First fallback of the episode (log as a warning once).
    FallbackStarted {
        episode: u32,
        step: u32,
        why: Staleness,
    },
    /// Fresh beliefs again after the first fallback of the episode (info,
    /// once per episode).
    BeliefRecovered { episode: u32, step: u32 },
    /// The safety gate replaced the action by BRAKE (error).
    SafetyOverride {
        episode: u32,
        step: u32,
        reason: String,
    },
    /// A belief message was refused (warn).
    BadBelief { reason: String },
}

/// One decision.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyDecision {
    pub action: Action,
    pub probs: ActionProbs,
    pub safety_override: bool,
    pub override_reason: String,
    pub cola_updates: u32,
    pub belief: BeliefUse,
    /// True when this observation started a new episode (adapter reset).
    pub new_episode: bool,
}

impl PolicyDecision {
    /// The command message (header and latency filled by the caller).
    pub fn to_command(&self, obs: &ObservationMsg) -> ControlCommand {
        ControlCommand {
            header: obs.header.clone(),
            episode_id: obs.episode_id,
            step: obs.step,
            action: self.action.code(),
            throttle: if self.action == Action::Accelerate {
                1.0
            } else {
                0.0
            },
            brake: if self.action == Action::Decelerate {
                1.0
            } else {
                0.0
            },
            action_probabilities: self.probs,
            cola_updates: self.cola_updates,
            safety_override: self.safety_override,
            override_reason: self.override_reason.clone(),
            decision_latency_us: 0.0,
        }
    }
}

#[derive(Debug, Clone)]
struct StoredBelief {
    episode: u32,
    step: u32,
    probs: Vec<f32>,
    received: Instant,
}

/// Observation + latest belief → action.
pub struct PolicyCore {
    base: PolicyNet,
    cola: Option<ColaAdapter>,
    hypotheses: Vec<String>,
    prior: Vec<f32>,
    bounds: ObservationBounds,
    cfg: PolicyCoreConfig,
    episode: Option<u32>,
    last_step: Option<u32>,
    rng: SimRng,
    cola_rng: SimRng,
    belief: Option<StoredBelief>,
    in_fallback: bool,
    fallback_warned: bool,
    recovery_reported: bool,
    fallback_steps: u64,
    events: Vec<PolicyEvent>,
}

impl PolicyCore {
    /// `hypotheses`: belief names in the order COLA was built with.
    pub fn new(
        base: PolicyNet,
        cola: Option<ColaAdapter>,
        hypotheses: Vec<String>,
        bounds: ObservationBounds,
        cfg: PolicyCoreConfig,
    ) -> Self {
        let n = hypotheses.len().max(1);
        Self {
            base,
            cola,
            prior: vec![1.0 / n as f32; hypotheses.len()],
            hypotheses,
            bounds,
            rng: SimRng::seed_from_u64(cfg.seed),
            cola_rng: SimRng::seed_from_u64(cfg.cola_seed),
            cfg,
            episode: None,
            last_step: None,
            belief: None,
            in_fallback: false,
            fallback_warned: false,
            recovery_reported: false,
            fallback_steps: 0,
            events: Vec::new(),
        }
    }

    pub fn hypotheses(&self) -> &[String] {
        &self.hypotheses
    }

    pub fn cola_enabled(&self) -> bool {
        self.cola.is_some()
    }

    /// Steps decided on the fallback prior since start.
    pub fn fallback_steps(&self) -> u64 {
        self.fallback_steps
    }

    /// Events since the last call (to be logged by the node).
    pub fn take_events(&mut self) -> Vec<PolicyEvent> {
        std::mem::take(&mut self.events)
    }

    /// Stores a belief message (probabilities mapped to our hypothesis order
    /// by name). Malformed messages are refused with a reason.
    pub fn on_belief(&mut self, msg: &PedestrianBelief, now: Instant) -> Result<(), String> {
        let result = self.map_belief(msg);
        match result {
            Ok(probs) => {
                self.belief = Some(StoredBelief {
                    episode: msg.episode_id,
                    step: msg.step,
                    probs,
                    received: now,
                });
                Ok(())
            }
            Err(reason) => {
                self.events.push(PolicyEvent::BadBelief {
                    reason: reason.clone(),
                });
                Err(reason)
            }
        }
    }

    fn map_belief(&self, msg: &PedestrianBelief) -> Result<Vec<f32>, String> {
        if msg.hypotheses.len() != msg.probabilities.len() {
            return Err(format!(
                "belief (episode {}, step {}) has {} hypotheses but {} probabilities",
                msg.episode_id,
                msg.step,
                msg.hypotheses.len(),
                msg.probabilities.len()
            ));
        }
        if let Some(p) = msg
            .probabilities
            .iter()
            .find(|p| !(p.is_finite() && **p >= 0.0))
        {
            return Err(format!(
                "belief (episode {}, step {}) has probability {p}",
                msg.episode_id, msg.step
            ));
        }
        let mut probs = vec![0.0f32; self.hypotheses.len()];
        for (name, p) in msg.hypotheses.iter().zip(&msg.probabilities) {
            if let Some(i) = self.hypotheses.iter().position(|h| h == name) {
                probs[i] = *p;
            }
        }
        let sum: f32 = probs.iter().sum();
        if sum.is_nan() || sum <= 0.0 {
            return Err(format!(
                "belief (episode {}, step {}) gives no weight to any of {:?} (it has {:?})",
                msg.episode_id, msg.step, self.hypotheses, msg.hypotheses
            ));
        }
        probs.iter_mut().for_each(|p| *p /= sum);
        Ok(probs)
    }

    fn start_episode(&mut self, episode: u32) {
        self.episode = Some(episode);
        self.last_step = None;
        self.in_fallback = false;
        self.fallback_warned = false;
        self.recovery_reported = false;
        self.rng = SimRng::seed_from_u64(derive_seed(self.cfg.seed, episode as u64));
        self.cola_rng = SimRng::seed_from_u64(derive_seed(self.cfg.cola_seed, episode as u64));
        if let Some(c) = self.cola.as_mut() {
            c.reset();
        }
    }

    /// The belief for this step, or why not.
    fn belief_for(
        &self,
        episode: u32,
        step: u32,
        now: Instant,
    ) -> Result<(u32, &[f32]), Staleness> {
        let Some(b) = self.belief.as_ref() else {
            return Err(Staleness::Missing);
        };
        if b.episode != episode {
            return Err(Staleness::OtherEpisode {
                belief_episode: b.episode,
            });
        }
        let age = now.saturating_duration_since(b.received);
        if age > self.cfg.belief_timeout {
            return Err(Staleness::TooOld {
                age_ms: age.as_millis() as u64,
            });
        }
        if b.step.saturating_add(self.cfg.max_belief_lag_steps) < step {
            return Err(Staleness::Behind {
                belief_step: b.step,
                step,
            });
        }
        Ok((b.step, &b.probs))
    }

    /// Decides on one observation.
    pub fn decide(&mut self, obs: &ObservationMsg, now: Instant) -> PolicyDecision {
        let new_episode = self.episode != Some(obs.episode_id)
            || (obs.step == 0 && self.last_step.is_some_and(|s| s > 0));
        if new_episode {
            self.start_episode(obs.episode_id);
        }
        self.last_step = Some(obs.step);
        let values = obs.values();

        // Safety gate: never feed a bad observation to the network.
        if let Err(e) = self.bounds.validate(&values) {
            return self.safety_override(obs, e.to_string(), BeliefUse::Prior, new_episode);
        }

        // Belief: fresh, or the uniform prior (said once per episode).
        let (belief_use, belief): (BeliefUse, Vec<f32>) =
            match self.belief_for(obs.episode_id, obs.step, now) {
                Ok((step, probs)) => (BeliefUse::Fresh { step }, probs.to_vec()),
                Err(why) => {
                    let early = obs.step < self.cfg.max_belief_lag_steps
                        && matches!(why, Staleness::Missing | Staleness::OtherEpisode { .. });
                    if early {
                        (BeliefUse::Prior, self.prior.clone())
                    } else {
                        (BeliefUse::Fallback(why), self.prior.clone())
                    }
                }
            };
        match &belief_use {
            BeliefUse::Fallback(why) => {
                self.fallback_steps += 1;
                if !self.in_fallback && !self.fallback_warned {
                    self.events.push(PolicyEvent::FallbackStarted {
                        episode: obs.episode_id,
                        step: obs.step,
                        why: why.clone(),
                    });
                    self.fallback_warned = true;
                }
                self.in_fallback = true;
            }
            BeliefUse::Fresh { .. } if self.in_fallback => {
                self.in_fallback = false;
                if !self.recovery_reported {
                    self.recovery_reported = true;
                    self.events.push(PolicyEvent::BeliefRecovered {
                        episode: obs.episode_id,
                        step: obs.step,
                    });
                }
            }
            _ => {}
        }

        // COLA (every L steps), then the (adapted) actor.
        let probs = match self.cola.as_mut() {
            Some(c) => {
                c.on_step(obs.step, &belief, &mut self.cola_rng);
                actor_probabilities(c.params(), self.base.normalization(), &values)
            }
            None => self.base.probabilities(&values),
        };
        if !probs.iter().all(|p| p.is_finite()) {
            let reason = "policy produced non-finite action probabilities".to_string();
            return self.safety_override(obs, reason, belief_use, new_episode);
        }
        let action = self.cfg.selection.select(&probs, &mut self.rng);
        let override_reason = match &belief_use {
            BeliefUse::Fallback(why) => format!("stale belief ({why}): uniform prior used"),
            _ => String::new(),
        };
        PolicyDecision {
            action,
            probs,
            safety_override: false,
            override_reason,
            cola_updates: self.cola_updates(),
            belief: belief_use,
            new_episode,
        }
    }

    /// BRAKE with `safety_override` for `reason` (also queued as an event).
    fn safety_override(
        &mut self,
        obs: &ObservationMsg,
        reason: String,
        belief: BeliefUse,
        new_episode: bool,
    ) -> PolicyDecision {
        self.events.push(PolicyEvent::SafetyOverride {
            episode: obs.episode_id,
            step: obs.step,
            reason: reason.clone(),
        });
        PolicyDecision {
            action: Action::Decelerate,
            probs: [1.0, 0.0, 0.0],
            safety_override: true,
            override_reason: reason,
            cola_updates: self.cola_updates(),
            belief,
            new_episode,
        }
    }

    fn cola_updates(&self) -> u32 {
        self.cola
            .as_ref()
            .map_or(0, |c| c.stats().updates_applied as u32)
    }
}
