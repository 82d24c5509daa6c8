//! What the car's side knows of a scene at one step: the car, the
//! pedestrians it sees (each with its state one step earlier when it saw it
//! then too) and the occluders. The decision core, the shield and the
//! belief work on a [`SceneView`]; it is built either from a stream of
//! [`SceneSnapshot`]s (the simulator's or a vehicle's object list, by a
//! [`SceneTracker`]) or from one 12-value observation (the paper's single
//! pedestrian).
//!
//! Positions are kept in the observation's form (the car's distance to its
//! destination, a crossing pedestrian's distance to its goal curb) so that
//! the single-pedestrian path and the scene path compute with the same
//! floats. Nothing here allocates once the vectors have grown.

use crate::scene::{Curb, Motion, Occluder};
use crate::{obs, Observation, ScenarioConfig};

/// The car as the decision side sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CarView {
    /// Distance to the destination, m (`d_c`).
    pub distance: f32,
    pub speed: f32,
    /// Code of the action last applied (-1, 0, +1), as observed.
    pub action: f32,
}

/// One pedestrian's state along its line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PedestrianSample {
    /// The fixed coordinate of its line as observed (x crossing, y along).
    pub line: f32,
    /// Crossing: distance to its goal curb along its line (`d_p`); walker:
    /// position along its direction (`sign · x`).
    pub position: f32,
    /// Speed along its line, m/s.
    pub speed: f32,
    /// Code of its last action, as observed.
    pub action: f32,
}

/// One seen pedestrian.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PedestrianView {
    /// Stable identity across steps (the simulator's pedestrian index, a
    /// perception track id).
    pub track: u32,
    /// Its line and direction.
    pub motion: Motion,
    pub radius: f32,
    pub now: PedestrianSample,
    /// One step earlier, when it was seen then too.
    pub previous: Option<PedestrianSample>,
}

/// The decision side's picture of one step.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneView {
    pub car: CarView,
    /// One step earlier (`None` at the first step).
    pub car_previous: Option<CarView>,
    pub pedestrians: Vec<PedestrianView>,
    pub occluders: Vec<Occluder>,
}

impl Default for CarView {
    fn default() -> Self {
        Self {
            distance: 0.0,
            speed: 0.0,
            action: 0.0,
        }
    }
}

/// Curbs of a crossing pedestrian along its own line: `(start, goal)`.
#[inline]
pub fn crossing_curbs(cfg: &ScenarioConfig, from: Curb) -> (f32, f32) {
    let p = &cfg.pedestrian;
    match from {
        Curb::Near => (p.start_y, p.goal_y),
        Curb::Far => (-p.goal_y, -p.start_y),
    }
}

impl SceneView {
    /// An empty view with room for a full scene, so that filling it
    /// allocates nothing.
    pub fn with_capacity() -> Self {
        Self {
            pedestrians: Vec::with_capacity(crate::MAX_PEDESTRIANS),
            occluders: Vec::with_capacity(crate::MAX_OCCLUDERS),
            ..Self::default()
        }
    }

    /// [`set_from_observation`](SceneView::set_from_observation) into a new view.
    pub fn from_observation(cfg: &ScenarioConfig, o: &Observation) -> Self {
        let mut v = Self::default();
        v.set_from_observation(cfg, o);
        v
    }

    /// The view of one 12-value observation: the SPEC's pedestrian (track
    /// 0, crossing from the near curb at `pedestrian.crossing_x`), with the
    /// t-1 half as the previous state unless both halves are equal (the
    /// first observation of an episode).
    pub fn set_from_observation(&mut self, cfg: &ScenarioConfig, o: &Observation) {
        let half = |base: usize| {
            (
                CarView {
                    distance: o[base + obs::CAR_DISTANCE],
                    speed: o[base + obs::CAR_SPEED],
                    action: o[base + obs::CAR_ACTION],
                },
                PedestrianSample {
                    line: cfg.pedestrian.crossing_x,
                    position: o[base + obs::PED_DISTANCE],
                    speed: o[base + obs::PED_SPEED],
                    action: o[base + obs::PED_ACTION],
                },
            )
        };
        let (car, ped) = half(0);
        let history = o[..obs::PREVIOUS] != o[obs::PREVIOUS..];
        let (car_prev, ped_prev) = half(obs::PREVIOUS);
        self.car = car;
        self.car_previous = history.then_some(car_prev);
        self.occluders.clear();
        self.pedestrians.clear();
        self.pedestrians.push(PedestrianView {
            track: 0,
            motion: Motion::Crossing {
                x: cfg.pedestrian.crossing_x,
                from: Curb::Near,
            },
            radius: cfg.pedestrian.radius,
            now: ped,
            previous: history.then_some(ped_prev),
        });
    }

    /// Pedestrian `i`'s 12 values as the paper's networks and pedestrian
    /// models take them (see [`crate::scene::pedestrian_observation`]); a
    /// missing previous state repeats the current one.
    pub fn observation(&self, cfg: &ScenarioConfig, i: usize) -> Observation {
        let p = &self.pedestrians[i];
        let a = six(cfg, &p.motion, &self.car, &p.now);
        let b = match (self.car_previous, p.previous) {
            (Some(c), Some(s)) => six(cfg, &p.motion, &c, &s),
            (Some(c), None) => six(cfg, &p.motion, &c, &p.now),
            (None, _) => a,
        };
        [
            a[0], a[1], a[2], a[3], a[4], a[5], b[0], b[1], b[2], b[3], b[4], b[5],
        ]
    }

    /// The 12 values of an empty road: a pedestrian standing on the far
    /// curb at the SPEC crossing (what a network proposes with nobody to
    /// watch).
    pub fn empty_road_observation(&self) -> Observation {
        let car = |c: &CarView| [c.distance, 0.0, c.speed, 0.0, c.action, 0.0];
        let a = car(&self.car);
        let b = self.car_previous.as_ref().map_or(a, car);
        [
            a[0], a[1], a[2], a[3], a[4], a[5], b[0], b[1], b[2], b[3], b[4], b[5],
        ]
    }
}

/// `[d_c, d_p, v_c, v_p, a_c, a_p]` of one pedestrian.
#[inline]
pub(crate) fn six(
    cfg: &ScenarioConfig,
    motion: &Motion,
    car: &CarView,
    s: &PedestrianSample,
) -> [f32; 6] {
    let (x, y) = match *motion {
        Motion::Crossing { from, .. } => {
            let (_, goal) = crossing_curbs(cfg, from);
            let q = goal - s.position;
            (s.line, motion.sign() * q)
        }
        Motion::Along { .. } => (motion.sign() * s.position, s.line),
    };
    let d_p = match *motion {
        // The SPEC's frame: the distance as given, not re-derived from y.
        Motion::Crossing {
            from: Curb::Near, ..
        } => s.position,
        _ => cfg.pedestrian.goal_y - canonical_lateral(cfg, motion, y),
    };
    [
        canonical_car_distance(cfg, car.distance, x),
        d_p,
        car.speed,
        s.speed,
        car.action,
        s.action,
    ]
}

/// A pedestrian's lateral position in the frame of one crossing from the
/// near curb: a pedestrian from the far curb is mirrored about the car's
/// lane centre (its distance to the lane is kept, clamped to the curbs), a
/// walker stays at its y.
#[inline]
pub fn canonical_lateral(cfg: &ScenarioConfig, motion: &Motion, y: f32) -> f32 {
    match motion {
        Motion::Crossing {
            from: Curb::Far, ..
        } => (2.0 * cfg.car.lane_center_y - y).clamp(cfg.pedestrian.start_y, cfg.pedestrian.goal_y),
        _ => y,
    }
}

/// The car's distance `d_c` with the crossing moved from `x` to
/// `pedestrian.crossing_x`, clamped to the range an observation has:
/// exactly `d_c` for the SPEC's crossing.
#[inline]
pub fn canonical_car_distance(cfg: &ScenarioConfig, d_c: f32, x: f32) -> f32 {
    let c = &cfg.car;
    if x == cfg.pedestrian.crossing_x {
        return d_c;
    }
    (d_c + (x - cfg.pedestrian.crossing_x))
        .clamp(-c.max_speed * cfg.dt, c.destination_x - c.start_x)
}

/// One pedestrian of a [`SceneSnapshot`]: what a sensor reports.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SnapshotPedestrian {
    pub track: u32,
    pub motion: Motion,
    pub radius: f32,
    /// World position, m.
    pub x: f32,
    pub y: f32,
    /// Speed along its line, m/s.
    pub speed: f32,
    /// Code of its last action.
    pub action: f32,
    /// Seen from the car's front (hidden ones are reported by the simulator
    /// for display and evaluation only; the decision side ignores them).
    pub observed: bool,
}

/// One step of a scene as a sensor reports it (the `Scene` message's content).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SceneSnapshot {
    pub episode: u32,
    pub step: u32,
    /// The car's centre along the road, m.
    pub car_x: f32,
    pub car_speed: f32,
    pub car_action: f32,
    pub pedestrians: Vec<SnapshotPedestrian>,
    pub occluders: Vec<Occluder>,
}

/// Turns a stream of snapshots into views: a seen pedestrian's previous
/// state is its state in the previous snapshot, when that snapshot is of
/// the step before and saw it too.
#[derive(Debug, Clone, Default)]
pub struct SceneTracker {
    last: Option<(u32, u32)>,
    view: SceneView,
    previous: Vec<PedestrianView>,
}

impl SceneTracker {
    pub fn new() -> Self {
        Self::default()
    }

    /// Forgets the history (episode start).
    pub fn reset(&mut self) {
        self.last = None;
        self.previous.clear();
    }

    /// The view of `snapshot`, with history from the previous one.
    pub fn update(&mut self, cfg: &ScenarioConfig, snapshot: &SceneSnapshot) -> &SceneView {
        let consecutive = self
            .last
            .is_some_and(|(e, s)| e == snapshot.episode && s.checked_add(1) == Some(snapshot.step));
        std::mem::swap(&mut self.previous, &mut self.view.pedestrians);
        let car_previous = consecutive.then_some(self.view.car);
        self.view.car = CarView {
            distance: cfg.car.destination_x - snapshot.car_x,
            speed: snapshot.car_speed,
            action: snapshot.car_action,
        };
        self.view.car_previous = car_previous;
        self.view.pedestrians.clear();
        for p in snapshot.pedestrians.iter().filter(|p| p.observed) {
            let now = sample(cfg, p);
            let previous = if consecutive {
                self.previous
                    .iter()
                    .find(|q| q.track == p.track)
                    .map(|q| q.now)
            } else {
                None
            };
            self.view.pedestrians.push(PedestrianView {
                track: p.track,
                motion: p.motion,
                radius: p.radius,
                now,
                previous,
            });
        }
        self.view.occluders.clear();
        self.view.occluders.extend_from_slice(&snapshot.occluders);
        self.last = Some((snapshot.episode, snapshot.step));
        &self.view
    }

    pub fn view(&self) -> &SceneView {
        &self.view
    }
}

/// A snapshot pedestrian's state in view form.
#[inline]
fn sample(cfg: &ScenarioConfig, p: &SnapshotPedestrian) -> PedestrianSample {
    match p.motion {
        Motion::Crossing { from, .. } => {
            let (_, goal) = crossing_curbs(cfg, from);
            PedestrianSample {
                line: p.x,
                position: goal - p.motion.sign() * p.y,
                speed: p.speed,
                action: p.action,
            }
        }
        Motion::Along { .. } => PedestrianSample {
            line: p.y,
            position: p.motion.sign() * p.x,
            speed: p.speed,
            action: p.action,
        },
    }
}
