//! The vehicle-side decision core of LK-MRL, pure Rust (no libtorch):
//!
//! - [`layout`]: the flat parameter layout shared with the trainer and the
//!   COLA gradient buffer;
//! - [`PolicyNet`]: the actor/critic forward pass (SIMD, no allocation);
//! - [`load_model`] / [`save_model`]: safetensors + JSON sidecar model files;
//! - [`BeliefFilter`]: Bayesian pedestrian-type inference (SPEC §4);
//! - [`ColaAdapter`] / [`GradientBuffer`]: COLA online adaptation (paper
//!   Algorithm 2);
//! - [`Shield`]: the runtime safety shield (braking envelope);
//! - [`CarController`]: the car's one decision function (input gate →
//!   network with COLA, or the rule car → action selection → shield), used
//!   by the policy node and every evaluator; [`OnlineCar`] adds a belief
//!   filter for in-process evaluation;
//! - [`PolicyAgent`]: a plain network as a simulator agent (pedestrians).
//!
//! File formats: `agent/MODEL_FORMAT.md`.

mod belief;
mod cola;
mod controller;
mod gradient_buffer;
pub mod layout;
mod model_file;
mod network;
mod observation;
mod online_car;
mod policy;
pub mod shield;
mod tensor_file;
#[cfg(feature = "test-support")]
pub mod test_support;
mod track_beliefs;

pub use belief::{
    BeliefConfig, BeliefError, BeliefFilter, BeliefUpdate, Hypothesis, SkipReason,
    LEVEL1_HYPOTHESIS,
};
pub use cola::{ColaAdapter, ColaConfig, ColaError, ColaStats, MixRule};
pub use controller::{
    CarController, CarDecision, CarPolicy, Combination, ControllerConfig, Override, SceneFault,
    SceneProblem,
};
pub use gradient_buffer::{
    GradientBuffer, GradientBufferError, GradientBufferWriter, GradientDtype, HypothesisGradients,
    GRADIENT_BUFFER_FORMAT, GRADIENT_BUFFER_VERSION,
};
pub use model_file::{
    load_model, save_model, Architecture, ModelError, ModelMeta, ModelPaths, Role, ACTION_ORDER,
    MODEL_FORMAT, MODEL_FORMAT_VERSION,
};
pub use network::{
    actor_logits, actor_probabilities, actor_probabilities_batch, softmax, NetworkError,
    Normalization, PolicyNet,
};
pub use observation::{
    validate_observation, ObservationBounds, ObservationError, OBSERVATION_NAMES,
};
pub use online_car::OnlineCar;
pub use policy::{ActionSelection, PolicyAgent};
pub use shield::{
    AssumptionViolation, Shield, ShieldConfig, ShieldError, ShieldReason, ShieldVerdict, MAX_TRACKS,
};
pub use tensor_file::TensorFileError;
pub use track_beliefs::{Beliefs, NoBeliefs, TrackBeliefs, TrackConfig};
