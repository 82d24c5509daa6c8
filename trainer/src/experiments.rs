//! Running the experiments of `docs/results/` on the multi-seed pipeline:
//! every function here returns typed results; `report.rs` renders them.
//!
//! Protocol: every tuned choice — the rule car's target speed, COLA's α in
//! mode 1 and in mode 2, sampled or greedy actions, the seed whose models
//! are shipped — is picked on the **validation** episode seeds; the
//! **test** seeds are used once, for the reported tables. Every cell of a
//! pedestrian plays the same episodes (common random numbers), so cars are
//! compared paired, per episode.

use crate::buffer::BufferKind;
use crate::eval::{run_cell, stats, CarCell, CarSpec, CellStats, EpisodeRecord, PedSpec};
use crate::pipeline::{
    load_net, COLA_BUFFER, COLA_BUFFER_LEVEL2, LEVEL1_CAR, LEVEL1_PEDESTRIAN, LEVEL2_CAR,
    LEVEL2_CONTROL_CAR,
};
use anyhow::{Context, Result};
use lkmrl_agent::{ActionSelection, ColaConfig, GradientBuffer, PolicyNet, ShieldConfig};
use lkmrl_sim::{
    AutowareStyleConfig, Outcome, PedestrianType, RuleCarConfig, ScenarioConfig, Script,
};
use serde::Serialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Episode counts and seeds of the validation / test split.
#[derive(Debug, Clone, Serialize)]
pub struct Protocol {
    /// Episodes per reported (test) cell.
    pub episodes: usize,
    /// Episodes per validation cell.
    pub validation_episodes: usize,
    pub validation_seed: u64,
    pub test_seed: u64,
}

impl Default for Protocol {
    fn default() -> Self {
        Self {
            episodes: 10_000,
            validation_episodes: 4000,
            validation_seed: 1013,
            test_seed: 2024,
        }
    }
}

/// A learned model of the hierarchy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Model {
    /// The level-1 car (vanilla A3C, the paper's baseline).
    Level1,
    /// The level-1 car fine-tuned against the level-1 pedestrian.
    Level2,
    /// The same fine-tune against the level-0 mixture (control).
    Control,
}

impl Model {
    fn file(self) -> &'static str {
        match self {
            Model::Level1 => LEVEL1_CAR,
            Model::Level2 => LEVEL2_CAR,
            Model::Control => LEVEL2_CONTROL_CAR,
        }
    }

    fn buffer(self) -> &'static str {
        match self {
            Model::Level2 => COLA_BUFFER_LEVEL2,
            _ => COLA_BUFFER,
        }
    }

    pub fn label(self) -> &'static str {
        match self {
            Model::Level1 => "level-1 car (A3C)",
            Model::Level2 => "level-2 car",
            Model::Control => "control: level-1 car fine-tuned vs level-0 mixture",
        }
    }
}

/// What the COLA draws follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Belief {
    /// The true type (the paper's setting).
    Oracle,
    /// The agent crate's Bayesian filter.
    Inferred,
}

/// Which car a row is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Car {
    Rule,
    /// The Autoware-style crosswalk car with its validated settings
    /// (`AutowareStyleConfig::default()`, docs/results/autoware_validation.md).
    Autoware,
    Level0,
    Learned(Model),
    Cola {
        model: Model,
        belief: Belief,
        buffer: BufferKind,
    },
}

impl Car {
    pub fn label(&self) -> String {
        match *self {
            Car::Rule => "rule car".into(),
            Car::Autoware => "Autoware-style car".into(),
            Car::Level0 => "level-0 car".into(),
            Car::Learned(m) => m.label().into(),
            Car::Cola {
                model,
                belief,
                buffer,
            } => {
                let base = match model {
                    Model::Level1 => "level-1",
                    Model::Level2 => "level-2",
                    Model::Control => "control",
                };
                let belief = match belief {
                    Belief::Oracle => "oracle",
                    Belief::Inferred => "inferred",
                };
                let buffer = match buffer {
                    BufferKind::Mean => String::new(),
                    other => format!(", {} buffer", buffer_name(other)),
                };
                format!("{base} car + COLA ({belief}{buffer})")
            }
        }
    }

    /// Whether the car depends on a training seed.
    pub fn learned(&self) -> bool {
        !matches!(self, Car::Rule | Car::Autoware | Car::Level0)
    }
}

pub fn buffer_name(b: BufferKind) -> &'static str {
    match b {
        BufferKind::Mean => "mean",
        BufferKind::Full => "full",
        BufferKind::Pooled => "pooled",
        BufferKind::Shuffled => "shuffled-label",
    }
}

/// Which pedestrian a row is (the level-1 pedestrian is the row's seed's).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub enum Ped {
    Level0(PedestrianType),
    Mixture,
    Level1,
}

impl Ped {
    pub fn label(&self) -> &'static str {
        match self {
            Ped::Level0(t) => t.name(),
            Ped::Mixture => "mixture",
            Ped::Level1 => "level1_pedestrian",
        }
    }

    pub const MODE1: [Ped; 4] = [
        Ped::Level0(PedestrianType::Type1),
        Ped::Level0(PedestrianType::Type2),
        Ped::Level0(PedestrianType::Type3),
        Ped::Mixture,
    ];
}

/// The identity of one evaluated cell.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
pub struct Key {
    pub car: Car,
    /// Training seed of the car's models (and of the level-1 pedestrian);
    /// `None` for the rule and the level-0 car against level-0 pedestrians.
    pub seed: Option<u64>,
    pub ped: Ped,
    pub shield: bool,
    pub greedy: bool,
}

/// One cell: its figures and the per-episode values comparisons pair.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub stats: CellStats,
    #[serde(skip)]
    pub returns: Vec<f64>,
    #[serde(skip)]
    pub collided: Vec<bool>,
    /// Seconds to the destination, `None` unless arrived.
    #[serde(skip)]
    pub arrival_s: Vec<Option<f64>>,
    /// Per-step car speed means (the paper's "mean step speed" curve).
    #[serde(skip)]
    pub speed_profile: Vec<f64>,
}

impl Cell {
    fn new(label: &str, ped: &str, recs: &[EpisodeRecord], scenario: &ScenarioConfig) -> Self {
        let dt = scenario.dt as f64;
        Self {
            stats: stats(label, ped, recs, scenario.dt),
            returns: recs.iter().map(|r| r.ret as f64).collect(),
            collided: recs
                .iter()
                .map(|r| r.outcome == Outcome::Collision)
                .collect(),
            arrival_s: recs
                .iter()
                .map(|r| (r.outcome == Outcome::Arrived).then_some(r.steps as f64 * dt))
                .collect(),
            speed_profile: crate::eval::car_speed_profile(recs, scenario.horizon as usize),
        }
    }
}

/// Evaluated cells by key.
#[derive(Debug, Clone, Default)]
pub struct Results {
    pub cells: BTreeMap<Key, Cell>,
}

impl Results {
    pub fn get(&self, key: &Key) -> Option<&Cell> {
        self.cells.get(key)
    }
}

/// The experiments' results as data (`lkmrl-train experiments --json`):
/// every cell's key and figures, and the choices made on the validation
/// seeds.
#[derive(Debug, Serialize)]
pub struct TypedResults<'a> {
    pub seeds: &'a [u64],
    pub protocol: &'a Protocol,
    pub tuning: &'a Tuning,
    pub cells: Vec<KeyedCell<'a>>,
}

#[derive(Debug, Serialize)]
pub struct KeyedCell<'a> {
    pub key: &'a Key,
    pub stats: &'a CellStats,
}

impl<'a> TypedResults<'a> {
    pub fn new(
        results: &'a Results,
        tuning: &'a Tuning,
        protocol: &'a Protocol,
        seeds: &'a [u64],
    ) -> Self {
        Self {
            seeds,
            protocol,
            tuning,
            cells: results
                .cells
                .iter()
                .map(|(key, cell)| KeyedCell {
                    key,
                    stats: &cell.stats,
                })
                .collect(),
        }
    }
}

/// The models of one training seed (`<dir>/seed<N>/`, from `lkmrl-train all`).
#[derive(Debug, Clone, Serialize)]
pub struct SeedModels {
    pub seed: u64,
    pub dir: PathBuf,
}

impl SeedModels {
    pub fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

/// What the experiments load once per seed.
struct Loaded {
    nets: BTreeMap<Model, PolicyNet>,
    pedestrian: PolicyNet,
    buffers: BTreeMap<(Model, BufferKind), Arc<GradientBuffer>>,
}

fn load(seed: &SeedModels, buffers: &[(Model, BufferKind)]) -> Result<Loaded> {
    let mut nets = BTreeMap::new();
    for m in [Model::Level1, Model::Level2, Model::Control] {
        let p = seed.path(m.file());
        if p.with_extension("json").exists() {
            nets.insert(m, load_net(&p)?.0);
        }
    }
    let mut bufs = BTreeMap::new();
    for &(m, kind) in buffers {
        let path = kind.path(&seed.path(m.buffer()).with_extension("safetensors"));
        let b = GradientBuffer::load(&path)
            .with_context(|| format!("loading COLA buffer {}", path.display()))?;
        bufs.insert((m, kind), Arc::new(b));
    }
    Ok(Loaded {
        nets,
        pedestrian: load_net(&seed.path(LEVEL1_PEDESTRIAN))?.0,
        buffers: bufs,
    })
}

/// Everything the experiments share.
pub struct Setup {
    pub scenario: ScenarioConfig,
    pub seeds: Vec<SeedModels>,
    pub protocol: Protocol,
    /// Candidate COLA step sizes for validation.
    pub alphas: Vec<f32>,
    /// Candidate target speeds of the rule car for validation.
    pub rule_speeds: Vec<f32>,
    /// Progress bars on the terminal.
    pub progress: bool,
}

/// The choices made on the validation seeds, with the cells they were made on.
#[derive(Debug, Clone, Serialize)]
pub struct Tuning {
    pub rule: RuleCarConfig,
    /// COLA's α of the level-1 (mode 1) and the level-2 (mode 2) car.
    pub alpha_level1: f32,
    pub alpha_level2: f32,
    /// Greedy rather than sampled actions at deployment.
    pub greedy: bool,
    /// The training seed whose models are shipped (best level-1 car).
    pub shipped_seed: u64,
    /// The rule car's grid: target speed → mixture figures.
    pub rule_grid: Vec<(f32, CellStats)>,
    /// Per model and seed: COLA's validation figures per α.
    pub alpha_sweep: Vec<AlphaRow>,
    /// Per model and seed: sampled and greedy actions.
    pub selection: Vec<SelectionRow>,
}

#[derive(Debug, Clone, Serialize)]
pub struct AlphaRow {
    pub model: Model,
    pub seed: u64,
    pub alpha: f32,
    pub stats: CellStats,
}

#[derive(Debug, Clone, Serialize)]
pub struct SelectionRow {
    pub model: Model,
    pub seed: u64,
    pub sampled: CellStats,
    pub greedy: CellStats,
}

/// Runs cells and records them, with a progress bar.
struct Runner<'a> {
    setup: &'a Setup,
    bar: indicatif::ProgressBar,
}

impl<'a> Runner<'a> {
    fn new(setup: &'a Setup, cells: usize, what: &str) -> Self {
        let target = if setup.progress {
            indicatif::ProgressDrawTarget::stderr()
        } else {
            indicatif::ProgressDrawTarget::hidden()
        };
        // A hidden bar still counts (`run_plan` checks the count).
        let bar = indicatif::ProgressBar::with_draw_target(Some(cells as u64), target).with_style(
            indicatif::ProgressStyle::with_template(
                "{prefix:>12} {bar:40} {pos}/{len} cells [{elapsed_precise}] {msg}",
            )
            .expect("valid template"),
        );
        bar.set_prefix(what.to_owned());
        Self { setup, bar }
    }

    /// Plays `episodes` episodes of `car` against `ped` from `seed`.
    fn cell(
        &self,
        label: &str,
        spec: CarSpec,
        key: &Key,
        ped: &PedSpec,
        episodes: usize,
        seed: u64,
    ) -> Result<Cell> {
        self.bar.set_message(format!(
            "{label} vs {} ({} episodes)",
            ped.label(),
            episodes
        ));
        let mut car = CarCell::new(label, spec);
        if key.greedy {
            car = car.with_selection(ActionSelection::Greedy);
        }
        if !key.shield {
            car = car.unshielded();
        }
        let recs = run_cell(&car, ped, &self.setup.scenario, episodes, seed, true)?;
        self.bar.inc(1);
        Ok(Cell::new(label, &ped.label(), &recs, &self.setup.scenario))
    }
}

impl Runner<'_> {
    /// Checks that the bar counted what was run (its length is computed
    /// before the cells run).
    fn finish(self, what: &str) -> Result<()> {
        let (ran, counted) = (self.bar.position(), self.bar.length().unwrap_or(0));
        anyhow::ensure!(
            ran == counted,
            "{what}: {ran} cells run of {counted} counted"
        );
        Ok(())
    }
}

impl Drop for Runner<'_> {
    fn drop(&mut self) {
        self.bar.finish_and_clear();
    }
}

fn ped_spec(p: Ped, loaded: Option<&Loaded>) -> Result<PedSpec> {
    Ok(match p {
        Ped::Level0(t) => PedSpec::Level0(t),
        Ped::Mixture => PedSpec::Mixture,
        Ped::Level1 => PedSpec::Level1(
            loaded
                .context("the level-1 pedestrian needs a seed's models")?
                .pedestrian
                .clone(),
        ),
    })
}

fn car_spec(
    car: Car,
    loaded: Option<&Loaded>,
    rule: &RuleCarConfig,
    alpha: f32,
) -> Result<CarSpec> {
    let net = |m: Model| -> Result<Box<PolicyNet>> {
        Ok(Box::new(
            loaded
                .and_then(|l| l.nets.get(&m))
                .with_context(|| format!("no {} model", m.label()))?
                .clone(),
        ))
    };
    Ok(match car {
        Car::Rule => CarSpec::Rule(rule.clone()),
        Car::Autoware => CarSpec::Autoware(AutowareStyleConfig::default()),
        Car::Level0 => CarSpec::Level0,
        Car::Learned(m) => CarSpec::Network(net(m)?),
        Car::Cola {
            model,
            belief,
            buffer,
        } => {
            let l = loaded.context("COLA needs a seed's models")?;
            CarSpec::Cola {
                net: net(model)?,
                level1: Some(Box::new(l.pedestrian.clone())),
                buffer: l
                    .buffers
                    .get(&(model, buffer))
                    .with_context(|| format!("no {} buffer", buffer_name(buffer)))?
                    .clone(),
                config: ColaConfig {
                    alpha,
                    ..ColaConfig::default()
                },
                oracle: belief == Belief::Oracle,
            }
        }
    })
}

/// The validation phase: the rule car's grid, α per mode, sampled vs
/// greedy, and the seed to ship.
pub fn tune(setup: &Setup) -> Result<Tuning> {
    anyhow::ensure!(!setup.seeds.is_empty(), "no training seeds to validate on");
    let p = &setup.protocol;
    let (vs, ve) = (p.validation_seed, p.validation_episodes);
    let n_seeds = setup.seeds.len();
    let cells = setup.rule_speeds.len() + n_seeds * 2 * (2 + setup.alphas.len());
    let run = Runner::new(setup, cells, "validation");
    let shielded = |car: Car, ped: Ped, greedy: bool| Key {
        car,
        seed: None,
        ped,
        shield: true,
        greedy,
    };

    // 1. The rule car: the target speed with the best mixture return.
    let mut rule_grid = Vec::new();
    for &v in &setup.rule_speeds {
        let rule = RuleCarConfig {
            target_speed: v,
            ..RuleCarConfig::default()
        };
        let cell = run.cell(
            &format!("rule car ({v} m/s)"),
            CarSpec::Rule(rule),
            &shielded(Car::Rule, Ped::Mixture, false),
            &PedSpec::Mixture,
            ve,
            vs,
        )?;
        rule_grid.push((v, cell.stats));
    }
    let best_speed = rule_grid
        .iter()
        .max_by(|a, b| a.1.mean_reward.total_cmp(&b.1.mean_reward))
        .map_or(RuleCarConfig::default().target_speed, |r| r.0);
    let rule = RuleCarConfig {
        target_speed: best_speed,
        ..RuleCarConfig::default()
    };

    // 2. Per seed: the learned cars sampled and greedy (shielded), and
    //    COLA's α in mode 1 (mixture) and mode 2 (level-1 pedestrian).
    let mut selection = Vec::new();
    let mut alpha_sweep = Vec::new();
    for seed in &setup.seeds {
        let l = load(
            seed,
            &[
                (Model::Level1, BufferKind::Mean),
                (Model::Level2, BufferKind::Mean),
            ],
        )?;
        for (model, ped) in [(Model::Level1, Ped::Mixture), (Model::Level2, Ped::Level1)] {
            let pspec = ped_spec(ped, Some(&l))?;
            let car = Car::Learned(model);
            let spec = || car_spec(car, Some(&l), &rule, 0.0);
            let sampled = run.cell(
                &car.label(),
                spec()?,
                &shielded(car, ped, false),
                &pspec,
                ve,
                vs,
            )?;
            let greedy = run.cell(
                &car.label(),
                spec()?,
                &shielded(car, ped, true),
                &pspec,
                ve,
                vs,
            )?;
            selection.push(SelectionRow {
                model,
                seed: seed.seed,
                sampled: sampled.stats,
                greedy: greedy.stats,
            });
            let cola = Car::Cola {
                model,
                belief: Belief::Inferred,
                buffer: BufferKind::Mean,
            };
            for &alpha in &setup.alphas {
                let spec = car_spec(cola, Some(&l), &rule, alpha)?;
                let label = format!("{} α = {alpha:e}", cola.label());
                let cell = run.cell(&label, spec, &shielded(cola, ped, false), &pspec, ve, vs)?;
                alpha_sweep.push(AlphaRow {
                    model,
                    seed: seed.seed,
                    alpha,
                    stats: cell.stats,
                });
            }
        }
    }
    // α: the best mean validation return over the seeds.
    let best_alpha = |model: Model| -> f32 {
        let mean = |a: f32| {
            let r: Vec<f64> = alpha_sweep
                .iter()
                .filter(|r| r.model == model && r.alpha == a)
                .map(|r| r.stats.mean_reward)
                .collect();
            r.iter().sum::<f64>() / r.len().max(1) as f64
        };
        setup
            .alphas
            .iter()
            .copied()
            .max_by(|a, b| mean(*a).total_cmp(&mean(*b)))
            .unwrap_or(ColaConfig::default().alpha)
    };
    let greedy_gain: f64 = selection
        .iter()
        .map(|r| r.greedy.mean_reward - r.sampled.mean_reward)
        .sum();
    let shipped_seed = selection
        .iter()
        .filter(|r| r.model == Model::Level1)
        .max_by(|a, b| a.sampled.mean_reward.total_cmp(&b.sampled.mean_reward))
        .map_or(setup.seeds[0].seed, |r| r.seed);
    run.finish("validation")?;
    Ok(Tuning {
        rule,
        alpha_level1: best_alpha(Model::Level1),
        alpha_level2: best_alpha(Model::Level2),
        greedy: greedy_gain > 0.0,
        shipped_seed,
        rule_grid,
        alpha_sweep,
        selection,
    })
}

/// The buffer checks of mode 1 (the shipped seed's level-1 car with COLA
/// from other buffer forms than the shipped mean form).
pub const BUFFER_CHECKS: [BufferKind; 3] =
    [BufferKind::Pooled, BufferKind::Shuffled, BufferKind::Full];

/// One test cell to run: its key and COLA's α for it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Job {
    pub key: Key,
    pub alpha: f32,
}

/// The cells of the test phase, in the order they run: mode 1 (level-1 car
/// vs level-0 pedestrians) and mode 2 (cars of every level vs the level-1
/// pedestrian) per seed, and the buffer checks on the shipped seed's models.
pub fn test_plan(setup: &Setup, t: &Tuning) -> Vec<Job> {
    let dep = t.greedy;
    let mut jobs = Vec::new();
    let mut put =
        |car: Car, seed: Option<u64>, ped: Ped, shield: bool, greedy: bool, alpha: f32| {
            jobs.push(Job {
                key: Key {
                    car,
                    seed,
                    ped,
                    shield,
                    greedy,
                },
                alpha,
            })
        };
    // Mode 1 references (no training seed): the scripted cars (shielded),
    // the level-0 car with and without the shield.
    for ped in Ped::MODE1 {
        for (car, shield) in [
            (Car::Rule, true),
            (Car::Autoware, true),
            (Car::Level0, true),
            (Car::Level0, false),
        ] {
            put(car, None, ped, shield, dep, 0.0);
        }
    }
    let cola = |model: Model, belief: Belief, buffer: BufferKind| Car::Cola {
        model,
        belief,
        buffer,
    };
    for seed in setup.seeds.iter().map(|s| Some(s.seed)) {
        // Mode 1.
        for ped in Ped::MODE1 {
            for car in [
                Car::Learned(Model::Level1),
                cola(Model::Level1, Belief::Inferred, BufferKind::Mean),
            ] {
                put(car, seed, ped, true, dep, t.alpha_level1);
                put(car, seed, ped, false, dep, t.alpha_level1);
                put(car, seed, ped, true, !dep, t.alpha_level1);
            }
            let oracle = cola(Model::Level1, Belief::Oracle, BufferKind::Mean);
            put(oracle, seed, ped, true, dep, t.alpha_level1);
        }
        // Mode 2: every car against this seed's level-1 pedestrian.
        let l2 = t.alpha_level2;
        for car in [
            Car::Level0,
            Car::Learned(Model::Level1),
            Car::Learned(Model::Level2),
            cola(Model::Level2, Belief::Inferred, BufferKind::Mean),
        ] {
            put(car, seed, Ped::Level1, true, dep, l2);
            put(car, seed, Ped::Level1, false, dep, l2);
        }
        put(Car::Rule, seed, Ped::Level1, true, dep, l2);
        put(Car::Autoware, seed, Ped::Level1, true, dep, l2);
        put(
            Car::Learned(Model::Level2),
            seed,
            Ped::Level1,
            true,
            !dep,
            l2,
        );
        put(
            Car::Learned(Model::Control),
            seed,
            Ped::Level1,
            true,
            dep,
            l2,
        );
        // Buffer checks on the shipped seed: the mixture, shielded.
        if seed == Some(t.shipped_seed) {
            for buffer in BUFFER_CHECKS {
                let car = cola(Model::Level1, Belief::Inferred, buffer);
                put(car, seed, Ped::Mixture, true, dep, t.alpha_level1);
            }
        }
    }
    jobs
}

/// The COLA buffers the jobs of `seed` read.
fn buffers_of(jobs: &[Job], seed: u64) -> Vec<(Model, BufferKind)> {
    let mut out: Vec<(Model, BufferKind)> = Vec::new();
    for j in jobs.iter().filter(|j| j.key.seed == Some(seed)) {
        if let Car::Cola { model, buffer, .. } = j.key.car {
            if !out.contains(&(model, buffer)) {
                out.push((model, buffer));
            }
        }
    }
    out
}

/// Runs every job of `plan` with `run_job`, one progress step each; the
/// results by key (a key twice is a bug of the plan).
fn run_plan(
    setup: &Setup,
    what: &str,
    plan: &[Job],
    mut run_job: impl FnMut(&Runner<'_>, &Job) -> Result<Cell>,
) -> Result<Results> {
    let run = Runner::new(setup, plan.len(), what);
    let mut results = Results::default();
    for job in plan {
        let cell = run_job(&run, job)?;
        anyhow::ensure!(
            results.cells.insert(job.key, cell).is_none(),
            "the {what} plan has {:?} twice",
            job.key
        );
    }
    run.finish(what)?;
    Ok(results)
}

/// The test phase ([`test_plan`]) on the test episode seeds.
pub fn test(setup: &Setup, t: &Tuning) -> Result<Results> {
    let p = &setup.protocol;
    let plan = test_plan(setup, t);
    // The seeds' models, loaded when the plan reaches them.
    let mut loaded: Option<(u64, Loaded)> = None;
    run_plan(setup, "test", &plan, |run, job| {
        let l = match job.key.seed {
            None => None,
            Some(seed) => {
                if loaded.as_ref().is_none_or(|(s, _)| *s != seed) {
                    let models = setup
                        .seeds
                        .iter()
                        .find(|m| m.seed == seed)
                        .context("a seed of the plan")?;
                    loaded = Some((seed, load(models, &buffers_of(&plan, seed))?));
                }
                loaded.as_ref().map(|(_, l)| l)
            }
        };
        let spec = car_spec(job.key.car, l, &t.rule, job.alpha)?;
        let ped = ped_spec(job.key.ped, l)?;
        run.cell(
            &job.key.car.label(),
            spec,
            &job.key,
            &ped,
            p.episodes,
            p.test_seed,
        )
    })
}

/// The seeds' model directories under `dir` (`seed<N>/`).
pub fn seed_models(dir: &Path, seeds: &[u64]) -> Vec<SeedModels> {
    seeds
        .iter()
        .map(|&seed| SeedModels {
            seed,
            dir: dir.join(format!("seed{seed}")),
        })
        .collect()
}

// ---------------------------------------------------------------- safety

/// The safety experiment (`lkmrl-train safety`): every car with and without
/// the runtime safety shield, against the level-0 types, the level-1
/// pedestrian and pedestrians no model was trained on (the greedy
/// adversary, a uniformly random walker, five scripted behaviours), on
/// common random numbers. `report::safety` renders it.
pub struct SafetyOptions {
    pub models: PathBuf,
    pub buffer: PathBuf,
    pub out: PathBuf,
    pub episodes: usize,
    /// Episode seeds (held out: no choice is made on them).
    pub seed: u64,
    /// The rule car (its validated settings).
    pub rule: RuleCarConfig,
    /// COLA's α.
    pub alpha: f32,
    /// The shield of the shielded cells.
    pub shield: ShieldConfig,
    /// How every car picks its action.
    pub selection: ActionSelection,
    /// The command line, for the report.
    pub command: String,
}

/// One car against one pedestrian, shielded and (for the learned and the
/// level-0 car) unshielded, on the same episode seeds.
#[derive(Debug, Clone, Serialize)]
pub struct SafetyRow {
    pub shielded: CellStats,
    pub unshielded: Option<CellStats>,
    /// Shielded − unshielded return, paired per episode: the mean and the
    /// half-width of its 95 % interval.
    pub return_diff: Option<(f64, f64)>,
}

fn returns(recs: &[EpisodeRecord]) -> Vec<f64> {
    recs.iter().map(|r| r.ret as f64).collect()
}

/// The cars of the experiment (shielded), and whether to run each
/// unshielded too (the rule car is built on the envelope itself).
fn safety_cars(o: &SafetyOptions) -> Result<Vec<(CarCell, bool)>> {
    let cell = |label: &str, spec: CarSpec| {
        CarCell::new(label, spec)
            .with_shield(o.shield.clone())
            .with_selection(o.selection)
    };
    let (car1, _) = load_net(&o.models.join(LEVEL1_CAR))?;
    let (car2, _) = load_net(&o.models.join(LEVEL2_CAR))?;
    let (ped1, _) = load_net(&o.models.join(LEVEL1_PEDESTRIAN))?;
    let buffer = Arc::new(
        GradientBuffer::load(&o.buffer)
            .with_context(|| format!("loading {}", o.buffer.display()))?,
    );
    Ok(vec![
        (cell("rule car", CarSpec::Rule(o.rule.clone())), false),
        (
            cell(
                "Autoware-style car",
                CarSpec::Autoware(AutowareStyleConfig::default()),
            ),
            false,
        ),
        (cell("level-0 car", CarSpec::Level0), true),
        (
            cell(
                "level-1 car (A3C)",
                CarSpec::Network(Box::new(car1.clone())),
            ),
            true,
        ),
        (
            cell(
                "level-1 car + COLA (inferred)",
                CarSpec::Cola {
                    net: Box::new(car1),
                    level1: Some(Box::new(ped1)),
                    buffer,
                    config: ColaConfig {
                        alpha: o.alpha,
                        ..ColaConfig::default()
                    },
                    oracle: false,
                },
            ),
            true,
        ),
        (cell("level-2 car", CarSpec::Network(Box::new(car2))), true),
    ])
}

fn safety_pedestrians(o: &SafetyOptions) -> Result<Vec<PedSpec>> {
    let (ped1, _) = load_net(&o.models.join(LEVEL1_PEDESTRIAN))?;
    Ok(PedestrianType::ALL
        .into_iter()
        .map(PedSpec::Level0)
        .chain([PedSpec::Level1(ped1), PedSpec::Greedy, PedSpec::Uniform])
        .chain(Script::ALL.into_iter().map(PedSpec::Scripted))
        .collect())
}

/// Runs every cell.
pub fn safety(o: &SafetyOptions, scenario: &ScenarioConfig) -> Result<Vec<SafetyRow>> {
    let cars = safety_cars(o)?;
    let peds = safety_pedestrians(o)?;
    let bar = indicatif::ProgressBar::new(
        (cars
            .iter()
            .map(|(_, both)| 1 + usize::from(*both))
            .sum::<usize>()
            * peds.len()) as u64,
    )
    .with_style(
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} cells, {elapsed} {msg}")
            .expect("valid template"),
    );
    let mut rows = Vec::new();
    for (car, both) in &cars {
        for ped in &peds {
            bar.set_message(format!("{} vs {}", car.label, ped.label()));
            let recs = run_cell(car, ped, scenario, o.episodes, o.seed, false)?;
            bar.inc(1);
            let shielded = stats(&car.label, &ped.label(), &recs, scenario.dt);
            let (unshielded, return_diff) = if *both {
                let plain = car.clone().unshielded();
                let free = run_cell(&plain, ped, scenario, o.episodes, o.seed, false)?;
                bar.inc(1);
                (
                    Some(stats(&car.label, &ped.label(), &free, scenario.dt)),
                    Some({
                        let d = lkmrl_stats::paired_difference(&returns(&recs), &returns(&free))?;
                        (d.mean, d.half_width)
                    }),
                )
            } else {
                (None, None)
            };
            rows.push(SafetyRow {
                shielded,
                unshielded,
                return_diff,
            });
        }
    }
    bar.finish_and_clear();
    Ok(rows)
}

/// Collisions of shielded cells, for the command's exit status.
pub fn shielded_collisions(rows: &[SafetyRow]) -> usize {
    rows.iter().map(|r| r.shielded.collisions).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn setup(seeds: &[u64]) -> Setup {
        Setup {
            scenario: ScenarioConfig::default(),
            seeds: seed_models(Path::new("no-such-dir"), seeds),
            protocol: Protocol::default(),
            alphas: vec![0.01],
            rule_speeds: vec![12.0],
            progress: false,
        }
    }

    fn tuning(shipped_seed: u64) -> Tuning {
        Tuning {
            rule: RuleCarConfig::default(),
            alpha_level1: 0.01,
            alpha_level2: 0.001,
            greedy: false,
            shipped_seed,
            rule_grid: Vec::new(),
            alpha_sweep: Vec::new(),
            selection: Vec::new(),
        }
    }

    /// The test plan holds each cell once (its progress bar counts the
    /// plan, so the count is the cells run: the bar used to count 4 buffer
    /// checks for the 3 it ran), the buffer checks only on the shipped
    /// seed, and every cell the reports compare.
    #[test]
    fn the_test_plan_runs_each_cell_once_with_the_buffer_checks_on_the_shipped_seed() {
        let plan = test_plan(&setup(&[1, 2, 3]), &tuning(2));
        let keys: std::collections::BTreeSet<Key> = plan.iter().map(|j| j.key).collect();
        assert_eq!(keys.len(), plan.len(), "a cell twice");
        let checks: Vec<(Option<u64>, BufferKind)> = plan
            .iter()
            .filter_map(|j| match j.key.car {
                Car::Cola { buffer, .. } if buffer != BufferKind::Mean => {
                    Some((j.key.seed, buffer))
                }
                _ => None,
            })
            .collect();
        assert_eq!(
            checks,
            BUFFER_CHECKS.map(|b| (Some(2), b)).to_vec(),
            "the buffer checks, on the shipped seed only"
        );
        // The references (rule, Autoware-style, level-0 with and without
        // the shield) once, the seeded cells per seed.
        let per_seed = |s: u64| plan.iter().filter(|j| j.key.seed == Some(s)).count();
        assert_eq!(
            plan.iter().filter(|j| j.key.seed.is_none()).count(),
            4 * Ped::MODE1.len()
        );
        assert_eq!(per_seed(1), per_seed(3));
        assert_eq!(per_seed(2), per_seed(1) + BUFFER_CHECKS.len());
        // What mode 1's and mode 2's main claims compare is there.
        let has = |car: Car, seed: Option<u64>, ped: Ped, shield: bool| {
            keys.contains(&Key {
                car,
                seed,
                ped,
                shield,
                greedy: false,
            })
        };
        let cola1 = Car::Cola {
            model: Model::Level1,
            belief: Belief::Inferred,
            buffer: BufferKind::Mean,
        };
        for s in [1, 2, 3].map(Some) {
            assert!(
                has(cola1, s, Ped::Mixture, true)
                    && has(Car::Learned(Model::Level1), s, Ped::Mixture, false)
            );
            assert!(
                has(Car::Learned(Model::Level2), s, Ped::Level1, true)
                    && has(Car::Rule, s, Ped::Level1, true)
                    && has(Car::Autoware, s, Ped::Level1, true)
            );
            assert!(has(Car::Learned(Model::Control), s, Ped::Level1, true));
        }
        assert!(
            has(Car::Rule, None, Ped::Mixture, true)
                && has(Car::Autoware, None, Ped::Mixture, true)
                && has(Car::Level0, None, Ped::Mixture, false)
        );
        // α follows the mode.
        for j in &plan {
            let want = match j.key.ped {
                Ped::Level1 => 0.001,
                _ => 0.01,
            };
            if j.key.seed.is_some() {
                assert_eq!(j.alpha, want, "{:?}", j.key);
            }
        }
        assert_eq!(
            buffers_of(&plan, 2),
            vec![
                (Model::Level1, BufferKind::Mean),
                (Model::Level2, BufferKind::Mean),
                (Model::Level1, BufferKind::Pooled),
                (Model::Level1, BufferKind::Shuffled),
                (Model::Level1, BufferKind::Full),
            ]
        );
        assert_eq!(buffers_of(&plan, 1).len(), 2);
    }

    /// `run_plan` counts every job on its bar and refuses a plan with a
    /// cell twice.
    #[test]
    fn run_plan_counts_the_cells_it_runs_and_refuses_a_duplicate() {
        let s = setup(&[1]);
        let mut plan = test_plan(&s, &tuning(1));
        let cell = || Cell {
            stats: stats("c", "p", &[], 0.05),
            returns: Vec::new(),
            collided: Vec::new(),
            arrival_s: Vec::new(),
            speed_profile: Vec::new(),
        };
        let mut ran = 0;
        let r = run_plan(&s, "test", &plan, |run, _| {
            ran += 1;
            run.bar.inc(1);
            Ok(cell())
        })
        .unwrap();
        assert_eq!((ran, r.cells.len()), (plan.len(), plan.len()));
        plan.push(plan[5]);
        let e = run_plan(&s, "test", &plan, |run, _| {
            run.bar.inc(1);
            Ok(cell())
        })
        .err()
        .unwrap();
        assert!(e.to_string().starts_with("the test plan has Key"), "{e}");
        let e = run_plan(&s, "test", &plan[..3], |_, _| Ok(cell()))
            .err()
            .unwrap();
        assert_eq!(e.to_string(), "test: 0 cells run of 3 counted");
    }
}
