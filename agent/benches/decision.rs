//! Vehicle-side latencies: one decision (observation → probabilities →
//! action), the safety shield's check alone, the whole decision of the
//! policy node's core (input gate → network → selection → shield), one
//! belief update over the four SPEC hypotheses (one a level-1 network), one
//! COLA update with D = 200.

use criterion::{criterion_group, criterion_main, Criterion};
use lkmrl_agent::test_support::{random_buffer, random_net};
use lkmrl_agent::{
    ActionSelection, BeliefConfig, BeliefFilter, CarController, CarPolicy, ColaAdapter, ColaConfig,
    ControllerConfig, GradientDtype, NoBeliefs, PolicyAgent, Shield, ShieldConfig,
};
use lkmrl_sim::{
    run_episode_with, Action, Agent, Env, Level0Car, Level0Pedestrian, Observation, PedestrianType,
    ScenarioConfig, SceneView, Script, ScriptedPedestrian, SimRng,
};
use rand::SeedableRng;
use std::hint::black_box;

fn decision(c: &mut Criterion) {
    let mut agent = PolicyAgent::new(random_net(1), "bench", ActionSelection::Sample);
    let mut rng = SimRng::seed_from_u64(0);
    let observations = type1_stream(8);
    let mut i = 0;
    c.bench_function("decision/obs_to_action", |b| {
        b.iter(|| {
            i = (i + 1) % observations.len();
            black_box(agent.act(black_box(&observations[i].1), &mut rng))
        })
    });
}

/// The shield alone, proposing ACCELERATE (the check that must look
/// furthest ahead): over a stream of whole episodes (mostly far from any
/// conflict, as driving is), and over the hard states only — the car within
/// stopping distance of the crossing with the pedestrian able to reach the
/// lane, where both fallback plans are simulated.
fn shield(c: &mut Criterion) {
    let cfg = ScenarioConfig::default();
    let s = Shield::new(&cfg, ShieldConfig::default()).unwrap();
    let stream: Vec<SceneView> = dash_stream(16)
        .into_iter()
        .map(|(_, o)| SceneView::from_observation(&cfg, &o))
        .collect();
    let hard: Vec<SceneView> = stream
        .iter()
        .filter(|o| {
            let v = s.check(o, Action::Accelerate, &[], None);
            v.reason.is_some() || v.plan == Some(lkmrl_sim::Plan::Clear)
        })
        .cloned()
        .collect();
    assert!(!hard.is_empty());
    let mut g = c.benchmark_group("shield");
    for (name, obs) in [("check_episode_stream", &stream), ("check_conflict", &hard)] {
        let mut i = 0;
        g.bench_function(name, |b| {
            b.iter(|| {
                i = (i + 1) % obs.len();
                black_box(s.check(black_box(&obs[i]), Action::Accelerate, &[], None))
            })
        });
    }
    g.finish();
}

/// The policy node's whole decision (`CarController::decide`, no COLA):
/// gate, forward pass, sampling, shield.
fn controller(c: &mut Criterion) {
    let cfg = ScenarioConfig::default();
    let mut car = CarController::new(
        CarPolicy::Network {
            net: random_net(1),
            cola: None,
        },
        &cfg,
        ControllerConfig::default(),
    )
    .unwrap();
    let stream: Vec<(u32, SceneView)> = dash_stream(16)
        .into_iter()
        .map(|(s, o)| (s, SceneView::from_observation(&cfg, &o)))
        .collect();
    let mut i = 0;
    c.bench_function("decision/controller_shielded", |b| {
        b.iter(|| {
            i = (i + 1) % stream.len();
            let (step, o) = &stream[i];
            if *step == 0 {
                car.begin_episode(i as u64);
            }
            black_box(car.decide(*step, black_box(o), &NoBeliefs))
        })
    });
}

fn belief(c: &mut Criterion) {
    let cfg = ScenarioConfig::default();
    let mut filter =
        BeliefFilter::standard(&cfg, Some(random_net(2)), BeliefConfig::default()).unwrap();
    let stream = type1_stream(8);
    let mut i = 0;
    c.bench_function("belief/update_4_hypotheses", |b| {
        b.iter(|| {
            i += 1;
            if i == stream.len() {
                i = 0;
                filter.reset();
            }
            let (step, o) = &stream[i];
            black_box(filter.update(*step, o))
        })
    });
}

fn cola(c: &mut Criterion) {
    let names = ["level0_type1", "level0_type2", "level0_type3", "level1"];
    let belief = [0.4, 0.3, 0.2, 0.1];
    let base = random_net(3);
    let mut g = c.benchmark_group("cola/update_d200");
    // (label, episodes per hypothesis, windows, dtype): "shipped_mean" has
    // the shape of models/cola_buffer.safetensors (mean form: one stored
    // episode of 60 windows per hypothesis, f32, 1.7 MB); "10_episodes"
    // a small full-form buffer (7 MB in f16); "100_episodes" a larger one
    // (72 MB in f16), whose draws rarely repeat and miss cache.
    let cases = [
        ("shipped_mean_f32", 1, 60, GradientDtype::F32),
        ("10_episodes_f16", 10, 30, GradientDtype::F16),
        ("100_episodes_f16", 100, 30, GradientDtype::F16),
    ];
    for (label, episodes, windows, dtype) in cases {
        let buffer = random_buffer(&names, episodes, windows, dtype, 1.0, 4);
        let mut adapter =
            ColaAdapter::new(base.actor_params(), buffer, &names, ColaConfig::default()).unwrap();
        let mut rng = SimRng::seed_from_u64(5);
        let mut k = 0u32;
        let last = windows as u32 - 1;
        g.bench_function(label, |b| {
            b.iter(|| {
                // A step that triggers an update, windows 1..last in turn.
                k = k % last + 1;
                black_box(adapter.on_step(10 * k, &belief, &mut rng))
            })
        });
    }
    g.finish();
}

/// `(step, s_t)` of a few episodes of a type-1 pedestrian against the
/// level-0 car (mostly informative belief updates).
fn type1_stream(episodes: u64) -> Vec<(u32, Observation)> {
    let cfg = ScenarioConfig::default();
    stream(
        episodes,
        &mut Level0Pedestrian::new(PedestrianType::Type1, &cfg),
    )
}

/// The same with the scripted dashing pedestrian (the most conflicts).
fn dash_stream(episodes: u64) -> Vec<(u32, Observation)> {
    let cfg = ScenarioConfig::default();
    stream(episodes, &mut ScriptedPedestrian::new(Script::Dash, &cfg))
}

fn stream(episodes: u64, ped: &mut dyn Agent) -> Vec<(u32, Observation)> {
    let cfg = ScenarioConfig::default();
    let mut env = Env::new(&cfg);
    let mut car = Level0Car::new(&cfg);
    let mut out = Vec::new();
    for seed in 0..episodes {
        out.push((0, env.reset(seed)));
        let mut step = 0;
        run_episode_with(&mut env, &mut car, ped, seed, |r| {
            step += 1;
            out.push((step, *r.next_observation));
        });
    }
    out
}

criterion_group!(benches, decision, shield, controller, belief, cola);
criterion_main!(benches);
