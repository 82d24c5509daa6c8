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
use lkmrl_sim::{RuleCarConfig, ScenarioConfig};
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
    /// Car: a model stem (e.g. models/level1_car), `rule` or `level0`.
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
    /// The rule car's target speed (with --car rule).
    #[arg(long)]
    pub target_speed: Option<f32>,
    /// Print the cell's figures as JSON instead of a table row.
    #[arg(long)]
    pub json: bool,
}

/// The car of `--car`: `rule` (with `target_speed`), `level0`, or a model.
pub fn car_spec(car: &str, target_speed: Option<f32>) -> Result<CarSpec> {
    anyhow::ensure!(
        target_speed.is_none() || car == "rule",
        "--target-speed is the rule car's (--car rule), not {car}'s"
    );
    Ok(match car {
        "rule" => {
            let mut rule = RuleCarConfig::default();
            if let Some(v) = target_speed {
                rule.target_speed = v;
            }
            CarSpec::Rule(rule)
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
    #[arg(long, default_value_t = 0.01)]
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
            "--target-speed is the rule car's (--car rule), not level0's"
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
