//! The policy network: actor `12 → 64 → 32 → 3` (ReLU, softmax) and critic
//! `12 → 64 → 32 → 1` over fixed input normalisation, evaluated with
//! static-size nalgebra matrices straight on the flat parameter vectors of
//! [`crate::layout`]. Nothing on the forward path allocates.

use crate::layout::{
    slot, ParamTensor, ACTIONS, ACTOR_LAYOUT, ACTOR_PARAMS, CRITIC_LAYOUT, CRITIC_PARAMS, HIDDEN1,
    HIDDEN2, INPUTS,
};
use lkmrl_sim::{ActionProbs, Observation};
use nalgebra::{SMatrixView, SVector, SVectorView};
use serde::{Deserialize, Serialize};

/// Why a network could not be built from the given numbers.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NetworkError {
    #[error("{network} parameter vector has {found} values, expected {expected}")]
    ParamCount {
        network: &'static str,
        found: usize,
        expected: usize,
    },
    #[error("norm.std[{index}] = {value}; every std must be finite and > 0")]
    BadStd { index: usize, value: f32 },
    #[error("norm.mean[{index}] = {value} is not finite")]
    BadMean { index: usize, value: f32 },
}

/// Fixed input normalisation `x' = (x - mean) / std`, stored with the
/// weights and never trained.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Normalization {
    mean: [f32; INPUTS],
    std: [f32; INPUTS],
}

impl Normalization {
    /// Checks that every mean is finite and every std finite and positive.
    pub fn new(mean: [f32; INPUTS], std: [f32; INPUTS]) -> Result<Self, NetworkError> {
        if let Some((index, &value)) = mean.iter().enumerate().find(|(_, m)| !m.is_finite()) {
            return Err(NetworkError::BadMean { index, value });
        }
        if let Some((index, &value)) = std
            .iter()
            .enumerate()
            .find(|(_, s)| !(s.is_finite() && **s > 0.0))
        {
            return Err(NetworkError::BadStd { index, value });
        }
        Ok(Self { mean, std })
    }

    /// Mean 0, std 1: the observation passes unchanged.
    pub fn identity() -> Self {
        Self {
            mean: [0.0; INPUTS],
            std: [1.0; INPUTS],
        }
    }

    pub fn mean(&self) -> &[f32; INPUTS] {
        &self.mean
    }

    pub fn std(&self) -> &[f32; INPUTS] {
        &self.std
    }

    /// Divides (rather than multiplying by a stored reciprocal) so the result
    /// is bit-identical to the trainer's torch expression.
    #[inline]
    fn apply(&self, observation: &Observation) -> SVector<f32, INPUTS> {
        SVector::from_fn(|i, _| (observation[i] - self.mean[i]) / self.std[i])
    }
}

/// `W x + b` for a torch-layout weight (row-major `[OUT, IN]`). Read
/// column-major, that memory is `Wᵀ` as an `IN × OUT` matrix, so `Wᵀᵀ x` is
/// a contiguous dot product per output.
#[inline]
fn dense<const IN: usize, const OUT: usize>(
    params: &[f32],
    weight: &ParamTensor,
    bias: &ParamTensor,
    x: &SVector<f32, IN>,
) -> SVector<f32, OUT> {
    let w_t = SMatrixView::<f32, IN, OUT>::from_slice(weight.of(params));
    let b = SVectorView::<f32, OUT>::from_slice(bias.of(params));
    w_t.tr_mul(x) + b
}

/// The shared `fc1 → ReLU → fc2 → ReLU → out` shape of both networks.
#[inline]
fn mlp<const OUT: usize>(
    params: &[f32],
    layout: &[ParamTensor; 6],
    x: &SVector<f32, INPUTS>,
) -> SVector<f32, OUT> {
    let h1 = dense::<INPUTS, HIDDEN1>(
        params,
        &layout[slot::FC1_WEIGHT],
        &layout[slot::FC1_BIAS],
        x,
    )
    .map(relu);
    let h2 = dense::<HIDDEN1, HIDDEN2>(
        params,
        &layout[slot::FC2_WEIGHT],
        &layout[slot::FC2_BIAS],
        &h1,
    )
    .map(relu);
    dense(
        params,
        &layout[slot::OUT_WEIGHT],
        &layout[slot::OUT_BIAS],
        &h2,
    )
}

#[inline]
fn relu(v: f32) -> f32 {
    v.max(0.0)
}

/// Softmax with the maximum subtracted first, so large logits cannot
/// overflow `exp`.
#[inline]
pub fn softmax(logits: &[f32; ACTIONS]) -> ActionProbs {
    let max = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut out = logits.map(|z| (z - max).exp());
    let sum: f32 = out.iter().sum();
    out.iter_mut().for_each(|p| *p /= sum);
    out
}

/// Index of the largest value; ties go to the first.
#[inline]
pub(crate) fn argmax<T: PartialOrd>(values: &[T]) -> usize {
    (1..values.len()).fold(0, |best, i| if values[i] > values[best] { i } else { best })
}

/// Actor logits for `observation` with an explicit flat actor vector (COLA
/// evaluates its adapted copy this way). Panics if `actor` is not
/// [`ACTOR_PARAMS`] long.
#[inline]
pub fn actor_logits(
    actor: &[f32],
    norm: &Normalization,
    observation: &Observation,
) -> [f32; ACTIONS] {
    assert_eq!(actor.len(), ACTOR_PARAMS, "actor parameter vector length");
    mlp::<ACTIONS>(actor, &ACTOR_LAYOUT, &norm.apply(observation)).into()
}

/// Action probabilities (softmax of [`actor_logits`]).
#[inline]
pub fn actor_probabilities(
    actor: &[f32],
    norm: &Normalization,
    observation: &Observation,
) -> ActionProbs {
    softmax(&actor_logits(actor, norm, observation))
}

/// Observations [`actor_probabilities_batch`] evaluates side by side.
pub const LANES: usize = 8;

/// One value per lane.
type Lanes = [f32; LANES];

/// [`dense`] for `LANES` inputs side by side (`x[i][lane]`), each lane
/// bit for bit what `dense` gives: nalgebra's dot product (`dotx` in its
/// `blas.rs`) sums the products in eight partial sums over whole blocks of
/// eight, folds them as `(0 + 4) + (1 + 5) + …`, then adds the rest in
/// order; the same operations are done here in the same order per lane,
/// with the lanes in the innermost loop so that they run as SIMD.
#[inline]
fn dense_lanes<const IN: usize, const OUT: usize>(
    params: &[f32],
    weight: &ParamTensor,
    bias: &ParamTensor,
    x: &[Lanes; IN],
    relu_after: bool,
) -> [Lanes; OUT] {
    let w = weight.of(params);
    let b = bias.of(params);
    let blocks = IN / 8 * 8;
    let mut y = [[0.0; LANES]; OUT];
    for (j, out) in y.iter_mut().enumerate() {
        let row: &[f32; IN] = w[j * IN..(j + 1) * IN].try_into().expect("weight row");
        let mut acc = [[0.0f32; LANES]; 8];
        for block in (0..blocks).step_by(8) {
            for (k, a) in acc.iter_mut().enumerate() {
                let (wi, xi) = (row[block + k], &x[block + k]);
                for lane in 0..LANES {
                    a[lane] += wi * xi[lane];
                }
            }
        }
        let mut res = [0.0f32; LANES];
        for k in 0..4 {
            for lane in 0..LANES {
                res[lane] += acc[k][lane] + acc[k + 4][lane];
            }
        }
        for i in blocks..IN {
            for lane in 0..LANES {
                res[lane] += row[i] * x[i][lane];
            }
        }
        for lane in 0..LANES {
            let v = res[lane] + b[j];
            out[lane] = if relu_after { relu(v) } else { v };
        }
    }
    y
}

/// [`actor_probabilities`] of each of `observations` into `out` (the same
/// length), bit for bit: up to [`LANES`] at a time side by side, a lone one
/// alone. Panics if `actor` is not [`ACTOR_PARAMS`] long or the lengths
/// differ.
pub fn actor_probabilities_batch(
    actor: &[f32],
    norm: &Normalization,
    observations: &[Observation],
    out: &mut [ActionProbs],
) {
    assert_eq!(actor.len(), ACTOR_PARAMS, "actor parameter vector length");
    assert_eq!(observations.len(), out.len(), "one output per observation");
    for (obs, probs) in observations.chunks(LANES).zip(out.chunks_mut(LANES)) {
        if let [o] = obs {
            probs[0] = actor_probabilities(actor, norm, o);
            continue;
        }
        let mut x = [[0.0; LANES]; INPUTS];
        for (lane, o) in obs.iter().enumerate() {
            let v = norm.apply(o);
            for (i, xi) in x.iter_mut().enumerate() {
                xi[lane] = v[i];
            }
        }
        let l = &ACTOR_LAYOUT;
        let h1: [Lanes; HIDDEN1] =
            dense_lanes(actor, &l[slot::FC1_WEIGHT], &l[slot::FC1_BIAS], &x, true);
        let h2: [Lanes; HIDDEN2] =
            dense_lanes(actor, &l[slot::FC2_WEIGHT], &l[slot::FC2_BIAS], &h1, true);
        let logits: [Lanes; ACTIONS] =
            dense_lanes(actor, &l[slot::OUT_WEIGHT], &l[slot::OUT_BIAS], &h2, false);
        for (lane, p) in probs.iter_mut().enumerate() {
            *p = softmax(&logits.map(|z| z[lane]));
        }
    }
}

/// Actor and critic parameters (flat, [`crate::layout`] order) with their
/// input normalisation.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyNet {
    actor: Box<[f32]>,
    critic: Box<[f32]>,
    norm: Normalization,
}

impl PolicyNet {
    /// Takes ownership of flat vectors of exactly [`ACTOR_PARAMS`] and
    /// [`CRITIC_PARAMS`] values.
    pub fn new(
        actor: Vec<f32>,
        critic: Vec<f32>,
        norm: Normalization,
    ) -> Result<Self, NetworkError> {
        let check = |network, found, expected| {
            if found == expected {
                Ok(())
            } else {
                Err(NetworkError::ParamCount {
                    network,
                    found,
                    expected,
                })
            }
        };
        check("actor", actor.len(), ACTOR_PARAMS)?;
        check("critic", critic.len(), CRITIC_PARAMS)?;
        Ok(Self {
            actor: actor.into_boxed_slice(),
            critic: critic.into_boxed_slice(),
            norm,
        })
    }

    pub fn actor_params(&self) -> &[f32] {
        &self.actor
    }

    /// The actor vector COLA adapts in place.
    pub fn actor_params_mut(&mut self) -> &mut [f32] {
        &mut self.actor
    }

    pub fn critic_params(&self) -> &[f32] {
        &self.critic
    }

    pub fn critic_params_mut(&mut self) -> &mut [f32] {
        &mut self.critic
    }

    pub fn normalization(&self) -> &Normalization {
        &self.norm
    }

    /// Action probabilities in [`lkmrl_sim::Action::index`] order. A
    /// non-finite observation gives NaN: callers fed from outside check it
    /// with [`crate::validate_observation`] first.
    #[inline]
    pub fn probabilities(&self, observation: &Observation) -> ActionProbs {
        actor_probabilities(&self.actor, &self.norm, observation)
    }

    /// The critic's state value.
    #[inline]
    pub fn value(&self, observation: &Observation) -> f32 {
        mlp::<1>(&self.critic, &CRITIC_LAYOUT, &self.norm.apply(observation))[0]
    }
}
