//! Standard test protocols as scene files: the `test:` section of a
//! scenario file (Euro NCAP AEB VRU's CPNA, CPFA, CPNCO, CPLA; UN R152's
//! pedestrian test) and the concrete scene of one car test speed.
//!
//! A protocol file describes the road, the parked vehicles and the
//! pedestrians once; [`ScenarioConfig::at_test_speed`] places the car for a
//! test speed so that, if it kept that speed, the *timed* pedestrian would
//! meet the car's front at the stated share of its width
//! (`docs/protocol.md` has the rules and their sources):
//!
//! - the car starts at the test speed; the timed pedestrian stands at its
//!   start for `lead_time_s`, then walks (its `walk_<v>kmh` model:
//!   accelerates at `pedestrian.acceleration` to its speed and holds it);
//! - the nominal impact is when the pedestrian's centre reaches the impact
//!   point: a crossing pedestrian at `impact_share` of the car's width
//!   counted from the side it comes from, a walker along the lane after
//!   `walk_before_impact_m`; the car's front then touches the pedestrian's
//!   disk (a crossing pedestrian's line minus its radius, a walker's rear);
//! - the walking time is measured on the simulator's own discrete steps
//!   (interpolated between two steps), so the car's start position, not a
//!   rounded delay, absorbs the timing.

use crate::config::{check, ConfigError, PedestrianModel};
use crate::scene::{Curb, Motion, Scene, ScenePedestrian};
use crate::{Action, ScenarioConfig, SimRng};
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::borrow::Cow;

/// The protocol test of a scenario file (`test:`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProtocolTest {
    /// Short name, e.g. `CPNA-25`.
    pub name: String,
    /// Version of this file's encoding of the test; bump it whenever a
    /// change alters results.
    pub version: u32,
    /// The public document the test follows (name, version, section).
    pub source: String,
    /// The car's test speeds, km/h, ascending.
    pub speeds_kmh: Vec<f32>,
    /// Index in `pedestrians` of the pedestrian whose walk is timed.
    #[serde(default)]
    pub timed_pedestrian: usize,
    /// Where on the car's front the timed pedestrian would be hit without
    /// braking: share of the car's width counted from the side a crossing
    /// pedestrian comes from, or from the car's right (near) side for a
    /// walker along the lane.
    pub impact_share: f32,
    /// Seconds the car drives at the test speed, with the timed pedestrian
    /// standing at its start, before the pedestrian starts walking.
    #[serde(default = "default_lead_time")]
    pub lead_time_s: f32,
    /// A walker along the lane only: how far it walks from its start to the
    /// nominal impact, m.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub walk_before_impact_m: Option<f32>,
    /// Pass/fail rows (UN R152): the highest impact speed allowed at a test
    /// speed.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub max_impact_kmh: Vec<ImpactLimit>,
}

/// One pass/fail row: at `speed_kmh`, an impact at more than
/// `max_impact_kmh` fails (0: the collision must be avoided).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImpactLimit {
    pub speed_kmh: f32,
    pub max_impact_kmh: f32,
}

fn default_lead_time() -> f32 {
    2.0
}

/// Two test speeds closer than this (km/h) are the same.
const SPEED_MATCH_KMH: f32 = 1e-3;

impl ProtocolTest {
    /// The pass/fail row of `kmh`, if the test has one.
    pub fn limit_at(&self, kmh: f32) -> Option<&ImpactLimit> {
        self.max_impact_kmh
            .iter()
            .find(|l| (l.speed_kmh - kmh).abs() < SPEED_MATCH_KMH)
    }
}

/// Where and when the timed pedestrian meets a car that keeps its speed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NominalImpact {
    /// The car's front at the impact, m.
    pub front_x: f32,
    /// The timed pedestrian's centre at the impact, m.
    pub pedestrian: (f32, f32),
    /// Steps from the episode start to the impact (fractional).
    pub steps: f32,
}

fn invalid(field: impl Into<Cow<'static, str>>, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        origin: String::new(),
        field: field.into(),
        reason: reason.into(),
    }
}

impl ScenarioConfig {
    /// The protocol test of this file.
    pub fn protocol(&self) -> Result<&ProtocolTest, ConfigError> {
        self.test
            .as_ref()
            .ok_or_else(|| invalid("test", "is missing: this scenario defines no protocol test"))
    }

    /// The concrete scene of test speed `kmh` (one of `test.speeds_kmh`):
    /// the car at that speed, placed so that without braking the timed
    /// pedestrian meets it as the test states; no `test` section.
    pub fn at_test_speed(&self, kmh: f32) -> Result<ScenarioConfig, ConfigError> {
        Ok(self.test_setup(kmh)?.0)
    }

    /// [`at_test_speed`](ScenarioConfig::at_test_speed) with the nominal
    /// impact it is timed for.
    pub fn test_setup(&self, kmh: f32) -> Result<(ScenarioConfig, NominalImpact), ConfigError> {
        let test = self.protocol()?;
        if !test
            .speeds_kmh
            .iter()
            .any(|s| (s - kmh).abs() < SPEED_MATCH_KMH)
        {
            return Err(invalid(
                "test.speeds_kmh",
                format!(
                    "{kmh} km/h is not one of this test's speeds {:?}",
                    test.speeds_kmh
                ),
            ));
        }
        let speed = kmh / 3.6;
        let i = test.timed_pedestrian;
        let timed = ScenePedestrian::layout(self)[i];
        let c = &self.car;
        let (impact_at, walk) = self.impact_point(test, &timed)?;
        let walk_steps = self.walking_steps(i, walk)?;
        let lead_steps = (test.lead_time_s / self.dt).round();
        let steps = lead_steps + walk_steps;
        let (x, y) = impact_at;
        // The car's front touches the disk: a crossing pedestrian's line or
        // a walker's rear, less its radius.
        let front_x = x - timed.radius;
        let mut cfg = self.clone();
        cfg.test = None;
        cfg.car.start_x = front_x - speed * self.dt * steps - 0.5 * c.length;
        cfg.car.initial_speed_min = speed;
        cfg.car.initial_speed_max = speed;
        cfg.pedestrians[i].start_delay = Some(lead_steps * self.dt);
        cfg.validate()?;
        Ok((
            cfg,
            NominalImpact {
                front_x,
                pedestrian: (x, y),
                steps,
            },
        ))
    }

    /// The timed pedestrian's centre at the nominal impact and how far it
    /// walks to get there.
    fn impact_point(
        &self,
        test: &ProtocolTest,
        p: &ScenePedestrian,
    ) -> Result<((f32, f32), f32), ConfigError> {
        let c = &self.car;
        let (near_side, far_side) = (
            c.lane_center_y - 0.5 * c.width,
            c.lane_center_y + 0.5 * c.width,
        );
        match p.motion {
            Motion::Crossing { x, from } => {
                let (y, start_y) = match from {
                    Curb::Near => (
                        near_side + test.impact_share * c.width,
                        self.pedestrian.start_y,
                    ),
                    Curb::Far => (
                        far_side - test.impact_share * c.width,
                        self.pedestrian.goal_y,
                    ),
                };
                Ok(((x, y), (y - start_y).abs()))
            }
            Motion::Along { x, y, .. } => {
                let walk = test.walk_before_impact_m.ok_or_else(|| {
                    invalid(
                        "test.walk_before_impact_m",
                        "is required when the timed pedestrian walks along the road",
                    )
                })?;
                Ok(((x + p.motion.sign() * walk, y), walk))
            }
        }
    }

    /// Steps (fractional, interpolated) the timed pedestrian needs, from
    /// when it starts walking, to walk `distance` along its line: its own
    /// model stepped by the scene, alone on the road with a standing car.
    fn walking_steps(&self, i: usize, distance: f32) -> Result<f32, ConfigError> {
        let field = || format!("pedestrians[{i}]");
        let spec = &self.pedestrians[i];
        let model = spec.model.ok_or_else(|| {
            invalid(
                format!("{}.model", field()),
                "the timed pedestrian needs a model",
            )
        })?;
        let mut cfg = self.clone();
        cfg.test = None;
        cfg.occluders.clear();
        cfg.car.initial_speed_min = cfg.car.min_speed;
        cfg.car.initial_speed_max = cfg.car.min_speed;
        let mut alone = spec.clone();
        alone.start_delay = Some(0.0);
        cfg.pedestrians = vec![alone];
        let mut agent = model
            .agent(&cfg)
            .ok_or_else(|| invalid(format!("{}.model", field()), "needs a network"))?;
        let mut scene = Scene::new(&cfg);
        let mut rng = SimRng::seed_from_u64(0);
        scene.reset(0);
        let start = scene.pedestrian_state(0).q;
        let mut walked_before = 0.0f32;
        for k in 1..=cfg.horizon {
            let action = agent.act(&scene.observation(0), &mut rng).action;
            let r = scene.step(Action::Cruise, &[action]);
            let walked = (scene.pedestrian_state(0).q - start).abs();
            if walked >= distance {
                let share = (distance - walked_before) / (walked - walked_before);
                return Ok(k as f32 - 1.0 + share);
            }
            walked_before = walked;
            if r.outcome.is_some() {
                break;
            }
        }
        Err(invalid(
            format!("{}.motion", field()),
            format!(
                "the timed pedestrian ({model}) does not walk the {distance} m to the impact point within the horizon"
            ),
        ))
    }

    /// The `test` section: names, speeds within the car's range, the timed
    /// pedestrian, pass/fail rows, and every test speed's scene (its car on
    /// the road, its pedestrians outside the car).
    pub(crate) fn validate_protocol(&self) -> Result<(), ConfigError> {
        let Some(test) = &self.test else {
            return Ok(());
        };
        check(
            !test.name.trim().is_empty(),
            "test.name",
            "must not be empty",
        )?;
        check(test.version >= 1, "test.version", "must be at least 1")?;
        check(
            !test.source.trim().is_empty(),
            "test.source",
            "must name the public document the test follows",
        )?;
        check(
            !test.speeds_kmh.is_empty(),
            "test.speeds_kmh",
            "must list at least one test speed",
        )?;
        let top_kmh = self.car.max_speed * 3.6;
        for (k, &v) in test.speeds_kmh.iter().enumerate() {
            let field = format!("test.speeds_kmh[{k}]");
            check(
                v.is_finite() && v > 0.0,
                field.clone(),
                format!("must be a positive finite speed, got {v} km/h"),
            )?;
            check(
                v <= top_kmh + SPEED_MATCH_KMH,
                field.clone(),
                format!(
                    "{v} km/h exceeds the car's top speed car.max_speed = {} m/s ({top_kmh:.1} km/h)",
                    self.car.max_speed
                ),
            )?;
            if k > 0 {
                check(
                    v > test.speeds_kmh[k - 1],
                    field,
                    "test speeds must be listed in ascending order without repeats",
                )?;
            }
        }
        check(
            test.impact_share.is_finite() && (0.0..=1.0).contains(&test.impact_share),
            "test.impact_share",
            format!(
                "must be a share of the car's width in [0, 1], got {}",
                test.impact_share
            ),
        )?;
        check(
            test.lead_time_s.is_finite() && test.lead_time_s >= 0.0,
            "test.lead_time_s",
            format!("must be >= 0 s, got {}", test.lead_time_s),
        )?;
        let i = test.timed_pedestrian;
        check(
            i < self.pedestrians.len(),
            "test.timed_pedestrian",
            format!(
                "is {i}, but the scenario lists {} pedestrians",
                self.pedestrians.len()
            ),
        )?;
        let spec = &self.pedestrians[i];
        let f = |name: &str| format!("pedestrians[{i}].{name}");
        check(
            matches!(spec.model, Some(PedestrianModel::Walk { .. })),
            f("model"),
            "the timed pedestrian must be a walker (walk_<v>kmh), so that its timing is fixed",
        )?;
        check(
            spec.start_delay.is_none(),
            f("start_delay"),
            "is set by the test's timing (test.lead_time_s); leave it out",
        )?;
        match spec.motion {
            Motion::Crossing { .. } => check(
                test.walk_before_impact_m.is_none(),
                "test.walk_before_impact_m",
                "applies to a walker along the road only; a crossing pedestrian's walk ends at test.impact_share",
            )?,
            Motion::Along { y, .. } => {
                let w = test.walk_before_impact_m.unwrap_or(f32::NAN);
                check(
                    w.is_finite() && w > 0.0,
                    "test.walk_before_impact_m",
                    format!("must be a positive distance for a walker along the road, got {w}"),
                )?;
                let c = &self.car;
                let at = c.lane_center_y - 0.5 * c.width + test.impact_share * c.width;
                check(
                    (y - at).abs() <= 0.01,
                    f("motion.along.y"),
                    format!(
                        "is {y}, but test.impact_share {} puts the walker at y = {at}",
                        test.impact_share
                    ),
                )?;
            }
        }
        for (k, l) in test.max_impact_kmh.iter().enumerate() {
            let field = format!("test.max_impact_kmh[{k}]");
            check(
                test.speeds_kmh
                    .iter()
                    .any(|s| (s - l.speed_kmh).abs() < SPEED_MATCH_KMH),
                format!("{field}.speed_kmh"),
                format!("{} km/h is not one of test.speeds_kmh", l.speed_kmh),
            )?;
            check(
                l.max_impact_kmh.is_finite() && (0.0..=l.speed_kmh).contains(&l.max_impact_kmh),
                format!("{field}.max_impact_kmh"),
                format!(
                    "must be in [0, {}] km/h, got {}",
                    l.speed_kmh, l.max_impact_kmh
                ),
            )?;
        }
        for &v in &test.speeds_kmh {
            let (cfg, _) = self.test_setup(v).map_err(|e| match e {
                ConfigError::Invalid { field, reason, .. } => invalid(
                    field,
                    format!("{reason} (in the scene of the test speed {v} km/h)"),
                ),
                other => other,
            })?;
            check(
                cfg.car.start_x >= self.car.start_x - 1e-3,
                "car.start_x",
                format!(
                    "the road starts at {}, but the test speed {v} km/h starts the car at x = {} (set car.start_x at or before it)",
                    self.car.start_x, cfg.car.start_x
                ),
            )?;
        }
        Ok(())
    }
}
