//! The trainer's tch side of the networks: a functional forward pass over
//! the flat parameter vectors of [`lkmrl_agent::layout`], so the very same
//! `Vec<f32>` the vehicle-side `PolicyNet` evaluates is what torch
//! differentiates. Also the parameter initialisation and the fixed input
//! normalisation derived from the scenario.

use lkmrl_agent::layout::{
    slot, ParamTensor, ACTOR_LAYOUT, ACTOR_PARAMS, CRITIC_LAYOUT, CRITIC_PARAMS, INPUTS,
};
use lkmrl_agent::Normalization;
use lkmrl_sim::{obs, ScenarioConfig, SimRng};
use rand::{Rng, SeedableRng};
use tch::{Kind, Tensor};

/// `fc1 → ReLU → fc2 → ReLU → out` on a flat parameter tensor (`params`
/// holds one network in layout order; `x` is `[batch, 12]`, normalised).
pub fn mlp(params: &Tensor, layout: &[ParamTensor; 6], x: &Tensor) -> Tensor {
    let part = |i: usize| {
        let t = &layout[i];
        let shape: Vec<i64> = t.shape().iter().map(|&d| d as i64).collect();
        params
            .narrow(0, t.offset as i64, t.len() as i64)
            .view(shape.as_slice())
    };
    x.linear(&part(slot::FC1_WEIGHT), Some(part(slot::FC1_BIAS)))
        .relu()
        .linear(&part(slot::FC2_WEIGHT), Some(part(slot::FC2_BIAS)))
        .relu()
        .linear(&part(slot::OUT_WEIGHT), Some(part(slot::OUT_BIAS)))
}

/// The normalisation as two `[12]` tensors.
pub struct TchNorm {
    mean: Tensor,
    std: Tensor,
}

impl TchNorm {
    pub fn new(norm: &Normalization) -> Self {
        Self {
            mean: Tensor::from_slice(norm.mean()),
            std: Tensor::from_slice(norm.std()),
        }
    }

    /// `(x - mean) / std`, the same element-wise expression as the agent crate.
    pub fn apply(&self, x: &Tensor) -> Tensor {
        (x - &self.mean) / &self.std
    }
}

/// Observations `[batch*12]` (row-major) as a normalised `[batch, 12]` tensor.
pub fn observations(norm: &TchNorm, flat: &[f32]) -> Tensor {
    norm.apply(&Tensor::from_slice(flat).view([-1, INPUTS as i64]))
}

/// Actor logits `[batch, 3]`.
pub fn actor_logits(actor: &Tensor, x: &Tensor) -> Tensor {
    mlp(actor, &ACTOR_LAYOUT, x)
}

/// Critic values `[batch]`.
pub fn critic_values(critic: &Tensor, x: &Tensor) -> Tensor {
    mlp(critic, &CRITIC_LAYOUT, x).squeeze_dim(-1)
}

/// Forward pass without gradients, for tests and tools: action
/// probabilities `[batch, 3]` and values `[batch]` as plain vectors.
pub fn forward_no_grad(
    actor: &[f32],
    critic: &[f32],
    norm: &Normalization,
    observations_flat: &[f32],
) -> (Vec<[f32; 3]>, Vec<f32>) {
    let _guard = tch::no_grad_guard();
    let tn = TchNorm::new(norm);
    let x = observations(&tn, observations_flat);
    let probs = actor_logits(&Tensor::from_slice(actor), &x).softmax(-1, Kind::Float);
    let values = critic_values(&Tensor::from_slice(critic), &x);
    let p: Vec<f32> = Vec::try_from(probs.flatten(0, -1)).expect("f32 probabilities");
    let v: Vec<f32> = Vec::try_from(values).expect("f32 values");
    (p.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(), v)
}

/// torch's default `Linear` initialisation (`U(-1/√in, 1/√in)` for weights
/// and biases), drawn from a seeded [`SimRng`] so an initial model depends
/// on the seed only. The output layer's weights are multiplied by
/// `out_scale` (a small value starts the actor near the uniform policy).
pub fn init_params(layout: &[ParamTensor; 6], seed: u64, out_scale: f32) -> Vec<f32> {
    let mut rng = SimRng::seed_from_u64(seed);
    let len = layout[5].offset + layout[5].len();
    let mut params = vec![0.0f32; len];
    for (i, t) in layout.iter().enumerate() {
        // Fan-in of the layer this tensor belongs to (weights are [out, in]).
        let fan_in = layout[i - i % 2].shape()[1] as f32;
        let bound = 1.0 / fan_in.sqrt();
        let scale = if i == slot::OUT_WEIGHT {
            out_scale
        } else {
            1.0
        };
        for p in t.of_mut(&mut params) {
            *p = scale * bound * (2.0 * rng.random::<f32>() - 1.0);
        }
    }
    params
}

/// Fresh actor and critic vectors.
pub fn init_actor_critic(seed: u64, actor_out_scale: f32) -> (Vec<f32>, Vec<f32>) {
    let actor = init_params(&ACTOR_LAYOUT, seed, actor_out_scale);
    let critic = init_params(&CRITIC_LAYOUT, seed ^ 0x00C0_FFEE, 1.0);
    debug_assert_eq!((actor.len(), critic.len()), (ACTOR_PARAMS, CRITIC_PARAMS));
    (actor, critic)
}

/// Fixed input normalisation from the scenario's observation ranges: every
/// value is mapped from its physical range onto roughly `[-1, 1]` (mean =
/// mid-range, std = half-range); action codes are already in `[-1, 1]`.
pub fn scenario_normalization(cfg: &ScenarioConfig) -> Normalization {
    let mut mean6 = [0.0f32; 6];
    let mut std6 = [1.0f32; 6];
    let car = cfg.car.destination_x - cfg.car.start_x;
    let ped = cfg.pedestrian.goal_y - cfg.pedestrian.start_y;
    mean6[obs::CAR_DISTANCE] = 0.5 * car;
    std6[obs::CAR_DISTANCE] = 0.5 * car;
    mean6[obs::PED_DISTANCE] = 0.5 * ped;
    std6[obs::PED_DISTANCE] = 0.5 * ped;
    mean6[obs::CAR_SPEED] = 0.5 * (cfg.car.max_speed + cfg.car.min_speed);
    std6[obs::CAR_SPEED] = 0.5 * (cfg.car.max_speed - cfg.car.min_speed);
    mean6[obs::PED_SPEED] = 0.5 * (cfg.pedestrian.max_speed + cfg.pedestrian.min_speed);
    std6[obs::PED_SPEED] = 0.5 * (cfg.pedestrian.max_speed - cfg.pedestrian.min_speed);
    let mean = std::array::from_fn(|i| mean6[i % obs::PREVIOUS]);
    let std = std::array::from_fn(|i| std6[i % obs::PREVIOUS]);
    Normalization::new(mean, std).expect("scenario ranges are validated, so finite and positive")
}
