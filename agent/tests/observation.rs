//! Observation checks used by the nodes before a network sees the input.

use lkmrl_agent::{validate_observation, ObservationBounds, ObservationError};
use lkmrl_sim::{Env, ScenarioConfig};

#[test]
fn non_finite_values_are_named() {
    let mut o = Env::new(&ScenarioConfig::default()).reset(1);
    assert_eq!(validate_observation(&o), Ok(()));
    o[3] = f32::NAN;
    let err = validate_observation(&o).unwrap_err();
    assert!(matches!(err, ObservationError::NonFinite { index: 3, .. }));
    assert_eq!(
        err.to_string(),
        "observation[3] (ped_speed) is NaN, not a finite number"
    );
    o[3] = 0.0;
    o[7] = f32::NEG_INFINITY;
    assert!(matches!(
        validate_observation(&o),
        Err(ObservationError::NonFinite { index: 7, .. })
    ));
}

#[test]
fn physical_bounds_follow_the_scenario() {
    let cfg = ScenarioConfig::default();
    let bounds = ObservationBounds::from_scenario(&cfg);
    let mut o = Env::new(&cfg).reset(2);
    assert_eq!(bounds.validate(&o), Ok(()));
    o[8] = 16.0; // previous car speed above the 15 m/s limit
    let err = bounds.validate(&o).unwrap_err();
    assert!(matches!(err, ObservationError::OutOfRange { index: 8, .. }));
    assert!(err.to_string().contains("prev_car_speed"), "{err}");
    o[8] = 5.0;
    o[5] = 2.0; // not an action code
    assert!(matches!(
        bounds.validate(&o),
        Err(ObservationError::OutOfRange { index: 5, .. })
    ));
    o[5] = f32::NAN;
    assert!(matches!(
        bounds.validate(&o),
        Err(ObservationError::NonFinite { index: 5, .. })
    ));
}
