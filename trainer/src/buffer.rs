//! The COLA gradient buffer (SPEC §3, paper Section IV): for each pedestrian
//! hypothesis (level-0 types 1–3 and the level-1 pedestrian) the base car
//! policy is run — sampling its actions (through the safety shield when its
//! training had the shield in the loop), no optimiser step — and every
//! L = `window` steps the gradient of the actor loss of that window is
//! taken, for `episodes` episodes per hypothesis (the paper stores 1000).
//!
//! What is stored ([`BufferKind`]): the **mean** form (shipped) keeps, per
//! (hypothesis, window), the mean gradient over the episodes that lasted to
//! that window, as one "episode" of the agent crate's buffer format, so COLA's
//! D draws of a hypothesis all read that mean: the expected COLA step of the
//! full buffer exactly, without the noise of drawing single episodes. The
//! **full** form keeps every (episode, window) gradient (the paper's buffer;
//! ~60 MB per 250 episodes per hypothesis in f16, not shipped). Two controls
//! in mean form tell whether the type information is what helps:
//! **pooled** (every hypothesis holds the mean over all hypotheses' episodes)
//! and **shuffled** (each episode's gradients credited to a random
//! hypothesis).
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
//! clipping unless `BufferConfig::clip_norm > 0`. `window_gradient` computes
//! it (for every window `episode_gradients` collects); the unit test at the
//! end of this file pins it against a closed form on a hand-made window.
//!
//! Why: COLA's step `θ ← θ − (α/D) Σ g` then means "α times the sample mean
//! of the window's return gradient", independent of the trainer's
//! numerical conveniences (the A3C loss divides by n and scales rewards by
//! 0.1 for the car, which shrank the stored gradients 100× and made the
//! paper's α = 1e-3 a no-op).

use crate::a3c::{actor_loss_gradient, clip_global_norm, A3cConfig, Batch};
use crate::config::BufferConfig;
use crate::net::TchNorm;
use crate::parallel::{run_jobs, THREADS};
use anyhow::{Context, Result};
use lkmrl_agent::layout::ACTOR_PARAMS;
use lkmrl_agent::{GradientBuffer, GradientBufferWriter, GradientDtype, PolicyNet, Shield};
use lkmrl_sim::{
    derive_seed, sample_action, Action, Agent, Env, Observation, Outcome, ScenarioConfig, SimRng,
};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// One collected episode: its windows' gradients, return, outcome and the
/// gradient norms before clipping.
struct EpisodeGradients {
    windows: Vec<Vec<f32>>,
    ret: f32,
    outcome: Outcome,
    norms: Vec<f32>,
}

/// One hypothesis to collect gradients against.
pub struct BufferHypothesis {
    /// Belief hypothesis name (`level0_type1`, …, `level1`).
    pub name: String,
    /// Builds a fresh copy of the pedestrian (one per thread).
    pub make: Box<dyn Fn() -> Box<dyn Agent + Send> + Sync>,
}

/// The stored forms of a collection (see the module docs).
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "snake_case")]
pub enum BufferKind {
    Mean,
    Full,
    Pooled,
    Shuffled,
}

impl BufferKind {
    /// File of this form next to the mean buffer `base` (`x.safetensors` →
    /// `x.full.safetensors`, …).
    pub fn path(self, base: &Path) -> PathBuf {
        match self {
            BufferKind::Mean => base.to_path_buf(),
            other => {
                let tag = match other {
                    BufferKind::Full => "full",
                    BufferKind::Pooled => "pooled",
                    _ => "shuffled",
                };
                base.with_extension(format!("{tag}.safetensors"))
            }
        }
    }
}

/// Per-hypothesis figures of a collection run.
#[derive(Debug, Clone, Serialize)]
pub struct BufferSummary {
    pub hypothesis: String,
    pub episodes: usize,
    pub windows: usize,
    /// Episodes that lasted to each window (the mean's denominators).
    pub window_episodes: Vec<u32>,
    pub mean_return: f32,
    pub collision_rate: f32,
    /// Mean and maximum L2 norm of the window gradients (before clipping).
    pub mean_gradient_norm: f32,
    pub max_gradient_norm: f32,
}

/// One step of a window: the observation, the car's executed action and
/// its **unscaled** reward.
pub(crate) type WindowStep = (Observation, Action, f32);

/// The stored gradient of one window (the module docs' convention) and its
/// L2 norm before clipping: `steps` are the window's L steps, `bootstrap`
/// the base critic's value (in its own units, rewards × `reward_scale`) at
/// the state after the window, 0 when the episode terminated in it.
pub(crate) fn window_gradient(
    base: &PolicyNet,
    steps: &[WindowStep],
    bootstrap: f32,
    cfg: &BufferConfig,
    a3c: &A3cConfig,
    norm: &TchNorm,
) -> Result<(Vec<f32>, f32)> {
    // The A3C loss is divided by n_steps: n_steps = 1 makes it the sum over
    // the window. The batch holds scaled rewards (to match the critic); the
    // gradient is divided by reward_scale afterwards, so the entropy weight
    // is multiplied by it here to stay β in unscaled units.
    let scale = a3c.reward_scale;
    anyhow::ensure!(scale > 0.0, "reward_scale must be positive");
    let step_cfg = A3cConfig {
        n_steps: 1,
        entropy_coef: cfg.entropy_coef * scale,
        ..a3c.clone()
    };
    let mut batch = Batch::with_capacity(steps.len());
    for (obs, action, reward) in steps {
        batch.push(obs, *action, reward * scale);
    }
    batch.discount(0, bootstrap, a3c.gamma);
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
    let norm = clip_global_norm(&mut g, cfg.clip_norm);
    Ok((g, norm))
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
    let mut shield = a3c
        .shield
        .clone()
        .map(|c| Shield::new(scenario, c))
        .transpose()?;
    ped.reset();
    let mut windows = Vec::new();
    let mut norms = Vec::new();
    let mut steps: Vec<WindowStep> = Vec::with_capacity(cfg.window);
    let outcome = loop {
        steps.clear();
        let mut ended = None;
        let mut bootstrap = None;
        for _ in 0..cfg.window {
            let probs = base.probabilities(&obs);
            let mut car = sample_action(&probs, &mut rng);
            if let Some(s) = shield.as_mut() {
                car = s.filter_observation(env.steps(), &obs, car).action;
            }
            let p = ped.act(&obs, &mut rng).action;
            let r = env.step(car, p);
            steps.push((obs, car, r.car_reward));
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
        if windows.len() < cfg.max_windows {
            let (g, n) = window_gradient(base, &steps, bootstrap, cfg, a3c, norm)?;
            norms.push(n);
            windows.push(g);
        }
        if let Some(o) = ended {
            break o;
        }
    };
    Ok(EpisodeGradients {
        windows,
        ret: env.car_return(),
        outcome,
        norms,
    })
}

/// Running per-window sums of gradients (f64) and episode counts.
#[derive(Debug, Clone, Default)]
struct WindowSums {
    sums: Vec<Vec<f64>>,
    counts: Vec<u32>,
}

impl WindowSums {
    fn add(&mut self, windows: &[Vec<f32>]) {
        for (w, g) in windows.iter().enumerate() {
            if self.sums.len() <= w {
                self.sums.push(vec![0.0; ACTOR_PARAMS]);
                self.counts.push(0);
            }
            self.sums[w]
                .iter_mut()
                .zip(g)
                .for_each(|(s, &x)| *s += x as f64);
            self.counts[w] += 1;
        }
    }

    /// The per-window means, as one episode of windows.
    fn means(&self) -> Vec<Vec<f32>> {
        self.sums
            .iter()
            .zip(&self.counts)
            .map(|(s, &n)| s.iter().map(|&x| (x / n as f64) as f32).collect())
            .collect()
    }
}

/// What a buffer is collected from and written to.
#[derive(Clone, Copy)]
pub struct BufferJob<'a> {
    /// The base car policy whose gradients are stored.
    pub base: &'a PolicyNet,
    /// Its model name (stored in the buffer).
    pub source_model: &'a str,
    pub hypotheses: &'a [BufferHypothesis],
    pub scenario: &'a ScenarioConfig,
    pub cfg: &'a BufferConfig,
    /// The base policy's training settings (γ, reward scale, the shield).
    pub a3c: &'a A3cConfig,
    pub seed: u64,
    /// The mean buffer's file.
    pub out: &'a Path,
    /// The other forms to write next to it.
    pub kinds: &'a [BufferKind],
    pub progress: bool,
}

/// Collects `cfg.episodes` episodes per hypothesis and writes the mean
/// buffer to `out` and the other requested `kinds` next to it. Episodes
/// run in blocks on two threads (episode `e` of hypothesis `h` is seeded
/// `derive_seed(derive_seed(seed, h), e)` whichever thread runs it) and are
/// summed in episode order, so the files do not depend on the split.
pub fn collect(job: &BufferJob<'_>) -> Result<Vec<BufferSummary>> {
    let BufferJob {
        base,
        source_model,
        hypotheses,
        scenario,
        cfg,
        a3c,
        seed,
        out,
        kinds,
        progress,
    } = *job;
    let dtype = if cfg.f16 {
        GradientDtype::F16
    } else {
        GradientDtype::F32
    };
    let window = cfg.window as u32;
    let mut full = GradientBufferWriter::new(window, dtype, source_model)?;
    let mut typed: Vec<WindowSums> = vec![WindowSums::default(); hypotheses.len()];
    let mut shuffled: Vec<WindowSums> = vec![WindowSums::default(); hypotheses.len()];
    let mut pooled = WindowSums::default();
    let mut label_rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
    let keep_full = kinds.contains(&BufferKind::Full);
    let mut summaries = Vec::new();
    let bar = if progress {
        indicatif::ProgressBar::new((cfg.episodes * hypotheses.len()) as u64).with_style(
            indicatif::ProgressStyle::with_template(
                "{prefix:>18} [{elapsed_precise}] {wide_bar} {pos}/{len} episodes",
            )
            .expect("valid template"),
        )
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_prefix("cola buffer");
    const BLOCK: usize = 100;
    for (h, hyp) in hypotheses.iter().enumerate() {
        let hseed = derive_seed(seed, h as u64);
        let (mut rets, mut collisions, mut norms, mut windows) = (0.0f32, 0usize, Vec::new(), 0);
        for block in (0..cfg.episodes).step_by(BLOCK) {
            let end = (block + BLOCK).min(cfg.episodes);
            let episodes = run_jobs(
                THREADS,
                block..end,
                "buffer",
                || {
                    tch::set_num_threads(1);
                    Ok((TchNorm::new(base.normalization()), (hyp.make)()))
                },
                |(norm, ped), e| {
                    episode_gradients(
                        base,
                        ped.as_mut(),
                        scenario,
                        cfg,
                        a3c,
                        norm,
                        derive_seed(hseed, e as u64),
                    )
                },
            )?;
            for ep in episodes {
                typed[h].add(&ep.windows);
                pooled.add(&ep.windows);
                shuffled[label_rng.random_range(0..hypotheses.len())].add(&ep.windows);
                if keep_full {
                    full.add_episode(&hyp.name, &ep.windows)
                        .with_context(|| format!("adding an episode of {}", hyp.name))?;
                }
                rets += ep.ret;
                collisions += usize::from(ep.outcome == Outcome::Collision);
                windows += ep.windows.len();
                norms.extend(ep.norms);
                bar.inc(1);
            }
        }
        let n = cfg.episodes.max(1) as f32;
        summaries.push(BufferSummary {
            hypothesis: hyp.name.clone(),
            episodes: cfg.episodes,
            windows,
            window_episodes: typed[h].counts.clone(),
            mean_return: rets / n,
            collision_rate: collisions as f32 / n,
            mean_gradient_norm: norms.iter().sum::<f32>() / norms.len().max(1) as f32,
            max_gradient_norm: norms.iter().copied().fold(0.0, f32::max),
        });
    }
    bar.finish_and_clear();
    // One stored episode of per-window means for each hypothesis.
    let mean_of = |sums: Vec<&WindowSums>| -> Result<GradientBuffer> {
        let mut w = GradientBufferWriter::new(window, dtype, source_model)?;
        for (hyp, s) in hypotheses.iter().zip(sums) {
            w.add_episode(&hyp.name, &s.means())?;
        }
        Ok(w.finish()?)
    };
    for &kind in [BufferKind::Mean].iter().chain(kinds) {
        let buffer = match kind {
            BufferKind::Mean => mean_of(typed.iter().collect())?,
            BufferKind::Pooled => mean_of(vec![&pooled; hypotheses.len()])?,
            BufferKind::Shuffled => mean_of(shuffled.iter().collect())?,
            BufferKind::Full => continue,
        };
        let path = kind.path(out);
        buffer
            .save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    if keep_full {
        let path = BufferKind::Full.path(out);
        full.save(&path)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(summaries)
}

/// Collects and writes `<out>` (and the other `kinds`), plus
/// `<out stem>.provenance.json`.
pub fn build_and_save(job: &BufferJob<'_>) -> Result<Vec<BufferSummary>> {
    let summaries = collect(job)?;
    let BufferJob {
        source_model,
        cfg,
        a3c,
        seed,
        out,
        ..
    } = *job;
    let info = serde_json::json!({
        "buffer": out.file_name().map(|n| n.to_string_lossy().to_string()),
        "form": "mean: one stored episode per hypothesis holding, per window, the mean gradient over the episodes that lasted to it (window_episodes)",
        "source_model": source_model,
        "seed": seed,
        "config": cfg,
        "shield_in_collection": a3c.shield,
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

#[cfg(test)]
mod tests {
    //! A hand-computed window pins the stored gradient's convention.
    //!
    //! The actor has every weight 0 except the output bias `b`, so its logits
    //! are `b` in every state and `π = softmax(b)`; the critic likewise has
    //! only its output bias `c`, so `V(s) = c` (in the critic's units,
    //! rewards × `reward_scale`). Then the only non-zero gradient is the
    //! actor's output bias, in closed form:
    //!
    //! `∂ℓ_w/∂b_j = Σ_t (π_j − [a_t = j]) Â_t + β Σ_t π_j (log π_j + H(π))`,
    //!
    //! with `Â_t = R_t − c/reward_scale`, `R_t = r_t + γ R_{t+1}` on the
    //! unscaled rewards and `R_L = c/reward_scale` (0 if terminal).
    use super::*;
    use lkmrl_agent::layout::{slot, ACTOR_LAYOUT, CRITIC_LAYOUT, CRITIC_PARAMS};
    use lkmrl_agent::Normalization;

    const BIAS: [f32; 3] = [0.3, -0.2, 0.5];
    const VALUE: f32 = 0.7;

    fn tiny_net() -> PolicyNet {
        let mut actor = vec![0.0f32; ACTOR_PARAMS];
        ACTOR_LAYOUT[slot::OUT_BIAS]
            .of_mut(&mut actor)
            .copy_from_slice(&BIAS);
        let mut critic = vec![0.0f32; CRITIC_PARAMS];
        CRITIC_LAYOUT[slot::OUT_BIAS].of_mut(&mut critic)[0] = VALUE;
        PolicyNet::new(actor, critic, Normalization::identity()).unwrap()
    }

    /// A hand-made window of L = 10 steps (unscaled car rewards).
    fn window(last_reward: f32) -> Vec<WindowStep> {
        use Action::{Accelerate as A, Cruise as C, Decelerate as D};
        let actions = [A, A, C, D, A, C, C, D, A, A];
        let rewards = [
            0.05,
            -0.01,
            0.2,
            -0.01,
            0.0,
            0.1,
            -0.3,
            0.05,
            0.0,
            last_reward,
        ];
        (0..10)
            .map(|t| {
                let obs: Observation = std::array::from_fn(|i| (t * 12 + i) as f32 * 0.1 - 3.0);
                (obs, actions[t], rewards[t])
            })
            .collect()
    }

    /// The closed form above, in f64.
    fn by_hand(steps: &[WindowStep], terminal: bool, beta: f64, a3c: &A3cConfig) -> [f64; 3] {
        let scale = a3c.reward_scale as f64;
        let z: f64 = BIAS.iter().map(|&b| (b as f64).exp()).sum();
        let pi: Vec<f64> = BIAS.iter().map(|&b| (b as f64).exp() / z).collect();
        let h: f64 = -pi.iter().map(|p| p * p.ln()).sum::<f64>();
        let v = VALUE as f64 / scale;
        let mut r = if terminal { 0.0 } else { v };
        let mut g = [0.0f64; 3];
        for (_, a, reward) in steps.iter().rev() {
            r = *reward as f64 + a3c.gamma as f64 * r;
            let adv = r - v;
            for j in 0..3 {
                let onehot = f64::from(u8::from(a.index() == j));
                g[j] += (pi[j] - onehot) * adv + beta * pi[j] * (pi[j].ln() + h);
            }
        }
        g
    }

    /// The old, wrong convention: the A3C training loss as is (mean over
    /// the L steps, rewards × reward_scale, the critic's value unscaled).
    fn old_convention(
        net: &PolicyNet,
        steps: &[WindowStep],
        bootstrap: f32,
        a3c: &A3cConfig,
    ) -> Vec<f32> {
        let cfg = A3cConfig {
            n_steps: steps.len(),
            entropy_coef: 0.0,
            ..a3c.clone()
        };
        let mut batch = Batch::with_capacity(steps.len());
        for (o, a, r) in steps {
            batch.push(o, *a, r * a3c.reward_scale);
        }
        batch.discount(0, bootstrap, a3c.gamma);
        let mut g = vec![0.0f32; ACTOR_PARAMS];
        let norm = TchNorm::new(net.normalization());
        actor_loss_gradient(
            &batch,
            net.actor_params(),
            net.critic_params(),
            &norm,
            &cfg,
            &mut g,
        )
        .unwrap();
        g
    }

    fn bias_of(g: &[f32]) -> [f32; 3] {
        ACTOR_LAYOUT[slot::OUT_BIAS].of(g).try_into().unwrap()
    }

    /// Checks `window_gradient` against the closed form; returns the stored
    /// output-bias gradient.
    fn check(terminal: bool, beta: f32, a3c: &A3cConfig) -> [f32; 3] {
        tch::set_num_threads(1);
        let net = tiny_net();
        let norm = TchNorm::new(net.normalization());
        let cfg = BufferConfig {
            window: 10,
            entropy_coef: beta,
            ..Default::default()
        };
        let steps = window(if terminal { 10.0 } else { -0.01 });
        let bootstrap = if terminal {
            0.0
        } else {
            net.value(&steps[9].0)
        };
        assert_eq!(bootstrap, if terminal { 0.0 } else { VALUE });
        let (g, norm_before) = window_gradient(&net, &steps, bootstrap, &cfg, a3c, &norm).unwrap();
        let want = by_hand(&steps, terminal, beta as f64, a3c);
        let got = bias_of(&g);
        let tol = 1e-5 * want.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        for j in 0..3 {
            assert!(
                (got[j] as f64 - want[j]).abs() <= tol,
                "bias gradient {j}: stored {} vs hand-computed {}",
                got[j],
                want[j]
            );
        }
        // Every other parameter's gradient is exactly 0 (hidden units are 0).
        let bias = ACTOR_LAYOUT[slot::OUT_BIAS].range();
        assert!(g
            .iter()
            .enumerate()
            .all(|(i, &x)| bias.contains(&i) || x == 0.0));
        let l2 = got.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm_before - l2).abs() <= 1e-6 * l2);
        eprintln!(
            "window gradient ({}, β = {beta}): stored {got:?}, by hand [{:.6}, {:.6}, {:.6}]",
            if terminal {
                "terminal"
            } else {
                "truncated, bootstrapped"
            },
            want[0],
            want[1],
            want[2]
        );
        got
    }

    #[test]
    fn window_gradient_is_the_hand_computed_sum_on_unscaled_rewards() {
        let a3c = A3cConfig::default(); // reward_scale 0.1, γ 0.99 (the car's)
        assert_eq!(a3c.reward_scale, 0.1);
        let got = check(false, 0.0, &a3c);
        // The old convention is 100× smaller (1/L = 1/10 times 0.1): it
        // would fail the check above.
        let net = tiny_net();
        let steps = window(-0.01);
        let old = bias_of(&old_convention(&net, &steps, VALUE, &a3c));
        let want = 10.0 / a3c.reward_scale; // L / reward_scale = 100
        for j in 0..3 {
            let ratio = got[j] / old[j];
            assert!(
                (ratio - want).abs() <= 1e-3 * want,
                "component {j}: stored / old convention = {ratio}, expected {want}"
            );
            assert!((got[j] - old[j]).abs() > 0.5 * got[j].abs());
        }
        eprintln!(
            "old convention (mean over L, rewards × 0.1): {old:?}; ratio stored / old = {:.4}",
            got[0] / old[0]
        );
        // A terminal window (no bootstrap) with an entropy weight: β is in
        // unscaled units.
        check(true, 0.02, &a3c);
        // The closed form holds whatever reward scale the critic was trained
        // with (here 1, the pedestrian's: then V = c in unscaled units).
        let unscaled = A3cConfig {
            reward_scale: 1.0,
            ..A3cConfig::default()
        };
        check(false, 0.0, &unscaled);
    }
}
