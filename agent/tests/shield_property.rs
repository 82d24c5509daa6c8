//! The shield's guarantee as a property: from 100 000 random admissible
//! start states, each played against three pedestrians — the greedy
//! adversary, a uniformly random walker and a scripted behaviour — and
//! driven by every kind of base policy (uniformly random, always
//! accelerate, each shipped network), the shielded car never collides, the
//! invariant is never lost (no "no safe action") and no in-bounds
//! pedestrian is reported as an assumption violation.
//!
//! A start state is admissible when braking from it stops the car at least
//! 0.1 m before the crossing zone (checked with the simulator's own car
//! step, not with the shield); the pedestrian starts anywhere on the
//! crossing with any speed in its range, sometimes waiting at the curb.
//!
//! Every fifth start state runs with a command latency of 2 steps: each
//! command reaches the vehicle on time with probability 0.7 and otherwise
//! one step late, so a step applies its own command or the previous one
//! (BRAKE before the first), and the shield is configured with
//! `latency_steps: 2`.

mod common;

use lkmrl_agent::test_support::{self, report_totals};
use lkmrl_agent::{
    load_model, ActionSelection, CarController, CarPolicy, ControllerConfig, NoBeliefs, Override,
    PolicyNet, ShieldConfig, ShieldReason,
};
use lkmrl_sim::{
    car_step, derive_seed, Action, Agent, Env, GreedyAdversary, Outcome, ScenarioConfig, SceneView,
    Script, ScriptedPedestrian, SimRng, UniformPedestrian, WorldState,
};
use rand::{Rng, SeedableRng};
use std::path::Path;

const START_STATES: u64 = 100_000;

/// Base policies: (name, network, selection).
fn base_policies() -> Vec<(String, PolicyNet, ActionSelection)> {
    let mut out = vec![
        (
            "uniform random".to_string(),
            test_support::constant_net([1.0 / 3.0; 3]),
            ActionSelection::Sample,
        ),
        (
            "always accelerate".to_string(),
            test_support::constant_net([0.01, 0.01, 0.98]),
            ActionSelection::Greedy,
        ),
    ];
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    for name in ["level1_car", "level2_car", "level2_control_car"] {
        let (net, _) = load_model(models.join(name))
            .unwrap_or_else(|e| panic!("shipped model models/{name}: {e}"));
        out.push((name.to_string(), net, ActionSelection::Sample));
    }
    out
}

/// A random start state from which braking stops the car 0.1 m before the zone.
fn start_state(cfg: &ScenarioConfig, rng: &mut SimRng) -> WorldState {
    let zone_lo = cfg.pedestrian.crossing_x - 0.5 * cfg.car.length - cfg.pedestrian.radius;
    loop {
        let speed = rng.random_range(0.0..cfg.car.max_speed);
        let x = rng.random_range(cfg.car.start_x..zone_lo);
        let (mut bx, mut bv) = (x, speed);
        while bv > 0.0 {
            (bx, bv) = car_step(cfg, bx, bv, Action::Decelerate);
        }
        if bx >= zone_lo - 0.1 {
            continue;
        }
        let p = &cfg.pedestrian;
        let codes = [Action::Decelerate, Action::Cruise, Action::Accelerate];
        // A waiting pedestrian stands on the near curb, as in the scenario.
        let wait = if rng.random_bool(0.25) {
            rng.random_range(1..40)
        } else {
            0
        };
        let (ped_y, ped_speed) = if wait > 0 {
            (p.start_y, 0.0)
        } else {
            (
                rng.random_range(p.start_y..p.goal_y - 0.01),
                rng.random_range(p.min_speed..p.max_speed),
            )
        };
        return WorldState {
            step: 0,
            car_x: x,
            car_speed: speed,
            car_action: codes[rng.random_range(0..3)],
            ped_y,
            ped_speed,
            ped_action: codes[rng.random_range(0..3)],
            ped_wait_steps: wait,
            ped_crossed: false,
        };
    }
}

#[derive(Debug, Default, Clone, Copy)]
struct Totals {
    episodes: u64,
    steps: u64,
    collisions: u64,
    overrides: u64,
    no_safe_action: u64,
    violations: u64,
    arrivals: u64,
}

impl Totals {
    fn add(&mut self, o: &Totals) {
        self.episodes += o.episodes;
        self.steps += o.steps;
        self.collisions += o.collisions;
        self.overrides += o.overrides;
        self.no_safe_action += o.no_safe_action;
        self.violations += o.violations;
        self.arrivals += o.arrivals;
    }
}

fn run_range(cfg: &ScenarioConfig, states: std::ops::Range<u64>) -> (Totals, Vec<String>) {
    let policies = base_policies();
    // Per latency (1, 2 steps), one controller per base policy.
    let mut cars: Vec<Vec<CarController>> = (1..=2)
        .map(|latency_steps| {
            policies
                .iter()
                .map(|(_, net, selection)| {
                    CarController::new(
                        CarPolicy::Network {
                            net: net.clone(),
                            cola: None,
                        },
                        cfg,
                        ControllerConfig {
                            selection: *selection,
                            shield: Some(ShieldConfig {
                                latency_steps,
                                ..ShieldConfig::default()
                            }),
                            ..ControllerConfig::default()
                        },
                    )
                    .unwrap()
                })
                .collect()
        })
        .collect();
    let n = policies.len();
    let mut env = Env::new(cfg);
    let mut view = SceneView::default();
    let mut totals = Totals::default();
    let mut failures = Vec::new();
    for i in states {
        let mut rng = SimRng::seed_from_u64(derive_seed(7, i));
        let start = start_state(cfg, &mut rng);
        let p = (i as usize) % n;
        let delayed = (i / n as u64) % 5 == 4;
        let peds: [Box<dyn Agent>; 3] = [
            Box::new(GreedyAdversary::new(cfg)),
            Box::new(UniformPedestrian),
            Box::new(ScriptedPedestrian::new(
                Script::ALL[(i as usize / n) % Script::ALL.len()],
                cfg,
            )),
        ];
        for (j, mut ped) in peds.into_iter().enumerate() {
            let car = &mut cars[usize::from(delayed)][p];
            car.begin_episode(derive_seed(i, j as u64));
            let mut previous_command = Action::Decelerate;
            ped.reset();
            env.set_state(start);
            let mut ped_rng = SimRng::seed_from_u64(derive_seed(i, 100 + j as u64));
            let mut o = env.observation();
            let mut step = 0;
            let outcome = loop {
                view.set_from_observation(cfg, &o);
                let d = car.decide(step, &view, &NoBeliefs);
                match d.override_reason {
                    Some(Override::Shield(ShieldReason::NoSafeAction { .. })) => {
                        totals.no_safe_action += 1
                    }
                    Some(Override::Shield(ShieldReason::AssumptionViolation(_))) => {
                        totals.violations += 1
                    }
                    _ => {}
                }
                totals.overrides += u64::from(d.override_reason.is_some());
                let applied = if !delayed || ped_rng.random_bool(0.7) {
                    d.action
                } else {
                    previous_command
                };
                previous_command = d.action;
                let a = ped.act(&o, &mut ped_rng).action;
                let r = env.step(applied, a);
                step += 1;
                o = env.observation();
                if let Some(outcome) = r.outcome {
                    break outcome;
                }
            };
            totals.episodes += 1;
            totals.steps += step as u64;
            match outcome {
                Outcome::Collision => {
                    totals.collisions += 1;
                    if failures.len() < 10 {
                        failures.push(format!(
                            "start state {i} ({start:?}), {} vs {}, latency {}",
                            policies[p].0,
                            ped.name(),
                            1 + u8::from(delayed)
                        ));
                    }
                }
                Outcome::Arrived => totals.arrivals += 1,
                Outcome::Timeout => {}
            }
        }
    }
    (totals, failures)
}

#[test]
fn the_shielded_car_never_collides_from_admissible_states() {
    let cfg = ScenarioConfig::default();
    let half = START_STATES / 2;
    let results: Vec<(Totals, Vec<String>)> = std::thread::scope(|s| {
        let a = s.spawn(|| run_range(&cfg, 0..half));
        let b = s.spawn(|| run_range(&cfg, half..START_STATES));
        vec![a.join().unwrap(), b.join().unwrap()]
    });
    let mut t = Totals::default();
    let mut failures = Vec::new();
    for (r, f) in &results {
        t.add(r);
        failures.extend(f.iter().cloned());
    }
    report_totals(
        "shield_property",
        &format!(
            "shield property: {} start states, {} episodes, {} steps, {} collisions, {} overrides \
         ({:.1}% of steps), {} no-safe-action, {} assumption violations, {} arrivals",
            START_STATES,
            t.episodes,
            t.steps,
            t.collisions,
            t.overrides,
            100.0 * t.overrides as f64 / t.steps as f64,
            t.no_safe_action,
            t.violations,
            t.arrivals
        ),
    );
    assert_eq!(t.episodes, 3 * START_STATES);
    assert_eq!(t.collisions, 0, "collisions: {failures:#?}");
    assert_eq!(t.no_safe_action, 0, "the invariant was lost");
    assert_eq!(
        t.violations, 0,
        "in-bounds pedestrians reported as violations"
    );
    // The shield had work to do, and did not freeze every car.
    assert!(t.overrides > 0 && t.arrivals > t.episodes / 4);
}
