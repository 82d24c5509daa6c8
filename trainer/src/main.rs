//! `lkmrl-train`: the level-k training pipeline and the paper's experiments.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use lkmrl_trainer::buffer::BufferKind;
use lkmrl_trainer::buffer::BufferSummary;
use lkmrl_trainer::config::TrainConfig;
use lkmrl_trainer::pipeline::{
    self, StageOptions, COLA_BUFFER, COLA_BUFFER_LEVEL2, LEVEL1_CAR, LEVEL1_PEDESTRIAN, LEVEL2_CAR,
    LEVEL2_CONTROL_CAR,
};
use std::path::Path;
use std::path::PathBuf;
use std::time::Instant;

#[derive(Parser)]
#[command(
    name = "lkmrl-train",
    version,
    about = "Offline trainer of LK-MRL: level-k A3C, COLA gradient buffers, experiments"
)]
struct Cli {
    /// Training configuration (the whole hierarchy).
    #[arg(long, global = true, default_value = "config/train.yaml")]
    config: PathBuf,
    /// Overrides the config's base seed.
    #[arg(long, global = true)]
    seed: Option<u64>,
    /// Directory the models are written to (and read from).
    #[arg(long, global = true, default_value = "models")]
    models: PathBuf,
    /// No progress bars.
    #[arg(long, global = true)]
    quiet: bool,
    /// Start over instead of resuming from checkpoints.
    #[arg(long, global = true)]
    fresh: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Level-1 pedestrian vs the level-0 car (pedestrian reward).
    Pedestrian,
    /// One evaluation cell: a car against a pedestrian for N episodes
    /// (through the agent crate's decision core, shield on unless
    /// --no-shield), printed as a table row.
    Evaluate {
        /// Car: a model stem (e.g. models/level1_car), `rule` or `level0`.
        #[arg(long)]
        car: String,
        /// level0_type1|2|3, mixture, level1 (the level-1 pedestrian of
        /// --models), adversary_greedy, random_uniform or a script name
        /// (scripted_dash, ...).
        #[arg(long, default_value = "mixture")]
        pedestrian: String,
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        /// Episode seeds.
        #[arg(long, default_value_t = 1013)]
        eval_seed: u64,
        /// Greedy actions instead of sampling.
        #[arg(long)]
        greedy: bool,
        #[arg(long)]
        no_shield: bool,
        /// The rule car's target speed (with --car rule).
        #[arg(long)]
        target_speed: Option<f32>,
        /// Print the cell's figures as JSON instead of a table row.
        #[arg(long)]
        json: bool,
    },
    /// Level-1 car (vanilla A3C baseline) vs the mixture of level-0 types 1–3.
    Car,
    /// Level-2 car: the level-1 car fine-tuned vs level-1 pedestrians.
    Level2 {
        /// The control instead (`level2_control_car`): the same fine-tune
        /// against the level-0 mixture (the level-1 car's own opponents).
        #[arg(long)]
        control_level0: bool,
    },
    /// COLA gradient buffer of the level-1 (or level-2) car per hypothesis
    /// (level-0 types 1-3, level-1 pedestrian), in mean form.
    Buffer {
        /// Whose buffer: 1 = models/level1_car → cola_buffer, 2 =
        /// models/level2_car → cola_buffer_level2.
        #[arg(long, default_value_t = 1)]
        level: u32,
        /// Episodes per hypothesis (overrides the config).
        #[arg(long)]
        episodes: Option<usize>,
        /// Windows kept per episode (overrides the config).
        #[arg(long)]
        max_windows: Option<usize>,
        /// Also write these forms next to it: full, pooled, shuffled.
        #[arg(long, value_delimiter = ',')]
        also: Vec<BufferKind>,
        /// Output file (default: <models>/cola_buffer[_level2].safetensors).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The paper's experiments on the multi-seed pipeline → docs/results/
    /// mode1.md, mode2.md (+ PNGs, tuning.json): every choice on the
    /// validation seeds, the test seeds once. Needs `lkmrl-train --seed N
    /// --models <seeds-dir>/seed<N> all` for each seed first.
    Experiments {
        /// Training seeds (each a full pipeline under --seeds-dir).
        #[arg(long, value_delimiter = ',', default_value = "1,2,3")]
        seeds: Vec<u64>,
        /// Folder holding seed<N>/ model folders.
        #[arg(long, default_value = "target/seeds")]
        seeds_dir: PathBuf,
        /// Episodes per test cell.
        #[arg(long, default_value_t = 10_000)]
        episodes: usize,
        /// Episodes per validation cell.
        #[arg(long, default_value_t = 4000)]
        validation_episodes: usize,
        #[arg(long, default_value_t = 2024)]
        test_seed: u64,
        #[arg(long, default_value_t = 1013)]
        validation_seed: u64,
        /// COLA step sizes tried on the validation seeds.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "0.001,0.003,0.01,0.03,0.1,0.3,1"
        )]
        alphas: Vec<f32>,
        /// Rule-car target speeds tried on the validation seeds, m/s.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "9,10,11,12,12.5,13,13.5,13.9,14.5,15"
        )]
        rule_speeds: Vec<f32>,
        /// Output directory of the reports and plots.
        #[arg(long, default_value = "docs/results")]
        out: PathBuf,
        /// Also write the typed results (every cell's key and figures, the
        /// tuning) to this JSON file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The safety experiment: every car with and without the safety shield
    /// against the level-0 types, the level-1 pedestrian and unseen
    /// (adversarial, random, scripted) pedestrians → docs/results/safety.md.
    /// Fails when a shielded car collides.
    Safety {
        /// Episodes per cell.
        #[arg(long, default_value_t = 10_000)]
        episodes: usize,
        /// Episode seeds (held out: nothing is tuned on them).
        #[arg(long, default_value_t = 2024)]
        eval_seed: u64,
        /// COLA gradient buffer (default: <models>/cola_buffer.safetensors).
        #[arg(long)]
        buffer: Option<PathBuf>,
        /// COLA's α (the value validated for the level-1 car,
        /// docs/results/mode1.md).
        #[arg(long, default_value_t = 0.01)]
        alpha: f32,
        /// Output directory of the report and plot.
        #[arg(long, default_value = "docs/results")]
        out: PathBuf,
    },
    /// Training throughput: env steps/s and updates/s for 1 and 2 workers.
    Bench {
        /// Environment steps per measurement.
        #[arg(long, default_value_t = 300_000)]
        steps: u64,
        /// Environments per worker to try (comma separated).
        #[arg(long, value_delimiter = ',', default_value = "1")]
        envs: Vec<usize>,
        /// Batch sizes (transitions per update) of the update-cost rows.
        #[arg(long, value_delimiter = ',', default_value = "10,40,640")]
        rows: Vec<usize>,
        /// Only the update cost, as JSON lines (for trainer/benches/a3c_update.sh).
        #[arg(long)]
        update_only: bool,
    },
    /// The whole hierarchy: pedestrian, car, its buffer, level2, its buffer, level2 control (existing models are kept unless --fresh).
    All,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let mut cfg = if cli.config.exists() {
        TrainConfig::from_file(&cli.config)?
    } else {
        eprintln!(
            "{} not found, using the built-in defaults",
            cli.config.display()
        );
        TrainConfig::default()
    };
    if let Some(seed) = cli.seed {
        cfg.seed = seed;
    }
    let scenario = cfg.scenario()?;
    let opts = StageOptions {
        out_dir: cli.models.clone(),
        progress: !cli.quiet,
        resume: !cli.fresh,
    };
    let model = |name: &str| cli.models.join(name);
    let t0 = Instant::now();
    match cli.command {
        Command::Evaluate {
            car,
            pedestrian,
            episodes,
            eval_seed,
            greedy,
            no_shield,
            target_speed,
            json,
        } => {
            use lkmrl_trainer::eval::{run_cell, stats, table, CarCell, CarSpec, PedSpec};
            let spec = match car.as_str() {
                "rule" => {
                    let mut rule = lkmrl_sim::RuleCarConfig::default();
                    if let Some(v) = target_speed {
                        rule.target_speed = v;
                    }
                    CarSpec::Rule(rule)
                }
                "level0" => CarSpec::Level0,
                path => CarSpec::Network(Box::new(pipeline::load_net(Path::new(path))?.0)),
            };
            let mut cell = CarCell::new(car.clone(), spec);
            if greedy {
                cell = cell.with_selection(lkmrl_agent::ActionSelection::Greedy);
            }
            if no_shield {
                cell = cell.unshielded();
            }
            let ped = match pedestrian.as_str() {
                "level1" => PedSpec::Level1(pipeline::load_net(&model(LEVEL1_PEDESTRIAN))?.0),
                name => PedSpec::from_name(name)
                    .ok_or_else(|| anyhow::anyhow!("unknown pedestrian `{name}`"))?,
            };
            let recs = run_cell(&cell, &ped, &scenario, episodes, eval_seed, false)?;
            let st = stats(&cell.label, &ped.label(), &recs, scenario.dt);
            if json {
                println!("{}", serde_json::to_string(&st)?);
                return Ok(());
            }
            print!("{}", table(&[st]));
        }
        Command::Pedestrian => println!(
            "{}",
            pipeline::train_pedestrian(&cfg, &scenario, &opts)?.line()
        ),
        Command::Car => println!("{}", pipeline::train_car(&cfg, &scenario, &opts)?.line()),
        Command::Level2 { control_level0 } => println!(
            "{}",
            pipeline::train_level2(
                &cfg,
                &scenario,
                &model(LEVEL1_CAR),
                &model(LEVEL1_PEDESTRIAN),
                &opts,
                control_level0
            )?
            .line()
        ),
        Command::Buffer {
            level,
            episodes,
            max_windows,
            also,
            out,
        } => {
            anyhow::ensure!(level == 1 || level == 2, "--level must be 1 or 2");
            if let Some(e) = episodes {
                cfg.buffer.episodes = e;
            }
            if let Some(m) = max_windows {
                cfg.buffer.max_windows = m;
            }
            let (car, buffer) = match level {
                1 => (LEVEL1_CAR, COLA_BUFFER),
                _ => (LEVEL2_CAR, COLA_BUFFER_LEVEL2),
            };
            let file = out.unwrap_or_else(|| model(buffer).with_extension("safetensors"));
            let ped = model(LEVEL1_PEDESTRIAN);
            let ped = ped.with_extension("json").exists().then_some(ped);
            print_buffer(
                &pipeline::build_buffer(
                    &cfg,
                    &scenario,
                    level,
                    &model(car),
                    ped.as_deref(),
                    &file,
                    &also,
                    !cli.quiet,
                )?,
                &file,
            );
        }
        Command::Experiments {
            seeds,
            seeds_dir,
            episodes,
            validation_episodes,
            test_seed,
            validation_seed,
            alphas,
            rule_speeds,
            out,
            json,
        } => {
            use lkmrl_trainer::experiments as ex;
            anyhow::ensure!(
                validation_seed != test_seed,
                "the validation and test seeds must differ"
            );
            let setup = ex::Setup {
                scenario: scenario.clone(),
                seeds: ex::seed_models(&seeds_dir, &seeds),
                protocol: ex::Protocol {
                    episodes,
                    validation_episodes,
                    validation_seed,
                    test_seed,
                },
                alphas,
                rule_speeds,
                progress: !cli.quiet,
            };
            let t = Instant::now();
            let tuning = ex::tune(&setup)?;
            println!(
                "validation: rule car {} m/s, alpha {:e} / {:e}, {} actions, shipped seed {}",
                tuning.rule.target_speed,
                tuning.alpha_level1,
                tuning.alpha_level2,
                if tuning.greedy { "greedy" } else { "sampled" },
                tuning.shipped_seed
            );
            // The controls and the full buffer of the shipped seed.
            let shipped = seeds_dir.join(format!("seed{}", tuning.shipped_seed));
            let buffer = shipped.join(COLA_BUFFER).with_extension("safetensors");
            let kinds = [BufferKind::Pooled, BufferKind::Shuffled, BufferKind::Full];
            if kinds.iter().any(|k| !k.path(&buffer).exists()) {
                let mut seed_cfg = cfg.clone();
                seed_cfg.seed = tuning.shipped_seed;
                pipeline::build_buffer(
                    &seed_cfg,
                    &scenario,
                    1,
                    &shipped.join(LEVEL1_CAR),
                    Some(&shipped.join(LEVEL1_PEDESTRIAN)),
                    &buffer,
                    &kinds,
                    !cli.quiet,
                )?;
            }
            let results = ex::test(&setup, &tuning)?;
            let command = std::env::args().collect::<Vec<_>>().join(" ");
            let ctx = lkmrl_trainer::report::Context {
                results: &results,
                tuning: &tuning,
                protocol: &setup.protocol,
                seeds: &seeds,
                command: &command,
                seconds: t.elapsed().as_secs_f64(),
                dt: scenario.dt,
            };
            std::fs::create_dir_all(&out)?;
            println!("{}", lkmrl_trainer::report::mode1(&ctx, &out)?);
            println!("{}", lkmrl_trainer::report::mode2(&ctx, &out)?);
            std::fs::write(
                out.join("tuning.json"),
                serde_json::to_string_pretty(&tuning)? + "\n",
            )?;
            if let Some(file) = json {
                let typed = ex::TypedResults::new(&results, &tuning, &setup.protocol, &seeds);
                std::fs::write(&file, serde_json::to_string(&typed)? + "\n")
                    .with_context(|| format!("writing {}", file.display()))?;
            }
        }
        Command::Safety {
            episodes,
            eval_seed,
            buffer,
            alpha,
            out,
        } => {
            let o = lkmrl_trainer::experiments::SafetyOptions {
                models: cli.models.clone(),
                buffer: buffer.unwrap_or_else(|| model(COLA_BUFFER).with_extension("safetensors")),
                out,
                episodes,
                seed: eval_seed,
                alpha,
                rule: lkmrl_sim::RuleCarConfig::default(),
                command: std::env::args().collect::<Vec<_>>().join(" "),
            };
            let t = Instant::now();
            let rows = lkmrl_trainer::experiments::safety(&o, &scenario)?;
            println!(
                "{}",
                lkmrl_trainer::report::safety(&o, &rows, t.elapsed().as_secs_f64())?
            );
            let collisions = lkmrl_trainer::experiments::shielded_collisions(&rows);
            anyhow::ensure!(
                collisions == 0,
                "{collisions} collisions with the shield on: a bug to explain (see the report)"
            );
        }
        Command::Bench {
            steps,
            envs,
            rows,
            update_only,
        } => {
            for r in rows {
                let u = lkmrl_trainer::bench::update_cost(r, 500, 7)?;
                if update_only {
                    println!("{}", serde_json::to_string(&u)?);
                } else {
                    println!(
                        "batch {r}: gradient (fwd+bwd) {:.1} us, whole update (+ clip, Adam) {:.1} us",
                        u.gradient_us, u.update_us
                    );
                }
            }
            if update_only {
                return Ok(());
            }
            println!("| workers | envs/worker | env steps | updates | wall s | env steps/s | updates/s |");
            println!("| --- | --- | --- | --- | --- | --- | --- |");
            for e in envs {
                for w in [1, 2] {
                    let r = lkmrl_trainer::bench::throughput(w, e, steps, cfg.seed)?;
                    println!(
                        "| {} | {} | {} | {} | {:.1} | {:.0} | {:.0} |",
                        r.workers,
                        r.envs_per_worker,
                        r.env_steps,
                        r.updates,
                        r.wall_s,
                        r.steps_per_s,
                        r.updates_per_s
                    );
                }
            }
        }
        Command::All => {
            let exists = |name: &str| model(name).with_extension("json").exists();
            let skip = |name: &str| !cli.fresh && exists(name);
            enum Stage {
                Train(&'static str),
                Buffer(u32, &'static str, &'static str),
            }
            for stage in [
                Stage::Train(LEVEL1_PEDESTRIAN),
                Stage::Train(LEVEL1_CAR),
                Stage::Buffer(1, LEVEL1_CAR, COLA_BUFFER),
                Stage::Train(LEVEL2_CAR),
                Stage::Buffer(2, LEVEL2_CAR, COLA_BUFFER_LEVEL2),
                Stage::Train(LEVEL2_CONTROL_CAR),
            ] {
                let t = Instant::now();
                match stage {
                    Stage::Buffer(level, car, name) => {
                        let file = model(name).with_extension("safetensors");
                        if !cli.fresh && file.exists() {
                            println!("{name}: exists, kept (use --fresh to rebuild)");
                            continue;
                        }
                        let ped = model(LEVEL1_PEDESTRIAN);
                        print_buffer(
                            &pipeline::build_buffer(
                                &cfg,
                                &scenario,
                                level,
                                &model(car),
                                Some(&ped),
                                &file,
                                &[],
                                !cli.quiet,
                            )?,
                            &file,
                        );
                        println!("{name}: {:.1} s", t.elapsed().as_secs_f64());
                    }
                    Stage::Train(name) if skip(name) => {
                        println!("{name}: exists, kept (use --fresh to retrain)");
                    }
                    Stage::Train(name) => {
                        let report = match name {
                            LEVEL1_PEDESTRIAN => {
                                pipeline::train_pedestrian(&cfg, &scenario, &opts)?
                            }
                            LEVEL1_CAR => pipeline::train_car(&cfg, &scenario, &opts)?,
                            _ => pipeline::train_level2(
                                &cfg,
                                &scenario,
                                &model(LEVEL1_CAR),
                                &model(LEVEL1_PEDESTRIAN),
                                &opts,
                                name == LEVEL2_CONTROL_CAR,
                            )?,
                        };
                        println!("{}", report.line());
                    }
                }
            }
        }
    }
    println!("wall time: {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}

fn print_buffer(summaries: &[BufferSummary], file: &Path) {
    let size = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
    println!("{}: {:.2} MB", file.display(), size as f64 / 1e6);
    for s in summaries {
        println!(
            "  {}: {} episodes, {} windows, mean return {:.2}, collisions {:.0}%, |g| mean {:.3} max {:.3}",
            s.hypothesis,
            s.episodes,
            s.windows,
            s.mean_return,
            100.0 * s.collision_rate,
            s.mean_gradient_norm,
            s.max_gradient_norm
        );
    }
}
