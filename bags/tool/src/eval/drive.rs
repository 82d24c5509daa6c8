//! A vehicle drive: a bag of the vehicle's own messages (`nav_msgs/Odometry`,
//! an object list, optionally the ego `nav_msgs/Path` and the command the
//! vehicle got), as any rosbag2 recorder writes them. The messages go, in
//! log-time order, through the vehicle bridge's core (`lkmrl-vehicle-bridge`'s
//! logic, with its parameters); each scene it builds is replayed at once
//! through the inference and policy cores, and the decision goes back
//! through the bridge core as the vehicle command, as on the vehicle (the
//! next scene carries the policy's last action). The bridge's own checks run
//! at every message's log time (the node checks every 25 ms).
//!
//! The topics are found by type: the one `nav_msgs/msg/Odometry` topic, the
//! one `PredictedObjects` or `Detection3DArray` topic (whose type sets
//! `objects_type`), and optionally a `nav_msgs/msg/Path` and a `Control` or
//! `AckermannDriveStamped` topic. When a type has several topics, the
//! bridge's topic parameter names the one to use.

use super::report::StepTrace;
use super::{
    replay_step, trace, BeliefFeed, EpisodeData, EpisodeEval, EpisodeStats, EvalCliOptions,
    Geometry, Recording, Replay, Truth,
};
use anyhow::{bail, Result};
use lkmrl_bags::{BagReader, Connection};
use lkmrl_msgs::ackermann_msgs::AckermannDriveStamped;
use lkmrl_msgs::autoware_control_msgs::Control;
use lkmrl_msgs::autoware_perception_msgs::PredictedObjects;
use lkmrl_msgs::nav_msgs::{Odometry, Path};
use lkmrl_msgs::vision_msgs::Detection3DArray;
use lkmrl_msgs::{ControlCommand, RosMessage};
use lkmrl_nodes::bridge_core::{
    BridgeCore, BridgeCounts, BridgeParams, ObjectList, VehicleCommand,
};
use lkmrl_nodes::logging::LogBudget;
use lkmrl_sim::ScenarioConfig;
use lkmrl_stats::Proportion;
use serde::Serialize;
use std::time::Duration;

/// Replayed and recorded vehicle commands agree when their speed and
/// acceleration differ by at most this (m/s, m/s²): both are float32
/// computed from the same odometry, so they agree exactly unless the
/// decision differs.
const COMMAND_TOLERANCE: f32 = 1e-4;

/// The drive's topics in a bag.
#[derive(Debug, Clone)]
pub(super) struct DriveTopics {
    odometry: String,
    objects: String,
    vision: bool,
    path: Option<String>,
    /// The recorded vehicle command topic, and whether it is Ackermann.
    command: Option<(String, bool)>,
}

impl DriveTopics {
    /// The drive topics of `bag`, `None` when it has no odometry and object
    /// list; an error when a type's topic is ambiguous.
    pub(super) fn find(bag: &BagReader, p: &BridgeParams) -> Result<Option<Self>> {
        let pick = |types: &[&str], wanted: &str| -> Result<Option<&Connection>> {
            let found: Vec<&Connection> = bag
                .connections()
                .iter()
                .filter(|c| {
                    let t = lkmrl_bags::types::normalize_type_name(&c.type_name);
                    types.contains(&t.as_str())
                })
                .collect();
            match found.as_slice() {
                [] => Ok(None),
                [one] => Ok(Some(one)),
                many => match many.iter().find(|c| c.topic == wanted) {
                    Some(c) => Ok(Some(c)),
                    None => bail!(
                        "{} topics of type {} ({}) and none is the bridge's `{wanted}`: \
                         name the drive's topic with --bridge-param topics.…:=NAME",
                        many.len(),
                        types.join(" or "),
                        many.iter()
                            .map(|c| c.topic.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                },
            }
        };
        let t = &p.topics;
        let odometry = pick(&[Odometry::ROS_TYPE], &t.odometry)?;
        let objects = pick(
            &[PredictedObjects::ROS_TYPE, Detection3DArray::ROS_TYPE],
            &t.objects,
        )?;
        let (Some(odometry), Some(objects)) = (odometry, objects) else {
            return Ok(None);
        };
        let is =
            |c: &Connection, ty: &str| lkmrl_bags::types::normalize_type_name(&c.type_name) == ty;
        let wanted_command = if p.output_type == "ackermann" {
            &t.ackermann
        } else {
            &t.control
        };
        let command = pick(
            &[Control::ROS_TYPE, AckermannDriveStamped::ROS_TYPE],
            wanted_command,
        )?;
        Ok(Some(DriveTopics {
            odometry: odometry.topic.clone(),
            objects: objects.topic.clone(),
            vision: is(objects, Detection3DArray::ROS_TYPE),
            path: pick(&[Path::ROS_TYPE], &t.path)?.map(|c| c.topic.clone()),
            command: command.map(|c| (c.topic.clone(), is(c, AckermannDriveStamped::ROS_TYPE))),
        }))
    }
}

/// What the drive replay adds to the report.
#[derive(Debug, Clone, Serialize)]
pub struct DriveEval {
    pub odometry_topic: String,
    pub objects_topic: String,
    pub command_topic: Option<String>,
    /// The bridge core's totals over the drive (inputs taken and refused,
    /// scenes built, objects dropped, fallbacks).
    pub bridge: BridgeCounts,
    /// Vehicle commands the replay gave: the policy's, forwarded.
    pub vehicle_commands: u64,
    /// The bridge's own brakes (inputs not usable at a check).
    pub fallback_commands: u64,
    /// Commands on the recorded command topic.
    pub recorded_vehicle_commands: u64,
    /// Scenes with a forwarded replayed command and a recorded command
    /// after the scene (before the next one).
    pub vehicle_commands_compared: u64,
    /// Of those, the ones within 1e-4 in speed and acceleration.
    pub vehicle_commands_agreeing: u64,
    pub vehicle_agreement: Option<f64>,
    pub vehicle_agreement_ci: Option<(f64, f64)>,
}

/// A recorded or replayed vehicle command in the recorded message's terms:
/// Control's (velocity, acceleration), Ackermann's (speed, |acceleration|).
#[derive(Debug, Clone, Copy)]
struct Longitudinal {
    speed: f32,
    acceleration: f32,
}

impl Longitudinal {
    fn of(cmd: &VehicleCommand, ackermann: bool) -> Self {
        Longitudinal {
            speed: cmd.velocity,
            acceleration: if ackermann {
                cmd.acceleration.abs()
            } else {
                cmd.acceleration
            },
        }
    }

    fn agrees(&self, other: &Longitudinal) -> bool {
        (self.speed - other.speed).abs() <= COMMAND_TOLERANCE
            && (self.acceleration - other.acceleration).abs() <= COMMAND_TOLERANCE
    }
}

enum DriveMessage {
    // Boxed: an odometry (two 36-value covariances) is 10 times the others.
    Odometry(Box<Odometry>),
    Objects(ObjectList),
    Path(Path),
    Command(Longitudinal),
}

/// The drive's replayed episodes (a new one after an odometry time jump
/// backwards, as the bridge numbers them), its commands and totals.
pub(super) struct DriveReplay {
    pub(super) episodes: Vec<(EpisodeEval, Vec<StepTrace>)>,
    pub(super) commands: Vec<ControlCommand>,
    pub(super) eval: DriveEval,
    /// Messages read.
    pub(super) messages: u64,
}

/// The episode being replayed.
struct Current {
    id: u32,
    data: EpisodeData,
    stats: EpisodeStats,
    traces: Vec<StepTrace>,
}

impl Current {
    fn new(id: u32) -> Self {
        Current {
            id,
            data: EpisodeData::default(),
            stats: EpisodeStats::new(),
            traces: Vec::new(),
        }
    }

    fn finish(self, truth: &Truth) -> (EpisodeEval, Vec<StepTrace>) {
        let steps = self.data.steps().len();
        let sim_duration_s = self.traces.last().map_or(0.0, |t| t.t);
        let eval = self.stats.finish(
            self.id,
            &self.data,
            steps,
            truth.name.clone(),
            sim_duration_s,
        );
        (eval, self.traces)
    }
}

fn read_messages(bag: &BagReader, topics: &DriveTopics) -> Result<Vec<(u64, DriveMessage)>> {
    let mut wanted = vec![topics.odometry.clone(), topics.objects.clone()];
    wanted.extend(topics.path.clone());
    wanted.extend(topics.command.as_ref().map(|(t, _)| t.clone()));
    let mut out = Vec::new();
    let mut index = 0u64;
    bag.for_each_message::<anyhow::Error, _>(Some(&wanted), |m| {
        index += 1;
        let (c, data) = (m.connection, m.data);
        let topic = c.topic.as_str();
        let msg = if topic == topics.odometry {
            DriveMessage::Odometry(Box::new(bag.decode(c, data, index)?))
        } else if topic == topics.objects {
            DriveMessage::Objects(if topics.vision {
                ObjectList::Vision(bag.decode(c, data, index)?)
            } else {
                ObjectList::Autoware(bag.decode(c, data, index)?)
            })
        } else if topics.path.as_deref() == Some(topic) {
            DriveMessage::Path(bag.decode(c, data, index)?)
        } else {
            DriveMessage::Command(match topics.command {
                Some((_, true)) => {
                    let a: AckermannDriveStamped = bag.decode(c, data, index)?;
                    Longitudinal {
                        speed: a.drive.speed,
                        acceleration: a.drive.acceleration,
                    }
                }
                _ => {
                    let a: Control = bag.decode(c, data, index)?;
                    Longitudinal {
                        speed: a.longitudinal.velocity,
                        acceleration: a.longitudinal.acceleration,
                    }
                }
            })
        };
        out.push((m.log_time, msg));
        Ok(())
    })?;
    // Files may store chunks out of order; arrival order is log-time order
    // (a stable sort keeps a recorder's order on equal times).
    out.sort_by_key(|(t, _)| *t);
    Ok(out)
}

/// Replays the drive in `bag` (see the module docs).
pub(super) fn replay(
    bag: &BagReader,
    topics: &DriveTopics,
    mut bridge_params: BridgeParams,
    scenario: &ScenarioConfig,
    r: &mut Replay,
    g: &Geometry,
    o: &EvalCliOptions,
) -> Result<DriveReplay> {
    if o.oracle || o.belief_source == super::BeliefSource::Recorded {
        bail!(
            "a vehicle drive has no recorded beliefs or true pedestrian models: \
             evaluate it with the replayed belief (no --oracle, --belief-source replayed)"
        );
    }
    bridge_params.objects_type = if topics.vision { "vision" } else { "autoware" }.into();
    let messages = read_messages(bag, topics)?;
    let origin = messages.first().map_or(0, |(t, _)| *t);
    let clock = |t: u64| Duration::from_nanos(t.saturating_sub(origin));
    let rec = Recording {
        episodes: Vec::new(),
        beliefs: Vec::new(),
        track_beliefs: Vec::new(),
        origin,
        messages: messages.len() as u64,
    };
    let ackermann = topics.command.as_ref().is_some_and(|(_, a)| *a);
    let hypotheses = r.policy.hypotheses().to_vec();
    let truth = Truth::of(&EpisodeData::default(), &hypotheses);
    let mut bridge = BridgeCore::new(bridge_params, scenario.clone());
    let mut feed = BeliefFeed::default();
    let mut refused = LogBudget::per_second(5);
    let mut episodes = Vec::new();
    let mut commands = Vec::new();
    let mut current: Option<Current> = None;
    // (log time of each scene, the command forwarded for it) and the
    // recorded commands.
    let mut replayed: Vec<(u64, Option<Longitudinal>)> = Vec::new();
    let mut recorded: Vec<(u64, Longitudinal)> = Vec::new();
    let mut fallback_commands = 0u64;
    for (t, message) in messages {
        let now = clock(t);
        if bridge.tick(now).is_some() {
            fallback_commands += 1;
        }
        let scene = match message {
            DriveMessage::Odometry(m) => bridge.on_odometry(&m, now),
            DriveMessage::Objects(m) => bridge.on_objects(&m, now),
            DriveMessage::Path(m) => bridge.on_path(&m).map(|()| None),
            DriveMessage::Command(c) => {
                recorded.push((t, c));
                Ok(None)
            }
        };
        for event in bridge.drain_events() {
            tracing::debug!("drive at {:.3} s: {event}", now.as_secs_f64());
        }
        let scene = match scene {
            Ok(s) => s,
            Err(e) => {
                refused.warn(format_args!("drive at {:.3} s: {e}", now.as_secs_f64()));
                None
            }
        };
        let Some(scene) = scene else { continue };
        let ep = match current.take() {
            Some(c) if c.id == scene.episode_id => c,
            previous => {
                episodes.extend(previous.map(|c| c.finish(&truth)));
                Current::new(scene.episode_id)
            }
        };
        let ep = current.insert(ep);
        let step = scene.step;
        // The bridge publishes the scene first, then the observation.
        let observation = bridge.observation_for(&scene);
        ep.data.seen_at(t);
        ep.data.scenes.insert(step, (t, scene));
        if let Some(obs) = observation {
            ep.data.observations.insert(step, (t + 1, obs));
        }
        let Some(s) = replay_step(step, &ep.data, &rec, &mut feed, r, o, &truth)? else {
            replayed.push((t, None));
            continue;
        };
        ep.stats.add(&s, &ep.data, &truth, &hypotheses, g);
        ep.traces.push(trace(&s, &ep.data, g, &hypotheses));
        let command = s.command;
        tracing::debug!(
            "scene {step}: {:?} (probabilities {:?}{})",
            s.decision.action(),
            command.action_probabilities,
            if command.override_reason.is_empty() {
                String::new()
            } else {
                format!("; {}", command.override_reason)
            }
        );
        let forwarded = bridge.on_command(&command, now);
        replayed.push((t, forwarded.map(|vc| Longitudinal::of(&vc, ackermann))));
        commands.push(command);
    }
    episodes.extend(current.map(|c| c.finish(&truth)));
    let agreement = compare(&replayed, &recorded);
    let counts = *bridge.counts();
    Ok(DriveReplay {
        episodes,
        commands,
        messages: rec.messages,
        eval: DriveEval {
            odometry_topic: topics.odometry.clone(),
            objects_topic: topics.objects.clone(),
            command_topic: topics.command.as_ref().map(|(t, _)| t.clone()),
            bridge: counts,
            vehicle_commands: replayed.iter().filter(|(_, c)| c.is_some()).count() as u64,
            fallback_commands,
            recorded_vehicle_commands: recorded.len() as u64,
            vehicle_commands_compared: agreement.n,
            vehicle_commands_agreeing: agreement.k,
            vehicle_agreement: (agreement.n > 0).then(|| agreement.rate()),
            vehicle_agreement_ci: (agreement.n > 0).then(|| agreement.wilson95()),
        },
    })
}

/// Each replayed command against the first recorded one logged at or after
/// its scene and before the next scene's (the vehicle's answer to that
/// scene); scenes without one are not compared.
fn compare(
    replayed: &[(u64, Option<Longitudinal>)],
    recorded: &[(u64, Longitudinal)],
) -> Proportion {
    let mut result = Proportion::default();
    for (i, (t, cmd)) in replayed.iter().enumerate() {
        let Some(cmd) = cmd else { continue };
        let next_scene = replayed.get(i + 1).map_or(u64::MAX, |(tn, _)| *tn);
        let first = recorded.partition_point(|(tr, _)| tr < t);
        if let Some((_, rec)) = recorded.get(first).filter(|(tr, _)| *tr < next_scene) {
            if !cmd.agrees(rec) {
                tracing::debug!("scene {i}: replayed {cmd:?}, recorded {rec:?}");
            }
            result = result.pooled(Proportion::new(u64::from(cmd.agrees(rec)), 1));
        }
    }
    result
}
