//! Training-throughput benchmark (`lkmrl-train bench`): environment steps/s
//! and updates/s of the A3C car stage for 1 and 2 workers, plus the cost of
//! one A3C update (compared with PyTorch by `trainer/benches/a3c_update.sh`).

use crate::a3c::{
    clip_global_norm, segment_gradients, A3cConfig, A3cRun, Batch, FlatAdam, Learner, Opponents,
    TrainState,
};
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

/// The cost of one A3C update on a batch of `rows` transitions, in µs:
/// the gradient alone (`segment_gradients`: tch forward + backward of the
/// actor and critic losses), and the whole update (gradient, global-norm
/// clipping, Adam on actor and critic) as the workers apply it.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct UpdateCost {
    pub rows: usize,
    pub gradient_us: f64,
    pub update_us: f64,
}

/// Median of `runs` timings of `iters` updates each on a batch of `rows`.
pub fn update_cost(rows: usize, iters: usize, runs: usize) -> Result<UpdateCost> {
    tch::set_num_threads(1);
    let scenario = ScenarioConfig::default();
    let norm = net::scenario_normalization(&scenario);
    let tn = TchNorm::new(&norm);
    let (mut a, mut c) = net::init_actor_critic(1, 0.01);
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
    let (mut adam_a, mut adam_c) = (FlatAdam::new(ACTOR_PARAMS), FlatAdam::new(CRITIC_PARAMS));
    let mut time = |optimise: bool, a: &mut Vec<f32>, c: &mut Vec<f32>| -> Result<f64> {
        let mut samples = Vec::with_capacity(runs);
        for _ in 0..runs {
            let t = Instant::now();
            for _ in 0..iters {
                segment_gradients(&batch, a, c, &tn, &cfg, cfg.entropy_coef, &mut ga, &mut gc)?;
                if optimise {
                    clip_global_norm(&mut ga, cfg.max_grad_norm);
                    clip_global_norm(&mut gc, cfg.max_grad_norm);
                    adam_a.step(a, &ga, 1e-4, &cfg);
                    adam_c.step(c, &gc, 1e-4, &cfg);
                }
            }
            samples.push(t.elapsed().as_secs_f64() * 1e6 / iters as f64);
        }
        samples.sort_by(f64::total_cmp);
        Ok(samples[samples.len() / 2])
    };
    time(true, &mut a, &mut c)?; // warm-up
    Ok(UpdateCost {
        rows,
        gradient_us: time(false, &mut a, &mut c)?,
        update_us: time(true, &mut a, &mut c)?,
    })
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
