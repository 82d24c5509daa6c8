//! The decision path (input gate, COLA, action selection, safety shield),
//! the belief update and the COLA update allocate nothing (a counting
//! global allocator in this test binary proves it).

mod common;

use lkmrl_agent::test_support;
use lkmrl_agent::{
    ActionSelection, BeliefConfig, BeliefFilter, CarController, CarPolicy, ColaAdapter, ColaConfig,
    ControllerConfig, GradientDtype, MixRule, OnlineCar, PolicyAgent,
};
use lkmrl_sim::alloc_count::{allocations_in, CountingAllocator};
use lkmrl_sim::{Agent, Env, Level0Car, Level0Pedestrian, PedestrianType, ScenarioConfig, SimRng};
use rand::SeedableRng;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn decisions_beliefs_and_cola_updates_allocate_nothing() {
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
        Some(new_belief()),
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
            std::hint::black_box(rule_car.decide(step, &o, &[]));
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
