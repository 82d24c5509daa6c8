//! The `Scene` message and the sim crate's [`SceneSnapshot`]: what the
//! simulator publishes from a snapshot, and what a reader (the inference
//! and policy nodes, bag playback) accepts — every field checked before
//! anything decides on it, the first problem named ([`SceneFault`]).
//!
//! Motion codes: `CROSSING_FROM_NEAR` / `_FAR` carry the crossing line x in
//! `line` (and `x` equals it), `ALONG_WITH_TRAFFIC` / `_AGAINST_TRAFFIC`
//! the walking line y (and `y` equals it). A walker's start x is not part
//! of the message (nothing on the car's side reads it): the reader puts the
//! walker's current x there.

use lkmrl_agent::{SceneFault, SceneProblem};
use lkmrl_msgs::{
    Header, Occluder as OccluderMsg, Scene as SceneMsg, ScenePedestrian as PedestrianMsg,
};
use lkmrl_sim::{
    Curb, Direction, Motion, Occluder, ScenarioConfig, SceneSnapshot, SnapshotPedestrian,
    MAX_OCCLUDERS, MAX_REACH,
};

/// Most pedestrians a reader accepts in one scene: what the shield can
/// hold (beyond it the shield brakes anyway, as an assumption violation).
pub const MAX_SCENE_PEDESTRIANS: usize = MAX_REACH;
/// Most occluders a reader accepts: the scene model's bound, for which the
/// shield's phantoms are sized.
pub const MAX_SCENE_OCCLUDERS: usize = MAX_OCCLUDERS;
/// How far a road constant, or a pedestrian's position from its own line,
/// may differ before the scene is refused, m (float round-off of a
/// publisher that computes them).
pub const SCENE_TOLERANCE_M: f32 = 1e-3;

/// `|d| <= SCENE_TOLERANCE_M`; false for NaN (a NaN field is refused).
fn within_tolerance(d: f32) -> bool {
    d.abs() <= SCENE_TOLERANCE_M
}

/// The motion code of a [`Motion`].
pub fn motion_code(motion: &Motion) -> u8 {
    match motion {
        Motion::Crossing {
            from: Curb::Near, ..
        } => PedestrianMsg::CROSSING_FROM_NEAR,
        Motion::Crossing {
            from: Curb::Far, ..
        } => PedestrianMsg::CROSSING_FROM_FAR,
        Motion::Along {
            direction: Direction::WithTraffic,
            ..
        } => PedestrianMsg::ALONG_WITH_TRAFFIC,
        Motion::Along {
            direction: Direction::AgainstTraffic,
            ..
        } => PedestrianMsg::ALONG_AGAINST_TRAFFIC,
    }
}

/// The message of a snapshot of `cfg`'s scene (every pedestrian, with its
/// `observed` flag; the road constants from `cfg`).
pub fn scene_msg(snapshot: &SceneSnapshot, cfg: &ScenarioConfig, header: Header) -> SceneMsg {
    SceneMsg {
        header,
        episode_id: snapshot.episode,
        step: snapshot.step,
        car_x: snapshot.car_x,
        car_speed: snapshot.car_speed,
        car_action: snapshot.car_action as i8,
        destination_x: cfg.car.destination_x,
        lane_center_y: cfg.car.lane_center_y,
        car_length: cfg.car.length,
        car_width: cfg.car.width,
        near_curb_y: cfg.pedestrian.start_y,
        far_curb_y: cfg.pedestrian.goal_y,
        pedestrians: snapshot.pedestrians.iter().map(pedestrian_msg).collect(),
        occluders: snapshot
            .occluders
            .iter()
            .map(|o| OccluderMsg {
                x_min: o.x_min,
                x_max: o.x_max,
                y_min: o.y_min,
                y_max: o.y_max,
            })
            .collect(),
    }
}

fn pedestrian_msg(p: &SnapshotPedestrian) -> PedestrianMsg {
    let along_line = p.motion.sign() * p.speed;
    let (vx, vy) = if p.motion.is_crossing() {
        (0.0, along_line)
    } else {
        (along_line, 0.0)
    };
    PedestrianMsg {
        track_id: p.track,
        motion: motion_code(&p.motion),
        line: p.motion.line(),
        radius: p.radius,
        x: p.x,
        y: p.y,
        speed: p.speed,
        vx,
        vy,
        action: p.action as i8,
        observed: p.observed,
    }
}

fn fault(
    field: &'static str,
    index: Option<usize>,
    value: f64,
    problem: SceneProblem,
) -> SceneFault {
    SceneFault {
        field,
        index,
        value,
        problem,
    }
}

fn finite(field: &'static str, index: Option<usize>, v: f32) -> Result<(), SceneFault> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(fault(field, index, v as f64, SceneProblem::NonFinite))
    }
}

fn action_code(field: &'static str, index: Option<usize>, code: i8) -> Result<f32, SceneFault> {
    if (-1..=1).contains(&code) {
        Ok(code as f32)
    } else {
        Err(fault(field, index, code as f64, SceneProblem::UnknownCode))
    }
}

/// Reads a scene message of `cfg`'s road into `out` (its vectors reused):
/// refuses non-finite numbers, unknown motion or action codes, a
/// non-positive radius, a pedestrian off its own line, road constants
/// other than `cfg`'s and more entries than the shield holds.
pub fn read_scene(
    msg: &SceneMsg,
    cfg: &ScenarioConfig,
    out: &mut SceneSnapshot,
) -> Result<(), SceneFault> {
    for (field, got, expected) in [
        ("destination_x", msg.destination_x, cfg.car.destination_x),
        ("lane_center_y", msg.lane_center_y, cfg.car.lane_center_y),
        ("car_length", msg.car_length, cfg.car.length),
        ("car_width", msg.car_width, cfg.car.width),
        ("near_curb_y", msg.near_curb_y, cfg.pedestrian.start_y),
        ("far_curb_y", msg.far_curb_y, cfg.pedestrian.goal_y),
    ] {
        if !within_tolerance(got - expected) {
            return Err(fault(
                field,
                None,
                got as f64,
                SceneProblem::Differs { expected },
            ));
        }
    }
    finite("car_x", None, msg.car_x)?;
    finite("car_speed", None, msg.car_speed)?;
    let car_action = action_code("car_action", None, msg.car_action)?;
    if msg.pedestrians.len() > MAX_SCENE_PEDESTRIANS {
        return Err(fault(
            "pedestrians",
            None,
            msg.pedestrians.len() as f64,
            SceneProblem::TooMany {
                max: MAX_SCENE_PEDESTRIANS,
            },
        ));
    }
    if msg.occluders.len() > MAX_SCENE_OCCLUDERS {
        return Err(fault(
            "occluders",
            None,
            msg.occluders.len() as f64,
            SceneProblem::TooMany {
                max: MAX_SCENE_OCCLUDERS,
            },
        ));
    }
    out.episode = msg.episode_id;
    out.step = msg.step;
    out.car_x = msg.car_x;
    out.car_speed = msg.car_speed;
    out.car_action = car_action;
    out.pedestrians.clear();
    for (i, p) in msg.pedestrians.iter().enumerate() {
        out.pedestrians.push(read_pedestrian(i, p)?);
    }
    out.occluders.clear();
    for (j, o) in msg.occluders.iter().enumerate() {
        let at = Some(j);
        finite("occluders[].x_min", at, o.x_min)?;
        finite("occluders[].x_max", at, o.x_max)?;
        finite("occluders[].y_min", at, o.y_min)?;
        finite("occluders[].y_max", at, o.y_max)?;
        if o.x_max <= o.x_min {
            return Err(fault(
                "occluders[].x_max",
                at,
                o.x_max as f64,
                SceneProblem::NotAbove { bound: o.x_min },
            ));
        }
        if o.y_max <= o.y_min {
            return Err(fault(
                "occluders[].y_max",
                at,
                o.y_max as f64,
                SceneProblem::NotAbove { bound: o.y_min },
            ));
        }
        out.occluders.push(Occluder {
            x_min: o.x_min,
            x_max: o.x_max,
            y_min: o.y_min,
            y_max: o.y_max,
        });
    }
    Ok(())
}

fn read_pedestrian(i: usize, p: &PedestrianMsg) -> Result<SnapshotPedestrian, SceneFault> {
    let at = Some(i);
    for (field, v) in [
        ("pedestrians[].line", p.line),
        ("pedestrians[].radius", p.radius),
        ("pedestrians[].x", p.x),
        ("pedestrians[].y", p.y),
        ("pedestrians[].speed", p.speed),
        ("pedestrians[].vx", p.vx),
        ("pedestrians[].vy", p.vy),
    ] {
        finite(field, at, v)?;
    }
    if p.radius <= 0.0 {
        return Err(fault(
            "pedestrians[].radius",
            at,
            p.radius as f64,
            SceneProblem::NotAbove { bound: 0.0 },
        ));
    }
    let crossing = |from| Motion::Crossing { x: p.line, from };
    let along = |direction| Motion::Along {
        x: p.x,
        y: p.line,
        direction,
    };
    let motion = match p.motion {
        PedestrianMsg::CROSSING_FROM_NEAR => crossing(Curb::Near),
        PedestrianMsg::CROSSING_FROM_FAR => crossing(Curb::Far),
        PedestrianMsg::ALONG_WITH_TRAFFIC => along(Direction::WithTraffic),
        PedestrianMsg::ALONG_AGAINST_TRAFFIC => along(Direction::AgainstTraffic),
        code => {
            return Err(fault(
                "pedestrians[].motion",
                at,
                code as f64,
                SceneProblem::UnknownCode,
            ))
        }
    };
    let (field, on_line) = if motion.is_crossing() {
        ("pedestrians[].x", p.x)
    } else {
        ("pedestrians[].y", p.y)
    };
    if !within_tolerance(on_line - p.line) {
        return Err(fault(
            field,
            at,
            on_line as f64,
            SceneProblem::Differs { expected: p.line },
        ));
    }
    Ok(SnapshotPedestrian {
        track: p.track_id,
        motion,
        radius: p.radius,
        x: p.x,
        y: p.y,
        speed: p.speed,
        action: action_code("pedestrians[].action", at, p.action)?,
        observed: p.observed,
    })
}
