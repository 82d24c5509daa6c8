//! Scenario configuration: defaults equal SPEC §2, bad values are refused
//! with the field named.

use lkmrl_sim::{ConfigError, ScenarioConfig};

fn refused_field(yaml: &str) -> String {
    match ScenarioConfig::from_yaml_str(yaml, "test") {
        Err(ConfigError::Invalid { field, .. }) => field.to_string(),
        Err(e) => format!("other error: {e}"),
        Ok(_) => "accepted".to_string(),
    }
}

#[test]
fn defaults_are_the_spec() {
    let c = ScenarioConfig::default();
    assert_eq!((c.dt, c.horizon, c.road.lane_width), (0.05, 600, 3.5));
    assert_eq!(
        (c.car.length, c.car.width, c.car.lane_center_y),
        (4.5, 1.8, -1.75)
    );
    assert_eq!((c.car.start_x, c.car.destination_x), (0.0, 60.0));
    assert_eq!(
        (
            c.car.max_speed,
            c.car.initial_speed_min,
            c.car.initial_speed_max
        ),
        (15.0, 5.0, 9.0)
    );
    assert_eq!((c.car.acceleration, c.car.braking), (2.5, 5.0));
    assert_eq!((c.pedestrian.radius, c.pedestrian.crossing_x), (0.3, 30.0));
    assert_eq!((c.pedestrian.start_y, c.pedestrian.goal_y), (-5.0, 5.0));
    assert_eq!(
        (c.pedestrian.min_speed, c.pedestrian.max_speed),
        (-2.0, 2.5)
    );
    assert_eq!(c.pedestrian.start_delay_max, 1.5);
    let t1 = &c.level0.type1;
    assert_eq!(
        (t1.cruise, t1.accelerate, t1.decelerate),
        (0.20, 0.43, 0.37)
    );
    assert_eq!((c.car_reward.collision, c.car_reward.arrival), (-50.0, 5.0));
    assert_eq!(
        (c.pedestrian_reward.collision, c.pedestrian_reward.arrival),
        (-10.0, 1.0)
    );
    c.validate().unwrap();
}

#[test]
fn yaml_round_trips_and_partial_files_take_defaults() {
    let c = ScenarioConfig::default();
    assert_eq!(
        ScenarioConfig::from_yaml_str(&c.to_yaml(), "roundtrip").unwrap(),
        c
    );
    let partial =
        ScenarioConfig::from_yaml_str("horizon: 300\ncar:\n  destination_x: 80\n", "partial")
            .unwrap();
    assert_eq!(partial.horizon, 300);
    assert_eq!(partial.car.destination_x, 80.0);
    assert_eq!(partial.car.length, 4.5);
}

#[test]
fn bad_values_are_refused_naming_the_field() {
    assert_eq!(
        refused_field("road:\n  lane_width: -3.5\n"),
        "road.lane_width"
    );
    assert_eq!(refused_field("horizon: 0\n"), "horizon");
    assert_eq!(refused_field("dt: 0\n"), "dt");
    assert_eq!(
        refused_field("level0:\n  type1:\n    cruise: 0.5\n"),
        "level0.type1"
    );
    assert_eq!(
        refused_field("level0:\n  type1:\n    cruise: -0.1\n    accelerate: 0.73\n"),
        "level0.type1.cruise"
    );
    assert_eq!(
        refused_field("car:\n  destination_x: -1\n"),
        "car.destination_x"
    );
    assert_eq!(
        refused_field("car:\n  initial_speed_max: 20\n"),
        "car.initial_speed_min"
    );
    assert_eq!(
        refused_field("pedestrian:\n  goal_y: -6\n"),
        "pedestrian.goal_y"
    );
    assert_eq!(
        refused_field("pedestrian:\n  radius: .nan\n"),
        "pedestrian.radius"
    );
    assert_eq!(
        refused_field("level0:\n  type2_speed_kmh: 50\n"),
        "level0.type2_speed_kmh"
    );
    assert_eq!(
        refused_field("car_reward:\n  collision: .inf\n"),
        "car_reward.collision"
    );
}

#[test]
fn unknown_fields_and_bad_syntax_are_parse_errors() {
    let e = ScenarioConfig::from_yaml_str("horizn: 10\n", "typo.yaml").unwrap_err();
    let msg = e.to_string();
    assert!(matches!(e, ConfigError::Parse { .. }));
    assert!(msg.contains("typo.yaml") && msg.contains("horizn"), "{msg}");
    let e =
        ScenarioConfig::from_file(std::path::Path::new("/nonexistent/scenario.yaml")).unwrap_err();
    assert!(e.to_string().contains("/nonexistent/scenario.yaml"));
}
