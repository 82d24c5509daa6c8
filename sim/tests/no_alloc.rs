//! The simulator step and the level-0 decisions allocate nothing (a
//! counting global allocator in this test binary proves it).

use lkmrl_sim::{
    Agent, BatchEnv, Env, Level0Car, Level0Pedestrian, PedestrianType, ScenarioConfig, SimRng,
};
use rand::SeedableRng;
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    // Only this test's thread is counted: the harness allocates on its own.
    static COUNTING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.with(|c| c.get()) {
            ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn stepping_allocates_nothing() {
    let cfg = ScenarioConfig::default();
    let mut env = Env::new(&cfg);
    let mut car = Level0Car::new(&cfg);
    let mut ped = Level0Pedestrian::new(PedestrianType::Type1, &cfg);
    let mut rng = SimRng::seed_from_u64(0);
    let mut batch = BatchEnv::new(&cfg, 16, 0);
    let mut out = batch.new_step_buffer();
    let cars = vec![lkmrl_sim::Action::Accelerate; 16];
    let peds = vec![lkmrl_sim::Action::Cruise; 16];

    COUNTING.with(|c| c.set(true));
    let before = ALLOCATIONS.load(Ordering::Relaxed);
    let mut episode = 0;
    env.reset(episode);
    for _ in 0..20_000 {
        let o = env.observation();
        let a = car.act(&o, &mut rng).action;
        let b = ped.act(&o, &mut rng).action;
        if env.step(a, b).outcome.is_some() {
            episode += 1;
            env.reset(episode);
        }
        batch.step(&cars, &peds, &mut out);
    }
    let after = ALLOCATIONS.load(Ordering::Relaxed);
    COUNTING.with(|c| c.set(false));
    assert_eq!(after - before, 0, "allocations during 20 000 steps");
    assert!(episode > 10);
}
