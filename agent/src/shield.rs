//! The runtime safety shield: the last word on every car command.
//!
//! The shield passes the proposed action when it keeps the braking
//! envelope's invariant ([`lkmrl_sim::Envelope`]): after this step's action
//! the car can still either stop before the crossing's conflict zone, or
//! clear the zone before any pedestrian motion within the scenario's bounds
//! can enter the car's lane. Otherwise it applies the fallback that keeps
//! the invariant — BRAKE, or ACCELERATE once the car is committed to
//! clearing the crossing (braking in front of the pedestrian would then be
//! the unsafe choice). A pedestrian observed outside the bounds voids the
//! guarantee: the shield brakes and reports an assumption violation.
//!
//! Guarantee, assumptions and parameters: `docs/safety.md`. A check
//! allocates nothing.

use lkmrl_sim::{obs, Action, Envelope, Observation, Plan, ScenarioConfig};
use serde::{Deserialize, Serialize};
use std::fmt;

pub use lkmrl_sim::MAX_LATENCY_STEPS;

/// Shield settings (the policy node's `safety.*` parameters).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShieldConfig {
    /// Steps until a command is surely applied: 1 = the next step (lock-step).
    /// With k > 1, each of the next k steps may still apply any command of
    /// the last k - 1 steps (a real-time vehicle holding late commands).
    pub latency_steps: u32,
    /// Extra clearance around the conflict zone and the lane band, m.
    pub margin_m: f32,
    /// Slack when checking an observed pedestrian against the dynamics
    /// bounds: m/s for speeds and speed changes, m for positions.
    pub tolerance: f32,
}

impl Default for ShieldConfig {
    fn default() -> Self {
        Self {
            latency_steps: 1,
            margin_m: 0.05,
            tolerance: 1e-3,
        }
    }
}

/// Why a shield could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ShieldError {
    #[error("safety.latency_steps must be in [1, {MAX_LATENCY_STEPS}], got {0}")]
    Latency(u32),
    #[error("safety.margin_m must be a finite number >= 0, got {0}")]
    Margin(f32),
    #[error("safety.tolerance must be a finite number >= 0, got {0}")]
    Tolerance(f32),
}

/// A pedestrian observed outside the bounds the guarantee assumes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum AssumptionViolation {
    /// Speed outside `[min, max]`.
    Speed { speed: f32, min: f32, max: f32 },
    /// Speed changed by more than one step of acceleration or deceleration
    /// allows (curb stops excepted).
    SpeedChange {
        change: f32,
        most_down: f32,
        most_up: f32,
    },
    /// Moved by a distance its speed does not explain.
    Displacement { moved: f32, expected: f32 },
    /// Position off the crossing (beyond a curb).
    Position { y: f32, start: f32, goal: f32 },
    /// The car's own position or speed is not a state the scenario has.
    CarState { x: f32, speed: f32 },
}

impl fmt::Display for AssumptionViolation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Speed { speed, min, max } => write!(
                f,
                "pedestrian speed {speed} m/s is outside the assumed [{min}, {max}]"
            ),
            Self::SpeedChange {
                change,
                most_down,
                most_up,
            } => write!(
                f,
                "pedestrian speed changed by {change} m/s in one step (assumed within [{most_down}, {most_up}])"
            ),
            Self::Displacement { moved, expected } => write!(
                f,
                "pedestrian moved {moved} m in one step, its speed explains {expected} m"
            ),
            Self::Position { y, start, goal } => write!(
                f,
                "pedestrian at y = {y} m is off the crossing [{start}, {goal}]"
            ),
            Self::CarState { x, speed } => {
                write!(f, "car state x = {x} m, speed {speed} m/s is not a valid one")
            }
        }
    }
}

/// Why the shield replaced the proposed action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ShieldReason {
    /// The proposed action would leave no way to stay clear; the fallback
    /// that keeps `plan` was applied.
    Envelope { proposed: Action, plan: Plan },
    /// The pedestrian broke the assumed bounds: BRAKE.
    AssumptionViolation(AssumptionViolation),
    /// No action keeps the invariant any more (it was lost before this
    /// step, e.g. the car started inside the envelope): BRAKE.
    NoSafeAction { proposed: Action },
}

impl ShieldReason {
    /// Short stable name, e.g. for counters and logs.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::Envelope { .. } => "envelope",
            Self::AssumptionViolation(_) => "assumption_violation",
            Self::NoSafeAction { .. } => "no_safe_action",
        }
    }
}

fn action_name(a: Action) -> &'static str {
    match a {
        Action::Accelerate => "ACCELERATE",
        Action::Cruise => "CRUISE",
        Action::Decelerate => "BRAKE",
    }
}

impl fmt::Display for ShieldReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Envelope {
                proposed,
                plan: Plan::Stop,
            } => write!(
                f,
                "shield: {} would leave no way to stop before the crossing or clear it first; braking",
                action_name(proposed)
            ),
            Self::Envelope {
                proposed,
                plan: Plan::Clear,
            } => write!(
                f,
                "shield: {} would leave the car in the crossing when a pedestrian could reach the lane; \
                 accelerating through (too late to stop before it)",
                action_name(proposed)
            ),
            Self::AssumptionViolation(v) => write!(f, "shield: assumption violated ({v}); braking"),
            Self::NoSafeAction { proposed } => write!(
                f,
                "shield: no action keeps the car clear any more (proposed {}); braking",
                action_name(proposed)
            ),
        }
    }
}

/// The shield's answer for one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShieldVerdict {
    /// The action to apply.
    pub action: Action,
    /// The fallback plan the action keeps (`None` when none does).
    pub plan: Option<Plan>,
    /// `Some` when `action` is not the proposed one.
    pub reason: Option<ShieldReason>,
}

/// The shield of one car. [`reset`](Shield::reset) at each episode start,
/// then [`filter`](Shield::filter) every proposed action.
#[derive(Debug, Clone, PartialEq)]
pub struct Shield {
    envelope: Envelope,
    config: ShieldConfig,
    dt: f32,
    start_y: f32,
    goal_y: f32,
    ped_min_speed: f32,
    ped_max_speed: f32,
    ped_most_down: f32,
    ped_most_up: f32,
    car_min_speed: f32,
    car_max_speed: f32,
    /// Commands issued in the last `latency_steps - 1` steps, oldest first.
    held: [Action; MAX_LATENCY_STEPS],
    /// The plan the last issued command was verified with.
    plan: Option<Plan>,
}

impl Shield {
    pub fn new(scenario: &ScenarioConfig, config: ShieldConfig) -> Result<Self, ShieldError> {
        let k = config.latency_steps;
        if k == 0 || k as usize > MAX_LATENCY_STEPS {
            return Err(ShieldError::Latency(k));
        }
        if !(config.margin_m.is_finite() && config.margin_m >= 0.0) {
            return Err(ShieldError::Margin(config.margin_m));
        }
        if !(config.tolerance.is_finite() && config.tolerance >= 0.0) {
            return Err(ShieldError::Tolerance(config.tolerance));
        }
        let p = &scenario.pedestrian;
        Ok(Self {
            envelope: Envelope::new(scenario, config.margin_m),
            dt: scenario.dt,
            start_y: p.start_y,
            goal_y: p.goal_y,
            ped_min_speed: p.min_speed,
            ped_max_speed: p.max_speed,
            ped_most_down: -p.deceleration * scenario.dt,
            ped_most_up: p.acceleration * scenario.dt,
            car_min_speed: scenario.car.min_speed,
            car_max_speed: scenario.car.max_speed,
            held: [Action::Decelerate; MAX_LATENCY_STEPS],
            plan: None,
            config,
        })
    }

    pub fn config(&self) -> &ShieldConfig {
        &self.config
    }

    pub fn envelope(&self) -> &Envelope {
        &self.envelope
    }

    /// Episode start: the vehicle brakes until the first command arrives,
    /// so that is what may still be held; no plan is verified yet.
    pub fn reset(&mut self) {
        self.held = [Action::Decelerate; MAX_LATENCY_STEPS];
        self.plan = None;
    }

    /// Commands that may still be applied after this step's (oldest first).
    pub fn held(&self) -> &[Action] {
        &self.held[..self.config.latency_steps as usize - 1]
    }

    /// The plan the last issued command was verified with.
    pub fn plan(&self) -> Option<Plan> {
        self.plan
    }

    /// [`check`](Shield::check) against the commands issued so far and the
    /// plan last verified, and remembers the verdict.
    pub fn filter(&mut self, observation: &Observation, proposed: Action) -> ShieldVerdict {
        let verdict = self.check(observation, proposed, self.held(), self.plan);
        self.note_issued(verdict.action);
        self.plan = verdict.plan;
        verdict
    }

    /// Remembers a command issued without a check (e.g. BRAKE on an
    /// observation refused before the shield could read it); no plan is
    /// verified for it.
    pub fn note_issued(&mut self, action: Action) {
        let n = self.config.latency_steps as usize - 1;
        if n > 0 {
            self.held.copy_within(1..n, 0);
            self.held[n - 1] = action;
        }
        self.plan = None;
    }

    /// The verdict on `proposed` in `observation`, given the commands still
    /// `held` (oldest first, `latency_steps - 1` of them) and the plan the
    /// previous command was verified with. Pure.
    ///
    /// Order: an assumption violation brakes; an admitted proposal passes;
    /// else the first admitted fallback (BRAKE, then ACCELERATE); else the
    /// previous plan continues — it was proven from the previous state and
    /// only round-off of the observed positions (far below the margin) can
    /// make its re-check fail; else BRAKE with [`ShieldReason::NoSafeAction`].
    #[inline]
    pub fn check(
        &self,
        observation: &Observation,
        proposed: Action,
        held: &[Action],
        previous_plan: Option<Plan>,
    ) -> ShieldVerdict {
        if let Err(v) = self.assumptions(observation) {
            return ShieldVerdict {
                action: Action::Decelerate,
                plan: None,
                reason: Some(ShieldReason::AssumptionViolation(v)),
            };
        }
        let state = self.envelope.state(observation);
        if let Some(plan) = self.envelope.admits(&state, proposed, held) {
            return ShieldVerdict {
                action: proposed,
                plan: Some(plan),
                reason: None,
            };
        }
        let fallback = self
            .envelope
            .fallback(&state, held)
            .or_else(|| previous_plan.map(|p| (p.action(), p)));
        match fallback {
            Some((action, plan)) if action == proposed => ShieldVerdict {
                action,
                plan: Some(plan),
                reason: None,
            },
            Some((action, plan)) => ShieldVerdict {
                action,
                plan: Some(plan),
                reason: Some(ShieldReason::Envelope { proposed, plan }),
            },
            None => ShieldVerdict {
                action: Action::Decelerate,
                plan: None,
                reason: Some(ShieldReason::NoSafeAction { proposed }),
            },
        }
    }

    /// The observed pedestrian against the bounds: speed range, one step's
    /// speed change, displacement explained by the speed (semi-implicit
    /// Euler), position on the crossing. Curb stops (position on a curb,
    /// speed 0) are the scenario's own and pass, and so does the first
    /// observation of an episode (both halves equal: no history yet). A
    /// non-finite value fails, and so does a car state outside its range.
    fn assumptions(&self, o: &Observation) -> Result<(), AssumptionViolation> {
        let tol = self.config.tolerance;
        let car_x = self.envelope.state(o).car_x;
        let car_speed = o[obs::CAR_SPEED];
        if !(car_x.is_finite()
            && car_speed >= self.car_min_speed - tol
            && car_speed <= self.car_max_speed + tol)
        {
            return Err(AssumptionViolation::CarState {
                x: car_x,
                speed: car_speed,
            });
        }
        let y = self.goal_y - o[obs::PED_DISTANCE];
        let y_prev = self.goal_y - o[obs::PREVIOUS + obs::PED_DISTANCE];
        let v = o[obs::PED_SPEED];
        let v_prev = o[obs::PREVIOUS + obs::PED_SPEED];
        if !(y >= self.start_y - tol && y <= self.goal_y + tol) {
            return Err(AssumptionViolation::Position {
                y,
                start: self.start_y,
                goal: self.goal_y,
            });
        }
        for speed in [v, v_prev] {
            if !(speed >= self.ped_min_speed - tol && speed <= self.ped_max_speed + tol) {
                return Err(AssumptionViolation::Speed {
                    speed,
                    min: self.ped_min_speed,
                    max: self.ped_max_speed,
                });
            }
        }
        let on_curb = (y - self.start_y).abs() <= tol || (y - self.goal_y).abs() <= tol;
        let no_history = o[..obs::PREVIOUS] == o[obs::PREVIOUS..];
        if (on_curb && v.abs() <= tol) || no_history {
            return Ok(());
        }
        let change = v - v_prev;
        if !(change >= self.ped_most_down - tol && change <= self.ped_most_up + tol) {
            return Err(AssumptionViolation::SpeedChange {
                change,
                most_down: self.ped_most_down,
                most_up: self.ped_most_up,
            });
        }
        let moved = y - y_prev;
        let expected = v * self.dt;
        let off = (moved - expected).abs();
        if off.is_nan() || off > tol {
            return Err(AssumptionViolation::Displacement { moved, expected });
        }
        Ok(())
    }
}
