//! The simulator step and the level-0 decisions allocate nothing (a
//! counting global allocator in this test binary proves it).

use lkmrl_sim::alloc_count::{allocations_in, CountingAllocator};
use lkmrl_sim::{Agent, Env, Level0Car, Level0Pedestrian, PedestrianType, ScenarioConfig, SimRng};
use rand::SeedableRng;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn stepping_allocates_nothing() {
    let cfg = ScenarioConfig::default();
    let mut env = Env::new(&cfg);
    let mut car = Level0Car::new(&cfg);
    let mut ped = Level0Pedestrian::new(PedestrianType::Type1, &cfg);
    let mut rng = SimRng::seed_from_u64(0);

    let mut episode = 0;
    env.reset(episode);
    let count = allocations_in(|| {
        for _ in 0..20_000 {
            let o = env.observation();
            let a = car.act(&o, &mut rng).action;
            let b = ped.act(&o, &mut rng).action;
            if env.step(a, b).outcome.is_some() {
                episode += 1;
                env.reset(episode);
            }
        }
    });
    assert_eq!(count, 0, "allocations during 20 000 steps");
    assert!(episode > 10);
}
