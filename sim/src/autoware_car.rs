//! An Autoware-style car: the yield logic of Autoware Universe's crosswalk
//! module (`autoware_behavior_velocity_crosswalk_module`, its README and
//! `config/crosswalk.param.yaml`), ported to this simulator's scene, as a
//! production baseline beside the rule car.
//!
//! Every seen pedestrian crossing the road is a crosswalk user; its line is
//! the crosswalk, its disk's near edge the crosswalk's edge. Per pedestrian,
//! each step:
//!
//! - **TTC**, the car's time until its rear has passed the pedestrian's
//!   line (Autoware's length for the pass-first judgement), at its speed but
//!   at least [`EGO_MIN_ASSUMED_SPEED`]; **TTV**, the pedestrian's time to
//!   the car's path centre, at its speed but at least
//!   [`MIN_OBJECT_VELOCITY`] (0 once it is in the path, no target once it
//!   has left the path or walks away from it);
//! - **pass first** when `TTC + margin < TTV`, **pass later** when
//!   `TTV + margin < TTC`, else **yield**; entering either pass state takes
//!   an additional margin (against GO/STOP chattering);
//! - yielding, the car plans to stop [`STOP_DISTANCE_FROM_CROSSWALK_M`]
//!   before the crosswalk with at most [`MIN_ACC_PREFERRED`]; if that needs
//!   more, it stops with up to the no-stop deceleration at
//!   [`STOP_DISTANCE_FROM_CROSSWALK_LIMIT_M`]; if that needs more still (and
//!   the car is faster than [`NO_RELAX_VELOCITY`]) it cancels the stop and
//!   drives on (the no-stop decision);
//! - a pedestrian standing still beside the path while the car stands
//!   yielding is given up after [`TIMEOUT_EGO_STOP_FOR_YIELD_S`] (no
//!   intention to walk).
//!
//! Occlusion: a parked vehicle's far end is an occluded crosswalk when its
//! lane-side face lies within `TTC × OCCLUDED_OBJECT_VELOCITY` of the car's
//! path (for [`OCCLUSION_TIME_BUFFER_S`] in a row): the car then slows to
//! the slow-down speed by the crossing (braking at most
//! [`MAX_SLOW_DOWN_ACCEL`]) and holds it over the crossing. A pedestrian
//! walking in the lane ahead is followed, [`STOP_DISTANCE_FROM_OBJECT_M`]
//! behind (Autoware's obstacle stop; the crosswalk module does not handle
//! it).
//!
//! The speed it wants is the lowest of these limits and its target speed;
//! with the simulator's three actions it brakes above it and accelerates
//! below it (each by more than half a step's speed change). Deterministic;
//! allocates nothing per step.

use crate::agents::{scripted, HoldSpeed};
use crate::view::crossing_curbs;
use crate::{
    Action, Curb, Decision, Motion, Occluder, PedestrianView, ScenarioConfig, SceneCar, SceneView,
    SimRng, MAX_OCCLUDERS,
};
use serde::{Deserialize, Serialize};

/// `pass_judge.ego_pass_first_margin_y`: the car passes first when its TTC
/// plus this is below the pedestrian's TTV, s.
pub const EGO_PASS_FIRST_MARGIN_S: f32 = 4.0;
/// `pass_judge.ego_pass_first_additional_margin`: extra margin to enter the
/// pass-first state, s.
pub const EGO_PASS_FIRST_ADDITIONAL_MARGIN_S: f32 = 0.5;
/// `pass_judge.ego_pass_later_margin_y`: the car passes after the
/// pedestrian when the TTV plus this is below its TTC, s.
pub const EGO_PASS_LATER_MARGIN_S: f32 = 13.0;
/// `pass_judge.ego_pass_later_additional_margin`, s.
pub const EGO_PASS_LATER_ADDITIONAL_MARGIN_S: f32 = 0.5;
/// `pass_judge.ego_min_assumed_speed`: the car's speed floor in its TTC, m/s.
pub const EGO_MIN_ASSUMED_SPEED: f32 = 2.0;
/// `pass_judge.min_object_velocity`: the pedestrian's speed floor in its
/// TTV, m/s (5 km/h).
pub const MIN_OBJECT_VELOCITY: f32 = 1.39;
/// `pass_judge.stop_object_velocity_threshold`: slower than this a
/// pedestrian stands, m/s.
pub const STOP_OBJECT_VELOCITY: f32 = 0.25;
/// `pass_judge.timeout_ego_stop_for_yield`: after standing this long for a
/// pedestrian that stands too, the car proceeds, s.
pub const TIMEOUT_EGO_STOP_FOR_YIELD_S: f32 = 1.0;
/// `stop_position.stop_distance_from_crosswalk`: the stop line, m before
/// the crosswalk (no stop line in the map).
pub const STOP_DISTANCE_FROM_CROSSWALK_M: f32 = 3.5;
/// `stop_position.stop_distance_from_crosswalk_limit`: the nearest stop
/// position, m before the crosswalk.
pub const STOP_DISTANCE_FROM_CROSSWALK_LIMIT_M: f32 = 3.0;
/// `stop_position.stop_distance_from_object_preferred`: distance kept
/// behind a pedestrian in the path, m.
pub const STOP_DISTANCE_FROM_OBJECT_M: f32 = 3.0;
/// `stop_position.min_acc_preferred`: the deceleration a stop at the stop
/// line may take, m/s².
pub const MIN_ACC_PREFERRED: f32 = 1.0;
/// `pass_judge.no_stop_decision.min_acc`: a stop needing more deceleration
/// than this is cancelled, m/s² (the [`AutowareStyleConfig`] default).
pub const NO_STOP_DECELERATION: f32 = 1.5;
/// The car's speed when nothing is in the way (the map's speed limit in
/// Autoware), m/s: chosen on the validation seeds of the paper's mixture
/// by `lkmrl-train autoware-validation`
/// (`docs/results/autoware_validation.md`); the protocol replaces it by the
/// test speed.
pub const VALIDATED_TARGET_SPEED: f32 = 13.9;
/// The no-stop deceleration the car uses (the [`AutowareStyleConfig`]
/// default), m/s²: chosen with [`VALIDATED_TARGET_SPEED`] among
/// [`NO_STOP_DECELERATION`] (Autoware's) and harder ones.
pub const VALIDATED_NO_STOP_DECELERATION: f32 = 4.5;
/// `slow_down.no_relax_velocity`: slower than this the car always stops
/// (no no-stop decision), m/s.
pub const NO_RELAX_VELOCITY: f32 = 2.78;
/// `slow_down.max_slow_down_accel`: the hardest braking a slow-down (for
/// an occlusion, or behind a pedestrian in the path) plans, m/s².
pub const MAX_SLOW_DOWN_ACCEL: f32 = 2.5;
/// `occlusion.occluded_object_velocity`: assumed speed of a pedestrian
/// coming out of an occluded space, m/s.
pub const OCCLUDED_OBJECT_VELOCITY: f32 = 1.0;
/// `occlusion.slow_down_velocity`: speed over an occluded crosswalk, m/s
/// (the [`AutowareStyleConfig`] default).
pub const SLOW_DOWN_VELOCITY: f32 = 1.0;
/// `occlusion.time_buffer`: an occlusion must be seen (or gone) this long
/// in a row to add (or remove) the slow-down, s.
pub const OCCLUSION_TIME_BUFFER_S: f32 = 0.5;
/// Not Autoware's: the width of the crossing past a parked vehicle's end
/// that is treated as an occluded crosswalk, m (Autoware takes crosswalks
/// from its map; 3 m is a common marked-crosswalk width).
pub const OCCLUDED_CROSSING_WIDTH_M: f32 = 3.0;
/// Slower than this the car stands, m/s.
const STANDSTILL: f32 = 0.05;
/// Pedestrian tracks remembered at once (a scene holds at most 8).
const TRACK_SLOTS: usize = 16;

/// Settings of [`AutowareStyleCar`]: the values Autoware leaves to the map
/// or that this simulator's car makes a choice; everything else is a
/// constant of this module.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AutowareStyleConfig {
    /// Speed when nothing is in the way (the map's speed limit), m/s.
    pub target_speed: f32,
    /// A stop needing more deceleration than this is cancelled, m/s².
    pub no_stop_deceleration: f32,
    /// Speed over an occluded crosswalk, m/s.
    pub slow_down_velocity: f32,
}

impl Default for AutowareStyleConfig {
    /// The target speed and no-stop deceleration chosen on the validation
    /// seeds ([`VALIDATED_TARGET_SPEED`], [`VALIDATED_NO_STOP_DECELERATION`],
    /// `docs/protocol.md`, "The Autoware-style car"), Autoware's default
    /// slow-down speed. The protocol sets the target to the test speed.
    fn default() -> Self {
        Self {
            target_speed: VALIDATED_TARGET_SPEED,
            no_stop_deceleration: VALIDATED_NO_STOP_DECELERATION,
            slow_down_velocity: SLOW_DOWN_VELOCITY,
        }
    }
}

/// Autoware's judgement for one pedestrian.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Judgement {
    PassFirst,
    Yield,
    PassLater,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct TrackSlot {
    track: u32,
    judgement: Judgement,
    /// Steps the car has stood yielding while the pedestrian stood too.
    stood_steps: u32,
    /// Step it was last seen (for reusing the slot).
    seen_step: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct OcclusionSlot {
    slowing: bool,
    /// Steps the raw occlusion has disagreed with `slowing` in a row.
    disagree_steps: u32,
}

/// The car's geometry and dynamics from the scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Geometry {
    dt: f32,
    destination_x: f32,
    half_length: f32,
    half_width: f32,
    lane_center_y: f32,
    acceleration: f32,
    braking: f32,
    cfg_curbs: [(f32, f32); 2],
}

/// See the module docs.
#[derive(Debug, Clone, PartialEq)]
pub struct AutowareStyleCar {
    config: AutowareStyleConfig,
    geometry: Geometry,
    tracks: [Option<TrackSlot>; TRACK_SLOTS],
    occlusions: [OcclusionSlot; MAX_OCCLUDERS],
    step: u32,
}

impl AutowareStyleCar {
    pub fn new(cfg: &ScenarioConfig, config: &AutowareStyleConfig) -> Self {
        let c = &cfg.car;
        Self {
            config: config.clone(),
            geometry: Geometry {
                dt: cfg.dt,
                destination_x: c.destination_x,
                half_length: 0.5 * c.length,
                half_width: 0.5 * c.width,
                lane_center_y: c.lane_center_y,
                acceleration: c.acceleration,
                braking: c.braking,
                cfg_curbs: [
                    crossing_curbs(cfg, Curb::Near),
                    crossing_curbs(cfg, Curb::Far),
                ],
            },
            tracks: [None; TRACK_SLOTS],
            occlusions: [OcclusionSlot::default(); MAX_OCCLUDERS],
            step: 0,
        }
    }

    pub fn config(&self) -> &AutowareStyleConfig {
        &self.config
    }

    /// The speed the car wants now, m/s (the lowest of its limits).
    pub fn wanted_speed(&mut self, view: &SceneView) -> f32 {
        let g = &self.geometry;
        let car_x = g.destination_x - view.car.distance;
        let (front, rear, v) = (car_x + g.half_length, car_x - g.half_length, view.car.speed);
        let mut wanted = self.config.target_speed;
        for p in &view.pedestrians {
            let limit = match p.motion {
                Motion::Crossing { from, .. } => self.crossing_limit(p, from, front, rear, v),
                Motion::Along { .. } => self.walker_limit(p, front),
            };
            if let Some(limit) = limit {
                wanted = wanted.min(limit);
            }
        }
        for (k, o) in view.occluders.iter().enumerate().take(MAX_OCCLUDERS) {
            if let Some(limit) = self.occlusion_limit(k, o, front, v) {
                wanted = wanted.min(limit);
            }
        }
        wanted
    }

    /// The action that tracks `wanted` from `speed`.
    fn track_speed(&self, wanted: f32, speed: f32) -> Action {
        let g = &self.geometry;
        if wanted <= 0.5 * g.braking * g.dt {
            // Stop, and stay stopped (no creeping at a held small speed).
            return if speed > 0.0 {
                Action::Decelerate
            } else {
                Action::Cruise
            };
        }
        HoldSpeed::new(wanted, g.acceleration, g.braking, g.dt).action(speed)
    }

    fn slot(&mut self, track: u32) -> &mut TrackSlot {
        let step = self.step;
        let i = self
            .tracks
            .iter()
            .position(|s| s.is_some_and(|s| s.track == track))
            .or_else(|| self.tracks.iter().position(Option::is_none))
            .unwrap_or_else(|| {
                // Every slot taken: reuse the one seen longest ago.
                (0..TRACK_SLOTS)
                    .min_by_key(|&i| self.tracks[i].map_or(0, |s| s.seen_step))
                    .unwrap_or(0)
            });
        let slot = self.tracks[i].get_or_insert(TrackSlot {
            track,
            judgement: Judgement::Yield,
            stood_steps: 0,
            seen_step: step,
        });
        if slot.track != track {
            *slot = TrackSlot {
                track,
                judgement: Judgement::Yield,
                stood_steps: 0,
                seen_step: step,
            };
        }
        slot.seen_step = step;
        slot
    }

    /// The speed limit a crossing pedestrian sets, if it is a yield target.
    fn crossing_limit(
        &mut self,
        p: &PedestrianView,
        from: Curb,
        front: f32,
        rear: f32,
        v: f32,
    ) -> Option<f32> {
        let g = self.geometry;
        let sign = p.motion.sign();
        let goal = g.cfg_curbs[usize::from(from == Curb::Far)].1;
        let y = sign * (goal - p.now.position);
        let (x, r) = (p.now.line, p.radius);
        if rear > x + r {
            return None; // passed
        }
        let half = g.half_width + r;
        // Distance along its direction to the path's centre (negative past it).
        let to_centre = sign * (g.lane_center_y - y);
        let walking_away = p.now.speed < -STOP_OBJECT_VELOCITY;
        if to_centre < -half || (to_centre > half && walking_away) {
            return None; // left the path, or not heading for it
        }
        let ttv = to_centre.max(0.0) / p.now.speed.abs().max(MIN_OBJECT_VELOCITY);
        let ttc = (x + r - rear).max(0.0) / v.max(EGO_MIN_ASSUMED_SPEED);
        let standing = v < STANDSTILL && p.now.speed.abs() < STOP_OBJECT_VELOCITY;
        let beside_path = to_centre > half;
        let slot = self.slot(p.track);
        let first = EGO_PASS_FIRST_MARGIN_S
            + if slot.judgement == Judgement::PassFirst {
                0.0
            } else {
                EGO_PASS_FIRST_ADDITIONAL_MARGIN_S
            };
        let later = EGO_PASS_LATER_MARGIN_S
            + if slot.judgement == Judgement::PassLater {
                0.0
            } else {
                EGO_PASS_LATER_ADDITIONAL_MARGIN_S
            };
        slot.judgement = if ttc + first < ttv {
            Judgement::PassFirst
        } else if ttv + later < ttc {
            Judgement::PassLater
        } else {
            Judgement::Yield
        };
        if slot.judgement != Judgement::Yield {
            slot.stood_steps = 0;
            return None;
        }
        slot.stood_steps = if standing && beside_path {
            slot.stood_steps + 1
        } else {
            0
        };
        if slot.stood_steps as f32 * g.dt >= TIMEOUT_EGO_STOP_FOR_YIELD_S {
            return None; // no intention to walk: proceed
        }
        let edge = x - r;
        if front > edge {
            return None; // already on the crosswalk: no stop point behind
        }
        let preferred = (edge - STOP_DISTANCE_FROM_CROSSWALK_M - front).max(0.0);
        let limit = (edge - STOP_DISTANCE_FROM_CROSSWALK_LIMIT_M - front).max(0.0);
        // A stop is still feasible while the car is within one braking
        // step of the stop profile: its next step sheds that much. (Half a
        // step, the speed tracker's own dead band, would cancel every stop
        // at the very step the tracker would start braking for it.)
        let tolerance = g.braking * g.dt;
        let v_preferred = (2.0 * MIN_ACC_PREFERRED * preferred).sqrt();
        let v_limit = (2.0 * self.config.no_stop_deceleration * limit).sqrt();
        if v <= v_preferred + tolerance {
            Some(v_preferred)
        } else if v <= v_limit + tolerance || v <= NO_RELAX_VELOCITY {
            Some(v_limit)
        } else {
            None // the no-stop decision
        }
    }

    /// Following a pedestrian walking in the path ahead.
    fn walker_limit(&self, p: &PedestrianView, front: f32) -> Option<f32> {
        let g = &self.geometry;
        let sign = p.motion.sign();
        let (x, y, r) = (sign * p.now.position, p.now.line, p.radius);
        if (y - g.lane_center_y).abs() > g.half_width + r || x + r < front {
            return None; // beside the path, or behind the car's front
        }
        let gap = x - r - front - STOP_DISTANCE_FROM_OBJECT_M;
        let ahead_speed = (sign * p.now.speed).max(0.0);
        Some((ahead_speed * ahead_speed + 2.0 * MAX_SLOW_DOWN_ACCEL * gap.max(0.0)).sqrt())
    }

    /// The slow-down an occluded crossing past occluder `k` sets.
    fn occlusion_limit(&mut self, k: usize, o: &Occluder, front: f32, v: f32) -> Option<f32> {
        let g = &self.geometry;
        let crossing = o.x_max;
        let face = if o.y_max <= g.lane_center_y {
            o.y_max
        } else {
            o.y_min
        };
        let beyond = front > crossing + OCCLUDED_CROSSING_WIDTH_M;
        let ttc = (crossing - front).max(0.0) / v.max(EGO_MIN_ASSUMED_SPEED);
        let occluded = !beyond && (face - g.lane_center_y).abs() <= OCCLUDED_OBJECT_VELOCITY * ttc;
        let slot = &mut self.occlusions[k];
        if beyond {
            *slot = OcclusionSlot::default();
        } else if occluded != slot.slowing {
            slot.disagree_steps += 1;
            if slot.disagree_steps as f32 * g.dt >= OCCLUSION_TIME_BUFFER_S {
                *slot = OcclusionSlot {
                    slowing: occluded,
                    disagree_steps: 0,
                };
            }
        } else {
            slot.disagree_steps = 0;
        }
        slot.slowing.then(|| {
            let slow = self.config.slow_down_velocity;
            (slow * slow + 2.0 * MAX_SLOW_DOWN_ACCEL * (crossing - front).max(0.0)).sqrt()
        })
    }
}

impl SceneCar for AutowareStyleCar {
    fn name(&self) -> &str {
        "autoware_style_car"
    }

    fn reset(&mut self) {
        self.tracks = [None; TRACK_SLOTS];
        self.occlusions = [OcclusionSlot::default(); MAX_OCCLUDERS];
        self.step = 0;
    }

    fn act(&mut self, view: &SceneView, rng: &mut SimRng) -> Decision {
        let wanted = self.wanted_speed(view);
        self.step = self.step.wrapping_add(1);
        scripted(self.track_speed(wanted, view.car.speed), rng)
    }
}
