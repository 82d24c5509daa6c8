//! The policy network: actor `12 → 64 → 32 → 3` (ReLU, softmax) and critic
//! `12 → 64 → 32 → 1` over fixed input normalisation, evaluated with
//! fixed-size dot products (nalgebra's summation order) straight on the flat
//! parameter vectors of [`crate::layout`]. Nothing on the forward path
//! allocates.

use crate::layout::{
    slot, ParamTensor, ACTIONS, ACTOR_LAYOUT, ACTOR_PARAMS, CRITIC_LAYOUT, CRITIC_PARAMS, HIDDEN1,
    HIDDEN2, INPUTS,
};
use lkmrl_sim::{ActionProbs, Observation};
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
    fn apply(&self, observation: &Observation) -> [f32; INPUTS] {
        std::array::from_fn(|i| (observation[i] - self.mean[i]) / self.std[i])
    }
}

/// `W x + b` (then ReLU when `relu_after`) for a torch-layout weight
/// (row-major `[OUT, IN]`): one contiguous dot product per output, in
/// nalgebra's summation order (see [`dot`]).
#[inline]
fn dense<const IN: usize, const OUT: usize>(
    params: &[f32],
    weight: &ParamTensor,
    bias: &ParamTensor,
    x: &[f32; IN],
    relu_after: bool,
) -> [f32; OUT] {
    let w = weight.of(params);
    let b = bias.of(params);
    let mut y = [0.0f32; OUT];
    for ((yj, row), bj) in y.iter_mut().zip(w.chunks_exact(IN)).zip(b) {
        let v = dot(row, x) + bj;
        *yj = if relu_after { relu(v) } else { v };
    }
    y
}

/// `a · b` with the operations, in the order, of nalgebra's dot product
/// (`dotx` in its `blas.rs`, which the shipped results were computed with):
/// eight partial sums over whole blocks of eight, folded as
/// `0 + (s0 + s4) + (s1 + s5) + …`, then the rest added in order. The eight
/// partial sums are independent, so they run as SIMD (nalgebra's generic
/// loop did not vectorise them: docs/performance.md has the counts).
#[inline(always)]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let (a_blocks, b_blocks) = (a.chunks_exact(8), b.chunks_exact(8));
    let (a_rest, b_rest) = (a_blocks.remainder(), b_blocks.remainder());
    let [s0, s1, s2, s3] = block_sums(a_blocks, b_blocks);
    let mut res = 0.0f32;
    res += s0;
    res += s1;
    res += s2;
    res += s3;
    for (ai, bi) in a_rest.iter().zip(b_rest) {
        res += ai * bi;
    }
    res
}

/// `acc[k] + acc[k + 4]` for the eight partial sums `acc[k] = Σ a[8i + k] ·
/// b[8i + k]` of [`dot`], as two SSE registers (every x86-64 has SSE2;
/// separate multiply and add, never fused, as nalgebra's loop compiles).
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn block_sums(a: std::slice::ChunksExact<f32>, b: std::slice::ChunksExact<f32>) -> [f32; 4] {
    use std::arch::x86_64::{_mm_add_ps, _mm_loadu_ps, _mm_mul_ps, _mm_setzero_ps, _mm_storeu_ps};
    let mut out = [0.0f32; 4];
    // SAFETY: SSE is part of every x86-64; `ab` and `bb` are chunks of
    // exactly 8 f32 values, so the unaligned 4-value loads at offsets 0 and
    // 4 stay inside them, and `out` holds the 4 values stored.
    unsafe {
        let (mut lo, mut hi) = (_mm_setzero_ps(), _mm_setzero_ps());
        for (ab, bb) in a.zip(b) {
            let (pa, pb) = (ab.as_ptr(), bb.as_ptr());
            lo = _mm_add_ps(lo, _mm_mul_ps(_mm_loadu_ps(pa), _mm_loadu_ps(pb)));
            hi = _mm_add_ps(
                hi,
                _mm_mul_ps(_mm_loadu_ps(pa.add(4)), _mm_loadu_ps(pb.add(4))),
            );
        }
        _mm_storeu_ps(out.as_mut_ptr(), _mm_add_ps(lo, hi));
    }
    out
}

/// The portable form of the x86-64 [`block_sums`]: the same operations
/// (compared bit for bit with it in this module's tests).
#[cfg(any(test, not(target_arch = "x86_64")))]
#[inline(always)]
fn block_sums_portable(
    a: std::slice::ChunksExact<f32>,
    b: std::slice::ChunksExact<f32>,
) -> [f32; 4] {
    let mut acc = [0.0f32; 8];
    for (ab, bb) in a.zip(b) {
        for k in 0..8 {
            acc[k] += ab[k] * bb[k];
        }
    }
    std::array::from_fn(|k| acc[k] + acc[k + 4])
}

/// The shared `fc1 → ReLU → fc2 → ReLU → out` shape of both networks.
#[inline]
fn mlp<const OUT: usize>(
    params: &[f32],
    layout: &[ParamTensor; 6],
    x: &[f32; INPUTS],
) -> [f32; OUT] {
    let h1: [f32; HIDDEN1] = dense(
        params,
        &layout[slot::FC1_WEIGHT],
        &layout[slot::FC1_BIAS],
        x,
        true,
    );
    let h2: [f32; HIDDEN2] = dense(
        params,
        &layout[slot::FC2_WEIGHT],
        &layout[slot::FC2_BIAS],
        &h1,
        true,
    );
    dense(
        params,
        &layout[slot::OUT_WEIGHT],
        &layout[slot::OUT_BIAS],
        &h2,
        false,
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
    mlp::<ACTIONS>(actor, &ACTOR_LAYOUT, &norm.apply(observation))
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
/// bit for bit what `dense` gives: the operations of [`dot`] in its order
/// per lane, the lanes as SIMD.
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
    let mut y = [[0.0; LANES]; OUT];
    for ((out, row), bj) in y.iter_mut().zip(w.chunks_exact(IN)).zip(b) {
        *out = dot_lanes(row, x);
        for v in out.iter_mut() {
            *v += bj;
            if relu_after {
                *v = relu(*v);
            }
        }
    }
    y
}

/// [`dot`] of `w` with each lane of `x`: partial sum `k` of every lane is
/// accumulated over the blocks in order (one partial sum at a time, so two
/// registers hold it), then folded and the rest added as `dot` does.
#[cfg(target_arch = "x86_64")]
#[inline(always)]
fn dot_lanes<const IN: usize>(w: &[f32], x: &[Lanes; IN]) -> Lanes {
    use std::arch::x86_64::{
        __m128, _mm_add_ps, _mm_loadu_ps, _mm_mul_ps, _mm_set1_ps, _mm_setzero_ps, _mm_storeu_ps,
    };
    let blocks = IN / 8;
    let mut out = [0.0f32; LANES];
    // SAFETY: SSE is part of every x86-64; each `x[i]` holds LANES = 8
    // values, so the 4-value loads at offsets 0 and 4 stay inside it, and
    // `out` holds the 8 values stored.
    unsafe {
        let zero = _mm_setzero_ps();
        let mut acc: [(__m128, __m128); 8] = [(zero, zero); 8];
        for (k, a) in acc.iter_mut().enumerate() {
            for block in 0..blocks {
                let i = block * 8 + k;
                let (wi, xi) = (_mm_set1_ps(w[i]), x[i].as_ptr());
                a.0 = _mm_add_ps(a.0, _mm_mul_ps(wi, _mm_loadu_ps(xi)));
                a.1 = _mm_add_ps(a.1, _mm_mul_ps(wi, _mm_loadu_ps(xi.add(4))));
            }
        }
        let (mut lo, mut hi) = (zero, zero);
        for k in 0..4 {
            lo = _mm_add_ps(lo, _mm_add_ps(acc[k].0, acc[k + 4].0));
            hi = _mm_add_ps(hi, _mm_add_ps(acc[k].1, acc[k + 4].1));
        }
        for i in blocks * 8..IN {
            let (wi, xi) = (_mm_set1_ps(w[i]), x[i].as_ptr());
            lo = _mm_add_ps(lo, _mm_mul_ps(wi, _mm_loadu_ps(xi)));
            hi = _mm_add_ps(hi, _mm_mul_ps(wi, _mm_loadu_ps(xi.add(4))));
        }
        _mm_storeu_ps(out.as_mut_ptr(), lo);
        _mm_storeu_ps(out.as_mut_ptr().add(4), hi);
    }
    out
}

#[cfg(not(target_arch = "x86_64"))]
use {block_sums_portable as block_sums, dot_lanes_portable as dot_lanes};

/// The portable form of the x86-64 [`dot_lanes`]: the same operations
/// (compared bit for bit with it in this module's tests).
#[cfg(any(test, not(target_arch = "x86_64")))]
#[inline(always)]
fn dot_lanes_portable<const IN: usize>(w: &[f32], x: &[Lanes; IN]) -> Lanes {
    std::array::from_fn(|lane| {
        let column: [f32; IN] = std::array::from_fn(|i| x[i][lane]);
        dot(w, &column)
    })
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

#[cfg(all(test, target_arch = "x86_64"))]
mod tests {
    use super::*;
    use lkmrl_sim::SimRng;
    use rand::{Rng, SeedableRng};

    fn values(rng: &mut SimRng, n: usize) -> Vec<f32> {
        (0..n).map(|_| rng.random_range(-3.0..3.0)).collect()
    }

    /// The portable kernels other targets compile give the SSE kernels'
    /// results to the bit (lengths with and without a partial block).
    #[test]
    fn portable_kernels_match_the_sse_ones_bit_for_bit() {
        let mut rng = SimRng::seed_from_u64(3);
        for n in [8, 12, 32, 64] {
            for _ in 0..200 {
                let (a, b) = (values(&mut rng, n), values(&mut rng, n));
                let sse = block_sums(a.chunks_exact(8), b.chunks_exact(8));
                let portable = block_sums_portable(a.chunks_exact(8), b.chunks_exact(8));
                assert_eq!(
                    sse.map(f32::to_bits),
                    portable.map(f32::to_bits),
                    "{n} values"
                );
            }
        }
        for _ in 0..200 {
            let w = values(&mut rng, 12);
            let x: [Lanes; 12] =
                std::array::from_fn(|_| values(&mut rng, LANES).try_into().expect("8 values"));
            assert_eq!(
                dot_lanes(&w, &x).map(f32::to_bits),
                dot_lanes_portable(&w, &x).map(f32::to_bits)
            );
        }
    }
}
