//! The vehicle bridge's core without DDS: projection onto the path, class
//! filtering, occluders, frame refusal, fallback and recovery, commands.

use lkmrl_msgs::autoware_perception_msgs::{
    ObjectClassification, PredictedObject, PredictedObjects,
};
use lkmrl_msgs::geometry_msgs::{PoseStamped, Quaternion};
use lkmrl_msgs::nav_msgs::{Odometry, Path};
use lkmrl_msgs::vision_msgs::{Detection3D, Detection3DArray, ObjectHypothesisWithPose};
use lkmrl_msgs::{ControlCommand, Header, Scene, ScenePedestrian, Time};
use lkmrl_nodes::bridge_core::{BridgeCore, BridgeEvent, BridgeParams, Fallback, Refusal};
use lkmrl_nodes::params::Validate;
use lkmrl_nodes::scene_msg::read_scene;
use lkmrl_sim::{ScenarioConfig, SceneSnapshot};
use std::time::Duration;

const MS: Duration = Duration::from_millis(1);

fn header(t: f64, frame: &str) -> Header {
    Header::new(Time::from_secs_f64(t), frame)
}

fn quaternion(yaw: f64) -> Quaternion {
    Quaternion {
        x: 0.0,
        y: 0.0,
        z: (yaw / 2.0).sin(),
        w: (yaw / 2.0).cos(),
    }
}

fn odometry(t: f64, x: f64, y: f64, yaw: f64, speed: f64) -> Odometry {
    let mut o = Odometry {
        header: header(t, "map"),
        child_frame_id: "base_link".into(),
        ..Odometry::default()
    };
    o.pose.pose.position.x = x;
    o.pose.pose.position.y = y;
    o.pose.pose.orientation = quaternion(yaw);
    o.twist.twist.linear.x = speed;
    o
}

/// An Autoware object of `label` at (x, y) heading `yaw`, moving `speed`
/// forwards (its own frame), `size` (length, width).
fn object(
    id: u8,
    label: u8,
    x: f64,
    y: f64,
    yaw: f64,
    speed: f64,
    size: (f64, f64),
) -> PredictedObject {
    let mut o = PredictedObject::default();
    o.object_id.uuid = [id; 16];
    o.existence_probability = 1.0;
    o.classification = vec![
        ObjectClassification {
            label: ObjectClassification::UNKNOWN,
            probability: 0.1,
        },
        ObjectClassification {
            label,
            probability: 0.9,
        },
    ];
    let k = &mut o.kinematics;
    k.initial_pose_with_covariance.pose.position.x = x;
    k.initial_pose_with_covariance.pose.position.y = y;
    k.initial_pose_with_covariance.pose.orientation = quaternion(yaw);
    k.initial_twist_with_covariance.twist.linear.x = speed;
    o.shape.dimensions.x = size.0;
    o.shape.dimensions.y = size.1;
    o
}

fn objects(t: f64, list: Vec<PredictedObject>) -> PredictedObjects {
    PredictedObjects {
        header: header(t, "map"),
        objects: list,
    }
}

/// The path runs north (+y of map) from (100, 200): road x = map y - 200,
/// road y = lane_center_y + (100 - map x).
fn north_params() -> BridgeParams {
    let mut p = BridgeParams::default();
    p.path.start_x = 100.0;
    p.path.start_y = 200.0;
    p.path.heading_rad = std::f64::consts::FRAC_PI_2;
    p
}

fn core(p: BridgeParams) -> BridgeCore {
    p.validate().unwrap();
    BridgeCore::new(p, ScenarioConfig::default())
}

const PEDESTRIAN: u8 = ObjectClassification::PEDESTRIAN;
const CAR: u8 = ObjectClassification::CAR;
const NORTH: f64 = std::f64::consts::FRAC_PI_2;
const WEST: f64 = std::f64::consts::PI;

/// The one scene an odometry at `t` yields (after objects at `t`).
fn step(b: &mut BridgeCore, t: f64, now: Duration, list: Vec<PredictedObject>) -> Scene {
    b.on_predicted_objects(&objects(t, list), now).unwrap();
    b.on_odometry(&odometry(t, 100.0, 210.0, NORTH, 8.0), now)
        .unwrap()
        .expect("a scene is due")
}

#[test]
fn pedestrians_and_the_car_are_projected_onto_the_path() {
    let mut b = core(north_params());
    // 1 m right of the path (map x 101 = road y -2.75), 30 m ahead,
    // walking west (its heading) at 1.2 m/s: across the road, to the left.
    let scene = step(
        &mut b,
        1.0,
        MS,
        vec![object(1, PEDESTRIAN, 101.0, 240.0, WEST, 1.2, (0.5, 0.5))],
    );
    let cfg = ScenarioConfig::default();
    assert!((scene.car_x - 10.0).abs() < 1e-4, "{}", scene.car_x);
    assert_eq!(scene.car_speed, 8.0);
    assert_eq!((scene.episode_id, scene.step), (0, 0));
    assert_eq!(scene.header.frame_id, "road");
    assert_eq!(scene.destination_x, cfg.car.destination_x);
    let [p] = scene.pedestrians.as_slice() else {
        panic!("{:?}", scene.pedestrians)
    };
    assert!(
        (p.x - 40.0).abs() < 1e-4 && (p.y - (-2.75)).abs() < 1e-4,
        "{p:?}"
    );
    assert_eq!(p.motion, ScenePedestrian::CROSSING_FROM_NEAR);
    assert_eq!(p.line, p.x);
    assert!((p.speed - 1.2).abs() < 1e-4 && (p.vy - 1.2).abs() < 1e-4 && p.vx.abs() < 1e-4);
    assert_eq!(p.radius, 0.25);
    assert!(p.observed);
    // The suite's own scene reader accepts it.
    let mut snapshot = SceneSnapshot::default();
    read_scene(&scene, &cfg, &mut snapshot).unwrap();
    assert_eq!(snapshot.pedestrians.len(), 1);
}

#[test]
fn classes_filter_and_standing_vehicles_beside_the_path_occlude() {
    let mut b = core(north_params());
    let scene = step(
        &mut b,
        1.0,
        MS,
        vec![
            object(1, PEDESTRIAN, 95.0, 230.0, 0.0, 0.0, (0.6, 0.6)),
            // Parked 3.5 m right of the path, along it: an occluder.
            object(2, CAR, 103.5, 225.0, NORTH, 0.0, (4.0, 1.8)),
            // Parked in our lane 40 m ahead: not beside the path.
            object(3, CAR, 100.0, 250.0, NORTH, 0.0, (4.0, 1.8)),
            // Moving beside the path.
            object(4, CAR, 103.5, 260.0, NORTH, 6.0, (4.0, 1.8)),
            object(
                5,
                ObjectClassification::BICYCLE,
                96.0,
                230.0,
                0.0,
                0.0,
                (1.8, 0.6),
            ),
            object(
                6,
                ObjectClassification::UNKNOWN,
                96.0,
                231.0,
                0.0,
                0.0,
                (1.0, 1.0),
            ),
            // A pedestrian 200 m ahead: out of range.
            object(7, PEDESTRIAN, 100.0, 400.0, 0.0, 0.0, (0.6, 0.6)),
        ],
    );
    assert_eq!(scene.pedestrians.len(), 1);
    // Standing, on the far side (road y = -1.75 + 5 = 3.25): from the far curb.
    let p = &scene.pedestrians[0];
    assert_eq!(p.motion, ScenePedestrian::CROSSING_FROM_FAR);
    assert!((p.radius - 0.3).abs() < 1e-6);
    let [o] = scene.occluders.as_slice() else {
        panic!("{:?}", scene.occluders)
    };
    let near = |a: f32, b: f32| (a - b).abs() < 1e-3;
    assert!(near(o.x_min, 23.0) && near(o.x_max, 27.0), "{o:?}");
    assert!(near(o.y_min, -6.15) && near(o.y_max, -4.35), "{o:?}");
    let c = b.counts();
    assert_eq!(
        (c.dropped_class, c.dropped_vehicles, c.dropped_out_of_range),
        (2, 2, 1)
    );
    assert_eq!((c.pedestrians, c.occluders), (1, 1));
}

#[test]
fn inputs_in_another_frame_are_refused_and_counted() {
    let mut b = core(north_params());
    let mut odom = odometry(1.0, 100.0, 210.0, NORTH, 8.0);
    odom.header.frame_id = "odom".into();
    let e = b.on_odometry(&odom, MS).unwrap_err();
    assert!(
        matches!(&e, Refusal::Frame { got, .. } if got == "odom"),
        "{e}"
    );
    assert!(e.to_string().contains("expected `map`"));
    let mut o = objects(1.0, vec![]);
    o.header.frame_id = "base_link".into();
    assert!(b.on_predicted_objects(&o, MS).is_err());
    assert_eq!(b.counts().refused_frame, 2);
    assert_eq!((b.counts().odometry, b.counts().objects), (0, 0));
    // Nothing usable: the bridge brakes on its own.
    let cmd = b.tick(MS).unwrap();
    assert!(cmd.fallback && cmd.acceleration < 0.0 && cmd.velocity == 0.0);
    assert_eq!(b.fallback(), Some(&Fallback::Missing("odometry")));
}

/// Runs a healthy exchange: scene at `t`, the policy answers `action`.
fn answer(
    b: &mut BridgeCore,
    scene: &Scene,
    action: i8,
    now: Duration,
) -> Option<lkmrl_nodes::bridge_core::VehicleCommand> {
    let cmd = ControlCommand {
        episode_id: scene.episode_id,
        step: scene.step,
        action,
        ..ControlCommand::default()
    };
    b.on_command(&cmd, now)
}

#[test]
fn policy_commands_become_vehicle_commands() {
    let mut b = core(north_params());
    let cfg = ScenarioConfig::default();
    let scene = step(&mut b, 1.0, MS, vec![]);
    let accel = answer(&mut b, &scene, ControlCommand::ACCELERATE, 2 * MS).unwrap();
    assert!(!accel.fallback);
    assert!((accel.velocity - (8.0 + cfg.car.acceleration * cfg.dt)).abs() < 1e-5);
    let control = accel.to_control(Time::from_secs_f64(1.0));
    assert_eq!(control.longitudinal.acceleration, cfg.car.acceleration);
    assert!(control.longitudinal.is_defined_acceleration);
    assert_eq!(control.lateral.steering_tire_angle, 0.0);
    let scene = step(&mut b, 1.05, 50 * MS, vec![]);
    // The car's last action is reported in the next scene.
    assert_eq!(scene.car_action, ControlCommand::ACCELERATE);
    let brake = answer(&mut b, &scene, ControlCommand::BRAKE, 51 * MS).unwrap();
    assert_eq!(brake.acceleration, -cfg.car.braking);
    assert!((brake.velocity - (8.0 - cfg.car.braking * cfg.dt)).abs() < 1e-5);
    let ack = brake.to_ackermann(Header::new(Time::from_secs_f64(1.05), "base_link"));
    assert_eq!(ack.drive.acceleration, cfg.car.braking);
    assert_eq!(ack.drive.speed, brake.velocity);
    assert_eq!(b.tick(52 * MS), None);
    // A command of a step not published yet, or of another episode: ignored.
    let mut future = scene.clone();
    future.step += 5;
    assert_eq!(
        answer(&mut b, &future, ControlCommand::ACCELERATE, 53 * MS),
        None
    );
    assert_eq!(b.counts().late_commands, 1);
    assert_eq!(b.counts().commands, 2);
}

#[test]
fn stale_odometry_brakes_and_fresh_data_recovers() {
    let mut b = core(north_params());
    let scene = step(&mut b, 1.0, MS, vec![]);
    assert!(answer(&mut b, &scene, ControlCommand::CRUISE, 2 * MS).is_some());
    // Objects keep coming, odometry stops.
    b.on_predicted_objects(&objects(1.2, vec![]), 200 * MS)
        .unwrap();
    b.on_predicted_objects(&objects(1.3, vec![]), 300 * MS)
        .unwrap();
    let cmd = b.tick(300 * MS).expect("fallback brake");
    assert!(cmd.fallback);
    assert!(
        matches!(b.fallback(), Some(Fallback::Stale { input: "odometry", age_ms }) if *age_ms > 200.0),
        "{:?}",
        b.fallback()
    );
    let events: Vec<_> = b.drain_events().collect();
    assert!(matches!(
        events.as_slice(),
        [BridgeEvent::FallbackStarted(Fallback::Stale { .. })]
    ));
    // Fresh odometry: a scene again, and the policy's answer recovers.
    let scene = b
        .on_odometry(&odometry(1.3, 100.0, 212.0, NORTH, 7.0), 301 * MS)
        .unwrap()
        .unwrap();
    assert_eq!(scene.car_action, ControlCommand::BRAKE);
    assert!(answer(&mut b, &scene, ControlCommand::CRUISE, 302 * MS).is_some());
    assert_eq!(b.fallback(), None);
    assert_eq!(
        b.drain_events().collect::<Vec<_>>(),
        vec![BridgeEvent::Recovered]
    );
    assert_eq!(b.counts().fallbacks, 1);
}

#[test]
fn a_silent_policy_gets_the_fallback() {
    let mut b = core(north_params());
    step(&mut b, 1.0, MS, vec![]);
    assert_eq!(b.tick(100 * MS), None);
    // Fresh inputs, scenes published, no answer to any.
    step(&mut b, 1.15, 150 * MS, vec![]);
    let cmd = b.tick(250 * MS).expect("no answer for 249 ms");
    assert!(cmd.fallback);
    assert!(matches!(
        b.fallback(),
        Some(Fallback::PolicySilent { step: 0, .. })
    ));
    // The scenes keep coming; an answer brings the policy back.
    let next = step(&mut b, 1.25, 251 * MS, vec![]);
    assert_eq!(next.step, 2);
    assert!(answer(&mut b, &next, ControlCommand::CRUISE, 252 * MS).is_some());
    assert_eq!(b.fallback(), None);
}

#[test]
fn non_finite_input_brakes_until_a_valid_message() {
    let mut b = core(north_params());
    let scene = step(&mut b, 1.0, MS, vec![]);
    answer(&mut b, &scene, ControlCommand::CRUISE, 2 * MS).unwrap();
    let mut bad = odometry(1.05, 100.0, 210.4, NORTH, f64::NAN);
    assert!(matches!(
        b.on_odometry(&bad, 50 * MS),
        Err(Refusal::NonFinite {
            input: "odometry",
            ..
        })
    ));
    assert!(b.tick(51 * MS).unwrap().fallback);
    assert!(b
        .fallback()
        .unwrap()
        .to_string()
        .contains("twist.twist.linear.x"));
    bad.twist.twist.linear.x = 8.0;
    let scene = b.on_odometry(&bad, 52 * MS).unwrap().unwrap();
    assert!(answer(&mut b, &scene, ControlCommand::CRUISE, 53 * MS).is_some());
    // NaN in one object refuses the whole list.
    let mut o = object(1, PEDESTRIAN, 101.0, 240.0, 0.0, 0.0, (0.5, 0.5));
    o.kinematics.initial_pose_with_covariance.pose.position.y = f64::INFINITY;
    assert!(b
        .on_predicted_objects(&objects(1.1, vec![o]), 100 * MS)
        .is_err());
    assert!(matches!(b.tick(101 * MS).unwrap(), c if c.fallback));
    assert_eq!(b.counts().refused_non_finite, 2);
}

#[test]
fn a_time_jump_back_starts_a_new_episode_after_fresh_objects() {
    let mut b = core(north_params());
    let scene = step(&mut b, 10.0, MS, vec![]);
    answer(&mut b, &scene, ControlCommand::CRUISE, 2 * MS).unwrap();
    // A replayed bag starts over: odometry at t = 1 s.
    let r = b
        .on_odometry(&odometry(1.0, 100.0, 200.0, NORTH, 5.0), 50 * MS)
        .unwrap();
    assert!(r.is_none(), "no scene from objects of before the jump");
    assert!(matches!(
        b.drain_events().next(),
        Some(BridgeEvent::TimeJump { episode: 1, .. })
    ));
    assert!(b.tick(51 * MS).unwrap().fallback);
    assert_eq!(b.fallback(), Some(&Fallback::Missing("objects")));
    // Fresh objects after that odometry: its scene comes with them.
    let scene = b
        .on_predicted_objects(&objects(1.0, vec![]), 60 * MS)
        .unwrap()
        .expect("the odometry's scene, once objects are in");
    assert_eq!((scene.episode_id, scene.step), (1, 0));
    assert_eq!(scene.header.stamp, Time::from_secs_f64(1.0));
    assert!(answer(&mut b, &scene, ControlCommand::CRUISE, 61 * MS).is_some());
    // A jump forward beyond max_time_jump_s also drops the objects.
    b.on_odometry(&odometry(5.0, 100.0, 200.0, NORTH, 5.0), 70 * MS)
        .unwrap();
    assert!(b.tick(71 * MS).unwrap().fallback);
    assert_eq!(b.counts().time_jumps, 2);
    assert_eq!(b.position().0, 1, "forward jumps keep the episode");
}

#[test]
fn detections_get_velocities_from_successive_positions() {
    let mut p = north_params();
    p.objects_type = "vision".into();
    let mut b = core(p);
    let detections = |t: f64, x: f64| {
        let mut d = Detection3D {
            header: header(t, "map"),
            id: "ped-7".into(),
            ..Detection3D::default()
        };
        let mut h = ObjectHypothesisWithPose::default();
        h.hypothesis.class_id = "person".into();
        h.hypothesis.score = 0.8;
        d.results = vec![h];
        d.bbox.center.position.x = x;
        d.bbox.center.position.y = 240.0;
        d.bbox.size.x = 0.5;
        d.bbox.size.y = 0.5;
        Detection3DArray {
            header: header(t, "map"),
            detections: vec![d],
        }
    };
    assert_eq!(b.on_detections(&detections(1.0, 102.0), MS).unwrap(), None);
    let first = b
        .on_odometry(&odometry(1.0, 100.0, 210.0, NORTH, 8.0), MS)
        .unwrap()
        .unwrap();
    assert_eq!(
        first.pedestrians[0].speed, 0.0,
        "no velocity at first sight"
    );
    // 0.1 m west in 0.05 s: 2 m/s to the left of the path.
    b.on_detections(&detections(1.05, 101.9), 50 * MS).unwrap();
    let second = b
        .on_odometry(&odometry(1.05, 100.0, 210.4, NORTH, 8.0), 50 * MS)
        .unwrap()
        .unwrap();
    let p = &second.pedestrians[0];
    assert_eq!(p.motion, ScenePedestrian::CROSSING_FROM_NEAR);
    assert!((p.speed - 2.0).abs() < 1e-3, "{p:?}");
    assert_eq!(p.action, 1, "0 -> 2 m/s in 0.05 s is an acceleration");
    assert_eq!(p.track_id, second.pedestrians[0].track_id);
    // A detection in another frame refuses the array.
    let mut d = detections(1.1, 101.8);
    d.detections[0].header.frame_id = "camera".into();
    assert!(matches!(
        b.on_detections(&d, 100 * MS),
        Err(Refusal::Frame { .. })
    ));
}

#[test]
fn a_straight_path_message_is_taken_and_a_bent_one_refused() {
    let mut b = core(BridgeParams::default());
    let pose = |x: f64, y: f64| {
        let mut p = PoseStamped::default();
        p.pose.position.x = x;
        p.pose.position.y = y;
        p
    };
    let path = |poses| Path {
        header: header(0.0, "map"),
        poses,
    };
    // Due north from (100, 200), as north_params.
    b.on_path(&path(vec![
        pose(100.0, 200.0),
        pose(100.1, 230.0),
        pose(100.0, 260.0),
    ]))
    .unwrap();
    let scene = step(&mut b, 1.0, MS, vec![]);
    assert!((scene.car_x - 10.0).abs() < 1e-4);
    let e = b
        .on_path(&path(vec![
            pose(0.0, 0.0),
            pose(10.0, 5.0),
            pose(20.0, 0.0),
        ]))
        .unwrap_err();
    assert!(e.to_string().contains("only straight paths"), "{e}");
    assert!(b.on_path(&path(vec![])).is_err());
    assert_eq!((b.counts().paths, b.counts().refused_paths), (1, 2));
}

#[test]
fn bad_parameters_are_refused_with_their_name() {
    let p = BridgeParams {
        objects_type: "carla".into(),
        ..BridgeParams::default()
    };
    assert!(p.validate().unwrap_err().contains("objects_type"));
    let p = BridgeParams {
        max_input_age_ms: 0.0,
        ..BridgeParams::default()
    };
    assert!(p.validate().unwrap_err().contains("max_input_age_ms"));
}

#[test]
fn one_pedestrian_on_the_scenario_crossing_also_gives_the_observation() {
    let mut b = core(BridgeParams::default());
    // Path along +x from the origin: road x = map x, road y = -1.75 + map y.
    b.on_predicted_objects(&objects(1.0, vec![ped_at(-3.25)]), MS)
        .unwrap();
    let s0 = b
        .on_odometry(&odometry(1.0, 10.0, 0.0, 0.0, 8.0), MS)
        .unwrap()
        .unwrap();
    let o0 = b.observation_for(&s0).expect("the paper's case");
    let near = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4);
    // d_c = 60 - 10, d_p = 5 - (-5), v_c, v_p, a_c (CRUISE before any command), a_p.
    assert!(
        near(&o0.values()[..6], &[50.0, 10.0, 8.0, 1.2, 0.0, 0.0]),
        "{:?}",
        o0.values()
    );
    assert_eq!(
        o0.values()[..6],
        o0.values()[6..],
        "step 0 repeats t at t-1"
    );
    assert_eq!(
        (o0.episode_id, o0.step, &o0.header),
        (s0.episode_id, s0.step, &s0.header)
    );
    b.on_predicted_objects(&objects(1.05, vec![ped_at(-3.19)]), 50 * MS)
        .unwrap();
    let s1 = b
        .on_odometry(&odometry(1.05, 10.4, 0.0, 0.0, 8.0), 50 * MS)
        .unwrap()
        .unwrap();
    let o1 = b.observation_for(&s1).unwrap();
    assert_eq!(
        o1.values()[6..],
        o0.values()[..6],
        "t-1 is the previous step"
    );
    assert!((o1.values()[1] - 9.94).abs() < 1e-4);
    // Not the case the message can describe: another radius (a policy
    // deciding on the observation would take the scenario's), another
    // crossing line, or an occluder.
    let mut child = s1.clone();
    child.pedestrians[0].radius = 0.25;
    assert_eq!(b.observation_for(&child), None);
    let mut other = s1.clone();
    other.pedestrians[0].x = 40.0;
    other.pedestrians[0].line = 40.0;
    assert_eq!(b.observation_for(&other), None);
    let mut occluded = s1.clone();
    occluded.occluders.push(lkmrl_msgs::Occluder {
        x_min: 20.0,
        x_max: 25.0,
        y_min: -6.0,
        y_max: -4.0,
    });
    assert_eq!(b.observation_for(&occluded), None);
    // After a gap the history restarts.
    let o = b.observation_for(&s1).unwrap();
    assert_eq!(o.values()[..6], o.values()[6..]);
}

#[test]
fn objects_older_than_the_odometry_move_to_its_stamp() {
    // Walking +y (north) at 1.2 m/s; objects at `t_objects`, odometry at 1.05.
    let scene = |t_objects: f64, y: f64| {
        let mut b = core(BridgeParams::default());
        b.on_predicted_objects(&objects(t_objects, vec![ped_at(y)]), MS)
            .unwrap();
        b.on_odometry(&odometry(1.05, 10.0, 0.0, 0.0, 8.0), MS)
            .unwrap()
            .unwrap()
    };
    // Measured at 1.0: road y = -1.75 + map y, moved 0.05 s along its
    // crossing: -5 + 0.06.
    let s = scene(1.0, -3.25);
    let p = &s.pedestrians[0];
    assert!((p.y - (-5.0 + 0.06)).abs() < 1e-5, "{p:?}");
    assert_eq!(
        (p.x, p.line),
        (30.0, 30.0),
        "a crossing pedestrian stays on its line"
    );
    // Objects of the odometry's own stamp are taken as they are.
    assert!((scene(1.05, -3.19).pedestrians[0].y - (-5.0 + 0.06)).abs() < 1e-5);
}

/// The scenario's pedestrian (radius 0.3 m) on its crossing, walking north.
fn ped_at(y: f64) -> PredictedObject {
    object(1, PEDESTRIAN, 30.0, y, NORTH, 1.2, (0.6, 0.6))
}

#[test]
fn a_late_answer_gets_the_last_commands_plan_not_the_stale_command() {
    let mut b = core(north_params());
    let cfg = ScenarioConfig::default();
    let plan = |b: &mut BridgeCore, scene: &Scene, action, plan_action, now| {
        let cmd = ControlCommand {
            episode_id: scene.episode_id,
            step: scene.step,
            action,
            plan_action,
            hold_steps: 1,
            ..ControlCommand::default()
        };
        b.on_command(&cmd, now)
    };
    let s0 = step(&mut b, 1.0, MS, vec![]);
    // ACCELERATE, verified under the stop plan.
    let a = plan(
        &mut b,
        &s0,
        ControlCommand::ACCELERATE,
        ControlCommand::BRAKE,
        2 * MS,
    );
    assert_eq!(a.unwrap().action, ControlCommand::ACCELERATE);
    // The next scene goes out at 50 ms; its answer is late.
    let s1 = step(&mut b, 1.05, 50 * MS, vec![]);
    assert_eq!(b.tick(75 * MS), None, "within the step the command covers");
    let late = b
        .tick(101 * MS)
        .expect("the plan's action once it is not covered");
    assert_eq!((late.action, late.fallback), (ControlCommand::BRAKE, false));
    assert!((late.velocity - (8.0 - cfg.car.braking * cfg.dt)).abs() < 1e-5);
    assert_eq!(b.counts().plan_commands, 1);
    // The answer comes: forwarded, nothing more from the checks.
    let c = plan(
        &mut b,
        &s1,
        ControlCommand::CRUISE,
        ControlCommand::ACCELERATE,
        110 * MS,
    );
    assert_eq!(c.unwrap().action, ControlCommand::CRUISE);
    assert_eq!(b.tick(120 * MS), None);
    // The clear plan continues with ACCELERATE.
    let _s2 = step(&mut b, 1.1, 150 * MS, vec![]);
    let late = b.tick(201 * MS).unwrap();
    assert_eq!(late.action, ControlCommand::ACCELERATE);
    // The next scene reports the action the vehicle was given.
    let s3 = step(&mut b, 1.15, 210 * MS, vec![]);
    assert_eq!(s3.car_action, ControlCommand::ACCELERATE);
}
