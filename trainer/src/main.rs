//! `lkmrl-train`: the level-k training pipeline and the paper's experiments.
//! A parser only: every command is a function of `lkmrl_trainer::commands`.

use anyhow::Result;
use clap::{Parser, Subcommand};
use lkmrl_trainer::commands::{
    self, AutowareValidationArgs, BenchArgs, BufferArgs, EvaluateArgs, ExperimentsArgs,
    ProtocolArgs, SafetyArgs, ScenesArgs, Session,
};
use lkmrl_trainer::pipeline::Stage;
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
    Evaluate(EvaluateArgs),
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
    Buffer(BufferArgs),
    /// The paper's experiments on the multi-seed pipeline → docs/results/
    /// mode1.md, mode2.md (+ PNGs, tuning.json): every choice on the
    /// validation seeds, the test seeds once. Needs `lkmrl-train --seed N
    /// --models <seeds-dir>/seed<N> all` for each seed first.
    Experiments(ExperimentsArgs),
    /// The safety experiment: every car with and without the safety shield
    /// against the level-0 types, the level-1 pedestrian and unseen
    /// (adversarial, random, scripted) pedestrians → docs/results/safety.md.
    /// Fails when a shielded car collides.
    Safety(SafetyArgs),
    /// The standard pedestrian test protocol: every scenario of scenarios/
    /// (Euro NCAP AEB VRU, UN R152-style) at each car test speed, the rule,
    /// Autoware-style and learned cars shielded (and not, for comparison)
    /// → docs/results/protocol.md (+ PNGs). A refused scenario file or test
    /// speed exits with status 2.
    Protocol(ProtocolArgs),
    /// The Autoware-style car's target speed and no-stop deceleration,
    /// chosen on the validation seeds of the paper's mixture →
    /// docs/results/autoware_validation.md.
    AutowareValidation(AutowareValidationArgs),
    /// Street scenes: every car, shielded, on random streets of 1, 2, 4 and
    /// 8 pedestrians without and with parked vans (and a pedestrian hidden
    /// behind one) → docs/results/scenes.md (+ PNGs, scenes.json). The
    /// learned cars' combination rule is chosen on the validation seeds;
    /// the test seeds are played once. Fails when a shielded car collides.
    Scenes(ScenesArgs),
    /// Training throughput: env steps/s and updates/s for 1 and 2 workers.
    Bench(BenchArgs),
    /// The whole hierarchy: pedestrian, car, its buffer, level2, its buffer, level2 control (existing models are kept unless --fresh).
    All,
    /// Redraws trained models' training-curve PNGs from their stored curves
    /// (`<model>.curve.csv`), without training.
    PlotCurve {
        /// Model stems, e.g. models/level1_car.
        #[arg(required = true)]
        models: Vec<PathBuf>,
    },
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let t0 = Instant::now();
    let out = &mut std::io::stdout();
    let command_line = std::env::args().collect::<Vec<_>>().join(" ");
    let session = || {
        Session::new(
            &cli.config,
            cli.seed,
            cli.models.clone(),
            cli.quiet,
            cli.fresh,
        )
    };
    match &cli.command {
        Command::PlotCurve { models } => return commands::plot_curves(models, out),
        Command::Pedestrian => commands::stage(&session()?, Stage::Pedestrian, out)?,
        Command::Car => commands::stage(&session()?, Stage::Car, out)?,
        Command::Level2 { control_level0 } => {
            let stage = if *control_level0 {
                Stage::Level2Control
            } else {
                Stage::Level2
            };
            commands::stage(&session()?, stage, out)?
        }
        Command::All => commands::all(&session()?, out)?,
        Command::Evaluate(a) => return commands::evaluate(&session()?, a, out),
        Command::Buffer(a) => commands::buffer(&session()?, a, out)?,
        Command::Experiments(a) => commands::experiments(&session()?, a, &command_line, out)?,
        Command::Safety(a) => commands::safety(&session()?, a, &command_line, out)?,
        Command::Protocol(a) => {
            if let Err(e) = commands::protocol(&session()?, a, &command_line, out) {
                if e.downcast_ref::<lkmrl_sim::ConfigError>().is_some() {
                    eprintln!("error: {e:#}");
                    std::process::exit(2);
                }
                return Err(e);
            }
        }
        Command::AutowareValidation(a) => {
            commands::autoware_validation(&session()?, a, &command_line, out)?
        }
        Command::Scenes(a) => commands::scenes(&session()?, a, &command_line, out)?,
        Command::Bench(a) if a.update_only => return commands::bench(&session()?, a, out),
        Command::Bench(a) => commands::bench(&session()?, a, out)?,
    }
    println!("wall time: {:.1} s", t0.elapsed().as_secs_f64());
    Ok(())
}
