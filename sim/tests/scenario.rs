//! Behaviour of the scenario against SPEC §2, on hand-computed cases.

use lkmrl_sim::{
    obs, run_episode, run_episode_with, Action, Agent, Env, Level0Car, Level0Pedestrian, Outcome,
    PedestrianType, ScenarioConfig, SimRng,
};
use lkmrl_sim::{StepResult, WorldState};
use rand::SeedableRng;

fn close(a: f32, b: f32, tol: f32) -> bool {
    (a - b).abs() <= tol
}

/// A state with the pedestrian held at the curb for a long time.
fn state(
    car_x: f32,
    car_speed: f32,
    ped_y: f32,
    ped_speed: f32,
    ped_wait_steps: u32,
) -> WorldState {
    WorldState {
        step: 0,
        car_x,
        car_speed,
        car_action: Action::Cruise,
        ped_y,
        ped_speed,
        ped_action: Action::Cruise,
        ped_wait_steps,
        ped_crossed: false,
    }
}

fn env_at(cfg: &ScenarioConfig, s: WorldState) -> Env {
    let mut env = Env::new(cfg);
    env.set_state(s);
    env
}

#[test]
fn car_speed_is_clipped_to_its_range() {
    let cfg = ScenarioConfig::default();
    let mut env = env_at(&cfg, state(0.0, 14.95, -5.0, 0.0, 1000));
    env.step(Action::Accelerate, Action::Cruise);
    assert_eq!(env.state().car_speed, 15.0);
    let mut env = env_at(&cfg, state(0.0, 0.1, -5.0, 0.0, 1000));
    env.step(Action::Decelerate, Action::Cruise);
    assert_eq!(env.state().car_speed, 0.0);
    assert_eq!(env.state().car_x, 0.0, "a stopped car does not move");
}

#[test]
fn car_kinematics_are_semi_implicit_euler() {
    let cfg = ScenarioConfig::default();
    let mut env = env_at(&cfg, state(10.0, 8.0, -5.0, 0.0, 1000));
    env.step(Action::Accelerate, Action::Cruise);
    assert!(close(env.state().car_speed, 8.125, 1e-6));
    assert!(close(env.state().car_x, 10.0 + 8.125 * 0.05, 1e-5));
    env.step(Action::Decelerate, Action::Cruise);
    assert!(close(env.state().car_speed, 7.875, 1e-6));
}

#[test]
fn pedestrian_speed_is_clipped_and_curbs_stop_it() {
    let cfg = ScenarioConfig::default();
    let mut env = env_at(&cfg, state(0.0, 0.0, 0.0, 2.48, 0));
    env.step(Action::Cruise, Action::Accelerate);
    assert_eq!(env.state().ped_speed, 2.5);
    let mut env = env_at(&cfg, state(0.0, 0.0, 0.0, -1.98, 0));
    env.step(Action::Cruise, Action::Decelerate);
    assert_eq!(env.state().ped_speed, -2.0);
    // Stepping back at the near curb: stays there with zero speed.
    let mut env = env_at(&cfg, state(0.0, 0.0, -4.99, -1.0, 0));
    env.step(Action::Cruise, Action::Decelerate);
    assert_eq!(env.state().ped_y, -5.0);
    assert_eq!(env.state().ped_speed, 0.0);
    // Reaching the far curb: stops, counts as crossed, moves no more.
    let mut env = env_at(&cfg, state(0.0, 0.0, 4.98, 1.0, 0));
    env.step(Action::Cruise, Action::Accelerate);
    assert_eq!(env.state().ped_y, 5.0);
    assert_eq!(env.state().ped_speed, 0.0);
    assert!(env.state().ped_crossed);
    env.step(Action::Cruise, Action::Accelerate);
    assert_eq!(env.state().ped_y, 5.0);
    assert_eq!(
        env.observation()[obs::PED_ACTION],
        0.0,
        "a crossed pedestrian applies no action"
    );
}

#[test]
fn pedestrian_waits_its_start_delay() {
    let cfg = ScenarioConfig::default();
    let mut env = env_at(&cfg, state(0.0, 5.0, -5.0, 0.0, 3));
    for _ in 0..3 {
        env.step(Action::Cruise, Action::Accelerate);
        assert_eq!(env.state().ped_y, -5.0);
        assert_eq!(env.observation()[obs::PED_ACTION], 0.0);
    }
    env.step(Action::Cruise, Action::Accelerate);
    assert!(
        env.state().ped_y > -5.0,
        "leaves the curb once the delay is over"
    );
    // The delay drawn at reset lies in [0, 1.5] s.
    for seed in 0..200 {
        env.reset(seed);
        assert!(env.state().ped_wait_steps <= 30);
    }
}

/// Geometry with exactly representable numbers: car body 4 × 2 centred on
/// y = -2, pedestrian radius 0.5, crossing at x = 30.
fn geometry_config() -> ScenarioConfig {
    let mut cfg = ScenarioConfig::default();
    cfg.car.length = 4.0;
    cfg.car.width = 2.0;
    cfg.car.lane_center_y = -2.0;
    cfg.pedestrian.radius = 0.5;
    cfg
}

fn outcome_after_standing_step(cfg: &ScenarioConfig, car_x: f32, ped_y: f32) -> Option<Outcome> {
    let mut env = env_at(cfg, state(car_x, 0.0, ped_y, 0.0, 1000));
    env.step(Action::Cruise, Action::Cruise).outcome
}

#[test]
fn collision_touching_counts_just_missing_does_not() {
    let cfg = geometry_config();
    // Beside the car's left edge (y = -1): touching at y = -0.5.
    assert_eq!(
        outcome_after_standing_step(&cfg, 30.0, -0.5),
        Some(Outcome::Collision)
    );
    assert_eq!(outcome_after_standing_step(&cfg, 30.0, -0.49), None);
    // In front of the bumper (x = car_x + 2): touching at car_x = 27.5.
    assert_eq!(
        outcome_after_standing_step(&cfg, 27.5, -2.0),
        Some(Outcome::Collision)
    );
    assert_eq!(outcome_after_standing_step(&cfg, 27.4, -2.0), None);
    // Corner: the disk centre 0.5 away diagonally touches, 0.51 misses.
    let d = 0.5 / 2f32.sqrt();
    assert_eq!(
        outcome_after_standing_step(&cfg, 28.0 - d, -1.0 + d - 0.001),
        Some(Outcome::Collision)
    );
    assert_eq!(
        outcome_after_standing_step(&cfg, 28.0 - 0.4, -1.0 + 0.4),
        None
    );
    // Inside the body.
    assert_eq!(
        outcome_after_standing_step(&cfg, 30.0, -2.0),
        Some(Outcome::Collision)
    );
}

#[test]
fn pedestrian_behind_the_car_is_no_collision() {
    let cfg = geometry_config();
    assert_eq!(outcome_after_standing_step(&cfg, 32.51, -2.0), None);
    assert_eq!(
        outcome_after_standing_step(&cfg, 32.5, -2.0),
        Some(Outcome::Collision)
    );
    let env = env_at(&cfg, state(33.0, 0.0, -2.0, 0.0, 0));
    assert!(close(env.clearance(), 0.5, 1e-6));
}

#[test]
fn car_rewards_match_hand_computation() {
    let cfg = ScenarioConfig::default();
    let mut env = env_at(&cfg, state(10.0, 8.0, -5.0, 0.0, 1000));
    let r = env.step(Action::Accelerate, Action::Cruise);
    // 0.1 * 8.125 * 0.05 - 0.02
    assert!(close(r.car_reward, 0.020625, 1e-6), "{r:?}");
    // Over the 13.9 m/s limit: 0.1 * 14.5 * 0.05 - 0.02 - 0.2 * 0.6 * 0.05
    let mut env = env_at(&cfg, state(10.0, 14.5, -5.0, 0.0, 1000));
    let r = env.step(Action::Cruise, Action::Cruise);
    assert!(close(r.car_reward, 0.0465, 1e-5), "{r:?}");
}

#[test]
fn arrival_ends_the_episode_with_the_bonus() {
    let cfg = ScenarioConfig::default();
    let mut env = env_at(&cfg, state(59.9, 10.0, -5.0, 0.0, 1000));
    let r = env.step(Action::Cruise, Action::Cruise);
    assert_eq!(r.outcome, Some(Outcome::Arrived));
    assert!(close(r.car_reward, 0.1 * 0.5 - 0.02 + 5.0, 1e-5), "{r:?}");
    // Stepping a finished episode changes nothing.
    let after = env.step(Action::Accelerate, Action::Accelerate);
    assert_eq!(
        after,
        StepResult {
            car_reward: 0.0,
            pedestrian_reward: 0.0,
            outcome: Some(Outcome::Arrived)
        }
    );
    assert!(close(env.state().car_x, 60.4, 1e-4));
}

#[test]
fn collision_costs_both_agents() {
    let cfg = ScenarioConfig::default();
    // Pedestrian standing in the lane at y = -1.75; car bumper reaches it this step.
    let mut env = env_at(&cfg, state(27.2, 10.0, -1.75, 0.0, 1000));
    let r = env.step(Action::Cruise, Action::Cruise);
    assert_eq!(r.outcome, Some(Outcome::Collision));
    assert!(close(r.car_reward, 0.1 * 0.5 - 0.02 - 50.0, 1e-4), "{r:?}");
    assert!(close(r.pedestrian_reward, -0.01 - 10.0, 1e-5), "{r:?}");
}

#[test]
fn pedestrian_rewards_match_hand_computation() {
    let cfg = ScenarioConfig::default();
    let mut env = env_at(&cfg, state(0.0, 0.0, 2.0, 1.0, 0));
    let r = env.step(Action::Cruise, Action::Cruise);
    assert!(close(r.pedestrian_reward, 0.1 * 0.05 - 0.01, 1e-6), "{r:?}");
    let mut env = env_at(&cfg, state(0.0, 0.0, 4.98, 1.0, 0));
    let r = env.step(Action::Cruise, Action::Cruise);
    assert!(
        close(r.pedestrian_reward, 0.1 * 0.02 - 0.01 + 1.0, 1e-5),
        "{r:?}"
    );
    let r = env.step(Action::Cruise, Action::Cruise);
    assert_eq!(r.pedestrian_reward, 0.0, "nothing more once crossed");
}

#[test]
fn horizon_ends_the_episode() {
    let cfg = ScenarioConfig {
        horizon: 3,
        ..ScenarioConfig::default()
    };
    let mut env = env_at(&cfg, state(0.0, 0.0, -5.0, 0.0, 1000));
    assert_eq!(env.step(Action::Cruise, Action::Cruise).outcome, None);
    assert_eq!(env.step(Action::Cruise, Action::Cruise).outcome, None);
    assert_eq!(
        env.step(Action::Cruise, Action::Cruise).outcome,
        Some(Outcome::Timeout)
    );
}

#[test]
fn observation_has_spec_order_and_previous_half() {
    let cfg = ScenarioConfig::default();
    let mut env = env_at(&cfg, state(10.0, 8.0, -1.0, 1.0, 0));
    let before = env.observation();
    assert_eq!(
        before,
        [50.0, 6.0, 8.0, 1.0, 0.0, 0.0, 50.0, 6.0, 8.0, 1.0, 0.0, 0.0]
    );
    env.step(Action::Accelerate, Action::Decelerate);
    let after = env.observation();
    assert_eq!(&after[6..], &before[..6]);
    assert!(close(
        after[obs::CAR_DISTANCE],
        60.0 - (10.0 + 8.125 * 0.05),
        1e-5
    ));
    assert!(close(
        after[obs::PED_DISTANCE],
        5.0 - (-1.0 + 0.95 * 0.05),
        1e-5
    ));
    assert_eq!(after[obs::CAR_ACTION], 1.0);
    assert_eq!(after[obs::PED_ACTION], -1.0);
}

/// Runs a pedestrian type against a parked-far-away car and returns its
/// speed after `steps` steps of moving.
fn speed_profile(kind: PedestrianType, steps: usize) -> Vec<f32> {
    let cfg = ScenarioConfig::default();
    let ped = Level0Pedestrian::new(kind, &cfg);
    let mut env = env_at(&cfg, state(0.0, 0.0, -5.0, 0.0, 0));
    let mut rng = SimRng::seed_from_u64(3);
    let mut speeds = Vec::new();
    let mut ped = ped;
    for _ in 0..steps {
        let o = env.observation();
        let a = ped.act(&o, &mut rng).action;
        env.step(Action::Cruise, a);
        speeds.push(env.state().ped_speed);
    }
    speeds
}

#[test]
fn type2_reaches_and_holds_5_kmh() {
    let target = 5.0 / 3.6;
    let v = speed_profile(PedestrianType::Type2, 100);
    // 1 m/s² at 20 Hz: 0.05 m/s per step, so 28 steps to within half a step.
    let reached = v
        .iter()
        .position(|&s| close(s, target, 0.025))
        .expect("reaches 5 km/h");
    assert_eq!(reached, 27);
    assert!(
        v[reached..].iter().all(|&s| close(s, target, 0.025)),
        "holds it: {:?}",
        &v[reached..]
    );
}

#[test]
fn type3_reaches_and_holds_3_kmh() {
    let target = 3.0 / 3.6;
    let v = speed_profile(PedestrianType::Type3, 100);
    let reached = v
        .iter()
        .position(|&s| close(s, target, 0.025))
        .expect("reaches 3 km/h");
    assert_eq!(reached, 16);
    assert!(v[reached..].iter().all(|&s| close(s, target, 0.025)));
}

#[test]
fn type1_action_frequencies_match_the_paper() {
    // 200 000 draws: the standard error of each frequency is at most
    // sqrt(0.25 / 2e5) = 0.0011, so a tolerance of 0.006 is > 5 sigma.
    let cfg = ScenarioConfig::default();
    let mut ped = Level0Pedestrian::new(PedestrianType::Type1, &cfg);
    let mut rng = SimRng::seed_from_u64(11);
    let o = Env::new(&cfg).observation();
    let n = 200_000;
    let mut counts = [0usize; 3];
    for _ in 0..n {
        counts[ped.act(&o, &mut rng).action.index()] += 1;
    }
    let f = |a: Action| counts[a.index()] as f32 / n as f32;
    assert!(close(f(Action::Cruise), 0.20, 0.006), "{counts:?}");
    assert!(close(f(Action::Accelerate), 0.43, 0.006), "{counts:?}");
    assert!(close(f(Action::Decelerate), 0.37, 0.006), "{counts:?}");
}

#[test]
fn level0_car_reaches_10_mps_and_cruises() {
    let cfg = ScenarioConfig::default();
    let mut car = Level0Car::new(&cfg);
    let mut env = env_at(&cfg, state(0.0, 5.3, 5.0, 0.0, 1000));
    let mut rng = SimRng::seed_from_u64(1);
    let mut speeds = Vec::new();
    for _ in 0..80 {
        let o = env.observation();
        env.step(car.act(&o, &mut rng).action, Action::Cruise);
        speeds.push(env.state().car_speed);
    }
    let reached = speeds
        .iter()
        .position(|&s| close(s, 10.0, 0.0625))
        .expect("reaches 10 m/s");
    assert!(
        speeds[reached..].iter().all(|&s| close(s, 10.0, 0.0625)),
        "{speeds:?}"
    );
    assert_eq!(
        car.probabilities(&env.observation()),
        [0.0, 1.0, 0.0],
        "cruises at 10 m/s"
    );
}

#[test]
fn same_seed_same_trajectory_bit_for_bit() {
    let cfg = ScenarioConfig::default();
    let trace = |seed: u64| {
        let mut env = Env::new(&cfg);
        let mut car = Level0Car::new(&cfg);
        let mut ped = Level0Pedestrian::new(PedestrianType::Type1, &cfg);
        let mut bits = Vec::new();
        let summary = run_episode_with(&mut env, &mut car, &mut ped, seed, |s| {
            bits.extend(s.next_observation.iter().map(|v| v.to_bits()));
            bits.push(s.result.car_reward.to_bits());
        });
        (bits, summary)
    };
    let (a, sa) = trace(42);
    let (b, sb) = trace(42);
    let (c, _) = trace(43);
    assert_eq!(a, b);
    assert_eq!(sa, sb);
    assert_ne!(a, c, "a different seed gives a different episode");
}

#[test]
fn episode_summary_reports_time_and_speed() {
    let cfg = ScenarioConfig::default();
    let mut env = Env::new(&cfg);
    let mut car = Level0Car::new(&cfg);
    // Type 3 walks slowly; against the level-0 car some seeds collide, some arrive.
    let mut ped = Level0Pedestrian::new(PedestrianType::Type3, &cfg);
    let mut seen = [false; 2];
    for seed in 0..200 {
        let s = run_episode(&mut env, &mut car, &mut ped, seed);
        match s.outcome {
            Outcome::Arrived => {
                seen[0] = true;
                let t = s.time_to_destination.unwrap();
                assert!(close(t, s.steps as f32 * 0.05, 1e-4));
                assert!(s.mean_car_speed > 5.0 && s.mean_car_speed <= 10.1);
                assert!(s.min_clearance > 0.0);
            }
            Outcome::Collision => {
                seen[1] = true;
                assert!(s.time_to_destination.is_none());
                assert!(s.min_clearance <= 0.0);
                assert!(s.car_return < -40.0);
            }
            Outcome::Timeout => panic!("the level-0 car never stops"),
        }
    }
    assert_eq!(seen, [true, true], "both outcomes occur against type 3");
}
