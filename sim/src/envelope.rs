//! The braking envelope: which car actions keep a collision impossible
//! against every pedestrian motion the scenario's dynamics allow.
//!
//! Everything is computed in the simulator's own discrete time, with the
//! same semi-implicit Euler step and the same clamps as [`crate::Env::step`]:
//!
//! - the **conflict zone** is the set of car-centre positions `x` at which
//!   the car body, grown by the pedestrian radius and a margin, covers the
//!   crossing line; the **lane band** is the set of pedestrian positions `y`
//!   at which the disk, grown by the margin, reaches the car's lane body. A
//!   collision needs the car in the zone and the pedestrian in the band at
//!   the same step (the zone × band box contains the disk–rectangle contact
//!   set, corners included);
//! - every pedestrian motion within the bounds (speed range, largest
//!   acceleration and deceleration, curbs, start delay of any length) is
//!   covered by an interval box `[y_lo, y_hi] × [v_lo, v_hi]` per future
//!   step, grown with the dynamics' monotone bounds;
//! - the car has two **fallback plans**: [`Plan::Stop`] (brake every step)
//!   and [`Plan::Clear`] (accelerate every step). An action is admitted when,
//!   applied now and followed by one of the plans, no future step can put
//!   the car in the zone while the pedestrian can be in the band.
//!
//! Admission is inductive: if an action is admitted with plan `P`, the
//! first action of `P` is admitted at the next step (the plan's own tail is
//! checked already), so a car that only ever takes admitted actions never
//! collides with a pedestrian that stays within the bounds.
//! `docs/safety.md` has the full argument.
//!
//! Latency: with a command latency of `k` steps, each of the next `k`
//! steps may still apply any command issued in the last `k - 1` steps
//! (`held`, oldest first), the new action, or — from the second step on —
//! the plan's action; the car's position is then an interval too.
//!
//! Nothing here allocates; a check runs a few hundred float operations at
//! most and usually exits after a handful.

use crate::{obs, Action, Observation, ScenarioConfig};
use serde::{Deserialize, Serialize};

/// A fallback the car can always follow to stay clear.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Plan {
    /// Brake every step: stop before the conflict zone, or get through it
    /// while no pedestrian can be in the lane.
    Stop,
    /// Accelerate every step: clear the conflict zone before any pedestrian
    /// can enter the lane.
    Clear,
}

impl Plan {
    /// The action the plan takes at every step.
    pub fn action(self) -> Action {
        match self {
            Plan::Stop => Action::Decelerate,
            Plan::Clear => Action::Accelerate,
        }
    }
}

/// Longest latency (steps) the envelope models.
pub const MAX_LATENCY_STEPS: usize = 8;

/// Safety net for the plan loops; every loop ends long before (a stop takes
/// at most `max_speed / (braking·dt)` steps, a clearance at most the time to
/// cover the road at full acceleration).
const MAX_PLAN_STEPS: u32 = 20_000;

/// The envelope of one scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Envelope {
    dt: f32,
    destination_x: f32,
    car_acceleration: f32,
    car_braking: f32,
    car_min_speed: f32,
    car_max_speed: f32,
    zone_lo: f32,
    zone_hi: f32,
    goal_y: f32,
    start_y: f32,
    ped_acceleration: f32,
    ped_deceleration: f32,
    ped_min_speed: f32,
    ped_max_speed: f32,
    band_lo: f32,
    band_hi: f32,
}

/// The car and the pedestrian as the envelope sees them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvelopeState {
    pub car_x: f32,
    pub car_speed: f32,
    pub ped_y: f32,
    pub ped_speed: f32,
}

#[derive(Debug, Clone, Copy)]
struct CarBox {
    x_lo: f32,
    x_hi: f32,
    v_lo: f32,
    v_hi: f32,
}

#[derive(Debug, Clone, Copy)]
struct PedBox {
    y_lo: f32,
    y_hi: f32,
    v_lo: f32,
    v_hi: f32,
}

impl Envelope {
    /// The envelope of `cfg` with `margin` metres added around the zone and
    /// the band (absorbs float round-off of observed positions).
    pub fn new(cfg: &ScenarioConfig, margin: f32) -> Self {
        let (c, p) = (&cfg.car, &cfg.pedestrian);
        let zone_half = 0.5 * c.length + p.radius + margin;
        let band_half = 0.5 * c.width + p.radius + margin;
        Self {
            dt: cfg.dt,
            destination_x: c.destination_x,
            car_acceleration: c.acceleration,
            car_braking: c.braking,
            car_min_speed: c.min_speed,
            car_max_speed: c.max_speed,
            zone_lo: p.crossing_x - zone_half,
            zone_hi: p.crossing_x + zone_half,
            goal_y: p.goal_y,
            start_y: p.start_y,
            ped_acceleration: p.acceleration,
            ped_deceleration: p.deceleration,
            ped_min_speed: p.min_speed,
            ped_max_speed: p.max_speed,
            band_lo: c.lane_center_y - band_half,
            band_hi: c.lane_center_y + band_half,
        }
    }

    /// Car-centre positions of the conflict zone, `[lo, hi]`.
    pub fn zone(&self) -> (f32, f32) {
        (self.zone_lo, self.zone_hi)
    }

    /// Pedestrian positions of the lane band, `[lo, hi]`.
    pub fn band(&self) -> (f32, f32) {
        (self.band_lo, self.band_hi)
    }

    /// Positions and speeds from the current half of an observation.
    #[inline]
    pub fn state(&self, observation: &Observation) -> EnvelopeState {
        EnvelopeState {
            car_x: self.destination_x - observation[obs::CAR_DISTANCE],
            car_speed: observation[obs::CAR_SPEED],
            ped_y: self.goal_y - observation[obs::PED_DISTANCE],
            ped_speed: observation[obs::PED_SPEED],
        }
    }

    /// True once no collision is possible any more: the car is past the
    /// zone, or the pedestrian has reached the far curb (where the scenario
    /// keeps it).
    #[inline]
    pub fn conflict_over(&self, s: &EnvelopeState) -> bool {
        s.car_x > self.zone_hi || s.ped_y >= self.goal_y
    }

    /// The plan under which `action`, applied now (see the module docs for
    /// `held`), stays conflict-free; `None` when neither plan does.
    /// [`Plan::Stop`] is tried first.
    #[inline]
    pub fn admits(&self, s: &EnvelopeState, action: Action, held: &[Action]) -> Option<Plan> {
        if self.conflict_over(s) {
            // Any plan works; report the one the car would fall back to.
            return Some(Plan::Stop);
        }
        [Plan::Stop, Plan::Clear]
            .into_iter()
            .find(|&plan| self.plan_is_safe(s, action, held, plan))
    }

    /// The admitted action to take instead of a refused one: BRAKE when it
    /// keeps the stop plan, else ACCELERATE when it keeps the clear plan.
    /// `None` when no action is admitted (the invariant was already lost).
    pub fn fallback(&self, s: &EnvelopeState, held: &[Action]) -> Option<(Action, Plan)> {
        [Action::Decelerate, Action::Accelerate]
            .into_iter()
            .find_map(|a| self.admits(s, a, held).map(|plan| (a, plan)))
    }

    #[inline]
    fn car_accel(&self, action: Action) -> f32 {
        match action {
            Action::Accelerate => self.car_acceleration,
            Action::Cruise => 0.0,
            Action::Decelerate => -self.car_braking,
        }
    }

    /// Acceleration range at relative step `i` of a check of `action`.
    #[inline]
    fn accel_range(&self, i: usize, action: Action, held: &[Action], plan: Plan) -> (f32, f32) {
        if i > held.len() {
            let a = self.car_accel(plan.action());
            return (a, a);
        }
        let a = self.car_accel(action);
        let (mut lo, mut hi) = (a, a);
        // A command issued j steps before `action` can still be applied up
        // to k - 1 - j steps from now (k = held.len() + 1).
        for &h in &held[i..] {
            let a = self.car_accel(h);
            lo = lo.min(a);
            hi = hi.max(a);
        }
        if i >= 1 {
            let a = self.car_accel(plan.action());
            lo = lo.min(a);
            hi = hi.max(a);
        }
        (lo, hi)
    }

    fn plan_is_safe(&self, s: &EnvelopeState, action: Action, held: &[Action], plan: Plan) -> bool {
        let mut car = CarBox {
            x_lo: s.car_x,
            x_hi: s.car_x,
            v_lo: s.car_speed,
            v_hi: s.car_speed,
        };
        let mut ped = PedBox {
            y_lo: s.ped_y,
            y_hi: s.ped_y,
            v_lo: s.ped_speed,
            v_hi: s.ped_speed,
        };
        // After step `held.len()` only the plan's action is applied.
        let committed = held.len();
        let stops = self.car_min_speed <= 0.0;
        for i in 0..MAX_PLAN_STEPS as usize {
            let (a_lo, a_hi) = self.accel_range(i, action, held, plan);
            car = self.step_car(car, a_lo, a_hi);
            ped = self.step_ped(ped);
            let car_in_zone = car.x_hi >= self.zone_lo && car.x_lo <= self.zone_hi;
            let ped_in_band = ped.y_lo <= self.band_hi && ped.y_hi >= self.band_lo;
            if car_in_zone && ped_in_band {
                return false;
            }
            if car.x_lo > self.zone_hi {
                return true;
            }
            if plan == Plan::Stop && i >= committed && stops {
                // From here on the car only brakes. Continuous braking from
                // the farthest state bounds the discrete stop point from
                // above (the speed drops before each move).
                if car.x_hi + car.v_hi * car.v_hi / (2.0 * self.car_braking) < self.zone_lo {
                    return true;
                }
                if car.v_hi <= self.car_min_speed {
                    // Stopped at or in the zone: the pedestrian can always
                    // get to the band eventually.
                    return false;
                }
            }
        }
        false
    }

    #[inline]
    fn step_car(&self, c: CarBox, a_lo: f32, a_hi: f32) -> CarBox {
        let dt = self.dt;
        let v_lo = (c.v_lo + a_lo * dt).clamp(self.car_min_speed, self.car_max_speed);
        let v_hi = (c.v_hi + a_hi * dt).clamp(self.car_min_speed, self.car_max_speed);
        CarBox {
            x_lo: c.x_lo + v_lo * dt,
            x_hi: c.x_hi + v_hi * dt,
            v_lo,
            v_hi,
        }
    }

    /// One step of every admissible pedestrian motion from the box `p`.
    #[inline]
    fn step_ped(&self, p: PedBox) -> PedBox {
        let dt = self.dt;
        let mut v_lo =
            (p.v_lo - self.ped_deceleration * dt).clamp(self.ped_min_speed, self.ped_max_speed);
        let mut v_hi =
            (p.v_hi + self.ped_acceleration * dt).clamp(self.ped_min_speed, self.ped_max_speed);
        let mut y_lo = p.y_lo + v_lo * dt;
        let mut y_hi = p.y_hi + v_hi * dt;
        // Curbs: a pedestrian reaching either one stands there at speed 0.
        if y_lo <= self.start_y {
            y_lo = self.start_y;
            v_lo = v_lo.min(0.0);
            v_hi = v_hi.max(0.0);
            if y_hi <= self.start_y {
                y_hi = self.start_y;
                (v_lo, v_hi) = (0.0, 0.0);
            }
        }
        if y_hi >= self.goal_y {
            y_hi = self.goal_y;
            v_lo = v_lo.min(0.0);
            v_hi = v_hi.max(0.0);
        }
        PedBox {
            y_lo,
            y_hi,
            v_lo,
            v_hi,
        }
    }
}
