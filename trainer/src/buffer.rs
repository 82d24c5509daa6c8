//! The COLA gradient buffer (SPEC §3, paper Section IV): for each pedestrian
//! hypothesis (level-0 types 1–3 and the level-1 pedestrian) the base car
//! policy is run — sampling its actions, no optimiser step — and every
//! L = `window` steps the gradient of the A3C actor loss of that window is
//! stored at (episode, window), in the agent crate's buffer format
//! ([`GradientBufferWriter`]).
//!
//! Convention of the stored gradient (the paper's `∇J` of Algorithm 1, in
//! the units of its reward): the gradient of the window's policy-gradient
//! loss
//!
//! `ℓ_w = Σ_{t in window} [ −log π(a_t|s_t) · Â_t − β H(π(·|s_t)) ]`,
//!
//! **summed** (not averaged) over the L steps, on **unscaled** rewards:
//! `Â_t = R_t − V(s_t)/reward_scale`, with `R_t` the n-step return over the
//! window (n = L, γ as in training) bootstrapped from the base critic at the
//! window's end unless the episode terminated there. The critic was trained
//! on rewards × `reward_scale`, so its values are divided by it. β is
//! `BufferConfig::entropy_coef` (default 0: `J` has no entropy term). No
//! clipping unless `BufferConfig::clip_norm > 0`.
//!
//! Why: COLA's step `θ ← θ − (α/D) Σ g` then means "α times the sample mean
//! of the window's return gradient", independent of the trainer's
//! numerical conveniences (the A3C loss divides by n and scales rewards by
//! 0.1 for the car, which shrank the stored gradients 100× and made the
//! paper's α = 1e-3 a no-op).

use crate::a3c::{actor_loss_gradient, clip_global_norm, A3cConfig, Batch};
use crate::config::BufferConfig;
use crate::net::TchNorm;
use anyhow::{Context, Result};
use lkmrl_agent::layout::ACTOR_PARAMS;
use lkmrl_agent::{GradientBuffer, GradientBufferWriter, GradientDtype, PolicyNet};
use lkmrl_sim::{derive_seed, sample_action, Agent, Env, Outcome, ScenarioConfig, SimRng};
use rand::SeedableRng;
use serde::Serialize;
use std::path::Path;

/// One collected episode: its windows' gradients, return, outcome and the
/// gradient norms before clipping.
type EpisodeGradients = (Vec<Vec<f32>>, f32, Outcome, Vec<f32>);

/// One hypothesis to collect gradients against.
pub struct BufferHypothesis {
    /// Belief hypothesis name (`level0_type1`, …, `level1`).
    pub name: String,
    /// Builds a fresh copy of the pedestrian (one per thread).
    pub make: Box<dyn Fn() -> Box<dyn Agent + Send> + Sync>,
}

/// Per-hypothesis figures of a collection run.
#[derive(Debug, Clone, Serialize)]
pub struct BufferSummary {
    pub hypothesis: String,
    pub episodes: usize,
    pub windows: usize,
    pub mean_return: f32,
    pub collision_rate: f32,
    /// Mean and maximum L2 norm of the stored gradients (before clipping).
    pub mean_gradient_norm: f32,
    pub max_gradient_norm: f32,
}

/// The windows of one episode of `base` against `ped`.
#[allow(clippy::too_many_arguments)]
fn episode_gradients(
    base: &PolicyNet,
    ped: &mut dyn Agent,
    scenario: &ScenarioConfig,
    cfg: &BufferConfig,
    a3c: &A3cConfig,
    norm: &TchNorm,
    seed: u64,
) -> Result<EpisodeGradients> {
    let mut env = Env::new(scenario);
    let mut obs = env.reset(seed);
    let mut rng = SimRng::seed_from_u64(derive_seed(seed, 1));
    ped.reset();
    let mut windows = Vec::new();
    let mut norms = Vec::new();
    let mut batch = Batch::with_capacity(cfg.window);
    // n_steps = 1: the A3C loss is divided by n_steps, so this makes it the
    // sum over the window. The batch holds scaled rewards (to match the
    // critic); the gradient is divided by reward_scale afterwards, so the
    // entropy weight is multiplied by it here to stay β in unscaled units.
    let scale = a3c.reward_scale;
    anyhow::ensure!(scale > 0.0, "reward_scale must be positive");
    let step_cfg = A3cConfig {
        n_steps: 1,
        entropy_coef: cfg.entropy_coef * scale,
        ..a3c.clone()
    };
    let outcome = loop {
        batch.clear();
        let mut ended = None;
        let mut bootstrap = None;
        for _ in 0..cfg.window {
            let probs = base.probabilities(&obs);
            let car = sample_action(&probs, &mut rng);
            let p = ped.act(&obs, &mut rng).action;
            let r = env.step(car, p);
            batch.push(&obs, car, r.car_reward * a3c.reward_scale);
            obs = env.observation();
            if let Some(o) = r.outcome {
                ended = Some(o);
                bootstrap = Some(if o == Outcome::Timeout {
                    base.value(&obs)
                } else {
                    0.0
                });
                break;
            }
        }
        let bootstrap = bootstrap.unwrap_or_else(|| base.value(&obs));
        batch.discount(0, bootstrap, a3c.gamma);
        if windows.len() < cfg.max_windows {
            let mut g = vec![0.0f32; ACTOR_PARAMS];
            actor_loss_gradient(
                &batch,
                base.actor_params(),
                base.critic_params(),
                norm,
                &step_cfg,
                &mut g,
            )?;
            g.iter_mut().for_each(|x| *x /= scale);
            norms.push(clip_global_norm(&mut g, cfg.clip_norm));
            windows.push(g);
        }
        if let Some(o) = ended {
            break o;
        }
    };
    Ok((windows, env.car_return(), outcome, norms))
}

/// Collects the buffer for every hypothesis (episodes split over two
/// threads; episode `e` of hypothesis `h` is seeded
/// `derive_seed(derive_seed(seed, h), e)` whichever thread runs it).
pub fn collect(
    base: &PolicyNet,
    source_model: &str,
    hypotheses: &[BufferHypothesis],
    scenario: &ScenarioConfig,
    cfg: &BufferConfig,
    a3c: &A3cConfig,
    seed: u64,
) -> Result<(GradientBuffer, Vec<BufferSummary>)> {
    let dtype = if cfg.f16 {
        GradientDtype::F16
    } else {
        GradientDtype::F32
    };
    let mut writer = GradientBufferWriter::new(cfg.window as u32, dtype, source_model)?;
    let mut summaries = Vec::new();
    for (h, hyp) in hypotheses.iter().enumerate() {
        let hseed = derive_seed(seed, h as u64);
        let threads = 2usize;
        let results: Vec<Result<Vec<(usize, EpisodeGradients)>>> = std::thread::scope(|scope| {
            let handles: Vec<_> = (0..threads)
                .map(|t| {
                    let make = &hyp.make;
                    scope.spawn(move || {
                        tch::set_num_threads(1);
                        let norm = TchNorm::new(base.normalization());
                        let mut ped = make();
                        let mut out = Vec::new();
                        for e in (t..cfg.episodes).step_by(threads) {
                            let g = episode_gradients(
                                base,
                                ped.as_mut(),
                                scenario,
                                cfg,
                                a3c,
                                &norm,
                                derive_seed(hseed, e as u64),
                            )?;
                            out.push((e, g));
                        }
                        Ok(out)
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("buffer thread"))
                .collect()
        });
        let mut episodes = Vec::new();
        for r in results {
            episodes.extend(r?);
        }
        episodes.sort_by_key(|e| e.0);
        let mut windows = 0;
        let mut norms = Vec::new();
        for (_, (w, _, _, n)) in &episodes {
            writer
                .add_episode(&hyp.name, w)
                .with_context(|| format!("adding an episode of {}", hyp.name))?;
            windows += w.len();
            norms.extend_from_slice(n);
        }
        let n = episodes.len().max(1) as f32;
        summaries.push(BufferSummary {
            hypothesis: hyp.name.clone(),
            episodes: episodes.len(),
            windows,
            mean_return: episodes.iter().map(|e| e.1 .1).sum::<f32>() / n,
            collision_rate: episodes
                .iter()
                .filter(|e| e.1 .2 == Outcome::Collision)
                .count() as f32
                / n,
            mean_gradient_norm: norms.iter().sum::<f32>() / norms.len().max(1) as f32,
            max_gradient_norm: norms.iter().copied().fold(0.0, f32::max),
        });
    }
    Ok((writer.finish()?, summaries))
}

/// Collects and writes `<out>`, plus `<out stem>.provenance.json`.
#[allow(clippy::too_many_arguments)]
pub fn build_and_save(
    base: &PolicyNet,
    source_model: &str,
    hypotheses: &[BufferHypothesis],
    scenario: &ScenarioConfig,
    cfg: &BufferConfig,
    a3c: &A3cConfig,
    seed: u64,
    out: &Path,
) -> Result<Vec<BufferSummary>> {
    let (buffer, summaries) = collect(base, source_model, hypotheses, scenario, cfg, a3c, seed)?;
    buffer
        .save(out)
        .with_context(|| format!("writing {}", out.display()))?;
    let info = serde_json::json!({
        "buffer": out.file_name().map(|n| n.to_string_lossy().to_string()),
        "source_model": source_model,
        "seed": seed,
        "config": cfg,
        "loss": {
            "convention": "sum over the window's L steps of -log pi(a|s) * A - beta * H, unscaled rewards (A = R - V / reward_scale, R the L-step return bootstrapped from the base critic)",
            "gamma": a3c.gamma,
            "entropy_coef": cfg.entropy_coef,
            "critic_reward_scale": a3c.reward_scale,
            "clip_norm": cfg.clip_norm,
        },
        "hypotheses": summaries,
    });
    let prov = out.with_extension("provenance.json");
    std::fs::write(&prov, serde_json::to_string_pretty(&info)? + "\n")
        .with_context(|| format!("writing {}", prov.display()))?;
    Ok(summaries)
}
