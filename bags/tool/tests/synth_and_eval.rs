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
    assert_eq!(r.connections().len(), 4);
    let per_topic: Vec<u64> = r.connections().iter().map(|c| c.message_count).collect();
    assert!(per_topic.iter().all(|&n| n == per_topic[0] && n > 0));
    let command = topic_name(LkTopic::ControlCommand);
    let only = vec![command.clone()];
    let n = r
        .for_each_message::<lkmrl_bags::BagError, _>(Some(&only), |m| {
            assert_eq!(m.connection.topic, command);
            Ok(())
        })
        .unwrap();
    assert_eq!(n, per_topic[2]);
    let sorted = r.read_all_sorted(None).unwrap();
    assert!(sorted.windows(2).all(|w| w[0].log_time <= w[1].log_time));
    // Asking for a topic that is not there names it.
    let e = err_text(r.read_all(Some(&["/nope".to_string()])));
    assert!(e.contains("/nope") && e.contains("not in the bag"), "{e}");
    assert!(lkmrl_bags::info::info_text(&r, true).contains("Count: "));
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
    assert!(e.contains("no /lkmrl/observation topic"), "{e}");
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
