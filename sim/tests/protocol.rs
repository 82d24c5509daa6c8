//! The shipped protocol scenarios (`scenarios/*.yaml`): each validates,
//! names its source and version, and is timed as it states — a car that
//! keeps the test speed meets the timed pedestrian at the stated share of
//! its width (or walking distance), at the step the timing computed, and
//! not earlier. Bad protocol sections are refused with the field named.

use lkmrl_sim::{
    Action, Agent, ConfigError, Curb, Motion, Outcome, ScenarioConfig, Scene, SimRng,
    MAX_PEDESTRIANS,
};
use rand::SeedableRng;
use std::path::{Path, PathBuf};

fn scenario_files() -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios");
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    files.sort();
    files
}

/// What the protocol documents define, per test: speeds and impact share.
fn expected(name: &str) -> (Vec<f32>, f32) {
    let ncap: Vec<f32> = (2..=12).map(|k| 5.0 * k as f32).collect();
    match name {
        "CPNA-25" => (ncap, 0.25),
        "CPNA-75" => (ncap, 0.75),
        "CPFA-50" | "CPNCO-50" => (ncap, 0.5),
        "CPLA-25" => ((10..=16).map(|k| 5.0 * k as f32).collect(), 0.25),
        "CPLA-50" => ((4..=12).map(|k| 5.0 * k as f32).collect(), 0.5),
        "R152-PED" => (
            vec![20.0, 25.0, 30.0, 35.0, 40.0, 42.0, 45.0, 50.0, 55.0, 60.0],
            0.5,
        ),
        other => panic!("unexpected test {other}"),
    }
}

#[test]
fn every_shipped_scenario_validates_and_names_its_source_and_version() {
    let files = scenario_files();
    let names: Vec<String> = files
        .iter()
        .map(|f| {
            let cfg = ScenarioConfig::from_file(f).unwrap();
            let text = std::fs::read_to_string(f).unwrap();
            assert!(text.contains("# Source:"), "{f:?} names no source");
            let t = cfg.protocol().unwrap();
            assert!(t.version >= 1 && !t.source.is_empty());
            let (speeds, share) = expected(&t.name);
            assert_eq!(t.speeds_kmh, speeds, "{}", t.name);
            assert_eq!(t.impact_share, share, "{}", t.name);
            t.name.clone()
        })
        .collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_eq!(
        sorted,
        ["CPFA-50", "CPLA-25", "CPLA-50", "CPNA-25", "CPNA-75", "CPNCO-50", "R152-PED"]
    );
}

/// The first contact of a car that cruises at the test speed: (step, the
/// timed pedestrian's position then).
fn unbraked_contact(cfg: &ScenarioConfig) -> (u32, (f32, f32)) {
    let mut scene = Scene::new(cfg);
    let mut agents: Vec<Box<dyn Agent + Send>> = scene
        .pedestrians()
        .iter()
        .map(|p| p.model.unwrap().agent(cfg).unwrap())
        .collect();
    let mut rng = SimRng::seed_from_u64(3);
    scene.reset(3);
    let mut actions = [Action::Cruise; MAX_PEDESTRIANS];
    loop {
        for (k, a) in agents.iter_mut().enumerate() {
            actions[k] = a.act(&scene.observation(k), &mut rng).action;
        }
        let r = scene.step(Action::Cruise, &actions[..agents.len()]);
        match r.outcome {
            Some(Outcome::Collision) => return (scene.steps(), scene.pedestrian_position(0)),
            Some(o) => panic!("no collision without braking: {o:?}"),
            None => {}
        }
    }
}

#[test]
fn without_braking_each_test_speed_hits_at_the_stated_point_and_step() {
    let mut runs = 0;
    for f in scenario_files() {
        let file = ScenarioConfig::from_file(&f).unwrap();
        let t = file.protocol().unwrap().clone();
        let timed = t.timed_pedestrian;
        let walk_kmh: f32 = file.pedestrians[timed]
            .model
            .unwrap()
            .name()
            .trim_start_matches("walk_")
            .trim_end_matches("kmh")
            .parse()
            .unwrap();
        let step_walk = walk_kmh / 3.6 * file.dt;
        for &v in &t.speeds_kmh {
            let (cfg, nominal) = file.test_setup(v).unwrap();
            assert_eq!(cfg.car.initial_speed_min, v / 3.6);
            assert_eq!(cfg.car.initial_speed_max, v / 3.6);
            assert!(cfg.car.start_x >= file.car.start_x);
            let (step, (px, py)) = unbraked_contact(&cfg);
            // Contact comes at the first step at or after the nominal one.
            assert_eq!(
                step,
                nominal.steps.ceil() as u32,
                "{} at {v} km/h: contact at step {step}, timed for {}",
                t.name,
                nominal.steps
            );
            let c = &cfg.car;
            match file.pedestrians[timed].motion {
                Motion::Crossing { x, from } => {
                    assert_eq!(px, x);
                    // The share of the width counted from the side it came
                    // from, within one step of its walk.
                    let share = match from {
                        Curb::Near => (py - (c.lane_center_y - 0.5 * c.width)) / c.width,
                        Curb::Far => ((c.lane_center_y + 0.5 * c.width) - py) / c.width,
                    };
                    assert!(
                        (share - t.impact_share).abs() <= step_walk / c.width + 1e-4,
                        "{} at {v} km/h: hit at y = {py}, {share} of the width",
                        t.name
                    );
                    assert_eq!(nominal.pedestrian.0, x);
                }
                Motion::Along { x, y, .. } => {
                    assert_eq!(py, y);
                    let walked = px - x;
                    let target = t.walk_before_impact_m.unwrap();
                    assert!(
                        (walked - target).abs() <= step_walk + 1e-3,
                        "{} at {v} km/h: walked {walked} m before the impact",
                        t.name
                    );
                }
            }
            runs += 1;
        }
    }
    assert_eq!(runs, 11 * 4 + 7 + 9 + 10);
}

fn refusal(yaml: &str) -> (String, String) {
    match ScenarioConfig::from_yaml_str(yaml, "bad.yaml") {
        Err(ConfigError::Invalid { field, reason, .. }) => (field.to_string(), reason),
        Err(e) => ("parse".into(), e.to_string()),
        Ok(_) => ("accepted".into(), String::new()),
    }
}

fn cpna_with(replace: &str, with: &str) -> String {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/cpna-25.yaml");
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.contains(replace), "{replace}");
    text.replacen(replace, with, 1)
}

#[test]
fn bad_protocol_sections_are_refused_with_the_field_named() {
    let (f, r) = refusal(&cpna_with("speeds_kmh: [10,", "speeds_kmh: [-10,"));
    assert_eq!(f, "test.speeds_kmh[0]", "{r}");
    assert!(r.contains("-10"));
    let (f, r) = refusal(&cpna_with("55, 60]", "55, 90]"));
    assert_eq!(f, "test.speeds_kmh[10]", "{r}");
    assert!(r.contains("car.max_speed"), "{r}");
    let (f, _) = refusal(&cpna_with("55, 60]", "60, 55]"));
    assert_eq!(f, "test.speeds_kmh[10]");
    let (f, _) = refusal(&cpna_with("impact_share: 0.25", "impact_share: 1.5"));
    assert_eq!(f, "test.impact_share");
    let (f, r) = refusal(&cpna_with(
        "  version: 1\n",
        "  version: 1\n  colour: red\n",
    ));
    assert_eq!(f, "parse");
    assert!(r.contains("bad.yaml") && r.contains("colour"), "{r}");
    let (f, _) = refusal(&cpna_with(
        "from: near}}",
        "from: near}}\n    start_delay: 1.0",
    ));
    assert_eq!(f, "pedestrians[0].start_delay");
    let (f, _) = refusal(&cpna_with("model: walk_5kmh", "model: level0_type1"));
    assert_eq!(f, "pedestrians[0].model");
    // The road too short for the fastest test speed's start.
    let (f, r) = refusal(&cpna_with("start_x: 0.0", "start_x: 40.0"));
    assert_eq!(f, "car.start_x", "{r}");
    assert!(r.contains("the test speed 55 km/h starts the car"), "{r}");
    // A second pedestrian standing inside the car at the road's start.
    let (f, r) = refusal(&cpna_with(
        "from: near}}\n",
        "from: near}}\n  - model: walk_5kmh\n    motion: {along: {x: 1.0, y: -1.75, direction: with_traffic}}\n",
    ));
    assert_eq!(f, "pedestrians[1].motion", "{r}");
    assert!(r.contains("inside the car"), "{r}");
}

#[test]
fn a_test_speed_outside_the_list_is_refused() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/cpna-25.yaml");
    let cfg = ScenarioConfig::from_file(&path).unwrap();
    match cfg.at_test_speed(12.0) {
        Err(ConfigError::Invalid { field, reason, .. }) => {
            assert_eq!(field, "test.speeds_kmh");
            assert!(reason.contains("12 km/h"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
    assert!(cfg.at_test_speed(10.0).is_ok());
    assert!(ScenarioConfig::default().at_test_speed(10.0).is_err());
}

/// CPNA-25 at 20 km/h by hand, from the file's numbers alone: the impact
/// point is 25 % of the 1.8 m width in from the near side of a car centred
/// at y = −1.75 (y = −2.65 + 0.45 = −2.2), 3.55 m from the pedestrian's
/// start (y = −5.75). Walking: 1 m/s² up to 5 km/h (1.389 s, 0.965 m), then
/// 2.585 m at 1.389 m/s (1.861 s): 3.250 s = 65.0 steps of 0.05 s, after
/// the 2 s (40 steps) lead. The car's front meets the 0.3 m disk at
/// x = 120 − 0.3, so it starts (20/3.6)·0.05·105 = 29.17 m before that,
/// less half its 4.5 m length: start_x ≈ 119.7 − 29.17 − 2.25 = 88.28 m.
#[test]
fn cpna_25_at_20_kmh_is_placed_as_computed_by_hand() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/cpna-25.yaml");
    let file = ScenarioConfig::from_file(&path).unwrap();
    let (cfg, nominal) = file.test_setup(20.0).unwrap();
    assert_eq!(nominal.pedestrian, (120.0, -2.2));
    assert!(
        (nominal.front_x - 119.7).abs() < 1e-5,
        "{}",
        nominal.front_x
    );
    // The simulator's discrete walk against the continuous one: within a
    // step.
    assert!((nominal.steps - 105.0).abs() <= 1.0, "{}", nominal.steps);
    let v = 20.0 / 3.6;
    let expected_start = 119.7 - v * 0.05 * nominal.steps - 2.25;
    assert!((cfg.car.start_x - expected_start).abs() < 1e-3);
    assert!((cfg.car.start_x - 88.28).abs() < 0.3, "{}", cfg.car.start_x);
    assert_eq!(cfg.pedestrians[0].start_delay, Some(2.0));
    assert!(cfg.test.is_none());
    // Driven without braking: the contact step is the nominal one rounded
    // up, with the car's front at most one step's travel past the point.
    let (step, (px, py)) = unbraked_contact(&cfg);
    assert_eq!(step, nominal.steps.ceil() as u32);
    assert_eq!(px, 120.0);
    let front = cfg.car.start_x + 2.25 + v * 0.05 * step as f32;
    assert!(
        front >= 119.7 - 1e-3 && front <= 119.7 + v * 0.05 + 1e-3,
        "{front}"
    );
    // Within one step's walk (0.069 m) of the stated point.
    assert!((py + 2.2).abs() <= 5.0 / 3.6 * 0.05 + 1e-4, "{py}");
}
