//! What the workers share (behind one `Mutex`) and a checkpoint stores: the
//! parameters θ and their Adam states, the counters, the training curve and
//! the plateau rule that ends Algorithm 1's "while not converge".

use super::checkpoint::{neg_inf_as_null, SlotRecord};
use super::{A3cConfig, EpisodeEnd, FinishedEpisode, FlatAdam};
use lkmrl_agent::layout::{ACTOR_PARAMS, CRITIC_PARAMS};
use lkmrl_agent::{Normalization, PolicyNet};
use lkmrl_stats::Summary;
use serde::{Deserialize, Serialize};

/// One row of the training curve (a block of `log_every` episodes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurveRow {
    pub episodes: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub wall_s: f64,
    pub lr: f64,
    pub mean_return: f32,
    /// Sample standard deviation of the block's returns (`lkmrl_stats`).
    pub std_return: f32,
    pub collision_rate: f32,
    /// Share of the block's episodes that ended with the car at its
    /// destination.
    pub arrival_rate: f32,
    /// Share that ended with the pedestrian at the far curb (the
    /// pedestrian learner's goal; 0 for the car learner, whose episodes go
    /// on after the crossing).
    pub crossing_rate: f32,
    pub mean_episode_steps: f32,
    /// Share of the learner's steps the shield overrode (shield in the loop).
    pub override_rate: f32,
}

impl CurveRow {
    /// The row of a block of finished episodes.
    fn of_block(block: &[FinishedEpisode], counters: &TrainState, wall_s: f64, lr: f64) -> Self {
        let n = block.len() as f64;
        let rate =
            |end: EpisodeEnd| (block.iter().filter(|e| e.end == end).count() as f64 / n) as f32;
        let returns = Summary::of(block.iter().map(|e| f64::from(e.ret)));
        let steps: u64 = block.iter().map(|e| u64::from(e.steps)).sum();
        let overrides: u64 = block.iter().map(|e| u64::from(e.overrides)).sum();
        Self {
            episodes: counters.episodes,
            env_steps: counters.env_steps,
            updates: counters.updates,
            wall_s,
            lr,
            mean_return: returns.mean as f32,
            std_return: returns.std as f32,
            collision_rate: rate(EpisodeEnd::Collision),
            arrival_rate: rate(EpisodeEnd::Arrived),
            crossing_rate: rate(EpisodeEnd::Crossed),
            mean_episode_steps: (steps as f64 / n) as f32,
            override_rate: (overrides as f64 / steps.max(1) as f64) as f32,
        }
    }
}

/// The optimiser state a stage ends with (`<name>.optim.json`), so a
/// fine-tune can continue it.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct OptimizerState {
    pub actor_adam: FlatAdam,
    pub critic_adam: FlatAdam,
}

/// Everything the workers share; also what a checkpoint stores.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct TrainState {
    pub actor: Vec<f32>,
    pub critic: Vec<f32>,
    pub actor_adam: FlatAdam,
    pub critic_adam: FlatAdam,
    pub lr_index: usize,
    pub episodes: u64,
    pub env_steps: u64,
    pub updates: u64,
    /// Episodes started per worker (their next episode's index).
    pub worker_episodes: Vec<u64>,
    pub curve: Vec<CurveRow>,
    /// Wall time of earlier sessions of this run (resume adds to it).
    pub wall_s_before: f64,
    /// Per worker: its environments after its last update (the episodes in
    /// progress, re-simulated on resume). Kept only when checkpointing.
    pub slots: Vec<Vec<SlotRecord>>,
    /// The plateau rule's best block mean: −∞ until the first block ends
    /// (JSON `null`).
    #[serde(with = "neg_inf_as_null")]
    pub(super) plateau_best: f32,
    pub(super) plateau_stall: u32,
    /// Returns of the plateau rule's current block.
    pub(super) plateau_block: Vec<f32>,
    /// The finished episodes of the curve's current block.
    pub(super) log_block: Vec<FinishedEpisode>,
    pub converged: bool,
}

/// One worker's update, applied to the shared state.
pub(super) struct Update<'a> {
    pub worker: usize,
    pub lr: f64,
    pub grad_actor: &'a [f32],
    pub grad_critic: &'a [f32],
    /// Rows (environment steps) of the update's batch.
    pub rows: usize,
    /// The worker's next episode index after this update.
    pub next_episode: u64,
    /// Episodes that ended during the update's segments.
    pub finished: &'a [FinishedEpisode],
}

impl TrainState {
    pub fn new(actor: Vec<f32>, critic: Vec<f32>, workers: usize) -> Self {
        assert_eq!(actor.len(), ACTOR_PARAMS);
        assert_eq!(critic.len(), CRITIC_PARAMS);
        Self {
            actor_adam: FlatAdam::new(actor.len()),
            critic_adam: FlatAdam::new(critic.len()),
            actor,
            critic,
            lr_index: 0,
            episodes: 0,
            env_steps: 0,
            updates: 0,
            worker_episodes: vec![0; workers],
            curve: Vec::new(),
            wall_s_before: 0.0,
            slots: vec![Vec::new(); workers],
            plateau_best: f32::NEG_INFINITY,
            plateau_stall: 0,
            plateau_block: Vec::new(),
            log_block: Vec::new(),
            converged: false,
        }
    }

    /// The learning rate in use (the last of the schedule once past it).
    pub fn lr(&self, cfg: &A3cConfig) -> f64 {
        cfg.lr_schedule[self.lr_index.min(cfg.lr_schedule.len() - 1)]
    }

    /// The run's budget is spent (or it converged).
    pub(super) fn is_done(&self, cfg: &A3cConfig) -> bool {
        self.episodes >= cfg.max_episodes
            || (cfg.max_env_steps > 0 && self.env_steps >= cfg.max_env_steps)
            || self.converged
    }

    /// `θ ← θ + α ∇̂J` on the shared parameters (one Adam step each for the
    /// actor and the critic), then the update's counters and finished
    /// episodes. Returns whether the episode count crossed a multiple of
    /// `checkpoint_every` (a checkpoint is due).
    pub(super) fn apply(&mut self, cfg: &A3cConfig, u: &Update<'_>, wall: f64) -> bool {
        self.actor_adam
            .step(&mut self.actor, u.grad_actor, u.lr, cfg);
        self.critic_adam
            .step(&mut self.critic, u.grad_critic, u.lr, cfg);
        self.updates += 1;
        self.env_steps += u.rows as u64;
        self.worker_episodes[u.worker] = u.next_episode;
        let before = self.episodes;
        for e in u.finished {
            self.finish_episode(cfg, e, wall);
        }
        cfg.checkpoint_every > 0
            && before / cfg.checkpoint_every != self.episodes / cfg.checkpoint_every
    }

    /// Records a finished episode: the curve and the plateau rule.
    fn finish_episode(&mut self, cfg: &A3cConfig, e: &FinishedEpisode, wall: f64) {
        self.episodes += 1;
        self.log_block.push(*e);
        if self.log_block.len() as u64 >= cfg.log_every.max(1) {
            let row = CurveRow::of_block(
                &self.log_block,
                self,
                self.wall_s_before + wall,
                self.lr(cfg),
            );
            self.curve.push(row);
            self.log_block.clear();
        }
        self.plateau(cfg, e.ret);
    }

    /// The plateau rule ([`PlateauConfig`](super::PlateauConfig)). Its
    /// block mean is summed in `f32`, as the shipped models were trained:
    /// it is a control rule, not a reported statistic, and another sum
    /// order could move the learning-rate schedule.
    fn plateau(&mut self, cfg: &A3cConfig, ret: f32) {
        self.plateau_block.push(ret);
        if (self.plateau_block.len() as u64) < cfg.plateau.window.max(1) {
            return;
        }
        let mean = self.plateau_block.iter().sum::<f32>() / self.plateau_block.len() as f32;
        self.plateau_block.clear();
        if mean > self.plateau_best + cfg.plateau.min_improvement {
            self.plateau_best = mean;
            self.plateau_stall = 0;
        } else if self.episodes < cfg.plateau.min_episodes {
            self.plateau_best = self.plateau_best.max(mean);
        } else {
            self.plateau_stall += 1;
            if self.plateau_stall >= cfg.plateau.patience {
                if self.lr_index + 1 < cfg.lr_schedule.len() {
                    self.lr_index += 1;
                    self.plateau_stall = 0;
                    self.plateau_best = mean;
                } else if cfg.plateau.stop_at_final_plateau {
                    self.converged = true;
                }
            }
        }
    }

    /// The current parameters as a vehicle-side network.
    pub fn policy_net(&self, norm: Normalization) -> PolicyNet {
        PolicyNet::new(self.actor.clone(), self.critic.clone(), norm)
            .expect("parameter vectors have the layout's lengths")
    }
}
