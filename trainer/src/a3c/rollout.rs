//! "Sample a batch of trajectories" of Algorithm 1: a worker's
//! environments ([`Slot`]), each with its episode's shield (car learner),
//! opponent and random stream, stepped with the learner's proposed action.

use super::{A3cConfig, A3cRun, Learner, ShieldCredit};
use lkmrl_agent::Shield;
use lkmrl_sim::{derive_seed, Action, Agent, Env, Observation, Outcome, SimRng};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// The fixed opponents: one is drawn per episode with the given weights.
pub struct Opponents {
    pub agents: Vec<Box<dyn Agent + Send>>,
    /// The stage's draw weights.
    pub base_weights: Vec<f64>,
    /// The weights in use (the curriculum's early on).
    weights: Vec<f64>,
}

impl Opponents {
    pub fn uniform(agents: Vec<Box<dyn Agent + Send>>) -> Self {
        let weights = vec![1.0; agents.len()];
        Self {
            agents,
            base_weights: weights.clone(),
            weights,
        }
    }

    /// The curriculum's weights while `episodes` is within it, else the
    /// stage's own.
    pub(super) fn set_curriculum(&mut self, cfg: &A3cConfig, episodes: u64) {
        self.weights.clone_from(&self.base_weights);
        if let Some(c) = &cfg.curriculum {
            if episodes < c.episodes && c.weights.len() == self.agents.len() {
                self.weights.clone_from(&c.weights);
            }
        }
    }

    fn draw(&self, rng: &mut SimRng) -> usize {
        let total: f64 = self.weights.iter().sum();
        let mut u = rng.random::<f64>() * total;
        for (i, w) in self.weights.iter().enumerate() {
            if u < *w {
                return i;
            }
            u -= w;
        }
        self.weights.len() - 1
    }
}

/// Builds worker `w`'s opponents (each worker owns its copies).
pub type OpponentFactory<'a> = dyn Fn(usize) -> Opponents + Sync + 'a;

/// The seed of worker `worker`'s `k`-th episode (0-based) of a stage
/// seeded `stage_seed`: any training episode can be replayed alone.
pub fn episode_seed(stage_seed: u64, worker: usize, k: u64) -> u64 {
    derive_seed(derive_seed(stage_seed, worker as u64), k)
}

/// How a training episode ended, from the learner's side.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EpisodeEnd {
    Collision,
    /// The car reached its destination: the car learner's goal; for the
    /// pedestrian learner the car left before it crossed (a truncation).
    Arrived,
    /// The pedestrian reached the far curb: the pedestrian learner's goal
    /// (the car learner's episodes never end so).
    Crossed,
    /// The horizon: a truncation.
    Timeout,
}

impl EpisodeEnd {
    /// Whether the episode *terminated* (no bootstrap from the critic)
    /// rather than being truncated.
    pub fn terminal(self, learner: Learner) -> bool {
        matches!(
            (self, learner),
            (EpisodeEnd::Collision, _)
                | (EpisodeEnd::Arrived, Learner::Car)
                | (EpisodeEnd::Crossed, Learner::Pedestrian)
        )
    }

    /// The end of an episode after a step: the simulator's `outcome`, or
    /// the pedestrian's crossing (`crossed`), which ends the pedestrian
    /// learner's episodes but not the car learner's. A collision comes
    /// first, then the crossing, then the car's arrival and the horizon.
    pub fn of_step(learner: Learner, outcome: Option<Outcome>, crossed: bool) -> Option<Self> {
        match (outcome, learner) {
            (Some(Outcome::Collision), _) => Some(EpisodeEnd::Collision),
            (_, Learner::Pedestrian) if crossed => Some(EpisodeEnd::Crossed),
            (Some(Outcome::Arrived), _) => Some(EpisodeEnd::Arrived),
            (Some(Outcome::Timeout), _) => Some(EpisodeEnd::Timeout),
            (None, _) => None,
        }
    }
}

/// A finished training episode, as the curve records it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FinishedEpisode {
    /// The learner's (unscaled) return.
    pub ret: f32,
    pub end: EpisodeEnd,
    pub steps: u32,
    /// Steps the shield overrode (shield in the loop).
    pub overrides: u32,
}

/// One environment of a worker, with its current episode.
pub(super) struct Slot {
    env: Env,
    pub(super) obs: Observation,
    pub(super) rng: SimRng,
    /// The worker's episode index k.
    pub(super) episode: u64,
    pub(super) opponent: usize,
    shield: Option<Shield>,
    pub(super) ret: f32,
    steps: u32,
    overrides: u32,
    /// The proposed actions so far (as in
    /// [`SlotRecord::actions`](super::SlotRecord::actions)).
    pub(super) actions: String,
}

/// What one environment step gives the learner.
pub(super) struct Step {
    /// The action whose log-probability the gradient uses.
    pub(super) credited: Action,
    /// The learner's (unscaled) reward.
    pub(super) reward: f32,
    pub(super) end: Option<EpisodeEnd>,
}

impl Slot {
    /// Episode `k` of worker `worker`: the episode seed ([`episode_seed`])
    /// fixes the scenario draw, the opponent draw and the action sampling.
    /// `opponent` replaces the drawn opponent (a replay: the curriculum's
    /// weights may have changed since; the draw is still made, so the random
    /// stream is the same).
    pub(super) fn new(
        run: &A3cRun<'_>,
        worker: usize,
        k: u64,
        opponent: Option<usize>,
        opp: &mut Opponents,
    ) -> Self {
        let seed = episode_seed(run.seed, worker, k);
        let mut env = Env::new(run.scenario);
        let obs = env.reset(seed);
        let mut rng = SimRng::seed_from_u64(derive_seed(seed, 1));
        let drawn = opp.draw(&mut rng);
        let opponent = opponent.unwrap_or(drawn);
        opp.agents[opponent].reset();
        let shield = match (run.learner, &run.cfg.shield) {
            (Learner::Car, Some(c)) => Some(
                Shield::new(run.scenario, c.clone()).expect("shield settings checked at start"),
            ),
            _ => None,
        };
        Self {
            env,
            obs,
            rng,
            episode: k,
            opponent,
            shield,
            ret: 0.0,
            steps: 0,
            overrides: 0,
            actions: String::new(),
        }
    }

    /// One step with the learner's `proposed` action (the shield, if any,
    /// filters it; the opponent acts from the same observation).
    pub(super) fn step(&mut self, run: &A3cRun<'_>, proposed: Action, opp: &mut Opponents) -> Step {
        let o = self.obs;
        self.actions.push(char::from(b'0' + proposed.index() as u8));
        let mut mine = proposed;
        if let Some(shield) = self.shield.as_mut() {
            let v = shield.filter_observation(self.env.steps(), &o, proposed);
            self.overrides += u32::from(v.reason.is_some());
            mine = v.action;
        }
        let credited = match run.cfg.shield_credit {
            ShieldCredit::Executed => mine,
            ShieldCredit::Proposed => proposed,
        };
        let theirs = opp.agents[self.opponent].act(&o, &mut self.rng).action;
        let (car, ped) = match run.learner {
            Learner::Car => (mine, theirs),
            Learner::Pedestrian => (theirs, mine),
        };
        let r = self.env.step(car, ped);
        let reward = match run.learner {
            Learner::Car => r.car_reward,
            Learner::Pedestrian => r.pedestrian_reward,
        };
        self.ret += reward;
        self.steps += 1;
        self.obs = self.env.observation();
        Step {
            credited,
            reward,
            end: EpisodeEnd::of_step(run.learner, r.outcome, self.env.state().ped_crossed),
        }
    }

    /// The finished episode (after a step that ended it).
    pub(super) fn finished(&self, end: EpisodeEnd) -> FinishedEpisode {
        FinishedEpisode {
            ret: self.ret,
            end,
            steps: self.steps,
            overrides: self.overrides,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The pedestrian learner's crossing is its own end, not the car's
    /// arrival (the curve used to report it as `arrival_rate`).
    #[test]
    fn episode_ends_are_named_from_the_learners_side() {
        use EpisodeEnd::*;
        use Learner::{Car, Pedestrian};
        let end = EpisodeEnd::of_step;
        assert_eq!(end(Pedestrian, None, true), Some(Crossed));
        assert_eq!(end(Pedestrian, Some(Outcome::Arrived), true), Some(Crossed));
        assert_eq!(
            end(Pedestrian, Some(Outcome::Arrived), false),
            Some(Arrived)
        );
        assert_eq!(
            end(Pedestrian, Some(Outcome::Collision), true),
            Some(Collision)
        );
        assert_eq!(
            end(Pedestrian, Some(Outcome::Timeout), false),
            Some(Timeout)
        );
        assert_eq!(end(Pedestrian, None, false), None);
        // The car learner's episode goes on after the crossing.
        assert_eq!(end(Car, None, true), None);
        assert_eq!(end(Car, Some(Outcome::Arrived), true), Some(Arrived));
        assert_eq!(end(Car, Some(Outcome::Collision), false), Some(Collision));
        assert_eq!(end(Car, Some(Outcome::Timeout), true), Some(Timeout));
        // Bootstrapping: only the learner's own goal and a collision terminate.
        assert!(Collision.terminal(Car) && Collision.terminal(Pedestrian));
        assert!(Arrived.terminal(Car) && !Arrived.terminal(Pedestrian));
        assert!(Crossed.terminal(Pedestrian));
        assert!(!Timeout.terminal(Car) && !Timeout.terminal(Pedestrian));
    }

    /// The formula `docs/design.md` gives (so a single training episode can
    /// be replayed with a plain `Env`), and distinct streams per worker.
    #[test]
    fn episode_seeds_follow_the_documented_formula() {
        assert_eq!(episode_seed(7, 1, 42), derive_seed(derive_seed(7, 1), 42));
        let seeds: std::collections::HashSet<u64> = (0..4)
            .flat_map(|w| (0..1000).map(move |k| episode_seed(7, w, k)))
            .collect();
        assert_eq!(seeds.len(), 4000);
    }
}
