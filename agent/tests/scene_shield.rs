//! The shield over a scene on exact cases: a pedestrian stepping out from
//! behind a parked van at the phantom speed, two pedestrians on opposite
//! sides of the lane, a pedestrian walking along the lane ahead of the car.
//! Each is driven by the paper's blind level-0 car (10 m/s, ignores every
//! pedestrian), so whatever keeps it clear is the shield; each case also
//! runs a control that shows the danger is real (unshielded, or a shield
//! that is not told about the van), so the test can fail.

use lkmrl_agent::{CarController, CarPolicy, ControllerConfig, NoBeliefs, ShieldConfig};
use lkmrl_sim::{
    derive_seed, Action, Agent, Curb, Direction, Level0Car, Motion, OccluderSpec, Outcome,
    PedestrianModel, PedestrianSpec, ScenarioConfig, Scene, SceneSnapshot, SceneTracker, SimRng,
};
use rand::SeedableRng;

/// How an episode went.
#[derive(Debug, Clone, Copy)]
struct Run {
    outcome: Outcome,
    min_clearance: f32,
    overrides: u32,
    /// Lowest car speed while its front was within `watch` of the origin.
    slowest_near: f32,
    final_speed: f32,
}

/// The level-0 car through `shield` (or none) in `cfg`'s scene; the
/// shield sees the occluders only when `tell_occluders`.
fn drive(
    cfg: &ScenarioConfig,
    shield: Option<ShieldConfig>,
    tell_occluders: bool,
    seed: u64,
    watch: (f32, f32),
) -> Run {
    let mut car = CarController::new(
        CarPolicy::Scripted(Box::new(Level0Car::new(cfg))),
        cfg,
        ControllerConfig {
            shield,
            ..ControllerConfig::default()
        },
    )
    .unwrap();
    let mut scene = Scene::new(cfg);
    let mut peds: Vec<Box<dyn Agent + Send>> = scene
        .pedestrians()
        .iter()
        .map(|p| p.model.unwrap().agent(cfg).unwrap())
        .collect();
    let mut rng = SimRng::seed_from_u64(seed);
    scene.reset(seed);
    car.begin_episode(seed);
    let (mut tracker, mut snapshot) = (SceneTracker::new(), SceneSnapshot::default());
    let mut run = Run {
        outcome: Outcome::Timeout,
        min_clearance: f32::INFINITY,
        overrides: 0,
        slowest_near: f32::INFINITY,
        final_speed: 0.0,
    };
    let mut actions = vec![Action::Cruise; scene.len()];
    loop {
        scene.snapshot_into(0, &mut snapshot);
        if !tell_occluders {
            snapshot.occluders.clear();
        }
        let d = car.decide(scene.steps(), tracker.update(cfg, &snapshot), &NoBeliefs);
        run.overrides += u32::from(d.override_reason.is_some());
        for (k, p) in peds.iter_mut().enumerate() {
            actions[k] = p.act(&scene.observation(k), &mut rng).action;
        }
        let r = scene.step(d.action, &actions);
        let front = scene.car_front().0;
        if front >= watch.0 && front <= watch.1 {
            run.slowest_near = run.slowest_near.min(scene.car().speed);
        }
        if let Some(o) = r.outcome {
            run.outcome = o;
            run.min_clearance = scene.min_clearance();
            run.final_speed = scene.car().speed;
            return run;
        }
    }
}

fn walker(motion: Motion, kmh: f32, delay: f32) -> PedestrianSpec {
    PedestrianSpec {
        model: Some(PedestrianModel::walk(kmh)),
        motion,
        start_delay: Some(delay),
        radius: None,
        initial_speed: None,
    }
}

#[test]
fn a_pedestrian_stepping_out_from_behind_a_van_at_the_phantom_speed_is_not_hit() {
    // A van parked beside the lane, 20–24.5 m; a child walks out just past
    // its far end, already at 8 km/h when it leaves the curb.
    let mut cfg = ScenarioConfig {
        occluders: vec![OccluderSpec {
            x_min: 20.0,
            x_max: 24.5,
            y_min: -5.4,
            y_max: -3.6,
        }],
        ..ScenarioConfig::default()
    };
    let mut unseen_hits = 0;
    let mut blind_hits = 0;
    for line in [24.9, 25.3, 25.8] {
        for delay in [0.0, 0.5, 1.0, 1.5, 2.0, 2.5] {
            cfg.pedestrians = vec![PedestrianSpec {
                initial_speed: Some(8.0 / 3.6),
                radius: Some(0.2),
                ..walker(
                    Motion::Crossing {
                        x: line,
                        from: Curb::Near,
                    },
                    8.0,
                    delay,
                )
            }];
            cfg.validate().unwrap();
            for seed in 0..8 {
                let seed = derive_seed(line.to_bits().into(), seed);
                let run = drive(
                    &cfg,
                    Some(ShieldConfig::default()),
                    true,
                    seed,
                    (15.0, 27.0),
                );
                assert_ne!(
                    run.outcome,
                    Outcome::Collision,
                    "line {line} delay {delay} seed {seed}: {run:?}"
                );
                assert!(run.min_clearance > 0.0);
                // It slowed for the van without being told anyone was there.
                assert!(run.slowest_near < 7.0, "{run:?}");
                let told_nothing =
                    drive(&cfg, Some(ShieldConfig::default()), false, seed, (0.0, 0.0));
                unseen_hits += u32::from(told_nothing.outcome == Outcome::Collision);
                blind_hits += u32::from(
                    drive(&cfg, None, true, seed, (0.0, 0.0)).outcome == Outcome::Collision,
                );
            }
        }
    }
    // Without phantoms (the shield not told about the van) the child is
    // seen too late in some of these runs; unshielded, more often.
    assert!(unseen_hits > 0, "the van never hid a collision course");
    assert!(blind_hits >= unseen_hits, "{blind_hits} < {unseen_hits}");
}

#[test]
fn two_pedestrians_on_opposite_sides_of_the_lane_are_both_kept_clear() {
    let mut cfg = ScenarioConfig::default();
    let (mut blind_hits, mut overrides) = (0, 0);
    for (far_delay, near_delay) in [(0.0, 1.0), (0.5, 0.0), (1.0, 1.5), (0.2, 2.5)] {
        cfg.pedestrians = vec![
            walker(
                Motion::Crossing {
                    x: 29.0,
                    from: Curb::Near,
                },
                5.0,
                near_delay,
            ),
            walker(
                Motion::Crossing {
                    x: 31.5,
                    from: Curb::Far,
                },
                8.0,
                far_delay,
            ),
        ];
        cfg.validate().unwrap();
        for seed in 0..16 {
            let run = drive(&cfg, Some(ShieldConfig::default()), true, seed, (0.0, 0.0));
            assert_ne!(
                run.outcome,
                Outcome::Collision,
                "{far_delay} {near_delay} {seed}: {run:?}"
            );
            overrides += run.overrides;
            blind_hits +=
                u32::from(drive(&cfg, None, true, seed, (0.0, 0.0)).outcome == Outcome::Collision);
        }
    }
    assert!(
        blind_hits > 0,
        "unshielded, the blind car never met either pedestrian"
    );
    assert!(overrides > 0);
}

#[test]
fn a_pedestrian_walking_along_the_lane_ahead_is_followed_not_hit() {
    let cfg = ScenarioConfig {
        pedestrians: vec![walker(
            Motion::Along {
                x: 25.0,
                y: -1.6,
                direction: Direction::WithTraffic,
            },
            5.0,
            0.0,
        )],
        ..ScenarioConfig::default()
    };
    cfg.validate().unwrap();
    for seed in 0..16 {
        let run = drive(&cfg, Some(ShieldConfig::default()), true, seed, (0.0, 0.0));
        // The car cannot pass it in its lane: it follows it (and arrives
        // when the walker is past the destination, or not by the horizon).
        assert_ne!(run.outcome, Outcome::Collision, "{run:?}");
        assert!(run.min_clearance > 0.0);
        // ... at the walker's pace, not stopped far behind.
        assert!(run.final_speed > 0.5 && run.final_speed < 2.5, "{run:?}");
        assert_eq!(
            drive(&cfg, None, true, seed, (0.0, 0.0)).outcome,
            Outcome::Collision
        );
    }
}
