//! One episode of the jaywalking scenario: kinematics, collision, rewards,
//! termination and the 12-value observation, over a one-pedestrian
//! [`Scene`]. `step` allocates nothing.

use crate::scene::{CarState, PedestrianState, Scene, ScenePedestrian};
use crate::{Action, ScenarioConfig};
use serde::{Deserialize, Serialize};

/// Length of the observation vector.
pub const OBS_DIM: usize = 12;

/// `[d_c, d_p, v_c, v_p, a_c, a_p]` at t, then the same six at t-1
/// (indices in [`obs`]).
pub type Observation = [f32; OBS_DIM];

/// Indices into an [`Observation`].
pub mod obs {
    /// Car's distance to its destination, m.
    pub const CAR_DISTANCE: usize = 0;
    /// Pedestrian's distance to the far curb, m.
    pub const PED_DISTANCE: usize = 1;
    pub const CAR_SPEED: usize = 2;
    pub const PED_SPEED: usize = 3;
    /// Code of the car's last applied action.
    pub const CAR_ACTION: usize = 4;
    /// Code of the pedestrian's last applied action.
    pub const PED_ACTION: usize = 5;
    /// Offset of the t-1 half.
    pub const PREVIOUS: usize = 6;
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Collision,
    Arrived,
    /// The horizon was reached.
    Timeout,
}

/// What one step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepResult {
    pub car_reward: f32,
    pub pedestrian_reward: f32,
    /// `Some` when this step ended the episode.
    pub outcome: Option<Outcome>,
}

/// The full world state; [`Env::set_state`] lets tests and tools start anywhere.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WorldState {
    pub step: u32,
    pub car_x: f32,
    pub car_speed: f32,
    pub car_action: Action,
    pub ped_y: f32,
    pub ped_speed: f32,
    pub ped_action: Action,
    /// Steps the pedestrian still waits at the curb.
    pub ped_wait_steps: u32,
    pub ped_crossed: bool,
}

/// The single-pedestrian environment of the paper: the [`Scene`] of the
/// config's first pedestrian (the SPEC's crossing pedestrian when none is
/// listed) and its occluders. Create once, [`reset`](Env::reset) per episode.
#[derive(Debug, Clone)]
pub struct Env {
    scene: Scene,
}

impl Env {
    /// A new environment; call [`reset`](Env::reset) before stepping. The
    /// config should have passed [`ScenarioConfig::validate`].
    pub fn new(cfg: &ScenarioConfig) -> Self {
        let mut layout = ScenePedestrian::layout(cfg);
        layout.truncate(1);
        Self {
            scene: Scene::with_layout(cfg, layout),
        }
    }

    pub fn config(&self) -> &ScenarioConfig {
        self.scene.config()
    }

    /// The scene underneath (one pedestrian).
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Starts an episode. The seed fixes the car's initial speed and the
    /// pedestrian's start delay; the same seed gives the same episode.
    pub fn reset(&mut self, seed: u64) -> Observation {
        self.scene.reset(seed);
        self.observation()
    }

    /// Puts the world in `state` as the start of an episode (the t-1 half of
    /// the observation equals the current one, statistics restart).
    pub fn set_state(&mut self, state: WorldState) {
        let sign = self.scene.pedestrians()[0].motion.sign();
        self.scene.set_state(
            state.step,
            CarState {
                x: state.car_x,
                speed: state.car_speed,
                action: state.car_action,
            },
            &[PedestrianState {
                q: sign * state.ped_y,
                speed: state.ped_speed,
                action: state.ped_action,
                wait_steps: state.ped_wait_steps,
                done: state.ped_crossed,
            }],
        );
    }

    pub fn state(&self) -> WorldState {
        let car = self.scene.car();
        let ped = self.scene.pedestrian_state(0);
        WorldState {
            step: self.scene.steps(),
            car_x: car.x,
            car_speed: car.speed,
            car_action: car.action,
            ped_y: self.scene.pedestrian_position(0).1,
            ped_speed: ped.speed,
            ped_action: ped.action,
            ped_wait_steps: ped.wait_steps,
            ped_crossed: ped.done,
        }
    }

    /// The outcome once the episode has ended.
    pub fn outcome(&self) -> Option<Outcome> {
        self.scene.outcome()
    }

    /// Steps taken in this episode.
    pub fn steps(&self) -> u32 {
        self.scene.steps()
    }

    pub fn car_return(&self) -> f32 {
        self.scene.car_return()
    }

    pub fn pedestrian_return(&self) -> f32 {
        self.scene.pedestrian_returns()[0]
    }

    /// Mean car speed over the steps taken (0 before the first step).
    pub fn mean_car_speed(&self) -> f32 {
        self.scene.mean_car_speed()
    }

    /// Smallest car–pedestrian clearance seen this episode, m.
    pub fn min_clearance(&self) -> f32 {
        self.scene.min_clearance()
    }

    /// The observation `s_t` (SPEC order).
    pub fn observation(&self) -> Observation {
        self.scene.observation(0)
    }

    /// Gap between the pedestrian disk and the car rectangle, m (negative
    /// inside). Collision is `clearance <= 0`: touching counts.
    pub fn clearance(&self) -> f32 {
        self.scene.clearance_of(0)
    }

    /// Applies both actions for one time step. After the episode has ended
    /// this changes nothing and returns zero rewards with the outcome.
    #[inline]
    pub fn step(&mut self, car: Action, pedestrian: Action) -> StepResult {
        self.scene.step(car, &[pedestrian])
    }
}

/// The car's kinematics: semi-implicit Euler with the speed clipped to its
/// range (the speed changes first, the position moves with the new speed).
/// Returns `(x, speed)` after one step.
#[inline]
pub fn car_step(cfg: &ScenarioConfig, x: f32, speed: f32, action: Action) -> (f32, f32) {
    let c = &cfg.car;
    let accel = match action {
        Action::Accelerate => c.acceleration,
        Action::Cruise => 0.0,
        Action::Decelerate => -c.braking,
    };
    let speed = (speed + accel * cfg.dt).clamp(c.min_speed, c.max_speed);
    (x + speed * cfg.dt, speed)
}

/// The pedestrian's acceleration for `action`, m/s².
#[inline]
pub fn pedestrian_acceleration(cfg: &ScenarioConfig, action: Action) -> f32 {
    let p = &cfg.pedestrian;
    match action {
        Action::Accelerate => p.acceleration,
        Action::Cruise => 0.0,
        Action::Decelerate => -p.deceleration,
    }
}

/// The SPEC pedestrian's kinematics once it is walking: like the car's,
/// then either curb stops it (position on the curb, speed 0). Returns
/// `(y, speed)`.
#[inline]
pub fn pedestrian_step(cfg: &ScenarioConfig, y: f32, speed: f32, action: Action) -> (f32, f32) {
    let p = &cfg.pedestrian;
    pedestrian_step_between(cfg, y, speed, action, p.start_y, p.goal_y)
}

/// A crossing pedestrian's step along its line between the curbs `start`
/// and `goal` (in its own coordinate, see [`crate::scene`]).
#[inline]
pub fn pedestrian_step_between(
    cfg: &ScenarioConfig,
    q: f32,
    speed: f32,
    action: Action,
    start: f32,
    goal: f32,
) -> (f32, f32) {
    let p = &cfg.pedestrian;
    let speed =
        (speed + pedestrian_acceleration(cfg, action) * cfg.dt).clamp(p.min_speed, p.max_speed);
    let q = q + speed * cfg.dt;
    if q <= start {
        (start, 0.0)
    } else if q >= goal {
        (goal, 0.0)
    } else {
        (q, speed)
    }
}

/// Gap between the SPEC pedestrian's disk at `ped_y` and the car rectangle
/// centred at `car_x`, m (negative inside). Collision is `clearance <= 0`.
#[inline]
pub fn clearance(cfg: &ScenarioConfig, car_x: f32, ped_y: f32) -> f32 {
    let p = &cfg.pedestrian;
    clearance_at(cfg, car_x, p.crossing_x, ped_y, p.radius)
}

/// Gap between a pedestrian disk of `radius` at `(x, y)` and the car
/// rectangle centred at `car_x`, m (negative inside).
#[inline]
pub fn clearance_at(cfg: &ScenarioConfig, car_x: f32, x: f32, y: f32, radius: f32) -> f32 {
    let c = &cfg.car;
    let dx = ((x - car_x).abs() - 0.5 * c.length).max(0.0);
    let dy = ((y - c.lane_center_y).abs() - 0.5 * c.width).max(0.0);
    (dx * dx + dy * dy).sqrt() - radius
}
