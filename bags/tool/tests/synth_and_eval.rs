//! The tool's own work on bags, without DDS: synthetic episodes (what
//! `lkmrl-bag synth` writes) read back with topic filters, and `eval`
//! refusing bad input with a clear error.

mod common;

use common::*;
use lkmrl_bag_tool::topics::topic_name;
use lkmrl_bags::{BagReader, BagWriter, WriterOptions};
use lkmrl_nodes::ros::LkTopic;

#[test]
fn synthetic_episodes_and_topic_filter() {
    let dir = tmp("synth");
    let bag = synth_bag(&dir, "b", 3, &WriterOptions::default());
    let r = BagReader::open(&bag).unwrap();
    let [observation, belief, command, status] = [
        LkTopic::Observation,
        LkTopic::PedestrianBelief,
        LkTopic::ControlCommand,
        LkTopic::EpisodeStatus,
    ]
    .map(topic_name);
    let topics = lkmrl_bags::test_support::RecordingTopics {
        observation: &observation,
        belief: &belief,
        command: &command,
        status: &status,
    };
    lkmrl_bags::test_support::check_recording_shaped(&r, &topics, 3);
}

/// Synthetic commands come from the policy node's core with the shield: the
/// level-0 car, which collides unshielded, never does here, and the
/// shield's overrides are marked in the commands.
#[test]
fn synthetic_commands_are_shielded() {
    let dir = tmp("synth_shield");
    let bag = dir.join("b");
    let report = lkmrl_bag_tool::synth::synthesize(
        &bag,
        &lkmrl_bag_tool::synth::SynthOptions {
            episodes: 60,
            ..Default::default()
        },
        &WriterOptions::default(),
        |_| {},
    )
    .unwrap();
    assert_eq!(report.outcomes.len(), 60);
    assert!(
        report.outcomes.iter().all(|(_, _, o)| o != "collision"),
        "{:?}",
        report.outcomes
    );
    let command = topic_name(LkTopic::ControlCommand);
    let commands: Vec<lkmrl_msgs::ControlCommand> = BagReader::open(&bag)
        .unwrap()
        .read_all(Some(&[command]))
        .unwrap()
        .iter()
        .map(|m| lkmrl_msgs::from_cdr(&m.data).unwrap())
        .collect();
    let overridden = commands.iter().filter(|c| c.safety_override).count();
    assert!(
        overridden > 0,
        "no shield override in {} commands",
        commands.len()
    );
    assert!(commands.iter().all(
        |c| c.safety_override == (c.override_kind != lkmrl_msgs::ControlCommand::OVERRIDE_NONE)
    ));
}

#[test]
fn eval_refuses_bad_input() {
    let dir = tmp("eval");
    // A bag whose only observation does not decode.
    let bag = dir.join("b");
    let mut w = BagWriter::create(&bag, &WriterOptions::default()).unwrap();
    let t = w
        .add_typed_topic::<lkmrl_msgs::Observation>(&topic_name(LkTopic::Observation), &[])
        .unwrap();
    w.write_raw(t, 5, 5, &[0, 1, 0, 0, 1, 2]).unwrap(); // truncated body
    w.finish().unwrap();

    // Eval: undecodable observations, no observations, missing models.
    let models = dir.join("models");
    write_test_models(&models, 3).unwrap();
    let mut opts = lkmrl_bag_tool::eval::EvalCliOptions {
        policy: Some(models.join("level1_car").display().to_string()),
        pedestrian_model: models.join("level1_pedestrian"),
        cola_buffer: Some(models.join("cola_buffer.safetensors")),
        cola_draws: Some(10),
        output: Some(dir.join("eval")),
        max_plots: 1,
        ..Default::default()
    };
    let e = format!(
        "{:#}",
        lkmrl_bag_tool::eval::run_cli(&bag, &opts).unwrap_err()
    );
    assert!(e.contains("does not decode"), "{e}");
    let empty = dir.join("empty");
    BagWriter::create(&empty, &WriterOptions::default())
        .unwrap()
        .finish()
        .unwrap();
    let e = format!(
        "{:#}",
        lkmrl_bag_tool::eval::run_cli(&empty, &opts).unwrap_err()
    );
    assert!(
        e.contains("no /lkmrl/observation or /lkmrl/scene topic"),
        "{e}"
    );
    let good = synth_bag(&dir, "good", 1, &WriterOptions::default());
    lkmrl_bag_tool::eval::run_cli(&good, &opts).unwrap();
    opts.policy = Some(dir.join("missing_model").display().to_string());
    let e = format!(
        "{:#}",
        lkmrl_bag_tool::eval::run_cli(&good, &opts).unwrap_err()
    );
    assert!(
        e.contains("missing_model") && e.contains("does not exist"),
        "{e}"
    );
}
