//! Helpers shared by the integration tests.
#![allow(dead_code, unused_imports)] // each test binary uses a part

use lkmrl_bags::{BagWriter, QosProfile, WriterOptions};
use lkmrl_msgs::{ControlCommand, EpisodeStatus, Header, Observation, PedestrianBelief, Time};
use std::path::{Path, PathBuf};

/// A fresh, empty folder under target/tmp (this test binary's folders of
/// earlier runs are removed at its first call).
pub fn tmp(name: &str) -> PathBuf {
    let base = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join("lkmrl-bags-tests")
        .join(env!("CARGO_CRATE_NAME"));
    lkmrl_bags::test_support::fresh_dir(&base, name)
}

/// The node suite's topics, as the tests write them (the storage library
/// itself knows no topic names: the node suite's table is
/// `lkmrl_nodes::ros::LkTopic`).
pub const TOPIC_OBSERVATION: &str = "/lkmrl/observation";
pub const TOPIC_BELIEF: &str = "/lkmrl/pedestrian_belief";
pub const TOPIC_COMMAND: &str = "/lkmrl/control_command";
pub const TOPIC_STATUS: &str = "/lkmrl/episode_status";
pub const TOPICS: lkmrl_bags::test_support::RecordingTopics<'static> =
    lkmrl_bags::test_support::RecordingTopics {
        observation: TOPIC_OBSERVATION,
        belief: TOPIC_BELIEF,
        command: TOPIC_COMMAND,
        status: TOPIC_STATUS,
    };

/// Steps of each episode of [`sample_bag`].
pub const STEPS: u32 = 120;

/// A bag at `dir/name` shaped like a node-suite recording (what
/// `lkmrl-bag synth` writes, without the simulator): per step of each of
/// `episodes` episodes, at 20 Hz, an observation (t), a belief (t + 0.2
/// ms), a command (t + 0.5 ms) and an episode status (t + 1 ms), on the
/// four `/lkmrl` topics with the nodes' QoS (RELIABLE / VOLATILE /
/// KEEP_LAST 10).
pub fn sample_bag(dir: &Path, name: &str, episodes: u32, opts: &WriterOptions) -> PathBuf {
    let bag = dir.join(name);
    let mut w = BagWriter::create(&bag, opts).unwrap();
    let qos = [QosProfile::reliable(10)];
    let t_obs = w
        .add_typed_topic::<Observation>(TOPIC_OBSERVATION, &qos)
        .unwrap();
    let t_bel = w
        .add_typed_topic::<PedestrianBelief>(TOPIC_BELIEF, &qos)
        .unwrap();
    let t_cmd = w
        .add_typed_topic::<ControlCommand>(TOPIC_COMMAND, &qos)
        .unwrap();
    let t_sta = w
        .add_typed_topic::<EpisodeStatus>(TOPIC_STATUS, &qos)
        .unwrap();
    let start = 1_700_000_000_000_000_000u64;
    let mut k = 0u64;
    for ep in 0..episodes {
        for step in 0..STEPS {
            let t = start + k * 50_000_000;
            k += 1;
            let header = Header::new(Time::from_nanos(t as i64), "road");
            let v: [f32; 12] = std::array::from_fn(|i| step as f32 * 0.25 + i as f32);
            w.write_msg(
                t_obs,
                t,
                &Observation::from_values(header.clone(), ep, step, &v),
            )
            .unwrap();
            let p = (step % 4) as f32 * 0.1;
            w.write_msg(
                t_bel,
                t + 200_000,
                &PedestrianBelief {
                    header: header.clone(),
                    episode_id: ep,
                    step,
                    hypotheses: ["level0_type1", "level0_type2", "level0_type3", "level1"]
                        .map(String::from)
                        .to_vec(),
                    probabilities: vec![0.4 - p, 0.2, 0.2, 0.2 + p],
                    most_likely: "level0_type1".into(),
                    updates: step,
                    ..Default::default()
                },
            )
            .unwrap();
            let action = (step % 3) as i8 - 1;
            w.write_msg(
                t_cmd,
                t + 500_000,
                &ControlCommand {
                    header: header.clone(),
                    episode_id: ep,
                    step,
                    action,
                    proposed_action: action,
                    ..Default::default()
                },
            )
            .unwrap();
            let last = step + 1 == STEPS;
            w.write_msg(
                t_sta,
                t + 1_000_000,
                &EpisodeStatus {
                    header: Header::new(Time::from_nanos(t as i64 + 1_000_000), "road"),
                    episode_id: ep,
                    step: step + 1,
                    outcome: if last {
                        EpisodeStatus::ARRIVED
                    } else {
                        EpisodeStatus::RUNNING
                    },
                    pedestrian_model: "level0_type1".into(),
                    ..Default::default()
                },
            )
            .unwrap();
        }
    }
    w.finish().unwrap();
    bag
}

/// The only .mcap file in a bag directory.
pub fn mcap_file(bag: &Path) -> PathBuf {
    std::fs::read_dir(bag)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "mcap"))
        .expect("an .mcap file")
}

pub use lkmrl_bags::test_support::err_text;
