//! The Autoware-style car's decision rule on cases computed by hand from
//! its constants (`sim::autoware_car`): pass first, yield with a stop at
//! the stop line, the no-stop decision, the pass-first hysteresis, pass
//! later, and the occlusion slow-down with its time buffer.
//!
//! Every case: the SPEC car (4.5 m × 1.8 m, lane centre y = −1.75,
//! braking 5 m/s², dt 0.05 s) with its centre at x = 50 (front 52.25, rear
//! 47.75) on a road whose destination is x = 100; a crossing pedestrian of
//! radius 0.3 from the near curb, walking at 1 m/s (below Autoware's speed
//! floor 1.39 m/s, so its TTV uses 1.39). Target speed 12 m/s.

use lkmrl_sim::{
    Agent, AutowareStyleCar, AutowareStyleConfig, CarView, Curb, Motion, Occluder, Outcome,
    PedestrianSample, PedestrianView, ScenarioConfig, Scene, SceneCar, SceneSnapshot, SceneTracker,
    SceneView, SimRng,
};
use rand::SeedableRng;
use std::path::Path;

const TARGET: f32 = 12.0;

fn scenario() -> ScenarioConfig {
    let mut cfg = ScenarioConfig::default();
    cfg.car.destination_x = 100.0;
    cfg
}

/// The cases below are computed by hand with Autoware's own no-stop
/// deceleration (the car's default is the validated one).
fn autoware() -> AutowareStyleConfig {
    AutowareStyleConfig {
        no_stop_deceleration: lkmrl_sim::autoware_car::NO_STOP_DECELERATION,
        ..AutowareStyleConfig::default()
    }
}

fn car(config: AutowareStyleConfig) -> AutowareStyleCar {
    AutowareStyleCar::new(
        &scenario(),
        &AutowareStyleConfig {
            target_speed: TARGET,
            ..config
        },
    )
}

/// The view of a car at x = 50 moving at `v`, and (when `crossing_x` is
/// given) track 7 on the crossing line `crossing_x` at y = `y`.
fn view(v: f32, crossing_x: Option<f32>, y: f32) -> SceneView {
    let cfg = scenario();
    let goal = cfg.pedestrian.goal_y;
    SceneView {
        car: CarView {
            distance: 50.0,
            speed: v,
            action: 0.0,
        },
        car_previous: None,
        pedestrians: crossing_x
            .map(|x| PedestrianView {
                track: 7,
                motion: Motion::Crossing {
                    x,
                    from: Curb::Near,
                },
                radius: 0.3,
                now: PedestrianSample {
                    line: x,
                    position: goal - y,
                    speed: 1.0,
                    action: 0.0,
                },
                previous: None,
            })
            .into_iter()
            .collect(),
        occluders: Vec::new(),
    }
}

fn close(a: f32, b: f32) {
    assert!((a - b).abs() < 2e-3, "{a} != {b}");
}

/// The pedestrian 11 m from the path's centre line (y = −12.75): TTV =
/// 11 / 1.39 = 7.914 s.
const FAR_Y: f32 = -12.75;

#[test]
fn passes_first_when_its_time_to_the_conflict_point_is_4_5_s_below_the_pedestrians() {
    // TTC = (70 + 0.3 − 47.75) / 10 = 2.255 s; 2.255 + 4 + 0.5 = 6.755 < 7.914.
    let mut c = car(autoware());
    assert_eq!(c.wanted_speed(&view(10.0, Some(70.0), FAR_Y)), TARGET);
}

#[test]
fn yields_with_a_stop_at_the_stop_line_when_one_m_s2_suffices() {
    // At 7 m/s, crossing at x = 85: TTC = 37.55 / 7 = 5.364 s; 5.364 + 4.5
    // = 9.864 > 7.914 and 7.914 + 13.5 > 5.364: yield. Stop line 3.5 m
    // before the crosswalk's edge (85 − 0.3): 84.7 − 3.5 − 52.25 = 28.95 m,
    // at 1 m/s² from sqrt(2 · 1 · 28.95) = 7.609 m/s ≥ 7: that speed.
    let mut c = car(autoware());
    close(c.wanted_speed(&view(7.0, Some(85.0), FAR_Y)), 7.609);
}

#[test]
fn cancels_a_stop_that_needs_more_than_the_no_stop_deceleration() {
    // At 10 m/s, crossing at x = 85: TTC = 3.755 s, 3.755 + 4.5 = 8.255 >
    // 7.914: yield. Preferred stop: 7.609 m/s < 10. Limit stop 3 m before
    // the edge: 29.45 m at 1.5 m/s² allows sqrt(88.35) = 9.399 m/s, plus
    // one step's braking (0.25) < 10: the no-stop decision.
    let v = view(10.0, Some(85.0), FAR_Y);
    assert_eq!(car(autoware()).wanted_speed(&v), TARGET);
    // Allowed 2 m/s²: sqrt(2 · 2 · 29.45) = 10.854 m/s ≥ 10: it stops there.
    let mut firmer = car(AutowareStyleConfig {
        no_stop_deceleration: 2.0,
        ..autoware()
    });
    close(firmer.wanted_speed(&v), 10.854);
}

#[test]
fn keeps_passing_first_within_the_additional_margin() {
    // At 8 m/s, crossing at x = 76.45: TTC = 29 / 8 = 3.625 s; 3.625 + 4.5
    // = 8.125 > 7.914 (a fresh judgement yields: limit stop 76.15 − 3 −
    // 52.25 = 20.9 m, sqrt(2 · 1.5 · 20.9) = 7.918 m/s, within 8 − 0.25),
    // but 3.625 + 4.0 = 7.625 < 7.914 keeps a pass-first judgement.
    let later = view(8.0, Some(76.45), FAR_Y);
    let mut fresh = car(autoware());
    close(fresh.wanted_speed(&later), 7.918);
    let mut passing = car(autoware());
    assert_eq!(passing.wanted_speed(&view(10.0, Some(70.0), FAR_Y)), TARGET);
    assert_eq!(passing.wanted_speed(&later), TARGET);
}

#[test]
fn passes_later_when_the_pedestrian_is_13_5_s_ahead() {
    // The pedestrian in the path (TTV 0); the car at 1 m/s uses the 2 m/s
    // floor. Crossing at x = 80: TTC = 32.55 / 2 = 16.275 > 0 + 13.5: pass
    // later, no limit. At x = 70: TTC = 11.275 < 13.5: yield, stop line
    // 69.7 − 3.5 − 52.25 = 13.95 m, sqrt(2 · 1 · 13.95) = 5.282 m/s.
    let in_path = -1.75;
    let mut c = car(autoware());
    assert_eq!(c.wanted_speed(&view(1.0, Some(80.0), in_path)), TARGET);
    let mut c = car(autoware());
    close(c.wanted_speed(&view(1.0, Some(70.0), in_path)), 5.282);
}

#[test]
fn ignores_a_pedestrian_whose_line_the_car_has_passed() {
    // Rear at 47.75 > 47 + 0.3.
    let mut c = car(autoware());
    assert_eq!(c.wanted_speed(&view(3.0, Some(47.0), -1.75)), TARGET);
}

#[test]
fn slows_for_an_occluded_crossing_after_half_a_second() {
    // A parked car on the near side, its lane-side face at y = −3.65 (1.9 m
    // from the path's centre), ending at x = 80: TTC = (80 − 52.25) / 10 =
    // 2.775 s, × 1 m/s = 2.775 m ≥ 1.9 m: occluded. After 0.5 s (10 steps)
    // in a row the car slows to 1 m/s by x = 80 at 2.5 m/s²:
    // sqrt(1 + 2 · 2.5 · 27.75) = 11.822 m/s.
    let mut v = view(10.0, None, 0.0);
    v.occluders.push(Occluder {
        x_min: 75.5,
        x_max: 80.0,
        y_min: -5.47,
        y_max: -3.65,
    });
    let mut c = car(autoware());
    for _ in 0..9 {
        assert_eq!(c.wanted_speed(&v), TARGET);
    }
    close(c.wanted_speed(&v), 11.822);
    // Ending at x = 65: TTC = 1.275 s → 1.275 m < 1.9 m: not occluded.
    v.occluders[0].x_max = 65.0;
    v.occluders[0].x_min = 60.5;
    let mut c = car(autoware());
    for _ in 0..20 {
        assert_eq!(c.wanted_speed(&v), TARGET);
    }
}

/// Closed loop, without any shield: CPNA-25 at 15 km/h (the car starts
/// 24 m before the crossing, 8.7 m of braking at 1 m/s² suffice). The car
/// yields: it stops, its front at least the limit stop distance (3 m)
/// before the crosswalk's edge (x = 120 − 0.3), lets the pedestrian cross
/// and arrives. (A stop-feasibility band equal to the speed tracker's dead
/// band never braked for a stop: a collision at 15 km/h.)
#[test]
fn stops_before_the_crosswalk_in_cpna_25_at_15_kmh_without_a_shield() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/cpna-25.yaml");
    let cfg = ScenarioConfig::from_file(&path)
        .unwrap()
        .at_test_speed(15.0)
        .unwrap();
    let mut car = AutowareStyleCar::new(
        &cfg,
        &AutowareStyleConfig {
            target_speed: 15.0 / 3.6,
            ..autoware()
        },
    );
    let mut scene = Scene::new(&cfg);
    let mut walker = scene.pedestrians()[0].model.unwrap().agent(&cfg).unwrap();
    let mut rng = SimRng::seed_from_u64(1);
    scene.reset(1);
    let (mut tracker, mut snapshot) = (SceneTracker::new(), SceneSnapshot::default());
    let (mut stopped, mut nearest_front) = (false, f32::NEG_INFINITY);
    let outcome = loop {
        scene.snapshot_into(0, &mut snapshot);
        let view = tracker.update(&cfg, &snapshot);
        let action = car.act(view, &mut rng).action;
        let walk = walker.act(&scene.observation(0), &mut rng).action;
        if snapshot.car_speed == 0.0 {
            stopped = true;
            nearest_front = nearest_front.max(snapshot.car_x + 0.5 * cfg.car.length);
        }
        if let Some(o) = scene.step(action, &[walk]).outcome {
            break o;
        }
    };
    assert_eq!(outcome, Outcome::Arrived);
    assert!(stopped, "never stopped");
    assert!(
        nearest_front <= 119.7 - 3.0 + 1e-3,
        "stopped at front x = {nearest_front}"
    );
}
