//! One episode of the jaywalking scenario: kinematics, collision, rewards,
//! termination and the 12-value observation. `step` allocates nothing.

use crate::{Action, ScenarioConfig, SimRng};
use rand::{Rng, SeedableRng};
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

/// A single environment. Create once, [`reset`](Env::reset) per episode.
#[derive(Debug, Clone)]
pub struct Env {
    cfg: ScenarioConfig,
    s: WorldState,
    prev: [f32; 6],
    outcome: Option<Outcome>,
    car_return: f32,
    ped_return: f32,
    car_speed_sum: f32,
    min_clearance: f32,
}

impl Env {
    /// A new environment; call [`reset`](Env::reset) before stepping. The
    /// config should have passed [`ScenarioConfig::validate`].
    pub fn new(cfg: &ScenarioConfig) -> Self {
        let mut env = Self {
            cfg: cfg.clone(),
            s: WorldState {
                step: 0,
                car_x: cfg.car.start_x,
                car_speed: 0.0,
                car_action: Action::Cruise,
                ped_y: cfg.pedestrian.start_y,
                ped_speed: 0.0,
                ped_action: Action::Cruise,
                ped_wait_steps: 0,
                ped_crossed: false,
            },
            prev: [0.0; 6],
            outcome: None,
            car_return: 0.0,
            ped_return: 0.0,
            car_speed_sum: 0.0,
            min_clearance: f32::INFINITY,
        };
        env.set_state(env.s);
        env
    }

    pub fn config(&self) -> &ScenarioConfig {
        &self.cfg
    }

    /// Starts an episode. The seed fixes the car's initial speed and the
    /// pedestrian's start delay; the same seed gives the same episode.
    pub fn reset(&mut self, seed: u64) -> Observation {
        let mut rng = SimRng::seed_from_u64(seed);
        let c = &self.cfg.car;
        let speed =
            c.initial_speed_min + (c.initial_speed_max - c.initial_speed_min) * rng.random::<f32>();
        let delay_s = self.cfg.pedestrian.start_delay_max * rng.random::<f32>();
        let state = WorldState {
            step: 0,
            car_x: c.start_x,
            car_speed: speed,
            car_action: Action::Cruise,
            ped_y: self.cfg.pedestrian.start_y,
            ped_speed: 0.0,
            ped_action: Action::Cruise,
            ped_wait_steps: (delay_s / self.cfg.dt).round() as u32,
            ped_crossed: false,
        };
        self.set_state(state);
        self.observation()
    }

    /// Puts the world in `state` as the start of an episode (the t-1 half of
    /// the observation equals the current one, statistics restart).
    pub fn set_state(&mut self, state: WorldState) {
        self.s = state;
        self.prev = self.current_six();
        self.outcome = None;
        self.car_return = 0.0;
        self.ped_return = 0.0;
        self.car_speed_sum = 0.0;
        self.min_clearance = self.clearance();
    }

    pub fn state(&self) -> &WorldState {
        &self.s
    }

    /// The outcome once the episode has ended.
    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    /// Steps taken in this episode.
    pub fn steps(&self) -> u32 {
        self.s.step
    }

    pub fn car_return(&self) -> f32 {
        self.car_return
    }

    pub fn pedestrian_return(&self) -> f32 {
        self.ped_return
    }

    /// Mean car speed over the steps taken (0 before the first step).
    pub fn mean_car_speed(&self) -> f32 {
        if self.s.step == 0 {
            0.0
        } else {
            self.car_speed_sum / self.s.step as f32
        }
    }

    /// Smallest car–pedestrian clearance seen this episode, m.
    pub fn min_clearance(&self) -> f32 {
        self.min_clearance
    }

    fn current_six(&self) -> [f32; 6] {
        [
            self.cfg.car.destination_x - self.s.car_x,
            self.cfg.pedestrian.goal_y - self.s.ped_y,
            self.s.car_speed,
            self.s.ped_speed,
            self.s.car_action.code_f32(),
            self.s.ped_action.code_f32(),
        ]
    }

    /// The observation `s_t` (SPEC order).
    pub fn observation(&self) -> Observation {
        let now = self.current_six();
        let p = &self.prev;
        [
            now[0], now[1], now[2], now[3], now[4], now[5], p[0], p[1], p[2], p[3], p[4], p[5],
        ]
    }

    /// Gap between the pedestrian disk and the car rectangle, m (negative
    /// inside). Collision is `clearance <= 0`: touching counts.
    pub fn clearance(&self) -> f32 {
        clearance(&self.cfg, self.s.car_x, self.s.ped_y)
    }

    /// Applies both actions for one time step. After the episode has ended
    /// this changes nothing and returns zero rewards with the outcome.
    #[inline]
    pub fn step(&mut self, car: Action, pedestrian: Action) -> StepResult {
        if let Some(outcome) = self.outcome {
            return StepResult {
                car_reward: 0.0,
                pedestrian_reward: 0.0,
                outcome: Some(outcome),
            };
        }
        let dt = self.cfg.dt;
        self.prev = self.current_six();

        (self.s.car_x, self.s.car_speed) = car_step(&self.cfg, self.s.car_x, self.s.car_speed, car);
        let progressed = self.s.car_speed * dt;
        self.s.car_action = car;

        // Pedestrian: waits at the curb, then moves along y; stops at either curb.
        let y_before = self.s.ped_y;
        let mut ped_arrived = false;
        if self.s.ped_wait_steps > 0 || self.s.ped_crossed {
            self.s.ped_wait_steps = self.s.ped_wait_steps.saturating_sub(1);
            self.s.ped_action = Action::Cruise;
        } else {
            let (y, v) = pedestrian_step(&self.cfg, y_before, self.s.ped_speed, pedestrian);
            (self.s.ped_y, self.s.ped_speed) = (y, v);
            if y >= self.cfg.pedestrian.goal_y {
                self.s.ped_crossed = true;
                ped_arrived = true;
            }
            self.s.ped_action = pedestrian;
        }
        self.s.step += 1;
        self.car_speed_sum += self.s.car_speed;

        let clearance = self.clearance();
        self.min_clearance = self.min_clearance.min(clearance);
        let outcome = if clearance <= 0.0 {
            Some(Outcome::Collision)
        } else if self.s.car_x >= self.cfg.car.destination_x {
            Some(Outcome::Arrived)
        } else if self.s.step >= self.cfg.horizon {
            Some(Outcome::Timeout)
        } else {
            None
        };
        self.outcome = outcome;

        let r = &self.cfg.car_reward;
        let mut car_reward = r.progress * progressed
            + r.step
            + r.overspeed * (self.s.car_speed - r.speed_limit).max(0.0) * dt;
        let rp = &self.cfg.pedestrian_reward;
        let mut ped_reward = rp.progress * (self.s.ped_y - y_before);
        if !self.s.ped_crossed || ped_arrived {
            ped_reward += rp.step;
        }
        if ped_arrived {
            ped_reward += rp.arrival;
        }
        match outcome {
            Some(Outcome::Collision) => {
                car_reward += r.collision;
                ped_reward += rp.collision;
            }
            Some(Outcome::Arrived) => car_reward += r.arrival,
            _ => {}
        }
        self.car_return += car_reward;
        self.ped_return += ped_reward;
        StepResult {
            car_reward,
            pedestrian_reward: ped_reward,
            outcome,
        }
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

/// The pedestrian's kinematics once it is walking: like the car's, then
/// either curb stops it (position on the curb, speed 0). Returns `(y, speed)`.
#[inline]
pub fn pedestrian_step(cfg: &ScenarioConfig, y: f32, speed: f32, action: Action) -> (f32, f32) {
    let p = &cfg.pedestrian;
    let accel = match action {
        Action::Accelerate => p.acceleration,
        Action::Cruise => 0.0,
        Action::Decelerate => -p.deceleration,
    };
    let speed = (speed + accel * cfg.dt).clamp(p.min_speed, p.max_speed);
    let y = y + speed * cfg.dt;
    if y <= p.start_y {
        (p.start_y, 0.0)
    } else if y >= p.goal_y {
        (p.goal_y, 0.0)
    } else {
        (y, speed)
    }
}

/// Gap between the pedestrian disk at `ped_y` and the car rectangle centred
/// at `car_x`, m (negative inside). Collision is `clearance <= 0`.
#[inline]
pub fn clearance(cfg: &ScenarioConfig, car_x: f32, ped_y: f32) -> f32 {
    let c = &cfg.car;
    let p = &cfg.pedestrian;
    let dx = ((p.crossing_x - car_x).abs() - 0.5 * c.length).max(0.0);
    let dy = ((ped_y - c.lane_center_y).abs() - 0.5 * c.width).max(0.0);
    (dx * dx + dy * dy).sqrt() - p.radius
}
