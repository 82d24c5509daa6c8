//! The safety shield on hand-made cases: it brakes on a collision course,
//! passes the policy's action when nothing can conflict, clears the crossing
//! when it is too late to stop, reports pedestrians outside the bounds, and
//! decides in the simulator's discrete time (not a continuous formula).

use lkmrl_agent::{AssumptionViolation, Shield, ShieldConfig, ShieldReason};
use lkmrl_sim::{
    car_step, obs, Action, Env, Observation, Plan, ScenarioConfig, SceneView, WorldState, OBS_DIM,
};

const ALL: [Action; 3] = [Action::Decelerate, Action::Cruise, Action::Accelerate];

fn shield(cfg: &ScenarioConfig) -> Shield {
    Shield::new(cfg, ShieldConfig::default()).unwrap()
}

/// The observation of a world state (no history: both halves equal).
fn observe(
    cfg: &ScenarioConfig,
    car_x: f32,
    car_speed: f32,
    ped_y: f32,
    ped_speed: f32,
) -> Observation {
    let mut env = Env::new(cfg);
    env.set_state(WorldState {
        step: 0,
        car_x,
        car_speed,
        car_action: Action::Cruise,
        ped_y,
        ped_speed,
        ped_action: Action::Cruise,
        ped_wait_steps: 0,
        ped_crossed: ped_y >= cfg.pedestrian.goal_y,
    });
    env.observation()
}

#[test]
fn brakes_on_a_collision_course() {
    let cfg = ScenarioConfig::default();
    let s = shield(&cfg);
    // 10 m/s, pedestrian in the middle of the lane: braking now stops the
    // car at 27.15 m, 0.25 m before the zone (which starts at 27.4 m with
    // the 0.05 m margin); cruising one more step would end at 27.65 m.
    let o = observe(&cfg, 17.4, 10.0, -1.75, 0.0);
    for proposed in [Action::Accelerate, Action::Cruise] {
        let v = s.check(&SceneView::from_observation(&cfg, &o), proposed, &[], None);
        assert_eq!(v.action, Action::Decelerate, "{proposed:?}");
        assert_eq!(
            v.reason,
            Some(ShieldReason::Envelope {
                proposed,
                plan: Plan::Stop
            })
        );
        assert!(v.reason.unwrap().to_string().starts_with("shield: "));
    }
    let v = s.check(
        &SceneView::from_observation(&cfg, &o),
        Action::Decelerate,
        &[],
        None,
    );
    assert_eq!((v.action, v.reason), (Action::Decelerate, None));
}

#[test]
fn passes_the_policy_when_nothing_can_conflict() {
    let cfg = ScenarioConfig::default();
    let s = shield(&cfg);
    let cases = [
        // Far from the crossing: any action leaves room to stop.
        ("far", observe(&cfg, 0.0, 9.0, -5.0, 0.0)),
        // The pedestrian has crossed: the scenario keeps it on the far curb.
        ("crossed", observe(&cfg, 26.0, 15.0, 5.0, 0.0)),
        // The car is past the crossing.
        ("car past", observe(&cfg, 33.0, 2.0, -1.75, 0.0)),
        // The pedestrian is well past the lane, walking away.
        ("ped past the lane", observe(&cfg, 20.0, 12.0, 2.5, 1.4)),
    ];
    for (name, o) in cases {
        for a in ALL {
            let v = s.check(&SceneView::from_observation(&cfg, &o), a, &[], None);
            assert_eq!((v.action, v.reason), (a, None), "{name}: {a:?}");
        }
    }
}

#[test]
fn accelerates_through_when_it_is_too_late_to_stop() {
    let cfg = ScenarioConfig::default();
    let s = shield(&cfg);
    // The car at 8 m/s, 3.4 m before the zone: too late to stop (braking
    // ends at 30.2 m), and accelerating clears the zone one step before
    // braking-then-accelerating would. Find the pedestrian positions on the
    // near side where that one step decides.
    let mut found = 0;
    for i in 0..400 {
        let ped_y = -5.0 + i as f32 * 0.005;
        let o = observe(&cfg, 24.0, 8.0, ped_y, 1.0);
        let state = s.envelope().state(&o);
        let env = s.envelope();
        if env.admits(&state, Action::Accelerate, &[]) == Some(Plan::Clear)
            && env.admits(&state, Action::Decelerate, &[]).is_none()
        {
            found += 1;
            let v = s.check(
                &SceneView::from_observation(&cfg, &o),
                Action::Decelerate,
                &[],
                None,
            );
            assert_eq!(v.action, Action::Accelerate);
            assert_eq!(
                v.reason,
                Some(ShieldReason::Envelope {
                    proposed: Action::Decelerate,
                    plan: Plan::Clear
                })
            );
            assert!(v
                .reason
                .unwrap()
                .to_string()
                .contains("accelerating through"));
        }
    }
    assert!(found > 0, "no committed state in the scan");
}

#[test]
fn pedestrians_outside_the_bounds_are_assumption_violations() {
    let cfg = ScenarioConfig::default();
    let s = shield(&cfg);
    let base = observe(&cfg, 5.0, 8.0, -4.0, 1.0);
    let with = |edit: &dyn Fn(&mut Observation)| {
        let mut o = base;
        // A consistent history: one step earlier at the same speed.
        o[obs::PREVIOUS + obs::PED_DISTANCE] = o[obs::PED_DISTANCE] + 1.0 * cfg.dt;
        edit(&mut o);
        o
    };
    assert_eq!(
        s.check(
            &SceneView::from_observation(&cfg, &with(&|_| {})),
            Action::Accelerate,
            &[],
            None
        )
        .reason,
        None
    );
    let violation = |o: &Observation| match s.check(
        &SceneView::from_observation(&cfg, o),
        Action::Accelerate,
        &[],
        None,
    ) {
        v if v.action == Action::Decelerate => match v.reason {
            Some(ShieldReason::AssumptionViolation(a)) => Some(a),
            _ => None,
        },
        _ => None,
    };
    // Faster than the top speed.
    let fast = with(&|o| {
        o[obs::PED_SPEED] = 3.0;
        o[obs::PREVIOUS + obs::PED_SPEED] = 3.0;
        o[obs::PREVIOUS + obs::PED_DISTANCE] = o[obs::PED_DISTANCE] + 3.0 * cfg.dt;
    });
    assert!(matches!(
        violation(&fast),
        Some(AssumptionViolation::Speed { .. })
    ));
    // Accelerating harder than 1 m/s².
    let jump = with(&|o| o[obs::PREVIOUS + obs::PED_SPEED] = 0.5);
    assert!(matches!(
        violation(&jump),
        Some(AssumptionViolation::SpeedChange { .. })
    ));
    // Moving farther than its speed explains.
    let teleport = with(&|o| o[obs::PREVIOUS + obs::PED_DISTANCE] = o[obs::PED_DISTANCE] + 0.5);
    assert!(matches!(
        violation(&teleport),
        Some(AssumptionViolation::Displacement { .. })
    ));
    // Non-finite values are never trusted.
    for i in 0..OBS_DIM {
        let nan = with(&|o| o[i] = f32::NAN);
        let v = s.check(
            &SceneView::from_observation(&cfg, &nan),
            Action::Accelerate,
            &[],
            None,
        );
        // The shield reads the current positions and speeds and the
        // pedestrian's t-1 position and speed; the rest is the input gate's.
        let read = [0, 1, 2, 3, obs::PREVIOUS + 1, obs::PREVIOUS + 3];
        if !read.contains(&i) {
            continue;
        }
        assert_eq!(v.action, Action::Decelerate, "NaN at {i}");
        assert!(
            matches!(v.reason, Some(ShieldReason::AssumptionViolation(_))),
            "NaN at {i}"
        );
    }
}

/// With the pedestrian unable to move (almost no acceleration), the only
/// question is whether the car can stop before the zone. The shield's
/// answer must equal the simulator's own discrete braking, including the
/// states where the continuous formula `v²/2b` says it cannot.
#[test]
fn stopping_is_decided_in_the_simulators_discrete_time() {
    let mut cfg = ScenarioConfig::default();
    cfg.pedestrian.acceleration = 1e-9;
    cfg.pedestrian.deceleration = 1e-9;
    let s = Shield::new(
        &cfg,
        ShieldConfig {
            margin_m: 0.0,
            ..ShieldConfig::default()
        },
    )
    .unwrap();
    let zone_lo = cfg.pedestrian.crossing_x - 0.5 * cfg.car.length - cfg.pedestrian.radius;
    let stop_point = |x: f32, v: f32, first: Action| {
        let (mut x, mut v) = car_step(&cfg, x, v, first);
        while v > 0.0 {
            (x, v) = car_step(&cfg, x, v, Action::Decelerate);
        }
        x
    };
    let (mut agree, mut continuous_wrong) = (0, 0);
    for i in 0..2000 {
        let v = 5.0 + (i % 40) as f32 * 0.25;
        let x = zone_lo - v * v / 10.0 - 1.0 + (i / 40) as f32 * 0.05;
        let o = observe(&cfg, x, v, -1.75, 0.0);
        // The position as the observation carries it (d_c = 60 - x).
        let x = cfg.car.destination_x - o[obs::CAR_DISTANCE];
        for a in [Action::Cruise, Action::Accelerate] {
            let truth = stop_point(x, v, a) < zone_lo;
            let admitted = s
                .check(&SceneView::from_observation(&cfg, &o), a, &[], None)
                .action
                == a;
            assert_eq!(admitted, truth, "x {x}, v {v}, {a:?}");
            agree += 1;
            let (x1, v1) = car_step(&cfg, x, v, a);
            if (x1 + v1 * v1 / (2.0 * cfg.car.braking) < zone_lo) != truth {
                continuous_wrong += 1;
            }
        }
    }
    assert!(agree == 4000);
    assert!(
        continuous_wrong > 0,
        "the scan should include states a continuous formula gets wrong"
    );
}

/// A longer command latency only ever refuses more: what is admitted with
/// k + 1 steps (previous commands all the same action) is admitted with k.
#[test]
fn latency_makes_the_shield_more_conservative() {
    use rand::{Rng, SeedableRng};
    let cfg = ScenarioConfig::default();
    let shields: Vec<Shield> = (1..=4)
        .map(|k| {
            Shield::new(
                &cfg,
                ShieldConfig {
                    latency_steps: k,
                    ..ShieldConfig::default()
                },
            )
            .unwrap()
        })
        .collect();
    let mut rng = lkmrl_sim::SimRng::seed_from_u64(3);
    let mut refused_more = 0;
    for _ in 0..20_000 {
        let o = observe(
            &cfg,
            rng.random_range(0.0..30.0),
            rng.random_range(0.0..15.0),
            rng.random_range(-5.0..5.0),
            rng.random_range(-2.0..2.5),
        );
        let a = ALL[rng.random_range(0..3)];
        let held = [a; 3];
        let admitted: Vec<bool> = shields
            .iter()
            .enumerate()
            .map(|(k, s)| {
                s.check(&SceneView::from_observation(&cfg, &o), a, &held[..k], None)
                    .reason
                    .is_none()
            })
            .collect();
        for k in 1..admitted.len() {
            assert!(
                !admitted[k] || admitted[k - 1],
                "admitted with latency {} but not {}",
                k + 1,
                k
            );
            refused_more += usize::from(admitted[k - 1] && !admitted[k]);
        }
    }
    assert!(refused_more > 0);
}

#[test]
fn bad_settings_are_refused() {
    let cfg = ScenarioConfig::default();
    for (c, what) in [
        (
            ShieldConfig {
                latency_steps: 0,
                ..ShieldConfig::default()
            },
            "latency_steps",
        ),
        (
            ShieldConfig {
                latency_steps: 99,
                ..ShieldConfig::default()
            },
            "latency_steps",
        ),
        (
            ShieldConfig {
                margin_m: f32::NAN,
                ..ShieldConfig::default()
            },
            "margin_m",
        ),
        (
            ShieldConfig {
                tolerance: -1.0,
                ..ShieldConfig::default()
            },
            "tolerance",
        ),
    ] {
        let e = Shield::new(&cfg, c).unwrap_err().to_string();
        assert!(e.contains(what), "{e}");
    }
}
