//! Every hyper-parameter of one A3C run ([`A3cConfig`], a stage of
//! `config/train.yaml`), and which agent learns.

use lkmrl_agent::ShieldConfig;
use serde::{Deserialize, Serialize};

/// Every hyper-parameter of one A3C run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct A3cConfig {
    /// Asynchronous worker threads.
    pub workers: usize,
    /// Environments each worker steps in turn; one update covers one
    /// segment of each (1 = textbook A3C).
    pub envs_per_worker: usize,
    /// n of the n-step return (segment length).
    pub n_steps: usize,
    /// Discount per step (20 Hz).
    pub gamma: f32,
    /// Entropy bonus weight β at the start.
    pub entropy_coef: f32,
    /// β reached after `entropy_anneal_steps` environment steps (linear
    /// schedule); `None` keeps `entropy_coef` throughout.
    pub entropy_final: Option<f32>,
    pub entropy_anneal_steps: u64,
    /// Critic loss weight c_v.
    pub value_coef: f32,
    /// Gradient clipping: global L2 norm, applied to the actor's and the
    /// critic's gradient separately (they are separate networks).
    pub max_grad_norm: f32,
    /// Rewards are multiplied by this before learning (keeps value targets
    /// near unit scale; reported returns are unscaled).
    pub reward_scale: f32,
    /// Scale the observation into about [-1, 1] with the scenario's ranges
    /// (the normalisation stored with the model); `false` feeds it raw.
    pub normalize_observations: bool,
    /// Learning rates, used in order; the next one is taken on a plateau.
    pub lr_schedule: Vec<f64>,
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    pub adam_eps: f64,
    /// Scale of the initial output-layer weights (actor starts ≈ uniform).
    pub actor_init_scale: f32,
    /// Stop after this many episodes (all workers together).
    pub max_episodes: u64,
    /// Stop after this many environment steps (0 = no limit).
    pub max_env_steps: u64,
    pub plateau: PlateauConfig,
    /// Episodes per training-curve row.
    pub log_every: u64,
    /// Episodes between checkpoints (0 = none).
    pub checkpoint_every: u64,
    /// Fine-tuning only (level 2): start from the base model's final Adam
    /// moments and step count (`<base>.optim.json`, written by every stage)
    /// instead of fresh ones. Fresh moments make the first updates move every
    /// parameter by ≈ lr (Adam's bias-corrected first steps are ≈ lr·sign g).
    pub carry_optimizer_state: bool,
    /// Car learner only: the safety shield in the loop. The environment
    /// applies the shield's action; `shield_credit` says which action the
    /// learner learns from.
    pub shield: Option<ShieldConfig>,
    pub shield_credit: ShieldCredit,
    /// Opponent weights for the first episodes (then the stage's own).
    pub curriculum: Option<Curriculum>,
}

/// With the shield in the loop, the action whose log-probability the policy
/// gradient uses.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShieldCredit {
    /// The action the environment executed (the shield's when it overrode).
    #[default]
    Executed,
    /// The action the policy proposed: the shield is part of the
    /// environment, and an overridden proposal earns what its override did.
    Proposed,
}

/// Opponent draw weights used for the first `episodes` episodes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Curriculum {
    pub episodes: u64,
    /// One weight per opponent, in the stage's opponent order.
    pub weights: Vec<f64>,
}

/// The plateau rule: the episodes are cut into consecutive blocks of
/// `window` (all workers together). Blocks that end before `min_episodes`
/// only update the best mean (no decay during warm-up, so a slow start is
/// not mistaken for convergence). After each block, its mean return is
/// compared with the best block mean so far; a block that beats the best by
/// more than `min_improvement` (unscaled return) resets the counter,
/// otherwise the counter grows. After `patience` blocks without improvement
/// the learning rate moves to the next value of the schedule (the counter
/// and the best restart). At the last rate, a plateau ends the run when
/// `stop_at_final_plateau` (the paper's "while not converge").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlateauConfig {
    pub window: u64,
    pub min_episodes: u64,
    pub patience: u32,
    pub min_improvement: f32,
    pub stop_at_final_plateau: bool,
}

impl Default for PlateauConfig {
    fn default() -> Self {
        Self {
            window: 2000,
            min_episodes: 0,
            patience: 3,
            min_improvement: 0.25,
            stop_at_final_plateau: true,
        }
    }
}

impl Default for A3cConfig {
    fn default() -> Self {
        Self {
            workers: 2,
            envs_per_worker: 1,
            n_steps: 10,
            gamma: 0.99,
            entropy_coef: 0.01,
            entropy_final: None,
            entropy_anneal_steps: 0,
            value_coef: 0.5,
            normalize_observations: true,
            max_grad_norm: 5.0,
            reward_scale: 0.1,
            lr_schedule: vec![1e-4, 1e-5, 1e-6],
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            adam_eps: 1e-8,
            actor_init_scale: 0.01,
            max_episodes: 10_000,
            max_env_steps: 0,
            plateau: PlateauConfig::default(),
            log_every: 500,
            checkpoint_every: 5000,
            carry_optimizer_state: false,
            shield: None,
            shield_credit: ShieldCredit::Executed,
            curriculum: None,
        }
    }
}

impl A3cConfig {
    /// β after `env_steps` steps.
    pub fn entropy_at(&self, env_steps: u64) -> f32 {
        match self.entropy_final {
            Some(end) if self.entropy_anneal_steps > 0 => {
                let f = (env_steps as f64 / self.entropy_anneal_steps as f64).min(1.0) as f32;
                self.entropy_coef + (end - self.entropy_coef) * f
            }
            Some(end) => end,
            None => self.entropy_coef,
        }
    }
}

/// Which agent of the scenario learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Learner {
    Car,
    Pedestrian,
}
