//! The commands of `lkmrl-train`, one library function each over its
//! options (clap `Args`), so that the binary only parses and dispatches and
//! every decision is here, where the tests reach it. Each command writes
//! its report lines to `out` as it goes.

use crate::buffer::BufferKind;
use crate::config::TrainConfig;
use crate::eval::{run_cell, stats, table, CarCell, CarSpec, PedSpec};
use crate::experiments::{self as ex, SafetyOptions};
use crate::pipeline::{
    self, Stage, StageOptions, COLA_BUFFER, HIERARCHY, LEVEL1_CAR, LEVEL1_PEDESTRIAN,
};
use anyhow::{Context as _, Result};
use lkmrl_agent::{ActionSelection, ShieldConfig};
use lkmrl_sim::{AutowareStyleConfig, RuleCarConfig, ScenarioConfig};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// What every command shares: the configuration, the models folder and the
/// global flags.
pub struct Session {
    pub cfg: TrainConfig,
    pub scenario: ScenarioConfig,
    /// The folder models are written to and read from.
    pub models: PathBuf,
    pub progress: bool,
    /// Start over instead of keeping finished stages and checkpoints.
    pub fresh: bool,
}

impl Session {
    /// The session of `config` (the built-in defaults when the file does
    /// not exist, said on stderr), with `seed` overriding its base seed.
    pub fn new(
        config: &Path,
        seed: Option<u64>,
        models: PathBuf,
        quiet: bool,
        fresh: bool,
    ) -> Result<Self> {
        let mut cfg = if config.exists() {
            TrainConfig::from_file(config)?
        } else {
            eprintln!(
                "{} not found, using the built-in defaults",
                config.display()
            );
            TrainConfig::default()
        };
        if let Some(seed) = seed {
            cfg.seed = seed;
        }
        Ok(Self {
            scenario: cfg.scenario()?,
            cfg,
            models,
            progress: !quiet,
            fresh,
        })
    }

    /// The path of model (or buffer) stem `name` in the models folder.
    pub fn model(&self, name: &str) -> PathBuf {
        self.models.join(name)
    }

    fn stage_options(&self) -> StageOptions {
        StageOptions {
            out_dir: self.models.clone(),
            progress: self.progress,
            resume: !self.fresh,
        }
    }
}

/// One training stage (`pedestrian`, `car`, `level2`).
pub fn stage(s: &Session, stage: Stage, out: &mut dyn Write) -> Result<()> {
    writeln!(
        out,
        "{}",
        stage.run(&s.cfg, &s.scenario, &s.stage_options())?
    )?;
    Ok(())
}

/// `all`: the stages of [`HIERARCHY`] in order; a stage whose output exists
/// is kept unless the session is fresh.
pub fn all(s: &Session, out: &mut dyn Write) -> Result<()> {
    for stage in HIERARCHY {
        if !s.fresh && stage.output_file(&s.models).exists() {
            writeln!(
                out,
                "{}: exists, kept (use --fresh to redo it)",
                stage.output()
            )?;
            continue;
        }
        let t = Instant::now();
        writeln!(
            out,
            "{}",
            stage.run(&s.cfg, &s.scenario, &s.stage_options())?
        )?;
        writeln!(
            out,
            "{}: {:.1} s",
            stage.output(),
            t.elapsed().as_secs_f64()
        )?;
    }
    Ok(())
}

/// Options of `evaluate`: one evaluation cell.
#[derive(Debug, Clone, clap::Args)]
pub struct EvaluateArgs {
    /// Car: a model stem (e.g. models/level1_car), `rule`, `autoware` or
    /// `level0`.
    #[arg(long)]
    pub car: String,
    /// level0_type1|2|3, mixture, level1 (the level-1 pedestrian of
    /// --models), adversary_greedy, random_uniform or a script name
    /// (scripted_dash, ...).
    #[arg(long, default_value = "mixture")]
    pub pedestrian: String,
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// Episode seeds.
    #[arg(long, default_value_t = 1013)]
    pub eval_seed: u64,
    /// Greedy actions instead of sampling.
    #[arg(long)]
    pub greedy: bool,
    #[arg(long)]
    pub no_shield: bool,
    /// The scripted car's target speed, m/s (with --car rule or autoware).
    #[arg(long)]
    pub target_speed: Option<f32>,
    /// Print the cell's figures as JSON instead of a table row.
    #[arg(long)]
    pub json: bool,
}

/// The car of `--car`: `rule` or `autoware` (with `target_speed`),
/// `level0`, or a model.
pub fn car_spec(car: &str, target_speed: Option<f32>) -> Result<CarSpec> {
    anyhow::ensure!(
        target_speed.is_none() || car == "rule" || car == "autoware",
        "--target-speed is the scripted cars' (--car rule or autoware), not {car}'s"
    );
    Ok(match car {
        "rule" => {
            let mut rule = RuleCarConfig::default();
            if let Some(v) = target_speed {
                rule.target_speed = v;
            }
            CarSpec::Rule(rule)
        }
        "autoware" => {
            let mut autoware = AutowareStyleConfig::default();
            if let Some(v) = target_speed {
                autoware.target_speed = v;
            }
            CarSpec::Autoware(autoware)
        }
        "level0" => CarSpec::Level0,
        path => CarSpec::Network(Box::new(pipeline::load_net(Path::new(path))?.0)),
    })
}

/// The pedestrian of `--pedestrian` (`level1`: the session's level-1
/// pedestrian model).
pub fn ped_spec(s: &Session, name: &str) -> Result<PedSpec> {
    match name {
        "level1" => Ok(PedSpec::Level1(
            pipeline::load_net(&s.model(LEVEL1_PEDESTRIAN))?.0,
        )),
        name => PedSpec::from_name(name).with_context(|| format!("unknown pedestrian `{name}`")),
    }
}

/// `evaluate`: one cell, as a table row or JSON.
pub fn evaluate(s: &Session, a: &EvaluateArgs, out: &mut dyn Write) -> Result<()> {
    let mut cell = CarCell::new(a.car.clone(), car_spec(&a.car, a.target_speed)?);
    if a.greedy {
        cell = cell.with_selection(ActionSelection::Greedy);
    }
    if a.no_shield {
        cell = cell.unshielded();
    }
    let ped = ped_spec(s, &a.pedestrian)?;
    let recs = run_cell(&cell, &ped, &s.scenario, a.episodes, a.eval_seed, false)?;
    let st = stats(&cell.label, &ped.label(), &recs, s.scenario.dt);
    if a.json {
        writeln!(out, "{}", serde_json::to_string(&st)?)?;
    } else {
        write!(out, "{}", table(&[st]))?;
    }
    Ok(())
}

/// Options of `buffer`.
#[derive(Debug, Clone, clap::Args)]
pub struct BufferArgs {
    /// Whose buffer: 1 = models/level1_car → cola_buffer, 2 =
    /// models/level2_car → cola_buffer_level2.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..=2))]
    pub level: u32,
    /// Episodes per hypothesis (overrides the config).
    #[arg(long)]
    pub episodes: Option<usize>,
    /// Windows kept per episode (overrides the config).
    #[arg(long)]
    pub max_windows: Option<usize>,
    /// Also write these forms next to it: full, pooled, shuffled.
    #[arg(long, value_delimiter = ',')]
    pub also: Vec<BufferKind>,
    /// Output file (default: <models>/cola_buffer[_level2].safetensors).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

/// `buffer`: a COLA gradient buffer, with the level-1 pedestrian as a
/// hypothesis when its model exists.
pub fn buffer(s: &Session, a: &BufferArgs, out: &mut dyn Write) -> Result<()> {
    let stage = Stage::Buffer { level: a.level };
    let mut cfg = s.cfg.clone();
    if let Some(e) = a.episodes {
        cfg.buffer.episodes = e;
    }
    if let Some(m) = a.max_windows {
        cfg.buffer.max_windows = m;
    }
    let file = a
        .out
        .clone()
        .unwrap_or_else(|| stage.output_file(&s.models));
    let ped = s.model(LEVEL1_PEDESTRIAN);
    let ped = ped.with_extension("json").exists().then_some(ped);
    let summaries = pipeline::build_buffer(
        &cfg,
        &s.scenario,
        a.level,
        &s.model(stage.inputs()[0]),
        ped.as_deref(),
        &file,
        &a.also,
        s.progress,
    )?;
    writeln!(out, "{}", pipeline::buffer_report(&summaries, &file))?;
    Ok(())
}

/// Options of `experiments`.
#[derive(Debug, Clone, clap::Args)]
pub struct ExperimentsArgs {
    /// Training seeds (each a full pipeline under --seeds-dir).
    #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
    pub seeds: Vec<u64>,
    /// Folder holding seed<N>/ model folders.
    #[arg(long, default_value = "target/seeds")]
    pub seeds_dir: PathBuf,
    /// Episodes per test cell.
    #[arg(long, default_value_t = 10_000)]
    pub episodes: usize,
    /// Episodes per validation cell.
    #[arg(long, default_value_t = 4000)]
    pub validation_episodes: usize,
    #[arg(long, default_value_t = 2024)]
    pub test_seed: u64,
    #[arg(long, default_value_t = 1013)]
    pub validation_seed: u64,
    /// COLA step sizes tried on the validation seeds.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0.001,0.003,0.01,0.03,0.1,0.3,1"
    )]
    pub alphas: Vec<f32>,
    /// Rule-car target speeds tried on the validation seeds, m/s.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "9,10,11,12,12.5,13,13.5,13.9,14.5,15"
    )]
    pub rule_speeds: Vec<f32>,
    /// Output directory of the reports and plots.
    #[arg(long, default_value = "docs/results")]
    pub out: PathBuf,
    /// Also write the typed results (every cell's key and figures, the
    /// tuning) to this JSON file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

impl ExperimentsArgs {
    /// The experiments' setup (refused when validation and test would play
    /// the same episodes).
    pub fn setup(&self, s: &Session) -> Result<ex::Setup> {
        anyhow::ensure!(
            self.validation_seed != self.test_seed,
            "the validation and test seeds must differ (both {})",
            self.test_seed
        );
        Ok(ex::Setup {
            scenario: s.scenario.clone(),
            seeds: ex::seed_models(&self.seeds_dir, &self.seeds),
            protocol: ex::Protocol {
                episodes: self.episodes,
                validation_episodes: self.validation_episodes,
                validation_seed: self.validation_seed,
                test_seed: self.test_seed,
            },
            alphas: self.alphas.clone(),
            rule_speeds: self.rule_speeds.clone(),
            progress: s.progress,
        })
    }
}

/// `experiments`: validation, the control buffers of the shipped seed (if
/// missing), the test cells, the reports and `tuning.json`. `command` is
/// the command line the reports name.
pub fn experiments(
    s: &Session,
    a: &ExperimentsArgs,
    command: &str,
    out: &mut dyn Write,
) -> Result<()> {
    let setup = a.setup(s)?;
    let t = Instant::now();
    let tuning = ex::tune(&setup)?;
    writeln!(
        out,
        "validation: rule car {} m/s, alpha {:e} / {:e}, {} actions, shipped seed {}",
        tuning.rule.target_speed,
        tuning.alpha_level1,
        tuning.alpha_level2,
        if tuning.greedy { "greedy" } else { "sampled" },
        tuning.shipped_seed
    )?;
    // The controls and the full buffer of the shipped seed.
    let shipped = a.seeds_dir.join(format!("seed{}", tuning.shipped_seed));
    let buffer = shipped.join(COLA_BUFFER).with_extension("safetensors");
    if ex::BUFFER_CHECKS.iter().any(|k| !k.path(&buffer).exists()) {
        let mut seed_cfg = s.cfg.clone();
        seed_cfg.seed = tuning.shipped_seed;
        pipeline::build_buffer(
            &seed_cfg,
            &s.scenario,
            1,
            &shipped.join(LEVEL1_CAR),
            Some(&shipped.join(LEVEL1_PEDESTRIAN)),
            &buffer,
            &ex::BUFFER_CHECKS,
            s.progress,
        )?;
    }
    let results = ex::test(&setup, &tuning)?;
    let ctx = crate::report::Context {
        results: &results,
        tuning: &tuning,
        protocol: &setup.protocol,
        seeds: &a.seeds,
        command,
        seconds: t.elapsed().as_secs_f64(),
        dt: s.scenario.dt,
        buffer_episodes: s.cfg.buffer.episodes,
    };
    std::fs::create_dir_all(&a.out)?;
    writeln!(out, "{}", crate::report::mode1(&ctx, &a.out)?)?;
    writeln!(out, "{}", crate::report::mode2(&ctx, &a.out)?)?;
    std::fs::write(
        a.out.join("tuning.json"),
        serde_json::to_string_pretty(&tuning)? + "\n",
    )?;
    if let Some(file) = &a.json {
        let typed = ex::TypedResults::new(&results, &tuning, &setup.protocol, &a.seeds);
        std::fs::write(file, serde_json::to_string(&typed)? + "\n")
            .with_context(|| format!("writing {}", file.display()))?;
    }
    Ok(())
}

/// Options of `safety`.
#[derive(Debug, Clone, clap::Args)]
pub struct SafetyArgs {
    /// Episodes per cell.
    #[arg(long, default_value_t = 10_000)]
    pub episodes: usize,
    /// Episode seeds (held out: nothing is tuned on them).
    #[arg(long, default_value_t = 2024)]
    pub eval_seed: u64,
    /// COLA gradient buffer (default: <models>/cola_buffer.safetensors).
    #[arg(long)]
    pub buffer: Option<PathBuf>,
    /// COLA's α (the value validated for the level-1 car,
    /// docs/results/mode1.md).
    #[arg(long, default_value_t = 0.001)]
    pub alpha: f32,
    /// Output directory of the report and plot.
    #[arg(long, default_value = "docs/results")]
    pub out: PathBuf,
}

/// `safety`: the report, and an error when a shielded car collided.
pub fn safety(s: &Session, a: &SafetyArgs, command: &str, out: &mut dyn Write) -> Result<()> {
    let o = SafetyOptions {
        models: s.models.clone(),
        buffer: a
            .buffer
            .clone()
            .unwrap_or_else(|| s.model(COLA_BUFFER).with_extension("safetensors")),
        out: a.out.clone(),
        episodes: a.episodes,
        seed: a.eval_seed,
        alpha: a.alpha,
        rule: RuleCarConfig::default(),
        shield: ShieldConfig::default(),
        selection: ActionSelection::Sample,
        command: command.to_string(),
    };
    let t = Instant::now();
    let rows = ex::safety(&o, &s.scenario)?;
    writeln!(
        out,
        "{}",
        crate::report::safety(&o, &rows, t.elapsed().as_secs_f64())?
    )?;
    let collisions = ex::shielded_collisions(&rows);
    anyhow::ensure!(
        collisions == 0,
        "{collisions} collisions with the shield on: a bug to explain (see the report)"
    );
    Ok(())
}

/// Options of `protocol`.
#[derive(Debug, Clone, clap::Args)]
pub struct ProtocolArgs {
    /// Folder of the protocol scenario files.
    #[arg(long, default_value = "scenarios")]
    pub scenarios: PathBuf,
    /// Only these scenario files (instead of the folder's; repeatable).
    #[arg(long = "scenario")]
    pub files: Vec<PathBuf>,
    /// Only this car test speed, km/h (one of each file's `test.speeds_kmh`):
    /// prints the runs instead of writing the report.
    #[arg(long)]
    pub speed: Option<f32>,
    /// Cars, comma separated (of: rule, autoware, level1, level2).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "rule,autoware,level1,level2"
    )]
    pub cars: Vec<String>,
    /// Only the shielded cars (no comparison rows without the shield).
    #[arg(long)]
    pub shielded_only: bool,
    /// Runs per speed of a learned (sampling) car; scripted cars run once.
    #[arg(long, default_value_t = 10)]
    pub repeats: usize,
    /// Episode seeds of the runs: run r uses derive_seed(seed, r).
    #[arg(long, default_value_t = 2024)]
    pub eval_seed: u64,
    /// COLA gradient buffer (default: <models>/cola_buffer.safetensors).
    #[arg(long)]
    pub buffer: Option<PathBuf>,
    /// COLA's α for the level-1 car (docs/results/mode1.md).
    #[arg(long, default_value_t = 0.001)]
    pub alpha: f32,
    /// Episodes of the paper's mixture per shielded car for the speed
    /// comparison (0: skip it).
    #[arg(long, default_value_t = 10_000)]
    pub mixture_episodes: usize,
    /// Episode seeds of the mixture comparison.
    #[arg(long, default_value_t = 2024)]
    pub mixture_seed: u64,
    /// With --speed: every run's result as a JSON line.
    #[arg(long)]
    pub json: bool,
    /// Output folder of the report and plots.
    #[arg(long, default_value = "docs/results")]
    pub out: PathBuf,
}

/// `protocol`: one speed's runs printed (`--speed`), or every test at
/// every speed with `protocol.md` and its plots written. A refused scenario
/// file or test speed comes back as a [`lkmrl_sim::ConfigError`] (the
/// binary exits with status 2 on it).
pub fn protocol(s: &Session, a: &ProtocolArgs, command: &str, out: &mut dyn Write) -> Result<()> {
    use crate::protocol::{self as p, RunPlan};
    let paths = if a.files.is_empty() {
        p::scenario_paths(&a.scenarios)?
    } else {
        a.files.clone()
    };
    anyhow::ensure!(!paths.is_empty(), "no scenario files");
    let files = p::load_files(&paths)?;
    if let Some(kmh) = a.speed {
        for f in &files {
            f.at_speed(kmh)?;
        }
    }
    let buffer = a
        .buffer
        .clone()
        .unwrap_or_else(|| s.model(COLA_BUFFER).with_extension("safetensors"));
    let cars = p::select_cars(&a.cars, &s.models, &buffer, a.alpha, !a.shielded_only)?;
    let plan = RunPlan {
        repeats: a.repeats.max(1),
        seed: a.eval_seed,
    };
    let Some(kmh) = a.speed else {
        let t = Instant::now();
        let results = p::run_all(&cars, &files, plan, s.progress)?;
        let mixture = crate::protocol_report::mixture(
            &cars,
            a.mixture_episodes,
            a.mixture_seed,
            &s.scenario,
            s.progress,
        )?;
        let summary = crate::protocol_report::write(
            &crate::protocol_report::Context {
                files: &files,
                results: &results,
                mixture: &mixture,
                plan,
                command,
                seconds: t.elapsed().as_secs_f64(),
            },
            &a.out,
        )?;
        writeln!(out, "{summary}")?;
        return Ok(());
    };
    for f in &files {
        for car in &cars {
            let r = p::run_test(car, f, &[kmh], plan)?;
            if a.json {
                writeln!(out, "{}", serde_json::to_string(&r)?)?;
                continue;
            }
            let sp = &r.speeds[0];
            writeln!(
                out,
                "{} v{} {} at {kmh} km/h: avoided {}/{}, worst impact {:.1} km/h, min clearance {:.2} m, time lost {}, shield overrides {:.1}",
                r.test,
                r.version,
                r.car,
                sp.avoided(),
                sp.runs.len(),
                sp.worst_impact_kmh(),
                sp.min_clearance(),
                sp.time_lost_s().map_or("—".into(), |t| format!("{t:.2} s")),
                sp.shield_overrides()
            )?;
        }
    }
    Ok(())
}

/// Options of `autoware-validation`.
#[derive(Debug, Clone, clap::Args)]
pub struct AutowareValidationArgs {
    /// Target speeds to try, m/s.
    #[arg(long, value_delimiter = ',', default_value = "9,10,11,12,13,13.9,15")]
    pub target_speeds: Vec<f32>,
    /// No-stop decelerations to try, m/s² (Autoware's default 1.5 first, up
    /// to the paper's car's full braking, 5: above it no stop is ever
    /// cancelled).
    #[arg(long, value_delimiter = ',', default_value = "1.5,2.5,3.5,4.5,5")]
    pub no_stop_decelerations: Vec<f32>,
    /// Episodes of the paper's mixture per cell.
    #[arg(long, default_value_t = 4000)]
    pub episodes: usize,
    /// Validation episode seeds (distinct from the test seeds 2024 every
    /// reported table uses).
    #[arg(long, default_value_t = 1013)]
    pub validation_seed: u64,
    /// Output folder of `autoware_validation.md`.
    #[arg(long, default_value = "docs/results")]
    pub out: PathBuf,
}

/// `autoware-validation`: the Autoware-style car's settings that Autoware
/// leaves to the map or this simulator (its target speed, the no-stop
/// deceleration), shielded, on the validation seeds of the paper's mixture;
/// the best mean return wins (the rule car's criterion,
/// `docs/results/mode1.md`). Writes `autoware_validation.md`; the chosen
/// values are the `VALIDATED_*` constants of `sim/src/autoware_car.rs`,
/// and the report says whether they still agree.
pub fn autoware_validation(
    s: &Session,
    a: &AutowareValidationArgs,
    command: &str,
    out: &mut dyn Write,
) -> Result<()> {
    use lkmrl_sim::{VALIDATED_NO_STOP_DECELERATION, VALIDATED_TARGET_SPEED};
    anyhow::ensure!(
        !a.target_speeds.is_empty() && !a.no_stop_decelerations.is_empty(),
        "nothing to try"
    );
    let t = Instant::now();
    let mut cells = Vec::new();
    for &v in &a.target_speeds {
        for &d in &a.no_stop_decelerations {
            let config = AutowareStyleConfig {
                target_speed: v,
                no_stop_deceleration: d,
                ..AutowareStyleConfig::default()
            };
            let label = format!("Autoware-style car {v} m/s, no stop above {d} m/s²");
            let cell = CarCell::new(label.clone(), CarSpec::Autoware(config));
            let recs = run_cell(
                &cell,
                &PedSpec::Mixture,
                &s.scenario,
                a.episodes,
                a.validation_seed,
                false,
            )?;
            let st = stats(&label, "mixture", &recs, s.scenario.dt);
            writeln!(
                out,
                "{v} m/s, {d} m/s²: mean return {:.3} ± {:.3}, collisions {}",
                st.mean_reward, st.mean_reward_ci, st.collisions
            )?;
            cells.push((v, d, st));
        }
    }
    let best = cells
        .iter()
        .max_by(|x, y| x.2.mean_reward.total_cmp(&y.2.mean_reward))
        .expect("at least one cell");
    let agrees = best.0 == VALIDATED_TARGET_SPEED && best.1 == VALIDATED_NO_STOP_DECELERATION;
    let mut md = String::new();
    use std::fmt::Write as _;
    writeln!(
        md,
        "# The Autoware-style car's settings, chosen on validation seeds\n"
    )?;
    writeln!(
        md,
        "Generated by `{command}` ({:.0} s); never edited by hand. Every cell: {} episodes of \
         the paper's mixture (level-0 types 1–3) on the **validation** seeds ({}), shielded; \
         the test seeds (2024) of every reported table are not used here. The criterion is the \
         rule car's (`docs/results/mode1.md`): the best mean return. The other settings are \
         Autoware's defaults, named constants of `sim/src/autoware_car.rs` \
         (`docs/protocol.md`, \"The Autoware-style car\").\n",
        t.elapsed().as_secs_f64(),
        a.episodes,
        a.validation_seed
    )?;
    writeln!(
        md,
        "| target speed m/s | no-stop deceleration m/s² | mean return ± 95% | collisions | arrived | time to destination s | overrides |"
    )?;
    writeln!(md, "| --- | --- | --- | --- | --- | --- | --- |")?;
    for (v, d, st) in &cells {
        let mark = if (v, d) == (&best.0, &best.1) {
            " **(chosen)**"
        } else {
            ""
        };
        writeln!(
            md,
            "| {v}{mark} | {d} | {:.3} ± {:.3} | {} / {} | {:.1}% | {} | {:.2}% |",
            st.mean_reward,
            st.mean_reward_ci,
            st.collisions,
            st.episodes,
            100.0 * st.arrival_rate,
            st.time_to_destination
                .map_or("—".into(), |t| format!("{t:.2}")),
            100.0 * st.override_rate
        )?;
    }
    writeln!(
        md,
        "\nChosen: target speed {} m/s, no-stop deceleration {} m/s². The shipped constants \
         (`VALIDATED_TARGET_SPEED` = {VALIDATED_TARGET_SPEED}, `VALIDATED_NO_STOP_DECELERATION` = \
         {VALIDATED_NO_STOP_DECELERATION}) {}.",
        best.0,
        best.1,
        if agrees {
            "are these values"
        } else {
            "DIFFER from this choice: update them (and regenerate the tables)"
        }
    )?;
    std::fs::create_dir_all(&a.out)?;
    let path = a.out.join("autoware_validation.md");
    std::fs::write(&path, md).with_context(|| format!("writing {}", path.display()))?;
    writeln!(
        out,
        "chosen {} m/s, {} m/s² ({}); wrote {}",
        best.0,
        best.1,
        if agrees {
            "the shipped constants"
        } else {
            "NOT the shipped constants"
        },
        path.display()
    )?;
    Ok(())
}

/// Options of `scenes`.
#[derive(Debug, Clone, clap::Args)]
pub struct ScenesArgs {
    /// Episodes per test cell.
    #[arg(long, default_value_t = 10_000)]
    pub episodes: usize,
    /// Episodes per validation cell (the combination choice).
    #[arg(long, default_value_t = 2000)]
    pub validation_episodes: usize,
    /// Test episode seeds (played once, nothing is chosen on them).
    #[arg(long, default_value_t = 2024)]
    pub test_seed: u64,
    /// Validation episode seeds (the combination choice).
    #[arg(long, default_value_t = 1013)]
    pub validation_seed: u64,
    /// Pedestrians per street (each without and with occluders), 1..=8.
    #[arg(long, value_delimiter = ',', default_value = "1,2,4,8")]
    pub counts: Vec<usize>,
    /// COLA's α of the level-1 car (validated in mode 1).
    #[arg(long, default_value_t = 0.001)]
    pub alpha_level1: f32,
    /// COLA's α of the level-2 car (validated in mode 2).
    #[arg(long, default_value_t = 0.001)]
    pub alpha_level2: f32,
    /// Also evaluate the paper's level-0 car.
    #[arg(long)]
    pub level0: bool,
    /// Output directory of the report and plots.
    #[arg(long, default_value = "docs/results")]
    pub out: PathBuf,
}

/// `scenes`: the combination choice on the validation seeds, the grid on
/// the test seeds → `scenes.md`, `scenes.json` and PNGs in `--out`; an error
/// when a shielded car collided.
pub fn scenes(s: &Session, a: &ScenesArgs, command: &str, out: &mut dyn Write) -> Result<()> {
    let o = crate::scenes::ScenesOptions {
        models: s.models.clone(),
        episodes: a.episodes,
        validation_episodes: a.validation_episodes,
        test_seed: a.test_seed,
        validation_seed: a.validation_seed,
        counts: a.counts.clone(),
        alpha_level1: a.alpha_level1,
        alpha_level2: a.alpha_level2,
        level0: a.level0,
        rule: RuleCarConfig::default(),
        progress: s.progress,
        command: command.to_string(),
    };
    let result = crate::scenes::run(&o, &s.scenario, &a.out)?;
    writeln!(out, "{}", result.markdown)?;
    anyhow::ensure!(
        result.collisions == 0,
        "{} collisions with the shield on: a bug to explain (see the report)",
        result.collisions
    );
    Ok(())
}

/// Options of `bench`.
#[derive(Debug, Clone, clap::Args)]
pub struct BenchArgs {
    /// Environment steps per measurement.
    #[arg(long, default_value_t = 300_000)]
    pub steps: u64,
    /// Environments per worker to try (comma separated).
    #[arg(long, value_delimiter = ',', default_value = "1")]
    pub envs: Vec<usize>,
    /// Batch sizes (transitions per update) of the update-cost rows.
    #[arg(long, value_delimiter = ',', default_value = "10,40,640")]
    pub rows: Vec<usize>,
    /// Only the update cost, as JSON lines (for trainer/benches/a3c_update.sh).
    #[arg(long)]
    pub update_only: bool,
}

/// `bench`: the update cost per batch size, then the throughput table.
pub fn bench(s: &Session, a: &BenchArgs, out: &mut dyn Write) -> Result<()> {
    for &r in &a.rows {
        let u = crate::bench::update_cost(r, 500, 7)?;
        if a.update_only {
            writeln!(out, "{}", serde_json::to_string(&u)?)?;
        } else {
            writeln!(
                out,
                "batch {r}: gradient (fwd+bwd) {:.1} us, whole update (+ clip, Adam) {:.1} us",
                u.gradient_us, u.update_us
            )?;
        }
    }
    if a.update_only {
        return Ok(());
    }
    writeln!(
        out,
        "| workers | envs/worker | env steps | updates | wall s | env steps/s | updates/s |"
    )?;
    writeln!(out, "| --- | --- | --- | --- | --- | --- | --- |")?;
    for &e in &a.envs {
        for w in [1, 2] {
            let r = crate::bench::throughput(w, e, a.steps, s.cfg.seed)?;
            writeln!(
                out,
                "| {} | {} | {} | {} | {:.1} | {:.0} | {:.0} |",
                r.workers,
                r.envs_per_worker,
                r.env_steps,
                r.updates,
                r.wall_s,
                r.steps_per_s,
                r.updates_per_s
            )?;
        }
    }
    Ok(())
}

/// `plot-curve`: redraws trained models' curve PNGs from their stored
/// curves (no training).
pub fn plot_curves(models: &[PathBuf], out: &mut dyn Write) -> Result<()> {
    for m in models {
        writeln!(out, "{}", pipeline::replot_curve(m)?.display())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    fn session() -> Session {
        Session {
            cfg: TrainConfig::default(),
            scenario: ScenarioConfig::default(),
            models: PathBuf::from("no-such-models"),
            progress: false,
            fresh: false,
        }
    }

    #[derive(Parser)]
    struct Eval {
        #[command(flatten)]
        a: EvaluateArgs,
    }

    fn eval_args(args: &[&str]) -> EvaluateArgs {
        Eval::try_parse_from(std::iter::once("evaluate").chain(args.iter().copied()))
            .unwrap()
            .a
    }

    fn error(r: Result<()>) -> String {
        format!("{:#}", r.unwrap_err())
    }

    /// A cell of cars and pedestrians that need no model file, as the table
    /// row and as JSON: the figures of the episodes it played.
    #[test]
    fn evaluate_prints_the_cell_it_ran() {
        let s = session();
        let mut out = Vec::new();
        let a = eval_args(&[
            "--car",
            "rule",
            "--target-speed",
            "9",
            "--pedestrian",
            "level0_type2",
            "--episodes",
            "6",
            "--json",
        ]);
        evaluate(&s, &a, &mut out).unwrap();
        let v: serde_json::Value = serde_json::from_slice(&out).unwrap();
        assert_eq!(v["car"], "rule");
        assert_eq!(v["pedestrian"], "level0_type2");
        assert_eq!(v["episodes"], 6);
        // The same cell run directly, with the target speed asked for.
        let rule = RuleCarConfig {
            target_speed: 9.0,
            ..RuleCarConfig::default()
        };
        let recs = run_cell(
            &CarCell::new("rule", CarSpec::Rule(rule)),
            &PedSpec::Level0(lkmrl_sim::PedestrianType::Type2),
            &s.scenario,
            6,
            1013,
            false,
        )
        .unwrap();
        let direct = stats("rule", "level0_type2", &recs, s.scenario.dt);
        assert_eq!(v["mean_reward"], direct.mean_reward);
        assert_eq!(v["mean_step_speed"], direct.mean_step_speed);
        let mut out = Vec::new();
        let a = eval_args(&[
            "--car",
            "level0",
            "--pedestrian",
            "scripted_dash",
            "--episodes",
            "2",
            "--no-shield",
        ]);
        evaluate(&s, &a, &mut out).unwrap();
        let text = String::from_utf8(out).unwrap();
        assert!(
            text.lines()
                .nth(2)
                .unwrap()
                .starts_with("| level0 | scripted_dash | 2 |"),
            "{text}"
        );
    }

    #[test]
    fn bad_command_lines_are_refused_with_the_reason() {
        let s = session();
        let mut out = Vec::new();
        let a = eval_args(&["--car", "level0", "--pedestrian", "martian"]);
        assert_eq!(
            error(evaluate(&s, &a, &mut out)),
            "unknown pedestrian `martian`"
        );
        let a = eval_args(&["--car", "level0", "--target-speed", "12"]);
        assert_eq!(
            error(evaluate(&s, &a, &mut out)),
            "--target-speed is the scripted cars' (--car rule or autoware), not level0's"
        );
        let a = eval_args(&["--car", "no-such-models/level1_car"]);
        assert!(error(evaluate(&s, &a, &mut out))
            .starts_with("loading model no-such-models/level1_car"));
        #[derive(Parser)]
        struct Exp {
            #[command(flatten)]
            a: ExperimentsArgs,
        }
        let a = Exp::try_parse_from(["x", "--test-seed", "5", "--validation-seed", "5"])
            .unwrap()
            .a;
        assert_eq!(
            format!("{:#}", a.setup(&s).err().unwrap()),
            "the validation and test seeds must differ (both 5)"
        );
        #[derive(Parser)]
        struct Buf {
            #[command(flatten)]
            a: BufferArgs,
        }
        let e = Buf::try_parse_from(["x", "--level", "3"])
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("3 is not in 1..=2"), "{e}");
        assert!(out.is_empty());
    }
}
