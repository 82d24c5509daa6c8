//! Pedestrian-type inference (SPEC §4): a Bayesian filter over hypotheses
//! (the level-0 types and the level-1 pedestrian), each an [`Agent`] whose
//! action distribution is the likelihood of the action the pedestrian took.
//!
//! The pedestrian action carried by `s_t` was chosen from `s_{t-1}`, so the
//! update is `b_t(h) ∝ mix(b_{t-1})(h) · P_h(a_p | s_{t-1})` with
//! `mix(b) = (1 - ε) b + ε / |H|` (a switching prior, so a changed pedestrian
//! is re-identified) and a probability floor afterwards so no hypothesis
//! dies. Updating allocates nothing.

use crate::network::argmax;
use crate::{validate_observation, ActionSelection, ObservationError, PolicyAgent, PolicyNet};
use lkmrl_sim::{
    obs, Action, Agent, Level0Pedestrian, Observation, PedestrianType, ScenarioConfig,
};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::sync::Arc;

/// Name of the level-1 pedestrian hypothesis.
pub const LEVEL1_HYPOTHESIS: &str = "level1";

/// A likelihood model the filter may believe in (shared by the filters of
/// every pedestrian track: it is pure).
#[derive(Clone)]
pub struct Hypothesis {
    name: String,
    model: Arc<dyn Agent + Send + Sync>,
}

impl Hypothesis {
    pub fn new(name: impl Into<String>, model: Box<dyn Agent + Send + Sync>) -> Self {
        Self {
            name: name.into(),
            model: Arc::from(model),
        }
    }

    /// A scripted type, named by [`PedestrianType::name`]; the sim crate's
    /// own agent gives the likelihoods.
    pub fn level0(kind: PedestrianType, scenario: &ScenarioConfig) -> Self {
        Self::new(kind.name(), Box::new(Level0Pedestrian::new(kind, scenario)))
    }

    /// The learned level-1 pedestrian; its softmax gives the likelihoods.
    pub fn level1(net: PolicyNet) -> Self {
        Self::new(
            LEVEL1_HYPOTHESIS,
            Box::new(PolicyAgent::new(
                net,
                LEVEL1_HYPOTHESIS,
                ActionSelection::Sample,
            )),
        )
    }

    pub fn name(&self) -> &str {
        &self.name
    }
}

impl fmt::Debug for Hypothesis {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Hypothesis")
            .field("name", &self.name)
            .field("model", &self.model.name())
            .finish()
    }
}

/// Filter settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BeliefConfig {
    /// ε of the switching prior `mix(b) = (1 - ε) b + ε / |H|`.
    pub switching_prior: f32,
    /// Smallest probability any hypothesis keeps after an update.
    pub floor: f32,
    /// Belief after `reset`, in hypothesis order; `None` is uniform.
    pub prior: Option<Vec<f32>>,
}

impl Default for BeliefConfig {
    fn default() -> Self {
        Self {
            switching_prior: 0.01,
            floor: 1e-4,
            prior: None,
        }
    }
}

/// Why a filter could not be built or configured.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum BeliefError {
    #[error("a belief needs at least one hypothesis")]
    NoHypotheses,
    #[error("hypothesis {0} is listed twice")]
    DuplicateHypothesis(String),
    #[error("unknown hypothesis {name}; known: {known:?}")]
    UnknownHypothesis { name: String, known: Vec<String> },
    #[error("switching_prior {0} must be in [0, 1]")]
    SwitchingPrior(f32),
    #[error("floor {floor} must be in [0, 1/{hypotheses})")]
    Floor { floor: f32, hypotheses: usize },
    #[error("prior has {found} values for {expected} hypotheses")]
    PriorLength { found: usize, expected: usize },
    #[error("prior must be finite, non-negative and sum to > 0")]
    PriorValues,
}

/// Why an observation did not move the belief.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SkipReason {
    /// Nothing to condition on yet; the observation becomes the anchor.
    FirstObservation,
    /// Steps are not consecutive: the action in `s_t` was not chosen from
    /// the observation kept, so the belief is kept and `s_t` is the new anchor.
    StepGap { previous: u32, step: u32 },
    /// A NaN/inf value; belief and anchor unchanged.
    NonFinite(ObservationError),
    /// The pedestrian action code is not exactly -1, 0 or +1.
    InvalidAction(f32),
    /// Standing still at the near curb with a cruise code: the sim's start
    /// delay forces cruise there, so the code says nothing about the type.
    AtNearCurb,
    /// Already at the far curb before the step: the sim applied no action.
    Crossed,
    /// No hypothesis gives the observed action a positive probability.
    Unexplained,
}

impl fmt::Display for SkipReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SkipReason::FirstObservation => write!(f, "first observation of the episode"),
            SkipReason::StepGap { previous, step } => write!(
                f,
                "step gap ({previous} -> {step}): re-anchored, belief kept"
            ),
            SkipReason::NonFinite(e) => write!(f, "{e}"),
            SkipReason::InvalidAction(v) => {
                write!(f, "pedestrian action code {v} is not -1, 0 or +1")
            }
            SkipReason::AtNearCurb => write!(f, "pedestrian waiting at the near curb"),
            SkipReason::Crossed => write!(f, "pedestrian already at the far curb"),
            SkipReason::Unexplained => write!(f, "no hypothesis explains the action"),
        }
    }
}

/// What one [`BeliefFilter::update`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum BeliefUpdate {
    Updated,
    Skipped(SkipReason),
}

/// Tolerance (m) for "standing exactly at the near curb".
const CURB_TOLERANCE: f32 = 1e-4;

/// The filter. Call [`reset`](BeliefFilter::reset) at each episode start
/// and [`update`](BeliefFilter::update) with every observation.
#[derive(Debug, Clone)]
pub struct BeliefFilter {
    hypotheses: Vec<Hypothesis>,
    config: BeliefConfig,
    prior: Vec<f32>,
    belief: Vec<f32>,
    /// Pre-sized working space for the unnormalised posterior.
    posterior: Vec<f32>,
    /// The true type in oracle mode, reported instead of the belief.
    oracle: Option<Vec<f32>>,
    /// `(step, s_{t-1})`: the observation the next action was chosen from.
    anchor: Option<(u32, Observation)>,
    crossing_width: f32,
    updates: u64,
    last_skip: Option<SkipReason>,
}

impl BeliefFilter {
    pub fn new(
        hypotheses: Vec<Hypothesis>,
        config: BeliefConfig,
        scenario: &ScenarioConfig,
    ) -> Result<Self, BeliefError> {
        let n = hypotheses.len();
        if n == 0 {
            return Err(BeliefError::NoHypotheses);
        }
        for (i, h) in hypotheses.iter().enumerate() {
            if hypotheses[..i].iter().any(|o| o.name == h.name) {
                return Err(BeliefError::DuplicateHypothesis(h.name.clone()));
            }
        }
        if !(0.0..=1.0).contains(&config.switching_prior) {
            return Err(BeliefError::SwitchingPrior(config.switching_prior));
        }
        if !(config.floor >= 0.0 && config.floor * (n as f32) < 1.0) {
            return Err(BeliefError::Floor {
                floor: config.floor,
                hypotheses: n,
            });
        }
        let prior = match &config.prior {
            None => vec![1.0 / n as f32; n],
            Some(p) if p.len() != n => {
                return Err(BeliefError::PriorLength {
                    found: p.len(),
                    expected: n,
                })
            }
            Some(p) => {
                let sum: f32 = p.iter().sum();
                if p.iter().any(|v| !v.is_finite() || *v < 0.0) || !sum.is_finite() || sum <= 0.0 {
                    return Err(BeliefError::PriorValues);
                }
                p.iter().map(|v| v / sum).collect()
            }
        };
        Ok(Self {
            hypotheses,
            config,
            belief: prior.clone(),
            posterior: vec![0.0; n],
            prior,
            oracle: None,
            anchor: None,
            crossing_width: scenario.pedestrian.goal_y - scenario.pedestrian.start_y,
            updates: 0,
            last_skip: None,
        })
    }

    /// The SPEC's hypothesis set: level-0 types 1–3 and, when given, the
    /// level-1 pedestrian.
    pub fn standard(
        scenario: &ScenarioConfig,
        level1: Option<PolicyNet>,
        config: BeliefConfig,
    ) -> Result<Self, BeliefError> {
        let hypotheses = PedestrianType::ALL
            .into_iter()
            .map(|kind| Hypothesis::level0(kind, scenario))
            .chain(level1.map(Hypothesis::level1))
            .collect();
        Self::new(hypotheses, config, scenario)
    }

    /// Back to the prior, forgetting the anchor (episode start). The oracle
    /// setting is kept.
    pub fn reset(&mut self) {
        self.belief.copy_from_slice(&self.prior);
        self.anchor = None;
        self.updates = 0;
        self.last_skip = None;
    }

    /// Oracle mode: report `truth` one-hot (the paper's setting) while the
    /// filter keeps running underneath; `None` reports the inferred belief.
    pub fn set_oracle(&mut self, truth: Option<&str>) -> Result<(), BeliefError> {
        self.oracle = match truth {
            None => None,
            Some(name) => {
                let index = self
                    .index_of(name)
                    .ok_or_else(|| BeliefError::UnknownHypothesis {
                        name: name.to_owned(),
                        known: self.hypotheses.iter().map(|h| h.name.clone()).collect(),
                    })?;
                let mut one_hot = vec![0.0; self.hypotheses.len()];
                one_hot[index] = 1.0;
                Some(one_hot)
            }
        };
        Ok(())
    }

    pub fn is_oracle(&self) -> bool {
        self.oracle.is_some()
    }

    /// Position of a hypothesis by name.
    pub fn index_of(&self, name: &str) -> Option<usize> {
        self.hypotheses.iter().position(|h| h.name == name)
    }

    /// Hypothesis names in probability order.
    pub fn names(&self) -> impl ExactSizeIterator<Item = &str> {
        self.hypotheses.iter().map(|h| h.name.as_str())
    }

    /// The reported distribution: the belief, or one-hot in oracle mode.
    pub fn probabilities(&self) -> &[f32] {
        self.oracle.as_deref().unwrap_or(&self.belief)
    }

    /// The filter's own belief, even in oracle mode.
    pub fn inferred_probabilities(&self) -> &[f32] {
        &self.belief
    }

    /// Shannon entropy of [`probabilities`](BeliefFilter::probabilities), nats.
    pub fn entropy(&self) -> f32 {
        self.probabilities()
            .iter()
            .filter(|&&p| p > 0.0)
            .map(|&p| -p * p.ln())
            .sum()
    }

    /// Index and name of the most probable hypothesis (ties: the first).
    pub fn most_likely(&self) -> (usize, &str) {
        let best = argmax(self.probabilities());
        (best, &self.hypotheses[best].name)
    }

    /// Observations that moved the belief since the last reset.
    pub fn update_count(&self) -> u64 {
        self.updates
    }

    /// Why the most recent skipped observation was skipped.
    pub fn last_skip_reason(&self) -> Option<SkipReason> {
        self.last_skip
    }

    /// Feeds `s_t` observed at `step` (the episode step counter).
    pub fn update(&mut self, step: u32, observation: &Observation) -> BeliefUpdate {
        let outcome = match self.apply(step, observation) {
            Ok(()) => BeliefUpdate::Updated,
            Err(reason) => {
                self.last_skip = Some(reason);
                BeliefUpdate::Skipped(reason)
            }
        };
        if outcome == BeliefUpdate::Updated {
            self.updates += 1;
        }
        outcome
    }

    /// The update rules, in order; `Err` says why the step is uninformative.
    fn apply(&mut self, step: u32, s: &Observation) -> Result<(), SkipReason> {
        // Rule 1: never condition on (or anchor to) a non-finite observation.
        validate_observation(s).map_err(SkipReason::NonFinite)?;
        // Rule 2: the first observation only anchors.
        let Some((previous_step, previous)) = self.anchor.replace((step, *s)) else {
            return Err(SkipReason::FirstObservation);
        };
        // Rule 3: after a gap the action was chosen from an observation we
        // never saw; `s_t` (already stored above) is the new anchor.
        if Some(step) != previous_step.checked_add(1) {
            return Err(SkipReason::StepGap {
                previous: previous_step,
                step,
            });
        }
        // Rule 4: only exact action codes are evidence.
        let code = s[obs::PED_ACTION];
        let action = Action::from_code_f32(code).ok_or(SkipReason::InvalidAction(code))?;
        // Rule 5: no action was applied once the far curb was reached (the
        // step that reaches it still carries a chosen action).
        if previous[obs::PED_DISTANCE] <= 0.0 {
            return Err(SkipReason::Crossed);
        }
        // Rule 6: at the near curb, at rest, cruising: indistinguishable
        // from the forced cruise of the start delay.
        let at_near_curb = (s[obs::PED_DISTANCE] - self.crossing_width).abs() <= CURB_TOLERANCE;
        if at_near_curb && s[obs::PED_SPEED] == 0.0 && action == Action::Cruise {
            return Err(SkipReason::AtNearCurb);
        }
        self.bayes(action, &previous)
    }

    /// `b ∝ mix(b) · P_h(action | previous)`, then the floor. The posterior
    /// is built in a scratch vector so a failed update leaves the belief as it was.
    fn bayes(&mut self, action: Action, previous: &Observation) -> Result<(), SkipReason> {
        let n = self.hypotheses.len() as f32;
        let eps = self.config.switching_prior;
        let mut posterior_sum = 0.0;
        for ((h, b), post) in self
            .hypotheses
            .iter()
            .zip(&self.belief)
            .zip(&mut self.posterior)
        {
            let likelihood = h.model.probabilities(previous)[action.index()];
            *post = ((1.0 - eps) * b + eps / n) * likelihood;
            posterior_sum += *post;
        }
        // Possible only when every hypothesis gives the action probability
        // 0 (e.g. only deterministic types configured).
        if !posterior_sum.is_finite() || posterior_sum <= 0.0 {
            return Err(SkipReason::Unexplained);
        }
        let floor = self.config.floor;
        let mut floored_sum = 0.0;
        for (b, post) in self.belief.iter_mut().zip(&self.posterior) {
            *b = (post / posterior_sum).max(floor);
            floored_sum += *b;
        }
        self.belief.iter_mut().for_each(|b| *b /= floored_sum);
        Ok(())
    }
}
