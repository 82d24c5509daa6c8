//! The decision path (input gate, COLA, action selection, safety shield),
//! the belief update and the COLA update allocate nothing (a counting
//! global allocator in this test binary proves it).

mod common;

use lkmrl_agent::test_support;
use lkmrl_agent::{
    ActionSelection, BeliefConfig, BeliefFilter, CarController, CarPolicy, ColaAdapter, ColaConfig,
    ControllerConfig, GradientDtype, MixRule, NoBeliefs, OnlineCar, PolicyAgent, TrackBeliefs,
    TrackConfig,
};
use lkmrl_sim::alloc_count::{allocations_in, CountingAllocator};
use lkmrl_sim::{
    Agent, Curb, Direction, Env, Level0Car, Level0Pedestrian, Motion, OccluderSpec, PedestrianSpec,
    PedestrianType, ScenarioConfig, Scene, SceneSnapshot, SceneTracker, SceneView, SimRng,
};
use rand::SeedableRng;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

/// The allocator counts every thread: the tests take turns.
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn decisions_beliefs_and_cola_updates_allocate_nothing() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let cfg = ScenarioConfig::default();
    let names = ["level0_type1", "level0_type2", "level0_type3", "level1"];
    let net = test_support::random_net(1);
    let mut policy = PolicyAgent::new(net.clone(), "car", ActionSelection::Sample);
    let mut greedy = PolicyAgent::new(net.clone(), "car", ActionSelection::Greedy);
    let new_belief = || {
        BeliefFilter::standard(
            &cfg,
            Some(test_support::random_net(2)),
            BeliefConfig::default(),
        )
        .unwrap()
    };
    let mut belief = new_belief();
    let buffer = common::random_buffer(&names, 3, 30, GradientDtype::F16, 3);
    let f32_buffer = common::random_buffer(&names, 3, 30, GradientDtype::F32, 3);
    let votes = ColaConfig {
        mix_rule: MixRule::ArgmaxVotes,
        ..ColaConfig::default()
    };
    let mut adapters = [
        ColaAdapter::new(
            net.actor_params(),
            buffer.clone(),
            &names,
            ColaConfig::default(),
        )
        .unwrap(),
        ColaAdapter::new(net.actor_params(), f32_buffer, &names, votes).unwrap(),
    ];
    let cola = ColaAdapter::new(net.actor_params(), buffer, &names, ColaConfig::default()).unwrap();
    let controller =
        |policy: CarPolicy| CarController::new(policy, &cfg, ControllerConfig::default()).unwrap();
    let mut cola_car = OnlineCar::new(
        controller(CarPolicy::Network {
            net: net.clone(),
            cola: Some(cola),
        }),
        Some(TrackBeliefs::new(new_belief(), TrackConfig::default())),
    );
    let mut rule_car = controller(CarPolicy::Scripted(Box::new(lkmrl_sim::RuleCar::new(
        &cfg,
        &lkmrl_sim::RuleCarConfig::default(),
    ))));
    let mut env = Env::new(&cfg);
    let mut car = Level0Car::new(&cfg);
    let mut ped = Level0Pedestrian::new(PedestrianType::Type1, &cfg);
    let mut rng = SimRng::seed_from_u64(0);

    let mut episode = 0;
    let mut step = 0u32;
    let mut updates = 0;
    let mut o = env.reset(episode);
    let mut view = SceneView::from_observation(&cfg, &o);
    let count = allocations_in(|| {
        for _ in 0..5_000 {
            std::hint::black_box(policy.act(&o, &mut rng));
            std::hint::black_box(greedy.act(&o, &mut rng));
            std::hint::black_box(net.value(&o));
            belief.update(step, &o);
            for adapter in &mut adapters {
                updates += usize::from(adapter.on_step(step, belief.probabilities(), &mut rng));
            }
            std::hint::black_box(cola_car.decide(step, &o));
            view.set_from_observation(&cfg, &o);
            std::hint::black_box(rule_car.decide(step, &view, &NoBeliefs));
            let a = car.act(&o, &mut rng).action;
            let b = ped.act(&o, &mut rng).action;
            step += 1;
            if env.step(a, b).outcome.is_some() {
                episode += 1;
                o = env.reset(episode);
                step = 0;
                belief.reset();
                adapters.iter_mut().for_each(ColaAdapter::reset);
                cola_car.begin_episode(episode);
                rule_car.begin_episode(episode);
            } else {
                o = env.observation();
            }
        }
    });
    assert_eq!(count, 0, "allocations during 5 000 steps");
    assert!(
        episode > 10 && updates > 100,
        "{episode} episodes, {updates} updates"
    );
    assert!(belief.update_count() > 0);
}

/// A scene of 8 pedestrians (crossing from both curbs, walking along the
/// lane and beside it) and 4 parked vans: stepping the scene, tracking its
/// snapshots, one belief per track and the shielded decision with
/// phantoms and remembered tracks allocate nothing once warm.
#[test]
fn a_full_scene_decision_allocates_nothing() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let mut cfg = ScenarioConfig::default();
    let crossing = |x: f32, from: Curb| PedestrianSpec {
        model: None,
        motion: Motion::Crossing { x, from },
        start_delay: Some(0.2),
        radius: None,
        initial_speed: None,
    };
    cfg.pedestrians = vec![
        crossing(19.0, Curb::Near),
        crossing(27.0, Curb::Far),
        crossing(33.5, Curb::Near),
        crossing(45.0, Curb::Far),
        crossing(52.0, Curb::Near),
        PedestrianSpec {
            motion: Motion::Along {
                x: 40.0,
                y: -1.75,
                direction: Direction::WithTraffic,
            },
            ..crossing(0.0, Curb::Near)
        },
        PedestrianSpec {
            motion: Motion::Along {
                x: 50.0,
                y: 4.2,
                direction: Direction::AgainstTraffic,
            },
            ..crossing(0.0, Curb::Near)
        },
        PedestrianSpec {
            motion: Motion::Along {
                x: 10.0,
                y: -3.3,
                direction: Direction::WithTraffic,
            },
            ..crossing(0.0, Curb::Near)
        },
    ];
    let van = |x_min: f32, y_min: f32| OccluderSpec {
        x_min,
        x_max: x_min + 4.5,
        y_min,
        y_max: y_min + 1.8,
    };
    cfg.occluders = vec![
        van(13.0, -5.6),
        van(20.0, -5.6),
        van(28.0, 0.4),
        van(36.0, -5.6),
    ];
    cfg.validate().unwrap();
    let net = test_support::random_net(1);
    let filter = BeliefFilter::standard(
        &cfg,
        Some(test_support::random_net(2)),
        BeliefConfig::default(),
    )
    .unwrap();
    let names: Vec<&str> = filter.names().collect();
    let buffer = common::random_buffer(&names, 3, 30, GradientDtype::F16, 3);
    let cola = ColaAdapter::new(net.actor_params(), buffer, &names, ColaConfig::default()).unwrap();
    let mut car = OnlineCar::new(
        CarController::new(
            CarPolicy::Network {
                net,
                cola: Some(cola),
            },
            &cfg,
            ControllerConfig::default(),
        )
        .unwrap(),
        Some(TrackBeliefs::new(filter, TrackConfig::default())),
    );
    let mut scene = Scene::new(&cfg);
    let mut peds: Vec<Level0Pedestrian> = (0..scene.len())
        .map(|i| Level0Pedestrian::new(PedestrianType::ALL[i % 3], &cfg))
        .collect();
    let mut tracker = SceneTracker::new();
    let mut snapshot = SceneSnapshot::default();
    let mut actions = Vec::with_capacity(scene.len());
    let mut rng = SimRng::seed_from_u64(5);
    let (mut episode, mut steps) = (0u32, 0u32);
    let mut play = |count: u32, episode: &mut u32, steps: &mut u32| {
        for _ in 0..count {
            if scene.outcome().is_some() || *steps == 0 {
                scene.reset(u64::from(*episode));
                tracker.reset();
                car.begin_episode(u64::from(*episode));
                *episode += 1;
            }
            scene.snapshot_into(*episode, &mut snapshot);
            let view = tracker.update(&cfg, &snapshot);
            let d = car.decide_view(scene.steps(), view);
            actions.clear();
            for (i, p) in peds.iter_mut().enumerate() {
                actions.push(p.act(&scene.observation(i), &mut rng).action);
            }
            scene.step(d.action, &actions);
            *steps += 1;
        }
    };
    play(50, &mut episode, &mut steps);
    let count = allocations_in(|| play(5_000, &mut episode, &mut steps));
    assert_eq!(count, 0, "allocations during 5 000 scene steps");
    assert!(episode > 5, "{episode} episodes");
}
