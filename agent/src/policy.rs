//! The learned policy as a simulator [`Agent`], and how an action is picked
//! from its probabilities.

use crate::network::argmax;
use crate::PolicyNet;
use lkmrl_sim::{sample_action, Action, ActionProbs, Agent, Decision, Observation, SimRng};
use serde::{Deserialize, Serialize};

/// How a decision turns probabilities into an action.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionSelection {
    /// Draw from the distribution, as the policy was trained (A3C is stochastic).
    #[default]
    Sample,
    /// The most probable action (ties go to the lower index), for
    /// reproducible deployment.
    Greedy,
}

impl ActionSelection {
    #[inline]
    pub fn select(self, probs: &ActionProbs, rng: &mut SimRng) -> Action {
        match self {
            ActionSelection::Sample => sample_action(probs, rng),
            ActionSelection::Greedy => Action::ALL[argmax(probs)],
        }
    }
}

/// A [`PolicyNet`] acting under a name (the model file's `name`).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyAgent {
    net: PolicyNet,
    name: String,
    selection: ActionSelection,
}

impl PolicyAgent {
    pub fn new(net: PolicyNet, name: impl Into<String>, selection: ActionSelection) -> Self {
        Self {
            net,
            name: name.into(),
            selection,
        }
    }

    pub fn net(&self) -> &PolicyNet {
        &self.net
    }

    pub fn into_net(self) -> PolicyNet {
        self.net
    }
}

impl Agent for PolicyAgent {
    fn name(&self) -> &str {
        &self.name
    }

    #[inline]
    fn probabilities(&self, observation: &Observation) -> ActionProbs {
        self.net.probabilities(observation)
    }

    #[inline]
    fn act(&mut self, observation: &Observation, rng: &mut SimRng) -> Decision {
        let probs = self.net.probabilities(observation);
        Decision {
            action: self.selection.select(&probs, rng),
            probs,
        }
    }
}
