//! The scene and the policy's decision as a `visualization_msgs/MarkerArray`
//! for RViz and Foxglove (published on `markers` by the policy node), pure:
//! a scene message, the shield's reach, the beliefs and the command in, the
//! markers out. In the scene's frame (`road`: x along the road, y across,
//! z up, metres). Namespaces (each can be toggled in RViz):
//!
//! - `road`: curbs, the car's lane edges and the destination (LINE_LIST);
//! - `ego`: the car body (CUBE) coloured by the command (green ACCELERATE,
//!   yellow CRUISE, red BRAKE); `command`: its text above the car (action,
//!   the policy's proposal when overridden, the override reason);
//! - `stop_point`: where the car's centre stops at the latest braking from
//!   now (LINE_STRIP across the lane);
//! - `pedestrians`: one CYLINDER per track (id = track id), coloured by its
//!   most likely type (grey without a belief; translucent when hidden from
//!   the car); `beliefs`: its text (track, type, probability);
//! - `occluders`: the parked vehicles (CUBE);
//! - `conflict_zones` and `reach`: per seen or remembered pedestrian the x
//!   range where the car would conflict with it (flat CUBE over the lane)
//!   and the box it can be in now (LINE_STRIP); `phantom_zones` and
//!   `phantoms`: the same for the pedestrians the shield assumes behind
//!   the occluders.
//!
//! The first marker is a DELETEALL, so a marker of an earlier array that is
//! not repeated (a track gone) disappears.

use lkmrl_agent::Shield;
use lkmrl_msgs::builtin_interfaces::Duration as RosDuration;
use lkmrl_msgs::geometry_msgs::{Point, Pose, Quaternion, Vector3};
use lkmrl_msgs::std_msgs::ColorRGBA;
use lkmrl_msgs::visualization_msgs::{Marker, MarkerArray};
use lkmrl_msgs::{ControlCommand, Scene as SceneMsg};
use lkmrl_sim::{Action, CarPoint, ReachSet, RoadBox};
use std::fmt::Write as _;

/// Height of the car body and of a pedestrian drawn, m.
const CAR_HEIGHT: f64 = 1.5;
const PEDESTRIAN_HEIGHT: f64 = 1.8;

/// A pedestrian type's colour (hypothesis name), as `lkmrl-bag render` draws it.
pub fn type_color(hypothesis: &str) -> ColorRGBA {
    let (r, g, b) = match hypothesis {
        "level0_type1" => (31, 119, 180),
        "level0_type2" => (44, 160, 44),
        "level0_type3" => (23, 190, 207),
        "level1" => (214, 39, 40),
        _ => (140, 86, 75),
    };
    rgb(r, g, b, 1.0)
}

fn rgb(r: u8, g: u8, b: u8, a: f32) -> ColorRGBA {
    ColorRGBA {
        r: f32::from(r) / 255.0,
        g: f32::from(g) / 255.0,
        b: f32::from(b) / 255.0,
        a,
    }
}

/// A command's colour.
pub fn action_color(action: Option<Action>) -> ColorRGBA {
    match action {
        Some(Action::Accelerate) => rgb(0, 150, 60, 0.9),
        Some(Action::Cruise) => rgb(220, 170, 0, 0.9),
        Some(Action::Decelerate) => rgb(200, 0, 0, 0.9),
        None => rgb(160, 160, 160, 0.9),
    }
}

/// What the shield keeps clear of this step: its envelope's geometry and
/// the set its check used (see [`Shield::reach`]).
pub struct ShieldPicture<'a> {
    pub shield: &'a Shield,
    pub reach: &'a ReachSet,
}

/// A track's belief for the markers: most likely type and its probability.
pub struct TrackLabel<'a> {
    pub most_likely: &'a str,
    pub probability: f32,
}

/// Fills `out` with the markers of `scene` (see the module docs): `belief`
/// gives a track's belief, `command` is the one answering the scene.
pub fn scene_markers<'b>(
    scene: &SceneMsg,
    shield: Option<&ShieldPicture<'_>>,
    belief: impl Fn(u32) -> Option<TrackLabel<'b>>,
    command: Option<&ControlCommand>,
    out: &mut MarkerArray,
) {
    out.markers.clear();
    let mut text = String::new();
    let base = |ns: &str, id: i32, ty: i32| Marker {
        header: scene.header.clone(),
        ns: ns.to_string(),
        id,
        r#type: ty,
        action: Marker::ADD,
        pose: pose(0.0, 0.0, 0.0),
        scale: Vector3 {
            x: 1.0,
            y: 1.0,
            z: 1.0,
        },
        lifetime: RosDuration { sec: 0, nanosec: 0 },
        ..Marker::default()
    };
    out.markers.push(Marker {
        action: Marker::DELETEALL,
        ..base("", 0, Marker::CUBE)
    });
    let (x0, x1) = (
        f64::from(scene.car_x.min(0.0)) - 10.0,
        f64::from(scene.destination_x) + 10.0,
    );
    let lane_lo = f64::from(scene.lane_center_y - 0.5 * scene.car_width);
    let lane_hi = f64::from(scene.lane_center_y + 0.5 * scene.car_width);
    let mut road = base("road", 0, Marker::LINE_LIST);
    road.scale.x = 0.08;
    road.color = rgb(230, 230, 230, 1.0);
    for y in [scene.near_curb_y, scene.far_curb_y] {
        road.points.push(point(x0, f64::from(y), 0.0));
        road.points.push(point(x1, f64::from(y), 0.0));
    }
    for y in [lane_lo, lane_hi] {
        road.points.push(point(x0, y, 0.0));
        road.points.push(point(x1, y, 0.0));
    }
    let dx = f64::from(scene.destination_x);
    road.points
        .push(point(dx, f64::from(scene.near_curb_y), 0.0));
    road.points
        .push(point(dx, f64::from(scene.far_curb_y), 0.0));
    out.markers.push(road);

    // The car, coloured by the command.
    let action = command.and_then(|c| Action::from_code(c.action));
    let car_x = f64::from(scene.car_x);
    let lane_y = f64::from(scene.lane_center_y);
    out.markers.push(Marker {
        pose: pose(car_x, lane_y, 0.5 * CAR_HEIGHT),
        scale: Vector3 {
            x: f64::from(scene.car_length),
            y: f64::from(scene.car_width),
            z: CAR_HEIGHT,
        },
        color: action_color(action),
        ..base("ego", 0, Marker::CUBE)
    });
    if let Some(c) = command {
        let name = |code: i8| Action::from_code(code).map_or("?", |a| a.car_command_name());
        let _ = write!(text, "{} {:.1} m/s", name(c.action), scene.car_speed);
        if c.safety_override {
            let _ = write!(text, " (policy: {})", name(c.proposed_action));
        }
        if !c.override_reason.is_empty() {
            let _ = write!(text, "\n{}", c.override_reason);
        }
        out.markers.push(text_marker(
            base("command", 0, Marker::TEXT_VIEW_FACING),
            car_x,
            lane_y,
            CAR_HEIGHT + 1.2,
            0.6,
            action_color(action),
            &text,
        ));
    }

    for (i, o) in scene.occluders.iter().enumerate() {
        out.markers.push(Marker {
            pose: pose(
                f64::from(0.5 * (o.x_min + o.x_max)),
                f64::from(0.5 * (o.y_min + o.y_max)),
                0.5 * CAR_HEIGHT,
            ),
            scale: Vector3 {
                x: f64::from(o.x_max - o.x_min),
                y: f64::from(o.y_max - o.y_min),
                z: CAR_HEIGHT,
            },
            color: rgb(70, 70, 80, 0.9),
            ..base("occluders", i as i32, Marker::CUBE)
        });
    }

    for p in &scene.pedestrians {
        let label = belief(p.track_id);
        let mut color = label
            .as_ref()
            .map_or(rgb(160, 160, 160, 1.0), |l| type_color(l.most_likely));
        if !p.observed {
            color.a = 0.35;
        }
        let (x, y) = (f64::from(p.x), f64::from(p.y));
        let d = f64::from(2.0 * p.radius);
        out.markers.push(Marker {
            pose: pose(x, y, 0.5 * PEDESTRIAN_HEIGHT),
            scale: Vector3 {
                x: d,
                y: d,
                z: PEDESTRIAN_HEIGHT,
            },
            color: color.clone(),
            ..base("pedestrians", p.track_id as i32, Marker::CYLINDER)
        });
        text.clear();
        let _ = write!(text, "#{}", p.track_id);
        match &label {
            Some(l) => {
                let _ = write!(text, " {} {:.2}", l.most_likely, l.probability);
            }
            None => text.push_str(" no belief"),
        }
        if !p.observed {
            text.push_str(" (hidden)");
        }
        out.markers.push(text_marker(
            base("beliefs", p.track_id as i32, Marker::TEXT_VIEW_FACING),
            x,
            y,
            PEDESTRIAN_HEIGHT + 0.6,
            0.45,
            color,
            &text,
        ));
    }

    let Some(s) = shield else {
        return;
    };
    let envelope = s.shield.envelope();
    let stop_x = f64::from(envelope.stopping_x(&CarPoint {
        x: scene.car_x,
        speed: scene.car_speed,
    }));
    let mut stop = base("stop_point", 0, Marker::LINE_STRIP);
    stop.scale.x = 0.12;
    stop.color = rgb(200, 0, 0, 1.0);
    stop.points.push(point(stop_x, lane_lo, 0.05));
    stop.points.push(point(stop_x, lane_hi, 0.05));
    out.markers.push(stop);
    let first_phantom = s.reach.len() - s.reach.phantoms().len();
    for (i, r) in s.reach.as_slice().iter().enumerate() {
        let phantom = i >= first_phantom;
        let (zone_ns, box_ns, color) = if phantom {
            ("phantom_zones", "phantoms", rgb(150, 60, 200, 0.25))
        } else {
            ("conflict_zones", "reach", rgb(255, 140, 0, 0.25))
        };
        let (z_lo, z_hi) = r.zone();
        out.markers.push(Marker {
            pose: pose(
                f64::from(0.5 * (z_lo + z_hi)),
                0.5 * (lane_lo + lane_hi),
                0.01,
            ),
            scale: Vector3 {
                x: f64::from(z_hi - z_lo),
                y: lane_hi - lane_lo,
                z: 0.02,
            },
            color: color.clone(),
            ..base(zone_ns, i as i32, Marker::CUBE)
        });
        let RoadBox {
            x_lo,
            x_hi,
            y_lo,
            y_hi,
        } = envelope.footprint(r);
        let mut outline = base(box_ns, i as i32, Marker::LINE_STRIP);
        outline.scale.x = 0.08;
        outline.color = ColorRGBA { a: 1.0, ..color };
        for (x, y) in [
            (x_lo, y_lo),
            (x_hi, y_lo),
            (x_hi, y_hi),
            (x_lo, y_hi),
            (x_lo, y_lo),
        ] {
            outline.points.push(point(f64::from(x), f64::from(y), 0.05));
        }
        out.markers.push(outline);
    }
}

fn text_marker(
    m: Marker,
    x: f64,
    y: f64,
    z: f64,
    height: f64,
    color: ColorRGBA,
    text: &str,
) -> Marker {
    Marker {
        pose: pose(x, y, z),
        scale: Vector3 {
            x: 0.0,
            y: 0.0,
            z: height,
        },
        color: ColorRGBA { a: 1.0, ..color },
        text: text.to_string(),
        ..m
    }
}

fn point(x: f64, y: f64, z: f64) -> Point {
    Point { x, y, z }
}

fn pose(x: f64, y: f64, z: f64) -> Pose {
    Pose {
        position: point(x, y, z),
        orientation: Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene_msg::{read_scene, scene_msg};
    use lkmrl_agent::ShieldConfig;
    use lkmrl_msgs::Header;
    use lkmrl_sim::{ScenarioConfig, Scene, SceneSnapshot, SceneTracker};

    fn street() -> ScenarioConfig {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/scenes/street.yaml");
        ScenarioConfig::from_file(std::path::Path::new(path)).unwrap()
    }

    /// The street scene at its first step, the shield's reach of it, and
    /// its markers with a shield override of ACCELERATE.
    fn street_markers(with_shield: bool) -> (SceneMsg, MarkerArray) {
        let cfg = street();
        let mut scene = Scene::new(&cfg);
        scene.reset(3);
        let mut snap = SceneSnapshot::default();
        scene.snapshot_into(0, &mut snap);
        let msg = scene_msg(
            &snap,
            &cfg,
            Header::new(lkmrl_msgs::Time::default(), "road"),
        );
        let mut read = SceneSnapshot::default();
        read_scene(&msg, &cfg, &mut read).unwrap();
        let mut tracker = SceneTracker::new();
        let view = tracker.update(&cfg, &read).clone();
        let mut shield = Shield::new(&cfg, ShieldConfig::default()).unwrap();
        shield.filter(0, &view, Action::Decelerate);
        let mut reach = ReachSet::new();
        shield.reach(&view, &mut reach).unwrap();
        let cmd = ControlCommand {
            action: ControlCommand::BRAKE,
            proposed_action: ControlCommand::ACCELERATE,
            safety_override: true,
            override_reason: "shield: ACCELERATE would leave no way to stop".into(),
            ..ControlCommand::default()
        };
        let picture = ShieldPicture {
            shield: &shield,
            reach: &reach,
        };
        let mut out = MarkerArray::default();
        scene_markers(
            &msg,
            with_shield.then_some(&picture),
            |track| {
                (track == 0).then_some(TrackLabel {
                    most_likely: "level1",
                    probability: 0.75,
                })
            },
            Some(&cmd),
            &mut out,
        );
        (msg, out)
    }

    fn of<'a>(a: &'a MarkerArray, ns: &str) -> Vec<&'a Marker> {
        a.markers.iter().filter(|m| m.ns == ns).collect()
    }

    #[test]
    fn street_scene_markers() {
        let (scene, a) = street_markers(true);
        assert_eq!(a.markers[0].action, Marker::DELETEALL);
        assert!(a.markers.iter().all(|m| m.header.frame_id == "road"));
        let ego = of(&a, "ego");
        assert_eq!(ego.len(), 1);
        assert_eq!(ego[0].pose.position.x, f64::from(scene.car_x));
        assert_eq!(ego[0].color, action_color(Some(Action::Decelerate)));
        let cmd = of(&a, "command");
        assert_eq!(
            cmd[0].text,
            format!(
                "BRAKE {:.1} m/s (policy: ACCELERATE)\nshield: ACCELERATE would leave no way to stop",
                scene.car_speed
            )
        );
        // Three pedestrians, one of them hidden behind the van at the start.
        let peds = of(&a, "pedestrians");
        assert_eq!(peds.len(), 3);
        assert_eq!(scene.pedestrians.iter().filter(|p| !p.observed).count(), 1);
        for (m, p) in peds.iter().zip(&scene.pedestrians) {
            assert_eq!(m.id, p.track_id as i32);
            assert_eq!(
                (m.pose.position.x, m.pose.position.y),
                (f64::from(p.x), f64::from(p.y))
            );
            assert_eq!(m.color.a, if p.observed { 1.0 } else { 0.35 });
        }
        assert_eq!(peds[0].color, type_color("level1"));
        let texts: Vec<&str> = of(&a, "beliefs").iter().map(|m| m.text.as_str()).collect();
        assert_eq!(texts[0], "#0 level1 0.75");
        assert_eq!(texts[1], "#1 no belief (hidden)");
        assert_eq!(texts[2], "#2 no belief");
        assert_eq!(of(&a, "occluders").len(), 1);
        // The shield's picture: a stop point, and per member of its set a
        // zone and a box; the van hides phantoms.
        assert_eq!(of(&a, "stop_point").len(), 1);
        let zones = of(&a, "conflict_zones").len();
        let phantoms = of(&a, "phantoms").len();
        assert_eq!(zones, of(&a, "reach").len());
        assert_eq!(phantoms, of(&a, "phantom_zones").len());
        assert!(phantoms > 0 && zones > 0, "{zones} {phantoms}");
        // The two seen pedestrians that can conflict (the walker in the
        // lane and the far-side crosser); the hidden one is not in the set.
        assert_eq!(zones, 2);
        let road = of(&a, "road");
        assert_eq!(road[0].points.len(), 10);
    }

    #[test]
    fn without_the_shield_no_reach_is_drawn() {
        let (_, a) = street_markers(false);
        for ns in [
            "stop_point",
            "conflict_zones",
            "reach",
            "phantoms",
            "phantom_zones",
        ] {
            assert!(of(&a, ns).is_empty(), "{ns}");
        }
        assert_eq!(of(&a, "pedestrians").len(), 3);
    }
}
