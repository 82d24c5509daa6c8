//! Odometry in → vehicle command out, in real time, as a vehicle sees the
//! suite through `lkmrl-vehicle-bridge` (bridge → inference and policy →
//! bridge). Every 50 ms it publishes an Autoware `PredictedObjects` (one
//! pedestrian who starts crossing at the scenario's crossing after 10
//! steps), then 10 ms later the `nav_msgs/Odometry` that makes the step's
//! scene, and records the time until the first `autoware_control_msgs/Control`
//! after it; it drives its car on those commands. Each drive ends at the
//! destination (or after 200 steps) and the next starts with the odometry
//! stamp going back, which the bridge takes as a new episode; the first two
//! steps of each drive are not timed (the bridge drops its objects on the
//! time jump, so the next objects, not the odometry, make the first scene).
//! Used by
//! `nodes/benches/vehicle_latency.sh`; loopback-only participant.
//!
//! With `--trace` it also subscribes to the suite's own topics and reports
//! when the step's `scene`, belief array and policy command reached it
//! (the extra readers add work to every writer: the headline figures are
//! from runs without it).
//!
//! ```sh
//! cargo run --release -p lkmrl-nodes --example vehicle_latency_probe -- \
//!     --domain-id 96 --samples 1000 [--json out.json] [--trace]
//! ```
//! Prints p5/p50/p90/p99/max of the odometry → command time (µs).

use clap::Parser;
use futures::stream;
use futures::{FutureExt, StreamExt};
use lkmrl_msgs::autoware_control_msgs::Control;
use lkmrl_msgs::autoware_perception_msgs::{
    ObjectClassification, PredictedObject, PredictedObjects,
};
use lkmrl_msgs::geometry_msgs::Quaternion;
use lkmrl_msgs::nav_msgs::Odometry;
use lkmrl_msgs::{ControlCommand, Header, PedestrianBeliefArray, Scene, Time};
use lkmrl_nodes::report::percentile;
use lkmrl_nodes::ros::{self, DdsOptions};
use lkmrl_nodes::runtime::NodeHandle;
use lkmrl_nodes::LkTopic;
use lkmrl_sim::ScenarioConfig;
use std::pin::pin;
use std::time::{Duration, Instant};

const ODOMETRY: &str = "/localization/kinematic_state";
const OBJECTS: &str = "/perception/object_recognition/objects";
const CONTROL: &str = "/control/command/control_cmd";
const PERIOD: Duration = Duration::from_millis(50);
/// Objects this long before the odometry of the same stamp.
const OBJECTS_LEAD: Duration = Duration::from_millis(10);
const MAX_DRIVE_STEPS: u32 = 200;
const PED_SPEED: f64 = 1.4;
/// The first step of a drive timed (see the module docs).
const TIMED_FROM: u32 = 2;

/// Odometry in → vehicle command out through the vehicle bridge, at 20 Hz.
#[derive(Debug, Parser)]
struct Args {
    /// DDS domain of the suite.
    #[arg(long = "domain-id", default_value_t = 96)]
    domain: u16,
    /// Timed steps to collect (whole drives are run).
    #[arg(long, default_value_t = 1000)]
    samples: usize,
    /// Also write the report to this file.
    #[arg(long)]
    json: Option<String>,
    /// Also time the step's scene, belief array and policy command.
    #[arg(long)]
    trace: bool,
}

fn header(t: f64) -> Header {
    Header::new(Time::from_secs_f64(t), "map")
}

fn odometry(t: f64, x: f64, v: f64) -> Odometry {
    let mut o = Odometry {
        header: header(t),
        child_frame_id: "base_link".into(),
        ..Odometry::default()
    };
    o.pose.pose.position.x = x;
    o.pose.pose.orientation.w = 1.0;
    o.twist.twist.linear.x = v;
    o
}

/// The pedestrian at map (`x`, `y`) walking +y at `vy` (its heading, so
/// its own-frame twist is +x).
fn objects(t: f64, x: f64, y: f64, vy: f64, radius: f64) -> PredictedObjects {
    let mut o = PredictedObject::default();
    o.object_id.uuid = [7; 16];
    o.existence_probability = 1.0;
    o.classification = vec![ObjectClassification {
        label: ObjectClassification::PEDESTRIAN,
        probability: 0.9,
    }];
    let k = &mut o.kinematics;
    k.initial_pose_with_covariance.pose.position.x = x;
    k.initial_pose_with_covariance.pose.position.y = y;
    let half = std::f64::consts::FRAC_PI_4;
    k.initial_pose_with_covariance.pose.orientation = Quaternion {
        x: 0.0,
        y: 0.0,
        z: half.sin(),
        w: half.cos(),
    };
    k.initial_twist_with_covariance.twist.linear.x = vy;
    o.shape.dimensions.x = 2.0 * radius;
    o.shape.dimensions.y = 2.0 * radius;
    PredictedObjects {
        header: header(t),
        objects: vec![o],
    }
}

#[derive(Default)]
struct Tally {
    timed: Vec<f64>,
    /// With `--trace`: odometry → the step's scene, belief array, policy
    /// command at the probe (µs).
    scene: Vec<f64>,
    belief: Vec<f64>,
    command: Vec<f64>,
    unanswered: usize,
    drives: usize,
    extra_commands: usize,
}

fn main() -> anyhow::Result<()> {
    lkmrl_nodes::ros::prepare_environment();
    let a = Args::parse();
    let dds = DdsOptions::resolve(Some(a.domain), true, None)?;
    let mut handle = NodeHandle::create(&dds, "/lkmrl", "vehicle_latency_probe")?;
    let node = handle.node_mut();
    let objects_pub = ros::create_topic_publisher::<PredictedObjects>(node, "/", OBJECTS, 10)?;
    let odom_pub = ros::create_topic_publisher::<Odometry>(node, "/", ODOMETRY, 10)?;
    let control_sub = ros::create_topic_subscription::<Control>(node, "/", CONTROL, 10)?;
    let traced = if a.trace {
        Some((
            ros::create_subscription::<Scene>(node, LkTopic::Scene, 10)?,
            ros::create_subscription::<PedestrianBeliefArray>(
                node,
                LkTopic::PedestrianBeliefs,
                10,
            )?,
            ros::create_subscription::<ControlCommand>(node, LkTopic::ControlCommand, 10)?,
        ))
    } else {
        None
    };
    let cfg = ScenarioConfig::default();
    // The bridge's default path: map (0, 0) heading +x, so road x = map x
    // and road y = lane_center_y + map y.
    let lane_y = f64::from(cfg.car.lane_center_y);
    let near_curb = f64::from(cfg.pedestrian.start_y) - lane_y;
    let dt = f64::from(cfg.dt);
    let tally = handle.run(|node| async {
        let mut controls = pin!(control_sub.async_stream());
        // Arrival times of the traced topics, as one stream of indices.
        let mut traces = match &traced {
            Some((scenes, beliefs, commands)) => stream::select(
                stream::select(
                    scenes.async_stream().map(|_| 0),
                    beliefs.async_stream().map(|_| 1),
                ),
                commands.async_stream().map(|_| 2),
            )
            .boxed_local(),
            None => stream::pending().boxed_local(),
        }
        .fuse();
        let started = Instant::now();
        while node.subscription_count(ODOMETRY) == 0
            || node.subscription_count(OBJECTS) == 0
            || node.publisher_count(CONTROL) == 0
        {
            anyhow::ensure!(
                started.elapsed() < Duration::from_secs(30),
                "no vehicle bridge on domain {}",
                a.domain
            );
            smol::Timer::after(Duration::from_millis(50)).await;
        }
        // The bridge's fallback brake (before any input) proves its writer
        // reaches us.
        let first = controls.next().map(|_| ());
        let mut first = pin!(first.fuse());
        let mut timeout = pin!(FutureExt::fuse(smol::Timer::after(Duration::from_secs(30))));
        futures::select_biased! {
            _ = first => {}
            _ = timeout => anyhow::bail!("no command from the bridge within 30 s"),
        }
        smol::Timer::after(Duration::from_millis(500)).await;
        let mut tally = Tally::default();
        let mut next = Instant::now() + PERIOD;
        while tally.timed.len() < a.samples {
            tally.drives += 1;
            let (mut x, mut v, mut ped_y) = (0.0f64, 10.0f64, near_curb);
            for k in 0..MAX_DRIVE_STEPS {
                let t = 1.0 + f64::from(k) * dt;
                let walking = k >= 10;
                if walking {
                    ped_y += PED_SPEED * dt;
                }
                let vy = if walking { PED_SPEED } else { 0.0 };
                let msg = objects(
                    t,
                    f64::from(cfg.pedestrian.crossing_x),
                    ped_y,
                    vy,
                    f64::from(cfg.pedestrian.radius),
                );
                smol::Timer::at(next - OBJECTS_LEAD).await;
                ros::publish_to(&objects_pub, OBJECTS, msg).await;
                smol::Timer::at(next).await;
                // Commands still in flight from the last step are not this one's.
                while let Some(Some(_)) = controls.next().now_or_never() {
                    tally.extra_commands += 1;
                }
                while let Some(Some(_)) = traces.next().now_or_never() {}
                let sent = Instant::now();
                ros::publish_to(&odom_pub, ODOMETRY, odometry(t, x, v)).await;
                next += PERIOD;
                let mut deadline = pin!(FutureExt::fuse(smol::Timer::at(next - OBJECTS_LEAD)));
                let mut arrived = [None; 3];
                let got = loop {
                    futures::select_biased! {
                        r = controls.select_next_some() => {
                            break r.ok().map(|(c, _)| (sent.elapsed(), c));
                        }
                        i = traces.select_next_some() => {
                            arrived[i].get_or_insert(sent.elapsed());
                        }
                        _ = deadline => break None,
                    }
                };
                let us = |d: Duration| d.as_secs_f64() * 1e6;
                if k >= TIMED_FROM {
                    let lists = [&mut tally.scene, &mut tally.belief, &mut tally.command];
                    for (list, at) in lists.into_iter().zip(arrived) {
                        list.extend(at.map(us));
                    }
                }
                match got {
                    Some((latency, c)) => {
                        if k >= TIMED_FROM {
                            tally.timed.push(us(latency));
                        }
                        let a = f64::from(c.longitudinal.acceleration);
                        v = (v + a * dt).max(0.0);
                        x += v * dt;
                    }
                    None if k >= TIMED_FROM => tally.unanswered += 1,
                    None => {}
                }
                if x > f64::from(cfg.car.destination_x) {
                    break;
                }
            }
        }
        Ok(tally)
    })?;
    let quantiles = |t: &[f64]| {
        let q = |p: f64| percentile(t, p);
        serde_json::json!({
            "n": t.len(),
            "p5": q(0.05), "p50": q(0.5), "p90": q(0.9), "p99": q(0.99),
            "max": t.iter().copied().fold(f64::NAN, f64::max),
        })
    };
    let mut report = serde_json::json!({
        "drives": tally.drives,
        "unanswered": tally.unanswered,
        "extra_commands": tally.extra_commands,
        "odometry_to_command_us": quantiles(&tally.timed),
    });
    if a.trace {
        report["odometry_to_scene_us"] = quantiles(&tally.scene);
        report["odometry_to_belief_us"] = quantiles(&tally.belief);
        report["odometry_to_policy_command_us"] = quantiles(&tally.command);
    }
    println!("{}", serde_json::to_string(&report)?);
    if let Some(path) = a.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")?;
    }
    Ok(())
}
