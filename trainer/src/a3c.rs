//! A3C (Mnih et al. 2016) for one learner against fixed opponents — the
//! paper's Algorithm 1 ("RL-base"). One readable file, CleanRL style:
//! hyper-parameters ([`A3cConfig`]), the shared optimiser, the worker loop,
//! the n-step loss and the learning-rate plateau rule.
//!
//! Design (2 CPU cores, tiny networks):
//! * The master copy of the parameters is two flat `Vec<f32>` (actor,
//!   critic) in the [`lkmrl_agent::layout`] order, with an Adam optimiser on
//!   flat vectors, behind one `Mutex`.
//! * Each of `workers` threads owns its environments and acts with the agent
//!   crate's nalgebra [`PolicyNet`] (≈1 µs per decision, the same code the
//!   nodes run). After `n_steps` steps (or the episode's end) it computes
//!   the gradient of the segment's loss with tch (forward + backward on a
//!   batch of ≤ `n_steps × envs_per_worker` rows), clips it, pushes it to
//!   the shared optimiser (one Adam step) and pulls the fresh parameters.
//!   Workers never wait for each other: this is asynchronous A3C.
//! * Returns: n-step, `R_t = r_t + γ R_{t+1}`, bootstrapped from the critic
//!   at the segment's last state unless the episode *terminated* (collision,
//!   arrival; for the pedestrian also reaching the far curb). A horizon
//!   timeout is a truncation and bootstraps.
//! * Loss per segment: `Σ_t [ -log π(a_t|s_t) Â_t - β H(π(·|s_t)) + c_v ½ (R_t - V(s_t))² ] / n_steps`
//!   with `Â_t = R_t - V(s_t)` (no gradient through `Â`).
//! * Learning rate: the schedule `lr_schedule` (1e-4 → 1e-5 → 1e-6), moved
//!   to the next value when the return plateaus (see [`PlateauConfig`]).
//!
//! Determinism: with `workers = 1` a run is a pure function of the seed.
//! With more workers the interleaving of their updates depends on thread
//! timing (inherent to A3C), so runs agree statistically, not bit for bit.
//! Every episode's seed is still fixed (`derive_seed(seed, worker, k)`).
//!
//! Checkpoints and resume (chosen approach: store and re-simulate the
//! episodes in progress). A checkpoint is the whole [`TrainState`], taken
//! right after the update during which the episode count crossed a multiple
//! of `checkpoint_every` (after all of that update's episodes are counted):
//! parameters, both Adam states, the learning-rate index and plateau state,
//! the curve and its partial `log_block`, the step counter (so the entropy
//! schedule `entropy_at(env_steps)` continues where it was), the episode
//! counters (so the opponent curriculum too), and, per worker, its
//! environments after its last update as [`SlotRecord`]s: the episode index,
//! the drawn opponent and the actions the policy proposed so far. The
//! environment, the shield, the opponents and a slot's random stream are
//! deterministic functions of the episode seed and those proposals, so a
//! resume re-simulates each episode in progress (`Slot::replay`) and gets
//! back the very same environment, shield, random stream and running return,
//! whatever parameters chose the actions. Every float of the checkpoint
//! round-trips through JSON exactly (`serde_json`'s `float_roundtrip`).
//! Hence, with `workers = 1`, a run killed at any point (even with SIGKILL)
//! and resumed from its last checkpoint ends with the same model, curve and
//! optimiser state, bit for bit, as the run that was never interrupted (only
//! wall-clock fields differ); `trainer/tests/resume.rs` checks it with the
//! real binary. With more workers a resume loses no episode either (each
//! worker's record and episode counter are published with its own updates),
//! but the result is only statistically the same, as for any two runs.
//! The replay relies on the opponents being stateless between episodes
//! apart from [`Agent::reset`] (all the trainer's opponents are).

use crate::net::{self, TchNorm};
use anyhow::{Context, Result};
use indicatif::{ProgressBar, ProgressStyle};
use lkmrl_agent::layout::{ACTOR_PARAMS, CRITIC_PARAMS};
use lkmrl_agent::{Normalization, PolicyNet, Shield, ShieldConfig};
use lkmrl_sim::{
    derive_seed, sample_action, Action, Agent, Env, Observation, Outcome, ScenarioConfig, SimRng,
    OBS_DIM,
};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Instant;
use tch::{Kind, Tensor};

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
    fn set_curriculum(&mut self, cfg: &A3cConfig, episodes: u64) {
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

/// One row of the training curve (a block of `log_every` episodes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CurveRow {
    pub episodes: u64,
    pub env_steps: u64,
    pub updates: u64,
    pub wall_s: f64,
    pub lr: f64,
    pub mean_return: f32,
    pub std_return: f32,
    pub collision_rate: f32,
    pub arrival_rate: f32,
    pub mean_episode_steps: f32,
    /// Share of the learner's steps the shield overrode (shield in the loop).
    #[serde(default)]
    pub override_rate: f32,
}

/// Adam on a flat vector (Kingma & Ba, with bias correction).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FlatAdam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: u64,
}

impl FlatAdam {
    pub fn new(len: usize) -> Self {
        Self {
            m: vec![0.0; len],
            v: vec![0.0; len],
            t: 0,
        }
    }

    /// `params ← params − lr · m̂ / (√v̂ + ε)` for the gradient `grad` of the loss.
    pub fn step(&mut self, params: &mut [f32], grad: &[f32], lr: f64, cfg: &A3cConfig) {
        self.t += 1;
        let (b1, b2) = (cfg.adam_beta1, cfg.adam_beta2);
        let c1 = 1.0 - b1.powi(self.t.min(i32::MAX as u64) as i32);
        let c2 = 1.0 - b2.powi(self.t.min(i32::MAX as u64) as i32);
        let step = (lr * c2.sqrt() / c1) as f32;
        let eps = (cfg.adam_eps * c2.sqrt()) as f32;
        let (b1, b2) = (b1 as f32, b2 as f32);
        for i in 0..params.len() {
            let g = grad[i];
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g;
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g * g;
            params[i] -= step * self.m[i] / (self.v[i].sqrt() + eps);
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
    #[serde(default)]
    pub slots: Vec<Vec<SlotRecord>>,
    /// −∞ until the first plateau block ends (JSON `null`).
    #[serde(with = "neg_inf_as_null")]
    plateau_best: f32,
    plateau_stall: u32,
    plateau_block: Vec<f32>,
    log_block: Vec<(f32, Outcome, u32)>,
    /// Shield overrides within the current log block.
    #[serde(default)]
    log_overrides: u64,
    pub converged: bool,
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
            log_overrides: 0,
            converged: false,
        }
    }

    fn lr(&self, cfg: &A3cConfig) -> f64 {
        cfg.lr_schedule[self.lr_index.min(cfg.lr_schedule.len() - 1)]
    }

    /// The run's budget is spent (or it converged).
    fn is_done(&self, cfg: &A3cConfig) -> bool {
        self.episodes >= cfg.max_episodes
            || (cfg.max_env_steps > 0 && self.env_steps >= cfg.max_env_steps)
            || self.converged
    }

    /// Records a finished episode; applies the plateau rule and the curve.
    fn finish_episode(&mut self, cfg: &A3cConfig, e: &FinishedEpisode, wall: f64) {
        let (ret, outcome, steps) = (e.ret, e.outcome, e.steps);
        self.episodes += 1;
        self.log_overrides += e.overrides as u64;
        self.log_block.push((ret, outcome, steps));
        if self.log_block.len() as u64 >= cfg.log_every.max(1) {
            let n = self.log_block.len() as f32;
            let mean = self.log_block.iter().map(|e| e.0).sum::<f32>() / n;
            let var = self
                .log_block
                .iter()
                .map(|e| (e.0 - mean).powi(2))
                .sum::<f32>()
                / n;
            let rate = |o: Outcome| self.log_block.iter().filter(|e| e.1 == o).count() as f32 / n;
            self.curve.push(CurveRow {
                episodes: self.episodes,
                env_steps: self.env_steps,
                updates: self.updates,
                wall_s: self.wall_s_before + wall,
                lr: self.lr(cfg),
                mean_return: mean,
                std_return: var.sqrt(),
                collision_rate: rate(Outcome::Collision),
                arrival_rate: rate(Outcome::Arrived),
                mean_episode_steps: self.log_block.iter().map(|e| e.2 as f32).sum::<f32>() / n,
                override_rate: self.log_overrides as f32
                    / self
                        .log_block
                        .iter()
                        .map(|e| e.2 as f32)
                        .sum::<f32>()
                        .max(1.0),
            });
            self.log_block.clear();
            self.log_overrides = 0;
        }
        self.plateau_block.push(ret);
        if self.plateau_block.len() as u64 >= cfg.plateau.window.max(1) {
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
    }

    /// The current parameters as a vehicle-side network.
    pub fn policy_net(&self, norm: Normalization) -> PolicyNet {
        PolicyNet::new(self.actor.clone(), self.critic.clone(), norm)
            .expect("parameter vectors have the layout's lengths")
    }
}

/// An episode in progress at a checkpoint: enough to re-simulate it exactly
/// (see the module docs).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct SlotRecord {
    /// The worker's episode index k (seed `derive_seed(worker_seed, k)`).
    pub episode: u64,
    /// The opponent drawn for it (index into the stage's opponents).
    pub opponent: usize,
    /// The actions the policy proposed so far, one digit
    /// ([`Action::index`]) per step.
    pub actions: String,
    /// The learner's return so far: the replay must end on it exactly.
    pub ret: f32,
}

/// Serde for an `f32` that may be −∞: JSON has no infinities, so it is
/// stored as `null`.
mod neg_inf_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(x: &f32, s: S) -> Result<S::Ok, S::Error> {
        if x.is_finite() {
            s.serialize_some(x)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f32, D::Error> {
        Ok(Option::<f32>::deserialize(d)?.unwrap_or(f32::NEG_INFINITY))
    }
}

/// Where and how often to save a resumable checkpoint.
#[derive(Debug, Clone)]
pub struct Checkpointing {
    pub path: PathBuf,
}

impl Checkpointing {
    pub fn load(&self) -> Result<Option<TrainState>> {
        if !self.path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&self.path)
            .with_context(|| format!("reading checkpoint {}", self.path.display()))?;
        let state: TrainState = serde_json::from_str(&text)
            .with_context(|| format!("parsing checkpoint {}", self.path.display()))?;
        Ok(Some(state))
    }

    pub fn save(&self, state: &TrainState) -> Result<()> {
        let tmp = self.path.with_extension("tmp");
        std::fs::write(&tmp, serde_json::to_vec(state)?)
            .with_context(|| format!("writing checkpoint {}", tmp.display()))?;
        std::fs::rename(&tmp, &self.path)
            .with_context(|| format!("renaming checkpoint to {}", self.path.display()))?;
        Ok(())
    }
}

/// One A3C run.
pub struct A3cRun<'a> {
    pub cfg: &'a A3cConfig,
    pub scenario: &'a ScenarioConfig,
    pub norm: Normalization,
    pub learner: Learner,
    pub seed: u64,
    /// Name shown on the progress bar.
    pub label: String,
    pub show_progress: bool,
    pub checkpoint: Option<Checkpointing>,
}

/// Per-worker throughput figures of a finished run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RunStats {
    pub wall_s: f64,
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: u64,
}

impl A3cRun<'_> {
    /// Trains from `init` (or from the checkpoint, when one exists) and
    /// returns the final state.
    pub fn train(
        &self,
        init: TrainState,
        opponents: &OpponentFactory<'_>,
    ) -> Result<(TrainState, RunStats)> {
        let cfg = self.cfg;
        anyhow::ensure!(cfg.workers >= 1 && cfg.envs_per_worker >= 1 && cfg.n_steps >= 1);
        anyhow::ensure!(!cfg.lr_schedule.is_empty(), "lr_schedule must not be empty");
        if let Some(c) = &cfg.shield {
            Shield::new(self.scenario, c.clone())?;
        }
        let mut state = match self
            .checkpoint
            .as_ref()
            .map(Checkpointing::load)
            .transpose()?
            .flatten()
        {
            Some(s) => {
                eprintln!(
                    "{}: resuming from checkpoint at episode {} ({} steps)",
                    self.label, s.episodes, s.env_steps
                );
                s
            }
            None => init,
        };
        state.worker_episodes.resize(cfg.workers, 0);
        state.slots.resize(cfg.workers, Vec::new());
        let start_episodes = state.episodes;
        let start_steps = state.env_steps;
        let start_updates = state.updates;
        // A checkpoint taken by the run's last update resumes as finished.
        let stop = AtomicBool::new(state.is_done(cfg));
        let shared = Mutex::new(state);
        let start = Instant::now();
        let bar = if self.show_progress {
            let b = ProgressBar::new(cfg.max_episodes);
            b.set_style(
                ProgressStyle::with_template(
                    "{prefix:>18} [{elapsed_precise}] {wide_bar} {pos}/{len} ep (eta {eta}) {msg}",
                )
                .expect("valid template"),
            );
            b.set_prefix(self.label.clone());
            b.set_position(start_episodes);
            b
        } else {
            ProgressBar::hidden()
        };
        let bar = Arc::new(bar);
        let errors: Mutex<Vec<anyhow::Error>> = Mutex::new(Vec::new());
        let workers = if stop.load(Ordering::SeqCst) {
            0
        } else {
            cfg.workers
        };
        std::thread::scope(|scope| {
            for w in 0..workers {
                let shared = &shared;
                let stop = &stop;
                let bar = bar.clone();
                let errors = &errors;
                let opp = opponents(w);
                scope.spawn(move || {
                    if let Err(e) = self.worker(w, shared, stop, &bar, opp, start) {
                        stop.store(true, Ordering::SeqCst);
                        errors.lock().unwrap().push(e);
                    }
                });
            }
        });
        bar.finish_and_clear();
        if let Some(e) = errors.into_inner().unwrap().pop() {
            return Err(e);
        }
        let mut state = shared.into_inner().unwrap();
        let wall = start.elapsed().as_secs_f64();
        state.wall_s_before += wall;
        if let Some(c) = &self.checkpoint {
            c.save(&state)?;
        }
        let stats = RunStats {
            wall_s: wall,
            env_steps: state.env_steps - start_steps,
            updates: state.updates - start_updates,
            episodes: state.episodes - start_episodes,
        };
        Ok((state, stats))
    }

    fn worker(
        &self,
        w: usize,
        shared: &Mutex<TrainState>,
        stop: &AtomicBool,
        bar: &ProgressBar,
        mut opp: Opponents,
        start: Instant,
    ) -> Result<()> {
        tch::set_num_threads(1);
        let cfg = self.cfg;
        let tnorm = TchNorm::new(&self.norm);
        let worker_seed = derive_seed(self.seed, w as u64);
        // Keep this worker's slot records in the shared state (for the
        // checkpoints; see the module docs).
        let record = self.checkpoint.is_some() && cfg.checkpoint_every > 0;
        let (mut net, mut next_episode, saved, mut lr, mut env_steps, mut episodes) = {
            let s = shared.lock().unwrap();
            (
                s.policy_net(self.norm),
                s.worker_episodes[w],
                s.slots[w].clone(),
                s.lr(cfg),
                s.env_steps,
                s.episodes,
            )
        };
        opp.set_curriculum(cfg, episodes);
        let mut slots: Vec<Slot> = Vec::with_capacity(cfg.envs_per_worker);
        for i in 0..cfg.envs_per_worker {
            match saved.get(i) {
                Some(rec) => slots.push(Slot::replay(self, worker_seed, rec, &mut opp)?),
                None => {
                    slots.push(Slot::new(self, worker_seed, next_episode, None, &mut opp));
                    next_episode += 1;
                }
            }
        }
        let rows = cfg.n_steps * cfg.envs_per_worker;
        let mut batch = Batch::with_capacity(rows);
        let mut grad_actor = vec![0.0f32; ACTOR_PARAMS];
        let mut grad_critic = vec![0.0f32; CRITIC_PARAMS];
        let mut finished: Vec<FinishedEpisode> = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            batch.clear();
            finished.clear();
            for slot in slots.iter_mut() {
                let seg_start = batch.len();
                let mut ended = None;
                for _ in 0..cfg.n_steps {
                    let o = slot.obs;
                    let probs = net.probabilities(&o);
                    let proposed = sample_action(&probs, &mut slot.rng);
                    let step = slot.step(self, proposed, &mut opp);
                    batch.push(&o, step.credited, step.reward * cfg.reward_scale);
                    if step.end.is_some() {
                        ended = step.end;
                        break;
                    }
                }
                // Bootstrap from the critic unless the episode terminated;
                // a truncation (timeout, or the car left before the
                // pedestrian crossed) bootstraps too.
                let bootstrap = match ended {
                    Some(End { terminal: true, .. }) => 0.0,
                    _ => net.value(&slot.obs),
                };
                batch.discount(seg_start, bootstrap, cfg.gamma);
                if let Some(end) = ended {
                    finished.push(FinishedEpisode {
                        ret: slot.ret,
                        outcome: end.outcome,
                        steps: slot.steps,
                        overrides: slot.overrides,
                    });
                    opp.set_curriculum(cfg, episodes);
                    *slot = Slot::new(self, worker_seed, next_episode, None, &mut opp);
                    next_episode += 1;
                }
            }

            segment_gradients(
                &batch,
                net.actor_params(),
                net.critic_params(),
                &tnorm,
                cfg,
                cfg.entropy_at(env_steps),
                &mut grad_actor,
                &mut grad_critic,
            )?;
            clip_global_norm(&mut grad_actor, cfg.max_grad_norm);
            clip_global_norm(&mut grad_critic, cfg.max_grad_norm);

            let mut checkpoint = None;
            {
                let mut s = shared.lock().unwrap();
                let s = &mut *s;
                s.actor_adam.step(&mut s.actor, &grad_actor, lr, cfg);
                s.critic_adam.step(&mut s.critic, &grad_critic, lr, cfg);
                s.updates += 1;
                s.env_steps += batch.len() as u64;
                // This worker's episodes and environments as of this update.
                s.worker_episodes[w] = next_episode;
                if record {
                    let recs = &mut s.slots[w];
                    recs.resize_with(slots.len(), SlotRecord::default);
                    for (r, slot) in recs.iter_mut().zip(&slots) {
                        slot.record_into(r);
                    }
                }
                let wall = start.elapsed().as_secs_f64();
                let before = s.episodes;
                for e in &finished {
                    s.finish_episode(cfg, e, wall);
                }
                net.actor_params_mut().copy_from_slice(&s.actor);
                net.critic_params_mut().copy_from_slice(&s.critic);
                lr = s.lr(cfg);
                env_steps = s.env_steps;
                episodes = s.episodes;
                if !finished.is_empty() {
                    bar.set_position(s.episodes.min(cfg.max_episodes));
                    if let Some(row) = s.curve.last() {
                        bar.set_message(format!(
                            "ret {:.2} coll {:.1}% lr {:.0e}",
                            row.mean_return,
                            100.0 * row.collision_rate,
                            lr
                        ));
                    }
                }
                if s.is_done(cfg) {
                    stop.store(true, Ordering::SeqCst);
                }
                // After the whole update, so that its episodes, this
                // worker's records and the parameters agree.
                if cfg.checkpoint_every > 0
                    && before / cfg.checkpoint_every != s.episodes / cfg.checkpoint_every
                {
                    checkpoint = Some(s.clone());
                }
            }
            if let (Some(state), Some(c)) = (checkpoint, &self.checkpoint) {
                let mut state = state;
                state.wall_s_before += start.elapsed().as_secs_f64();
                c.save(&state)?;
            }
        }
        Ok(())
    }
}

/// A finished training episode, as the curve records it.
#[derive(Debug, Clone, Copy)]
pub struct FinishedEpisode {
    pub ret: f32,
    pub outcome: Outcome,
    pub steps: u32,
    /// Steps the shield overrode (shield in the loop).
    pub overrides: u32,
}

/// One environment of a worker, with its current episode.
struct Slot {
    env: Env,
    obs: Observation,
    rng: SimRng,
    /// The worker's episode index k.
    episode: u64,
    opponent: usize,
    shield: Option<Shield>,
    ret: f32,
    steps: u32,
    overrides: u32,
    /// The proposed actions so far (as in [`SlotRecord::actions`]).
    actions: String,
}

/// How an episode ended.
#[derive(Debug, Clone, Copy)]
struct End {
    outcome: Outcome,
    /// Terminated (collision, arrival; the pedestrian's far curb): no
    /// bootstrap. Otherwise truncated: bootstrap from the critic.
    terminal: bool,
}

/// What one environment step gives the learner.
struct Step {
    /// The action whose log-probability the gradient uses.
    credited: Action,
    /// The learner's (unscaled) reward.
    reward: f32,
    end: Option<End>,
}

impl Slot {
    /// Episode `k` of the worker seeded `worker_seed`: the episode seed fixes
    /// the scenario draw, the opponent draw and the action sampling.
    /// `opponent` replaces the drawn opponent (a replay: the curriculum's
    /// weights may have changed since; the draw is still made, so the random
    /// stream is the same).
    fn new(
        run: &A3cRun<'_>,
        worker_seed: u64,
        k: u64,
        opponent: Option<usize>,
        opp: &mut Opponents,
    ) -> Self {
        let seed = derive_seed(worker_seed, k);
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

    /// The episode of `rec` re-simulated to where it was: the same
    /// environment, shield, opponent and random stream, bit for bit.
    fn replay(
        run: &A3cRun<'_>,
        worker_seed: u64,
        rec: &SlotRecord,
        opp: &mut Opponents,
    ) -> Result<Self> {
        anyhow::ensure!(
            rec.opponent < opp.agents.len(),
            "checkpointed episode {} has opponent {} of {}",
            rec.episode,
            rec.opponent,
            opp.agents.len()
        );
        let mut slot = Self::new(run, worker_seed, rec.episode, Some(rec.opponent), opp);
        for c in rec.actions.bytes() {
            let proposed = match c {
                b'0'..=b'2' => Action::ALL[usize::from(c - b'0')],
                _ => anyhow::bail!("checkpointed episode {}: bad action {c}", rec.episode),
            };
            // The one uniform draw `sample_action` made when the policy
            // chose `proposed` (whatever its probabilities were).
            sample_action(&[1.0; 3], &mut slot.rng);
            let step = slot.step(run, proposed, opp);
            anyhow::ensure!(
                step.end.is_none(),
                "checkpointed episode {} ended during its replay (different scenario or settings?)",
                rec.episode
            );
        }
        anyhow::ensure!(
            slot.ret.to_bits() == rec.ret.to_bits(),
            "checkpointed episode {} replays to return {} instead of {} (different scenario or settings?)",
            rec.episode,
            slot.ret,
            rec.ret
        );
        Ok(slot)
    }

    fn record_into(&self, r: &mut SlotRecord) {
        r.episode = self.episode;
        r.opponent = self.opponent;
        r.actions.clone_from(&self.actions);
        r.ret = self.ret;
    }

    /// One step with the learner's `proposed` action (the shield, if any,
    /// filters it; the opponent acts from the same observation).
    fn step(&mut self, run: &A3cRun<'_>, proposed: Action, opp: &mut Opponents) -> Step {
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
        let terminal = match run.learner {
            Learner::Car => matches!(r.outcome, Some(Outcome::Collision | Outcome::Arrived)),
            Learner::Pedestrian => {
                r.outcome == Some(Outcome::Collision) || self.env.state().ped_crossed
            }
        };
        let end = if terminal {
            Some(End {
                outcome: r.outcome.unwrap_or(Outcome::Arrived),
                terminal: true,
            })
        } else {
            r.outcome.map(|outcome| End {
                outcome,
                terminal: false,
            })
        };
        Step {
            credited,
            reward,
            end,
        }
    }
}

/// The rows of one update: observations, actions, rewards → returns.
pub struct Batch {
    pub obs: Vec<f32>,
    pub actions: Vec<i64>,
    /// Rewards, turned into n-step returns in place by [`Batch::discount`].
    pub returns: Vec<f32>,
}

impl Batch {
    pub fn with_capacity(rows: usize) -> Self {
        Self {
            obs: Vec::with_capacity(rows * OBS_DIM),
            actions: Vec::with_capacity(rows),
            returns: Vec::with_capacity(rows),
        }
    }

    pub fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.returns.clear();
    }

    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }

    pub fn push(&mut self, obs: &Observation, action: Action, reward: f32) {
        self.obs.extend_from_slice(obs);
        self.actions.push(action.index() as i64);
        self.returns.push(reward);
    }

    /// Rows `from..` are one segment: rewards → `R_t = r_t + γ R_{t+1}`, `R_end = bootstrap`.
    pub fn discount(&mut self, from: usize, bootstrap: f32, gamma: f32) {
        let mut r = bootstrap;
        for x in self.returns[from..].iter_mut().rev() {
            r = *x + gamma * r;
            *x = r;
        }
    }
}

/// Gradient of the A3C loss of `batch` with respect to the flat actor and
/// critic vectors (tch forward + backward). Also used by the COLA buffer
/// (with `value_coef` irrelevant: only the actor part is kept there).
#[allow(clippy::too_many_arguments)]
pub fn segment_gradients(
    batch: &Batch,
    actor: &[f32],
    critic: &[f32],
    norm: &TchNorm,
    cfg: &A3cConfig,
    entropy_coef: f32,
    grad_actor: &mut [f32],
    grad_critic: &mut [f32],
) -> Result<()> {
    let pa = Tensor::from_slice(actor).set_requires_grad(true);
    let pc = Tensor::from_slice(critic).set_requires_grad(true);
    let x = net::observations(norm, &batch.obs);
    let actions = Tensor::from_slice(&batch.actions).unsqueeze(1);
    let returns = Tensor::from_slice(&batch.returns);
    let logp = net::actor_logits(&pa, &x).log_softmax(-1, Kind::Float);
    let entropy = -(logp.exp() * &logp).sum_dim_intlist(-1, false, Kind::Float);
    let logp_a = logp.gather(1, &actions, false).squeeze_dim(1);
    let values = net::critic_values(&pc, &x);
    let advantage = (&returns - &values).detach();
    let scale = 1.0 / cfg.n_steps as f64;
    let actor_loss =
        (-(logp_a * advantage) - entropy * entropy_coef as f64).sum(Kind::Float) * scale;
    let critic_loss =
        (&returns - &values).square().sum(Kind::Float) * (0.5 * cfg.value_coef as f64 * scale);
    (actor_loss + critic_loss).backward();
    pa.grad().copy_data(grad_actor, ACTOR_PARAMS);
    pc.grad().copy_data(grad_critic, CRITIC_PARAMS);
    anyhow::ensure!(
        grad_actor
            .iter()
            .chain(grad_critic.iter())
            .all(|g| g.is_finite()),
        "non-finite gradient"
    );
    Ok(())
}

/// Gradient of the actor loss only (COLA buffer entries): the same
/// expression as in [`segment_gradients`], with advantages from the critic.
pub fn actor_loss_gradient(
    batch: &Batch,
    actor: &[f32],
    critic: &[f32],
    norm: &TchNorm,
    cfg: &A3cConfig,
    grad_actor: &mut [f32],
) -> Result<()> {
    let mut unused = vec![0.0f32; CRITIC_PARAMS];
    segment_gradients(
        batch,
        actor,
        critic,
        norm,
        cfg,
        cfg.entropy_coef,
        grad_actor,
        &mut unused,
    )
}

/// Scales `g` so its L2 norm is at most `max_norm`; returns the norm before.
pub fn clip_global_norm(g: &mut [f32], max_norm: f32) -> f32 {
    let norm = g.iter().map(|x| x * x).sum::<f32>().sqrt();
    if max_norm > 0.0 && norm > max_norm {
        let s = max_norm / (norm + 1e-6);
        g.iter_mut().for_each(|x| *x *= s);
    }
    norm
}

/// Writes the curve as CSV.
pub fn write_curve_csv(path: &Path, curve: &[CurveRow]) -> Result<()> {
    let mut out = String::from(
        "episodes,env_steps,updates,wall_s,lr,mean_return,std_return,collision_rate,arrival_rate,mean_episode_steps\n",
    );
    for r in curve {
        out.push_str(&format!(
            "{},{},{},{:.2},{:e},{:.4},{:.4},{:.4},{:.4},{:.1}\n",
            r.episodes,
            r.env_steps,
            r.updates,
            r.wall_s,
            r.lr,
            r.mean_return,
            r.std_return,
            r.collision_rate,
            r.arrival_rate,
            r.mean_episode_steps
        ));
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A checkpoint gives back every float bit for bit (a resumed run must
    /// continue exactly), including the plateau rule's initial −∞.
    #[test]
    fn a_checkpoint_round_trips_exactly() {
        let mut rng = SimRng::seed_from_u64(11);
        let mut finite_f32 = || loop {
            let x = f32::from_bits(rng.random::<u32>());
            if x.is_finite() {
                return x;
            }
        };
        let actor: Vec<f32> = (0..ACTOR_PARAMS).map(|_| finite_f32()).collect();
        let critic: Vec<f32> = (0..CRITIC_PARAMS).map(|_| finite_f32()).collect();
        let mut s = TrainState::new(actor, critic, 1);
        s.actor_adam.m = (0..ACTOR_PARAMS).map(|_| finite_f32()).collect();
        s.plateau_block = (0..200_000).map(|_| finite_f32()).collect();
        s.slots[0].push(SlotRecord {
            episode: 3,
            opponent: 2,
            actions: "0122".into(),
            ret: finite_f32(),
        });
        let back: TrainState = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(back.plateau_best, f32::NEG_INFINITY);
        assert_eq!(bits(&back.actor), bits(&s.actor));
        assert_eq!(bits(&back.critic), bits(&s.critic));
        assert_eq!(bits(&back.actor_adam.m), bits(&s.actor_adam.m));
        assert_eq!(bits(&back.plateau_block), bits(&s.plateau_block));
        assert_eq!(back.slots[0][0].ret.to_bits(), s.slots[0][0].ret.to_bits());
        assert_eq!(back.slots, s.slots);
        // f64 (curve rows, wall time) too.
        let mut rng = SimRng::seed_from_u64(12);
        let xs: Vec<f64> = (0..200_000)
            .map(|_| f64::from_bits(rng.random::<u64>()))
            .filter(|x| x.is_finite())
            .collect();
        let ys: Vec<f64> = serde_json::from_str(&serde_json::to_string(&xs).unwrap()).unwrap();
        assert!(xs.iter().zip(&ys).all(|(x, y)| x.to_bits() == y.to_bits()));
    }
}
