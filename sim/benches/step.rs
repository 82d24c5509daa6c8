//! Simulator throughput: raw `Env::step`, whole episodes with the level-0
//! agents, and `Scene::step` of a random street with 8 pedestrians and 4
//! parked vans. Throughput is reported in environment steps.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use lkmrl_sim::street::StreetSpec;
use lkmrl_sim::{
    run_episode, Action, Env, Level0Car, Level0Pedestrian, PedestrianType, ScenarioConfig, Scene,
};
use std::hint::black_box;

/// A fixed action cycle so the benchmark measures the step, not a generator.
const CYCLE: [(Action, Action); 4] = [
    (Action::Accelerate, Action::Accelerate),
    (Action::Cruise, Action::Accelerate),
    (Action::Decelerate, Action::Cruise),
    (Action::Cruise, Action::Decelerate),
];

fn single(c: &mut Criterion) {
    let cfg = ScenarioConfig::default();
    let mut g = c.benchmark_group("single_env");
    const STEPS: u64 = 10_000;
    g.throughput(Throughput::Elements(STEPS));
    g.bench_function("step", |b| {
        let mut env = Env::new(&cfg);
        let mut episode = 0;
        env.reset(episode);
        b.iter(|| {
            for k in 0..STEPS as usize {
                let (car, ped) = CYCLE[k & 3];
                if env.step(car, ped).outcome.is_some() {
                    episode += 1;
                    env.reset(episode);
                }
            }
            black_box(env.observation())
        })
    });
    g.finish();

    let mut g = c.benchmark_group("episode_level0");
    g.bench_function("type1_vs_level0_car", |b| {
        let mut env = Env::new(&cfg);
        let mut car = Level0Car::new(&cfg);
        let mut ped = Level0Pedestrian::new(PedestrianType::Type1, &cfg);
        let mut seed = 0;
        b.iter(|| {
            seed += 1;
            black_box(run_episode(&mut env, &mut car, &mut ped, seed))
        })
    });
    g.finish();
}

/// `Scene::step` (car and 8 pedestrians moved, clearances, outcome,
/// rewards, line of sight to every pedestrian past 4 vans) over streets of
/// `StreetSpec` (seeds 0, 1, … with 4 vans, one hiding a pedestrian), each
/// played to its end with a fixed action cycle, then the next street.
fn scene(c: &mut Criterion) {
    let base = ScenarioConfig::default();
    let spec = StreetSpec {
        pedestrians: 8,
        occluders: 4,
        hidden: true,
        ..StreetSpec::default()
    };
    let mut scenes: Vec<Scene> = (0..)
        .map(|seed| spec.draw(&base, seed))
        .filter(|cfg| cfg.occluders.len() == 4)
        .take(16)
        .map(|cfg| Scene::new(&cfg))
        .collect();
    let mut g = c.benchmark_group("scene");
    const STEPS: u64 = 1_000;
    g.throughput(Throughput::Elements(STEPS));
    g.bench_function("step_8_pedestrians_4_vans", |b| {
        let (mut k, mut episode) = (0, 0);
        scenes[k].reset(episode);
        let mut peds = [Action::Cruise; 8];
        b.iter(|| {
            for t in 0..STEPS as usize {
                let (car, ped) = CYCLE[t & 3];
                peds.iter_mut().for_each(|a| *a = ped);
                if scenes[k].step(car, &peds).outcome.is_some() {
                    k = (k + 1) % scenes.len();
                    episode += 1;
                    scenes[k].reset(episode);
                }
            }
            black_box(scenes[k].car().x)
        })
    });
    g.finish();
}

criterion_group!(benches, single, scene);
criterion_main!(benches);
