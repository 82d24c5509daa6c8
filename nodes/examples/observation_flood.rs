//! An observation flood: publishes valid observations of one episode to
//! `observation` as fast as one ros2-client publisher can (RELIABLE,
//! KEEP_LAST 10, like the nodes), for a given time, then prints what it
//! held as JSON: `{"published", "unpublished", "seconds", "rate",
//! "per_second": [...]}`. Used by tests/test_load.py.
//!
//! ```sh
//! cargo run --release -p lkmrl-nodes --example observation_flood -- \
//!     --domain-id 90 --seconds 60 --episode 1 --subscribers 2
//! ```
//! The values follow one scenario episode with the car cruising (repeated
//! when it ends, the step counting on), so every observation is valid and
//! each is the next step. Loopback-only participant.

use lkmrl_msgs::{Header, Observation, Time};
use lkmrl_nodes::ros::{self, DdsOptions};
use lkmrl_nodes::runtime::NodeHandle;
use lkmrl_nodes::LkTopic;
use lkmrl_sim::{Action, Env, ScenarioConfig};
use std::time::{Duration, Instant};

struct Args {
    domain: u16,
    seconds: f64,
    episode: u32,
    subscribers: usize,
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        domain: 90,
        seconds: 60.0,
        episode: 1,
        subscribers: 2,
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut v = || it.next().ok_or(format!("{k} needs a value"));
        match k.as_str() {
            "--domain-id" => a.domain = v()?.parse().map_err(|e| format!("{e}"))?,
            "--seconds" => a.seconds = v()?.parse().map_err(|e| format!("{e}"))?,
            "--episode" => a.episode = v()?.parse().map_err(|e| format!("{e}"))?,
            "--subscribers" => a.subscribers = v()?.parse().map_err(|e| format!("{e}"))?,
            other => return Err(format!("unknown argument {other}")),
        }
    }
    Ok(a)
}

/// The observations of one episode with the car cruising.
fn episode_values() -> Vec<[f32; 12]> {
    let cfg = ScenarioConfig::default();
    let mut env = Env::new(&cfg);
    let mut values = vec![env.reset(7)];
    while env
        .step(Action::Cruise, Action::Decelerate)
        .outcome
        .is_none()
    {
        values.push(env.observation());
    }
    values
}

fn main() -> anyhow::Result<()> {
    ros::prepare_environment();
    let a = parse().map_err(|e| anyhow::anyhow!(e))?;
    let dds = DdsOptions::resolve(Some(a.domain), true, None)?;
    let values = episode_values();
    let mut handle = NodeHandle::create(&dds, "/lkmrl", "observation_flood")?;
    let obs_pub =
        ros::create_publisher::<Observation>(handle.node_mut(), LkTopic::Observation, 10)?;
    let topic = LkTopic::Observation.full_name("/lkmrl");
    let (published, unpublished, seconds, per_second) = handle.run(|node| async {
        let started = Instant::now();
        while node.subscription_count(&topic) < a.subscribers {
            anyhow::ensure!(
                started.elapsed() < Duration::from_secs(30),
                "fewer than {} observation subscribers on domain {}",
                a.subscribers,
                a.domain
            );
            smol::Timer::after(Duration::from_millis(50)).await;
        }
        smol::Timer::after(Duration::from_millis(500)).await;
        let (mut published, mut unpublished) = (0u64, 0u64);
        let mut per_second = Vec::new();
        let t0 = Instant::now();
        let length = Duration::from_secs_f64(a.seconds);
        let mut next_second = t0 + Duration::from_secs(1);
        let mut this_second = 0u64;
        let mut step = 0u32;
        while t0.elapsed() < length {
            let v = &values[step as usize % values.len()];
            let msg =
                Observation::from_values(Header::new(Time::now(), "road"), a.episode, step, v);
            if ros::publish(&obs_pub, LkTopic::Observation, msg).await {
                published += 1;
                this_second += 1;
            } else {
                unpublished += 1;
            }
            step += 1;
            if step.is_multiple_of(1024) {
                // Let the node's spinner (graph events) run now and then.
                smol::future::yield_now().await;
            }
            if Instant::now() >= next_second {
                per_second.push(this_second);
                this_second = 0;
                next_second += Duration::from_secs(1);
            }
        }
        Ok((
            published,
            unpublished,
            t0.elapsed().as_secs_f64(),
            per_second,
        ))
    })?;
    let report = serde_json::json!({
        "published": published,
        "unpublished": unpublished,
        "seconds": seconds,
        "rate": published as f64 / seconds,
        "per_second": per_second,
    });
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
