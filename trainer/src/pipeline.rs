//! The level-k pipeline (SPEC §3): each stage trains one model with A3C
//! against fixed opponents and writes it in the agent crate's model format,
//! with its training curve (CSV + PNG).

use crate::a3c::curve::{plot_curve, read_curve_csv, write_curve_csv, CurveInfo};
use crate::a3c::{
    A3cConfig, A3cRun, Checkpointing, CurveRow, Learner, Opponents, OptimizerState, RunStats,
    TrainState,
};
use crate::buffer::BufferKind;
use crate::config::TrainConfig;
use crate::net;
use anyhow::{Context, Result};
use lkmrl_agent::{
    load_model, save_model, ActionSelection, ModelMeta, PolicyAgent, PolicyNet, Role,
};
use lkmrl_sim::{derive_seed, Agent, Level0Car, Level0Pedestrian, PedestrianType, ScenarioConfig};
use serde_json::{json, Map, Value};
use std::path::{Path, PathBuf};

/// Model names (file stems) of the hierarchy.
pub const LEVEL1_PEDESTRIAN: &str = "level1_pedestrian";
pub const LEVEL1_CAR: &str = "level1_car";
pub const LEVEL2_CAR: &str = "level2_car";
/// Control of the level-2 fine-tune: the same fine-tune (settings, seed,
/// episodes) against the level-0 mixture instead of the level-1 pedestrian.
pub const LEVEL2_CONTROL_CAR: &str = "level2_control_car";
pub const COLA_BUFFER: &str = "cola_buffer";
/// The level-2 car's COLA buffer (the paper's "level-2 meta car").
pub const COLA_BUFFER_LEVEL2: &str = "cola_buffer_level2";

/// Stream indices for [`derive_seed`] so every stage has its own seed.
pub mod stream {
    pub const PEDESTRIAN: u64 = 1;
    pub const CAR: u64 = 2;
    pub const BUFFER: u64 = 3;
    pub const LEVEL2: u64 = 4;
    pub const BUFFER_LEVEL2: u64 = 5;
}

/// Options shared by every stage run from the command line.
#[derive(Debug, Clone)]
pub struct StageOptions {
    pub out_dir: PathBuf,
    pub progress: bool,
    /// Continue from a checkpoint in `<out>/checkpoints/` if there is one.
    pub resume: bool,
}

/// What a finished stage reports.
#[derive(Debug, Clone)]
pub struct StageReport {
    pub name: String,
    pub stats: RunStats,
    pub final_row: Option<CurveRow>,
    pub converged: bool,
    pub lr: f64,
}

impl StageReport {
    pub fn line(&self) -> String {
        let r = self.final_row.as_ref();
        format!(
            "{}: {} episodes, {} steps, {} updates in {:.1} s ({:.0} steps/s); last block return {:.2}, collisions {:.1}%, lr {:e}{}",
            self.name,
            self.stats.episodes,
            self.stats.env_steps,
            self.stats.updates,
            self.stats.wall_s,
            self.stats.env_steps as f64 / self.stats.wall_s.max(1e-9),
            r.map_or(f32::NAN, |r| r.mean_return),
            r.map_or(f32::NAN, |r| 100.0 * r.collision_rate),
            self.lr,
            if self.converged { " (converged)" } else { "" }
        )
    }
}

/// The level-1 pedestrian as an opponent / hypothesis agent.
pub fn load_policy_agent(path: &Path, name: &str) -> Result<PolicyAgent> {
    let (net, _) = load_model(path).with_context(|| format!("loading model {}", path.display()))?;
    Ok(PolicyAgent::new(net, name, ActionSelection::Sample))
}

pub fn load_net(path: &Path) -> Result<(PolicyNet, ModelMeta)> {
    load_model(path).with_context(|| format!("loading model {}", path.display()))
}

/// The level-0 pedestrian types as boxed agents.
pub fn level0_pedestrians(scenario: &ScenarioConfig) -> Vec<Box<dyn Agent + Send>> {
    PedestrianType::ALL
        .iter()
        .map(|&t| Box::new(Level0Pedestrian::new(t, scenario)) as Box<dyn Agent + Send>)
        .collect()
}

struct StageSpec<'a> {
    name: &'a str,
    role: Role,
    level: u32,
    learner: Learner,
    opponent_names: Vec<String>,
    seed: u64,
    pipeline_seed: u64,
    a3c: &'a A3cConfig,
}

/// `<stem>.optim.json` of a model (its final Adam state).
pub fn optim_path(model: &Path) -> PathBuf {
    model.with_extension("optim.json")
}

fn run_stage(
    spec: StageSpec<'_>,
    scenario: &ScenarioConfig,
    init: Option<&PolicyNet>,
    init_optim: Option<OptimizerState>,
    opponents: &(dyn Fn(usize) -> Opponents + Sync),
    opts: &StageOptions,
    extra: Map<String, Value>,
) -> Result<StageReport> {
    std::fs::create_dir_all(&opts.out_dir)
        .with_context(|| format!("creating {}", opts.out_dir.display()))?;
    let ckpt_dir = opts.out_dir.join("checkpoints");
    std::fs::create_dir_all(&ckpt_dir)?;
    let ckpt_path = ckpt_dir.join(format!("{}.ckpt.json", spec.name));
    if !opts.resume && ckpt_path.exists() {
        std::fs::remove_file(&ckpt_path)?;
    }
    let norm = match init {
        Some(n) => *n.normalization(),
        None if spec.a3c.normalize_observations => net::scenario_normalization(scenario),
        None => lkmrl_agent::Normalization::identity(),
    };
    let mut state = match init {
        Some(n) => TrainState::new(
            n.actor_params().to_vec(),
            n.critic_params().to_vec(),
            spec.a3c.workers,
        ),
        None => {
            let (a, c) =
                net::init_actor_critic(derive_seed(spec.seed, 0), spec.a3c.actor_init_scale);
            TrainState::new(a, c, spec.a3c.workers)
        }
    };
    if let Some(o) = init_optim {
        state.actor_adam = o.actor_adam;
        state.critic_adam = o.critic_adam;
    }
    let run = A3cRun {
        cfg: spec.a3c,
        scenario,
        norm,
        learner: spec.learner,
        seed: spec.seed,
        label: spec.name.to_owned(),
        show_progress: opts.progress,
        checkpoint: Some(Checkpointing {
            path: ckpt_path.clone(),
        }),
    };
    let (state, stats) = run.train(state, opponents)?;

    let csv_name = format!("{}.curve.csv", spec.name);
    let csv = opts.out_dir.join(&csv_name);
    write_curve_csv(&csv, &state.curve)?;
    plot_curve(
        &opts.out_dir.join(format!("{}.curve.png", spec.name)),
        &CurveInfo {
            name: spec.name,
            learner: spec.learner,
            shielded: spec.learner == Learner::Car && spec.a3c.shield.is_some(),
        },
        &read_curve_csv(&csv)?,
    )?;

    let mut training = Map::new();
    training.insert("algorithm".into(), json!("a3c"));
    training.insert("a3c".into(), serde_json::to_value(spec.a3c)?);
    training.insert("opponents".into(), json!(spec.opponent_names));
    training.insert("episodes".into(), json!(state.episodes));
    training.insert("env_steps".into(), json!(state.env_steps));
    training.insert("updates".into(), json!(state.updates));
    training.insert("wall_s".into(), json!(state.wall_s_before));
    training.insert("final_lr".into(), json!(state.lr(spec.a3c)));
    training.insert("converged".into(), json!(state.converged));
    training.insert("scenario".into(), serde_json::to_value(scenario)?);
    training.insert("trainer_version".into(), json!(env!("CARGO_PKG_VERSION")));
    // The seed of the whole pipeline run (`lkmrl-train --seed N all`); the
    // model's own `seed` is this stage's, derived from it.
    training.insert("pipeline_seed".into(), json!(spec.pipeline_seed));
    training.extend(extra);
    let mut meta = ModelMeta::new(spec.name, spec.role, spec.level, spec.seed, training);
    meta.curve = Some(csv_name);
    // The optimiser state before the model (whose sidecar marks the stage
    // done for a rerun), each written to a sibling file and renamed: a kill
    // while saving leaves the stage to redo, never half a stage.
    let optim = OptimizerState {
        actor_adam: state.actor_adam.clone(),
        critic_adam: state.critic_adam.clone(),
    };
    let optim_file = optim_path(&opts.out_dir.join(spec.name));
    let optim_tmp = optim_file.with_extension("tmp");
    std::fs::write(&optim_tmp, serde_json::to_vec(&optim)?)
        .and_then(|()| std::fs::rename(&optim_tmp, &optim_file))
        .with_context(|| format!("writing {}", optim_file.display()))?;
    let net = state.policy_net(norm);
    save_model(opts.out_dir.join(spec.name), &net, &meta)
        .with_context(|| format!("saving model {}", spec.name))?;
    let _ = std::fs::remove_file(&ckpt_path);
    Ok(StageReport {
        name: spec.name.to_owned(),
        stats,
        final_row: state.curve.last().cloned(),
        converged: state.converged,
        lr: state.lr(spec.a3c),
    })
}

/// Level-1 pedestrian vs the level-0 car (pedestrian reward).
pub fn train_pedestrian(
    cfg: &TrainConfig,
    scenario: &ScenarioConfig,
    opts: &StageOptions,
) -> Result<StageReport> {
    let spec = StageSpec {
        name: LEVEL1_PEDESTRIAN,
        role: Role::Pedestrian,
        level: 1,
        learner: Learner::Pedestrian,
        opponent_names: vec!["level0_car".into()],
        seed: derive_seed(cfg.seed, stream::PEDESTRIAN),
        pipeline_seed: cfg.seed,
        a3c: &cfg.pedestrian,
    };
    let factory = |_w: usize| {
        Opponents::uniform(vec![
            Box::new(Level0Car::new(scenario)) as Box<dyn Agent + Send>
        ])
    };
    run_stage(spec, scenario, None, None, &factory, opts, Map::new())
}

/// Level-1 car (vanilla A3C) vs the mixture of level-0 types 1–3, one
/// drawn uniformly per episode.
pub fn train_car(
    cfg: &TrainConfig,
    scenario: &ScenarioConfig,
    opts: &StageOptions,
) -> Result<StageReport> {
    let spec = StageSpec {
        name: LEVEL1_CAR,
        role: Role::Car,
        level: 1,
        learner: Learner::Car,
        opponent_names: PedestrianType::ALL
            .iter()
            .map(|t| t.name().to_owned())
            .collect(),
        seed: derive_seed(cfg.seed, stream::CAR),
        pipeline_seed: cfg.seed,
        a3c: &cfg.car,
    };
    let factory = |_w: usize| Opponents::uniform(level0_pedestrians(scenario));
    run_stage(spec, scenario, None, None, &factory, opts, Map::new())
}

/// Level-2 car: the level-1 car fine-tuned against level-1 pedestrians.
/// `control_level0`: the same fine-tune (same settings and seed) against the
/// level-1 car's own opponents, the level-0 mixture, written as
/// [`LEVEL2_CONTROL_CAR`]: it separates the effect of the fine-tune's
/// settings from that of training against the level-1 pedestrian.
pub fn train_level2(
    cfg: &TrainConfig,
    scenario: &ScenarioConfig,
    base: &Path,
    pedestrian: &Path,
    opts: &StageOptions,
    control_level0: bool,
) -> Result<StageReport> {
    let (base_net, _) = load_net(base)?;
    let ped = load_policy_agent(pedestrian, LEVEL1_PEDESTRIAN)?;
    let opponent_names = if control_level0 {
        PedestrianType::ALL
            .iter()
            .map(|t| t.name().to_owned())
            .collect()
    } else {
        vec![LEVEL1_PEDESTRIAN.into()]
    };
    let spec = StageSpec {
        name: if control_level0 {
            LEVEL2_CONTROL_CAR
        } else {
            LEVEL2_CAR
        },
        role: Role::Car,
        level: if control_level0 { 1 } else { 2 },
        learner: Learner::Car,
        opponent_names,
        seed: derive_seed(cfg.seed, stream::LEVEL2),
        pipeline_seed: cfg.seed,
        a3c: &cfg.level2,
    };
    let factory = |_w: usize| {
        if control_level0 {
            Opponents::uniform(level0_pedestrians(scenario))
        } else {
            Opponents::uniform(vec![Box::new(ped.clone()) as Box<dyn Agent + Send>])
        }
    };
    let mut extra = Map::new();
    extra.insert("fine_tuned_from".into(), json!(base.display().to_string()));
    let init_optim = if cfg.level2.carry_optimizer_state {
        let f = optim_path(base);
        let text = std::fs::read_to_string(&f).with_context(|| {
            format!(
                "reading {} (carry_optimizer_state needs the base stage's optimiser state)",
                f.display()
            )
        })?;
        let o: OptimizerState =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", f.display()))?;
        extra.insert(
            "optimizer_state_from".into(),
            json!(f.display().to_string()),
        );
        Some(o)
    } else {
        None
    };
    run_stage(
        spec,
        scenario,
        Some(&base_net),
        init_optim,
        &factory,
        opts,
        extra,
    )
}

/// Redraws `<model>.curve.png` from a trained model's stored curve
/// (`<model>.curve.csv`, named in its sidecar) without training: the
/// learner from the sidecar's role, the shield from its A3C configuration.
/// Returns the PNG's path.
pub fn replot_curve(model: &Path) -> Result<PathBuf> {
    let (_, meta) = load_net(model)?;
    let dir = model.parent().unwrap_or(Path::new("."));
    let csv =
        dir.join(meta.curve.as_deref().with_context(|| {
            format!("{}: the sidecar names no training curve", model.display())
        })?);
    let a3c: A3cConfig =
        serde_json::from_value(meta.training.get("a3c").cloned().with_context(|| {
            format!("{}: no A3C configuration in the sidecar", model.display())
        })?)
        .with_context(|| format!("{}: the sidecar's A3C configuration", model.display()))?;
    let learner = match meta.role {
        Role::Car => Learner::Car,
        Role::Pedestrian => Learner::Pedestrian,
    };
    let png = dir.join(format!("{}.curve.png", meta.name));
    plot_curve(
        &png,
        &CurveInfo {
            name: &meta.name,
            learner,
            shielded: learner == Learner::Car && a3c.shield.is_some(),
        },
        &read_curve_csv(&csv)?,
    )?;
    Ok(png)
}

/// The hypotheses of the COLA buffer: the three level-0 types and, when its
/// model is given, the level-1 pedestrian (names as the belief filter's).
pub fn buffer_hypotheses(
    scenario: &ScenarioConfig,
    level1_pedestrian: Option<PolicyAgent>,
) -> Vec<crate::buffer::BufferHypothesis> {
    let mut out: Vec<crate::buffer::BufferHypothesis> = PedestrianType::ALL
        .iter()
        .map(|&t| {
            let s = scenario.clone();
            crate::buffer::BufferHypothesis {
                name: t.name().to_owned(),
                make: Box::new(move || {
                    Box::new(Level0Pedestrian::new(t, &s)) as Box<dyn Agent + Send>
                }),
            }
        })
        .collect();
    if let Some(p) = level1_pedestrian {
        out.push(crate::buffer::BufferHypothesis {
            name: lkmrl_agent::LEVEL1_HYPOTHESIS.to_owned(),
            make: Box::new(move || Box::new(p.clone()) as Box<dyn Agent + Send>),
        });
    }
    out
}

/// `buffer` stage: the gradients of the level-`level` car (`base`, trained
/// with `cfg.car` for level 1, `cfg.level2` for level 2) against every
/// hypothesis, written to `file` and, for the other `kinds`, next to it.
#[allow(clippy::too_many_arguments)]
pub fn build_buffer(
    cfg: &TrainConfig,
    scenario: &ScenarioConfig,
    level: u32,
    base: &Path,
    pedestrian: Option<&Path>,
    file: &Path,
    kinds: &[BufferKind],
    progress: bool,
) -> Result<Vec<crate::buffer::BufferSummary>> {
    let (net, meta) = load_net(base)?;
    let ped = pedestrian
        .map(|p| load_policy_agent(p, LEVEL1_PEDESTRIAN))
        .transpose()?;
    let hyps = buffer_hypotheses(scenario, ped);
    if let Some(dir) = file.parent() {
        std::fs::create_dir_all(dir)?;
    }
    let (a3c, seed_stream) = match level {
        1 => (&cfg.car, stream::BUFFER),
        _ => (&cfg.level2, stream::BUFFER_LEVEL2),
    };
    crate::buffer::build_and_save(&crate::buffer::BufferJob {
        base: &net,
        source_model: &meta.name,
        hypotheses: &hyps,
        scenario,
        cfg: &cfg.buffer,
        a3c,
        seed: derive_seed(cfg.seed, seed_stream),
        out: file,
        kinds,
        progress,
    })
}

/// One stage of the level-k hierarchy (`lkmrl-train all` runs
/// [`HIERARCHY`] in order).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Level-1 pedestrian vs the level-0 car.
    Pedestrian,
    /// Level-1 car (vanilla A3C) vs the level-0 mixture.
    Car,
    /// The COLA buffer of the level-`level` car.
    Buffer { level: u32 },
    /// The level-1 car fine-tuned vs the level-1 pedestrian.
    Level2,
    /// The same fine-tune vs the level-0 mixture (the control).
    Level2Control,
}

/// The whole hierarchy, each stage after the stages whose outputs it reads.
pub const HIERARCHY: [Stage; 6] = [
    Stage::Pedestrian,
    Stage::Car,
    Stage::Buffer { level: 1 },
    Stage::Level2,
    Stage::Buffer { level: 2 },
    Stage::Level2Control,
];

impl Stage {
    /// The file stem the stage writes into the models folder.
    pub fn output(self) -> &'static str {
        match self {
            Stage::Pedestrian => LEVEL1_PEDESTRIAN,
            Stage::Car => LEVEL1_CAR,
            Stage::Buffer { level: 1 } => COLA_BUFFER,
            Stage::Buffer { .. } => COLA_BUFFER_LEVEL2,
            Stage::Level2 => LEVEL2_CAR,
            Stage::Level2Control => LEVEL2_CONTROL_CAR,
        }
    }

    /// The stems of the models the stage reads.
    pub fn inputs(self) -> &'static [&'static str] {
        match self {
            Stage::Pedestrian | Stage::Car => &[],
            Stage::Buffer { level: 1 } => &[LEVEL1_CAR, LEVEL1_PEDESTRIAN],
            Stage::Buffer { .. } => &[LEVEL2_CAR, LEVEL1_PEDESTRIAN],
            Stage::Level2 | Stage::Level2Control => &[LEVEL1_CAR, LEVEL1_PEDESTRIAN],
        }
    }

    /// The file whose presence means the stage is done.
    pub fn output_file(self, models: &Path) -> PathBuf {
        let stem = models.join(self.output());
        match self {
            Stage::Buffer { .. } => stem.with_extension("safetensors"),
            _ => stem.with_extension("json"),
        }
    }

    /// Runs the stage with `cfg` into `opts.out_dir`; returns its report
    /// lines.
    pub fn run(
        self,
        cfg: &TrainConfig,
        scenario: &ScenarioConfig,
        opts: &StageOptions,
    ) -> Result<String> {
        let model = |name: &str| opts.out_dir.join(name);
        Ok(match self {
            Stage::Pedestrian => train_pedestrian(cfg, scenario, opts)?.line(),
            Stage::Car => train_car(cfg, scenario, opts)?.line(),
            Stage::Level2 | Stage::Level2Control => train_level2(
                cfg,
                scenario,
                &model(LEVEL1_CAR),
                &model(LEVEL1_PEDESTRIAN),
                opts,
                self == Stage::Level2Control,
            )?
            .line(),
            Stage::Buffer { level } => {
                let file = self.output_file(&opts.out_dir);
                let summaries = build_buffer(
                    cfg,
                    scenario,
                    level,
                    &model(self.inputs()[0]),
                    Some(&model(LEVEL1_PEDESTRIAN)),
                    &file,
                    &[],
                    opts.progress,
                )?;
                buffer_report(&summaries, &file)
            }
        })
    }
}

/// What `lkmrl-train buffer` prints: the file's size and each hypothesis'
/// figures.
pub fn buffer_report(summaries: &[crate::buffer::BufferSummary], file: &Path) -> String {
    use std::fmt::Write as _;
    let size = std::fs::metadata(file).map(|m| m.len()).unwrap_or(0);
    let mut s = format!("{}: {:.2} MB\n", file.display(), size as f64 / 1e6);
    for b in summaries {
        let _ = writeln!(
            s,
            "  {}: {} episodes, {} windows, mean return {:.2}, collisions {:.0}%, |g| mean {:.3} max {:.3}",
            b.hypothesis,
            b.episodes,
            b.windows,
            b.mean_return,
            100.0 * b.collision_rate,
            b.mean_gradient_norm,
            b.max_gradient_norm
        );
    }
    s.trim_end().to_string()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every stage comes after the stages that write what it reads, and no
    /// two stages write the same file.
    #[test]
    fn the_hierarchy_runs_each_stage_after_its_inputs() {
        let mut written: Vec<&str> = Vec::new();
        for stage in HIERARCHY {
            for input in stage.inputs() {
                assert!(
                    written.contains(input),
                    "{stage:?} reads {input} before any stage writes it"
                );
            }
            assert!(!written.contains(&stage.output()), "{stage:?} twice");
            written.push(stage.output());
        }
        assert_eq!(
            written,
            [
                LEVEL1_PEDESTRIAN,
                LEVEL1_CAR,
                COLA_BUFFER,
                LEVEL2_CAR,
                COLA_BUFFER_LEVEL2,
                LEVEL2_CONTROL_CAR
            ]
        );
    }

    #[test]
    fn a_stage_is_done_when_its_file_exists() {
        let m = Path::new("m");
        assert_eq!(Stage::Car.output_file(m), Path::new("m/level1_car.json"));
        assert_eq!(
            Stage::Buffer { level: 2 }.output_file(m),
            Path::new("m/cola_buffer_level2.safetensors")
        );
    }
}
