//! Bag playback replays exactly what the policy node would have commanded:
//! the node's own core (`lkmrl_nodes::policy_core`, the agent crate's
//! decision function with COLA, sampling and the safety shield) is driven
//! directly with a message stream, the same stream is recorded into a bag,
//! and `lkmrl_bag_tool::eval::replay_commands` on that bag must give the same
//! commands, bit for bit.

mod common;

use lkmrl_bag_tool::eval::{replay_commands, BeliefSource, EvalCliOptions};
use lkmrl_bag_tool::topics::{default_topics, topic_name};
use lkmrl_bags::{BagWriter, WriterOptions};
use lkmrl_msgs::{Header, Observation, Time};
use lkmrl_nodes::config::{InferenceParams, PolicyParams};
use lkmrl_nodes::ros::LkTopic;
use lkmrl_nodes::{inference_core, policy_core};
use lkmrl_sim::{
    derive_seed, Agent, Env, Level0Pedestrian, PedestrianType, ScenarioConfig, Script,
    ScriptedPedestrian, SimRng,
};
use rand::SeedableRng;
use std::time::Duration;

const START: u64 = 1_700_000_000_000_000_000;

#[test]
fn bag_replay_equals_the_policy_nodes_commands_bit_for_bit() {
    let dir = common::tmp("replay");
    let models = dir.join("models");
    common::write_test_models(&models, 5).unwrap();
    let model = |name: &str| models.join(name).display().to_string();
    let policy_params = PolicyParams {
        base_policy_model: model("level1_car"),
        cola: lkmrl_nodes::config::ColaParams {
            gradient_buffer: model("cola_buffer.safetensors"),
            draws: 20,
            seed: 11,
            ..Default::default()
        },
        seed: 11,
        ..PolicyParams::default()
    };
    let inference_params = InferenceParams {
        level1_pedestrian_model: model("level1_pedestrian"),
        ..InferenceParams::default()
    };
    let mut node = policy_core::build(&policy_params).unwrap();
    let mut inference = inference_core::build(&inference_params).unwrap();

    // The stream: observations from the simulator driven by the node's own
    // commands; each belief (of step t) arrives after the command of step
    // t, so the node decides step t on the belief of step t - 1, as it
    // usually does live.
    let cfg = ScenarioConfig::default();
    let mut w = BagWriter::create(dir.join("bag"), &WriterOptions::default()).unwrap();
    let topics = default_topics();
    let mut id = |topic: LkTopic| {
        let name = topic_name(topic);
        let t = topics.iter().find(|t| t.name == name).unwrap();
        w.add_known_topic(&t.name, t.ty, std::slice::from_ref(&t.qos))
    };
    let (t_obs, t_bel, t_cmd) = (
        id(LkTopic::Observation).unwrap(),
        id(LkTopic::PedestrianBelief).unwrap(),
        id(LkTopic::ControlCommand).unwrap(),
    );
    let mut expected = Vec::new();
    let mut overrides = 0;
    let mut t = START;
    let clock = |t: u64| Duration::from_nanos(t - START);
    for episode in 0..6u32 {
        let mut env = Env::new(&cfg);
        let mut ped: Box<dyn Agent> = match episode % 3 {
            0 => Box::new(ScriptedPedestrian::new(Script::Dash, &cfg)),
            1 => Box::new(Level0Pedestrian::new(PedestrianType::Type1, &cfg)),
            _ => Box::new(ScriptedPedestrian::new(Script::StopInLane, &cfg)),
        };
        let mut rng = SimRng::seed_from_u64(derive_seed(3, episode as u64));
        let mut o = env.reset(episode as u64);
        for step in 0.. {
            let mut values = o;
            if episode == 4 && step == 7 {
                values[2] = f32::NAN; // the input gate's path too
            }
            let msg = Observation::from_values(
                Header::new(Time::from_nanos((t - START) as i64), "road"),
                episode,
                step,
                &values,
            );
            w.write_msg(t_obs, t, &msg).unwrap();
            let d = node.decide(&msg, clock(t));
            overrides += usize::from(d.safety_override());
            let cmd = d.to_command(&msg);
            w.write_msg(t_cmd, t + 500_000, &cmd).unwrap();
            expected.push(cmd);
            let belief = inference.on_observation(&msg).0.unwrap();
            w.write_msg(t_bel, t + 800_000, &belief).unwrap();
            node.on_belief(&belief, clock(t + 800_000)).unwrap();
            let r = env.step(d.action(), ped.act(&o, &mut rng).action);
            o = env.observation();
            t += 50_000_000;
            if r.outcome.is_some() {
                break;
            }
        }
    }
    w.finish().unwrap();
    assert!(
        overrides > 0,
        "the stream should exercise the shield and the gate"
    );

    let opts = EvalCliOptions {
        policy: Some(model("level1_car")),
        pedestrian_model: models.join("level1_pedestrian"),
        cola_buffer: Some(models.join("cola_buffer.safetensors")),
        cola_draws: Some(20),
        seed: Some(11),
        belief_source: BeliefSource::Recorded,
        ..Default::default()
    };
    let replayed = replay_commands(&dir.join("bag"), &opts).unwrap();
    assert_eq!(replayed.len(), expected.len());
    for (r, e) in replayed.iter().zip(&expected) {
        assert_eq!(
            lkmrl_msgs::to_cdr(r).unwrap(),
            lkmrl_msgs::to_cdr(e).unwrap(),
            "episode {} step {}:\n replayed {r:?}\n node     {e:?}",
            e.episode_id,
            e.step
        );
    }
    println!(
        "bag replay: {} commands identical to the node core's ({overrides} overrides)",
        expected.len()
    );
}

/// The same for a street scene (config/scenes/street.yaml: three
/// pedestrians, one behind a parked van): the simulator's core runs the
/// episodes in lock-step with the inference and policy nodes' cores; each
/// scene, its per-track beliefs, the command and the statuses go into a bag
/// at the times the nodes would send them; the bag's replay gives every
/// command again, byte for byte. One scene is malformed on the way (a NaN
/// position: BRAKE with the field named), as a perception fault would be.
#[test]
fn a_scene_bag_replays_through_the_policy_core_bit_for_bit() {
    use lkmrl_nodes::config::{PedestrianChoice, SimulatorParams};
    use lkmrl_nodes::sim_core::{Output, SimRun};

    let dir = common::tmp("scene_replay");
    let models = dir.join("models");
    common::write_test_models(&models, 5).unwrap();
    let model = |name: &str| models.join(name).display().to_string();
    let street =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/scenes/street.yaml");
    let street_file = street.display().to_string();
    let policy_params = PolicyParams {
        base_policy_model: model("level1_car"),
        scenario_file: street_file.clone(),
        cola: lkmrl_nodes::config::ColaParams {
            gradient_buffer: model("cola_buffer.safetensors"),
            draws: 20,
            seed: 11,
            ..Default::default()
        },
        seed: 11,
        ..PolicyParams::default()
    };
    let inference_params = InferenceParams {
        level1_pedestrian_model: model("level1_pedestrian"),
        scenario_file: street_file.clone(),
        ..InferenceParams::default()
    };
    let sim_params = SimulatorParams {
        episodes: 4,
        scenario_file: street_file.clone(),
        pedestrian_model: PedestrianChoice::Mix,
        level1_pedestrian_model: model("level1_pedestrian"),
        final_drain_ms: 0,
        ..SimulatorParams::default()
    };
    let scenario = ScenarioConfig::from_file(&street).unwrap();
    let level1 = lkmrl_nodes::models::load_level1_pedestrian(&sim_params.level1_pedestrian_model)
        .unwrap()
        .0;
    let mut sim = SimRun::new(&sim_params, scenario, Some(level1)).unwrap();
    let mut node = policy_core::build(&policy_params).unwrap();
    let mut inference = inference_core::build(&inference_params).unwrap();

    let mut w = BagWriter::create(dir.join("bag"), &WriterOptions::default()).unwrap();
    let topics = default_topics();
    let mut id = |topic: LkTopic| {
        let name = topic_name(topic);
        let t = topics.iter().find(|t| t.name == name).unwrap();
        w.add_known_topic(&t.name, t.ty, std::slice::from_ref(&t.qos))
    };
    let (t_scene, t_beliefs, t_cmd, t_sta) = (
        id(LkTopic::Scene).unwrap(),
        id(LkTopic::PedestrianBeliefs).unwrap(),
        id(LkTopic::ControlCommand).unwrap(),
        id(LkTopic::EpisodeStatus).unwrap(),
    );
    let clock = |t: u64| Duration::from_nanos(t - START);
    let mut expected = Vec::new();
    let mut overrides = 0;
    let mut t = START;
    let mut out = Vec::new();
    sim.start(clock(t), &mut out);
    while !sim.is_done() {
        let batch: Vec<Output> = std::mem::take(&mut out);
        if batch.is_empty() {
            let now = sim.deadline().unwrap();
            t = START + now.as_nanos() as u64;
            sim.on_deadline(now, &mut out);
            continue;
        }
        for o in batch {
            match o {
                Output::Scene(mut scene) => {
                    assert_eq!(scene.pedestrians.len(), 3);
                    if scene.episode_id == 2 && scene.step == 9 {
                        scene.pedestrians[1].x = f32::NAN; // the scene check's path too
                    }
                    w.write_msg(t_scene, t, &scene).unwrap();
                    // The beliefs of this scene arrive before the policy
                    // decides it (it waits for them, belief_wait_ms).
                    if let Some(beliefs) = inference.on_scene(&scene).0 {
                        w.write_msg(t_beliefs, t + 200_000, &beliefs).unwrap();
                        node.on_beliefs(&beliefs, clock(t + 200_000)).unwrap();
                    }
                    let d = node.on_scene(&scene, clock(t)).decision().unwrap();
                    overrides += usize::from(d.safety_override());
                    let cmd = d.to_scene_command(&scene);
                    w.write_msg(t_cmd, t + 500_000, &cmd).unwrap();
                    expected.push(cmd.clone());
                    t += 50_000_000;
                    sim.on_command(&cmd, clock(t), &mut out);
                }
                Output::Status(s) => w.write_msg(t_sta, t + 1_000_000, &s).unwrap(),
                Output::Observation(_) => panic!("no observation for a scene of three"),
                _ => {}
            }
        }
    }
    w.finish().unwrap();
    assert!(
        overrides > 0,
        "the stream should exercise the shield and the scene check"
    );
    assert!(
        expected.iter().any(|c| c.episode_id == 2
            && c.step == 9
            && c.override_reason.contains("pedestrians[1].x")),
        "the malformed scene is braked with the field named"
    );

    let opts = EvalCliOptions {
        policy: Some(model("level1_car")),
        pedestrian_model: models.join("level1_pedestrian"),
        cola_buffer: Some(models.join("cola_buffer.safetensors")),
        cola_draws: Some(20),
        seed: Some(11),
        belief_source: BeliefSource::Recorded,
        scenario: Some(street.clone()),
        ..Default::default()
    };
    let replayed = replay_commands(&dir.join("bag"), &opts).unwrap();
    assert_eq!(replayed.len(), expected.len());
    for (r, e) in replayed.iter().zip(&expected) {
        assert_eq!(
            lkmrl_msgs::to_cdr(r).unwrap(),
            lkmrl_msgs::to_cdr(e).unwrap(),
            "episode {} step {}:\n replayed {r:?}\n node     {e:?}",
            e.episode_id,
            e.step
        );
    }
    println!(
        "scene bag replay: {} commands identical to the node core's ({overrides} overrides)",
        expected.len()
    );
}
