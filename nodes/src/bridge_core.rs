//! The vehicle bridge without DDS: a vehicle stack's standard messages in,
//! the suite's `Scene` out; the policy's `ControlCommand` in, the vehicle's
//! `autoware_control_msgs/Control` or `ackermann_msgs/AckermannDriveStamped`
//! out (`lkmrl-vehicle-bridge` is the thin loop around it; docs/vehicle.md).
//!
//! - Ego: `nav_msgs/Odometry` (pose in `frame_id`, twist in the child frame:
//!   `twist.linear.x` is the forward speed).
//! - Objects: `autoware_perception_msgs/PredictedObjects` (class = the most
//!   probable classification's label; twist in the object's own frame, as
//!   Autoware defines it) or `vision_msgs/Detection3DArray` (class = the
//!   best hypothesis's `class_id`; velocity from successive positions of the
//!   same `id`). Pedestrians are kept by class; standing vehicles beside the
//!   path become occluders (their footprint's box in the road frame);
//!   everything else is dropped and counted by reason.
//! - Path: a straight segment, from parameters or from a `nav_msgs/Path`
//!   (first to last pose; refused when a pose lies farther than
//!   `path.max_deviation_m` from that line). Road frame: x along the path
//!   from its start, y = `lane_center_y` + the lateral offset to the left.
//! - Frames: every input must be in `frame_id`; anything else is refused
//!   and counted (nothing is transformed or guessed).
//! - Fallback (brake): no odometry or objects yet, or older than
//!   `max_input_age_ms`; an odometry time jump (backwards: a new episode;
//!   forwards by more than `max_time_jump_s`); non-finite numbers in the
//!   last message of an input; the policy silent for `max_command_age_ms`
//!   after a scene. Recovers as soon as fresh, valid data is in again.

use crate::config::DiagnosticsParams;
use crate::params::Validate;
use crate::ros::DEFAULT_QOS_DEPTH;
use crate::scene_msg::{MAX_SCENE_OCCLUDERS, MAX_SCENE_PEDESTRIANS};
use lkmrl_msgs::ackermann_msgs::{AckermannDrive, AckermannDriveStamped};
use lkmrl_msgs::autoware_control_msgs::{Control, Lateral, Longitudinal};
use lkmrl_msgs::autoware_perception_msgs::{ObjectClassification, PredictedObjects};
use lkmrl_msgs::geometry_msgs::Quaternion;
use lkmrl_msgs::nav_msgs::{Odometry, Path};
use lkmrl_msgs::vision_msgs::Detection3DArray;
use lkmrl_msgs::{
    ControlCommand, Header, Observation, Occluder as OccluderMsg, Scene, ScenePedestrian, Time,
    OBSERVATION_LEN,
};
use lkmrl_sim::ScenarioConfig;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// Default node name.
pub const BRIDGE_NODE: &str = "vehicle_bridge";

/// Autoware's label names, by `ObjectClassification` code.
const AUTOWARE_LABELS: [&str; 12] = [
    "UNKNOWN",
    "CAR",
    "TRUCK",
    "BUS",
    "TRAILER",
    "MOTORCYCLE",
    "BICYCLE",
    "PEDESTRIAN",
    "ANIMAL",
    "HAZARD",
    "OVER_DRIVABLE",
    "UNDER_DRIVABLE",
];

/// Most tracks remembered for velocities and actions (oldest forgotten).
const MAX_TRACKS: usize = 256;
/// A remembered track older than this is forgotten.
const TRACK_MEMORY_NS: i64 = 2_000_000_000;
/// Body of a vehicle whose shape has no size, m (length, width).
const DEFAULT_VEHICLE_SIZE: (f64, f64) = (4.5, 1.8);

/// The straight ego path in `frame_id`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PathParams {
    /// Start of the path (road x = 0), m.
    pub start_x: f64,
    pub start_y: f64,
    /// Direction of travel, rad (0 = +x of `frame_id`).
    pub heading_rad: f64,
    /// A `nav_msgs/Path` whose poses lie farther than this from the line
    /// through its first and last pose is refused, m.
    pub max_deviation_m: f64,
}

impl Default for PathParams {
    fn default() -> Self {
        Self {
            start_x: 0.0,
            start_y: 0.0,
            heading_rad: 0.0,
            max_deviation_m: 0.5,
        }
    }
}

/// Topic names (absolute, Autoware's by default; remappable with `-r`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BridgeTopics {
    pub odometry: String,
    pub objects: String,
    /// `nav_msgs/Path` of the ego path; empty = the straight `path.*`.
    pub path: String,
    pub control: String,
    pub ackermann: String,
}

impl Default for BridgeTopics {
    fn default() -> Self {
        Self {
            odometry: "/localization/kinematic_state".into(),
            objects: "/perception/object_recognition/objects".into(),
            path: String::new(),
            control: "/control/command/control_cmd".into(),
            ackermann: "/ackermann_cmd".into(),
        }
    }
}

/// Parameters of `lkmrl-vehicle-bridge`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BridgeParams {
    /// Scenario YAML: the road constants of the scene and the car's
    /// acceleration and braking; empty = the SPEC defaults.
    pub scenario_file: String,
    /// A protocol run (docs/protocol.md): the scene of this test speed of
    /// `scenario_file`'s `test:` section, km/h; 0 = not a protocol run.
    /// Shared with the other nodes (the `/**` section of config/nodes.yaml).
    pub test_speed_kmh: f32,
    /// The one frame of every input (`map` in Autoware).
    pub frame_id: String,
    /// `autoware` (PredictedObjects) or `vision` (Detection3DArray).
    pub objects_type: String,
    /// `autoware` (autoware_control_msgs/Control) or `ackermann`
    /// (ackermann_msgs/AckermannDriveStamped).
    pub output_type: String,
    /// `header.frame_id` of the AckermannDriveStamped.
    pub command_frame_id: String,
    pub topics: BridgeTopics,
    pub path: PathParams,
    /// Base link to the centre of the car's body, along its heading, m.
    pub ego_center_offset_m: f64,
    /// Inputs older than this (by arrival) command the fallback, ms.
    pub max_input_age_ms: f64,
    /// No policy command this long after a scene commands the fallback, ms.
    pub max_command_age_ms: f64,
    /// An odometry stamp this far ahead of the previous one is a time jump, s.
    pub max_time_jump_s: f64,
    /// Class names kept as pedestrians (Autoware label names or vision
    /// class ids, case-insensitive).
    pub pedestrian_classes: Vec<String>,
    /// Class names that can be occluders when standing beside the path.
    pub vehicle_classes: Vec<String>,
    /// A vehicle slower than this is standing, m/s.
    pub standing_speed_mps: f64,
    /// Smallest pedestrian radius (also when the shape has no size), m.
    pub min_pedestrian_radius_m: f64,
    /// Objects kept from this far behind the car to this far beyond the
    /// destination, and this far outside the curbs, m.
    pub range_behind_m: f64,
    pub range_ahead_m: f64,
    pub range_lateral_m: f64,
    /// A pedestrian's speed change above this rate is an action (+1/-1), m/s².
    pub action_threshold_mps2: f64,
    pub qos_depth: usize,
    /// Configure and activate at start; false: wait for `change_state`.
    pub autostart: bool,
    pub diagnostics: DiagnosticsParams,
}

impl Default for BridgeParams {
    fn default() -> Self {
        Self {
            scenario_file: String::new(),
            test_speed_kmh: 0.0,
            frame_id: "map".into(),
            objects_type: "autoware".into(),
            output_type: "autoware".into(),
            command_frame_id: "base_link".into(),
            topics: BridgeTopics::default(),
            path: PathParams::default(),
            ego_center_offset_m: 0.0,
            max_input_age_ms: 200.0,
            max_command_age_ms: 200.0,
            max_time_jump_s: 1.0,
            pedestrian_classes: vec!["PEDESTRIAN".into(), "person".into()],
            vehicle_classes: ["CAR", "TRUCK", "BUS", "TRAILER", "vehicle"]
                .map(String::from)
                .to_vec(),
            standing_speed_mps: 0.5,
            min_pedestrian_radius_m: 0.25,
            range_behind_m: 10.0,
            range_ahead_m: 20.0,
            range_lateral_m: 3.0,
            action_threshold_mps2: 0.5,
            qos_depth: DEFAULT_QOS_DEPTH,
            autostart: true,
            diagnostics: DiagnosticsParams::default(),
        }
    }
}

impl Validate for BridgeParams {
    fn validate(&self) -> Result<(), String> {
        crate::config::validate_test_speed(self.test_speed_kmh)?;
        if !matches!(self.objects_type.as_str(), "autoware" | "vision") {
            return Err(format!(
                "objects_type must be `autoware` or `vision`, got `{}`",
                self.objects_type
            ));
        }
        if !matches!(self.output_type.as_str(), "autoware" | "ackermann") {
            return Err(format!(
                "output_type must be `autoware` or `ackermann`, got `{}`",
                self.output_type
            ));
        }
        if self.frame_id.is_empty() {
            return Err("frame_id must not be empty".into());
        }
        for (name, v) in [
            ("max_input_age_ms", self.max_input_age_ms),
            ("max_command_age_ms", self.max_command_age_ms),
            ("max_time_jump_s", self.max_time_jump_s),
            ("path.max_deviation_m", self.path.max_deviation_m),
            ("min_pedestrian_radius_m", self.min_pedestrian_radius_m),
            ("action_threshold_mps2", self.action_threshold_mps2),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("{name} must be a positive number, got {v}"));
            }
        }
        for (name, v) in [
            ("standing_speed_mps", self.standing_speed_mps),
            ("range_behind_m", self.range_behind_m),
            ("range_ahead_m", self.range_ahead_m),
            ("range_lateral_m", self.range_lateral_m),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} must be a number >= 0, got {v}"));
            }
        }
        for (name, v) in [
            ("path.start_x", self.path.start_x),
            ("path.start_y", self.path.start_y),
            ("path.heading_rad", self.path.heading_rad),
            ("ego_center_offset_m", self.ego_center_offset_m),
        ] {
            if !v.is_finite() {
                return Err(format!("{name} must be finite, got {v}"));
            }
        }
        if self.qos_depth == 0 {
            return Err("qos_depth must be at least 1".into());
        }
        self.diagnostics.validate()
    }
}

/// Why the bridge commands the fallback (brake).
#[derive(Debug, Clone, PartialEq)]
pub enum Fallback {
    /// No message of the input yet (or none since a time jump).
    Missing(&'static str),
    /// The last one arrived longer ago than `max_input_age_ms`.
    Stale { input: &'static str, age_ms: f64 },
    /// The last message of the input was refused for non-finite numbers.
    NonFinite { input: &'static str, field: String },
    /// The policy has not answered the scene of `step` in time.
    PolicySilent { step: u32, age_ms: f64 },
}

impl std::fmt::Display for Fallback {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Fallback::Missing(input) => write!(f, "no {input} yet"),
            Fallback::Stale { input, age_ms } => {
                write!(f, "{input} stale: last one {age_ms:.0} ms ago")
            }
            Fallback::NonFinite { input, field } => {
                write!(f, "{input} refused: {field} is not finite")
            }
            Fallback::PolicySilent { step, age_ms } => write!(
                f,
                "no policy command for the scene of step {step} after {age_ms:.0} ms"
            ),
        }
    }
}

/// A refused input message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    #[error("{input} in frame `{got}`, expected `{expected}`: refused (no transform is guessed)")]
    Frame {
        input: &'static str,
        got: String,
        expected: String,
    },
    #[error("{input}: {field} is not finite: refused")]
    NonFinite { input: &'static str, field: String },
    #[error("path: {0}")]
    Path(String),
}

/// What the binary logs (rate-limited) and reports.
#[derive(Debug, Clone, PartialEq)]
pub enum BridgeEvent {
    FallbackStarted(Fallback),
    Recovered,
    /// An odometry time jump; `backwards` starts a new episode.
    TimeJump {
        from_ns: i64,
        to_ns: i64,
        episode: u32,
    },
}

impl std::fmt::Display for BridgeEvent {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            BridgeEvent::FallbackStarted(why) => write!(f, "braking on its own (fallback): {why}"),
            BridgeEvent::Recovered => write!(f, "inputs fresh again: forwarding the policy"),
            BridgeEvent::TimeJump {
                from_ns,
                to_ns,
                episode,
            } => write!(
                f,
                "odometry time jumped from {:.3} s to {:.3} s: objects dropped, episode {episode}",
                *from_ns as f64 * 1e-9,
                *to_ns as f64 * 1e-9
            ),
        }
    }
}

/// An object list of either supported type.
#[derive(Debug, Clone)]
pub enum ObjectList {
    Autoware(PredictedObjects),
    Vision(Detection3DArray),
}

/// Totals since start.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct BridgeCounts {
    pub odometry: u64,
    pub objects: u64,
    pub paths: u64,
    pub refused_frame: u64,
    pub refused_non_finite: u64,
    pub refused_paths: u64,
    pub time_jumps: u64,
    pub scenes: u64,
    pub pedestrians: u64,
    pub occluders: u64,
    pub dropped_class: u64,
    pub dropped_out_of_range: u64,
    pub dropped_too_many: u64,
    pub dropped_vehicles: u64,
    pub commands: u64,
    pub late_commands: u64,
    pub fallback_commands: u64,
    /// Commands of the last command's plan action, sent when no fresh
    /// command came within the steps it covers.
    pub plan_commands: u64,
    pub fallbacks: u64,
}

/// The longitudinal command for the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleCommand {
    /// Policy action code (BRAKE for the fallback).
    pub action: i8,
    /// Target speed, m/s.
    pub velocity: f32,
    /// Target acceleration, m/s² (negative = braking).
    pub acceleration: f32,
    /// The bridge's own brake (inputs not usable), not the policy's.
    pub fallback: bool,
}

impl VehicleCommand {
    /// `autoware_control_msgs/Control`: longitudinal velocity and
    /// acceleration; no steering (lateral left undefined at 0).
    pub fn to_control(&self, stamp: Time) -> Control {
        Control {
            stamp: stamp.clone(),
            control_time: stamp.clone(),
            lateral: Lateral {
                stamp: stamp.clone(),
                control_time: stamp.clone(),
                ..Lateral::default()
            },
            longitudinal: Longitudinal {
                stamp: stamp.clone(),
                control_time: stamp,
                velocity: self.velocity,
                acceleration: self.acceleration,
                jerk: 0.0,
                is_defined_acceleration: true,
                is_defined_jerk: false,
            },
        }
    }

    /// `ackermann_msgs/AckermannDriveStamped`: speed and the acceleration's
    /// magnitude (the message's convention), no steering.
    pub fn to_ackermann(&self, header: Header) -> AckermannDriveStamped {
        AckermannDriveStamped {
            header,
            drive: AckermannDrive {
                speed: self.velocity,
                acceleration: self.acceleration.abs(),
                ..AckermannDrive::default()
            },
        }
    }
}

/// A straight path: origin and unit direction in `frame_id`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Segment {
    x0: f64,
    y0: f64,
    ux: f64,
    uy: f64,
}

impl Segment {
    fn new(x0: f64, y0: f64, heading: f64) -> Self {
        Self {
            x0,
            y0,
            ux: heading.cos(),
            uy: heading.sin(),
        }
    }

    /// (along, left) of a point.
    fn project(&self, x: f64, y: f64) -> (f64, f64) {
        let (dx, dy) = (x - self.x0, y - self.y0);
        (dx * self.ux + dy * self.uy, -dx * self.uy + dy * self.ux)
    }

    /// (along, left) of a vector.
    fn rotate(&self, vx: f64, vy: f64) -> (f64, f64) {
        (vx * self.ux + vy * self.uy, -vx * self.uy + vy * self.ux)
    }

    fn heading(&self) -> f64 {
        self.uy.atan2(self.ux)
    }
}

fn yaw(q: &Quaternion) -> f64 {
    (2.0 * (q.w * q.z + q.x * q.y)).atan2(1.0 - 2.0 * (q.y * q.y + q.z * q.z))
}

fn stamp_ns(t: &Time) -> i64 {
    t.as_nanos()
}

/// FNV-1a: a stable 32-bit track id from a UUID or an id string.
fn track_id(bytes: &[u8]) -> u32 {
    bytes.iter().fold(0x811c_9dc5u32, |h, b| {
        (h ^ *b as u32).wrapping_mul(0x0100_0193)
    })
}

/// What an object is to the bridge.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Pedestrian,
    Vehicle,
    Other,
}

/// One perceived object in `frame_id`.
#[derive(Debug, Clone, Copy)]
struct Object {
    kind: Kind,
    /// Stable id, when the perception gives one.
    track: Option<u32>,
    x: f64,
    y: f64,
    /// Velocity in `frame_id`, when the message has one.
    velocity: Option<(f64, f64)>,
    yaw: f64,
    length: f64,
    width: f64,
}

/// A remembered track: position and speed along its line at a stamp.
#[derive(Debug, Clone, Copy)]
struct Track {
    id: u32,
    stamp_ns: i64,
    x: f64,
    y: f64,
    speed: f64,
}

#[derive(Debug, Clone, Copy)]
struct Ego {
    stamp_ns: i64,
    received: Duration,
    /// Body centre along the path (road x), m.
    car_x: f64,
    speed: f64,
}

#[derive(Debug, Clone)]
struct ObjectsSample {
    stamp_ns: i64,
    received: Duration,
    pedestrians: Vec<ScenePedestrian>,
    occluders: Vec<OccluderMsg>,
}

/// The bridge's state.
pub struct BridgeCore {
    p: BridgeParams,
    cfg: ScenarioConfig,
    path: Segment,
    ego: Option<Ego>,
    objects: Option<ObjectsSample>,
    /// The last refusal for non-finite numbers, per input, until a valid one.
    odometry_fault: Option<String>,
    objects_fault: Option<String>,
    tracks: Vec<Track>,
    episode: u32,
    /// Step of the next scene.
    step: u32,
    last_scene_stamp_ns: Option<i64>,
    /// (step, published at) of the last scene not answered yet.
    awaiting: Option<(u32, Duration)>,
    last_action: i8,
    /// (plan_action, hold_steps) of the last policy command.
    last_plan: Option<(i8, u8)>,
    fallback: Option<Fallback>,
    /// (track, episode, step, six values) of the last observation.
    last_six: Option<(u32, u32, u32, [f32; 6])>,
    counts: BridgeCounts,
    events: Vec<BridgeEvent>,
    scratch: Vec<Object>,
}

fn finite(input: &'static str, fields: &[(&str, f64)]) -> Result<(), Refusal> {
    match fields.iter().find(|(_, v)| !v.is_finite()) {
        Some((field, _)) => Err(Refusal::NonFinite {
            input,
            field: field.to_string(),
        }),
        None => Ok(()),
    }
}

impl BridgeCore {
    pub fn new(p: BridgeParams, cfg: ScenarioConfig) -> Self {
        let path = Segment::new(p.path.start_x, p.path.start_y, p.path.heading_rad);
        Self {
            p,
            cfg,
            path,
            ego: None,
            objects: None,
            odometry_fault: None,
            objects_fault: None,
            tracks: Vec::with_capacity(MAX_TRACKS),
            episode: 0,
            step: 0,
            last_scene_stamp_ns: None,
            awaiting: None,
            last_action: ControlCommand::CRUISE,
            last_plan: None,
            fallback: None,
            last_six: None,
            counts: BridgeCounts::default(),
            events: Vec::new(),
            scratch: Vec::new(),
        }
    }

    pub fn counts(&self) -> &BridgeCounts {
        &self.counts
    }

    pub fn params(&self) -> &BridgeParams {
        &self.p
    }

    /// The current fallback reason, if braking on its own.
    pub fn fallback(&self) -> Option<&Fallback> {
        self.fallback.as_ref()
    }

    /// (episode, step of the next scene).
    pub fn position(&self) -> (u32, u32) {
        (self.episode, self.step)
    }

    pub fn drain_events(&mut self) -> std::vec::Drain<'_, BridgeEvent> {
        self.events.drain(..)
    }

    fn check_frame(&mut self, input: &'static str, frame: &str) -> Result<(), Refusal> {
        if frame == self.p.frame_id {
            return Ok(());
        }
        self.counts.refused_frame += 1;
        Err(Refusal::Frame {
            input,
            got: frame.to_string(),
            expected: self.p.frame_id.clone(),
        })
    }

    /// A new ego path from a `nav_msgs/Path` (first to last pose).
    pub fn on_path(&mut self, msg: &Path) -> Result<(), Refusal> {
        self.check_frame("path", &msg.header.frame_id)?;
        let refuse = |counts: &mut BridgeCounts, why: String| {
            counts.refused_paths += 1;
            Err(Refusal::Path(why))
        };
        let (Some(first), Some(last)) = (msg.poses.first(), msg.poses.last()) else {
            return refuse(&mut self.counts, "no poses".into());
        };
        for (i, ps) in msg.poses.iter().enumerate() {
            let p = &ps.pose.position;
            if !(p.x.is_finite() && p.y.is_finite()) {
                self.counts.refused_non_finite += 1;
                return Err(Refusal::NonFinite {
                    input: "path",
                    field: format!("poses[{i}].pose.position"),
                });
            }
        }
        let (a, b) = (&first.pose.position, &last.pose.position);
        let length = (b.x - a.x).hypot(b.y - a.y);
        if length < 1.0 {
            return refuse(
                &mut self.counts,
                format!("first and last pose {length:.2} m apart (at least 1 m)"),
            );
        }
        let segment = Segment::new(a.x, a.y, (b.y - a.y).atan2(b.x - a.x));
        for (i, ps) in msg.poses.iter().enumerate() {
            let (_, lateral) = segment.project(ps.pose.position.x, ps.pose.position.y);
            if lateral.abs() > self.p.path.max_deviation_m {
                return refuse(
                    &mut self.counts,
                    format!(
                        "poses[{i}] is {:.2} m off the straight line from the first to the last \
                         pose (path.max_deviation_m {}): only straight paths are supported",
                        lateral.abs(),
                        self.p.path.max_deviation_m
                    ),
                );
            }
        }
        self.path = segment;
        self.counts.paths += 1;
        Ok(())
    }

    /// Ego state; returns the scene to publish when one is due (inputs
    /// fresh, at least 0.9 dt of odometry time after the previous scene).
    pub fn on_odometry(&mut self, msg: &Odometry, now: Duration) -> Result<Option<Scene>, Refusal> {
        self.check_frame("odometry", &msg.header.frame_id)?;
        let pose = &msg.pose.pose;
        let q = &pose.orientation;
        let fields = [
            ("pose.pose.position.x", pose.position.x),
            ("pose.pose.position.y", pose.position.y),
            ("pose.pose.orientation", q.x + q.y + q.z + q.w),
            ("twist.twist.linear.x", msg.twist.twist.linear.x),
        ];
        if let Err(e) = finite("odometry", &fields) {
            self.counts.refused_non_finite += 1;
            if let Refusal::NonFinite { field, .. } = &e {
                self.odometry_fault = Some(field.clone());
            }
            return Err(e);
        }
        self.odometry_fault = None;
        self.counts.odometry += 1;
        let stamp = stamp_ns(&msg.header.stamp);
        if let Some(prev) = self.ego {
            let backwards = stamp < prev.stamp_ns;
            let jump = (stamp - prev.stamp_ns) as f64 * 1e-9 > self.p.max_time_jump_s;
            if backwards || jump {
                self.counts.time_jumps += 1;
                // What was perceived before the jump says nothing now.
                self.objects = None;
                self.tracks.clear();
                self.awaiting = None;
                self.last_scene_stamp_ns = None;
                if backwards {
                    self.episode = self.episode.wrapping_add(1);
                    self.step = 0;
                }
                self.events.push(BridgeEvent::TimeJump {
                    from_ns: prev.stamp_ns,
                    to_ns: stamp,
                    episode: self.episode,
                });
            }
        }
        let (along, _) = self.path.project(pose.position.x, pose.position.y);
        let heading_offset = yaw(q) - self.path.heading();
        self.ego = Some(Ego {
            stamp_ns: stamp,
            received: now,
            car_x: along + self.p.ego_center_offset_m * heading_offset.cos(),
            speed: msg.twist.twist.linear.x,
        });
        Ok(self.due_scene(now))
    }

    /// The scene of the latest odometry, when it has none yet (at least 0.9
    /// dt of odometry time after the previous scene) and the inputs are
    /// usable: on the odometry, or on the objects when they come after it.
    fn due_scene(&mut self, now: Duration) -> Option<Scene> {
        let ego = self.ego?;
        let due = self
            .last_scene_stamp_ns
            .is_none_or(|last| (ego.stamp_ns - last) as f64 * 1e-9 >= 0.9 * self.cfg.dt as f64);
        if !due || self.input_fallback(now).is_some() {
            return None;
        }
        Some(self.scene(ego, now))
    }

    fn scene(&mut self, ego: Ego, now: Duration) -> Scene {
        let stamp = Time::from_nanos(ego.stamp_ns);
        let objects = self.objects.as_ref().expect("scene only with objects");
        let c = &self.cfg;
        let mut scene = Scene {
            header: Header::new(stamp.clone(), "road"),
            episode_id: self.episode,
            step: self.step,
            car_x: ego.car_x as f32,
            car_speed: ego.speed as f32,
            car_action: self.last_action,
            destination_x: c.car.destination_x,
            lane_center_y: c.car.lane_center_y,
            car_length: c.car.length,
            car_width: c.car.width,
            near_curb_y: c.pedestrian.start_y,
            far_curb_y: c.pedestrian.goal_y,
            pedestrians: objects.pedestrians.clone(),
            occluders: objects.occluders.clone(),
        };
        // Objects measured before the odometry move to its stamp along their
        // motion (constant velocity): the scene is one instant, whichever
        // input arrived last. Without this a pedestrian would jump back and
        // forth by a step as the two topics' arrival order changes, which
        // the shield reads as leaving its motion bounds.
        let lag_s = (ego.stamp_ns - objects.stamp_ns) as f64 * 1e-9;
        if lag_s > 0.0 {
            for p in &mut scene.pedestrians {
                predict(p, lag_s);
            }
        }
        self.last_scene_stamp_ns = Some(ego.stamp_ns);
        if self.awaiting.is_none() {
            self.awaiting = Some((self.step, now));
        }
        self.step = self.step.wrapping_add(1);
        self.counts.scenes += 1;
        scene
    }

    /// The 12-value `Observation` of `scene` (published after it), only in
    /// the paper's case, the one the message can describe: one pedestrian
    /// of the scenario's radius, crossing from the near curb on the
    /// scenario's crossing line, no occluders (the message has neither a
    /// radius, a crossing position nor occluders: a policy deciding on it
    /// takes the scenario's, and must see the scene its scene copy shows). The t-1 half repeats t unless the previous scene had the
    /// same track one step earlier.
    pub fn observation_for(&mut self, scene: &Scene) -> Option<Observation> {
        let (crossing_x, radius) = (self.cfg.pedestrian.crossing_x, self.cfg.pedestrian.radius);
        let one = match scene.pedestrians.as_slice() {
            [p] if p.motion == ScenePedestrian::CROSSING_FROM_NEAR
                && (p.line - crossing_x).abs() <= crate::scene_msg::SCENE_TOLERANCE_M
                && (p.radius - radius).abs() <= crate::scene_msg::SCENE_TOLERANCE_M
                && scene.occluders.is_empty() =>
            {
                Some(p)
            }
            _ => None,
        };
        let Some(p) = one else {
            self.last_six = None;
            return None;
        };
        let six = [
            scene.destination_x - scene.car_x,
            scene.far_curb_y - p.y,
            scene.car_speed,
            p.speed,
            scene.car_action as f32,
            p.action as f32,
        ];
        let previous = match self.last_six {
            Some((track, episode, step, v))
                if track == p.track_id
                    && episode == scene.episode_id
                    && step.wrapping_add(1) == scene.step =>
            {
                v
            }
            _ => six,
        };
        self.last_six = Some((p.track_id, scene.episode_id, scene.step, six));
        let mut values = [0.0; OBSERVATION_LEN];
        values[..6].copy_from_slice(&six);
        values[6..].copy_from_slice(&previous);
        Some(Observation::from_values(
            scene.header.clone(),
            scene.episode_id,
            scene.step,
            &values,
        ))
    }

    /// An object list (its objects replace the previous list's); the scene
    /// of the latest odometry when it waited for these objects.
    pub fn on_objects(
        &mut self,
        msg: &ObjectList,
        now: Duration,
    ) -> Result<Option<Scene>, Refusal> {
        match msg {
            ObjectList::Autoware(m) => self.on_predicted_objects(m, now),
            ObjectList::Vision(m) => self.on_detections(m, now),
        }
    }

    pub fn on_predicted_objects(
        &mut self,
        msg: &PredictedObjects,
        now: Duration,
    ) -> Result<Option<Scene>, Refusal> {
        self.check_frame("objects", &msg.header.frame_id)?;
        let mut objects = std::mem::take(&mut self.scratch);
        objects.clear();
        for (i, o) in msg.objects.iter().enumerate() {
            let k = &o.kinematics;
            let pose = &k.initial_pose_with_covariance.pose;
            let twist = &k.initial_twist_with_covariance.twist.linear;
            let dims = &o.shape.dimensions;
            if let Some((field, _)) = [
                ("position.x", pose.position.x),
                ("position.y", pose.position.y),
                ("orientation", pose.orientation.z + pose.orientation.w),
                ("twist.linear.x", twist.x),
                ("twist.linear.y", twist.y),
                ("shape.dimensions.x", dims.x),
                ("shape.dimensions.y", dims.y),
            ]
            .into_iter()
            .find(|(_, v)| !v.is_finite())
            {
                self.scratch = objects;
                return self.refuse_objects(format!("objects[{i}].{field}"));
            }
            let label = o
                .classification
                .iter()
                .max_by(|a, b| a.probability.total_cmp(&b.probability))
                .map_or(ObjectClassification::UNKNOWN, |c| c.label);
            let name = AUTOWARE_LABELS.get(label as usize).copied().unwrap_or("");
            let heading = yaw(&pose.orientation);
            // Autoware's object twist is in the object's own frame.
            let (c, s) = (heading.cos(), heading.sin());
            objects.push(Object {
                kind: self.kind(name),
                track: Some(track_id(&o.object_id.uuid)),
                x: pose.position.x,
                y: pose.position.y,
                velocity: Some((c * twist.x - s * twist.y, s * twist.x + c * twist.y)),
                yaw: heading,
                length: dims.x,
                width: dims.y,
            });
        }
        self.ingest(objects, stamp_ns(&msg.header.stamp), now);
        Ok(self.due_scene(now))
    }

    pub fn on_detections(
        &mut self,
        msg: &Detection3DArray,
        now: Duration,
    ) -> Result<Option<Scene>, Refusal> {
        self.check_frame("objects", &msg.header.frame_id)?;
        for d in &msg.detections {
            if !d.header.frame_id.is_empty() {
                self.check_frame("objects", &d.header.frame_id)?;
            }
        }
        let mut objects = std::mem::take(&mut self.scratch);
        objects.clear();
        for (i, d) in msg.detections.iter().enumerate() {
            let pose = &d.bbox.center;
            if let Some((field, _)) = [
                ("bbox.center.position.x", pose.position.x),
                ("bbox.center.position.y", pose.position.y),
                (
                    "bbox.center.orientation",
                    pose.orientation.z + pose.orientation.w,
                ),
                ("bbox.size.x", d.bbox.size.x),
                ("bbox.size.y", d.bbox.size.y),
            ]
            .into_iter()
            .find(|(_, v)| !v.is_finite())
            {
                self.scratch = objects;
                return self.refuse_objects(format!("detections[{i}].{field}"));
            }
            let class = d
                .results
                .iter()
                .max_by(|a, b| a.hypothesis.score.total_cmp(&b.hypothesis.score))
                .map_or("", |h| h.hypothesis.class_id.as_str());
            objects.push(Object {
                kind: self.kind(class),
                track: (!d.id.is_empty()).then(|| track_id(d.id.as_bytes())),
                x: pose.position.x,
                y: pose.position.y,
                velocity: None,
                yaw: yaw(&pose.orientation),
                length: d.bbox.size.x,
                width: d.bbox.size.y,
            });
        }
        self.ingest(objects, stamp_ns(&msg.header.stamp), now);
        Ok(self.due_scene(now))
    }

    fn refuse_objects(&mut self, field: String) -> Result<Option<Scene>, Refusal> {
        self.counts.refused_non_finite += 1;
        self.objects_fault = Some(field.clone());
        Err(Refusal::NonFinite {
            input: "objects",
            field,
        })
    }

    fn kind(&self, class: &str) -> Kind {
        let is = |list: &[String]| list.iter().any(|c| c.eq_ignore_ascii_case(class));
        if is(&self.p.pedestrian_classes) {
            Kind::Pedestrian
        } else if is(&self.p.vehicle_classes) {
            Kind::Vehicle
        } else {
            Kind::Other
        }
    }

    /// The objects of one message, in the road frame, as the next scenes' content.
    fn ingest(&mut self, objects: Vec<Object>, stamp: i64, now: Duration) {
        self.objects_fault = None;
        self.counts.objects += 1;
        self.tracks
            .retain(|t| (stamp - t.stamp_ns).abs() <= TRACK_MEMORY_NS);
        let c = &self.cfg;
        let (near, far) = (c.pedestrian.start_y as f64, c.pedestrian.goal_y as f64);
        let car_x = self.ego.map(|e| e.car_x);
        let x_min = car_x.map_or(f64::NEG_INFINITY, |x| x - self.p.range_behind_m);
        let x_max = c.car.destination_x as f64 + self.p.range_ahead_m;
        let (y_min, y_max) = (
            near.min(far) - self.p.range_lateral_m,
            near.max(far) + self.p.range_lateral_m,
        );
        let lane_y = c.car.lane_center_y as f64;
        let half_corridor = c.car.width as f64 / 2.0;
        let mut sample = self.objects.take().unwrap_or(ObjectsSample {
            stamp_ns: stamp,
            received: now,
            pedestrians: Vec::new(),
            occluders: Vec::new(),
        });
        sample.stamp_ns = stamp;
        sample.received = now;
        sample.pedestrians.clear();
        sample.occluders.clear();
        for (i, o) in objects.iter().enumerate() {
            if o.kind == Kind::Other {
                self.counts.dropped_class += 1;
                continue;
            }
            let (along, left) = self.path.project(o.x, o.y);
            let (x, y) = (along, lane_y + left);
            if !(x_min..=x_max).contains(&x) || !(y_min..=y_max).contains(&y) {
                self.counts.dropped_out_of_range += 1;
                continue;
            }
            let previous = o
                .track
                .and_then(|id| self.tracks.iter().find(|t| t.id == id).copied());
            let dt_prev = previous.map(|t| (stamp - t.stamp_ns) as f64 * 1e-9);
            let velocity = match (o.velocity, previous, dt_prev) {
                (Some((vx, vy)), _, _) => Some(self.path.rotate(vx, vy)),
                (None, Some(t), Some(dt)) if dt > 1e-3 => {
                    let (px, py) = self.path.project(t.x, t.y);
                    Some(((along - px) / dt, (left - py) / dt))
                }
                _ => None,
            };
            match o.kind {
                Kind::Pedestrian => {
                    let (vx, vy) = velocity.unwrap_or((0.0, 0.0));
                    let mut p = pedestrian(x, y, vx, vy, self.p.standing_speed_mps, near, far);
                    p.track_id = o.track.unwrap_or(0x8000_0000 | i as u32);
                    p.radius =
                        (o.length.max(o.width) / 2.0).max(self.p.min_pedestrian_radius_m) as f32;
                    if let (Some(t), Some(dt)) = (previous, dt_prev) {
                        if dt > 1e-3 {
                            let accel = (p.speed as f64 - t.speed) / dt;
                            p.action = if accel > self.p.action_threshold_mps2 {
                                1
                            } else if accel < -self.p.action_threshold_mps2 {
                                -1
                            } else {
                                0
                            };
                        }
                    }
                    if let Some(id) = o.track {
                        self.remember(Track {
                            id,
                            stamp_ns: stamp,
                            x: o.x,
                            y: o.y,
                            speed: p.speed as f64,
                        });
                    }
                    sample.pedestrians.push(p);
                }
                Kind::Vehicle => {
                    if let Some(id) = o.track {
                        self.remember(Track {
                            id,
                            stamp_ns: stamp,
                            x: o.x,
                            y: o.y,
                            speed: 0.0,
                        });
                    }
                    // Unknown velocity (first sight): taken as standing, the
                    // cautious reading for an occluder.
                    let speed = velocity.map_or(0.0, |(vx, vy)| vx.hypot(vy));
                    let (length, width) = if o.length > 0.0 && o.width > 0.0 {
                        (o.length, o.width)
                    } else {
                        DEFAULT_VEHICLE_SIZE
                    };
                    let box_ = footprint(x, y, o.yaw - self.path.heading(), length, width);
                    let beside = box_.y_max < (lane_y - half_corridor) as f32
                        || box_.y_min > (lane_y + half_corridor) as f32;
                    if speed > self.p.standing_speed_mps || !beside {
                        self.counts.dropped_vehicles += 1;
                        continue;
                    }
                    sample.occluders.push(box_);
                }
                Kind::Other => unreachable!("dropped above"),
            }
        }
        // Beyond what the shield holds: the nearest ahead of the car first.
        let reference = car_x.unwrap_or(0.0) as f32;
        let ahead = |x: f32| {
            if x >= reference {
                x - reference
            } else {
                1e6 + reference - x
            }
        };
        if sample.pedestrians.len() > MAX_SCENE_PEDESTRIANS {
            sample
                .pedestrians
                .sort_by(|a, b| ahead(a.x).total_cmp(&ahead(b.x)));
            self.counts.dropped_too_many +=
                (sample.pedestrians.len() - MAX_SCENE_PEDESTRIANS) as u64;
            sample.pedestrians.truncate(MAX_SCENE_PEDESTRIANS);
        }
        if sample.occluders.len() > MAX_SCENE_OCCLUDERS {
            sample
                .occluders
                .sort_by(|a, b| ahead(a.x_max).total_cmp(&ahead(b.x_max)));
            self.counts.dropped_too_many += (sample.occluders.len() - MAX_SCENE_OCCLUDERS) as u64;
            sample.occluders.truncate(MAX_SCENE_OCCLUDERS);
        }
        self.counts.pedestrians += sample.pedestrians.len() as u64;
        self.counts.occluders += sample.occluders.len() as u64;
        self.objects = Some(sample);
        self.scratch = objects;
    }

    fn remember(&mut self, track: Track) {
        if let Some(t) = self.tracks.iter_mut().find(|t| t.id == track.id) {
            *t = track;
        } else {
            if self.tracks.len() == MAX_TRACKS {
                self.tracks.remove(0);
            }
            self.tracks.push(track);
        }
    }

    /// Why the inputs cannot make a scene now, if they cannot.
    fn input_fallback(&self, now: Duration) -> Option<Fallback> {
        if let Some(field) = &self.odometry_fault {
            return Some(Fallback::NonFinite {
                input: "odometry",
                field: field.clone(),
            });
        }
        if let Some(field) = &self.objects_fault {
            return Some(Fallback::NonFinite {
                input: "objects",
                field: field.clone(),
            });
        }
        let max_age = self.p.max_input_age_ms;
        let age = |received: Duration| now.saturating_sub(received).as_secs_f64() * 1e3;
        match self.ego {
            None => return Some(Fallback::Missing("odometry")),
            Some(e) if age(e.received) > max_age => {
                return Some(Fallback::Stale {
                    input: "odometry",
                    age_ms: age(e.received),
                })
            }
            _ => {}
        }
        match &self.objects {
            None => Some(Fallback::Missing("objects")),
            Some(o) if age(o.received) > max_age => Some(Fallback::Stale {
                input: "objects",
                age_ms: age(o.received),
            }),
            _ => None,
        }
    }

    fn brake(&self, fallback: bool) -> VehicleCommand {
        let v = self.ego.map_or(0.0, |e| e.speed) as f32;
        let c = &self.cfg.car;
        VehicleCommand {
            action: ControlCommand::BRAKE,
            velocity: if fallback {
                0.0
            } else {
                (v - c.braking * self.cfg.dt).max(0.0)
            },
            acceleration: -c.braking,
            fallback,
        }
    }

    /// The policy's command for a scene: the vehicle command, unless the
    /// bridge brakes on its own or the command answers an older episode.
    pub fn on_command(&mut self, cmd: &ControlCommand, now: Duration) -> Option<VehicleCommand> {
        if cmd.episode_id != self.episode || cmd.step >= self.step {
            self.counts.late_commands += 1;
            return None;
        }
        if self.awaiting.is_some_and(|(step, _)| cmd.step >= step) {
            self.awaiting = None;
        }
        self.last_action = cmd.action;
        self.last_plan = Some((
            crate::sim_core::plan_action(cmd).code(),
            cmd.hold_steps.max(1),
        ));
        if self.update_fallback(now) {
            return None;
        }
        self.counts.commands += 1;
        Some(self.command_for(cmd.action))
    }

    /// The vehicle command of a policy action at the current speed.
    fn command_for(&self, action: i8) -> VehicleCommand {
        let v = self.ego.map_or(0.0, |e| e.speed) as f32;
        let c = &self.cfg.car;
        let dt = self.cfg.dt;
        match action {
            ControlCommand::ACCELERATE => VehicleCommand {
                action,
                velocity: (v + c.acceleration * dt).min(c.max_speed),
                acceleration: c.acceleration,
                fallback: false,
            },
            ControlCommand::CRUISE => VehicleCommand {
                action,
                velocity: v,
                acceleration: 0.0,
                fallback: false,
            },
            // BRAKE, and any code the message does not define.
            _ => self.brake(false),
        }
    }

    /// The last command's plan action, once the scene awaiting an answer
    /// is older than the steps that command covers (the vehicle would
    /// otherwise keep the stale command beyond the shield's check).
    fn plan_continuation(&mut self, now: Duration) -> Option<VehicleCommand> {
        let (_, published) = self.awaiting?;
        let (plan_action, hold_steps) = self.last_plan?;
        let covered = f64::from(hold_steps) * f64::from(self.cfg.dt);
        if now.saturating_sub(published).as_secs_f64() <= covered {
            return None;
        }
        self.counts.plan_commands += 1;
        self.last_action = plan_action;
        Some(self.command_for(plan_action))
    }

    /// Re-evaluates the fallback; true while braking on its own.
    fn update_fallback(&mut self, now: Duration) -> bool {
        let reason = self.input_fallback(now).or_else(|| {
            self.awaiting.and_then(|(step, at)| {
                let age_ms = now.saturating_sub(at).as_secs_f64() * 1e3;
                (age_ms > self.p.max_command_age_ms)
                    .then_some(Fallback::PolicySilent { step, age_ms })
            })
        });
        match (&self.fallback, reason) {
            (None, Some(r)) => {
                self.counts.fallbacks += 1;
                self.events.push(BridgeEvent::FallbackStarted(r.clone()));
                self.fallback = Some(r);
            }
            (Some(_), None) => {
                self.events.push(BridgeEvent::Recovered);
                self.fallback = None;
            }
            (Some(_), Some(r)) => self.fallback = Some(r),
            (None, None) => {}
        }
        self.fallback.is_some()
    }

    /// A periodic check (every 25 ms in the node): the fallback brake while
    /// the inputs or the policy fail; the last command's plan action while
    /// an answer is later than that command covers; else nothing (the
    /// policy commands).
    pub fn tick(&mut self, now: Duration) -> Option<VehicleCommand> {
        if !self.update_fallback(now) {
            return self.plan_continuation(now);
        }
        self.counts.fallback_commands += 1;
        self.last_action = ControlCommand::BRAKE;
        Some(self.brake(true))
    }
}

/// A pedestrian at road (x, y) moving (vx, vy): crossing when it moves
/// across more than along the road or stands (from the curb on its side),
/// else walking along.
fn pedestrian(
    x: f64,
    y: f64,
    vx: f64,
    vy: f64,
    standing: f64,
    near: f64,
    far: f64,
) -> ScenePedestrian {
    let mut p = ScenePedestrian {
        x: x as f32,
        y: y as f32,
        vx: vx as f32,
        vy: vy as f32,
        observed: true,
        ..ScenePedestrian::default()
    };
    let towards_far = (far - near).signum();
    if vx.abs() > vy.abs() && vx.abs() > standing {
        p.line = p.y;
        if vx > 0.0 {
            p.motion = ScenePedestrian::ALONG_WITH_TRAFFIC;
            p.speed = vx as f32;
        } else {
            p.motion = ScenePedestrian::ALONG_AGAINST_TRAFFIC;
            p.speed = -vx as f32;
        }
    } else {
        p.line = p.x;
        let from_near = if vy.abs() > standing {
            vy * towards_far > 0.0
        } else {
            (y - near).abs() <= (y - far).abs()
        };
        if from_near {
            p.motion = ScenePedestrian::CROSSING_FROM_NEAR;
            p.speed = (vy * towards_far) as f32;
        } else {
            p.motion = ScenePedestrian::CROSSING_FROM_FAR;
            p.speed = (-vy * towards_far) as f32;
        }
    }
    p
}

/// Moves a pedestrian `lag_s` ahead along its motion: a crossing one in y,
/// a walker along the road in x (its other coordinate is its line).
fn predict(p: &mut ScenePedestrian, lag_s: f64) {
    if p.motion == ScenePedestrian::CROSSING_FROM_NEAR
        || p.motion == ScenePedestrian::CROSSING_FROM_FAR
    {
        p.y = (p.y as f64 + p.vy as f64 * lag_s) as f32;
    } else {
        p.x = (p.x as f64 + p.vx as f64 * lag_s) as f32;
    }
}

/// The road-frame box around a vehicle's footprint at (x, y), rotated by
/// `rel_yaw` from the path.
fn footprint(x: f64, y: f64, rel_yaw: f64, length: f64, width: f64) -> OccluderMsg {
    let (c, s) = (rel_yaw.cos().abs(), rel_yaw.sin().abs());
    let half_x = (length * c + width * s) / 2.0;
    let half_y = (length * s + width * c) / 2.0;
    OccluderMsg {
        x_min: (x - half_x) as f32,
        x_max: (x + half_x) as f32,
        y_min: (y - half_y) as f32,
        y_max: (y + half_y) as f32,
    }
}

/// The lifecycle's configure: the scenario's road and car parameters.
pub fn configure(p: &BridgeParams) -> anyhow::Result<crate::lifecycle::Configured<BridgeCore>> {
    let cfg = crate::models::load_node_scenario(&p.scenario_file, p.test_speed_kmh)?;
    Ok(crate::lifecycle::Configured {
        core: BridgeCore::new(p.clone(), cfg),
        models: Vec::new(),
    })
}
