//! A street scene: one ego car, 0–8 pedestrians and 0–4 parked vehicles
//! (occluders) beside the lane. The paper's single jaywalker is the scene
//! with one pedestrian crossing from the near curb at
//! `pedestrian.crossing_x` and no occluder; [`crate::Env`] is that scene.
//!
//! Every pedestrian keeps the paper's 1-D model on its own line: a
//! *crossing* pedestrian walks across the road at a fixed x (from the near
//! or the far curb, stopping at either curb), a *walker* walks along the
//! road at a fixed y (with or against traffic, never backwards). Its agent
//! picks accelerate / cruise / decelerate for its speed along that line,
//! from its own 12-value observation ([`Scene::observation`]).
//!
//! A pedestrian is *visible* when the line of sight from the centre of the
//! car's front to the pedestrian's centre crosses no occluder
//! ([`crate::visibility`]); hidden pedestrians still move and can collide.
//!
//! Coordinates: each pedestrian moves along `q = sign · y` (crossing) or
//! `q = sign · x` (walker), `sign = +1` from the near curb or with traffic,
//! `-1` otherwise, so the paper's pedestrian has `q = y` and its arithmetic
//! is exactly the single-pedestrian simulator's. `step` allocates nothing.

use crate::config::{OccluderSpec, PedestrianModel, PedestrianSpec};
use crate::view::{six, CarView, PedestrianSample, SceneSnapshot, SnapshotPedestrian};
use crate::visibility::line_of_sight_clear;
use crate::{Action, Observation, Outcome, ScenarioConfig, SimRng, StepResult};
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// Most pedestrians a scene holds.
pub const MAX_PEDESTRIANS: usize = 8;
/// Most occluders a scene holds.
pub const MAX_OCCLUDERS: usize = 4;

/// The curb a crossing pedestrian starts from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Curb {
    /// `pedestrian.start_y` (the car's side, y < 0 by default).
    Near,
    /// `pedestrian.goal_y`.
    Far,
}

/// Which way a walker walks along the road.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    /// +x, like the car.
    WithTraffic,
    /// -x, towards the car.
    AgainstTraffic,
}

/// How a pedestrian moves.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum Motion {
    /// Across the road on the line `x`, from `from` to the other curb (the
    /// paper's model).
    Crossing { x: f32, from: Curb },
    /// Along the road on the line `y`, starting at `x`.
    Along {
        x: f32,
        y: f32,
        direction: Direction,
    },
}

impl Motion {
    /// +1 from the near curb or with traffic, -1 otherwise.
    #[inline]
    pub fn sign(&self) -> f32 {
        match self {
            Motion::Crossing {
                from: Curb::Near, ..
            }
            | Motion::Along {
                direction: Direction::WithTraffic,
                ..
            } => 1.0,
            _ => -1.0,
        }
    }

    /// The fixed coordinate of the pedestrian's line: x when crossing, y
    /// when walking along.
    #[inline]
    pub fn line(&self) -> f32 {
        match *self {
            Motion::Crossing { x, .. } => x,
            Motion::Along { y, .. } => y,
        }
    }

    pub fn is_crossing(&self) -> bool {
        matches!(self, Motion::Crossing { .. })
    }
}

/// A parked vehicle: an axis-aligned box beside the lane, m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Occluder {
    pub x_min: f32,
    pub x_max: f32,
    pub y_min: f32,
    pub y_max: f32,
}

impl From<&OccluderSpec> for Occluder {
    fn from(s: &OccluderSpec) -> Self {
        Self {
            x_min: s.x_min,
            x_max: s.x_max,
            y_min: s.y_min,
            y_max: s.y_max,
        }
    }
}

/// A pedestrian of a scene with every default applied.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScenePedestrian {
    /// `None`: the runner's model for the episode.
    pub model: Option<PedestrianModel>,
    pub motion: Motion,
    pub radius: f32,
    /// Fixed start delay, s; `None`: drawn `U(0, start_delay_max)` per episode.
    pub start_delay: Option<f32>,
    pub initial_speed: f32,
    /// `q` range: the start curb and the goal curb (crossing); unbounded
    /// for walkers.
    pub q_start: f32,
    pub q_goal: f32,
}

impl ScenePedestrian {
    /// The layout of `cfg`: its `pedestrians`, or the SPEC's one crossing
    /// pedestrian when none are listed.
    pub fn layout(cfg: &ScenarioConfig) -> Vec<ScenePedestrian> {
        if cfg.pedestrians.is_empty() {
            return vec![Self::resolve(cfg, &PedestrianSpec::spec_default(cfg))];
        }
        cfg.pedestrians
            .iter()
            .map(|s| Self::resolve(cfg, s))
            .collect()
    }

    fn resolve(cfg: &ScenarioConfig, s: &PedestrianSpec) -> Self {
        let p = &cfg.pedestrian;
        let (q_start, q_goal, start_q) = match s.motion {
            Motion::Crossing {
                from: Curb::Near, ..
            } => (p.start_y, p.goal_y, p.start_y),
            Motion::Crossing {
                from: Curb::Far, ..
            } => (-p.goal_y, -p.start_y, -p.goal_y),
            Motion::Along { x, .. } => {
                let q = s.motion.sign() * x;
                (f32::NEG_INFINITY, f32::INFINITY, q)
            }
        };
        debug_assert!(start_q.is_finite());
        Self {
            model: s.model,
            motion: s.motion,
            radius: s.radius.unwrap_or(p.radius),
            start_delay: s.start_delay,
            initial_speed: s.initial_speed.unwrap_or(0.0),
            q_start,
            q_goal,
        }
    }

    /// `q` at the start of an episode.
    pub fn start_q(&self) -> f32 {
        match self.motion {
            Motion::Crossing { .. } => self.q_start,
            Motion::Along { x, .. } => self.motion.sign() * x,
        }
    }

    /// World position at `q`.
    #[inline]
    pub fn position(&self, q: f32) -> (f32, f32) {
        match self.motion {
            Motion::Crossing { x, .. } => (x, self.motion.sign() * q),
            Motion::Along { y, .. } => (self.motion.sign() * q, y),
        }
    }
}

/// The car's state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct CarState {
    /// Centre of the body along the road, m.
    pub x: f32,
    pub speed: f32,
    /// The action last applied.
    pub action: Action,
}

/// One pedestrian's state.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PedestrianState {
    /// Position along its line (see the module docs).
    pub q: f32,
    /// Speed along its line (m/s; negative = stepping back).
    pub speed: f32,
    /// The action last applied (cruise while waiting or done).
    pub action: Action,
    /// Steps it still waits at the curb.
    pub wait_steps: u32,
    /// A crossing pedestrian that reached its goal curb (stays there).
    pub done: bool,
}

/// A scene. Create once, [`reset`](Scene::reset) per episode, then
/// [`step`](Scene::step).
#[derive(Debug, Clone)]
pub struct Scene {
    cfg: ScenarioConfig,
    layout: Vec<ScenePedestrian>,
    occluders: Vec<Occluder>,
    car: CarState,
    car_prev: CarState,
    peds: Vec<PedestrianState>,
    peds_prev: Vec<PedestrianState>,
    visible: Vec<bool>,
    step: u32,
    outcome: Option<Outcome>,
    car_return: f32,
    ped_returns: Vec<f32>,
    car_speed_sum: f32,
    min_clearance: f32,
}

impl Scene {
    /// The scene of `cfg` (its `pedestrians` and `occluders`; the SPEC's
    /// one pedestrian when none are listed). The config should have passed
    /// [`ScenarioConfig::validate`]. Call [`reset`](Scene::reset) first.
    pub fn new(cfg: &ScenarioConfig) -> Self {
        Self::with_layout(cfg, ScenePedestrian::layout(cfg))
    }

    /// A scene of `cfg`'s road, car and occluders with these pedestrians.
    pub fn with_layout(cfg: &ScenarioConfig, layout: Vec<ScenePedestrian>) -> Self {
        let n = layout.len();
        let car = CarState {
            x: cfg.car.start_x,
            speed: 0.0,
            action: Action::Cruise,
        };
        let peds: Vec<PedestrianState> = layout
            .iter()
            .map(|p| PedestrianState {
                q: p.start_q(),
                speed: 0.0,
                action: Action::Cruise,
                wait_steps: 0,
                done: false,
            })
            .collect();
        let mut scene = Self {
            occluders: cfg.occluders.iter().map(Occluder::from).collect(),
            cfg: cfg.clone(),
            layout,
            car,
            car_prev: car,
            peds_prev: peds.clone(),
            peds,
            visible: vec![true; n],
            step: 0,
            outcome: None,
            car_return: 0.0,
            ped_returns: vec![0.0; n],
            car_speed_sum: 0.0,
            min_clearance: f32::INFINITY,
        };
        scene.restart_statistics();
        scene
    }

    pub fn config(&self) -> &ScenarioConfig {
        &self.cfg
    }

    pub fn pedestrians(&self) -> &[ScenePedestrian] {
        &self.layout
    }

    pub fn occluders(&self) -> &[Occluder] {
        &self.occluders
    }

    pub fn len(&self) -> usize {
        self.layout.len()
    }

    pub fn is_empty(&self) -> bool {
        self.layout.is_empty()
    }

    /// Starts an episode. The seed fixes the car's initial speed, then each
    /// random start delay in pedestrian order; the same seed gives the same
    /// episode.
    pub fn reset(&mut self, seed: u64) {
        let mut rng = SimRng::seed_from_u64(seed);
        let c = &self.cfg.car;
        let speed =
            c.initial_speed_min + (c.initial_speed_max - c.initial_speed_min) * rng.random::<f32>();
        self.car = CarState {
            x: c.start_x,
            speed,
            action: Action::Cruise,
        };
        let dt = self.cfg.dt;
        let delay_max = self.cfg.pedestrian.start_delay_max;
        for (p, s) in self.layout.iter().zip(&mut self.peds) {
            let delay_s = match p.start_delay {
                Some(d) => d,
                None => delay_max * rng.random::<f32>(),
            };
            let wait_steps = (delay_s / dt).round() as u32;
            *s = PedestrianState {
                q: p.start_q(),
                // Standing while it waits; walking at its initial speed
                // from when it starts.
                speed: if wait_steps == 0 {
                    p.initial_speed
                } else {
                    0.0
                },
                action: Action::Cruise,
                wait_steps,
                done: false,
            };
        }
        self.step = 0;
        self.restart_statistics();
    }

    /// Puts the world in this state as the start of an episode (the t-1
    /// half of the observations equals the current one).
    pub fn set_state(&mut self, step: u32, car: CarState, peds: &[PedestrianState]) {
        self.step = step;
        self.car = car;
        for (s, new) in self.peds.iter_mut().zip(peds) {
            *s = *new;
        }
        self.restart_statistics();
    }

    fn restart_statistics(&mut self) {
        self.car_prev = self.car;
        self.peds_prev.copy_from_slice(&self.peds);
        self.outcome = None;
        self.car_return = 0.0;
        self.ped_returns.iter_mut().for_each(|r| *r = 0.0);
        self.car_speed_sum = 0.0;
        self.update_visibility();
        self.min_clearance = self.clearance();
    }

    pub fn car(&self) -> &CarState {
        &self.car
    }

    /// The car's state one step ago (equal to the current one at the start).
    pub fn car_previous(&self) -> &CarState {
        &self.car_prev
    }

    pub fn pedestrian_state(&self, i: usize) -> &PedestrianState {
        &self.peds[i]
    }

    pub fn pedestrian_states(&self) -> &[PedestrianState] {
        &self.peds
    }

    /// Pedestrian `i` one step ago.
    pub fn pedestrian_previous(&self, i: usize) -> &PedestrianState {
        &self.peds_prev[i]
    }

    /// World position of pedestrian `i`, m.
    #[inline]
    pub fn pedestrian_position(&self, i: usize) -> (f32, f32) {
        self.layout[i].position(self.peds[i].q)
    }

    /// Whether pedestrian `i` is visible from the car's front now.
    pub fn visible(&self, i: usize) -> bool {
        self.visible[i]
    }

    /// The centre of the car's front, from where visibility is judged.
    pub fn car_front(&self) -> (f32, f32) {
        (
            self.car.x + 0.5 * self.cfg.car.length,
            self.cfg.car.lane_center_y,
        )
    }

    pub fn outcome(&self) -> Option<Outcome> {
        self.outcome
    }

    pub fn steps(&self) -> u32 {
        self.step
    }

    pub fn car_return(&self) -> f32 {
        self.car_return
    }

    pub fn pedestrian_returns(&self) -> &[f32] {
        &self.ped_returns
    }

    /// Mean car speed over the steps taken (0 before the first step).
    pub fn mean_car_speed(&self) -> f32 {
        if self.step == 0 {
            0.0
        } else {
            self.car_speed_sum / self.step as f32
        }
    }

    /// Smallest car–pedestrian clearance seen this episode, m.
    pub fn min_clearance(&self) -> f32 {
        self.min_clearance
    }

    /// Gap between pedestrian `i` and the car now, m (negative inside).
    #[inline]
    pub fn clearance_of(&self, i: usize) -> f32 {
        let (px, py) = self.pedestrian_position(i);
        crate::clearance_at(&self.cfg, self.car.x, px, py, self.layout[i].radius)
    }

    /// Smallest gap between the car and any pedestrian now, m (infinite
    /// without pedestrians).
    pub fn clearance(&self) -> f32 {
        (0..self.len())
            .map(|i| self.clearance_of(i))
            .fold(f32::INFINITY, f32::min)
    }

    /// Pedestrian `i`'s 12-value observation: the paper's values with the
    /// pedestrian seen as the paper's pedestrian. The car's distance is
    /// shifted so that the pedestrian's line is at `pedestrian.crossing_x`
    /// (and clamped to the car's range); the pedestrian's distance to the
    /// far curb is measured in the frame of one crossing from the near curb
    /// (one from the far curb is mirrored about the car's lane centre, so
    /// its distance to the car's lane is kept; a walker is placed at its
    /// lateral position); its speed and action are those along its own
    /// line. For the SPEC's pedestrian these are exactly the paper's values.
    pub fn observation(&self, i: usize) -> Observation {
        let (p, cfg) = (&self.layout[i], &self.cfg);
        let a = six(
            cfg,
            &p.motion,
            &car_view(cfg, &self.car),
            &pedestrian_sample(p, &self.peds[i]),
        );
        let b = six(
            cfg,
            &p.motion,
            &car_view(cfg, &self.car_prev),
            &pedestrian_sample(p, &self.peds_prev[i]),
        );
        [
            a[0], a[1], a[2], a[3], a[4], a[5], b[0], b[1], b[2], b[3], b[4], b[5],
        ]
    }

    /// What a perfect sensor reports this step: every pedestrian, with
    /// whether the car's front sees it. `out`'s vectors are reused.
    pub fn snapshot_into(&self, episode: u32, out: &mut SceneSnapshot) {
        out.episode = episode;
        out.step = self.step;
        out.car_x = self.car.x;
        out.car_speed = self.car.speed;
        out.car_action = self.car.action.code_f32();
        out.pedestrians.clear();
        for (i, (p, s)) in self.layout.iter().zip(&self.peds).enumerate() {
            let (x, y) = p.position(s.q);
            out.pedestrians.push(SnapshotPedestrian {
                track: i as u32,
                motion: p.motion,
                radius: p.radius,
                x,
                y,
                speed: s.speed,
                action: s.action.code_f32(),
                observed: self.visible[i],
            });
        }
        out.occluders.clear();
        out.occluders.extend_from_slice(&self.occluders);
    }

    fn update_visibility(&mut self) {
        let front = self.car_front();
        for i in 0..self.layout.len() {
            let p = self.layout[i].position(self.peds[i].q);
            self.visible[i] = line_of_sight_clear(front, p, &self.occluders);
        }
    }

    /// Applies the car's action and each pedestrian's (in layout order) for
    /// one time step. After the episode has ended this changes nothing and
    /// returns zero rewards with the outcome.
    pub fn step(&mut self, car: Action, pedestrians: &[Action]) -> StepResult {
        if let Some(outcome) = self.outcome {
            return StepResult {
                car_reward: 0.0,
                pedestrian_reward: 0.0,
                outcome: Some(outcome),
            };
        }
        let cfg = &self.cfg;
        let dt = cfg.dt;
        self.car_prev = self.car;
        self.peds_prev.copy_from_slice(&self.peds);

        (self.car.x, self.car.speed) = crate::car_step(cfg, self.car.x, self.car.speed, car);
        let progressed = self.car.speed * dt;
        self.car.action = car;

        let rp = &cfg.pedestrian_reward;
        let mut rewards = [0.0f32; MAX_PEDESTRIANS];
        for (i, (p, s)) in self.layout.iter().zip(&mut self.peds).enumerate() {
            let q_before = s.q;
            let action = pedestrians.get(i).copied().unwrap_or(Action::Cruise);
            let arrived = step_pedestrian(cfg, p, s, action);
            let mut r = rp.progress * (s.q - q_before);
            if !s.done || arrived {
                r += rp.step;
            }
            if arrived {
                r += rp.arrival;
            }
            rewards[i] = r;
        }
        self.step += 1;
        self.car_speed_sum += self.car.speed;

        let clearance = self.clearance();
        self.min_clearance = self.min_clearance.min(clearance);
        let outcome = if clearance <= 0.0 {
            Some(Outcome::Collision)
        } else if self.car.x >= cfg.car.destination_x {
            Some(Outcome::Arrived)
        } else if self.step >= cfg.horizon {
            Some(Outcome::Timeout)
        } else {
            None
        };
        self.outcome = outcome;

        let r = &cfg.car_reward;
        let mut car_reward = r.progress * progressed
            + r.step
            + r.overspeed * (self.car.speed - r.speed_limit).max(0.0) * dt;
        match outcome {
            Some(Outcome::Collision) => car_reward += r.collision,
            Some(Outcome::Arrived) => car_reward += r.arrival,
            _ => {}
        }
        let n = self.layout.len();
        if outcome == Some(Outcome::Collision) {
            for (i, r) in rewards.iter_mut().enumerate().take(n) {
                if self.clearance_of(i) <= 0.0 {
                    *r += rp.collision;
                }
            }
        }
        let mut pedestrian_reward = 0.0;
        for (i, (ret, r)) in self.ped_returns.iter_mut().zip(&rewards).enumerate() {
            *ret += r;
            pedestrian_reward = if i == 0 { *r } else { pedestrian_reward + r };
        }
        self.car_return += car_reward;
        self.update_visibility();
        StepResult {
            car_reward,
            pedestrian_reward,
            outcome,
        }
    }
}

/// One step of a pedestrian on its line: it waits at the curb, then moves
/// with its action; a crossing pedestrian stops at either curb and stays
/// at the goal curb once there. Returns true on the step it reaches the goal.
#[inline]
pub fn step_pedestrian(
    cfg: &ScenarioConfig,
    p: &ScenePedestrian,
    s: &mut PedestrianState,
    action: Action,
) -> bool {
    if s.wait_steps > 0 || s.done {
        if s.wait_steps == 1 {
            s.speed = p.initial_speed;
        }
        s.wait_steps = s.wait_steps.saturating_sub(1);
        s.action = Action::Cruise;
        return false;
    }
    s.action = action;
    if p.motion.is_crossing() {
        (s.q, s.speed) =
            crate::pedestrian_step_between(cfg, s.q, s.speed, action, p.q_start, p.q_goal);
        if s.q >= p.q_goal {
            s.done = true;
            return true;
        }
    } else {
        let ped = &cfg.pedestrian;
        let accel = crate::pedestrian_acceleration(cfg, action);
        s.speed = (s.speed + accel * cfg.dt).clamp(ped.along_min_speed, ped.max_speed);
        s.q += s.speed * cfg.dt;
    }
    false
}

/// The car in view form.
#[inline]
pub fn car_view(cfg: &ScenarioConfig, c: &CarState) -> CarView {
    CarView {
        distance: cfg.car.destination_x - c.x,
        speed: c.speed,
        action: c.action.code_f32(),
    }
}

/// A pedestrian's state in view form (see [`PedestrianSample`]).
#[inline]
pub fn pedestrian_sample(p: &ScenePedestrian, s: &PedestrianState) -> PedestrianSample {
    let position = if p.motion.is_crossing() {
        p.q_goal - s.q
    } else {
        s.q
    };
    PedestrianSample {
        line: p.motion.line(),
        position,
        speed: s.speed,
        action: s.action.code_f32(),
    }
}
