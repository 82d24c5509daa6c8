//! Training-throughput benchmark (`lkmrl-train bench`): environment steps/s
//! and updates/s of the A3C car stage for 1 and 2 workers, plus the cost of
//! one gradient computation.

use crate::a3c::{segment_gradients, A3cConfig, A3cRun, Batch, Learner, Opponents, TrainState};
use crate::net::{self, TchNorm};
use crate::pipeline::level0_pedestrians;
use anyhow::Result;
use lkmrl_agent::layout::{ACTOR_PARAMS, CRITIC_PARAMS};
use lkmrl_sim::{Action, Env, ScenarioConfig};
use serde::Serialize;
use std::time::Instant;

#[derive(Debug, Clone, Serialize)]
pub struct BenchRow {
    pub workers: usize,
    pub envs_per_worker: usize,
    pub wall_s: f64,
    pub env_steps: u64,
    pub updates: u64,
    pub steps_per_s: f64,
    pub updates_per_s: f64,
}

/// µs per `segment_gradients` call on a batch of `rows`.
pub fn gradient_cost_us(rows: usize, iters: usize) -> Result<f64> {
    tch::set_num_threads(1);
    let scenario = ScenarioConfig::default();
    let norm = net::scenario_normalization(&scenario);
    let tn = TchNorm::new(&norm);
    let (a, c) = net::init_actor_critic(1, 0.01);
    let cfg = A3cConfig::default();
    let mut env = Env::new(&scenario);
    let mut batch = Batch::with_capacity(rows);
    let mut o = env.reset(3);
    for i in 0..rows {
        batch.push(&o, Action::ALL[i % 3], 0.01);
        env.step(Action::Cruise, Action::Accelerate);
        o = env.observation();
    }
    batch.discount(0, 0.0, 0.99);
    let (mut ga, mut gc) = (vec![0.0; ACTOR_PARAMS], vec![0.0; CRITIC_PARAMS]);
    for _ in 0..iters / 10 {
        segment_gradients(
            &batch,
            &a,
            &c,
            &tn,
            &cfg,
            cfg.entropy_coef,
            &mut ga,
            &mut gc,
        )?;
    }
    let t = Instant::now();
    for _ in 0..iters {
        segment_gradients(
            &batch,
            &a,
            &c,
            &tn,
            &cfg,
            cfg.entropy_coef,
            &mut ga,
            &mut gc,
        )?;
    }
    Ok(t.elapsed().as_secs_f64() * 1e6 / iters as f64)
}

/// Trains the level-1 car from scratch for `steps` environment steps.
pub fn throughput(
    workers: usize,
    envs_per_worker: usize,
    steps: u64,
    seed: u64,
) -> Result<BenchRow> {
    let scenario = ScenarioConfig::default();
    let cfg = A3cConfig {
        workers,
        envs_per_worker,
        max_episodes: u64::MAX,
        max_env_steps: steps,
        checkpoint_every: 0,
        ..Default::default()
    };
    let norm = net::scenario_normalization(&scenario);
    let (a, c) = net::init_actor_critic(seed, cfg.actor_init_scale);
    let run = A3cRun {
        cfg: &cfg,
        scenario: &scenario,
        norm,
        learner: Learner::Car,
        seed,
        label: "bench".into(),
        show_progress: false,
        checkpoint: None,
    };
    let factory = |_w: usize| Opponents::uniform(level0_pedestrians(&scenario));
    let (_, stats) = run.train(TrainState::new(a, c, workers), &factory)?;
    Ok(BenchRow {
        workers,
        envs_per_worker,
        wall_s: stats.wall_s,
        env_steps: stats.env_steps,
        updates: stats.updates,
        steps_per_s: stats.env_steps as f64 / stats.wall_s,
        updates_per_s: stats.updates as f64 / stats.wall_s,
    })
}
