//! End-to-end decision latency through DDS, as a client sees it: publishes
//! one observation, waits for the control command of that (episode, step),
//! records the round trip, repeats. Used by `nodes/benches/latency.sh`
//! against our policy node and against the rclpy relay baseline.
//!
//! ```sh
//! cargo run --release -p lkmrl-nodes --example latency_probe -- \
//!     --domain-id 90 --samples 2000 --warmup 200 [--json out.json] [--label ours] [--enclave /lkmrl/bridge --node-name bridge]
//! ```
//! Prints p50/p99/mean/max of the round trip (µs) and of the responder's own
//! `decision_latency_us`. Loopback-only participant.

use futures::{FutureExt, StreamExt};
use lkmrl_msgs::{ControlCommand, Header, Observation, Time};
use lkmrl_nodes::report::percentile;
use lkmrl_nodes::ros::{self, DdsOptions};
use lkmrl_nodes::runtime::NodeHandle;
use lkmrl_nodes::LkTopic;
use lkmrl_sim::{Action, Env, ScenarioConfig};
use std::pin::pin;
use std::time::{Duration, Instant};

struct Args {
    domain: u16,
    samples: usize,
    warmup: usize,
    json: Option<String>,
    label: String,
    timeout_ms: u64,
    /// DDS Security enclave (with ROS_SECURITY_ENABLE=true).
    enclave: Option<String>,
    /// Node name in /lkmrl (with security: one the enclave's permissions
    /// name, e.g. `bridge` for the enclave /lkmrl/bridge).
    node_name: String,
}

fn parse() -> Result<Args, String> {
    let mut a = Args {
        domain: 90,
        samples: 2000,
        warmup: 200,
        json: None,
        label: "probe".into(),
        timeout_ms: 1000,
        enclave: None,
        node_name: "latency_probe".into(),
    };
    let mut it = std::env::args().skip(1);
    while let Some(k) = it.next() {
        let mut v = || it.next().ok_or(format!("{k} needs a value"));
        match k.as_str() {
            "--domain-id" => a.domain = v()?.parse().map_err(|e| format!("{e}"))?,
            "--samples" => a.samples = v()?.parse().map_err(|e| format!("{e}"))?,
            "--warmup" => a.warmup = v()?.parse().map_err(|e| format!("{e}"))?,
            "--json" => a.json = Some(v()?),
            "--label" => a.label = v()?,
            "--timeout-ms" => a.timeout_ms = v()?.parse().map_err(|e| format!("{e}"))?,
            "--enclave" => a.enclave = Some(v()?),
            "--node-name" => a.node_name = v()?,
            other => return Err(format!("unknown argument {other}")),
        }
    }
    Ok(a)
}

fn stats(v: &[f64]) -> serde_json::Value {
    let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
    serde_json::json!({
        "n": v.len(),
        "p50_us": percentile(v, 0.5),
        "p99_us": percentile(v, 0.99),
        "mean_us": mean,
        "max_us": v.iter().copied().fold(f64::NAN, f64::max),
    })
}

fn main() -> anyhow::Result<()> {
    lkmrl_nodes::ros::prepare_environment();
    let a = parse().map_err(|e| anyhow::anyhow!(e))?;
    let dds = DdsOptions::resolve(Some(a.domain), true, a.enclave.as_deref())?;
    let mut handle = NodeHandle::create(&dds, "/lkmrl", &a.node_name)?;
    let node = handle.node_mut();
    let obs_pub = ros::create_publisher::<Observation>(node, LkTopic::Observation, 10)?;
    let cmd_sub = ros::create_subscription::<ControlCommand>(node, LkTopic::ControlCommand, 10)?;
    // A realistic observation sequence: the scenario with the car cruising.
    let cfg = ScenarioConfig::default();
    let mut env = Env::new(&cfg);
    let result = handle.run(|node| async {
        let mut cmds = pin!(cmd_sub.async_stream());
        let started = Instant::now();
        while node.subscription_count(&LkTopic::Observation.full_name("/lkmrl")) == 0
            || node.publisher_count(&LkTopic::ControlCommand.full_name("/lkmrl")) == 0
        {
            anyhow::ensure!(
                started.elapsed() < Duration::from_secs(30),
                "no responder on domain {}",
                a.domain
            );
            smol::Timer::after(Duration::from_millis(50)).await;
        }
        smol::Timer::after(Duration::from_millis(500)).await;
        let (mut rtt, mut decision) = (Vec::new(), Vec::new());
        let mut lost = 0usize;
        let mut values = env.reset(1);
        let mut step_in_episode = 0u32;
        let mut episode = 0u32;
        for i in 0..a.warmup + a.samples {
            let msg = Observation::from_values(
                Header::new(Time::now(), "road"),
                episode,
                step_in_episode,
                &values,
            );
            let sent = Instant::now();
            ros::publish(&obs_pub, LkTopic::Observation, msg).await;
            let deadline = smol::Timer::after(Duration::from_millis(a.timeout_ms));
            let mut deadline = pin!(FutureExt::fuse(deadline));
            let got = loop {
                futures::select_biased! {
                    r = cmds.select_next_some() => {
                        if let Ok((c, _)) = r {
                            if c.episode_id == episode && c.step == step_in_episode {
                                break Some((sent.elapsed(), c));
                            }
                        }
                    }
                    _ = deadline => break None,
                }
            };
            match got {
                Some((d, c)) if i >= a.warmup => {
                    rtt.push(d.as_secs_f64() * 1e6);
                    decision.push(c.decision_latency_us as f64);
                }
                Some(_) => {}
                None => lost += 1,
            }
            step_in_episode += 1;
            if env
                .step(Action::Cruise, Action::Accelerate)
                .outcome
                .is_some()
            {
                values = env.reset(i as u64 + 2);
                step_in_episode = 0;
                episode += 1;
            } else {
                values = env.observation();
            }
        }
        Ok((rtt, decision, lost))
    });
    let (rtt, decision, lost) = result?;
    let report = serde_json::json!({
        "label": a.label,
        "round_trip": stats(&rtt),
        "responder_decision": stats(&decision),
        "lost": lost,
    });
    println!("{}", serde_json::to_string(&report)?);
    if let Some(path) = a.json {
        std::fs::write(path, serde_json::to_string_pretty(&report)? + "\n")?;
    }
    Ok(())
}
