//! A complete vehicle-side car for in-process evaluation: its own belief
//! filter feeding the [`CarController`] (the node suite splits the two
//! across the inference and policy nodes; the decision is the same code).

use crate::{BeliefFilter, CarController, CarDecision};
use lkmrl_sim::Observation;

/// Belief filter (optional: only COLA reads the belief) + decision core.
#[derive(Debug)]
pub struct OnlineCar {
    filter: Option<BeliefFilter>,
    controller: CarController,
}

impl OnlineCar {
    pub fn new(controller: CarController, filter: Option<BeliefFilter>) -> Self {
        Self { filter, controller }
    }

    pub fn controller(&self) -> &CarController {
        &self.controller
    }

    pub fn filter(&self) -> Option<&BeliefFilter> {
        self.filter.as_ref()
    }

    /// E.g. to switch oracle mode on with the episode's true type.
    pub fn filter_mut(&mut self) -> Option<&mut BeliefFilter> {
        self.filter.as_mut()
    }

    /// Episode start (see [`CarController::begin_episode`]); the filter
    /// goes back to its prior.
    pub fn begin_episode(&mut self, episode: u64) {
        if let Some(f) = self.filter.as_mut() {
            f.reset();
        }
        self.controller.begin_episode(episode);
    }

    /// Updates the belief with `observation` (step `step`), then decides.
    pub fn decide(&mut self, step: u32, observation: &Observation) -> CarDecision {
        let belief: &[f32] = match self.filter.as_mut() {
            Some(f) => {
                f.update(step, observation);
                f.probabilities()
            }
            None => &[],
        };
        self.controller.decide(step, observation, belief)
    }
}
