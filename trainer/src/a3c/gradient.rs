//! The update of Algorithm 1, `θ ← θ + α ∇̂J`: the rows of a segment and
//! their n-step returns ([`Batch`]), the gradient of the A3C loss with tch
//! ([`segment_gradients`]), global-norm clipping and Adam on the flat
//! parameter vectors ([`FlatAdam`]).

use super::A3cConfig;
use crate::net::{self, TchNorm};
use anyhow::Result;
use lkmrl_agent::layout::{ACTOR_PARAMS, CRITIC_PARAMS};
use lkmrl_sim::{Action, Observation, OBS_DIM};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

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

#[cfg(test)]
impl FlatAdam {
    /// An Adam state from its moments and step count (tests).
    pub(crate) fn from_parts(m: Vec<f32>, v: Vec<f32>, t: u64) -> Self {
        assert_eq!(m.len(), v.len());
        Self { m, v, t }
    }

    /// The moments and the step count (tests).
    pub(crate) fn parts(&self) -> (&[f32], &[f32], u64) {
        (&self.m, &self.v, self.t)
    }
}
