//! The scenario configuration: every number of SPEC §2 lives here, with the
//! spec's values as defaults. Files are YAML; missing fields take defaults,
//! unknown fields are refused (a typo must not silently become a default).

use crate::scene::{Curb, Motion, MAX_OCCLUDERS, MAX_PEDESTRIANS};
use crate::{PedestrianType, Script};
use serde::{Deserialize, Serialize};
use std::borrow::Cow;
use std::fmt;
use std::path::{Path, PathBuf};

/// Why a scenario configuration was refused.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read scenario config {path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot parse scenario config {origin}: {source}")]
    Parse {
        origin: String,
        source: serde_yaml::Error,
    },
    #[error("invalid scenario config{origin}: `{field}` {reason}")]
    Invalid {
        /// `" (file.yaml)"` when the config came from a file, else empty.
        origin: String,
        field: Cow<'static, str>,
        reason: String,
    },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScenarioConfig {
    /// Time step, s.
    pub dt: f32,
    /// Episode length limit, steps.
    pub horizon: u32,
    pub road: RoadConfig,
    pub car: CarConfig,
    pub pedestrian: PedestrianConfig,
    pub level0: Level0Config,
    pub car_reward: CarReward,
    pub pedestrian_reward: PedestrianReward,
    /// The pedestrians of a scene; empty: the SPEC's one pedestrian,
    /// crossing from the near curb at `pedestrian.crossing_x` with the
    /// model the runner gives each episode.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub pedestrians: Vec<PedestrianSpec>,
    /// Parked vehicles beside the lane that hide pedestrians.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub occluders: Vec<OccluderSpec>,
}

/// Who a pedestrian of a scene is: its behaviour, by the names used in
/// configs, messages and reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum PedestrianModel {
    /// A paper's level-0 type (`level0_type1` .. `level0_type3`).
    Level0(PedestrianType),
    /// The trained level-1 pedestrian (`level1`; the runner supplies its network).
    Level1,
    /// [`crate::GreedyAdversary`] (`adversary_greedy`).
    Adversary,
    /// [`crate::UniformPedestrian`] (`random_uniform`).
    Uniform,
    /// A [`Script`] (`scripted_dash`, ...).
    Script(Script),
    /// Walks at a set speed: accelerates to it and holds it
    /// ([`crate::Walker`]; `walk_8kmh`, `walk_4.5kmh`), in tenths of km/h.
    Walk { tenths_kmh: u16 },
}

impl PedestrianModel {
    /// The walker at `kmh` (rounded to 0.1 km/h).
    pub fn walk(kmh: f32) -> Self {
        PedestrianModel::Walk {
            tenths_kmh: (kmh * 10.0).round().clamp(0.0, f32::from(u16::MAX)) as u16,
        }
    }

    pub fn name(self) -> Cow<'static, str> {
        match self {
            PedestrianModel::Level0(t) => t.name().into(),
            PedestrianModel::Level1 => "level1".into(),
            PedestrianModel::Adversary => "adversary_greedy".into(),
            PedestrianModel::Uniform => "random_uniform".into(),
            PedestrianModel::Script(s) => s.name().into(),
            PedestrianModel::Walk { tenths_kmh } => {
                let kmh = f32::from(tenths_kmh) / 10.0;
                format!("walk_{kmh}kmh").into()
            }
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        if let Some(kmh) = name
            .strip_prefix("walk_")
            .and_then(|r| r.strip_suffix("kmh"))
            .and_then(|v| v.parse::<f32>().ok())
        {
            return (kmh.is_finite() && kmh > 0.0).then(|| Self::walk(kmh));
        }
        if let Some(t) = PedestrianType::from_name(name) {
            return Some(PedestrianModel::Level0(t));
        }
        if let Some(s) = Script::ALL.into_iter().find(|s| s.name() == name) {
            return Some(PedestrianModel::Script(s));
        }
        match name {
            "level1" => Some(PedestrianModel::Level1),
            "adversary_greedy" => Some(PedestrianModel::Adversary),
            "random_uniform" => Some(PedestrianModel::Uniform),
            _ => None,
        }
    }

    /// Every model name, for error messages.
    pub fn names() -> Vec<&'static str> {
        let mut v: Vec<&'static str> = PedestrianType::ALL.iter().map(|t| t.name()).collect();
        v.extend(["level1", "adversary_greedy", "random_uniform"]);
        v.extend(Script::ALL.iter().map(|s| s.name()));
        v.push("walk_<km/h>kmh");
        v
    }

    /// The agent of this model; `None` for [`PedestrianModel::Level1`],
    /// whose network the caller supplies.
    pub fn agent(self, cfg: &ScenarioConfig) -> Option<Box<dyn crate::Agent + Send>> {
        use crate::{
            GreedyAdversary, Level0Pedestrian, ScriptedPedestrian, UniformPedestrian, Walker,
        };
        Some(match self {
            PedestrianModel::Level0(t) => Box::new(Level0Pedestrian::new(t, cfg)),
            PedestrianModel::Level1 => return None,
            PedestrianModel::Adversary => Box::new(GreedyAdversary::new(cfg)),
            PedestrianModel::Uniform => Box::new(UniformPedestrian),
            PedestrianModel::Script(s) => Box::new(ScriptedPedestrian::new(s, cfg)),
            PedestrianModel::Walk { tenths_kmh } => {
                Box::new(Walker::new(f32::from(tenths_kmh) / 36.0, cfg))
            }
        })
    }
}

impl fmt::Display for PedestrianModel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())
    }
}

impl TryFrom<String> for PedestrianModel {
    type Error = String;
    fn try_from(name: String) -> Result<Self, String> {
        Self::from_name(&name).ok_or_else(|| {
            format!(
                "unknown pedestrian model `{name}`; known: {}",
                Self::names().join(", ")
            )
        })
    }
}

impl From<PedestrianModel> for String {
    fn from(m: PedestrianModel) -> String {
        m.name().into_owned()
    }
}

/// One pedestrian of a scene file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PedestrianSpec {
    /// Its behaviour; omitted: the model the runner gives the episode.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<PedestrianModel>,
    /// `{crossing: {x, from: near|far}}` or
    /// `{along: {x, y, direction: with_traffic|against_traffic}}`.
    pub motion: Motion,
    /// Start delay, s; omitted: drawn from `U(0, pedestrian.start_delay_max)`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub start_delay: Option<f32>,
    /// Disk radius, m; omitted: `pedestrian.radius` (a child is smaller).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radius: Option<f32>,
    /// Speed along its line when it starts, m/s; omitted: 0.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub initial_speed: Option<f32>,
}

impl PedestrianSpec {
    /// The SPEC's pedestrian: crossing from the near curb at
    /// `pedestrian.crossing_x`, the runner's model, everything else default.
    pub fn spec_default(cfg: &ScenarioConfig) -> Self {
        Self {
            model: None,
            motion: Motion::Crossing {
                x: cfg.pedestrian.crossing_x,
                from: Curb::Near,
            },
            start_delay: None,
            radius: None,
            initial_speed: None,
        }
    }
}

/// A parked vehicle beside the lane: an axis-aligned box, m.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OccluderSpec {
    pub x_min: f32,
    pub x_max: f32,
    pub y_min: f32,
    pub y_max: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RoadConfig {
    /// Width of each of the two lanes, m; the road spans `y ∈ [-w, w]`.
    pub lane_width: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CarConfig {
    /// Body length along x, m. The car's x is the centre of its body.
    pub length: f32,
    /// Body width along y, m.
    pub width: f32,
    /// y of the car's centre line, m.
    pub lane_center_y: f32,
    pub start_x: f32,
    pub destination_x: f32,
    pub min_speed: f32,
    pub max_speed: f32,
    /// Initial speed is drawn from `U(initial_speed_min, initial_speed_max)`.
    pub initial_speed_min: f32,
    pub initial_speed_max: f32,
    /// ACCELERATE, m/s².
    pub acceleration: f32,
    /// BRAKE magnitude, m/s² (applied as `-braking`).
    pub braking: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PedestrianConfig {
    /// Disk radius, m.
    pub radius: f32,
    /// x of the crossing line, m.
    pub crossing_x: f32,
    /// Near curb (start), m.
    pub start_y: f32,
    /// Far curb (goal), m.
    pub goal_y: f32,
    /// Most negative speed (stepping back), m/s.
    pub min_speed: f32,
    pub max_speed: f32,
    /// ACCELERATE, m/s².
    pub acceleration: f32,
    /// DECELERATE ("move backward") magnitude, m/s².
    pub deceleration: f32,
    /// Wait at the curb for `U(0, start_delay_max)` s before leaving; 0 disables.
    pub start_delay_max: f32,
    /// Slowest speed of a pedestrian walking along the road, m/s (0: walkers
    /// slow down and stop but never walk backwards).
    pub along_min_speed: f32,
}

/// The paper's level-0 agents.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Level0Config {
    /// Type 1: a random action each step.
    pub type1: Type1Probabilities,
    /// Type 2: accelerate to this speed and hold it, km/h.
    pub type2_speed_kmh: f32,
    /// Type 3: accelerate to this speed and hold it, km/h.
    pub type3_speed_kmh: f32,
    /// Level-0 car: accelerate to this speed and cruise, m/s.
    pub car_speed: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Type1Probabilities {
    pub cruise: f32,
    pub accelerate: f32,
    pub decelerate: f32,
}

/// Car reward terms; each is added to the step reward as written (penalties negative).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CarReward {
    /// Per metre progressed along x.
    pub progress: f32,
    /// Every step.
    pub step: f32,
    pub collision: f32,
    pub arrival: f32,
    /// Speed above which the overspeed term applies, m/s.
    pub speed_limit: f32,
    /// Per m/s above the limit, per second.
    pub overspeed: f32,
}

/// Pedestrian reward terms (level ≥ 1), added as written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PedestrianReward {
    /// Per metre crossed towards the far curb (negative when stepping back).
    pub progress: f32,
    /// Every step until the far curb is reached.
    pub step: f32,
    pub collision: f32,
    pub arrival: f32,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            dt: 0.05,
            horizon: 600,
            road: RoadConfig::default(),
            car: CarConfig::default(),
            pedestrian: PedestrianConfig::default(),
            level0: Level0Config::default(),
            car_reward: CarReward::default(),
            pedestrian_reward: PedestrianReward::default(),
            pedestrians: Vec::new(),
            occluders: Vec::new(),
        }
    }
}

impl Default for RoadConfig {
    fn default() -> Self {
        Self { lane_width: 3.5 }
    }
}

impl Default for CarConfig {
    fn default() -> Self {
        Self {
            length: 4.5,
            width: 1.8,
            lane_center_y: -1.75,
            start_x: 0.0,
            destination_x: 60.0,
            min_speed: 0.0,
            max_speed: 15.0,
            initial_speed_min: 5.0,
            initial_speed_max: 9.0,
            acceleration: 2.5,
            braking: 5.0,
        }
    }
}

impl Default for PedestrianConfig {
    fn default() -> Self {
        Self {
            radius: 0.3,
            crossing_x: 30.0,
            start_y: -5.0,
            goal_y: 5.0,
            min_speed: -2.0,
            max_speed: 2.5,
            acceleration: 1.0,
            deceleration: 1.0,
            start_delay_max: 1.5,
            along_min_speed: 0.0,
        }
    }
}

impl Default for Level0Config {
    fn default() -> Self {
        Self {
            type1: Type1Probabilities::default(),
            type2_speed_kmh: 5.0,
            type3_speed_kmh: 3.0,
            car_speed: 10.0,
        }
    }
}

impl Default for Type1Probabilities {
    fn default() -> Self {
        Self {
            cruise: 0.20,
            accelerate: 0.43,
            decelerate: 0.37,
        }
    }
}

impl Default for CarReward {
    fn default() -> Self {
        Self {
            progress: 0.1,
            step: -0.02,
            collision: -50.0,
            arrival: 5.0,
            speed_limit: 13.9,
            overspeed: -0.2,
        }
    }
}

impl Default for PedestrianReward {
    fn default() -> Self {
        Self {
            progress: 0.1,
            step: -0.01,
            collision: -10.0,
            arrival: 1.0,
        }
    }
}

fn check(
    ok: bool,
    field: impl Into<Cow<'static, str>>,
    reason: impl Into<String>,
) -> Result<(), ConfigError> {
    if ok {
        Ok(())
    } else {
        Err(ConfigError::Invalid {
            origin: String::new(),
            field: field.into(),
            reason: reason.into(),
        })
    }
}

fn positive(value: f32, field: impl Into<Cow<'static, str>>) -> Result<(), ConfigError> {
    check(
        value.is_finite() && value > 0.0,
        field,
        format!("must be a positive finite number, got {value}"),
    )
}

fn finite(value: f32, field: impl Into<Cow<'static, str>>) -> Result<(), ConfigError> {
    check(
        value.is_finite(),
        field,
        format!("must be finite, got {value}"),
    )
}

impl ScenarioConfig {
    /// Parses YAML (missing fields take the defaults) and validates.
    pub fn from_yaml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let cfg: ScenarioConfig =
            serde_yaml::from_str(text).map_err(|source| ConfigError::Parse {
                origin: origin.to_string(),
                source,
            })?;
        cfg.validate().map_err(|e| match e {
            ConfigError::Invalid { field, reason, .. } => ConfigError::Invalid {
                origin: format!(" ({origin})"),
                field,
                reason,
            },
            other => other,
        })?;
        Ok(cfg)
    }

    /// Reads, parses and validates a YAML scenario file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_yaml_str(&text, &path.display().to_string())
    }

    /// The configuration as YAML (every field, defaults included).
    pub fn to_yaml(&self) -> String {
        serde_yaml::to_string(self).expect("a ScenarioConfig always serialises")
    }

    /// Refuses values that make the scenario meaningless, naming the field.
    pub fn validate(&self) -> Result<(), ConfigError> {
        positive(self.dt, "dt")?;
        check(self.horizon > 0, "horizon", "must be at least 1 step")?;
        positive(self.road.lane_width, "road.lane_width")?;

        let c = &self.car;
        positive(c.length, "car.length")?;
        positive(c.width, "car.width")?;
        finite(c.lane_center_y, "car.lane_center_y")?;
        finite(c.start_x, "car.start_x")?;
        finite(c.destination_x, "car.destination_x")?;
        check(
            c.destination_x > c.start_x,
            "car.destination_x",
            format!(
                "must lie beyond car.start_x ({} <= {})",
                c.destination_x, c.start_x
            ),
        )?;
        finite(c.min_speed, "car.min_speed")?;
        check(
            c.min_speed >= 0.0,
            "car.min_speed",
            "must be >= 0 (the car does not reverse)",
        )?;
        finite(c.max_speed, "car.max_speed")?;
        check(
            c.max_speed > c.min_speed,
            "car.max_speed",
            "must exceed car.min_speed",
        )?;
        finite(c.initial_speed_min, "car.initial_speed_min")?;
        finite(c.initial_speed_max, "car.initial_speed_max")?;
        check(
            c.min_speed <= c.initial_speed_min
                && c.initial_speed_min <= c.initial_speed_max
                && c.initial_speed_max <= c.max_speed,
            "car.initial_speed_min",
            "initial speed range must satisfy min_speed <= initial_speed_min <= initial_speed_max <= max_speed",
        )?;
        positive(c.acceleration, "car.acceleration")?;
        positive(c.braking, "car.braking")?;

        let p = &self.pedestrian;
        positive(p.radius, "pedestrian.radius")?;
        finite(p.crossing_x, "pedestrian.crossing_x")?;
        check(
            p.crossing_x > c.start_x && p.crossing_x < c.destination_x,
            "pedestrian.crossing_x",
            "must lie between car.start_x and car.destination_x",
        )?;
        finite(p.start_y, "pedestrian.start_y")?;
        finite(p.goal_y, "pedestrian.goal_y")?;
        check(
            p.goal_y > p.start_y,
            "pedestrian.goal_y",
            "must exceed pedestrian.start_y",
        )?;
        finite(p.min_speed, "pedestrian.min_speed")?;
        check(p.min_speed <= 0.0, "pedestrian.min_speed", "must be <= 0")?;
        positive(p.max_speed, "pedestrian.max_speed")?;
        positive(p.acceleration, "pedestrian.acceleration")?;
        positive(p.deceleration, "pedestrian.deceleration")?;
        finite(p.start_delay_max, "pedestrian.start_delay_max")?;
        check(
            p.start_delay_max >= 0.0,
            "pedestrian.start_delay_max",
            "must be >= 0",
        )?;

        let t1 = &self.level0.type1;
        for (value, field) in [
            (t1.cruise, "level0.type1.cruise"),
            (t1.accelerate, "level0.type1.accelerate"),
            (t1.decelerate, "level0.type1.decelerate"),
        ] {
            check(
                value.is_finite() && (0.0..=1.0).contains(&value),
                field,
                format!("must be a probability in [0, 1], got {value}"),
            )?;
        }
        let sum = t1.cruise + t1.accelerate + t1.decelerate;
        check(
            (sum - 1.0).abs() <= 1e-4,
            "level0.type1",
            format!("probabilities must sum to 1, got {sum}"),
        )?;
        for (kmh, field) in [
            (self.level0.type2_speed_kmh, "level0.type2_speed_kmh"),
            (self.level0.type3_speed_kmh, "level0.type3_speed_kmh"),
        ] {
            positive(kmh, field)?;
            check(
                kmh / 3.6 <= p.max_speed,
                field,
                format!("exceeds pedestrian.max_speed ({} m/s)", p.max_speed),
            )?;
        }
        positive(self.level0.car_speed, "level0.car_speed")?;
        check(
            self.level0.car_speed <= c.max_speed,
            "level0.car_speed",
            format!("exceeds car.max_speed ({})", c.max_speed),
        )?;

        let r = &self.car_reward;
        for (value, field) in [
            (r.progress, "car_reward.progress"),
            (r.step, "car_reward.step"),
            (r.collision, "car_reward.collision"),
            (r.arrival, "car_reward.arrival"),
            (r.speed_limit, "car_reward.speed_limit"),
            (r.overspeed, "car_reward.overspeed"),
        ] {
            finite(value, field)?;
        }
        let r = &self.pedestrian_reward;
        for (value, field) in [
            (r.progress, "pedestrian_reward.progress"),
            (r.step, "pedestrian_reward.step"),
            (r.collision, "pedestrian_reward.collision"),
            (r.arrival, "pedestrian_reward.arrival"),
        ] {
            finite(value, field)?;
        }
        self.validate_scene()
    }
}

impl ScenarioConfig {
    /// The scene part: counts, each pedestrian's line, delay, radius and
    /// speed, no pedestrian starting inside the car or an occluder, and
    /// occluders beside the lane, ahead of the car's start.
    fn validate_scene(&self) -> Result<(), ConfigError> {
        let (c, p) = (&self.car, &self.pedestrian);
        check(
            self.pedestrians.len() <= MAX_PEDESTRIANS,
            "pedestrians",
            format!(
                "has {} entries; a scene holds at most {MAX_PEDESTRIANS}",
                self.pedestrians.len()
            ),
        )?;
        check(
            self.occluders.len() <= MAX_OCCLUDERS,
            "occluders",
            format!(
                "has {} entries; a scene holds at most {MAX_OCCLUDERS}",
                self.occluders.len()
            ),
        )?;
        finite(p.along_min_speed, "pedestrian.along_min_speed")?;
        check(
            (0.0..=p.max_speed).contains(&p.along_min_speed),
            "pedestrian.along_min_speed",
            "must be in [0, pedestrian.max_speed]",
        )?;
        let lane_lo = c.lane_center_y - 0.5 * c.width;
        let lane_hi = c.lane_center_y + 0.5 * c.width;
        let car_front = c.start_x + 0.5 * c.length;
        for (j, o) in self.occluders.iter().enumerate() {
            let f = |name: &str| format!("occluders[{j}].{name}");
            for (v, name) in [
                (o.x_min, "x_min"),
                (o.x_max, "x_max"),
                (o.y_min, "y_min"),
                (o.y_max, "y_max"),
            ] {
                finite(v, f(name))?;
            }
            check(o.x_max > o.x_min, f("x_max"), "must exceed x_min")?;
            check(o.y_max > o.y_min, f("y_max"), "must exceed y_min")?;
            check(
                o.y_max <= lane_lo || o.y_min >= lane_hi,
                f("y_min"),
                format!(
                    "box [{}, {}] overlaps the car's path y ∈ [{lane_lo}, {lane_hi}]; occluders stand beside the lane",
                    o.y_min, o.y_max
                ),
            )?;
            check(
                o.x_min >= car_front,
                f("x_min"),
                format!("must lie ahead of the car's front at the start (x >= {car_front})"),
            )?;
        }
        for (i, spec) in self.pedestrians.iter().enumerate() {
            self.validate_pedestrian(i, spec)?;
        }
        Ok(())
    }

    fn validate_pedestrian(&self, i: usize, s: &PedestrianSpec) -> Result<(), ConfigError> {
        let (c, p) = (&self.car, &self.pedestrian);
        let f = |name: &str| format!("pedestrians[{i}].{name}");
        let radius = s.radius.unwrap_or(p.radius);
        if let Some(r) = s.radius {
            positive(r, f("radius"))?;
        }
        if let Some(d) = s.start_delay {
            finite(d, f("start_delay"))?;
            check(d >= 0.0, f("start_delay"), format!("must be >= 0, got {d}"))?;
        }
        let (min_speed, start) = match s.motion {
            Motion::Crossing { x, from } => {
                finite(x, f("motion.crossing.x"))?;
                check(
                    x > c.start_x && x < c.destination_x,
                    f("motion.crossing.x"),
                    format!(
                        "{x} must lie between car.start_x and car.destination_x ({}, {})",
                        c.start_x, c.destination_x
                    ),
                )?;
                let y = match from {
                    Curb::Near => p.start_y,
                    Curb::Far => p.goal_y,
                };
                if let Some(o) = self
                    .occluders
                    .iter()
                    .position(|o| x >= o.x_min - radius && x <= o.x_max + radius)
                {
                    return Err(ConfigError::Invalid {
                        origin: String::new(),
                        field: f("motion.crossing.x").into(),
                        reason: format!(
                            "the crossing line x = {x} runs through occluders[{o}] (pedestrians walk round parked vehicles, not through them)"
                        ),
                    });
                }
                (p.min_speed, (x, y))
            }
            Motion::Along { x, y, .. } => {
                finite(x, f("motion.along.x"))?;
                finite(y, f("motion.along.y"))?;
                check(
                    y >= p.start_y && y <= p.goal_y,
                    f("motion.along.y"),
                    format!(
                        "{y} must lie between the curbs (pedestrian.start_y {}, goal_y {})",
                        p.start_y, p.goal_y
                    ),
                )?;
                if let Some(o) = self
                    .occluders
                    .iter()
                    .position(|o| y >= o.y_min - radius && y <= o.y_max + radius)
                {
                    return Err(ConfigError::Invalid {
                        origin: String::new(),
                        field: f("motion.along.y").into(),
                        reason: format!("the walking line y = {y} runs through occluders[{o}]"),
                    });
                }
                (p.along_min_speed, (x, y))
            }
        };
        if let Some(v) = s.initial_speed {
            finite(v, f("initial_speed"))?;
            check(
                v >= min_speed && v <= p.max_speed,
                f("initial_speed"),
                format!("{v} m/s is outside [{min_speed}, {}]", p.max_speed),
            )?;
        }
        let gap = crate::clearance_at(self, c.start_x, start.0, start.1, radius);
        check(
            gap > 0.0,
            f("motion"),
            format!(
                "starts at ({}, {}), inside the car at its start (clearance {gap} m)",
                start.0, start.1
            ),
        )?;
        Ok(())
    }
}
