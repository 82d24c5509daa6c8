//! The runtime safety shield: the last word on every car command.
//!
//! The shield passes the proposed action when it keeps the braking
//! envelope's invariant over the whole scene ([`lkmrl_sim::Envelope`]):
//! after this step's action one common fallback plan keeps the car out of
//! conflict with every pedestrian it sees, every pedestrian it saw and no
//! longer sees, and every *phantom* — a pedestrian that may stand hidden
//! behind an occluder and step out at up to `phantom_speed_kmh`. The plans:
//! stop before every conflict zone, or clear the zones before any of them
//! can enter the car's lane. Otherwise it applies the fallback that keeps
//! the invariant — BRAKE, or ACCELERATE once the car is committed to
//! clearing a crossing (braking in front of the pedestrian would then be
//! the unsafe choice). A pedestrian observed outside the bounds voids the
//! guarantee: the shield brakes and reports an assumption violation.
//!
//! Guarantee, assumptions and parameters: `docs/safety.md`. A check
//! allocates nothing.

use lkmrl_sim::{
    Action, CarPoint, Curb, Envelope, Motion, PedReach, PedestrianSample, PedestrianView,
    PhantomBounds, Plan, ReachSet, ScenarioConfig, SceneView, MAX_REACH,
};
use serde::{Deserialize, Serialize};
use std::fmt;

pub use lkmrl_sim::MAX_LATENCY_STEPS;

/// Most pedestrians (seen now or remembered) the shield tracks at once.
pub const MAX_TRACKS: usize = 32;

/// Shield settings (the policy node's `safety.*` parameters).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ShieldConfig {
    /// Steps until a command is surely applied: 1 = the next step (lock-step).
    /// With k > 1, each of the next k steps may still apply any command of
    /// the last k - 1 steps (a real-time vehicle holding late commands).
    pub latency_steps: u32,
    /// Extra clearance around the conflict zones and the lane band, m.
    pub margin_m: f32,
    /// Slack when checking an observed pedestrian against the dynamics
    /// bounds: m/s for speeds and speed changes, m for positions.
    pub tolerance: f32,
    /// Fastest a hidden pedestrian may step out from behind an occluder,
    /// km/h (Euro NCAP's running adult: 8).
    pub phantom_speed_kmh: f32,
    /// Smallest pedestrian radius a phantom may have, m (a child): where,
    /// past an occluder's end, a hidden pedestrian can cross.
    pub phantom_min_radius_m: f32,
}

impl Default for ShieldConfig {
    fn default() -> Self {
        Self {
            latency_steps: 1,
            margin_m: 0.05,
            tolerance: 1e-3,
            phantom_speed_kmh: PhantomBounds::DEFAULT_SPEED_KMH,
            phantom_min_radius_m: PhantomBounds::DEFAULT_MIN_RADIUS,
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
    #[error(
        "safety.phantom_speed_kmh must be in (0, {max}] (the pedestrians' top speed), got {value}"
    )]
    PhantomSpeed { value: f32, max: f32 },
    #[error("safety.phantom_min_radius_m must be a finite number > 0, got {0}")]
    PhantomRadius(f32),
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
    /// A pedestrian left its line (a crossing one moved along the road, a
    /// walker across it).
    LeftLine {
        track: u32,
        line: f32,
        previous: f32,
    },
    /// A pedestrian seen for the first time mid-episode faster than a
    /// hidden pedestrian may step out.
    Emerged { track: u32, speed: f32, max: f32 },
    /// A pedestrian seen again where it could not have got while unseen.
    Reappeared {
        track: u32,
        position: f32,
        lo: f32,
        hi: f32,
    },
    /// More pedestrians than the shield can track.
    TooMany { seen: usize, capacity: usize },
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
            Self::LeftLine {
                track,
                line,
                previous,
            } => write!(
                f,
                "pedestrian {track} left its line ({previous} m one step ago, {line} m now)"
            ),
            Self::Emerged { track, speed, max } => write!(
                f,
                "pedestrian {track} appeared at {speed} m/s, faster than a hidden pedestrian may step out ({max} m/s)"
            ),
            Self::Reappeared {
                track,
                position,
                lo,
                hi,
            } => write!(
                f,
                "pedestrian {track} reappeared at {position} m along its line, outside [{lo}, {hi}] it could reach unseen"
            ),
            Self::TooMany { seen, capacity } => write!(
                f,
                "{seen} pedestrians to track, more than the shield's {capacity}"
            ),
        }
    }
}

/// Why the shield replaced the proposed action.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ShieldReason {
    /// The proposed action would leave no way to stay clear; the fallback
    /// that keeps `plan` was applied.
    Envelope { proposed: Action, plan: Plan },
    /// A pedestrian broke the assumed bounds: BRAKE.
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

impl fmt::Display for ShieldReason {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Self::Envelope {
                proposed,
                plan: Plan::Stop,
            } => write!(
                f,
                "shield: {} would leave no way to stop before the crossing or clear it first; braking",
                proposed.car_command_name()
            ),
            Self::Envelope {
                proposed,
                plan: Plan::Clear,
            } => write!(
                f,
                "shield: {} would leave the car in the crossing when a pedestrian could reach the lane; \
                 accelerating through (too late to stop before it)",
                proposed.car_command_name()
            ),
            Self::AssumptionViolation(v) => write!(f, "shield: assumption violated ({v}); braking"),
            Self::NoSafeAction { proposed } => write!(
                f,
                "shield: no action keeps the car clear any more (proposed {}); braking",
                proposed.car_command_name()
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

/// A pedestrian the shield remembers: seen now, or seen before and
/// possibly anywhere in `reach` since.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Track {
    id: u32,
    reach: PedReach,
    seen: bool,
}

/// The shield of one car. [`reset`](Shield::reset) at each episode start,
/// then [`filter`](Shield::filter) every proposed action.
#[derive(Debug, Clone, PartialEq)]
pub struct Shield {
    envelope: Envelope,
    config: ShieldConfig,
    dt: f32,
    destination_x: f32,
    start_y: f32,
    goal_y: f32,
    ped_min_speed: f32,
    ped_max_speed: f32,
    along_min_speed: f32,
    ped_most_down: f32,
    ped_most_up: f32,
    car_min_speed: f32,
    car_max_speed: f32,
    phantoms: PhantomBounds,
    /// Commands issued in the last `latency_steps - 1` steps, oldest first.
    held: [Action; MAX_LATENCY_STEPS],
    /// The plan the last issued command was verified with.
    plan: Option<Plan>,
    tracks: Vec<Track>,
    /// The step of the last [`filter`](Shield::filter), this episode.
    last_step: Option<u32>,
    /// For [`filter_observation`](Shield::filter_observation).
    scenario: ScenarioConfig,
    view: SceneView,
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
        let phantom_speed = config.phantom_speed_kmh / 3.6;
        if !(phantom_speed > 0.0 && phantom_speed <= p.max_speed) {
            return Err(ShieldError::PhantomSpeed {
                value: config.phantom_speed_kmh,
                max: p.max_speed * 3.6,
            });
        }
        if !(config.phantom_min_radius_m.is_finite() && config.phantom_min_radius_m > 0.0) {
            return Err(ShieldError::PhantomRadius(config.phantom_min_radius_m));
        }
        Ok(Self {
            envelope: Envelope::new(scenario, config.margin_m),
            dt: scenario.dt,
            destination_x: scenario.car.destination_x,
            start_y: p.start_y,
            goal_y: p.goal_y,
            ped_min_speed: p.min_speed,
            ped_max_speed: p.max_speed,
            along_min_speed: p.along_min_speed,
            ped_most_down: -p.deceleration * scenario.dt,
            ped_most_up: p.acceleration * scenario.dt,
            car_min_speed: scenario.car.min_speed,
            car_max_speed: scenario.car.max_speed,
            phantoms: PhantomBounds {
                speed: phantom_speed,
                min_radius: config.phantom_min_radius_m,
            },
            held: [Action::Decelerate; MAX_LATENCY_STEPS],
            plan: None,
            tracks: Vec::with_capacity(MAX_TRACKS),
            last_step: None,
            scenario: scenario.clone(),
            view: SceneView::with_capacity(),
            config,
        })
    }

    pub fn config(&self) -> &ShieldConfig {
        &self.config
    }

    pub fn envelope(&self) -> &Envelope {
        &self.envelope
    }

    /// Where phantoms stand and how fast they come out.
    pub fn phantom_bounds(&self) -> &PhantomBounds {
        &self.phantoms
    }

    /// Episode start: the vehicle brakes until the first command arrives,
    /// so that is what may still be held; no plan is verified yet; nobody
    /// is remembered.
    pub fn reset(&mut self) {
        self.held = [Action::Decelerate; MAX_LATENCY_STEPS];
        self.plan = None;
        self.tracks.clear();
        self.last_step = None;
    }

    /// Commands that may still be applied after this step's (oldest first).
    pub fn held(&self) -> &[Action] {
        &self.held[..self.config.latency_steps as usize - 1]
    }

    /// The plan the last issued command was verified with.
    pub fn plan(&self) -> Option<Plan> {
        self.plan
    }

    /// Re-keys the remembered pedestrian `from` as `to`: an input that
    /// cannot name its pedestrian (the 12-value observation, track 0) saw
    /// the one a scene now names `to`. Nothing when `from` is not
    /// remembered or `to` is already.
    pub fn rename_track(&mut self, from: u32, to: u32) {
        if self.tracks.iter().any(|t| t.id == to) {
            return;
        }
        if let Some(t) = self.tracks.iter_mut().find(|t| t.id == from) {
            t.id = to;
        }
    }

    /// Pedestrians remembered but not seen at the last step.
    pub fn unseen_tracks(&self) -> usize {
        self.tracks.iter().filter(|t| !t.seen).count()
    }

    /// Brings the memory to `step` with what `view` shows, then
    /// [`check`](Shield::check)s against the commands issued so far and the
    /// plan last verified, and remembers the verdict.
    pub fn filter(&mut self, step: u32, view: &SceneView, proposed: Action) -> ShieldVerdict {
        let verdict = match self.remember(step, view) {
            Err(v) => ShieldVerdict {
                action: Action::Decelerate,
                plan: None,
                reason: Some(ShieldReason::AssumptionViolation(v)),
            },
            Ok(()) => self.check(view, proposed, self.held(), self.plan),
        };
        self.note_issued(verdict.action);
        self.plan = verdict.plan;
        verdict
    }

    /// [`filter`](Shield::filter) on the paper's single pedestrian's 12
    /// values (the trainer's environments).
    pub fn filter_observation(
        &mut self,
        step: u32,
        observation: &lkmrl_sim::Observation,
        proposed: Action,
    ) -> ShieldVerdict {
        let mut view = std::mem::take(&mut self.view);
        view.set_from_observation(&self.scenario, observation);
        let verdict = self.filter(step, &view, proposed);
        self.view = view;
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

    /// The verdict on `proposed` in `view`, given the commands still `held`
    /// (oldest first, `latency_steps - 1` of them), the plan the previous
    /// command was verified with and the pedestrians remembered. Pure.
    ///
    /// Order: an assumption violation brakes; an admitted proposal passes;
    /// else the first admitted fallback (BRAKE, then ACCELERATE); else the
    /// previous plan continues — it was proven from the previous state and
    /// only round-off of the observed positions (far below the margin) can
    /// make its re-check fail; else BRAKE with [`ShieldReason::NoSafeAction`].
    pub fn check(
        &self,
        view: &SceneView,
        proposed: Action,
        held: &[Action],
        previous_plan: Option<Plan>,
    ) -> ShieldVerdict {
        if let Err(v) = self.assumptions(view) {
            return ShieldVerdict {
                action: Action::Decelerate,
                plan: None,
                reason: Some(ShieldReason::AssumptionViolation(v)),
            };
        }
        let car = self.car(view);
        let mut reach = ReachSet::new();
        if let Err(v) = self.reach(view, &mut reach) {
            return ShieldVerdict {
                action: Action::Decelerate,
                plan: None,
                reason: Some(ShieldReason::AssumptionViolation(v)),
            };
        }
        let peds = reach.as_slice();
        if let Some(plan) = self.envelope.admits_all(&car, peds, proposed, held) {
            return ShieldVerdict {
                action: proposed,
                plan: Some(plan),
                reason: None,
            };
        }
        let fallback = self
            .envelope
            .fallback_all(&car, peds, held, Some(proposed))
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

    fn car(&self, view: &SceneView) -> CarPoint {
        self.envelope.car_point(view)
    }

    /// Everyone the car must keep clear of now: the pedestrians seen, those
    /// remembered but unseen, and the phantoms behind the occluders, added
    /// to `set` (filled in place: the set is a few kilobytes).
    pub fn reach(&self, view: &SceneView, set: &mut ReachSet) -> Result<(), AssumptionViolation> {
        let too_many = |seen| AssumptionViolation::TooMany {
            seen,
            capacity: MAX_REACH,
        };
        for p in &view.pedestrians {
            if let Some(r) = self.envelope.observed(p) {
                if !set.push(r) {
                    return Err(too_many(view.pedestrians.len()));
                }
            }
        }
        for t in self.tracks.iter().filter(|t| !t.seen) {
            if !view.pedestrians.iter().any(|p| p.track == t.id) && !set.push(t.reach) {
                return Err(too_many(view.pedestrians.len() + self.tracks.len()));
            }
        }
        set.add_phantoms(&self.envelope, view, &self.phantoms);
        Ok(())
    }

    /// Updates the memory to `step`: seen pedestrians as they are now,
    /// unseen ones grown by the steps elapsed, settled ones forgotten.
    /// Fails when a pedestrian is seen where it could not be.
    fn remember(&mut self, step: u32, view: &SceneView) -> Result<(), AssumptionViolation> {
        let elapsed = match self.last_step {
            Some(s) if step > s => step - s,
            _ => 1,
        };
        let first_step = self.last_step.is_none();
        self.last_step = Some(step);
        let car = self.car(view);
        for t in &mut self.tracks {
            let in_view = view.pedestrians.iter().any(|p| p.track == t.id);
            // An unseen track's box, grown to now (also when it is seen
            // again now: the sighting must lie inside it).
            if !t.seen || !in_view {
                for _ in 0..elapsed.min(10_000) {
                    self.envelope.advance(&mut t.reach);
                }
            }
            t.seen &= in_view;
        }
        let mut violation = None;
        for p in &view.pedestrians {
            let Some(now) = self.envelope.observed(p) else {
                continue;
            };
            match self.tracks.iter_mut().find(|t| t.id == p.track) {
                Some(t) => {
                    let tol = self.config.tolerance;
                    let inside = now.lo >= t.reach.lo - tol && now.lo <= t.reach.hi + tol;
                    if !(t.seen || inside) {
                        violation.get_or_insert(AssumptionViolation::Reappeared {
                            track: p.track,
                            position: now.lo,
                            lo: t.reach.lo,
                            hi: t.reach.hi,
                        });
                    }
                    t.reach = now;
                    t.seen = true;
                }
                None => {
                    let max = self.phantoms.speed + self.ped_most_up + self.config.tolerance;
                    let can_conflict = !self.envelope.settled(&car, &now);
                    if !first_step && can_conflict && p.motion.is_crossing() && p.now.speed > max {
                        violation.get_or_insert(AssumptionViolation::Emerged {
                            track: p.track,
                            speed: p.now.speed,
                            max: self.phantoms.speed,
                        });
                    }
                    if self.tracks.len() == MAX_TRACKS {
                        violation.get_or_insert(AssumptionViolation::TooMany {
                            seen: view.pedestrians.len(),
                            capacity: MAX_TRACKS,
                        });
                        continue;
                    }
                    self.tracks.push(Track {
                        id: p.track,
                        reach: now,
                        seen: true,
                    });
                }
            }
        }
        let envelope = &self.envelope;
        self.tracks
            .retain(|t| t.seen || !envelope.settled(&car, &t.reach));
        violation.map_or(Ok(()), Err)
    }

    /// The observed state against the bounds: the car's state; per seen
    /// pedestrian its speed range, one step's speed change, the
    /// displacement its speed explains (semi-implicit Euler), its position
    /// on the crossing and its line. Curb stops (position on a curb, speed
    /// 0) are the scenario's own and pass, and so does a pedestrian without
    /// history. A non-finite value fails.
    fn assumptions(&self, view: &SceneView) -> Result<(), AssumptionViolation> {
        let tol = self.config.tolerance;
        let car_x = self.destination_x - view.car.distance;
        let car_speed = view.car.speed;
        if !(car_x.is_finite()
            && car_speed >= self.car_min_speed - tol
            && car_speed <= self.car_max_speed + tol)
        {
            return Err(AssumptionViolation::CarState {
                x: car_x,
                speed: car_speed,
            });
        }
        view.pedestrians
            .iter()
            .try_for_each(|p| self.pedestrian_assumptions(p))
    }

    fn pedestrian_assumptions(&self, p: &PedestrianView) -> Result<(), AssumptionViolation> {
        let tol = self.config.tolerance;
        let crossing = p.motion.is_crossing();
        // Along its line: q for a walker; for a crossing pedestrian the
        // coordinate from its start curb to its goal curb.
        let (start, goal) = match p.motion {
            Motion::Crossing {
                from: Curb::Near, ..
            } => (self.start_y, self.goal_y),
            Motion::Crossing {
                from: Curb::Far, ..
            } => (-self.goal_y, -self.start_y),
            Motion::Along { .. } => (f32::NEG_INFINITY, f32::INFINITY),
        };
        let q_of = |s: &PedestrianSample| {
            if crossing {
                goal - s.position
            } else {
                s.position
            }
        };
        let y = q_of(&p.now);
        let v = p.now.speed;
        let (min_speed, max_speed) = if crossing {
            (self.ped_min_speed, self.ped_max_speed)
        } else {
            (self.along_min_speed, self.ped_max_speed)
        };
        if !(y >= start - tol && y <= goal + tol && p.now.line.is_finite()) {
            return Err(AssumptionViolation::Position { y, start, goal });
        }
        let Some(prev) = p.previous else {
            return Self::speed_in(v, min_speed, max_speed, tol);
        };
        let (y_prev, v_prev) = (q_of(&prev), prev.speed);
        for speed in [v, v_prev] {
            Self::speed_in(speed, min_speed, max_speed, tol)?;
        }
        let off_line = (p.now.line - prev.line).abs();
        if off_line.is_nan() || off_line > tol {
            return Err(AssumptionViolation::LeftLine {
                track: p.track,
                line: p.now.line,
                previous: prev.line,
            });
        }
        let on_curb = crossing && ((y - start).abs() <= tol || (y - goal).abs() <= tol);
        if on_curb && v.abs() <= tol {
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

    fn speed_in(speed: f32, min: f32, max: f32, tol: f32) -> Result<(), AssumptionViolation> {
        if speed >= min - tol && speed <= max + tol {
            Ok(())
        } else {
            Err(AssumptionViolation::Speed { speed, min, max })
        }
    }
}
