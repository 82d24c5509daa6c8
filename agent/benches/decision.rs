//! Vehicle-side latencies: one decision (observation → probabilities →
//! action), the safety shield's check alone, the whole decision of the
//! policy node's core (input gate → network → selection → shield), one
//! belief update over the four SPEC hypotheses (one a level-1 network), one
//! COLA update with D = 200 — for the paper's single pedestrian, and the
//! shield, the decision and the per-track beliefs over random streets of
//! 8 pedestrians and 4 parked vans.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use lkmrl_agent::test_support::{random_buffer, random_net};
use lkmrl_agent::{
    ActionSelection, BeliefConfig, BeliefFilter, CarController, CarPolicy, ColaAdapter, ColaConfig,
    Combination, ControllerConfig, GradientDtype, NoBeliefs, PolicyAgent, Shield, ShieldConfig,
    TrackBeliefs, TrackConfig,
};
use lkmrl_sim::street::StreetSpec;
use lkmrl_sim::{
    derive_seed, run_episode_with, Action, Agent, Env, Level0Car, Level0Pedestrian, Observation,
    PedestrianModel, PedestrianType, ScenarioConfig, Scene, SceneSnapshot, SceneTracker, SceneView,
    Script, ScriptedPedestrian, SimRng,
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
/// lane, where both fallback plans are simulated. The stream's car is the
/// unshielded level-0 car: most hard states admit no action at all, so
/// their check simulates all four (action, plan) pairs to their failure.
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

/// The shield alone and the whole shielded decision (no COLA) over the
/// steps of random streets with 8 pedestrians and 4 parked vans, one of
/// them hiding a pedestrian who steps out at the phantom speed (see
/// [`street_stream`]), for both combination rules.
fn scene(c: &mut Criterion) {
    let cfg = ScenarioConfig::default();
    let stream = street_stream(&cfg, 8, 4, true, 24);
    let s = Shield::new(&cfg, ShieldConfig::default()).unwrap();
    let mut g = c.benchmark_group("scene_8p4o");
    let mut i = 0;
    g.bench_function("shield_check", |b| {
        b.iter(|| {
            i = (i + 1) % stream.len();
            black_box(s.check(black_box(&stream[i].1), Action::Accelerate, &[], None))
        })
    });
    for combination in [Combination::MostRestrictive, Combination::MostCritical] {
        let mut car = CarController::new(
            CarPolicy::Network {
                net: random_net(1),
                cola: None,
            },
            &cfg,
            ControllerConfig {
                combination,
                ..ControllerConfig::default()
            },
        )
        .unwrap();
        let mut i = 0;
        g.bench_function(format!("decision_shielded/{}", combination.name()), |b| {
            b.iter(|| {
                i = (i + 1) % stream.len();
                let (step, view) = &stream[i];
                if *step == 0 {
                    car.begin_episode(i as u64);
                }
                black_box(car.decide(*step, black_box(view), &NoBeliefs))
            })
        });
    }
    g.finish();
}

/// One `TrackBeliefs::update` over 8 pedestrians all in view (streets
/// without vans), i.e. 8 per-track updates of the four SPEC hypotheses
/// (one a level-1 network); criterion's throughput is per track.
fn track_beliefs(c: &mut Criterion) {
    let cfg = ScenarioConfig::default();
    let stream = street_stream(&cfg, 8, 0, false, 16);
    assert!(stream.iter().all(|(_, v)| v.pedestrians.len() == 8));
    let filter =
        BeliefFilter::standard(&cfg, Some(random_net(2)), BeliefConfig::default()).unwrap();
    let mut tracks = TrackBeliefs::new(filter, TrackConfig::default());
    let mut g = c.benchmark_group("belief");
    g.throughput(Throughput::Elements(8));
    let mut i = 0;
    g.bench_function("track_update_8_tracks", |b| {
        b.iter(|| {
            i = (i + 1) % stream.len();
            let (step, view) = &stream[i];
            if *step == 0 {
                tracks.reset();
            }
            tracks.update(&cfg, *step, black_box(view));
            black_box(tracks.belief(0).first().copied())
        })
    });
    g.finish();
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

/// `(step, view)` of every step of `streets` random streets
/// (`lkmrl_sim::street::StreetSpec`, seeds 0, 1, … skipping draws with
/// fewer than `vans` vans) with `pedestrians` pedestrians, each an
/// adversary, a uniform walker, a level-0 type, a script or a level-1
/// network (random weights), driven by the shielded random-network car
/// (most-restrictive rule, sampled actions); the views are what the car
/// side sees (hidden pedestrians left out).
fn street_stream(
    base: &ScenarioConfig,
    pedestrians: usize,
    vans: usize,
    hidden: bool,
    streets: usize,
) -> Vec<(u32, SceneView)> {
    let mut models = vec![
        Some(PedestrianModel::Adversary),
        Some(PedestrianModel::Uniform),
        Some(PedestrianModel::Level1),
    ];
    models.extend(PedestrianType::ALL.map(|t| Some(PedestrianModel::Level0(t))));
    models.extend(Script::ALL.map(|s| Some(PedestrianModel::Script(s))));
    let spec = StreetSpec {
        pedestrians,
        occluders: vans,
        hidden,
        models,
        ..StreetSpec::default()
    };
    let mut car = CarController::new(
        CarPolicy::Network {
            net: random_net(1),
            cola: None,
        },
        base,
        ControllerConfig::default(),
    )
    .unwrap();
    let mut rng = SimRng::seed_from_u64(7);
    let mut out = Vec::new();
    let mut played = 0;
    for seed in 0.. {
        if played == streets {
            break;
        }
        let cfg = spec.draw(base, seed);
        if cfg.occluders.len() != vans {
            continue;
        }
        played += 1;
        let mut scene = Scene::new(&cfg);
        let mut agents: Vec<Box<dyn Agent + Send>> = scene
            .pedestrians()
            .iter()
            .map(|p| {
                p.model.and_then(|m| m.agent(&cfg)).unwrap_or_else(|| {
                    Box::new(PolicyAgent::new(
                        random_net(2),
                        "level1",
                        ActionSelection::Sample,
                    ))
                })
            })
            .collect();
        let episode = derive_seed(seed, 1);
        scene.reset(episode);
        car.begin_episode(episode);
        agents.iter_mut().for_each(|a| a.reset());
        let mut tracker = SceneTracker::new();
        let mut snapshot = SceneSnapshot::default();
        let mut actions = vec![Action::Cruise; scene.len()];
        loop {
            scene.snapshot_into(0, &mut snapshot);
            let view = tracker.update(&cfg, &snapshot);
            out.push((scene.steps(), view.clone()));
            let d = car.decide(scene.steps(), view, &NoBeliefs);
            for (k, a) in agents.iter_mut().enumerate() {
                actions[k] = a.act(&scene.observation(k), &mut rng).action;
            }
            if scene.step(d.action, &actions).outcome.is_some() {
                break;
            }
        }
    }
    out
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

criterion_group!(
    benches,
    decision,
    shield,
    controller,
    belief,
    cola,
    scene,
    track_beliefs
);
criterion_main!(benches);
