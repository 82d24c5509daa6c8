//! Runs each level-0 pedestrian type against the level-0 car and prints one
//! line per type: outcome counts, mean return, time to destination.
//!
//! `cargo run --release -p lkmrl-sim --example level0_table -- [episodes] [seed]`

use lkmrl_sim::{
    run_episode, Env, Level0Car, Level0Pedestrian, Outcome, PedestrianType, ScenarioConfig,
};

fn main() {
    let mut args = std::env::args().skip(1);
    let episodes: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(1000);
    let seed: u64 = args.next().and_then(|a| a.parse().ok()).unwrap_or(0);
    let cfg = ScenarioConfig::default();
    let mut env = Env::new(&cfg);
    let mut car = Level0Car::new(&cfg);
    println!("level-0 car vs level-0 pedestrians, {episodes} episodes each, seed {seed}");
    println!(
        "{:<14} {:>9} {:>8} {:>8} {:>11} {:>10} {:>10}",
        "pedestrian", "collision", "arrived", "timeout", "mean return", "mean t (s)", "mean v"
    );
    for kind in PedestrianType::ALL {
        let mut ped = Level0Pedestrian::new(kind, &cfg);
        let (mut counts, mut ret, mut t, mut v) = ([0u64; 3], 0.0f64, 0.0f64, 0.0f64);
        for k in 0..episodes {
            let s = run_episode(
                &mut env,
                &mut car,
                &mut ped,
                lkmrl_sim::derive_seed(seed, k),
            );
            counts[match s.outcome {
                Outcome::Collision => 0,
                Outcome::Arrived => 1,
                Outcome::Timeout => 2,
            }] += 1;
            ret += s.car_return as f64;
            t += s.time_to_destination.unwrap_or(0.0) as f64;
            v += s.mean_car_speed as f64;
        }
        let n = episodes as f64;
        println!(
            "{:<14} {:>8.1}% {:>8} {:>8} {:>11.2} {:>10.2} {:>10.2}",
            kind.name(),
            100.0 * counts[0] as f64 / n,
            counts[1],
            counts[2],
            ret / n,
            if counts[1] > 0 {
                t / counts[1] as f64
            } else {
                f64::NAN
            },
            v / n
        );
    }
}
