//! Street scenes through the nodes' cores, without DDS: the `Scene`
//! message to and from the sim crate's snapshot (every malformed field
//! refused by name), the simulator over a scene file, the inference node's
//! per-track beliefs (track rules, `max_tracks`), the policy's scene path
//! (beliefs by track, one decision per step across both topics, BRAKE on a
//! malformed scene), and the whole lock-step loop of the three cores on
//! the demo's street scene with the shipped models.

use lkmrl_agent::{
    BeliefConfig, CarController, CarPolicy, ControllerConfig, Override, SceneProblem, TrackBeliefs,
    TrackConfig,
};
use lkmrl_msgs::{ControlCommand, Header, PedestrianBeliefArray, Scene as SceneMsg, Time};
use lkmrl_nodes::config::{
    ColaParams, InferenceParams, PedModel, PedestrianChoice, PolicyParams, SimulatorParams,
};
use lkmrl_nodes::inference_core::{self, build_filter, InferenceCore, InferenceEvent};
use lkmrl_nodes::policy_core::{self, Answer, BeliefUse, PolicyCore, PolicyCoreConfig, Source};
use lkmrl_nodes::scene_msg::{read_scene, scene_msg};
use lkmrl_nodes::sim_core::{pedestrian_agent, Output, SimCore, SimRun};
use lkmrl_sim::{
    Action, Env, PedestrianModel, RuleCar, RuleCarConfig, ScenarioConfig, Scene, SceneSnapshot,
    SceneTracker,
};
use std::path::{Path, PathBuf};
use std::time::Duration;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The demo's street scene (3 pedestrians, one behind a parked van).
fn street() -> ScenarioConfig {
    ScenarioConfig::from_file(&repo().join("config/scenes/street.yaml")).unwrap()
}

fn header(step: u32) -> Header {
    Header::new(Time::from_nanos(step as i64 * 50_000_000), "road")
}

/// The scene messages of one episode of `cfg` with the car braking to a
/// stop and the pedestrians of `models` (rule-free, deterministic).
fn scene_stream(cfg: &ScenarioConfig, episode: u32, steps: u32) -> Vec<SceneMsg> {
    let mut sim = SimCore::new(cfg);
    let agents = lkmrl_nodes::sim_core::pedestrian_models(cfg, PedModel::Level0Type2)
        .into_iter()
        .map(|m| (m, pedestrian_agent(m, cfg, None).unwrap()))
        .collect();
    sim.begin(episode, 7, PedModel::Level0Type2, agents);
    let mut out = Vec::new();
    for _ in 0..steps {
        out.push(sim.scene_msg());
        if sim.step(Action::Cruise).is_some() {
            break;
        }
    }
    out
}

#[test]
fn a_snapshot_survives_the_message_and_gives_the_same_view() {
    let cfg = street();
    let mut scene = Scene::new(&cfg);
    scene.reset(3);
    let (mut direct, mut via_msg) = (SceneTracker::new(), SceneTracker::new());
    let (mut snap, mut back) = (SceneSnapshot::default(), SceneSnapshot::default());
    let mut hidden_seen = 0;
    for step in 0..120 {
        scene.snapshot_into(5, &mut snap);
        let msg = scene_msg(&snap, &cfg, header(step));
        assert_eq!(msg.pedestrians.len(), 3);
        assert_eq!(msg.occluders.len(), 1);
        read_scene(&msg, &cfg, &mut back).unwrap();
        assert_eq!((back.episode, back.step), (5, scene.steps()));
        for (a, b) in snap.pedestrians.iter().zip(&back.pedestrians) {
            assert_eq!(
                (a.track, a.x, a.y, a.speed, a.action, a.observed, a.radius),
                (b.track, b.x, b.y, b.speed, b.action, b.observed, b.radius)
            );
            assert_eq!(a.motion.sign(), b.motion.sign());
            assert_eq!(a.motion.is_crossing(), b.motion.is_crossing());
        }
        // The velocity is the speed along the line, in the road frame.
        let walker = &msg.pedestrians[2];
        assert_eq!((walker.vx, walker.vy), (walker.speed, 0.0));
        let far = &msg.pedestrians[0];
        assert_eq!((far.vx, far.vy), (0.0, -far.speed));
        hidden_seen += usize::from(!msg.pedestrians[1].observed);
        let a = direct.update(&cfg, &snap).clone();
        let b = via_msg.update(&cfg, &back);
        assert_eq!(a.pedestrians.len(), b.pedestrians.len());
        for i in 0..a.pedestrians.len() {
            assert_eq!(
                a.observation(&cfg, i),
                b.observation(&cfg, i),
                "step {step}"
            );
        }
        scene.step(
            Action::Decelerate,
            &[Action::Accelerate, Action::Accelerate, Action::Cruise],
        );
    }
    assert!(
        hidden_seen > 0,
        "the van should hide track 1 for a while at the start"
    );
}

#[test]
fn malformed_scene_fields_are_refused_by_name() {
    let cfg = street();
    let good = scene_stream(&cfg, 0, 1).remove(0);
    let mut out = SceneSnapshot::default();
    read_scene(&good, &cfg, &mut out).unwrap();
    let check =
        |edit: &dyn Fn(&mut SceneMsg), field: &str, problem: &dyn Fn(&SceneProblem) -> bool| {
            let mut m = good.clone();
            edit(&mut m);
            let fault = read_scene(&m, &cfg, &mut SceneSnapshot::default()).unwrap_err();
            let text = fault.to_string();
            assert!(text.starts_with(field), "{text} should name {field}");
            assert!(problem(&fault.problem), "{text}");
        };
    check(
        &|m| m.pedestrians[1].motion = 9,
        "pedestrians[1].motion",
        &|p| *p == SceneProblem::UnknownCode,
    );
    check(
        &|m| m.pedestrians[2].y = f32::NAN,
        "pedestrians[2].y",
        &|p| *p == SceneProblem::NonFinite,
    );
    check(
        &|m| m.pedestrians[0].action = 3,
        "pedestrians[0].action",
        &|p| *p == SceneProblem::UnknownCode,
    );
    check(
        &|m| m.pedestrians[0].radius = 0.0,
        "pedestrians[0].radius",
        &|p| matches!(p, SceneProblem::NotAbove { .. }),
    );
    check(
        &|m| m.pedestrians[0].x += 1.0,
        "pedestrians[0].x",
        &|p| matches!(p, SceneProblem::Differs { expected } if *expected == 40.0),
    );
    check(
        &|m| m.destination_x = 70.0,
        "destination_x",
        &|p| matches!(p, SceneProblem::Differs { expected } if *expected == 60.0),
    );
    check(&|m| m.car_speed = f32::INFINITY, "car_speed", &|p| {
        *p == SceneProblem::NonFinite
    });
    check(&|m| m.car_action = -2, "car_action", &|p| {
        *p == SceneProblem::UnknownCode
    });
    check(
        &|m| {
            let o = m.occluders[0].clone();
            m.occluders = vec![o; 5];
        },
        "occluders",
        &|p| matches!(p, SceneProblem::TooMany { max: 4 }),
    );
    check(
        &|m| m.occluders[0].x_max = m.occluders[0].x_min,
        "occluders[0].x_max",
        &|p| matches!(p, SceneProblem::NotAbove { .. }),
    );
}

#[test]
fn the_simulator_core_runs_a_scene_file() {
    let cfg = street();
    let stream = scene_stream(&cfg, 4, 400);
    assert!(stream.len() > 20);
    let first = &stream[0];
    assert_eq!((first.episode_id, first.step), (4, 0));
    assert_eq!(
        first
            .pedestrians
            .iter()
            .map(|p| p.track_id)
            .collect::<Vec<_>>(),
        [0, 1, 2]
    );
    assert_eq!(
        first
            .pedestrians
            .iter()
            .map(|p| p.motion)
            .collect::<Vec<_>>(),
        [
            lkmrl_msgs::ScenePedestrian::CROSSING_FROM_FAR,
            lkmrl_msgs::ScenePedestrian::CROSSING_FROM_NEAR,
            lkmrl_msgs::ScenePedestrian::ALONG_WITH_TRAFFIC
        ]
    );
    assert!(
        !first.pedestrians[1].observed,
        "behind the van at the start"
    );
    assert!(
        stream.iter().any(|s| s.pedestrians[1].observed),
        "it comes out at some point"
    );
    // No 12-value observation for a scene of three.
    let mut sim = SimCore::new(&cfg);
    let agents = lkmrl_nodes::sim_core::pedestrian_models(&cfg, PedModel::Level0Type1)
        .into_iter()
        .map(|m| (m, pedestrian_agent(m, &cfg, None).unwrap()))
        .collect();
    sim.begin(0, 1, PedModel::Level0Type1, agents);
    assert!(sim.observation_msg().is_none());
    let status = sim.status_msg();
    assert_eq!(
        status.pedestrian_model,
        "level0_type1,level0_type2,level0_type2"
    );
    while sim.step(Action::Decelerate).is_none() {}
    let status = sim.status_msg();
    // The closest approach over all three pedestrians.
    assert_eq!(status.min_distance, sim.scene().min_clearance().max(0.0));
    assert!(
        status.min_distance
            < (0..3)
                .map(|i| sim.scene().clearance_of(i))
                .fold(f32::INFINITY, f32::min)
                + 1e-6
    );
    assert_eq!(
        status.ped_return,
        sim.scene().pedestrian_returns().iter().sum::<f32>()
    );
}

#[test]
fn a_one_pedestrian_scene_is_the_single_pedestrian_simulator() {
    let cfg = ScenarioConfig::default();
    let model = PedestrianModel::Level0(lkmrl_sim::PedestrianType::Type1);
    let mut sim = SimCore::new(&cfg);
    sim.begin(
        2,
        99,
        PedModel::Level0Type1,
        vec![(model, pedestrian_agent(model, &cfg, None).unwrap())],
    );
    let mut env = Env::new(&cfg);
    let mut ped = pedestrian_agent(model, &cfg, None).unwrap();
    let mut rng = <lkmrl_sim::SimRng as rand::SeedableRng>::seed_from_u64(lkmrl_sim::derive_seed(
        99,
        u64::MAX,
    ));
    let mut o = env.reset(99);
    let mut tracker = SceneTracker::new();
    let mut snap = SceneSnapshot::default();
    loop {
        let obs = sim.observation_msg().unwrap();
        assert_eq!(obs.values(), o, "step {}", obs.step);
        // The scene of the same step gives the same 12 values.
        read_scene(&sim.scene_msg(), &cfg, &mut snap).unwrap();
        let view = tracker.update(&cfg, &snap);
        assert_eq!(view.observation(&cfg, 0), o);
        let action = if o[0] > 40.0 {
            Action::Accelerate
        } else {
            Action::Decelerate
        };
        let done = sim.step(action);
        let r = env.step(action, ped.act(&o, &mut rng).action);
        o = env.observation();
        assert_eq!(done, r.outcome);
        if done.is_some() {
            break;
        }
    }
    assert_eq!(sim.status_msg().car_return, env.car_return());
}

/// The 12 values stand for a scene only where they describe it all: one
/// pedestrian on the scenario's crossing from the near curb, no parked
/// vehicle. A van, the far curb, another line or a larger pedestrian leave
/// only the scene message (a policy deciding on the 12 values would not see
/// them, nor the phantoms behind the van).
#[test]
fn the_observation_is_published_only_for_the_papers_scene() {
    let model = PedestrianModel::Level0(lkmrl_sim::PedestrianType::Type1);
    let publishes_observation = |cfg: &ScenarioConfig| {
        let mut sim = SimCore::new(cfg);
        sim.begin(
            0,
            1,
            PedModel::Level0Type1,
            vec![(model, pedestrian_agent(model, cfg, None).unwrap())],
        );
        sim.observation_msg().is_some()
    };
    let paper = ScenarioConfig::default();
    assert!(publishes_observation(&paper));
    let spec = lkmrl_sim::PedestrianSpec::spec_default(&paper);
    let one = |spec: lkmrl_sim::PedestrianSpec| ScenarioConfig {
        pedestrians: vec![spec],
        ..paper.clone()
    };
    assert!(
        publishes_observation(&one(spec.clone())),
        "the SPEC pedestrian, listed"
    );
    let with_van = ScenarioConfig {
        occluders: street().occluders,
        ..one(spec.clone())
    };
    assert!(!with_van.occluders.is_empty());
    assert!(!publishes_observation(&with_van), "a parked van");
    let far = lkmrl_sim::PedestrianSpec {
        motion: lkmrl_sim::Motion::Crossing {
            x: paper.pedestrian.crossing_x,
            from: lkmrl_sim::Curb::Far,
        },
        ..spec.clone()
    };
    assert!(!publishes_observation(&one(far)), "from the far curb");
    let elsewhere = lkmrl_sim::PedestrianSpec {
        motion: lkmrl_sim::Motion::Crossing {
            x: paper.pedestrian.crossing_x + 5.0,
            from: lkmrl_sim::Curb::Near,
        },
        ..spec.clone()
    };
    assert!(
        !publishes_observation(&one(elsewhere)),
        "another crossing line"
    );
    let larger = lkmrl_sim::PedestrianSpec {
        radius: Some(paper.pedestrian.radius + 0.1),
        ..spec.clone()
    };
    assert!(!publishes_observation(&one(larger)), "a larger pedestrian");
    let child = lkmrl_sim::PedestrianSpec {
        radius: Some(paper.pedestrian.radius - 0.1),
        ..spec
    };
    assert!(
        publishes_observation(&one(child)),
        "a smaller one is covered by the SPEC radius"
    );
}

fn inference(cfg: &ScenarioConfig, tracks: TrackConfig) -> InferenceCore {
    let filter = build_filter(&PedModel::ALL[..3], None, BeliefConfig::default(), cfg).unwrap();
    InferenceCore::with_scenes(filter, cfg, tracks)
}

#[test]
fn inference_keeps_one_belief_per_track_by_the_rules() {
    let cfg = street();
    let stream = scene_stream(&cfg, 1, 300);
    let mut core = inference(&cfg, TrackConfig::default());
    // The reference: the agent crate's TrackBeliefs on the same views.
    let filter = build_filter(&PedModel::ALL[..3], None, BeliefConfig::default(), &cfg).unwrap();
    let mut reference = TrackBeliefs::new(filter, TrackConfig::default());
    let mut tracker = SceneTracker::new();
    let mut snap = SceneSnapshot::default();
    for msg in &stream {
        let (array, events) = core.on_scene(msg);
        let array = array.unwrap();
        assert_eq!((array.episode_id, array.step), (msg.episode_id, msg.step));
        assert_eq!(array.header, msg.header);
        read_scene(msg, &cfg, &mut snap).unwrap();
        let view = tracker.update(&cfg, &snap);
        reference.update(&cfg, msg.step, view);
        let seen: Vec<u32> = view.pedestrians.iter().map(|p| p.track).collect();
        let mut expected: Vec<u32> = reference.tracks().map(|(t, _)| t).collect();
        expected.sort();
        assert_eq!(
            array.beliefs.iter().map(|b| b.track_id).collect::<Vec<_>>(),
            expected
        );
        for b in &array.beliefs {
            let f = reference.filter_of_track(b.track_id).unwrap();
            assert_eq!(b.probabilities, f.probabilities(), "track {}", b.track_id);
            assert_eq!(b.updates as u64, f.update_count());
            assert_eq!(b.seen, seen.contains(&b.track_id));
            assert_eq!(b.seen, b.note != "not seen");
            let sum: f32 = b.probabilities.iter().sum();
            assert!((sum - 1.0).abs() < 1e-5);
        }
        assert_eq!((array.max_tracks, array.refused_tracks), (16, 0));
        if msg.step == 0 {
            assert!(matches!(
                events[..],
                [InferenceEvent::NewEpisode { episode: 1 }]
            ));
        }
    }
    // The hidden pedestrian got its track only once seen.
    let first_seen = stream
        .iter()
        .position(|s| s.pedestrians[1].observed)
        .unwrap();
    assert!(first_seen > 0);
    // Duplicates: the same array, no second update; older: none.
    let last = stream.last().unwrap();
    let again = core.on_scene(last).0.unwrap();
    assert_eq!(Some(&again), core.on_scene(last).0.as_ref());
    assert!(core.on_scene(&stream[5]).0.is_none());
    assert_eq!(core.counts().scenes, stream.len() as u64);
}

#[test]
fn tracks_beyond_max_tracks_are_counted_and_warned() {
    let cfg = street();
    let stream = scene_stream(&cfg, 0, 200);
    let mut core = inference(
        &cfg,
        TrackConfig {
            max_tracks: 1,
            keep_unseen_steps: 40,
        },
    );
    let mut refused = 0u64;
    let mut warned = 0;
    for msg in &stream {
        let (array, events) = core.on_scene(msg);
        let array = array.unwrap();
        let seen = msg.pedestrians.iter().filter(|p| p.observed).count() as u32;
        assert_eq!(array.beliefs.len(), 1, "at most max_tracks beliefs");
        assert_eq!(array.refused_tracks, seen - 1);
        refused += u64::from(array.refused_tracks);
        assert_eq!(array.refused_updates_total, refused);
        warned += events
            .iter()
            .filter(|e| matches!(e, InferenceEvent::TracksRefused { max_tracks: 1, .. }))
            .count();
    }
    assert!(refused > 0);
    assert_eq!(core.counts().refused_updates, refused);
    assert!(warned > 0);
    // /diagnostics: the tracks status warns.
    use lkmrl_nodes::diagnostics::{InferenceDiagnostics, Reporter};
    use lkmrl_nodes::lifecycle::StateId;
    let mut r = InferenceDiagnostics::new(
        "/lkmrl/inference",
        &lkmrl_nodes::config::DiagnosticsParams::default(),
    );
    let view = lkmrl_nodes::diagnostics::ManagedView {
        state: StateId::Active,
        configured: true,
        autostart: true,
        last_failure: None,
        models: &[],
        ignored_total: 0,
        output: "beliefs",
    };
    let s = r.report(&view, Some(&core), Duration::ZERO);
    let t = s
        .iter()
        .find(|s| s.name == "lkmrl_inference: tracks")
        .unwrap();
    assert_eq!(t.level, lkmrl_msgs::DiagnosticStatus::WARN, "{}", t.message);
    assert!(t.message.contains("max_tracks (1)"), "{}", t.message);
    let value = |k: &str| t.values.iter().find(|v| v.key == k).unwrap().value.clone();
    assert_eq!(value("refused_updates_total"), refused.to_string());
    assert_eq!(value("scenes_total"), stream.len().to_string());
}

#[test]
fn an_unseen_track_is_dropped_after_keep_unseen_steps() {
    let cfg = street();
    let mut stream = scene_stream(&cfg, 0, 60);
    let mut core = inference(
        &cfg,
        TrackConfig {
            max_tracks: 16,
            keep_unseen_steps: 5,
        },
    );
    // Track 0 goes out of sight after step 20.
    for s in stream.iter_mut().skip(21) {
        s.pedestrians[0].observed = false;
    }
    let mut gone_at = None;
    for msg in &stream {
        let array = core.on_scene(msg).0.unwrap();
        let has0 = array.beliefs.iter().find(|b| b.track_id == 0);
        match (msg.step, has0) {
            (0..=20, Some(b)) => assert!(b.seen),
            (21..=25, Some(b)) => assert_eq!((b.seen, b.note.as_str()), (false, "not seen")),
            (_, None) if gone_at.is_none() => gone_at = Some(msg.step),
            (_, None) => {}
            (step, Some(_)) => panic!("track 0 still has a belief at step {step}"),
        }
    }
    assert_eq!(
        gone_at,
        Some(26),
        "dropped once unseen for more than 5 steps"
    );
    assert_eq!(core.counts().dropped_tracks, 1);
}

#[test]
fn an_invalid_scene_leaves_every_belief_and_says_why() {
    let cfg = street();
    let stream = scene_stream(&cfg, 0, 30);
    let mut core = inference(&cfg, TrackConfig::default());
    for msg in &stream[..20] {
        core.on_scene(msg);
    }
    let before = core.on_scene(&stream[19]).0.unwrap();
    let mut bad = stream[20].clone();
    bad.pedestrians[0].motion = 7;
    let (array, events) = core.on_scene(&bad);
    let array = array.unwrap();
    assert_eq!(array.beliefs.len(), before.beliefs.len());
    for (a, b) in array.beliefs.iter().zip(&before.beliefs) {
        assert_eq!(a.probabilities, b.probabilities);
        assert!(a.note.contains("pedestrians[0].motion"), "{}", a.note);
    }
    assert!(
        matches!(&events[..], [InferenceEvent::InvalidScene { reason, .. }] if reason.contains("motion"))
    );
    assert_eq!(core.counts().invalid_scenes, 1);
}

/// A policy core around the rule car (deterministic; beliefs do not move it).
fn rule_core(cfg: &ScenarioConfig) -> PolicyCore {
    let controller = CarController::new(
        CarPolicy::Scripted(Box::new(RuleCar::new(cfg, &RuleCarConfig::default()))),
        cfg,
        ControllerConfig::default(),
    )
    .unwrap();
    PolicyCore::new(
        controller,
        PedModel::ALL.iter().map(|m| m.name().to_string()).collect(),
        PolicyCoreConfig {
            belief_timeout: Duration::from_millis(250),
            max_belief_lag_steps: 10,
            belief_wait: Duration::from_millis(5),
        },
    )
}

fn models() -> PathBuf {
    repo().join("models")
}

/// The shipped level-1 car with COLA, as the demo runs it.
fn shipped_policy_params(scenario_file: &str) -> PolicyParams {
    let m = models();
    PolicyParams {
        base_policy_model: m.join("level1_car").display().to_string(),
        scenario_file: scenario_file.to_string(),
        cola: ColaParams {
            gradient_buffer: m.join("cola_buffer.safetensors").display().to_string(),
            ..ColaParams::default()
        },
        ..PolicyParams::default()
    }
}

fn shipped_inference_params(scenario_file: &str) -> InferenceParams {
    InferenceParams {
        level1_pedestrian_model: models().join("level1_pedestrian").display().to_string(),
        scenario_file: scenario_file.to_string(),
        ..InferenceParams::default()
    }
}

/// One type-2 episode of the SPEC scene through the inference and policy
/// cores, each step on both topics, `first(step)` arriving first; the
/// scene's pedestrian gets track id `track` (a vehicle bridge's are not
/// the simulator's 0). The commands, and the copies dropped.
fn both_topics_episode(first: impl Fn(u32) -> Source, track: u32) -> (Vec<ControlCommand>, u64) {
    let cfg = ScenarioConfig::default();
    let mut policy = policy_core::build(&shipped_policy_params("")).unwrap();
    let mut infer = inference_core::build(&shipped_inference_params("")).unwrap();
    let mut sim = SimCore::new(&cfg);
    let model = PedestrianModel::Level0(lkmrl_sim::PedestrianType::Type2);
    sim.begin(
        0,
        5,
        PedModel::Level0Type2,
        vec![(model, pedestrian_agent(model, &cfg, None).unwrap())],
    );
    let mut commands = Vec::new();
    let t = |step: u32| Duration::from_millis(50 * u64::from(step));
    loop {
        let obs = sim.observation_msg().unwrap();
        let mut scene = sim.scene_msg();
        scene.pedestrians[0].track_id = track;
        let step = obs.step;
        // Both beliefs of the step arrive first (the node waits for them).
        policy
            .on_belief(&infer.on_observation(&obs).0.unwrap(), t(step))
            .unwrap();
        policy
            .on_beliefs(&infer.on_scene(&scene).0.unwrap(), t(step))
            .unwrap();
        let by_obs = |policy: &mut PolicyCore| {
            policy
                .on_observation(&obs, t(step))
                .decision()
                .map(|d| d.to_command(&obs))
        };
        let by_scene = |policy: &mut PolicyCore| {
            policy
                .on_scene(&scene, t(step))
                .decision()
                .map(|d| d.to_scene_command(&scene))
        };
        let (a, b) = match first(step) {
            Source::Observation => (by_obs(&mut policy), by_scene(&mut policy)),
            Source::Scene => (by_scene(&mut policy), by_obs(&mut policy)),
        };
        assert!(b.is_none(), "the second copy of step {step} is dropped");
        let cmd = a.expect("the first copy decides");
        assert_eq!(policy.decided_from(), first(step));
        let action = Action::from_code(cmd.action).unwrap();
        commands.push(cmd);
        if sim.step(action).is_some() {
            break;
        }
    }
    (commands, policy.counts().copies_dropped)
}

/// The commands' bytes without the step's (episode, step) header fields.
fn same_commands(a: &[ControlCommand], b: &[ControlCommand], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (x, y) in a.iter().zip(b) {
        assert_eq!(
            lkmrl_msgs::to_cdr(x).unwrap(),
            lkmrl_msgs::to_cdr(y).unwrap(),
            "{what}: step {}",
            x.step
        );
    }
}

#[test]
fn one_decision_per_step_when_a_step_comes_on_both_topics() {
    // A one-pedestrian scene: the simulator publishes observation and scene.
    let (by_obs, dropped_obs) = both_topics_episode(|_| Source::Observation, 0);
    let (by_scene, dropped_scene) = both_topics_episode(|_| Source::Scene, 0);
    assert_eq!(dropped_obs, by_obs.len() as u64);
    assert_eq!(dropped_scene, by_scene.len() as u64);
    // Both paths decide the same, bit for bit (the golden master's claim,
    // here through the node cores and the messages).
    same_commands(&by_obs, &by_scene, "observation first vs scene first");
}

#[test]
fn the_topic_order_does_not_matter_with_a_bridges_track_ids() {
    // A vehicle bridge's track ids are hashes, and DDS delivers either copy
    // first: the shield must still remember one pedestrian (observed on the
    // vehicle-drive test: a spurious "reappeared" violation and a BRAKE when
    // the observation's track 0 and the scene's id alternated; and, when
    // an episode's first step came as the observation first, a BRAKE near
    // the crossing for the "second" pedestrian remembered as track 0).
    let (by_scene, _) = both_topics_episode(|_| Source::Scene, 825_148_437);
    let (mixed, _) = both_topics_episode(
        |step| {
            if step % 3 == 1 {
                Source::Observation
            } else {
                Source::Scene
            }
        },
        825_148_437,
    );
    same_commands(&by_scene, &mixed, "scene first vs mixed order");
    let (by_obs, _) = both_topics_episode(|_| Source::Observation, 825_148_437);
    same_commands(&by_scene, &by_obs, "scene first vs observation first");
}

#[test]
fn a_late_copy_after_the_next_step_is_dropped_not_braked() {
    let cfg = street();
    let stream = scene_stream(&cfg, 0, 3);
    let mut core = rule_core(&cfg);
    let obs_like = |m: &SceneMsg| lkmrl_msgs::Observation {
        episode_id: m.episode_id,
        step: m.step,
        ..Default::default()
    };
    // Scenes decide steps 0..=2; the observations of steps 0 and 1 come
    // late (step 0 of the current episode is no restart when its topic
    // had not been in the episode yet).
    let decided: Vec<_> = stream
        .iter()
        .map(|m| core.on_scene(m, Duration::ZERO).decision().unwrap())
        .collect();
    assert!(decided[0].new_episode);
    for late in &stream[..2] {
        assert_eq!(
            core.on_observation(&obs_like(late), Duration::ZERO),
            Answer::Copy
        );
    }
    assert_eq!(
        (core.counts().copies_dropped, core.counts().out_of_order),
        (2, 0)
    );
    // A scene of step 1 again is out of order on its own topic: BRAKE.
    let d = core
        .on_scene(&stream[1], Duration::ZERO)
        .decision()
        .unwrap();
    assert!(matches!(
        d.decision.override_reason,
        Some(Override::OutOfOrder {
            step: 1,
            latest_step: 2,
            ..
        })
    ));
    // The latest scene again: the same command (a duplicate).
    let again = core
        .on_scene(&stream[2], Duration::ZERO)
        .decision()
        .unwrap();
    assert_eq!(
        again,
        lkmrl_nodes::policy_core::PolicyDecision {
            new_episode: false,
            ..decided[2]
        }
    );
    assert_eq!(core.counts().duplicates, 1);
    // And the observation of step 2 after that: still a copy.
    assert_eq!(
        core.on_observation(&obs_like(&stream[2]), Duration::ZERO),
        Answer::Copy
    );
    assert_eq!(core.counts().scene_decisions, 3);
}

#[test]
fn the_scene_path_looks_beliefs_up_by_track() {
    let cfg = street();
    let stream = scene_stream(&cfg, 0, 80);
    // The policy with COLA (shipped model), fed per-track beliefs whose
    // tracks come in reverse order; the reference controller gets them by
    // view index directly.
    let p = shipped_policy_params("config/scenes/street.yaml");
    let p = PolicyParams {
        scenario_file: repo().join(&p.scenario_file).display().to_string(),
        ..p
    };
    let mut node = policy_core::build(&p).unwrap();
    let mut reference = policy_core::build(&p).unwrap();
    let mut infer = inference(&cfg, TrackConfig::default());
    let hyps: Vec<String> = PedModel::ALL.iter().map(|m| m.name().to_string()).collect();
    let mut tracker = SceneTracker::new();
    let mut snap = SceneSnapshot::default();
    let mut fresh = 0;
    for msg in &stream {
        let mut array: PedestrianBeliefArray = infer.on_scene(msg).0.unwrap();
        // Beliefs over three of the four hypotheses: level1 gets 0.
        for b in &mut array.beliefs {
            b.hypotheses = hyps[..3].to_vec();
        }
        array.beliefs.reverse();
        let now = Duration::from_millis(50 * u64::from(msg.step));
        node.on_beliefs(&array, now).unwrap();
        let d = node.on_scene(msg, now).decision().unwrap();
        fresh += usize::from(matches!(d.belief, BeliefUse::Fresh { .. }));
        // Reference: the same beliefs, by view index, through on_belief of
        // the critical pedestrian only matters to COLA; compare the
        // decision on a scene whose array is in track order.
        read_scene(msg, &cfg, &mut snap).unwrap();
        let view = tracker.update(&cfg, &snap);
        let mut ordered = array.clone();
        ordered.beliefs.reverse();
        reference.on_beliefs(&ordered, now).unwrap();
        let r = reference.on_scene(msg, now).decision().unwrap();
        assert_eq!(d, r, "step {}", msg.step);
        assert_eq!(
            d.decision.critical_track.is_some(),
            !view.pedestrians.is_empty()
        );
    }
    assert_eq!(fresh, stream.len());
}

#[test]
fn stale_or_missing_track_beliefs_fall_back_to_the_prior() {
    let cfg = street();
    let stream = scene_stream(&cfg, 0, 40);
    let mut core = rule_core(&cfg);
    // No beliefs: the prior early on, then the fallback (warned once).
    let mut uses = Vec::new();
    for msg in &stream {
        let d = core.on_scene(msg, Duration::from_millis(50 * u64::from(msg.step)));
        uses.push(d.decision().unwrap().belief);
    }
    assert!(matches!(uses[0], BeliefUse::Prior));
    assert!(matches!(uses[10], BeliefUse::Fallback(_)), "{:?}", uses[10]);
    assert_eq!(core.counts().fallback_steps, (stream.len() - 10) as u64);
    let waits = |core: &PolicyCore, step| {
        let t = Duration::from_secs(10);
        core.belief_deadline(Source::Scene, 0, step, t) == Some(t + Duration::from_millis(5))
    };
    assert!(waits(&core, 0));
    // A fresh array waits for nothing; an old one is stale.
    let mut array = PedestrianBeliefArray {
        episode_id: 0,
        step: 39,
        ..Default::default()
    };
    core.on_beliefs(&array, Duration::from_secs(10)).unwrap();
    assert!(!waits(&core, 39) && waits(&core, 40));
    array.beliefs.push(lkmrl_msgs::TrackBelief {
        track_id: 0,
        hypotheses: vec!["level0_type1".into()],
        probabilities: vec![f32::NAN],
        ..Default::default()
    });
    let e = core
        .on_beliefs(&array, Duration::from_secs(10))
        .unwrap_err();
    assert!(e.to_string().contains("track 0"), "{e}");
}

#[test]
fn a_malformed_scene_gets_brake_with_the_field_named() {
    let cfg = street();
    let stream = scene_stream(&cfg, 0, 5);
    let mut core = rule_core(&cfg);
    core.on_scene(&stream[0], Duration::ZERO);
    let mut bad = stream[1].clone();
    bad.pedestrians[2].motion = 200;
    let d = core.on_scene(&bad, Duration::ZERO).decision().unwrap();
    assert_eq!(d.action(), Action::Decelerate);
    let cmd = d.to_scene_command(&bad);
    assert!(cmd.safety_override);
    assert_eq!(
        cmd.override_kind,
        ControlCommand::OVERRIDE_INVALID_OBSERVATION
    );
    assert!(
        cmd.override_reason
            .contains("invalid scene: pedestrians[2].motion = 200"),
        "{}",
        cmd.override_reason
    );
    assert_eq!((cmd.episode_id, cmd.step), (0, 1));
    // The node keeps going with the next good scene.
    let next = core
        .on_scene(&stream[2], Duration::ZERO)
        .decision()
        .unwrap();
    assert!(!matches!(
        next.decision.override_reason,
        Some(Override::InvalidScene(_))
    ));
    assert!(core.counts().safety_overrides >= 1);
}

/// The lock-step loop of the three cores without DDS: each scene goes to
/// the inference core, its beliefs and then the scene to the policy core,
/// the command back to the simulator.
fn run_street(episodes: u32) -> lkmrl_nodes::report::Summary {
    let scene_file = repo()
        .join("config/scenes/street.yaml")
        .display()
        .to_string();
    let params = SimulatorParams {
        episodes,
        scenario_file: scene_file.clone(),
        pedestrian_model: PedestrianChoice::Mix,
        level1_pedestrian_model: models().join("level1_pedestrian").display().to_string(),
        final_drain_ms: 0,
        ..SimulatorParams::default()
    };
    let scenario = ScenarioConfig::from_file(Path::new(&scene_file)).unwrap();
    let level1 = lkmrl_nodes::models::load_level1_pedestrian(&params.level1_pedestrian_model)
        .unwrap()
        .0;
    let mut sim = SimRun::new(&params, scenario, Some(level1)).unwrap();
    let mut policy = policy_core::build(&shipped_policy_params(&scene_file)).unwrap();
    let mut infer = inference_core::build(&shipped_inference_params(&scene_file)).unwrap();
    let mut out = Vec::new();
    let mut now = Duration::ZERO;
    sim.start(now, &mut out);
    while !sim.is_done() {
        let batch: Vec<Output> = std::mem::take(&mut out);
        if batch.is_empty() {
            now = sim.deadline().unwrap();
            sim.on_deadline(now, &mut out);
            continue;
        }
        for o in batch {
            match o {
                Output::Scene(scene) => {
                    assert!(scene.pedestrians.len() == 3);
                    let beliefs = infer.on_scene(&scene).0.unwrap();
                    sim.on_beliefs(&beliefs);
                    policy.on_beliefs(&beliefs, now).unwrap();
                    let d = policy.on_scene(&scene, now).decision().unwrap();
                    sim.on_command(&d.to_scene_command(&scene), now, &mut out);
                }
                Output::Observation(_) => panic!("no observation for a scene of three"),
                _ => {}
            }
        }
    }
    sim.summary(1.0)
}

#[test]
fn the_street_scene_through_the_three_cores_has_no_collision() {
    let episodes = 12;
    let s = run_street(episodes);
    let t = &s.total;
    println!("{}", s.table());
    assert_eq!(t.episodes, episodes as usize);
    assert_eq!(t.collisions, 0, "{}", s.table());
    assert!(t.shield_overrides > 0, "the shield must have had to act");
    assert_eq!(t.missed_deadlines, 0);
    assert_eq!(t.commands, s.steps);
    // Per-track belief accuracy is tallied (three tracks per scene).
    assert!(t.belief_accuracy.is_some());
    assert!(s
        .rows
        .iter()
        .all(|r| r.pedestrian_model.ends_with(",level0_type2,level0_type2")));
}

/// A protocol run (`test_speed_kmh`) through the three cores: the scene of
/// that test speed, then the empty road on the same seed; scenes only (no
/// 12-value observation); the car's speed recorded at a collision.
fn run_protocol(file: &str, kmh: f32, policy: PolicyParams) -> lkmrl_nodes::report::Summary {
    let scene_file = repo().join(file).display().to_string();
    let params = SimulatorParams {
        scenario_file: scene_file.clone(),
        test_speed_kmh: kmh,
        episodes: 2,
        seed: 2024,
        final_drain_ms: 0,
        ..SimulatorParams::default()
    };
    let scenario = lkmrl_nodes::models::load_node_scenario(&scene_file, kmh).unwrap();
    let mut sim = SimRun::new(&params, scenario, None).unwrap();
    let mut policy = policy_core::build(&PolicyParams {
        scenario_file: scene_file.clone(),
        test_speed_kmh: kmh,
        ..policy
    })
    .unwrap();
    let mut infer = inference_core::build(&InferenceParams {
        test_speed_kmh: kmh,
        ..shipped_inference_params(&scene_file)
    })
    .unwrap();
    let mut out = Vec::new();
    let mut now = Duration::ZERO;
    let mut pedestrians = std::collections::BTreeMap::new();
    sim.start(now, &mut out);
    while !sim.is_done() {
        let batch: Vec<Output> = std::mem::take(&mut out);
        if batch.is_empty() {
            now = sim.deadline().unwrap();
            sim.on_deadline(now, &mut out);
            continue;
        }
        for o in batch {
            match o {
                Output::Scene(scene) => {
                    pedestrians.insert(
                        scene.episode_id,
                        (scene.pedestrians.len(), scene.occluders.len()),
                    );
                    let beliefs = infer.on_scene(&scene).0.unwrap();
                    sim.on_beliefs(&beliefs);
                    policy.on_beliefs(&beliefs, now).unwrap();
                    let d = policy.on_scene(&scene, now).decision().unwrap();
                    sim.on_command(&d.to_scene_command(&scene), now, &mut out);
                }
                Output::Observation(_) => panic!("a protocol run publishes scenes only"),
                _ => {}
            }
        }
    }
    // The file's pedestrians and parked vehicles, then the empty road.
    let test = ScenarioConfig::from_file(Path::new(&scene_file)).unwrap();
    assert_eq!(
        pedestrians,
        [
            (0, (test.pedestrians.len(), test.occluders.len())),
            (1, (0, 0))
        ]
        .into()
    );
    sim.summary(1.0)
}

#[test]
fn a_protocol_run_pairs_the_test_with_the_empty_road_on_one_seed() {
    let autoware = PolicyParams {
        base_policy: lkmrl_nodes::config::BasePolicy::Autoware,
        ..PolicyParams::default()
    };
    let s = run_protocol("scenarios/cpnco-50.yaml", 40.0, autoware);
    let [test, empty] = &s.episodes[..] else {
        panic!("{:?}", s.episodes)
    };
    assert_eq!(test.seed, empty.seed);
    assert_eq!(test.seed, lkmrl_sim::derive_seed(2024, 0));
    assert_eq!(test.pedestrian_model, "walk_5kmh");
    assert_eq!(empty.pedestrian_model, lkmrl_nodes::sim_core::EMPTY_ROAD);
    assert_eq!(empty.outcome, lkmrl_nodes::report::EpisodeOutcome::Arrived);
    assert_eq!(empty.impact_speed_kmh, None);
    assert_eq!(test.missed_deadlines + empty.missed_deadlines, 0);
    // The shielded Autoware-style car stops for the hidden child and loses
    // time against the empty road.
    assert_eq!(test.outcome, lkmrl_nodes::report::EpisodeOutcome::Arrived);
    assert!(test.time_to_destination.unwrap() > empty.time_to_destination.unwrap());
}

#[test]
fn an_unshielded_autoware_car_hits_the_hidden_child_and_the_impact_is_recorded() {
    // Unshielded at 30 km/h, the Autoware-style car cannot stop for the
    // child stepping out (docs/results/protocol.md: impact at 30 km/h).
    let autoware = PolicyParams {
        base_policy: lkmrl_nodes::config::BasePolicy::Autoware,
        safety: lkmrl_nodes::config::SafetyParams {
            enabled: false,
            ..Default::default()
        },
        ..PolicyParams::default()
    };
    let s = run_protocol("scenarios/cpnco-50.yaml", 30.0, autoware);
    let test = &s.episodes[0];
    assert_eq!(test.outcome, lkmrl_nodes::report::EpisodeOutcome::Collision);
    let impact = test.impact_speed_kmh.unwrap();
    assert!(impact > 0.0 && impact <= 30.0 + 1e-3, "{impact}");
    assert!(test.min_clearance.unwrap() <= 0.0);
    assert_eq!(test.min_distance, 0.0);
}
