//! Runs whole episodes and summarises them.

use crate::{derive_seed, Agent, Decision, Env, Observation, Outcome, SimRng, StepResult};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

/// Per-episode figures the evaluations report.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    pub seed: u64,
    pub outcome: Outcome,
    pub steps: u32,
    pub car_return: f32,
    pub pedestrian_return: f32,
    /// Seconds to reach the destination; `None` unless the car arrived.
    pub time_to_destination: Option<f32>,
    pub mean_car_speed: f32,
    pub min_clearance: f32,
}

/// One step as seen by a [`run_episode_with`] observer.
#[derive(Debug, Clone, Copy)]
pub struct StepRecord<'a> {
    /// The observation the agents decided on.
    pub observation: &'a Observation,
    pub car: &'a Decision,
    pub pedestrian: &'a Decision,
    pub result: &'a StepResult,
    /// The observation after the step.
    pub next_observation: &'a Observation,
}

/// Runs one episode from `seed` to its end.
pub fn run_episode(
    env: &mut Env,
    car: &mut dyn Agent,
    pedestrian: &mut dyn Agent,
    seed: u64,
) -> EpisodeSummary {
    run_episode_with(env, car, pedestrian, seed, |_| {})
}

/// Runs one episode, calling `observe` after every step. The environment is
/// reset with `seed`; the agents sample from a generator derived from it.
pub fn run_episode_with(
    env: &mut Env,
    car: &mut dyn Agent,
    pedestrian: &mut dyn Agent,
    seed: u64,
    mut observe: impl FnMut(StepRecord<'_>),
) -> EpisodeSummary {
    let mut rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
    car.reset();
    pedestrian.reset();
    let mut observation = env.reset(seed);
    let outcome = loop {
        let car_decision = car.act(&observation, &mut rng);
        let ped_decision = pedestrian.act(&observation, &mut rng);
        let result = env.step(car_decision.action, ped_decision.action);
        let next = env.observation();
        observe(StepRecord {
            observation: &observation,
            car: &car_decision,
            pedestrian: &ped_decision,
            result: &result,
            next_observation: &next,
        });
        observation = next;
        if let Some(outcome) = result.outcome {
            break outcome;
        }
    };
    EpisodeSummary {
        seed,
        outcome,
        steps: env.steps(),
        car_return: env.car_return(),
        pedestrian_return: env.pedestrian_return(),
        time_to_destination: (outcome == Outcome::Arrived)
            .then(|| env.steps() as f32 * env.config().dt),
        mean_car_speed: env.mean_car_speed(),
        min_clearance: env.min_clearance(),
    }
}
