//! Street scenes with several pedestrians and parked vans
//! (`lkmrl-train scenes`, `docs/results/scenes.md`): every car, shielded,
//! on random streets of 1, 2, 4 and 8 pedestrians, without and with
//! occluders, through the agent crate's decision core — the same
//! `OnlineCar` (per-track beliefs, COLA on the most critical pedestrian,
//! combination rule, shield) the nodes run.
//!
//! Protocol, as for the single-pedestrian experiments (`experiments.rs`):
//! the combination rule of the learned cars is chosen on the
//! **validation** episode seeds; the **test** seeds are played once, for
//! the reported grid. Episode `e` of a street family is a street drawn by
//! [`StreetSpec::draw`] from the episode's seed plus the episode itself
//! (initial speed, start delays, every random draw of the pedestrians):
//! every car plays the same streets and episodes (common random numbers),
//! so cars are compared paired, per episode ([`paired`] refuses records of
//! different streets).
//!
//! Comfort is counted on the actions applied (after the shield): a
//! *hard-braking event* is a BRAKE step that follows a step that was not
//! BRAKE (or starts the episode) with the car faster than
//! [`HARD_BRAKE_MIN_SPEED`]; a *throttle→brake flip* is an ACCELERATE step
//! directly followed by a BRAKE step.

pub mod report;

use crate::eval::{CarCell, CarSpec};
use crate::parallel::{run_jobs, THREADS};
use crate::pipeline::{
    load_net, COLA_BUFFER, COLA_BUFFER_LEVEL2, LEVEL1_CAR, LEVEL1_PEDESTRIAN, LEVEL2_CAR,
};
use anyhow::{Context, Result};
use lkmrl_agent::{ColaConfig, Combination, GradientBuffer, OnlineCar};
use lkmrl_sim::street::StreetSpec;
use lkmrl_sim::{
    derive_seed, Action, Agent, AutowareStyleConfig, Outcome, PedestrianModel, PedestrianType,
    PhantomBounds, RuleCarConfig, ScenarioConfig, Scene, SceneSnapshot, SceneTracker, SimRng,
};
use lkmrl_stats::{paired_difference, wilson95, Summary};
use rand::SeedableRng;
use serde::Serialize;
use std::hash::{Hash, Hasher};
use std::path::PathBuf;
use std::sync::Arc;

/// Pedestrian counts of the grid.
pub const PEDESTRIAN_COUNTS: [usize; 4] = [1, 2, 4, 8];
/// Parked vans of an occluded street.
pub const VANS: usize = 2;
/// Slowest speed at which the start of a BRAKE counts as hard braking, m/s.
pub const HARD_BRAKE_MIN_SPEED: f32 = 2.0;

/// The pedestrians' models: the paper's level-0 mixture, one type drawn
/// uniformly per pedestrian (the hidden pedestrian of an occluded street
/// is a walker at the phantom speed instead).
pub fn mixture() -> Vec<Option<PedestrianModel>> {
    PedestrianType::ALL
        .into_iter()
        .map(|t| Some(PedestrianModel::Level0(t)))
        .collect()
}

/// One street family of the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct Street {
    pub pedestrians: usize,
    /// [`VANS`] parked vans and a pedestrian hidden behind a near-side one
    /// who steps out at the phantom speed (8 km/h), when a van is on the
    /// near side.
    pub occluded: bool,
}

impl Street {
    /// The grid: every count without, then with occluders.
    pub fn grid(counts: &[usize]) -> Vec<Street> {
        [false, true]
            .into_iter()
            .flat_map(|occluded| {
                counts.iter().map(move |&pedestrians| Street {
                    pedestrians,
                    occluded,
                })
            })
            .collect()
    }

    /// What [`StreetSpec::draw`] draws for this family.
    pub fn spec(&self) -> StreetSpec {
        StreetSpec {
            pedestrians: self.pedestrians,
            occluders: if self.occluded { VANS } else { 0 },
            hidden: self.occluded,
            hidden_speed_kmh: PhantomBounds::DEFAULT_SPEED_KMH,
            models: mixture(),
            ..StreetSpec::default()
        }
    }

    pub fn label(&self) -> String {
        let who = match self.pedestrians {
            1 => "1 pedestrian".to_string(),
            n => format!("{n} pedestrians"),
        };
        if self.occluded {
            format!("{who}, {VANS} vans + hidden")
        } else {
            format!("{who}, no occluders")
        }
    }

    /// Seed of episode `e` of this family in a run seeded `seed`.
    pub fn episode_seed(&self, seed: u64, e: u64) -> u64 {
        let family = (self.pedestrians as u64) << 1 | u64::from(self.occluded);
        derive_seed(derive_seed(seed, family), e)
    }
}

/// A fingerprint of a street's layout (its pedestrians and occluders): two
/// records with equal fingerprints were played on the same street.
pub fn street_fingerprint(cfg: &ScenarioConfig) -> u64 {
    // Debug formatting prints every float exactly (shortest round trip).
    let text = format!("{:?}{:?}", cfg.pedestrians, cfg.occluders);
    let mut h = std::hash::DefaultHasher::new();
    text.hash(&mut h);
    h.finish()
}

/// A collision's pedestrian, to tell why it happened.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CollisionNote {
    pub model: String,
    pub crossing: bool,
    /// Steps it had been in view before the hit (0: hit while hidden).
    pub seen_steps: u32,
    /// Its speed along its line at the hit, m/s.
    pub speed: f32,
}

/// One episode's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneRecord {
    /// Episode index in its cell.
    pub episode: u64,
    /// [`street_fingerprint`] of the street played.
    pub street: u64,
    pub outcome: Outcome,
    pub steps: u32,
    pub ret: f32,
    /// Steps whose applied action is not the policy's proposal (shield or
    /// input gate).
    pub overrides: u32,
    /// Of those, for a pedestrian seen outside the assumed bounds.
    pub violations: u32,
    pub hard_brakes: u32,
    pub flips: u32,
    pub min_clearance: f32,
    /// The street has a pedestrian hidden behind a van at the start.
    pub hidden: bool,
    /// A pedestrian hidden at the start came into view moving at more than
    /// half the phantom speed.
    pub stepped_out: bool,
    pub collision: Option<CollisionNote>,
}

impl SceneRecord {
    pub fn collided(&self) -> bool {
        self.outcome == Outcome::Collision
    }

    /// Seconds to the destination, when arrived.
    pub fn arrival_s(&self, dt: f32) -> Option<f64> {
        (self.outcome == Outcome::Arrived).then(|| f64::from(self.steps) * f64::from(dt))
    }
}

/// What one thread reuses across episodes.
struct Scratch {
    tracker: SceneTracker,
    snapshot: SceneSnapshot,
    actions: Vec<Action>,
}

impl Scratch {
    fn new() -> Self {
        Self {
            tracker: SceneTracker::new(),
            snapshot: SceneSnapshot::default(),
            actions: Vec::with_capacity(lkmrl_sim::MAX_PEDESTRIANS),
        }
    }
}

/// Plays episode `e` of `street` with `car` (built on `base`).
fn play(
    car: &mut OnlineCar,
    base: &ScenarioConfig,
    street: Street,
    seed: u64,
    e: u64,
    scratch: &mut Scratch,
) -> Result<SceneRecord> {
    let episode_seed = street.episode_seed(seed, e);
    let cfg = street.spec().draw(base, episode_seed);
    let mut scene = Scene::new(&cfg);
    let mut peds: Vec<Box<dyn Agent + Send>> = scene
        .pedestrians()
        .iter()
        .map(|p| {
            p.model
                .and_then(|m| m.agent(&cfg))
                .context("every street pedestrian has a level-0 or walker model")
        })
        .collect::<Result<_>>()?;
    let mut ped_rng = SimRng::seed_from_u64(derive_seed(episode_seed, 2));
    scene.reset(derive_seed(episode_seed, 1));
    car.begin_episode(episode_seed);
    peds.iter_mut().for_each(|p| p.reset());
    scratch.tracker.reset();
    scratch.actions.clear();
    scratch.actions.resize(scene.len(), Action::Cruise);
    let hidden_at_start: Vec<bool> = (0..scene.len()).map(|k| !scene.visible(k)).collect();
    let mut seen_steps = vec![0u32; scene.len()];
    let phantom = PhantomBounds::default().speed;
    let mut rec = SceneRecord {
        episode: e,
        street: street_fingerprint(&cfg),
        outcome: Outcome::Timeout,
        steps: 0,
        ret: 0.0,
        overrides: 0,
        violations: 0,
        hard_brakes: 0,
        flips: 0,
        min_clearance: f32::INFINITY,
        hidden: hidden_at_start.iter().any(|h| *h),
        stepped_out: false,
        collision: None,
    };
    let mut previous: Option<Action> = None;
    let outcome = loop {
        scene.snapshot_into(0, &mut scratch.snapshot);
        let view = scratch.tracker.update(base, &scratch.snapshot);
        let d = car.decide_view(scene.steps(), view);
        if let Some(reason) = d.override_reason {
            rec.overrides += 1;
            rec.violations += u32::from(reason.is_assumption_violation());
        }
        let braking = d.action == Action::Decelerate;
        if braking
            && previous != Some(Action::Decelerate)
            && scene.car().speed > HARD_BRAKE_MIN_SPEED
        {
            rec.hard_brakes += 1;
        }
        if braking && previous == Some(Action::Accelerate) {
            rec.flips += 1;
        }
        previous = Some(d.action);
        for (k, p) in peds.iter_mut().enumerate() {
            scratch.actions[k] = p.act(&scene.observation(k), &mut ped_rng).action;
        }
        let r = scene.step(d.action, &scratch.actions);
        for (k, seen) in seen_steps.iter_mut().enumerate() {
            if scene.visible(k) {
                *seen += 1;
                rec.stepped_out |=
                    hidden_at_start[k] && scene.pedestrian_state(k).speed > 0.5 * phantom;
            }
        }
        if let Some(o) = r.outcome {
            break o;
        }
    };
    if outcome == Outcome::Collision {
        let hit = (0..scene.len())
            .find(|&k| scene.clearance_of(k) <= 0.0)
            .unwrap_or(0);
        let p = &scene.pedestrians()[hit];
        rec.collision = Some(CollisionNote {
            model: p.model.map_or("?".into(), |m| m.name().into_owned()),
            crossing: p.motion.is_crossing(),
            seen_steps: seen_steps[hit],
            speed: scene.pedestrian_state(hit).speed,
        });
    }
    rec.outcome = outcome;
    rec.steps = scene.steps();
    rec.ret = scene.car_return();
    rec.min_clearance = scene.min_clearance();
    Ok(rec)
}

/// Episode `e` of `street` alone, with a freshly built car: the same
/// record as the cell's episode `e` (episodes depend only on their seed).
pub fn run_episode(
    car: &CarCell,
    base: &ScenarioConfig,
    street: Street,
    seed: u64,
    e: u64,
) -> Result<SceneRecord> {
    play(
        &mut car.build(base)?,
        base,
        street,
        seed,
        e,
        &mut Scratch::new(),
    )
}

/// Episodes `0..episodes` of `street` with `car`, on two threads (the
/// records do not depend on the split); `tick` is called after each.
pub fn run_street(
    car: &CarCell,
    base: &ScenarioConfig,
    street: Street,
    episodes: usize,
    seed: u64,
    tick: &(dyn Fn() + Sync),
) -> Result<Vec<SceneRecord>> {
    run_jobs(
        THREADS,
        0..episodes,
        "scene evaluation",
        || Ok((car.build(base)?, Scratch::new())),
        |(online, scratch), e| {
            let record = play(online, base, street, seed, e as u64, scratch)?;
            tick();
            Ok(record)
        },
    )
}

/// A mean with the half-width of its 95 % interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Mean {
    pub mean: f64,
    pub half: f64,
}

impl From<Summary> for Mean {
    fn from(s: Summary) -> Self {
        Self {
            mean: s.mean,
            half: s.half_width,
        }
    }
}

impl Mean {
    fn of(values: &[f64]) -> Self {
        Summary::of(values.iter().copied()).into()
    }

    /// The 95 % interval lies wholly above 0 (false when undefined).
    pub fn above_zero(&self) -> bool {
        self.mean - self.half > 0.0
    }

    /// The 95 % interval lies wholly below 0 (false when undefined).
    pub fn below_zero(&self) -> bool {
        self.mean + self.half < 0.0
    }
}

/// The figures of one cell (a car on a street family).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SceneStats {
    pub car: String,
    pub street: Street,
    pub episodes: usize,
    pub collisions: usize,
    pub collision_ci: (f64, f64),
    pub ret: Mean,
    pub arrived: usize,
    pub arrival_ci: (f64, f64),
    /// Over the arrived episodes, s.
    pub time_to_destination: Mean,
    /// Per episode.
    pub overrides: Mean,
    /// Overridden share of all decisions.
    pub override_rate: f64,
    pub hard_brakes: Mean,
    pub flips: Mean,
    pub violations: u64,
    pub min_clearance: f64,
    /// Streets with a pedestrian hidden at the start.
    pub hidden: usize,
    /// Episodes in which a hidden pedestrian stepped out.
    pub stepped_out: usize,
}

fn column(recs: &[SceneRecord], f: impl Fn(&SceneRecord) -> f64) -> Vec<f64> {
    recs.iter().map(f).collect()
}

/// The figures of `recs`, every one computed from the records.
pub fn scene_stats(car: &str, street: Street, recs: &[SceneRecord], dt: f32) -> SceneStats {
    let collisions = recs.iter().filter(|r| r.collided()).count();
    let times: Vec<f64> = recs.iter().filter_map(|r| r.arrival_s(dt)).collect();
    let steps: u64 = recs.iter().map(|r| u64::from(r.steps)).sum();
    let overrides: u64 = recs.iter().map(|r| u64::from(r.overrides)).sum();
    SceneStats {
        car: car.into(),
        street,
        episodes: recs.len(),
        collisions,
        collision_ci: wilson95(collisions as u64, recs.len() as u64),
        ret: Mean::of(&column(recs, |r| f64::from(r.ret))),
        arrived: times.len(),
        arrival_ci: wilson95(times.len() as u64, recs.len() as u64),
        time_to_destination: Mean::of(&times),
        overrides: Mean::of(&column(recs, |r| f64::from(r.overrides))),
        override_rate: overrides as f64 / steps.max(1) as f64,
        hard_brakes: Mean::of(&column(recs, |r| f64::from(r.hard_brakes))),
        flips: Mean::of(&column(recs, |r| f64::from(r.flips))),
        violations: recs.iter().map(|r| u64::from(r.violations)).sum(),
        min_clearance: recs
            .iter()
            .map(|r| f64::from(r.min_clearance))
            .fold(f64::INFINITY, f64::min),
        hidden: recs.iter().filter(|r| r.hidden).count(),
        stepped_out: recs.iter().filter(|r| r.stepped_out).count(),
    }
}

/// `a − b` over the same episodes of the same streets, each with its 95 %
/// interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ScenePaired {
    pub episodes: usize,
    pub ret: Mean,
    /// Over the episodes both cars arrived in, s.
    pub time_to_destination: Mean,
    pub both_arrived: usize,
    /// Arrived (1) or not (0).
    pub arrival: Mean,
    pub hard_brakes: Mean,
    pub flips: Mean,
    pub overrides: Mean,
    /// Collided (1) or not (0).
    pub collisions: Mean,
}

/// Why two cells cannot be compared paired.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PairError {
    #[error("paired cells of different lengths: {a} and {b} episodes")]
    Length { a: usize, b: usize },
    #[error("episode {episode} was played on different streets (or is a different episode)")]
    Street { episode: u64 },
}

/// `a − b`, paired per episode; refused unless both played the same
/// episodes on the same streets.
pub fn paired(a: &[SceneRecord], b: &[SceneRecord], dt: f32) -> Result<ScenePaired, PairError> {
    if a.len() != b.len() {
        return Err(PairError::Length {
            a: a.len(),
            b: b.len(),
        });
    }
    if let Some((x, _)) = a
        .iter()
        .zip(b)
        .find(|(x, y)| x.street != y.street || x.episode != y.episode)
    {
        return Err(PairError::Street { episode: x.episode });
    }
    // Equal lengths are checked above: the paired statistic cannot fail.
    let pair = |x: &[f64], y: &[f64]| -> Mean {
        paired_difference(x, y).map(Mean::from).unwrap_or(Mean {
            mean: f64::NAN,
            half: f64::NAN,
        })
    };
    let diff = |f: &dyn Fn(&SceneRecord) -> f64| pair(&column(a, f), &column(b, f));
    let (ta, tb): (Vec<f64>, Vec<f64>) = a
        .iter()
        .zip(b)
        .filter_map(|(x, y)| Some((x.arrival_s(dt)?, y.arrival_s(dt)?)))
        .unzip();
    let flag = |v: bool| f64::from(u8::from(v));
    Ok(ScenePaired {
        episodes: a.len(),
        ret: diff(&|r| f64::from(r.ret)),
        time_to_destination: pair(&ta, &tb),
        both_arrived: ta.len(),
        arrival: diff(&|r| flag(r.outcome == Outcome::Arrived)),
        hard_brakes: diff(&|r| f64::from(r.hard_brakes)),
        flips: diff(&|r| f64::from(r.flips)),
        overrides: diff(&|r| f64::from(r.overrides)),
        collisions: diff(&|r| flag(r.collided())),
    })
}

// ------------------------------------------------------------ the experiment

/// The cars of the grid.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Driver {
    Rule,
    /// The Autoware-style crosswalk car (its validated defaults,
    /// `docs/protocol.md`).
    Autoware,
    /// The paper's level-0 car (10 m/s, blind; the shield does the rest).
    Level0,
    /// The shipped level-1 car with COLA (its buffer, inferred per-track
    /// beliefs).
    Level1Cola,
    /// The level-2 car with COLA and its own buffer.
    Level2Cola,
}

impl Driver {
    pub fn label(self) -> &'static str {
        match self {
            Driver::Rule => "rule car",
            Driver::Autoware => "Autoware-style car",
            Driver::Level0 => "level-0 car",
            Driver::Level1Cola => "level-1 car + COLA",
            Driver::Level2Cola => "level-2 car + COLA",
        }
    }

    pub fn learned(self) -> bool {
        matches!(self, Driver::Level1Cola | Driver::Level2Cola)
    }
}

/// Settings of `lkmrl-train scenes`.
#[derive(Debug, Clone, Serialize)]
pub struct ScenesOptions {
    /// Folder of the shipped models and buffers.
    pub models: PathBuf,
    /// Episodes per test cell.
    pub episodes: usize,
    /// Episodes per validation cell (the combination choice).
    pub validation_episodes: usize,
    pub test_seed: u64,
    pub validation_seed: u64,
    pub counts: Vec<usize>,
    /// COLA's α of the level-1 and the level-2 car (validated in mode 1
    /// and mode 2, `docs/results/README.md`).
    pub alpha_level1: f32,
    pub alpha_level2: f32,
    /// Also the level-0 car.
    pub level0: bool,
    /// The rule car's settings (its validated defaults).
    pub rule: RuleCarConfig,
    pub progress: bool,
    /// The command line, for the report.
    pub command: String,
}

/// The cars, built once.
pub struct Cars {
    cells: Vec<(Driver, CarCell)>,
}

impl Cars {
    /// The grid's cars from `o.models` (learned cars with `combination`).
    pub fn load(o: &ScenesOptions) -> Result<Self> {
        let (car1, _) = load_net(&o.models.join(LEVEL1_CAR))?;
        let (car2, _) = load_net(&o.models.join(LEVEL2_CAR))?;
        let (ped1, _) = load_net(&o.models.join(LEVEL1_PEDESTRIAN))?;
        let buffer = |name: &str| -> Result<Arc<GradientBuffer>> {
            let path = o.models.join(name).with_extension("safetensors");
            Ok(Arc::new(GradientBuffer::load(&path).with_context(
                || format!("loading COLA buffer {}", path.display()),
            )?))
        };
        let cola = |net, buffer, alpha| CarSpec::Cola {
            net: Box::new(net),
            level1: Some(Box::new(ped1.clone())),
            buffer,
            config: ColaConfig {
                alpha,
                ..ColaConfig::default()
            },
            oracle: false,
        };
        let mut cells = vec![
            (
                Driver::Rule,
                CarCell::new(Driver::Rule.label(), CarSpec::Rule(o.rule.clone())),
            ),
            (
                Driver::Autoware,
                CarCell::new(
                    Driver::Autoware.label(),
                    CarSpec::Autoware(AutowareStyleConfig::default()),
                ),
            ),
        ];
        if o.level0 {
            cells.push((
                Driver::Level0,
                CarCell::new(Driver::Level0.label(), CarSpec::Level0),
            ));
        }
        cells.push((
            Driver::Level1Cola,
            CarCell::new(
                Driver::Level1Cola.label(),
                cola(car1, buffer(COLA_BUFFER)?, o.alpha_level1),
            ),
        ));
        cells.push((
            Driver::Level2Cola,
            CarCell::new(
                Driver::Level2Cola.label(),
                cola(car2, buffer(COLA_BUFFER_LEVEL2)?, o.alpha_level2),
            ),
        ));
        Ok(Self { cells })
    }

    pub fn get(&self, driver: Driver) -> Option<&CarCell> {
        self.cells
            .iter()
            .find(|(d, _)| *d == driver)
            .map(|(_, c)| c)
    }

    pub fn drivers(&self) -> impl Iterator<Item = Driver> + '_ {
        self.cells.iter().map(|(d, _)| *d)
    }
}

/// One evaluated cell with its records (comparisons pair them).
#[derive(Debug, Clone, Serialize)]
pub struct SceneCell {
    pub driver: Driver,
    pub street: Street,
    /// The learned cars' combination rule (`None` for scripted cars).
    pub combination: Option<Combination>,
    pub stats: SceneStats,
    #[serde(skip)]
    pub records: Vec<SceneRecord>,
}

/// The combination measurement on the validation seeds.
#[derive(Debug, Clone, Serialize)]
pub struct CombinationChoice {
    pub cells: Vec<SceneCell>,
    /// Per learned car and street: most critical − most restrictive.
    pub differences: Vec<(Driver, Street, ScenePaired)>,
    /// The return difference paired per episode over every validation
    /// episode of every (car, street) pair at once.
    pub pooled_return: Mean,
    pub chosen: Combination,
}

/// The reported grid on the test seeds.
#[derive(Debug, Clone, Serialize)]
pub struct SceneGrid {
    pub cells: Vec<SceneCell>,
    pub combination: Combination,
}

impl SceneGrid {
    pub fn cell(&self, driver: Driver, street: Street) -> Option<&SceneCell> {
        self.cells
            .iter()
            .find(|c| c.driver == driver && c.street == street)
    }
}

/// Counts the episodes played, with a progress bar.
struct Progress {
    bar: indicatif::ProgressBar,
}

impl Progress {
    fn new(show: bool, episodes: u64, what: &str) -> Self {
        let bar = if show {
            indicatif::ProgressBar::new(episodes).with_style(
                indicatif::ProgressStyle::with_template(
                    "{prefix:>10} {bar:40} {pos}/{len} episodes [{elapsed_precise}, eta {eta}] {msg}",
                )
                .expect("valid template"),
            )
        } else {
            indicatif::ProgressBar::hidden()
        };
        bar.set_prefix(what.to_owned());
        Self { bar }
    }

    fn cell(
        &self,
        driver: Driver,
        car: &CarCell,
        street: Street,
        base: &ScenarioConfig,
        episodes: usize,
        seed: u64,
    ) -> Result<SceneCell> {
        self.bar
            .set_message(format!("{} on {}", car.label, street.label()));
        let bar = &self.bar;
        let records = run_street(car, base, street, episodes, seed, &|| bar.inc(1))?;
        Ok(SceneCell {
            driver,
            street,
            combination: driver.learned().then_some(car.combination),
            stats: scene_stats(&car.label, street, &records, base.dt),
            records,
        })
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

/// Both combinations for every learned car on every street with several
/// pedestrians (with one, both rules are the same), on the validation
/// seeds. The criterion: the return (collisions enter it at −50 each),
/// paired per episode and pooled over every (car, street, episode);
/// *most critical* is shipped when its 95 % interval lies wholly above
/// *most restrictive*'s, else *most restrictive* (the more cautious rule
/// wins a tie).
pub fn choose_combination(
    o: &ScenesOptions,
    cars: &Cars,
    base: &ScenarioConfig,
) -> Result<CombinationChoice> {
    let streets: Vec<Street> = Street::grid(&o.counts)
        .into_iter()
        .filter(|s| s.pedestrians > 1)
        .collect();
    let learned: Vec<Driver> = cars.drivers().filter(|d| d.learned()).collect();
    let rules = [Combination::MostRestrictive, Combination::MostCritical];
    let total = (streets.len() * learned.len() * rules.len() * o.validation_episodes) as u64;
    let progress = Progress::new(o.progress, total, "validation");
    let mut cells = Vec::new();
    let mut differences = Vec::new();
    for &driver in &learned {
        let car = cars.get(driver).context("a learned car")?;
        for &street in &streets {
            let [restrictive, critical] = rules.map(|c| {
                progress.cell(
                    driver,
                    &car.clone().with_combination(c),
                    street,
                    base,
                    o.validation_episodes,
                    o.validation_seed,
                )
            });
            let (restrictive, critical) = (restrictive?, critical?);
            differences.push((
                driver,
                street,
                paired(&critical.records, &restrictive.records, base.dt)?,
            ));
            cells.extend([restrictive, critical]);
        }
    }
    let returns = |rule: Combination| -> Vec<f64> {
        cells
            .iter()
            .filter(|c| c.combination == Some(rule))
            .flat_map(|c| c.records.iter().map(|r| f64::from(r.ret)))
            .collect()
    };
    let pooled_return: Mean = paired_difference(
        &returns(Combination::MostCritical),
        &returns(Combination::MostRestrictive),
    )?
    .into();
    Ok(CombinationChoice {
        cells,
        differences,
        pooled_return,
        chosen: if pooled_return.above_zero() {
            Combination::MostCritical
        } else {
            Combination::MostRestrictive
        },
    })
}

/// Every car on every street of the grid, on the test seeds (played once);
/// the learned cars with `combination`.
pub fn test_grid(
    o: &ScenesOptions,
    cars: &Cars,
    base: &ScenarioConfig,
    combination: Combination,
) -> Result<SceneGrid> {
    let streets = Street::grid(&o.counts);
    let drivers: Vec<Driver> = cars.drivers().collect();
    let total = (streets.len() * drivers.len() * o.episodes) as u64;
    let progress = Progress::new(o.progress, total, "test");
    let mut cells = Vec::new();
    for &street in &streets {
        for &driver in &drivers {
            let car = cars
                .get(driver)
                .context("a car of the grid")?
                .clone()
                .with_combination(combination);
            cells.push(progress.cell(driver, &car, street, base, o.episodes, o.test_seed)?);
        }
    }
    Ok(SceneGrid { cells, combination })
}

/// What [`run`] measured, beside the files it wrote.
#[derive(Debug, Clone)]
pub struct ScenesResult {
    pub choice: CombinationChoice,
    pub grid: SceneGrid,
    /// The markdown of `scenes.md`.
    pub markdown: String,
    /// Collisions over every test cell (the goal: 0).
    pub collisions: usize,
}

/// The whole experiment: the combination choice on the validation seeds,
/// then the grid on the test seeds with the chosen rule; writes the report
/// into `out`.
pub fn run(
    o: &ScenesOptions,
    base: &ScenarioConfig,
    out: &std::path::Path,
) -> Result<ScenesResult> {
    anyhow::ensure!(
        o.validation_seed != o.test_seed,
        "the validation and test seeds must differ (both {})",
        o.test_seed
    );
    anyhow::ensure!(
        o.counts
            .iter()
            .all(|&n| (1..=lkmrl_sim::MAX_PEDESTRIANS).contains(&n)),
        "--counts: every pedestrian count must be in 1..={}, got {:?}",
        lkmrl_sim::MAX_PEDESTRIANS,
        o.counts
    );
    let t = std::time::Instant::now();
    let cars = Cars::load(o)?;
    let choice = choose_combination(o, &cars, base)?;
    let grid = test_grid(o, &cars, base, choice.chosen)?;
    let markdown = report::write(o, &choice, &grid, base.dt, t.elapsed().as_secs_f64(), out)?;
    let collisions = grid.cells.iter().map(|c| c.stats.collisions).sum();
    Ok(ScenesResult {
        choice,
        grid,
        markdown,
        collisions,
    })
}
