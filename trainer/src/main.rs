//! `lkmrl-train`: the level-k training pipeline and the paper's experiments.

use anyhow::Result;
use clap::{Parser, Subcommand};
use lkmrl_trainer::buffer::BufferSummary;
use lkmrl_trainer::config::TrainConfig;
use lkmrl_trainer::pipeline::{
    self, StageOptions, COLA_BUFFER, LEVEL1_CAR, LEVEL1_PEDESTRIAN, LEVEL2_CAR, LEVEL2_CONTROL_CAR,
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
    /// Level-1 car (vanilla A3C baseline) vs the mixture of level-0 types 1–3.
    Car,
    /// Level-2 car: the level-1 car fine-tuned vs level-1 pedestrians.
    Level2 {
        /// The control instead (`level2_control_car`): the same fine-tune
        /// against the level-0 mixture (the level-1 car's own opponents).
        #[arg(long)]
        control_level0: bool,
    },
    /// COLA gradient buffer of the level-1 car per hypothesis (level-0 types 1-3, level-1 pedestrian).
    Buffer {
        /// Stored episodes per hypothesis (overrides the config).
        #[arg(long)]
        episodes: Option<usize>,
        /// Windows kept per episode (overrides the config).
        #[arg(long)]
        max_windows: Option<usize>,
        /// Output file (default: <models>/cola_buffer.safetensors).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// The paper's experiments through the agent crate: mode 1 and/or mode 2 → docs/results.
    Eval {
        /// 1, 2 or both (default).
        #[arg(long)]
        mode: Option<u32>,
        /// Episodes per cell.
        #[arg(long, default_value_t = 1000)]
        episodes: usize,
        /// Evaluation seed (fixed episode seeds).
        #[arg(long, default_value_t = 2024)]
        eval_seed: u64,
        /// COLA gradient buffer (default: <models>/cola_buffer.safetensors).
        #[arg(long)]
        buffer: Option<PathBuf>,
        /// Validation seed of the α sweep (must differ from --eval-seed).
        #[arg(long, default_value_t = 1013)]
        validation_seed: u64,
        /// COLA step sizes to try in mode 1 on the validation seeds (comma
        /// separated); the best is then reported on the evaluation seeds.
        #[arg(long, value_delimiter = ',')]
        alpha_sweep: Vec<f32>,
        /// A second COLA buffer (e.g. larger) to compare in mode 1.
        #[arg(long)]
        extra_buffer: Option<PathBuf>,
        /// Output directory of the reports and plots.
        #[arg(long, default_value = "docs/results")]
        out: PathBuf,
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
    },
    /// The whole hierarchy: pedestrian, car, buffer, level2, level2 control (existing models are kept unless --fresh).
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
            episodes,
            max_windows,
            out,
        } => {
            if let Some(e) = episodes {
                cfg.buffer.episodes = e;
            }
            if let Some(m) = max_windows {
                cfg.buffer.max_windows = m;
            }
            let file = out.unwrap_or_else(|| model(COLA_BUFFER).with_extension("safetensors"));
            let ped = model(LEVEL1_PEDESTRIAN);
            let ped = ped.with_extension("json").exists().then_some(ped);
            print_buffer(
                &pipeline::build_buffer(
                    &cfg,
                    &scenario,
                    &model(LEVEL1_CAR),
                    ped.as_deref(),
                    &file,
                )?,
                &file,
            );
        }
        Command::Eval {
            mode,
            episodes,
            eval_seed,
            buffer,
            validation_seed,
            alpha_sweep,
            extra_buffer,
            out,
        } => {
            let o = lkmrl_trainer::experiments::EvalOptions {
                models: cli.models.clone(),
                buffer: buffer.unwrap_or_else(|| model(COLA_BUFFER).with_extension("safetensors")),
                out,
                episodes,
                seed: eval_seed,
                validation_seed,
                alpha_sweep,
                extra_buffer,
                command: std::env::args().collect::<Vec<_>>().join(" "),
            };
            if mode.is_none_or(|m| m == 1) {
                println!("{}", lkmrl_trainer::experiments::mode1(&o, &scenario)?);
            }
            if mode.is_none_or(|m| m == 2) {
                println!("{}", lkmrl_trainer::experiments::mode2(&o, &scenario)?);
            }
        }
        Command::Safety {
            episodes,
            eval_seed,
            buffer,
            out,
        } => {
            let o = lkmrl_trainer::safety::SafetyOptions {
                models: cli.models.clone(),
                buffer: buffer.unwrap_or_else(|| model(COLA_BUFFER).with_extension("safetensors")),
                out,
                episodes,
                seed: eval_seed,
                command: std::env::args().collect::<Vec<_>>().join(" "),
            };
            let t = Instant::now();
            let rows = lkmrl_trainer::safety::run(&o, &scenario)?;
            println!(
                "{}",
                lkmrl_trainer::safety::report(&o, &rows, t.elapsed().as_secs_f64())?
            );
            let collisions = lkmrl_trainer::safety::shielded_collisions(&rows);
            anyhow::ensure!(
                collisions == 0,
                "{collisions} collisions with the shield on: a bug to explain (see the report)"
            );
        }
        Command::Bench { steps, envs } => {
            for rows in [10, 40] {
                println!(
                    "gradient (fwd+bwd, batch {rows}): {:.1} us",
                    lkmrl_trainer::bench::gradient_cost_us(rows, 2000)?
                );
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
            for (name, stage) in [
                (LEVEL1_PEDESTRIAN, 0),
                (LEVEL1_CAR, 1),
                (COLA_BUFFER, 2),
                (LEVEL2_CAR, 3),
                (LEVEL2_CONTROL_CAR, 4),
            ] {
                let t = Instant::now();
                if stage == 2 {
                    let file = model(COLA_BUFFER).with_extension("safetensors");
                    if !cli.fresh && file.exists() {
                        println!("{name}: exists, kept (use --fresh to rebuild)");
                    } else {
                        let ped = model(LEVEL1_PEDESTRIAN);
                        print_buffer(
                            &pipeline::build_buffer(
                                &cfg,
                                &scenario,
                                &model(LEVEL1_CAR),
                                Some(&ped),
                                &file,
                            )?,
                            &file,
                        );
                        println!("{name}: {:.1} s", t.elapsed().as_secs_f64());
                    }
                    continue;
                }
                if skip(name) {
                    println!("{name}: exists, kept (use --fresh to retrain)");
                    continue;
                }
                let report = match stage {
                    0 => pipeline::train_pedestrian(&cfg, &scenario, &opts)?,
                    1 => pipeline::train_car(&cfg, &scenario, &opts)?,
                    _ => pipeline::train_level2(
                        &cfg,
                        &scenario,
                        &model(LEVEL1_CAR),
                        &model(LEVEL1_PEDESTRIAN),
                        &opts,
                        stage == 4,
                    )?,
                };
                println!("{}", report.line());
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
