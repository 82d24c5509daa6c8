//! Simulator throughput: raw `Env::step` and whole episodes with the
//! level-0 agents. Throughput is reported in environment steps.

use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use lkmrl_sim::{
    run_episode, Action, Env, Level0Car, Level0Pedestrian, PedestrianType, ScenarioConfig,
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

criterion_group!(benches, single);
criterion_main!(benches);
