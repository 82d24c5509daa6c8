use crate::SimRng;
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Number of discrete actions of either agent.
pub const ACTION_COUNT: usize = 3;

/// Probability of each action, indexed by [`Action::index`]
/// (order: decelerate/brake, cruise, accelerate).
pub type ActionProbs = [f32; ACTION_COUNT];

/// A discrete action. The code (`-1`, `0`, `+1`) is what observations and
/// ROS messages carry; for the car `Decelerate` means BRAKE, for the
/// pedestrian "move backward".
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    Decelerate = -1,
    Cruise = 0,
    Accelerate = 1,
}

impl Action {
    /// All actions in probability-vector order.
    pub const ALL: [Action; ACTION_COUNT] =
        [Action::Decelerate, Action::Cruise, Action::Accelerate];

    /// The action code: -1, 0 or +1.
    pub fn code(self) -> i8 {
        self as i8
    }

    /// Position in an [`ActionProbs`] vector (code + 1).
    pub fn index(self) -> usize {
        (self as i8 + 1) as usize
    }

    /// The car's name of the action, as `ControlCommand` constants spell it:
    /// BRAKE, CRUISE, ACCELERATE.
    pub fn car_command_name(self) -> &'static str {
        match self {
            Action::Decelerate => "BRAKE",
            Action::Cruise => "CRUISE",
            Action::Accelerate => "ACCELERATE",
        }
    }

    /// Inverse of [`Action::code`]; `None` for any other value.
    pub fn from_code(code: i8) -> Option<Action> {
        match code {
            -1 => Some(Action::Decelerate),
            0 => Some(Action::Cruise),
            1 => Some(Action::Accelerate),
            _ => None,
        }
    }

    /// The action whose code an observation value carries, if it is one.
    pub fn from_code_f32(value: f32) -> Option<Action> {
        if value == -1.0 {
            Some(Action::Decelerate)
        } else if value == 0.0 {
            Some(Action::Cruise)
        } else if value == 1.0 {
            Some(Action::Accelerate)
        } else {
            None
        }
    }

    /// The code as the float stored in an observation.
    pub fn code_f32(self) -> f32 {
        self.code() as f32
    }
}

/// Draws an action from `probs` with one uniform draw (inverse CDF).
/// Probabilities need not be normalised exactly; the last action takes the
/// remainder.
#[inline]
pub fn sample_action(probs: &ActionProbs, rng: &mut SimRng) -> Action {
    let u: f32 = rng.random::<f32>() * (probs[0] + probs[1] + probs[2]);
    if u < probs[0] {
        Action::Decelerate
    } else if u < probs[0] + probs[1] {
        Action::Cruise
    } else {
        Action::Accelerate
    }
}
