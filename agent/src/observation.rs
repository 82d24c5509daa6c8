//! Checks on observations that come from outside (ROS topics, bags) before
//! any network sees them: a NaN would otherwise flow silently into the
//! softmax and out as a NaN command.

use lkmrl_sim::{obs, Observation, ScenarioConfig, OBS_DIM};

/// Names of the observation values, in observation order (the ROS message
/// field names).
pub const OBSERVATION_NAMES: [&str; OBS_DIM] = [
    "car_distance",
    "ped_distance",
    "car_speed",
    "ped_speed",
    "car_action",
    "ped_action",
    "prev_car_distance",
    "prev_ped_distance",
    "prev_car_speed",
    "prev_ped_speed",
    "prev_car_action",
    "prev_ped_action",
];

/// Why an observation was refused.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum ObservationError {
    #[error("observation[{index}] ({name}) is {value}, not a finite number", name = OBSERVATION_NAMES[*index])]
    NonFinite { index: usize, value: f32 },
    #[error("observation[{index}] ({name}) = {value} is outside [{min}, {max}]", name = OBSERVATION_NAMES[*index])]
    OutOfRange {
        index: usize,
        value: f32,
        min: f32,
        max: f32,
    },
}

/// Refuses NaN and ±inf, naming the first offending index.
pub fn validate_observation(observation: &Observation) -> Result<(), ObservationError> {
    match observation.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(ObservationError::NonFinite {
            index,
            value: observation[index],
        }),
        None => Ok(()),
    }
}

/// Physical range of every observation value in a scenario.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ObservationBounds {
    min: Observation,
    max: Observation,
}

impl ObservationBounds {
    /// Ranges implied by the scenario: distances between the start and the
    /// goal (the car may overshoot its destination by one step), the car's
    /// speed in its clip range (the pedestrian's is the shield's to judge),
    /// action codes in [-1, 1]. A small tolerance absorbs float round-off in
    /// the publisher.
    pub fn from_scenario(cfg: &ScenarioConfig) -> Self {
        const TOLERANCE: f32 = 1e-3;
        let car_overshoot = cfg.car.max_speed * cfg.dt;
        let mut six_min = [0.0f32; 6];
        let mut six_max = [0.0f32; 6];
        let car_dist = cfg.car.destination_x - cfg.car.start_x;
        let ped_dist = cfg.pedestrian.goal_y - cfg.pedestrian.start_y;
        six_min[obs::CAR_DISTANCE] = -car_overshoot;
        six_max[obs::CAR_DISTANCE] = car_dist;
        six_min[obs::PED_DISTANCE] = 0.0;
        six_max[obs::PED_DISTANCE] = ped_dist;
        six_min[obs::CAR_SPEED] = cfg.car.min_speed;
        six_max[obs::CAR_SPEED] = cfg.car.max_speed;
        // A pedestrian faster than the scenario allows is not a broken
        // observation but a broken assumption: the safety shield reports it
        // as an assumption violation (and brakes), so the gate lets it through.
        six_min[obs::PED_SPEED] = f32::NEG_INFINITY;
        six_max[obs::PED_SPEED] = f32::INFINITY;
        for action in [obs::CAR_ACTION, obs::PED_ACTION] {
            six_min[action] = -1.0;
            six_max[action] = 1.0;
        }
        let widen = |six: [f32; 6], by: f32| -> Observation {
            std::array::from_fn(|i| six[i % obs::PREVIOUS] + by)
        };
        Self {
            min: widen(six_min, -TOLERANCE),
            max: widen(six_max, TOLERANCE),
        }
    }

    /// [`validate_observation`], then every value within its range.
    pub fn validate(&self, observation: &Observation) -> Result<(), ObservationError> {
        validate_observation(observation)?;
        match (0..OBS_DIM).find(|&i| !(self.min[i]..=self.max[i]).contains(&observation[i])) {
            Some(index) => Err(ObservationError::OutOfRange {
                index,
                value: observation[index],
                min: self.min[index],
                max: self.max[index],
            }),
            None => Ok(()),
        }
    }
}
