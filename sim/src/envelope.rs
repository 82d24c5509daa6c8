//! The braking envelope: which car actions keep a collision impossible
//! against every pedestrian motion the scenario's dynamics allow — for one
//! pedestrian or a whole scene at once.
//!
//! Everything is computed in the simulator's own discrete time, with the
//! same semi-implicit Euler step and the same clamps as [`crate::Scene`]:
//!
//! - every pedestrian the envelope must keep clear of (an observed one, a
//!   track no longer seen, a *phantom* that may stand behind an occluder) is
//!   a [`PedReach`]: an interval box `[lo, hi] × [v_lo, v_hi]` of position
//!   and speed along its line, grown each future step with the dynamics'
//!   monotone bounds (speed range, largest acceleration and deceleration,
//!   curbs, a start delay of any length);
//! - a *crossing* pedestrian conflicts when the car's centre is in its
//!   **conflict zone** (the x range where the car body, grown by the
//!   pedestrian's radius and a margin, covers its line) while the
//!   pedestrian can be in the **lane band** (the positions at which its
//!   disk, grown by the margin, reaches the car's lane body); a *walker* in
//!   the lane conflicts when the car body, grown the same way, can overlap
//!   it. The zone × band boxes contain the disk–rectangle contact set,
//!   corners included;
//! - the car has two **fallback plans**: [`Plan::Stop`] (brake every step)
//!   and [`Plan::Clear`] (accelerate every step). An action is admitted when,
//!   applied now and followed by one plan, no future step can bring the car
//!   into conflict with any of the pedestrians: one common plan for all.
//!
//! Admission is inductive: if an action is admitted with plan `P`, the
//! first action of `P` is admitted at the next step (the plan's own tail is
//! checked already, and next step's boxes lie inside this step's boxes
//! advanced by one step), so a car that only ever takes admitted actions
//! never collides with pedestrians that stay within the bounds.
//! `docs/safety.md` has the full argument, phantoms included.
//!
//! Latency: with a command latency of `k` steps, each of the next `k`
//! steps may still apply any command issued in the last `k - 1` steps
//! (`held`, oldest first), the new action, or — from the second step on —
//! the plan's action; the car's position is then an interval too.
//!
//! Nothing here allocates; a check steps the car once per future step and
//! each pedestrian only until its conflict is settled.

use crate::visibility::shadow_edge;
use crate::{
    obs, Action, Curb, Motion, Observation, Occluder, PedestrianView, ScenarioConfig, SceneView,
};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::mem::MaybeUninit;

/// A fallback the car can always follow to stay clear.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Plan {
    /// Brake every step: stop before every conflict zone, or get through a
    /// zone while no pedestrian can be in the lane.
    Stop,
    /// Accelerate every step: clear the conflict zones before any
    /// pedestrian can enter the lane.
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

/// Most pedestrians (observed, remembered and phantom) one check holds.
pub const MAX_REACH: usize = 64;

/// Phantom segments per occluder: crossing lines beyond its far end, at
/// these offsets (m) past the first line a pedestrian of the phantoms'
/// smallest radius can cross on; the shadow edge at each segment's first
/// line stands for the whole segment (the edge only recedes from the lane
/// further on, and as the car approaches); the last segment reaches the
/// end of the car's path.
const PHANTOM_SEGMENTS: [f32; 7] = [0.0, 0.5, 1.5, 3.5, 7.5, 15.5, f32::INFINITY];

/// Where hidden pedestrians may be and how fast they may come out.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PhantomBounds {
    /// Top speed of a pedestrian stepping out from behind an occluder, m/s.
    pub speed: f32,
    /// Smallest pedestrian radius, m: the first line past an occluder's end
    /// a hidden pedestrian can cross on.
    pub min_radius: f32,
}

impl PhantomBounds {
    /// Euro NCAP's running adult (8 km/h) and a child's radius (0.2 m).
    pub const DEFAULT_SPEED_KMH: f32 = 8.0;
    pub const DEFAULT_MIN_RADIUS: f32 = 0.2;
}

impl Default for PhantomBounds {
    fn default() -> Self {
        Self {
            speed: Self::DEFAULT_SPEED_KMH / 3.6,
            min_radius: Self::DEFAULT_MIN_RADIUS,
        }
    }
}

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
    half_length: f32,
    half_width: f32,
    lane_center_y: f32,
    margin: f32,
    /// The SPEC pedestrian: its crossing and radius.
    crossing_x: f32,
    radius: f32,
    goal_y: f32,
    start_y: f32,
    ped_acceleration: f32,
    ped_deceleration: f32,
    ped_min_speed: f32,
    ped_max_speed: f32,
    along_min_speed: f32,
}

/// The car and the SPEC pedestrian as the envelope sees them.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnvelopeState {
    pub car_x: f32,
    pub car_speed: f32,
    pub ped_y: f32,
    pub ped_speed: f32,
}

/// An axis-aligned box in the road frame (x along the road, y across), m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoadBox {
    pub x_lo: f32,
    pub x_hi: f32,
    pub y_lo: f32,
    pub y_hi: f32,
}

/// The car: centre position and speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarPoint {
    pub x: f32,
    pub speed: f32,
}

/// Where a pedestrian's conflict with the car lies.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Geometry {
    /// On a crossing: the car's zone, the band and the curbs along its line,
    /// and `sign` mapping its line position to y (+1 from the near curb).
    Crossing {
        zone_lo: f32,
        zone_hi: f32,
        band_lo: f32,
        band_hi: f32,
        start: f32,
        goal: f32,
        sign: f32,
    },
    /// Walking in the lane along the road: `sign` maps its line position to
    /// x; the car body grown by `zone_half` must not overlap it.
    Along { sign: f32, zone_half: f32 },
}

/// Every state a pedestrian can be in, as a box along its line (see the
/// module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PedReach {
    pub lo: f32,
    pub hi: f32,
    pub v_lo: f32,
    pub v_hi: f32,
    geometry: Geometry,
}

impl PedReach {
    /// A box that is a single observed state.
    fn at(geometry: Geometry, q: f32, v: f32) -> Self {
        Self {
            lo: q,
            hi: q,
            v_lo: v,
            v_hi: v,
            geometry,
        }
    }

    /// The x range of the conflict (a crossing's zone; a walker's reach
    /// grown by the car's half length and its radius), m.
    pub fn zone(&self) -> (f32, f32) {
        match self.geometry {
            Geometry::Crossing {
                zone_lo, zone_hi, ..
            } => (zone_lo, zone_hi),
            Geometry::Along { sign, zone_half } => {
                let (a, b) = (sign * self.lo, sign * self.hi);
                (a.min(b) - zone_half, a.max(b) + zone_half)
            }
        }
    }

    /// True for a pedestrian crossing the road.
    pub fn is_crossing(&self) -> bool {
        matches!(self.geometry, Geometry::Crossing { .. })
    }
}

/// The pedestrians one check keeps clear of, in a fixed array whose
/// unused slots are left uninitialised: a check builds one per call, and
/// zeroing its ≈ 2.8 KB cost more than the whole check of a quiet street.
#[derive(Clone, Copy)]
pub struct ReachSet {
    items: [MaybeUninit<PedReach>; MAX_REACH],
    len: usize,
    phantoms: usize,
}

impl Default for ReachSet {
    fn default() -> Self {
        Self::new()
    }
}

impl fmt::Debug for ReachSet {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("ReachSet")
            .field("items", &self.as_slice())
            .field("phantoms", &self.phantoms)
            .finish()
    }
}

impl ReachSet {
    pub fn new() -> Self {
        Self {
            // SAFETY: an array of `MaybeUninit` needs no initialisation (the
            // idiom of `MaybeUninit`'s docs; `[MaybeUninit::uninit(); N]`
            // still compiles to a memset here).
            items: unsafe { MaybeUninit::uninit().assume_init() },
            len: 0,
            phantoms: 0,
        }
    }

    pub fn as_slice(&self) -> &[PedReach] {
        // SAFETY: `push` is the only writer; it initialises `items[len]`
        // before counting it, so `items[..len]` are initialised, and
        // `MaybeUninit<T>` has the layout of `T`.
        unsafe { std::slice::from_raw_parts(self.items.as_ptr().cast::<PedReach>(), self.len) }
    }

    /// The phantoms among them (added last).
    pub fn phantoms(&self) -> &[PedReach] {
        &self.as_slice()[self.len - self.phantoms..]
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Adds one; false when full.
    pub fn push(&mut self, p: PedReach) -> bool {
        if self.len == MAX_REACH {
            return false;
        }
        self.items[self.len].write(p);
        self.len += 1;
        true
    }

    /// Adds the seen pedestrians of `view` that can conflict; false when full.
    pub fn add_observed(&mut self, envelope: &Envelope, view: &SceneView) -> bool {
        view.pedestrians
            .iter()
            .filter_map(|p| envelope.observed(p))
            .all(|r| self.push(r))
    }

    /// Adds the phantoms of every occluder of `view` (when full, the rest
    /// are dropped: callers size the set so that it never is).
    pub fn add_phantoms(&mut self, envelope: &Envelope, view: &SceneView, bounds: &PhantomBounds) {
        let before = self.len;
        let car_x = envelope.car_point(view).x;
        for o in &view.occluders {
            envelope.phantoms_of(car_x, o, bounds, |p| self.push(p));
        }
        self.phantoms = self.len - before;
    }
}

#[derive(Debug, Clone, Copy)]
struct CarBox {
    x_lo: f32,
    x_hi: f32,
    v_lo: f32,
    v_hi: f32,
}

impl Envelope {
    /// The envelope of `cfg` with `margin` metres added around the zones and
    /// the band (absorbs float round-off of observed positions).
    pub fn new(cfg: &ScenarioConfig, margin: f32) -> Self {
        let (c, p) = (&cfg.car, &cfg.pedestrian);
        Self {
            dt: cfg.dt,
            destination_x: c.destination_x,
            car_acceleration: c.acceleration,
            car_braking: c.braking,
            car_min_speed: c.min_speed,
            car_max_speed: c.max_speed,
            half_length: 0.5 * c.length,
            half_width: 0.5 * c.width,
            lane_center_y: c.lane_center_y,
            margin,
            crossing_x: p.crossing_x,
            radius: p.radius,
            goal_y: p.goal_y,
            start_y: p.start_y,
            ped_acceleration: p.acceleration,
            ped_deceleration: p.deceleration,
            ped_min_speed: p.min_speed,
            ped_max_speed: p.max_speed,
            along_min_speed: p.along_min_speed,
        }
    }

    /// Car-centre positions of the conflict zone of a crossing at `x` by a
    /// pedestrian of `radius`, `[lo, hi]`.
    #[inline]
    pub fn zone_of(&self, x: f32, radius: f32) -> (f32, f32) {
        let zone_half = self.half_length + radius + self.margin;
        (x - zone_half, x + zone_half)
    }

    /// Pedestrian positions y of the lane band for a pedestrian of `radius`.
    #[inline]
    pub fn band_of(&self, radius: f32) -> (f32, f32) {
        let band_half = self.half_width + radius + self.margin;
        (
            self.lane_center_y - band_half,
            self.lane_center_y + band_half,
        )
    }

    /// The SPEC crossing's conflict zone, `[lo, hi]`.
    pub fn zone(&self) -> (f32, f32) {
        self.zone_of(self.crossing_x, self.radius)
    }

    /// The SPEC pedestrian's lane band, `[lo, hi]`.
    pub fn band(&self) -> (f32, f32) {
        self.band_of(self.radius)
    }

    /// Phantom and track speeds are checked against these.
    pub fn pedestrian_speed_range(&self) -> (f32, f32) {
        (self.ped_min_speed, self.ped_max_speed)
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

    /// A pedestrian crossing at `x` (`sign` +1 from the near curb, -1 from
    /// the far one), at `q` along its line with speed `v`.
    pub fn crossing(&self, x: f32, radius: f32, sign: f32, q: f32, v: f32) -> PedReach {
        PedReach::at(self.crossing_geometry(x, radius, sign), q, v)
    }

    /// A phantom: a pedestrian of any radius from `min_radius` to the
    /// scenario's that may stand anywhere on the crossing lines
    /// `x_lo..=x_hi` at `q` along them (the shadow edge nearest the lane),
    /// moving towards the lane at any speed up to `max_speed`. The lines
    /// start `min_radius` past an occluder, so a larger pedestrian's line
    /// lies further on by as much as its zone grows: the zone's near end is
    /// the smallest pedestrian's, its far end and the band the largest's.
    pub fn phantom(
        &self,
        x_lo: f32,
        x_hi: f32,
        min_radius: f32,
        sign: f32,
        q: f32,
        max_speed: f32,
    ) -> PedReach {
        let mut g = self.crossing_geometry(x_lo, self.radius, sign);
        if let Geometry::Crossing {
            zone_lo, zone_hi, ..
        } = &mut g
        {
            *zone_lo = self.zone_of(x_lo, min_radius.min(self.radius)).0;
            *zone_hi = self.zone_of(x_hi, self.radius).1;
        }
        PedReach {
            lo: q,
            hi: q,
            v_lo: self.ped_min_speed,
            v_hi: max_speed,
            geometry: g,
        }
    }

    fn crossing_geometry(&self, x: f32, radius: f32, sign: f32) -> Geometry {
        let (zone_lo, zone_hi) = self.zone_of(x, radius);
        let (b_lo, b_hi) = self.band_of(radius);
        let (band_lo, band_hi, start, goal) = if sign > 0.0 {
            (b_lo, b_hi, self.start_y, self.goal_y)
        } else {
            (-b_hi, -b_lo, -self.goal_y, -self.start_y)
        };
        Geometry::Crossing {
            zone_lo,
            zone_hi,
            band_lo,
            band_hi,
            start,
            goal,
            sign,
        }
    }

    /// A pedestrian walking along the road at lateral `y`, at `q = sign · x`
    /// with speed `v` along its direction; `None` when it walks beside the
    /// car's lane (it cannot conflict while it keeps its line).
    pub fn walker(&self, y: f32, radius: f32, sign: f32, q: f32, v: f32) -> Option<PedReach> {
        let (b_lo, b_hi) = self.band_of(radius);
        if !(y >= b_lo && y <= b_hi) {
            return None;
        }
        let zone_half = self.half_length + radius + self.margin;
        Some(PedReach::at(Geometry::Along { sign, zone_half }, q, v))
    }

    /// The car of a view: centre position and speed.
    #[inline]
    pub fn car_point(&self, view: &SceneView) -> CarPoint {
        CarPoint {
            x: self.destination_x - view.car.distance,
            speed: view.car.speed,
        }
    }

    /// A seen pedestrian as a single state (`None` for a walker beside the
    /// lane, who cannot conflict while it keeps its line).
    #[inline]
    pub fn observed(&self, p: &PedestrianView) -> Option<PedReach> {
        let sign = p.motion.sign();
        match p.motion {
            Motion::Crossing { from, .. } => {
                let goal = match from {
                    Curb::Near => self.goal_y,
                    Curb::Far => -self.start_y,
                };
                Some(self.crossing(
                    p.now.line,
                    p.radius,
                    sign,
                    goal - p.now.position,
                    p.now.speed,
                ))
            }
            Motion::Along { .. } => {
                self.walker(p.now.line, p.radius, sign, p.now.position, p.now.speed)
            }
        }
    }

    /// How far pedestrian `p` is from the lane band along its line, m (0
    /// when it can be in it now; a walker in the lane always is).
    #[inline]
    pub fn distance_to_band(&self, p: &PedReach) -> f32 {
        match p.geometry {
            Geometry::Crossing {
                band_lo, band_hi, ..
            } => (band_lo - p.hi).max(p.lo - band_hi).max(0.0),
            Geometry::Along { .. } => 0.0,
        }
    }

    /// True once pedestrian `p` can no longer conflict with the car: the car
    /// is past its zone for good, or a crossing pedestrian stands on its
    /// goal curb (where the scenario keeps it).
    #[inline]
    pub fn settled(&self, car: &CarPoint, p: &PedReach) -> bool {
        match p.geometry {
            Geometry::Crossing { zone_hi, goal, .. } => car.x > zone_hi || p.lo >= goal,
            Geometry::Along { sign, zone_half } => {
                let x_hi = if sign > 0.0 { p.hi } else { -p.lo };
                // A walker towards the car is behind it for good once passed;
                // one walking with traffic only when the car is faster.
                car.x > x_hi + zone_half && (sign < 0.0 || car.speed >= self.ped_max_speed)
            }
        }
    }

    /// True once no collision with the SPEC pedestrian is possible any more:
    /// the car is past the zone, or the pedestrian has reached the far curb.
    #[inline]
    pub fn conflict_over(&self, s: &EnvelopeState) -> bool {
        let (car, ped) = self.single(s);
        self.settled(&car, &ped)
    }

    fn single(&self, s: &EnvelopeState) -> (CarPoint, PedReach) {
        (
            CarPoint {
                x: s.car_x,
                speed: s.car_speed,
            },
            self.crossing(self.crossing_x, self.radius, 1.0, s.ped_y, s.ped_speed),
        )
    }

    /// The plan under which `action`, applied now (see the module docs for
    /// `held`), keeps the SPEC pedestrian clear; `None` when neither plan
    /// does. [`Plan::Stop`] is tried first.
    #[inline]
    pub fn admits(&self, s: &EnvelopeState, action: Action, held: &[Action]) -> Option<Plan> {
        let (car, ped) = self.single(s);
        self.admits_all(&car, &[ped], action, held)
    }

    /// The admitted action to take instead of a refused one (SPEC
    /// pedestrian): BRAKE when it keeps the stop plan, else ACCELERATE when
    /// it keeps the clear plan. `None` when no action is admitted.
    pub fn fallback(&self, s: &EnvelopeState, held: &[Action]) -> Option<(Action, Plan)> {
        let (car, ped) = self.single(s);
        self.fallback_all(&car, &[ped], held, None)
    }

    /// The plan under which `action`, applied now, keeps every pedestrian
    /// of `peds` clear at once; `None` when neither plan does. Pedestrians
    /// already [`settled`](Envelope::settled) are skipped; with none left
    /// any plan works and [`Plan::Stop`] is reported.
    #[inline]
    pub fn admits_all(
        &self,
        car: &CarPoint,
        peds: &[PedReach],
        action: Action,
        held: &[Action],
    ) -> Option<Plan> {
        let peds = &peds[..peds.len().min(MAX_REACH)];
        if peds.iter().all(|p| self.settled(car, p)) {
            return Some(Plan::Stop);
        }
        [Plan::Stop, Plan::Clear].into_iter().find(|&plan| {
            peds.iter()
                .all(|p| self.settled(car, p) || self.plan_is_safe(car, p, action, held, plan))
        })
    }

    /// [`fallback`](Envelope::fallback) for a whole scene. `refused`: an
    /// action [`admits_all`](Envelope::admits_all) has just refused in the
    /// same state (the proposal), not simulated again.
    pub fn fallback_all(
        &self,
        car: &CarPoint,
        peds: &[PedReach],
        held: &[Action],
        refused: Option<Action>,
    ) -> Option<(Action, Plan)> {
        [Action::Decelerate, Action::Accelerate]
            .into_iter()
            .filter(|&a| Some(a) != refused)
            .find_map(|a| self.admits_all(car, peds, a, held).map(|plan| (a, plan)))
    }

    /// The phantoms behind occluder `o` seen from the car at `car_x`: on
    /// the crossing lines beyond its far end that its shadow hides from the
    /// car's front, a pedestrian at the shadow's edge nearest the lane,
    /// walking towards the lane at up to `bounds.speed`. `push` takes each
    /// and returns false when it can take no more.
    pub fn phantoms_of(
        &self,
        car_x: f32,
        o: &Occluder,
        bounds: &PhantomBounds,
        mut push: impl FnMut(PedReach) -> bool,
    ) {
        let front = (car_x + self.half_length, self.lane_center_y);
        let first = o.x_max + bounds.min_radius;
        let last = self.destination_x + self.half_length + self.radius;
        let below = o.y_max <= self.lane_center_y;
        for w in PHANTOM_SEGMENTS.windows(2) {
            let (x_lo, x_hi) = (first + w[0], (first + w[1]).min(last));
            if x_lo > last {
                break;
            }
            let Some(edge) = shadow_edge(front, o, x_lo) else {
                break;
            };
            // A hidden pedestrian stands beyond the edge, on the strip
            // between the curbs; it walks towards the lane.
            let (sign, q) = if below {
                if edge < self.start_y {
                    break;
                }
                (1.0, edge)
            } else {
                if edge > self.goal_y {
                    break;
                }
                (-1.0, -edge)
            };
            if !push(self.phantom(x_lo, x_hi, bounds.min_radius, sign, q, bounds.speed)) {
                return;
            }
        }
    }

    /// Continuous braking from `x` at speed `v` bounds the discrete stop
    /// point from above (the speed drops before each move), m.
    #[inline]
    fn stop_bound(&self, x: f32, v: f32) -> f32 {
        x + v * v / (2.0 * self.car_braking)
    }

    /// Where the car's centre comes to rest at the latest if it brakes
    /// every step from now (the point the stop plan checks against the
    /// conflict zones), m.
    pub fn stopping_x(&self, car: &CarPoint) -> f32 {
        self.stop_bound(car.x, car.speed.max(0.0))
    }

    /// Where pedestrian `p` can be now, as a box in the road frame (m; for
    /// drawing it): a crossing's positions along its line (y) by its
    /// conflict zone's x range less the car's half length (its disk's x
    /// extent grown by the margin; a phantom's covers all its lines); a
    /// walker in the lane, its positions grown the same way (x) by the
    /// car's lane (y).
    pub fn footprint(&self, p: &PedReach) -> RoadBox {
        let (zone_lo, zone_hi) = p.zone();
        let (x_lo, x_hi) = (zone_lo + self.half_length, zone_hi - self.half_length);
        match p.geometry {
            Geometry::Crossing { sign, .. } => {
                let (a, b) = (sign * p.lo, sign * p.hi);
                RoadBox {
                    x_lo,
                    x_hi,
                    y_lo: a.min(b),
                    y_hi: a.max(b),
                }
            }
            Geometry::Along { .. } => RoadBox {
                x_lo,
                x_hi,
                y_lo: self.lane_center_y - self.half_width,
                y_hi: self.lane_center_y + self.half_width,
            },
        }
    }

    /// Advances a box by one step of every admissible motion (a track that
    /// is no longer seen).
    #[inline]
    pub fn advance(&self, p: &mut PedReach) {
        *p = self.step_ped(*p);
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

    /// True when `plan` keeps the car clear of pedestrian `ped`: steps the
    /// car and the pedestrian's box together until the car is past its zone
    /// for good, or (braking) will stop before it. Any step with the car in
    /// a conflict of a pedestrian that can be there fails the plan. The
    /// car's path does not depend on the pedestrians, nor one pedestrian's
    /// box on another's, so a plan keeps a whole scene clear when it keeps
    /// each of its pedestrians clear (one at a time: the car and one box
    /// stay in registers). The first `held.len() + 1` steps may apply any
    /// held command; after them only the plan's action, so that loop has a
    /// constant acceleration.
    fn plan_is_safe(
        &self,
        start: &CarPoint,
        ped: &PedReach,
        action: Action,
        held: &[Action],
        plan: Plan,
    ) -> bool {
        let mut car = CarBox {
            x_lo: start.x,
            x_hi: start.x,
            v_lo: start.speed,
            v_hi: start.speed,
        };
        let mut p = *ped;
        let committed = held.len();
        let braking_plan = plan == Plan::Stop && self.car_min_speed <= 0.0;
        for i in 0..=committed {
            let (a_lo, a_hi) = self.accel_range(i, action, held, plan);
            car = self.step_car(car, a_lo, a_hi);
            p = self.step_ped(p);
            if let Some(safe) = self.plan_verdict(&car, &p, braking_plan && i >= committed) {
                return safe;
            }
        }
        let a = self.car_accel(plan.action());
        for _ in committed + 1..MAX_PLAN_STEPS as usize {
            car = self.step_car(car, a, a);
            p = self.step_ped(p);
            if let Some(safe) = self.plan_verdict(&car, &p, braking_plan) {
                return safe;
            }
        }
        false
    }

    /// The verdict of a plan after one of its steps, `None` while it is
    /// still open. `braking_only`: the car can only brake from now on.
    #[inline(always)]
    fn plan_verdict(&self, car: &CarBox, p: &PedReach, braking_only: bool) -> Option<bool> {
        if self.in_conflict(car, p) {
            return Some(false);
        }
        let stop_x = self.stop_bound(car.x_hi, car.v_hi);
        let (zone_lo, zone_hi) = p.zone();
        let closed = match p.geometry {
            Geometry::Crossing { .. } => car.x_lo > zone_hi || (braking_only && stop_x < zone_lo),
            Geometry::Along { sign, .. } => {
                (car.x_lo > zone_hi && (sign < 0.0 || car.v_lo >= self.ped_max_speed))
                    || (braking_only && sign > 0.0 && stop_x < zone_lo)
            }
        };
        if closed {
            return Some(true);
        }
        if braking_only && car.v_hi <= self.car_min_speed {
            // Stopped at or in a zone: a pedestrian can always get to the
            // band eventually.
            return Some(false);
        }
        None
    }

    /// Can the car (box) be in conflict with pedestrian `p` at this step?
    #[inline]
    fn in_conflict(&self, car: &CarBox, p: &PedReach) -> bool {
        match p.geometry {
            Geometry::Crossing {
                zone_lo,
                zone_hi,
                band_lo,
                band_hi,
                ..
            } => {
                let car_in_zone = car.x_hi >= zone_lo && car.x_lo <= zone_hi;
                let ped_in_band = p.lo <= band_hi && p.hi >= band_lo;
                car_in_zone && ped_in_band
            }
            Geometry::Along { .. } => {
                let (lo, hi) = p.zone();
                car.x_hi >= lo && car.x_lo <= hi
            }
        }
    }

    #[inline]
    fn step_car(&self, c: CarBox, a_lo: f32, a_hi: f32) -> CarBox {
        let dt = self.dt;
        let v_lo = clamp(c.v_lo + a_lo * dt, self.car_min_speed, self.car_max_speed);
        let v_hi = clamp(c.v_hi + a_hi * dt, self.car_min_speed, self.car_max_speed);
        CarBox {
            x_lo: c.x_lo + v_lo * dt,
            x_hi: c.x_hi + v_hi * dt,
            v_lo,
            v_hi,
        }
    }

    /// One step of every admissible pedestrian motion from the box `p`.
    #[inline]
    fn step_ped(&self, p: PedReach) -> PedReach {
        let dt = self.dt;
        let min_speed = match p.geometry {
            Geometry::Crossing { .. } => self.ped_min_speed,
            Geometry::Along { .. } => self.along_min_speed,
        };
        let mut v_lo = clamp(
            p.v_lo - self.ped_deceleration * dt,
            min_speed,
            self.ped_max_speed,
        );
        let mut v_hi = clamp(
            p.v_hi + self.ped_acceleration * dt,
            min_speed,
            self.ped_max_speed,
        );
        let mut lo = p.lo + v_lo * dt;
        let mut hi = p.hi + v_hi * dt;
        if let Geometry::Crossing { start, goal, .. } = p.geometry {
            // Curbs: a pedestrian reaching either one stands there at speed 0.
            if lo <= start {
                lo = start;
                v_lo = v_lo.min(0.0);
                v_hi = v_hi.max(0.0);
                if hi <= start {
                    hi = start;
                    (v_lo, v_hi) = (0.0, 0.0);
                }
            }
            if hi >= goal {
                hi = goal;
                v_lo = v_lo.min(0.0);
                v_hi = v_hi.max(0.0);
                // Everyone has arrived: the box is the far curb, not an
                // inverted interval past it.
                if lo >= goal {
                    lo = goal;
                    (v_lo, v_hi) = (0.0, 0.0);
                }
            }
        }
        PedReach {
            lo,
            hi,
            v_lo,
            v_hi,
            geometry: p.geometry,
        }
    }
}

/// `x.clamp(lo, hi)` without its `lo <= hi` assertion (the envelope's
/// bounds are validated once, by the scenario): the same value for every
/// `x`, NaN included, in the plan loop's innermost steps.
#[inline(always)]
fn clamp(x: f32, lo: f32, hi: f32) -> f32 {
    let x = if x < lo { lo } else { x };
    if x > hi {
        hi
    } else {
        x
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The set hands back exactly what was pushed, in order, refuses the
    /// `MAX_REACH + 1`-th and counts the phantoms added last: its unused
    /// slots are never initialised, so `as_slice` must never reach them.
    #[test]
    fn reach_set_returns_what_was_pushed_and_refuses_when_full() {
        let env = Envelope::new(&ScenarioConfig::default(), 0.05);
        let mut set = ReachSet::new();
        assert!(set.is_empty() && set.as_slice().is_empty());
        let item = |i: usize| env.crossing(30.0, 0.3, 1.0, i as f32 * 0.01, 1.0);
        for i in 0..MAX_REACH {
            assert!(set.push(item(i)), "slot {i}");
        }
        assert!(!set.push(item(MAX_REACH)), "a full set takes no more");
        assert_eq!(set.len(), MAX_REACH);
        let lows: Vec<f32> = set.as_slice().iter().map(|p| p.lo).collect();
        let want: Vec<f32> = (0..MAX_REACH).map(|i| item(i).lo).collect();
        assert_eq!(lows, want);
        assert!(set.phantoms().is_empty());
    }

    #[test]
    fn footprints_map_line_positions_to_the_road_frame() {
        let cfg = ScenarioConfig::default();
        let e = Envelope::new(&cfg, 0.05);
        // From the near curb, 1 m short of the road centre: y = -1.
        let near = e.crossing(30.0, 0.3, 1.0, -1.0, 1.0);
        let b = e.footprint(&near);
        assert_eq!((b.y_lo, b.y_hi), (-1.0, -1.0));
        assert!(
            (b.x_lo - 29.65).abs() < 1e-5 && (b.x_hi - 30.35).abs() < 1e-5,
            "{b:?}"
        );
        // From the far curb, q = -y: at q = 2 the pedestrian is at y = -2.
        let mut far = e.crossing(40.0, 0.3, -1.0, 2.0, 1.0);
        e.advance(&mut far);
        let b = e.footprint(&far);
        assert!(far.lo < far.hi && b.y_hi < -2.0, "{far:?} {b:?}");
        assert!((b.y_lo + far.hi).abs() < 1e-6 && (b.y_hi + far.lo).abs() < 1e-6);
        // A walker in the lane spans the car's lane.
        let w = e.walker(-1.75, 0.3, 1.0, 44.0, 1.4).unwrap();
        let b = e.footprint(&w);
        assert_eq!((b.y_lo, b.y_hi), (-1.75 - 0.9, -1.75 + 0.9));
        assert!(
            (b.x_lo - 43.65).abs() < 1e-5 && (b.x_hi - 44.35).abs() < 1e-5,
            "{b:?}"
        );
    }

    #[test]
    fn stopping_point_is_the_continuous_braking_distance() {
        let e = Envelope::new(&ScenarioConfig::default(), 0.05);
        let car = CarPoint {
            x: 10.0,
            speed: 10.0,
        };
        // 10 m/s at 5 m/s²: 10 m.
        assert!((e.stopping_x(&car) - 20.0).abs() < 1e-5);
        assert_eq!(e.stopping_x(&CarPoint { x: 3.0, speed: 0.0 }), 3.0);
    }
}
