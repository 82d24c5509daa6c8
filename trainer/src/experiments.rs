//! Mode 1 and mode 2 of the paper (Section IV), written to
//! `docs/results/mode{1,2}.md` with PNG plots.

use crate::eval::{
    car_speed_profile, plot_bars, plot_ped_speed, plot_speed, run_cell, stats, table, CarCell,
    CarSpec, CellStats, EpisodeRecord, PedSpec, SpeedLines,
};
use crate::pipeline::{load_net, LEVEL1_CAR, LEVEL1_PEDESTRIAN, LEVEL2_CAR, LEVEL2_CONTROL_CAR};
use anyhow::{Context, Result};
use lkmrl_agent::{ColaConfig, GradientBuffer};
use lkmrl_sim::{PedestrianType, ScenarioConfig};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

pub struct EvalOptions {
    pub models: PathBuf,
    pub buffer: PathBuf,
    pub out: PathBuf,
    pub episodes: usize,
    /// Held-out evaluation seed (fixed episode seeds of every reported cell).
    pub seed: u64,
    /// Validation seed: the α sweep runs on these episodes only, never on
    /// the evaluation ones.
    pub validation_seed: u64,
    /// COLA step sizes to try on the validation seeds, besides the default α.
    pub alpha_sweep: Vec<f32>,
    /// A second (e.g. larger, uncommitted) buffer to compare on the held-out
    /// seeds at the default and the validated α.
    pub extra_buffer: Option<PathBuf>,
    /// The command line, for the report.
    pub command: String,
}

pub const A3C: &str = "A3C (level-1 car)";

/// Difference `a - b` of two means with its 95 % half-width.
fn mean_diff(a: &CellStats, b: &CellStats) -> (f64, f64) {
    let se = |c: &CellStats| c.mean_reward_ci / 1.96;
    (
        a.mean_reward - b.mean_reward,
        1.96 * (se(a).powi(2) + se(b).powi(2)).sqrt(),
    )
}

/// Difference of collision rates `a - b` with a 95 % normal half-width.
fn rate_diff(a: &CellStats, b: &CellStats) -> (f64, f64) {
    let v = |c: &CellStats| c.collision_rate * (1.0 - c.collision_rate) / c.episodes.max(1) as f64;
    (
        a.collision_rate - b.collision_rate,
        1.96 * (v(a) + v(b)).sqrt(),
    )
}

fn verdict(diff: f64, half: f64, better_if_positive: bool) -> &'static str {
    let signed = if better_if_positive { diff } else { -diff };
    if diff.abs() <= half {
        "not significant (95% interval contains 0)"
    } else if signed > 0.0 {
        "HOLDS"
    } else {
        "FAILS (significantly the other way)"
    }
}

fn claim_lines(better: &CellStats, worse: &CellStats, what: &str) -> String {
    let mut s = String::new();
    let (d, h) = mean_diff(better, worse);
    let _ = writeln!(
        s,
        "- higher mean reward ({what}): {:.2} vs {:.2}, difference {:+.2} ± {:.2} → **{}**",
        better.mean_reward,
        worse.mean_reward,
        d,
        h,
        verdict(d, h, true)
    );
    let _ = writeln!(
        s,
        "- lower variance: std {:.2} vs {:.2} → **{}**",
        better.std_reward,
        worse.std_reward,
        if better.std_reward < worse.std_reward {
            "HOLDS"
        } else if better.std_reward == worse.std_reward {
            "no difference"
        } else {
            "FAILS"
        }
    );
    let (d, h) = rate_diff(better, worse);
    let _ = writeln!(
        s,
        "- lower collision rate: {:.2}% [{:.2}, {:.2}] vs {:.2}% [{:.2}, {:.2}], difference {:+.2} ± {:.2} points → **{}**",
        100.0 * better.collision_rate,
        100.0 * better.collision_ci.0,
        100.0 * better.collision_ci.1,
        100.0 * worse.collision_rate,
        100.0 * worse.collision_ci.0,
        100.0 * worse.collision_ci.1,
        100.0 * d,
        100.0 * h,
        verdict(d, h, false)
    );
    match (
        better.time_to_destination,
        worse.time_to_destination,
        better.time_to_destination_ci,
        worse.time_to_destination_ci,
    ) {
        (Some(a), Some(b), Some(ca), Some(cb)) => {
            let h = (ca * ca + cb * cb).sqrt();
            let _ = writeln!(
                s,
                "- earlier arrival: {:.2} s vs {:.2} s, difference {:+.2} ± {:.2} s → **{}**",
                a,
                b,
                a - b,
                h,
                verdict(a - b, h, false)
            );
        }
        _ => {
            let _ = writeln!(s, "- earlier arrival: no arrivals in one of the cells");
        }
    }
    s
}

fn find<'a>(cells: &'a [CellStats], car: &str, ped: &str) -> &'a CellStats {
    cells
        .iter()
        .find(|c| c.car == car && c.pedestrian == ped)
        .expect("cell exists")
}

fn rel(out: &Path, file: &str) -> String {
    let _ = out;
    file.to_owned()
}

/// COLA car label.
fn cola_label(oracle: bool, alpha: f32, validated: bool, tag: &str) -> String {
    format!(
        "COLA {} belief ({}α = {alpha:e}{tag})",
        if oracle { "oracle" } else { "inferred" },
        if validated { "validated " } else { "" }
    )
}

/// Mode 1: level-1 car, A3C vs COLA, against each level-0 type and their mixture.
pub fn mode1(o: &EvalOptions, scenario: &ScenarioConfig) -> Result<String> {
    let t0 = Instant::now();
    anyhow::ensure!(
        o.validation_seed != o.seed,
        "the validation seed must differ from the evaluation seed"
    );
    let (car, car_meta) = load_net(&o.models.join(LEVEL1_CAR))?;
    let (ped1, _) = load_net(&o.models.join(LEVEL1_PEDESTRIAN))?;
    let load_buffer =
        |p: &Path| GradientBuffer::load(p).with_context(|| format!("loading {}", p.display()));
    let buffer = Arc::new(load_buffer(&o.buffer)?);
    let cola = |name: &str, oracle: bool, alpha: f32, buffer: &Arc<GradientBuffer>| {
        CarCell::new(
            name,
            CarSpec::Cola {
                net: Box::new(car.clone()),
                level1: Some(Box::new(ped1.clone())),
                buffer: buffer.clone(),
                config: ColaConfig {
                    alpha,
                    ..ColaConfig::default()
                },
                oracle,
            },
        )
    };
    let a3c = CarCell::new(A3C, CarSpec::Network(Box::new(car.clone())));
    let alpha0 = ColaConfig::default().alpha;
    let run = |c: &CarCell,
               p: &PedSpec,
               seed: u64,
               what: &str|
     -> Result<(CellStats, Vec<EpisodeRecord>)> {
        let recs = run_cell(c, p, scenario, o.episodes, seed, true)?;
        let st = stats(&c.label, &p.label(), &recs, scenario.dt);
        eprintln!(
            "mode1 {what} {} vs {}: reward {:.2}, collisions {:.2}%",
            st.car,
            st.pedestrian,
            st.mean_reward,
            100.0 * st.collision_rate
        );
        Ok((st, recs))
    };

    // 1. α on the validation seeds (mixture), chosen by COLA-oracle mean reward.
    let mut alphas: Vec<f32> = o.alpha_sweep.clone();
    alphas.push(alpha0);
    alphas.sort_by(f32::total_cmp);
    alphas.dedup();
    let mut validation = Vec::new();
    let mut selected = alpha0;
    if !o.alpha_sweep.is_empty() {
        validation.push(run(&a3c, &PedSpec::Mixture, o.validation_seed, "validation")?.0);
        let mut best = f64::NEG_INFINITY;
        for &alpha in &alphas {
            for oracle in [true, false] {
                let c = cola(
                    &cola_label(oracle, alpha, false, ""),
                    oracle,
                    alpha,
                    &buffer,
                );
                let st = run(&c, &PedSpec::Mixture, o.validation_seed, "validation")?.0;
                if oracle && st.mean_reward > best {
                    best = st.mean_reward;
                    selected = alpha;
                }
                validation.push(st);
            }
        }
    }

    // 2. The held-out evaluation.
    let mut cars = vec![
        a3c.clone(),
        cola(
            &cola_label(true, alpha0, false, ", paper"),
            true,
            alpha0,
            &buffer,
        ),
        cola(
            &cola_label(false, alpha0, false, ", paper"),
            false,
            alpha0,
            &buffer,
        ),
    ];
    if selected != alpha0 {
        cars.push(cola(
            &cola_label(true, selected, true, ""),
            true,
            selected,
            &buffer,
        ));
        cars.push(cola(
            &cola_label(false, selected, true, ""),
            false,
            selected,
            &buffer,
        ));
    }
    let peds: Vec<PedSpec> = PedestrianType::ALL
        .iter()
        .map(|&t| PedSpec::Level0(t))
        .chain([PedSpec::Mixture])
        .collect();
    let mut cells = Vec::new();
    let mut records: Vec<(String, String, Vec<EpisodeRecord>)> = Vec::new();
    for c in &cars {
        for p in &peds {
            let (st, recs) = run(c, p, o.seed, "held-out")?;
            cells.push(st);
            records.push((c.label.clone(), p.label(), recs));
        }
    }

    // 3. Buffer size: a second buffer on the held-out mixture.
    let mut extra = Vec::new();
    let mut extra_desc = String::new();
    if let Some(path) = &o.extra_buffer {
        let big = Arc::new(load_buffer(path)?);
        extra_desc = format!(
            "`{}` ({})",
            path.display(),
            big.hypotheses()
                .iter()
                .map(|h| format!("{} {} episodes", h.name(), h.episodes()))
                .collect::<Vec<_>>()
                .join(", ")
        );
        let mut alphas = vec![alpha0];
        if selected != alpha0 {
            alphas.push(selected);
        }
        for alpha in alphas {
            for oracle in [true, false] {
                let tag = format!(", {} episodes/hypothesis", big.hypotheses()[0].episodes());
                let c = cola(
                    &cola_label(oracle, alpha, alpha != alpha0, &tag),
                    oracle,
                    alpha,
                    &big,
                );
                extra.push(run(&c, &PedSpec::Mixture, o.seed, "buffer size")?.0);
            }
        }
    }

    std::fs::create_dir_all(&o.out)?;
    let groups: Vec<String> = peds.iter().map(PedSpec::label).collect();
    let car_names: Vec<String> = cars.iter().map(|c| c.label.clone()).collect();
    plot_bars(
        &o.out.join("mode1_bars.png"),
        "mode 1",
        &groups,
        &car_names,
        &cells,
    )?;
    let horizon = scenario.horizon as usize;
    let speed_panels: Vec<(String, SpeedLines)> = groups
        .iter()
        .map(|g| {
            (
                g.clone(),
                records
                    .iter()
                    .filter(|r| &r.1 == g)
                    .map(|r| (r.0.clone(), car_speed_profile(&r.2, horizon)))
                    .collect(),
            )
        })
        .collect();
    plot_speed(
        &o.out.join("mode1_car_speed.png"),
        &speed_panels,
        scenario.dt,
    )?;
    let ped_lines: Vec<(String, &[EpisodeRecord])> = records
        .iter()
        .filter(|r| r.0 == A3C && r.1 != "mixture")
        .map(|r| (r.1.clone(), r.2.as_slice()))
        .collect();
    plot_ped_speed(
        &o.out.join("mode1_pedestrian_speed.png"),
        "level-0 pedestrian speed per type (vs the A3C car; Fig. 2a)",
        &ped_lines,
        scenario.dt,
        horizon,
    )?;

    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Mode 1: level-1 car, A3C vs COLA, against level-0 pedestrians\n"
    );
    let _ = writeln!(md, "Generated by `{}` ({} episodes per cell, held-out evaluation seed {}, validation seed {}, {:.0} s). Same episode seeds in every cell of a table.", o.command, o.episodes, o.seed, o.validation_seed, t0.elapsed().as_secs_f64());
    let _ = writeln!(md, "Models: `{}` (trained {} episodes), buffer `{}` ({} hypotheses: {}). COLA: L = 10, D = 200, draws follow the belief (oracle: the true type, one-hot; inferred: the agent crate's Bayesian filter over level-0 types 1–3 and the level-1 pedestrian). Stored gradients: the window's policy-gradient loss summed over its L steps on unscaled rewards (`trainer/src/buffer.rs`). α: the paper's {alpha0:e}{}. Actions are sampled from the policy (stochastic, as trained).\n",
        o.models.join(LEVEL1_CAR).display(),
        car_meta.training.get("episodes").map_or("?".into(), |v| v.to_string()),
        o.buffer.display(),
        buffer.hypotheses().len(),
        buffer.hypotheses().iter().map(|h| format!("{} ({} episodes)", h.name(), h.episodes())).collect::<Vec<_>>().join(", "),
        if selected != alpha0 { format!(", and α = {selected:e} chosen on the validation seeds (below)") } else if o.alpha_sweep.is_empty() { String::new() } else { " (also the best on the validation seeds)".into() });
    let _ = writeln!(md, "Mean step speed = the car's mean speed over an episode's steps; time to destination = over arrived episodes; collision interval = 95% Wilson; reward interval = 95% normal. Belief accuracy = fraction of steps whose most likely hypothesis is the true type: of the belief the COLA draws follow (oracle: 100% by construction), and of the Bayesian filter, which also runs (unused) alongside the oracle.\n");
    let _ = writeln!(md, "## Held-out evaluation (seed {})\n", o.seed);
    let _ = writeln!(md, "{}", table(&cells));
    let _ = writeln!(
        md,
        "![reward and collision bars]({})\n",
        rel(&o.out, "mode1_bars.png")
    );
    let _ = writeln!(
        md,
        "![car step speed]({})\n",
        rel(&o.out, "mode1_car_speed.png")
    );
    let _ = writeln!(
        md,
        "![pedestrian speed per type]({})\n",
        rel(&o.out, "mode1_pedestrian_speed.png")
    );
    let _ = writeln!(
        md,
        "## The paper's claim: COLA beats vanilla A3C (held-out seeds)\n"
    );
    for c in cars.iter().skip(1) {
        let name = c.label.clone();
        let _ = writeln!(md, "### {name}, mixture of types\n");
        let _ = write!(
            md,
            "{}",
            claim_lines(
                find(&cells, &name, "mixture"),
                find(&cells, A3C, "mixture"),
                "mixture"
            )
        );
        let _ = writeln!(md);
        let _ = writeln!(
            md,
            "Per type (difference COLA − A3C: reward; collision rate, points):\n"
        );
        for g in groups.iter().filter(|g| *g != "mixture") {
            let (a, b) = (find(&cells, &name, g), find(&cells, A3C, g));
            let (dr, hr) = mean_diff(a, b);
            let (dc, hc) = rate_diff(a, b);
            let _ = writeln!(
                md,
                "- {g}: reward {dr:+.2} ± {hr:.2}, collisions {:+.2} ± {:.2}",
                100.0 * dc,
                100.0 * hc
            );
        }
        let _ = writeln!(md);
    }
    if !validation.is_empty() {
        let _ = writeln!(
            md,
            "## Choosing α on the validation seeds (seed {}, mixture)\n",
            o.validation_seed
        );
        let _ = writeln!(md, "Candidates {}; chosen: the α with the highest mean reward of COLA with the oracle belief (the paper's setting) → **α = {selected:e}**, used for both beliefs in the held-out table above. None of these episodes is an evaluation episode.\n",
            alphas.iter().map(|a| format!("{a:e}")).collect::<Vec<_>>().join(", "));
        let _ = writeln!(md, "{}", table(&validation));
    }
    if !extra.is_empty() {
        let _ = writeln!(md, "## Buffer size (held-out seeds, mixture)\n");
        let _ = writeln!(md, "The same evaluation with the buffer {extra_desc} instead of the shipped one (compare with the mixture rows above).\n");
        let _ = writeln!(md, "{}", table(&extra));
    }
    std::fs::write(o.out.join("mode1.md"), &md)?;
    Ok(md)
}

/// Mode 2: level-0, level-1 and level-2 cars against the level-1 pedestrian.
pub fn mode2(o: &EvalOptions, scenario: &ScenarioConfig) -> Result<String> {
    let t0 = Instant::now();
    let (car1, _) = load_net(&o.models.join(LEVEL1_CAR))?;
    let (car2, meta2) = load_net(&o.models.join(LEVEL2_CAR))?;
    let (ped1, _) = load_net(&o.models.join(LEVEL1_PEDESTRIAN))?;
    let buffer = GradientBuffer::load(&o.buffer)
        .with_context(|| format!("loading {}", o.buffer.display()))?;
    let mut cars = vec![
        CarCell::new("level-0 car", CarSpec::Level0),
        CarCell::new(
            "level-1 car (A3C)",
            CarSpec::Network(Box::new(car1.clone())),
        ),
        CarCell::new("level-2 car", CarSpec::Network(Box::new(car2))),
        CarCell::new(
            "level-1 car + COLA (inferred, α = 1e-3)",
            CarSpec::Cola {
                net: Box::new(car1.clone()),
                level1: Some(Box::new(ped1.clone())),
                buffer: Arc::new(buffer),
                config: ColaConfig::default(),
                oracle: false,
            },
        ),
    ];
    let control = o.models.join(LEVEL2_CONTROL_CAR);
    if control.with_extension("json").exists() {
        let (net, _) = load_net(&control)?;
        cars.push(CarCell::new(
            "control: level-1 car fine-tuned vs level-0 mixture",
            CarSpec::Network(Box::new(net)),
        ));
    }
    let ped = PedSpec::Level1(ped1);
    let mut cells = Vec::new();
    let mut records = Vec::new();
    for c in &cars {
        let recs = run_cell(c, &ped, scenario, o.episodes, o.seed, true)?;
        let st = stats(&c.label, &ped.label(), &recs, scenario.dt);
        eprintln!(
            "mode2 {}: reward {:.2}, collisions {:.2}%",
            st.car,
            st.mean_reward,
            100.0 * st.collision_rate
        );
        cells.push(st);
        records.push((c.label.clone(), recs));
    }
    // Level-0 type 1 vs the level-1 car, for Fig. 3a's reference line.
    let t1 = run_cell(
        &cars[1],
        &PedSpec::Level0(PedestrianType::Type1),
        scenario,
        o.episodes,
        o.seed,
        true,
    )?;

    std::fs::create_dir_all(&o.out)?;
    let names: Vec<String> = cars.iter().map(|c| c.label.clone()).collect();
    plot_bars(
        &o.out.join("mode2_bars.png"),
        "mode 2",
        &[ped.label()],
        &names,
        &cells,
    )?;
    let horizon = scenario.horizon as usize;
    plot_speed(
        &o.out.join("mode2_car_speed.png"),
        &[(
            ped.label(),
            records
                .iter()
                .map(|r| (r.0.clone(), car_speed_profile(&r.1, horizon)))
                .collect(),
        )],
        scenario.dt,
    )?;
    let mut lines: Vec<(String, &[EpisodeRecord])> = records
        .iter()
        .take(3)
        .map(|r| (format!("level-1 pedestrian vs {}", r.0), r.1.as_slice()))
        .collect();
    lines.push(("level-0 type 1 vs level-1 car".into(), t1.as_slice()));
    plot_ped_speed(
        &o.out.join("mode2_pedestrian_speed.png"),
        "pedestrian speed (Fig. 3a)",
        &lines,
        scenario.dt,
        horizon,
    )?;

    let mut md = String::new();
    let _ = writeln!(
        md,
        "# Mode 2: level-0/1/2 cars against the level-1 pedestrian\n"
    );
    let _ = writeln!(md, "Generated by `{}` ({} episodes per cell, seed {}, {:.0} s). Same episode seeds in every cell. The level-2 car is the level-1 car fine-tuned {} episodes at lr 1e-4 against the level-1 pedestrian (entropy coefficient {}, see `models/level2_car.json`).\n",
        o.command, o.episodes, o.seed, t0.elapsed().as_secs_f64(),
        meta2.training.get("episodes").map_or("?".into(), |v| v.to_string()),
        meta2.training.get("a3c").and_then(|a| a.get("entropy_coef")).map_or("?".into(), |v| v.to_string()));
    let _ = writeln!(md, "{}", table(&cells));
    let _ = writeln!(md, "![reward and collision bars](mode2_bars.png)\n");
    let _ = writeln!(md, "![car step speed](mode2_car_speed.png)\n");
    let _ = writeln!(md, "![pedestrian speed](mode2_pedestrian_speed.png)\n");
    let _ = writeln!(
        md,
        "## The paper's claim: the level-2 car beats the level-1 car against level-1 pedestrians\n"
    );
    let _ = write!(
        md,
        "{}",
        claim_lines(&cells[2], &cells[1], "vs level-1 pedestrian")
    );
    if cells.len() > 4 {
        let _ = writeln!(md, "\nLevel-2 car vs the control (the same fine-tune — settings, seed, 1000 episodes — against the level-0 mixture instead of the level-1 pedestrian): what training against the level-1 pedestrian adds beyond the fine-tune itself:\n");
        let _ = write!(
            md,
            "{}",
            claim_lines(&cells[2], &cells[4], "vs level-1 pedestrian")
        );
        let _ = writeln!(
            md,
            "\nControl vs level-1 car: what the fine-tune's settings alone do:\n"
        );
        let _ = write!(
            md,
            "{}",
            claim_lines(&cells[4], &cells[1], "vs level-1 pedestrian")
        );
    }
    let _ = writeln!(md, "\nLevel-1 vs level-0 car, for reference:\n");
    let _ = write!(
        md,
        "{}",
        claim_lines(&cells[1], &cells[0], "vs level-1 pedestrian")
    );
    std::fs::write(o.out.join("mode2.md"), &md)?;
    Ok(md)
}
