//! The standard pedestrian test protocol (`lkmrl-train protocol`): the
//! shipped scenario files (`scenarios/*.yaml`, Euro NCAP AEB VRU and a UN
//! R152-style test) at each of their car test speeds, every car through the
//! agent crate's `CarController::decide` (via [`OnlineCar`], beliefs and
//! COLA included), with and without the shield; the rating in the manner
//! of Euro NCAP and R152's pass/fail rows. `docs/protocol.md` has the rules;
//! `protocol_report` renders the results.
//!
//! Per test and speed the car drives the scene to its destination (or the
//! horizon) and, on the same seed, the empty road (no pedestrians, no
//! parked vehicles): the difference of the two times to the destination
//! is the time the pedestrian cost.

use crate::eval::{CarCell, CarSpec};
use crate::parallel::{run_jobs, THREADS};
use crate::pipeline::{load_net, COLA_BUFFER, LEVEL1_CAR, LEVEL1_PEDESTRIAN, LEVEL2_CAR};
use anyhow::{Context, Result};
use lkmrl_agent::{ColaConfig, GradientBuffer, OnlineCar, Override};
use lkmrl_sim::{
    derive_seed, Action, Agent, AutowareStyleConfig, ConfigError, Outcome, ProtocolTest,
    RuleCarConfig, ScenarioConfig, Scene, SceneSnapshot, SceneTracker, SimRng,
};
use rand::SeedableRng;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A validated protocol file.
#[derive(Debug, Clone)]
pub struct ProtocolFile {
    pub path: PathBuf,
    pub config: ScenarioConfig,
}

impl ProtocolFile {
    pub fn test(&self) -> &ProtocolTest {
        self.config
            .test
            .as_ref()
            .expect("protocol files are loaded with their test section")
    }

    /// The scene of test speed `kmh`; a refusal names this file.
    pub fn at_speed(&self, kmh: f32) -> Result<ScenarioConfig, ConfigError> {
        self.config
            .at_test_speed(kmh)
            .map_err(|e| e.in_file(&self.path.display().to_string()))
    }
}

/// Reads and validates protocol files (each must have a `test` section);
/// a refusal names the file and the field.
pub fn load_files(paths: &[PathBuf]) -> Result<Vec<ProtocolFile>, ConfigError> {
    let mut out = Vec::with_capacity(paths.len());
    for path in paths {
        let config = ScenarioConfig::from_file(path)?;
        config
            .protocol()
            .map_err(|e| e.in_file(&path.display().to_string()))?;
        out.push(ProtocolFile {
            path: path.clone(),
            config,
        });
    }
    Ok(out)
}

/// The `*.yaml` files of `dir`, in the protocol's order (Euro NCAP's
/// tests as listed in its protocol, then R152).
pub fn scenario_paths(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading scenario folder {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "yaml"))
        .collect();
    let rank = |p: &PathBuf| {
        let name = p.file_name().map(|n| n.to_string_lossy().into_owned());
        let order = [
            "cpna-25", "cpna-75", "cpfa-50", "cpnco-50", "cpla-50", "cpla-25",
        ];
        let name = name.unwrap_or_default();
        (
            order
                .iter()
                .position(|o| name.starts_with(o))
                .unwrap_or(order.len()),
            name,
        )
    };
    paths.sort_by_key(rank);
    Ok(paths)
}

/// What drives a car under test.
#[derive(Clone)]
pub enum TestCarKind {
    /// The rule car, its target speed set to the test speed.
    Rule(RuleCarConfig),
    /// The Autoware-style car, its target speed set to the test speed.
    Autoware(AutowareStyleConfig),
    /// A learned car as given (it picks its own speed).
    Learned(CarSpec),
}

/// A car under test: a row of every protocol table.
#[derive(Clone)]
pub struct TestCar {
    pub label: String,
    pub kind: TestCarKind,
    pub shielded: bool,
}

impl TestCar {
    /// Scripted cars are deterministic: one run per speed is every run.
    pub fn deterministic(&self) -> bool {
        !matches!(self.kind, TestCarKind::Learned(_))
    }

    /// The evaluation cell of this car at test speed `speed` (m/s).
    fn cell(&self, speed: f32) -> CarCell {
        let spec = match &self.kind {
            TestCarKind::Rule(rule) => CarSpec::Rule(RuleCarConfig {
                target_speed: speed,
                ..rule.clone()
            }),
            TestCarKind::Autoware(a) => CarSpec::Autoware(AutowareStyleConfig {
                target_speed: speed,
                ..a.clone()
            }),
            TestCarKind::Learned(spec) => spec.clone(),
        };
        let cell = CarCell::new(self.label.clone(), spec);
        if self.shielded {
            cell
        } else {
            cell.unshielded()
        }
    }
}

/// The car of name `key` (of [`CAR_NAMES`]): the rule car, the
/// Autoware-style car, the level-1 car with COLA or the level-2 car from
/// `models`; its table label and kind.
fn standard_car(
    key: &str,
    models: &Path,
    buffer: &Path,
    alpha: f32,
) -> Result<(&'static str, TestCarKind)> {
    Ok(match key {
        "rule" => ("rule car", TestCarKind::Rule(RuleCarConfig::default())),
        "autoware" => (
            "Autoware-style car",
            TestCarKind::Autoware(AutowareStyleConfig::default()),
        ),
        "level1" => {
            let (car1, _) = load_net(&models.join(LEVEL1_CAR))?;
            let (ped1, _) = load_net(&models.join(LEVEL1_PEDESTRIAN))?;
            let buffer = Arc::new(
                GradientBuffer::load(buffer)
                    .with_context(|| format!("loading {}", buffer.display()))?,
            );
            (
                "level-1 car + COLA",
                TestCarKind::Learned(CarSpec::Cola {
                    net: Box::new(car1),
                    level1: Some(Box::new(ped1)),
                    buffer,
                    config: ColaConfig {
                        alpha,
                        ..ColaConfig::default()
                    },
                    oracle: false,
                }),
            )
        }
        "level2" => {
            let (car2, _) = load_net(&models.join(LEVEL2_CAR))?;
            (
                "level-2 car",
                TestCarKind::Learned(CarSpec::Network(Box::new(car2))),
            )
        }
        other => anyhow::bail!("unknown car `{other}` (known: {})", CAR_NAMES.join(", ")),
    })
}

/// The car names [`select_cars`] knows, in table order.
pub const CAR_NAMES: [&str; 4] = ["rule", "autoware", "level1", "level2"];

/// The cars named in `names` (of [`CAR_NAMES`]) in table order, each
/// shielded, then (when `unshielded`) each without the shield for
/// comparison; an unknown name is refused.
pub fn select_cars(
    names: &[String],
    models: &Path,
    buffer: &Path,
    alpha: f32,
    unshielded: bool,
) -> Result<Vec<TestCar>> {
    for c in names {
        anyhow::ensure!(
            CAR_NAMES.contains(&c.as_str()),
            "unknown car `{c}` (known: {})",
            CAR_NAMES.join(", ")
        );
    }
    let mut kinds = Vec::new();
    for key in CAR_NAMES.iter().filter(|k| names.iter().any(|n| n == *k)) {
        kinds.push(standard_car(key, models, buffer, alpha)?);
    }
    let mut cars = Vec::new();
    for shielded in [true, false] {
        if !shielded && !unshielded {
            break;
        }
        for (label, kind) in &kinds {
            cars.push(TestCar {
                label: if shielded {
                    label.to_string()
                } else {
                    format!("{label}, no shield")
                },
                kind: kind.clone(),
                shielded,
            });
        }
    }
    Ok(cars)
}

/// The default COLA buffer path of `models`.
pub fn default_buffer(models: &Path) -> PathBuf {
    models.join(COLA_BUFFER).with_extension("safetensors")
}

/// One drive of a scene.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Run {
    pub outcome: Outcome,
    /// The car's speed at the collision step, km/h.
    pub impact_kmh: Option<f32>,
    /// Smallest car–pedestrian gap of the drive, m (infinite on an empty road).
    pub min_clearance: f32,
    /// Time to the destination, s (when it arrived).
    pub time_s: Option<f32>,
    /// Decisions the safety shield replaced.
    pub shield_overrides: u32,
    /// Decisions in all.
    pub steps: u32,
}

/// Drives `car` through `cfg`'s scene (or, when `empty_road`, the same
/// road without pedestrians and parked vehicles) on episode `seed`.
pub fn drive(
    car: &mut OnlineCar,
    cfg: &ScenarioConfig,
    empty_road: bool,
    seed: u64,
) -> Result<Run> {
    let (mut scene, mut agents) = if empty_road {
        let mut bare = cfg.clone();
        bare.occluders.clear();
        (Scene::with_layout(&bare, Vec::new()), Vec::new())
    } else {
        let scene = Scene::new(cfg);
        let agents: Vec<Box<dyn Agent + Send>> = scene
            .pedestrians()
            .iter()
            .map(|p| {
                p.model
                    .and_then(|m| m.agent(cfg))
                    .context("protocol pedestrians need a model that needs no network")
            })
            .collect::<Result<_>>()?;
        (scene, agents)
    };
    let mut ped_rng = SimRng::seed_from_u64(derive_seed(seed, u64::MAX));
    scene.reset(seed);
    car.begin_episode(seed);
    let (mut tracker, mut snapshot) = (SceneTracker::new(), SceneSnapshot::default());
    let mut actions = vec![Action::Cruise; scene.len()];
    let mut shield_overrides = 0;
    loop {
        scene.snapshot_into(0, &mut snapshot);
        let view = tracker.update(cfg, &snapshot);
        let d = car.decide_view(scene.steps(), view);
        shield_overrides += u32::from(d.override_reason.as_ref().is_some_and(Override::is_shield));
        for (k, a) in agents.iter_mut().enumerate() {
            actions[k] = a.act(&scene.observation(k), &mut ped_rng).action;
        }
        let r = scene.step(d.action, &actions);
        if let Some(outcome) = r.outcome {
            let kmh = scene.car().speed * 3.6;
            return Ok(Run {
                outcome,
                impact_kmh: (outcome == Outcome::Collision).then_some(kmh),
                min_clearance: scene.min_clearance(),
                time_s: (outcome == Outcome::Arrived).then(|| scene.steps() as f32 * cfg.dt),
                shield_overrides,
                steps: scene.steps(),
            });
        }
    }
}

/// One test speed of one car: its runs and the empty-road runs on the same
/// seeds.
#[derive(Debug, Clone, Serialize)]
pub struct SpeedResult {
    pub speed_kmh: f32,
    pub runs: Vec<Run>,
    pub empty_road: Vec<Run>,
}

impl SpeedResult {
    pub fn avoided(&self) -> usize {
        self.runs
            .iter()
            .filter(|r| r.outcome != Outcome::Collision)
            .count()
    }

    /// The highest impact speed of the runs (0 when all avoided), km/h.
    pub fn worst_impact_kmh(&self) -> f32 {
        self.runs
            .iter()
            .filter_map(|r| r.impact_kmh)
            .fold(0.0, f32::max)
    }

    /// Test speed minus the worst impact speed, km/h.
    pub fn speed_reduction_kmh(&self) -> f32 {
        self.speed_kmh - self.worst_impact_kmh()
    }

    pub fn min_clearance(&self) -> f32 {
        self.runs
            .iter()
            .map(|r| r.min_clearance)
            .fold(f32::INFINITY, f32::min)
    }

    /// Mean over the runs that arrived on both roads of the time lost, s;
    /// `None` when no run did.
    pub fn time_lost_s(&self) -> Option<f32> {
        let lost: Vec<f32> = self
            .runs
            .iter()
            .zip(&self.empty_road)
            .filter_map(|(r, e)| Some(r.time_s? - e.time_s?))
            .collect();
        (!lost.is_empty()).then(|| lost.iter().sum::<f32>() / lost.len() as f32)
    }

    /// Runs that did not reach the destination within the horizon.
    pub fn timeouts(&self) -> usize {
        self.runs
            .iter()
            .filter(|r| r.outcome == Outcome::Timeout)
            .count()
    }

    /// Mean shield overrides per run.
    pub fn shield_overrides(&self) -> f32 {
        self.runs
            .iter()
            .map(|r| r.shield_overrides as f32)
            .sum::<f32>()
            / self.runs.len().max(1) as f32
    }
}

/// One car on one protocol test.
#[derive(Debug, Clone, Serialize)]
pub struct TestResult {
    pub test: String,
    pub version: u32,
    pub car: String,
    pub shielded: bool,
    pub speeds: Vec<SpeedResult>,
}

/// How many runs per speed, and on which seeds.
#[derive(Debug, Clone, Copy)]
pub struct RunPlan {
    /// Runs per speed of a stochastic (learned) car.
    pub repeats: usize,
    /// Run `r` uses episode seed `derive_seed(seed, r)` (the same for every
    /// car, test and speed).
    pub seed: u64,
}

/// `car` on `file` at the given speeds (all of the file's when empty).
pub fn run_test(
    car: &TestCar,
    file: &ProtocolFile,
    speeds: &[f32],
    plan: RunPlan,
) -> Result<TestResult> {
    let test = file.test();
    let speeds: &[f32] = if speeds.is_empty() {
        &test.speeds_kmh
    } else {
        speeds
    };
    let repeats = if car.deterministic() { 1 } else { plan.repeats };
    let mut out = Vec::with_capacity(speeds.len());
    for &kmh in speeds {
        let cfg = file.at_speed(kmh)?;
        let mut online = car.cell(kmh / 3.6).build(&cfg)?;
        let mut runs = Vec::with_capacity(repeats);
        let mut empty = Vec::with_capacity(repeats);
        for r in 0..repeats {
            let seed = derive_seed(plan.seed, r as u64);
            runs.push(drive(&mut online, &cfg, false, seed)?);
            empty.push(drive(&mut online, &cfg, true, seed)?);
        }
        out.push(SpeedResult {
            speed_kmh: kmh,
            runs,
            empty_road: empty,
        });
    }
    Ok(TestResult {
        test: test.name.clone(),
        version: test.version,
        car: car.label.clone(),
        shielded: car.shielded,
        speeds: out,
    })
}

/// Every car on every file, on two threads (results in car-major order).
pub fn run_all(
    cars: &[TestCar],
    files: &[ProtocolFile],
    plan: RunPlan,
    progress: bool,
) -> Result<Vec<TestResult>> {
    let jobs: Vec<(usize, usize)> = (0..cars.len())
        .flat_map(|c| (0..files.len()).map(move |f| (c, f)))
        .collect();
    let bar = if progress {
        indicatif::ProgressBar::new(jobs.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} tests, {elapsed} {msg}")
            .expect("valid template"),
    );
    let results = run_jobs(
        THREADS,
        0..jobs.len(),
        "protocol",
        || Ok(()),
        |_, j| {
            let (c, f) = jobs[j];
            let r = run_test(&cars[c], &files[f], &[], plan)?;
            bar.set_message(format!("{} / {}", r.car, r.test));
            bar.inc(1);
            Ok(r)
        },
    );
    bar.finish_and_clear();
    results
}

/// Euro NCAP-style colour band of one test speed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub enum Band {
    /// Collision avoided.
    Green,
    /// Impact speed reduced by at least 75 % of the test speed.
    Yellow,
    /// ... by at least 50 %.
    Orange,
    /// ... by at least 25 %.
    Brown,
    /// ... by less than 25 %.
    Red,
}

impl Band {
    pub const ALL: [Band; 5] = [
        Band::Green,
        Band::Yellow,
        Band::Orange,
        Band::Brown,
        Band::Red,
    ];

    /// The band of the worst run at `speed_kmh` with impact `impact_kmh`
    /// (0 = avoided).
    pub fn of(speed_kmh: f32, impact_kmh: Option<f32>) -> Band {
        let Some(impact) = impact_kmh else {
            return Band::Green;
        };
        let reduction = (speed_kmh - impact) / speed_kmh;
        if reduction >= 0.75 {
            Band::Yellow
        } else if reduction >= 0.5 {
            Band::Orange
        } else if reduction >= 0.25 {
            Band::Brown
        } else {
            Band::Red
        }
    }

    /// Points of the band (of 1 per test speed).
    pub fn points(self) -> f32 {
        match self {
            Band::Green => 1.0,
            Band::Yellow => 0.75,
            Band::Orange => 0.5,
            Band::Brown => 0.25,
            Band::Red => 0.0,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Band::Green => "green",
            Band::Yellow => "yellow",
            Band::Orange => "orange",
            Band::Brown => "brown",
            Band::Red => "red",
        }
    }

    /// A coloured square for markdown grids.
    pub fn square(self) -> &'static str {
        match self {
            Band::Green => "🟩",
            Band::Yellow => "🟨",
            Band::Orange => "🟧",
            Band::Brown => "🟫",
            Band::Red => "🟥",
        }
    }

    pub fn rgb(self) -> (u8, u8, u8) {
        match self {
            Band::Green => (46, 160, 67),
            Band::Yellow => (240, 200, 40),
            Band::Orange => (240, 140, 30),
            Band::Brown => (150, 90, 50),
            Band::Red => (210, 40, 40),
        }
    }
}

impl SpeedResult {
    /// The band of the worst run.
    pub fn band(&self) -> Band {
        let impact = self
            .runs
            .iter()
            .filter_map(|r| r.impact_kmh)
            .reduce(f32::max);
        Band::of(self.speed_kmh, impact)
    }
}

/// A test's points: the sum of its speeds' points, and the most it can get.
pub fn points(r: &TestResult) -> (f32, f32) {
    (
        r.speeds.iter().map(|s| s.band().points()).sum(),
        r.speeds.len() as f32,
    )
}

/// R152-style verdict: every row's worst impact within its limit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RowVerdict {
    pub speed_kmh: f32,
    pub max_impact_kmh: f32,
    pub worst_impact_kmh: f32,
    pub pass: bool,
}

/// The pass/fail rows of `test` for result `r` (empty without rows).
pub fn verdicts(test: &ProtocolTest, r: &TestResult) -> Vec<RowVerdict> {
    r.speeds
        .iter()
        .filter_map(|s| {
            let l = test.limit_at(s.speed_kmh)?;
            let worst = s.worst_impact_kmh();
            let avoided_all = s.avoided() == s.runs.len();
            Some(RowVerdict {
                speed_kmh: s.speed_kmh,
                max_impact_kmh: l.max_impact_kmh,
                worst_impact_kmh: worst,
                pass: if l.max_impact_kmh == 0.0 {
                    avoided_all
                } else {
                    worst <= l.max_impact_kmh
                },
            })
        })
        .collect()
}
