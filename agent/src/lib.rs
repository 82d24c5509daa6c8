//! The vehicle-side decision core of LK-MRL, pure Rust (no libtorch):
//!
//! - [`layout`]: the flat parameter layout shared with the trainer and the
//!   COLA gradient buffer;
//! - [`PolicyNet`]: the actor/critic forward pass (nalgebra, no allocation);
//! - [`load_model`] / [`save_model`]: safetensors + JSON sidecar model files;
//! - [`BeliefFilter`]: Bayesian pedestrian-type inference (SPEC §4);
//! - [`ColaAdapter`] / [`GradientBuffer`]: COLA online adaptation (paper
//!   Algorithm 2);
//! - [`PolicyAgent`], [`ColaPolicy`]: the above as simulator agents.
//!
//! File formats: `agent/MODEL_FORMAT.md`.

mod belief;
mod cola;
mod cola_policy;
mod gradient_buffer;
pub mod layout;
mod model_file;
mod network;
mod observation;
mod policy;
mod tensor_file;

pub use belief::{
    BeliefConfig, BeliefError, BeliefFilter, BeliefUpdate, Hypothesis, SkipReason,
    LEVEL1_HYPOTHESIS,
};
pub use cola::{ColaAdapter, ColaConfig, ColaError, ColaStats, MixRule};
pub use cola_policy::ColaPolicy;
pub use gradient_buffer::{
    GradientBuffer, GradientBufferError, GradientBufferWriter, GradientDtype, HypothesisGradients,
    GRADIENT_BUFFER_FORMAT, GRADIENT_BUFFER_VERSION,
};
pub use model_file::{
    load_model, save_model, Architecture, ModelError, ModelMeta, ModelPaths, Role, ACTION_ORDER,
    MODEL_FORMAT, MODEL_FORMAT_VERSION,
};
pub use network::{
    actor_logits, actor_probabilities, softmax, NetworkError, Normalization, PolicyNet,
};
pub use observation::{
    validate_observation, ObservationBounds, ObservationError, OBSERVATION_NAMES,
};
pub use policy::{ActionSelection, PolicyAgent};
pub use tensor_file::TensorFileError;
