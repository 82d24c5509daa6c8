//! The one place that fixes the flat parameter layout of the actor and the
//! critic. The trainer's tch model, the model files and the COLA gradient
//! buffer all use exactly this order, so a stored gradient adds onto the
//! weights element by element.
//!
//! Each network is `fc1 → ReLU → fc2 → ReLU → out`. Weights are row-major
//! `[out, in]` like torch's `Linear.weight`; every tensor follows the
//! previous one without padding:
//!
//! | tensor | shape | offset |
//! | --- | --- | --- |
//! | `<net>.fc1.weight` | `[64, 12]` | 0 |
//! | `<net>.fc1.bias` | `[64]` | 768 |
//! | `<net>.fc2.weight` | `[32, 64]` | 832 |
//! | `<net>.fc2.bias` | `[32]` | 2880 |
//! | `<net>.out.weight` | `[k, 32]` | 2912 |
//! | `<net>.out.bias` | `[k]` | 2912 + 32k |
//!
//! with `k = 3` actions for the actor (3011 floats) and `k = 1` for the
//! critic (2945 floats).

use lkmrl_sim::{ACTION_COUNT, OBS_DIM};
use std::ops::Range;

/// Network input width (the observation).
pub const INPUTS: usize = OBS_DIM;
/// Width of the first hidden layer.
pub const HIDDEN1: usize = 64;
/// Width of the second hidden layer.
pub const HIDDEN2: usize = 32;
/// Actor outputs (one logit per action).
pub const ACTIONS: usize = ACTION_COUNT;

/// One named tensor inside a flat parameter vector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParamTensor {
    pub name: &'static str,
    dims: [usize; 2],
    rank: usize,
    /// First element in the flat vector.
    pub offset: usize,
}

impl ParamTensor {
    /// The torch shape: `[out, in]` for a weight, `[out]` for a bias.
    pub fn shape(&self) -> &[usize] {
        &self.dims[..self.rank]
    }

    /// Number of elements.
    pub const fn len(&self) -> usize {
        if self.rank == 2 {
            self.dims[0] * self.dims[1]
        } else {
            self.dims[0]
        }
    }

    /// Always false: no layer has zero width (clippy wants the pair).
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Where this tensor lives in the flat vector.
    pub fn range(&self) -> Range<usize> {
        self.offset..self.offset + self.len()
    }

    /// This tensor's elements within a flat vector of its network.
    pub fn of<'a>(&self, params: &'a [f32]) -> &'a [f32] {
        &params[self.range()]
    }

    /// Mutable form of [`ParamTensor::of`].
    pub fn of_mut<'a>(&self, params: &'a mut [f32]) -> &'a mut [f32] {
        &mut params[self.range()]
    }
}

/// Index of each tensor within a layout array.
pub mod slot {
    pub const FC1_WEIGHT: usize = 0;
    pub const FC1_BIAS: usize = 1;
    pub const FC2_WEIGHT: usize = 2;
    pub const FC2_BIAS: usize = 3;
    pub const OUT_WEIGHT: usize = 4;
    pub const OUT_BIAS: usize = 5;
}

/// Builds the six tensors of a `12 → 64 → 32 → outputs` network.
const fn mlp_layout(names: [&'static str; 6], outputs: usize) -> [ParamTensor; 6] {
    let dims = [
        ([HIDDEN1, INPUTS], 2),
        ([HIDDEN1, 0], 1),
        ([HIDDEN2, HIDDEN1], 2),
        ([HIDDEN2, 0], 1),
        ([outputs, HIDDEN2], 2),
        ([outputs, 0], 1),
    ];
    let mut out = [ParamTensor {
        name: "",
        dims: [0, 0],
        rank: 1,
        offset: 0,
    }; 6];
    let mut offset = 0;
    let mut i = 0;
    while i < 6 {
        out[i] = ParamTensor {
            name: names[i],
            dims: dims[i].0,
            rank: dims[i].1,
            offset,
        };
        offset += out[i].len();
        i += 1;
    }
    out
}

const fn total_len(layout: &[ParamTensor; 6]) -> usize {
    layout[5].offset + layout[5].len()
}

/// The actor's tensors in flat order.
pub const ACTOR_LAYOUT: [ParamTensor; 6] = mlp_layout(
    [
        "actor.fc1.weight",
        "actor.fc1.bias",
        "actor.fc2.weight",
        "actor.fc2.bias",
        "actor.out.weight",
        "actor.out.bias",
    ],
    ACTIONS,
);

/// The critic's tensors in flat order.
pub const CRITIC_LAYOUT: [ParamTensor; 6] = mlp_layout(
    [
        "critic.fc1.weight",
        "critic.fc1.bias",
        "critic.fc2.weight",
        "critic.fc2.bias",
        "critic.out.weight",
        "critic.out.bias",
    ],
    1,
);

/// Length of the flat actor vector (and of every COLA gradient).
pub const ACTOR_PARAMS: usize = total_len(&ACTOR_LAYOUT);
/// Length of the flat critic vector.
pub const CRITIC_PARAMS: usize = total_len(&CRITIC_LAYOUT);

/// Looks a tensor up by name in either network.
pub fn find_tensor(name: &str) -> Option<&'static ParamTensor> {
    ACTOR_LAYOUT
        .iter()
        .chain(CRITIC_LAYOUT.iter())
        .find(|t| t.name == name)
}

// The documented sizes are part of the file formats: fail the build if the
// arithmetic above ever drifts from them.
const _: () = assert!(ACTOR_PARAMS == 3011);
const _: () = assert!(CRITIC_PARAMS == 2945);
