//! The shield's guarantee over whole scenes, as a property: 100 000 random
//! streets (1–8 pedestrians, 0–4 parked vans; pedestrians crossing from
//! either curb, walking along the lane ahead of the car or beside it; in
//! two thirds of the streets with vans, a pedestrian hidden behind one who
//! steps out at the phantom speed, 8 km/h), every pedestrian an adversary,
//! a random walker, a script, a level-0 type or the trained level-1
//! pedestrian, and every kind of base policy (uniform random, always
//! accelerate, each shipped network with either combination rule, the
//! rule car, the paper's blind level-0 car): the shielded car never
//! collides, never loses the invariant ("no safe action") and reports no
//! in-bounds pedestrian as an assumption violation.
//!
//! Collisions are judged by the simulator (`Scene::step`), not by the
//! shield. The bounds a hidden pedestrian keeps are the phantom's: in
//! streets with vans every crossing pedestrian is capped at the phantom
//! speed (it never accelerates past it); without vans they use the full
//! speed range. Every fifth street runs with a command latency of 2 steps
//! (each command on time with probability 0.7, else one step late) and
//! the shield configured for it.

use lkmrl_agent::test_support::report_totals;
use lkmrl_agent::{
    load_model, test_support, ActionSelection, CarController, CarPolicy, Combination,
    ControllerConfig, NoBeliefs, Override, PolicyAgent, ShieldConfig, ShieldReason,
};
use lkmrl_sim::street::StreetSpec;
use lkmrl_sim::{
    derive_seed, obs, Action, ActionProbs, Agent, Level0Car, Observation, Outcome, PedestrianModel,
    PedestrianType, PhantomBounds, RuleCar, RuleCarConfig, ScenarioConfig, Scene, SceneSnapshot,
    SceneTracker, Script, SimRng,
};
use rand::{Rng, SeedableRng};
use std::path::Path;

const SCENES: u64 = 100_000;

/// A pedestrian model that never speeds up past `max` (a hidden
/// pedestrian's bound).
struct Capped {
    inner: Box<dyn Agent + Send>,
    max: f32,
}

impl Agent for Capped {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn probabilities(&self, o: &Observation) -> ActionProbs {
        let mut p = self.inner.probabilities(o);
        if o[obs::PED_SPEED] + 0.05 > self.max {
            p[Action::Cruise.index()] += p[Action::Accelerate.index()];
            p[Action::Accelerate.index()] = 0.0;
        }
        p
    }
    fn reset(&mut self) {
        self.inner.reset()
    }
    fn act(&mut self, o: &Observation, rng: &mut SimRng) -> lkmrl_sim::Decision {
        let d = self.inner.act(o, rng);
        if d.action == Action::Accelerate && o[obs::PED_SPEED] + 0.05 > self.max {
            return lkmrl_sim::Decision {
                action: Action::Cruise,
                probs: self.probabilities(o),
            };
        }
        d
    }
}

fn models() -> Vec<Option<PedestrianModel>> {
    let mut m = vec![
        Some(PedestrianModel::Adversary),
        Some(PedestrianModel::Uniform),
        Some(PedestrianModel::Level1),
    ];
    m.extend(PedestrianType::ALL.map(|t| Some(PedestrianModel::Level0(t))));
    m.extend(Script::ALL.map(|s| Some(PedestrianModel::Script(s))));
    m
}

type Factory = Box<dyn Fn(&ScenarioConfig, u32) -> CarController>;

/// Base policies: (name, factory of a controller with the given latency).
fn base_policies() -> Vec<(String, Factory)> {
    let shielded = |latency: u32| ShieldConfig {
        latency_steps: latency,
        ..ShieldConfig::default()
    };
    let network =
        |net: lkmrl_agent::PolicyNet, selection: ActionSelection, combination| -> Factory {
            Box::new(move |cfg: &ScenarioConfig, latency| {
                CarController::new(
                    CarPolicy::Network {
                        net: net.clone(),
                        cola: None,
                    },
                    cfg,
                    ControllerConfig {
                        selection,
                        shield: Some(shielded(latency)),
                        combination,
                        ..ControllerConfig::default()
                    },
                )
                .unwrap()
            })
        };
    let mut out: Vec<(String, Factory)> = vec![
        (
            "uniform random".into(),
            network(
                test_support::constant_net([1.0 / 3.0; 3]),
                ActionSelection::Sample,
                Combination::MostRestrictive,
            ),
        ),
        (
            "always accelerate".into(),
            network(
                test_support::constant_net([0.01, 0.01, 0.98]),
                ActionSelection::Greedy,
                Combination::MostCritical,
            ),
        ),
    ];
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    for (name, combination) in [
        ("level1_car", Combination::MostRestrictive),
        ("level1_car", Combination::MostCritical),
        ("level2_car", Combination::MostRestrictive),
        ("level2_control_car", Combination::MostCritical),
    ] {
        let (net, _) = load_model(dir.join(name)).unwrap();
        out.push((
            format!("{name} ({})", combination.name()),
            network(net, ActionSelection::Sample, combination),
        ));
    }
    out.push((
        "rule car".into(),
        Box::new(move |cfg: &ScenarioConfig, latency| {
            CarController::new(
                CarPolicy::Scripted(Box::new(RuleCar::new(cfg, &RuleCarConfig::default()))),
                cfg,
                ControllerConfig {
                    shield: Some(shielded(latency)),
                    ..ControllerConfig::default()
                },
            )
            .unwrap()
        }),
    ));
    out.push((
        "level-0 car (blind)".into(),
        Box::new(move |cfg: &ScenarioConfig, latency| {
            CarController::new(
                CarPolicy::Scripted(Box::new(Level0Car::new(cfg))),
                cfg,
                ControllerConfig {
                    shield: Some(shielded(latency)),
                    ..ControllerConfig::default()
                },
            )
            .unwrap()
        }),
    ));
    out
}

#[derive(Debug, Default, Clone, Copy)]
struct Totals {
    scenes: u64,
    pedestrians: u64,
    steps: u64,
    collisions: u64,
    overrides: u64,
    no_safe_action: u64,
    violations: u64,
    with_vans: u64,
    hidden_stepped_out: u64,
    arrived: u64,
}

impl Totals {
    fn add(&mut self, o: &Totals) {
        self.scenes += o.scenes;
        self.pedestrians += o.pedestrians;
        self.steps += o.steps;
        self.collisions += o.collisions;
        self.overrides += o.overrides;
        self.no_safe_action += o.no_safe_action;
        self.violations += o.violations;
        self.with_vans += o.with_vans;
        self.hidden_stepped_out += o.hidden_stepped_out;
        self.arrived += o.arrived;
    }
}

/// One street with one base policy; failures are described.
fn play(
    i: u64,
    base: &ScenarioConfig,
    policies: &[(String, Factory)],
    level1: &lkmrl_agent::PolicyNet,
    totals: &mut Totals,
    failures: &mut Vec<String>,
) {
    let mut rng = SimRng::seed_from_u64(derive_seed(11, i));
    let n = 1 + (i % 8) as usize;
    let vans = ((i / 8) % 5) as usize;
    let spec = StreetSpec {
        pedestrians: n,
        occluders: vans,
        hidden: vans > 0 && !(i / 40).is_multiple_of(3),
        models: models(),
        ..StreetSpec::default()
    };
    let cfg = spec.draw(base, derive_seed(i, 1));
    let p = (i as usize / 3) % policies.len();
    let delayed = i % 5 == 4;
    let mut car = (policies[p].1)(&cfg, if delayed { 2 } else { 1 });
    let phantom = PhantomBounds::default().speed;
    let mut scene = Scene::new(&cfg);
    let mut agents: Vec<Box<dyn Agent + Send>> = scene
        .pedestrians()
        .iter()
        .map(|p| {
            let model = p.model.expect("every street pedestrian has a model");
            let agent = model.agent(&cfg).unwrap_or_else(|| {
                Box::new(PolicyAgent::new(
                    level1.clone(),
                    "level1",
                    ActionSelection::Sample,
                ))
            });
            if !cfg.occluders.is_empty() && p.motion.is_crossing() {
                Box::new(Capped {
                    inner: agent,
                    max: phantom,
                })
            } else {
                agent
            }
        })
        .collect();
    let seed = derive_seed(i, 2);
    scene.reset(seed);
    car.begin_episode(seed);
    agents.iter_mut().for_each(|a| a.reset());
    let hidden_at_start: Vec<bool> = (0..scene.len()).map(|k| !scene.visible(k)).collect();
    let mut stepped_out = false;
    let mut tracker = SceneTracker::new();
    let mut snapshot = SceneSnapshot::default();
    let mut actions = vec![Action::Cruise; scene.len()];
    let mut previous_command = Action::Decelerate;
    let outcome = loop {
        scene.snapshot_into(0, &mut snapshot);
        let view = tracker.update(&cfg, &snapshot);
        let d = car.decide(scene.steps(), view, &NoBeliefs);
        match d.override_reason {
            Some(Override::Shield(ShieldReason::NoSafeAction { .. })) => {
                totals.no_safe_action += 1;
                failures.push(format!(
                    "street {i} ({}): no safe action at step {}",
                    policies[p].0,
                    scene.steps()
                ));
            }
            Some(Override::Shield(ShieldReason::AssumptionViolation(v))) => {
                totals.violations += 1;
                failures.push(format!(
                    "street {i} ({}): violation at step {}: {v}",
                    policies[p].0,
                    scene.steps()
                ));
            }
            _ => {}
        }
        totals.overrides += u64::from(d.override_reason.is_some());
        let applied = if !delayed || rng.random_bool(0.7) {
            d.action
        } else {
            previous_command
        };
        previous_command = d.action;
        for (k, a) in agents.iter_mut().enumerate() {
            actions[k] = a.act(&scene.observation(k), &mut rng).action;
        }
        let r = scene.step(applied, &actions);
        for (k, hidden) in hidden_at_start.iter().enumerate() {
            stepped_out |=
                *hidden && scene.visible(k) && scene.pedestrian_state(k).speed > 0.5 * phantom;
        }
        if let Some(o) = r.outcome {
            break o;
        }
    };
    totals.scenes += 1;
    totals.pedestrians += scene.len() as u64;
    totals.steps += u64::from(scene.steps());
    totals.with_vans += u64::from(!cfg.occluders.is_empty());
    totals.hidden_stepped_out += u64::from(stepped_out);
    totals.arrived += u64::from(outcome == Outcome::Arrived);
    if outcome == Outcome::Collision {
        totals.collisions += 1;
        failures.push(format!(
            "street {i} ({}): collision at step {} ({} pedestrians, {} vans)",
            policies[p].0,
            scene.steps(),
            scene.len(),
            cfg.occluders.len()
        ));
    }
}

#[test]
fn the_shielded_car_never_collides_in_random_streets() {
    let base = ScenarioConfig::default();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let (level1, _) = load_model(dir.join("level1_pedestrian")).unwrap();
    let threads = 2u64;
    let parts: Vec<(Totals, Vec<String>)> = std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads)
            .map(|t| {
                let base = &base;
                let level1 = &level1;
                scope.spawn(move || {
                    let policies = base_policies();
                    let mut totals = Totals::default();
                    let mut failures = Vec::new();
                    for i in (t..SCENES).step_by(threads as usize) {
                        play(i, base, &policies, level1, &mut totals, &mut failures);
                    }
                    (totals, failures)
                })
            })
            .collect();
        handles.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let mut totals = Totals::default();
    let mut failures = Vec::new();
    for (t, f) in parts {
        totals.add(&t);
        failures.extend(f);
    }
    report_totals(
        "scene_shield_property",
        &format!(
            "{} streets ({} with vans, {} with a hidden pedestrian stepping out), {} pedestrians, \
             {} steps, {} arrived; collisions {}, no safe action {}, assumption violations {}, \
             shield overrides {} ({:.1} % of steps)",
            totals.scenes,
            totals.with_vans,
            totals.hidden_stepped_out,
            totals.pedestrians,
            totals.steps,
            totals.arrived,
            totals.collisions,
            totals.no_safe_action,
            totals.violations,
            totals.overrides,
            100.0 * totals.overrides as f64 / totals.steps.max(1) as f64
        ),
    );
    assert_eq!(totals.scenes, SCENES);
    assert!(
        totals.hidden_stepped_out >= SCENES / 20,
        "only {} streets had a hidden pedestrian step out",
        totals.hidden_stepped_out
    );
    assert!(
        failures.is_empty(),
        "{} failures, first: {:#?}",
        failures.len(),
        &failures[..failures.len().min(10)]
    );
}

/// Streets that once reported a pedestrian who had reached the far curb
/// unseen as "reappeared" (its box had grown past the curb into an
/// inverted interval); kept as a fast regression check.
#[test]
fn a_pedestrian_who_arrived_unseen_reappears_on_the_curb() {
    let base = ScenarioConfig::default();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let (level1, _) = load_model(dir.join("level1_pedestrian")).unwrap();
    let policies = base_policies();
    let mut totals = Totals::default();
    let mut failures = Vec::new();
    for i in [3787, 12147, 17027, 29196, 32383, 42358, 72319, 73113, 90940] {
        play(i, &base, &policies, &level1, &mut totals, &mut failures);
    }
    assert_eq!(totals.scenes, 9);
    assert!(failures.is_empty(), "{failures:#?}");
}
