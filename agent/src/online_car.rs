//! A complete vehicle-side car for in-process evaluation: its own belief
//! per pedestrian track feeding the [`CarController`] (the node suite
//! splits the two across the inference and policy nodes; the decision is
//! the same code).

use crate::{CarController, CarDecision, NoBeliefs, TrackBeliefs};
use lkmrl_sim::{Observation, SceneView};

/// Beliefs (optional: only COLA reads them) + decision core.
#[derive(Debug)]
pub struct OnlineCar {
    beliefs: Option<TrackBeliefs>,
    controller: CarController,
    /// The view of a single observation, reused.
    view: SceneView,
}

impl OnlineCar {
    pub fn new(controller: CarController, beliefs: Option<TrackBeliefs>) -> Self {
        Self {
            beliefs,
            controller,
            view: SceneView::with_capacity(),
        }
    }

    pub fn controller(&self) -> &CarController {
        &self.controller
    }

    pub fn beliefs(&self) -> Option<&TrackBeliefs> {
        self.beliefs.as_ref()
    }

    /// E.g. to switch oracle mode on with a track's true type.
    pub fn beliefs_mut(&mut self) -> Option<&mut TrackBeliefs> {
        self.beliefs.as_mut()
    }

    /// Episode start (see [`CarController::begin_episode`]); every track's
    /// belief goes back to the prior.
    pub fn begin_episode(&mut self, episode: u64) {
        if let Some(b) = self.beliefs.as_mut() {
            b.reset();
        }
        self.controller.begin_episode(episode);
    }

    /// Updates the beliefs with `view` (step `step`), then decides.
    pub fn decide_view(&mut self, step: u32, view: &SceneView) -> CarDecision {
        match self.beliefs.as_mut() {
            Some(b) => {
                b.update(self.controller.scenario(), step, view);
                self.controller.decide(step, view, &*b)
            }
            None => self.controller.decide(step, view, &NoBeliefs),
        }
    }

    /// [`decide_view`](OnlineCar::decide_view) on the paper's single
    /// pedestrian's 12 values.
    pub fn decide(&mut self, step: u32, observation: &Observation) -> CarDecision {
        let mut view = std::mem::take(&mut self.view);
        view.set_from_observation(self.controller.scenario(), observation);
        let d = self.decide_view(step, &view);
        self.view = view;
        d
    }
}
