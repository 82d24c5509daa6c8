//! The LK-MRL jaywalking scenario (SPEC §2): a car driving along +x and a
//! pedestrian crossing in front of it, the paper's level-0 agents, the rule
//! car, the braking envelope and the stress-test pedestrians.
//!
//! This crate knows nothing of ROS or libtorch. Everything here is
//! deterministic from a seed: [`Env::reset`] takes the episode seed, agents
//! sample with a caller-provided [`SimRng`].
//!
//! ```
//! use lkmrl_sim::{Env, Level0Car, Level0Pedestrian, PedestrianType, ScenarioConfig, run_episode};
//! let cfg = ScenarioConfig::default();
//! let mut env = Env::new(&cfg);
//! let mut car = Level0Car::new(&cfg);
//! let mut ped = Level0Pedestrian::new(PedestrianType::Type2, &cfg);
//! let summary = run_episode(&mut env, &mut car, &mut ped, 7);
//! assert!(summary.steps > 0);
//! ```

mod action;
mod adversary;
mod agents;
pub mod alloc_count;
pub mod autoware_car;
mod config;
mod env;
mod envelope;
pub mod protocol;
mod runner;
pub mod scene;
mod seed;
pub mod street;
pub mod view;
pub mod visibility;

pub use action::{sample_action, Action, ActionProbs, ACTION_COUNT};
pub use adversary::{GreedyAdversary, Script, ScriptedPedestrian, UniformPedestrian};
pub use agents::{
    one_hot, Agent, Decision, Level0Car, Level0Pedestrian, PedestrianType, RuleCar, RuleCarConfig,
    SceneCar, Walker,
};
pub use autoware_car::{
    AutowareStyleCar, AutowareStyleConfig, VALIDATED_NO_STOP_DECELERATION, VALIDATED_TARGET_SPEED,
};
pub use config::{
    CarConfig, CarReward, ConfigError, Level0Config, OccluderSpec, PedestrianConfig,
    PedestrianModel, PedestrianReward, PedestrianSpec, RoadConfig, ScenarioConfig,
    Type1Probabilities,
};
pub use env::{
    car_step, clearance, clearance_at, obs, pedestrian_acceleration, pedestrian_step,
    pedestrian_step_between, Env, Observation, Outcome, StepResult, WorldState, OBS_DIM,
};
pub use envelope::{
    CarPoint, Envelope, EnvelopeState, PedReach, PhantomBounds, Plan, ReachSet, RoadBox,
    MAX_LATENCY_STEPS, MAX_REACH,
};
pub use protocol::{ImpactLimit, NominalImpact, ProtocolTest};
pub use runner::{run_episode, run_episode_with, EpisodeSummary, StepRecord};
pub use scene::{
    CarState, Curb, Direction, Motion, Occluder, PedestrianState, Scene, ScenePedestrian,
    MAX_OCCLUDERS, MAX_PEDESTRIANS,
};
pub use seed::{derive_seed, SimRng};
pub use view::{
    CarView, PedestrianSample, PedestrianView, SceneSnapshot, SceneTracker, SceneView,
    SnapshotPedestrian,
};
