//! N independent episodes stepped together, with automatic reset, for
//! training. Slot `i`'s `k`-th episode is seeded
//! [`BatchEnv::episode_seed`]`(base, i, k)`, so any slot can be replayed
//! alone with a plain [`Env`].

use crate::{derive_seed, Action, Env, Observation, Outcome, ScenarioConfig};

/// What a batched step produced, one entry per slot. Allocated once by
/// [`BatchEnv::new_step_buffer`] and reused.
#[derive(Debug, Clone, Default)]
pub struct BatchStep {
    pub car_rewards: Vec<f32>,
    pub pedestrian_rewards: Vec<f32>,
    /// `Some` where this step ended the slot's episode (it was then reset).
    pub outcomes: Vec<Option<Outcome>>,
    /// The observation right after the step, before any reset: the
    /// terminal observation where the episode ended.
    pub final_observations: Vec<Observation>,
}

#[derive(Debug, Clone)]
pub struct BatchEnv {
    envs: Vec<Env>,
    base_seed: u64,
    episodes_started: Vec<u64>,
    observations: Vec<Observation>,
}

impl BatchEnv {
    /// `n` environments, each reset to its first episode.
    pub fn new(cfg: &ScenarioConfig, n: usize, base_seed: u64) -> Self {
        let mut envs = vec![Env::new(cfg); n];
        let observations = envs
            .iter_mut()
            .enumerate()
            .map(|(i, env)| env.reset(Self::episode_seed(base_seed, i, 0)))
            .collect();
        Self {
            envs,
            base_seed,
            episodes_started: vec![1; n],
            observations,
        }
    }

    /// The seed of slot `slot`'s episode number `episode` (0-based).
    pub fn episode_seed(base_seed: u64, slot: usize, episode: u64) -> u64 {
        derive_seed(derive_seed(base_seed, slot as u64), episode)
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Current observation of every slot (after any auto-reset).
    pub fn observations(&self) -> &[Observation] {
        &self.observations
    }

    pub fn envs(&self) -> &[Env] {
        &self.envs
    }

    /// A result buffer of the right size for [`step`](BatchEnv::step).
    pub fn new_step_buffer(&self) -> BatchStep {
        let n = self.len();
        BatchStep {
            car_rewards: vec![0.0; n],
            pedestrian_rewards: vec![0.0; n],
            outcomes: vec![None; n],
            final_observations: vec![[0.0; 12]; n],
        }
    }

    /// Steps every slot with its pair of actions; a slot whose episode ends
    /// is reset to its next seed.
    ///
    /// # Panics
    /// If the action slices or `out` do not have one entry per slot.
    pub fn step(&mut self, car: &[Action], pedestrian: &[Action], out: &mut BatchStep) {
        let n = self.len();
        assert!(
            car.len() == n && pedestrian.len() == n && out.outcomes.len() == n,
            "BatchEnv::step: {n} slots but {} car actions, {} pedestrian actions, buffer of {}",
            car.len(),
            pedestrian.len(),
            out.outcomes.len()
        );
        for i in 0..n {
            let env = &mut self.envs[i];
            let r = env.step(car[i], pedestrian[i]);
            out.car_rewards[i] = r.car_reward;
            out.pedestrian_rewards[i] = r.pedestrian_reward;
            out.outcomes[i] = r.outcome;
            out.final_observations[i] = env.observation();
            self.observations[i] = if r.outcome.is_some() {
                let seed = Self::episode_seed(self.base_seed, i, self.episodes_started[i]);
                self.episodes_started[i] += 1;
                env.reset(seed)
            } else {
                out.final_observations[i]
            };
        }
    }
}
