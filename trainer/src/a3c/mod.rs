//! A3C (Mnih et al. 2016) for one learner against fixed opponents: the
//! paper's Algorithm 1 ("RL-base"),
//!
//! ```text
//! while not converge:
//!     sample a batch of trajectories D against the level-(k−1) opponents
//!     θ ← θ + α ∇̂J(θ, D)
//! ```
//!
//! This file is that loop ([`A3cRun::train`], one [`Worker`] per thread);
//! the parts are in their own modules: the hyper-parameters ([`config`]),
//! the environments and opponents that produce the trajectories
//! ([`rollout`]), the gradient and the optimiser step ([`gradient`]), the
//! shared state with the curve and the plateau rule that decides
//! "converge" ([`state`]), checkpoint and resume by replay ([`checkpoint`])
//! and the curve's files ([`curve`]).
//!
//! Design (2 CPU cores, tiny networks):
//! * The master copy of θ is two flat `Vec<f32>` (actor, critic) in the
//!   [`lkmrl_agent::layout`] order, with an Adam optimiser on flat vectors,
//!   behind one `Mutex`.
//! * Each of `workers` threads owns its environments and acts with the agent
//!   crate's [`PolicyNet`] (≈1 µs per decision, the same code the
//!   nodes run). After `n_steps` steps (or the episode's end) in each of its
//!   environments it computes the gradient of the segments' loss with tch
//!   (forward + backward on a batch of ≤ `n_steps × envs_per_worker` rows),
//!   clips it, pushes it to the shared optimiser (one Adam step) and pulls
//!   the fresh parameters. Workers never wait for each other: this is
//!   asynchronous A3C.
//! * Returns: n-step, `R_t = r_t + γ R_{t+1}`, bootstrapped from the critic
//!   at the segment's last state unless the episode *terminated* (collision,
//!   the learner's goal: the car's arrival, the pedestrian's crossing). A
//!   horizon timeout, or for the pedestrian the car leaving first, is a
//!   truncation and bootstraps.
//! * Loss per segment: `Σ_t [ -log π(a_t|s_t) Â_t - β H(π(·|s_t)) + c_v ½ (R_t - V(s_t))² ] / n_steps`
//!   with `Â_t = R_t - V(s_t)` (no gradient through `Â`).
//! * Learning rate: the schedule `lr_schedule` (1e-4 → 1e-5 → 1e-6), moved
//!   to the next value when the return plateaus (see [`PlateauConfig`]).
//!
//! Determinism: with `workers = 1` a run is a pure function of the seed.
//! With more workers the interleaving of their updates depends on thread
//! timing (inherent to A3C), so runs agree statistically, not bit for bit.
//! Every episode's seed is still fixed ([`episode_seed`]), and a run
//! resumes from a checkpoint exactly ([`checkpoint`]).

mod checkpoint;
mod config;
pub mod curve;
mod gradient;
mod rollout;
mod state;

pub use checkpoint::{Checkpointing, SlotRecord};
pub use config::{A3cConfig, Curriculum, Learner, PlateauConfig, ShieldCredit};
pub use gradient::{actor_loss_gradient, clip_global_norm, segment_gradients, Batch, FlatAdam};
pub use rollout::{episode_seed, EpisodeEnd, FinishedEpisode, OpponentFactory, Opponents};
pub use state::{CurveRow, OptimizerState, TrainState};

use crate::net::TchNorm;
use anyhow::Result;
use indicatif::{ProgressBar, ProgressStyle};
use lkmrl_agent::layout::{ACTOR_PARAMS, CRITIC_PARAMS};
use lkmrl_agent::{Normalization, PolicyNet, Shield};
use lkmrl_sim::{sample_action, ScenarioConfig};
use rollout::Slot;
use serde::{Deserialize, Serialize};
use state::Update;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;
use std::time::Instant;

/// One A3C run.
pub struct A3cRun<'a> {
    pub cfg: &'a A3cConfig,
    pub scenario: &'a ScenarioConfig,
    pub norm: Normalization,
    pub learner: Learner,
    /// The stage's seed: every episode's follows from it ([`episode_seed`]).
    pub seed: u64,
    /// Name shown on the progress bar.
    pub label: String,
    pub show_progress: bool,
    pub checkpoint: Option<Checkpointing>,
}

/// Throughput figures of a finished run (this session's part of it).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RunStats {
    pub wall_s: f64,
    pub env_steps: u64,
    pub updates: u64,
    pub episodes: u64,
}

/// What the workers share.
struct Shared<'a> {
    state: Mutex<TrainState>,
    /// Set when the run is done (budget, convergence) or a worker failed.
    stop: AtomicBool,
    bar: ProgressBar,
    start: Instant,
    errors: Mutex<Vec<anyhow::Error>>,
    run: &'a A3cRun<'a>,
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
        {
            Some(Some(s)) => {
                eprintln!(
                    "{}: resuming from checkpoint at episode {} ({} steps)",
                    self.label, s.episodes, s.env_steps
                );
                s
            }
            _ => init,
        };
        state.worker_episodes.resize(cfg.workers, 0);
        state.slots.resize(cfg.workers, Vec::new());
        let (start_episodes, start_steps, start_updates) =
            (state.episodes, state.env_steps, state.updates);
        // A checkpoint taken by the run's last update resumes as finished.
        let done = state.is_done(cfg);
        let shared = Shared {
            bar: self.progress_bar(start_episodes),
            state: Mutex::new(state),
            stop: AtomicBool::new(done),
            start: Instant::now(),
            errors: Mutex::new(Vec::new()),
            run: self,
        };
        let workers = if done { 0 } else { cfg.workers };
        std::thread::scope(|scope| {
            for w in 0..workers {
                let shared = &shared;
                let opponents = opponents(w);
                scope.spawn(move || {
                    if let Err(e) = Worker::start(shared, w, opponents).and_then(|w| w.run(shared))
                    {
                        shared.stop.store(true, Ordering::SeqCst);
                        shared.errors.lock().unwrap().push(e);
                    }
                });
            }
        });
        shared.bar.finish_and_clear();
        if let Some(e) = shared.errors.into_inner().unwrap().pop() {
            return Err(e);
        }
        let mut state = shared.state.into_inner().unwrap();
        let wall = shared.start.elapsed().as_secs_f64();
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

    fn progress_bar(&self, position: u64) -> ProgressBar {
        if !self.show_progress {
            return ProgressBar::hidden();
        }
        let b = ProgressBar::new(self.cfg.max_episodes).with_style(
            ProgressStyle::with_template(
                "{prefix:>18} [{elapsed_precise}] {wide_bar} {pos}/{len} ep (eta {eta}) {msg}",
            )
            .expect("valid template"),
        );
        b.set_prefix(self.label.clone());
        b.set_position(position);
        b
    }
}

/// One asynchronous worker: its environments, its copy of θ and its
/// opponents.
struct Worker {
    index: usize,
    net: PolicyNet,
    slots: Vec<Slot>,
    opponents: Opponents,
    /// Its next episode index.
    next_episode: u64,
    /// As of its last update: the learning rate and the shared counters
    /// (the entropy schedule and the curriculum follow them).
    lr: f64,
    env_steps: u64,
    episodes: u64,
    batch: Batch,
    grad_actor: Vec<f32>,
    grad_critic: Vec<f32>,
    finished: Vec<FinishedEpisode>,
    tnorm: TchNorm,
}

impl Worker {
    /// Worker `index` with the shared parameters; its episodes in progress
    /// at a checkpoint are re-simulated ([`checkpoint`]).
    fn start(shared: &Shared<'_>, index: usize, mut opponents: Opponents) -> Result<Self> {
        tch::set_num_threads(1);
        let run = shared.run;
        let cfg = run.cfg;
        let (net, mut next_episode, saved, lr, env_steps, episodes) = {
            let s = shared.state.lock().unwrap();
            (
                s.policy_net(run.norm),
                s.worker_episodes[index],
                s.slots[index].clone(),
                s.lr(cfg),
                s.env_steps,
                s.episodes,
            )
        };
        opponents.set_curriculum(cfg, episodes);
        let mut slots = Vec::with_capacity(cfg.envs_per_worker);
        for i in 0..cfg.envs_per_worker {
            match saved.get(i) {
                Some(rec) => slots.push(checkpoint::replay(run, index, rec, &mut opponents)?),
                None => {
                    slots.push(Slot::new(run, index, next_episode, None, &mut opponents));
                    next_episode += 1;
                }
            }
        }
        Ok(Self {
            index,
            net,
            slots,
            opponents,
            next_episode,
            lr,
            env_steps,
            episodes,
            batch: Batch::with_capacity(cfg.n_steps * cfg.envs_per_worker),
            grad_actor: vec![0.0; ACTOR_PARAMS],
            grad_critic: vec![0.0; CRITIC_PARAMS],
            finished: Vec::new(),
            tnorm: TchNorm::new(&run.norm),
        })
    }

    /// Algorithm 1 until the run is done.
    fn run(mut self, shared: &Shared<'_>) -> Result<()> {
        let cfg = shared.run.cfg;
        while !shared.stop.load(Ordering::Relaxed) {
            self.sample_trajectories(shared.run);
            segment_gradients(
                &self.batch,
                self.net.actor_params(),
                self.net.critic_params(),
                &self.tnorm,
                cfg,
                cfg.entropy_at(self.env_steps),
                &mut self.grad_actor,
                &mut self.grad_critic,
            )?;
            clip_global_norm(&mut self.grad_actor, cfg.max_grad_norm);
            clip_global_norm(&mut self.grad_critic, cfg.max_grad_norm);
            self.update(shared)?;
        }
        Ok(())
    }

    /// "Sample a batch of trajectories": `n_steps` steps (or to the
    /// episode's end) in each environment, with their n-step returns; an
    /// environment whose episode ended starts the next one.
    fn sample_trajectories(&mut self, run: &A3cRun<'_>) {
        let cfg = run.cfg;
        self.batch.clear();
        self.finished.clear();
        for slot in self.slots.iter_mut() {
            let segment = self.batch.len();
            let mut end = None;
            for _ in 0..cfg.n_steps {
                let o = slot.obs;
                let proposed = sample_action(&self.net.probabilities(&o), &mut slot.rng);
                let step = slot.step(run, proposed, &mut self.opponents);
                self.batch
                    .push(&o, step.credited, step.reward * cfg.reward_scale);
                end = step.end;
                if end.is_some() {
                    break;
                }
            }
            // Bootstrap from the critic unless the episode terminated.
            let bootstrap = match end {
                Some(e) if e.terminal(run.learner) => 0.0,
                _ => self.net.value(&slot.obs),
            };
            self.batch.discount(segment, bootstrap, cfg.gamma);
            if let Some(end) = end {
                self.finished.push(slot.finished(end));
                self.opponents.set_curriculum(cfg, self.episodes);
                *slot = Slot::new(
                    run,
                    self.index,
                    self.next_episode,
                    None,
                    &mut self.opponents,
                );
                self.next_episode += 1;
            }
        }
    }

    /// "θ ← θ + α ∇̂J" on the shared parameters, then the fresh θ back;
    /// the progress bar, the stop flag and a checkpoint when one is due.
    fn update(&mut self, shared: &Shared<'_>) -> Result<()> {
        let run = shared.run;
        let cfg = run.cfg;
        let checkpoint = {
            let mut s = shared.state.lock().unwrap();
            let due = s.apply(
                cfg,
                &Update {
                    worker: self.index,
                    lr: self.lr,
                    grad_actor: &self.grad_actor,
                    grad_critic: &self.grad_critic,
                    rows: self.batch.len(),
                    next_episode: self.next_episode,
                    finished: &self.finished,
                },
                shared.start.elapsed().as_secs_f64(),
            );
            // This worker's environments as of this update.
            if run.checkpoint.is_some() && cfg.checkpoint_every > 0 {
                checkpoint::record(&self.slots, &mut s.slots[self.index]);
            }
            self.net.actor_params_mut().copy_from_slice(&s.actor);
            self.net.critic_params_mut().copy_from_slice(&s.critic);
            self.lr = s.lr(cfg);
            self.env_steps = s.env_steps;
            self.episodes = s.episodes;
            if !self.finished.is_empty() {
                shared.bar.set_position(s.episodes.min(cfg.max_episodes));
                if let Some(row) = s.curve.last() {
                    shared.bar.set_message(format!(
                        "ret {:.2} coll {:.1}% lr {:.0e}",
                        row.mean_return,
                        100.0 * row.collision_rate,
                        self.lr
                    ));
                }
            }
            if s.is_done(cfg) {
                shared.stop.store(true, Ordering::SeqCst);
            }
            // After the whole update, so that its episodes, this worker's
            // records and the parameters agree.
            (due && run.checkpoint.is_some()).then(|| s.clone())
        };
        if let (Some(mut state), Some(c)) = (checkpoint, &run.checkpoint) {
            state.wall_s_before += shared.start.elapsed().as_secs_f64();
            c.save(&state)?;
        }
        Ok(())
    }
}
