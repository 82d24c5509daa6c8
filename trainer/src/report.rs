//! Rendering the experiments' typed results (`experiments.rs`) as the
//! markdown reports and PNG plots of `docs/results/`: no experiment runs
//! here, and every number comes from a [`Results`] cell or the [`Tuning`].

use crate::eval::CellStats;
use crate::experiments::{
    Belief, Car, Cell, Key, Model, Ped, Protocol, Results, SafetyOptions, SafetyRow, Tuning,
};
use crate::plot::{self, AxisFormat, Bar, BarPanel, HBarPanel, Panel, Series};
use anyhow::Result;
use lkmrl_agent::ActionSelection;
use lkmrl_sim::{derive_seed, SimRng};
use lkmrl_stats::{paired_difference, sample_std, wilson95 as wilson, Summary};
use rand::{Rng, SeedableRng};
use std::fmt::Write as _;
use std::path::Path;

/// A paired comparison of two cells played on the same episodes.
#[derive(Debug, Clone, Copy)]
pub struct Paired {
    /// Return `a − b` per episode.
    pub ret: Summary,
    /// Collision (1 or 0) `a − b` per episode: the difference of the
    /// collision rates.
    pub collisions: Summary,
}

pub fn paired(a: &Cell, b: &Cell) -> Result<Paired> {
    let collided =
        |c: &Cell| -> Vec<f64> { c.collided.iter().map(|&x| f64::from(u8::from(x))).collect() };
    Ok(Paired {
        ret: paired_difference(&a.returns, &b.returns)?,
        collisions: paired_difference(&collided(a), &collided(b))?,
    })
}

/// `std(a) / std(b)` of the episode returns with a 95 % percentile
/// bootstrap interval (episodes resampled in pairs, 2000 resamples).
pub fn std_ratio(a: &Cell, b: &Cell, seed: u64) -> (f64, f64, f64) {
    let n = a.returns.len().min(b.returns.len());
    let std = |v: &[f64]| sample_std(v.iter().copied());
    let ratio = std(&a.returns[..n]) / std(&b.returns[..n]);
    let mut rng = SimRng::seed_from_u64(derive_seed(seed, 0x5_7d));
    let mut rs: Vec<f64> = (0..2000)
        .map(|_| {
            let idx: Vec<usize> = (0..n).map(|_| rng.random_range(0..n)).collect();
            let pick = |c: &Cell| idx.iter().map(|&i| c.returns[i]).collect::<Vec<f64>>();
            std(&pick(a)) / std(&pick(b))
        })
        .collect();
    rs.sort_by(f64::total_cmp);
    (
        ratio,
        rs[(0.025 * 2000.0) as usize],
        rs[(0.975 * 2000.0) as usize],
    )
}

/// The verdict on a claim "the difference is positive".
fn verdict(d: &Summary) -> &'static str {
    // An undefined (NaN) interval is "not significant".
    if d.above_zero() {
        "HOLDS"
    } else if d.below_zero() {
        "FAILS (significantly the other way)"
    } else {
        "not significant (95% interval contains 0)"
    }
}

/// A claim of a report: car `a` (with or without the shield) has a higher
/// return than car `b` against `ped`.
struct Claim<'t> {
    a: Car,
    a_shield: bool,
    b: Car,
    b_shield: bool,
    ped: Ped,
    text: &'t str,
}

impl<'t> Claim<'t> {
    /// Both cars with the same shield setting.
    fn new(a: Car, b: Car, ped: Ped, shield: bool, text: &'t str) -> Self {
        Self {
            a,
            a_shield: shield,
            b,
            b_shield: shield,
            ped,
            text,
        }
    }
}

fn rate(c: &CellStats) -> String {
    format!(
        "{:.2}% [{:.2}, {:.2}]",
        100.0 * c.collision_rate,
        100.0 * c.collision_ci.0,
        100.0 * c.collision_ci.1
    )
}

fn opt(v: Option<f64>, d: usize) -> String {
    v.map_or("—".into(), |x| format!("{x:.d$}"))
}

/// One table row per cell: the cell's own figures.
fn cell_table(rows: &[(String, &CellStats)]) -> String {
    let mut s = String::from(
        "| car | pedestrian | episodes | mean reward (±95%) | std | collision rate [95% Wilson] | arrival | mean speed m/s | time to destination s (±95%) | overrides |\n| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for (label, c) in rows {
        let _ = writeln!(
            s,
            "| {label} | {} | {} | {:.2} ± {:.2} | {:.2} | {} | {:.1}% | {:.2} | {} | {:.1}% |",
            c.pedestrian,
            c.episodes,
            c.mean_reward,
            c.mean_reward_ci,
            c.std_reward,
            rate(c),
            100.0 * c.arrival_rate,
            c.mean_step_speed,
            match (c.time_to_destination, c.time_to_destination_ci) {
                (Some(t), Some(h)) => format!("{t:.2} ± {h:.2}"),
                _ => "—".into(),
            },
            100.0 * c.override_rate,
        );
    }
    s
}

/// Over the training seeds: the mean of the seeds' mean returns with their
/// range, and the collisions pooled over all their episodes.
struct OverSeeds {
    mean: f64,
    min: f64,
    max: f64,
    collisions: usize,
    episodes: usize,
    time: Option<f64>,
}

fn over_seeds(cells: &[&Cell]) -> Option<OverSeeds> {
    if cells.is_empty() {
        return None;
    }
    let means: Vec<f64> = cells.iter().map(|c| c.stats.mean_reward).collect();
    let times: Vec<f64> = cells
        .iter()
        .filter_map(|c| c.stats.time_to_destination)
        .collect();
    Some(OverSeeds {
        mean: means.iter().sum::<f64>() / means.len() as f64,
        min: means.iter().copied().fold(f64::INFINITY, f64::min),
        max: means.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        collisions: cells.iter().map(|c| c.stats.collisions).sum(),
        episodes: cells.iter().map(|c| c.stats.episodes).sum(),
        time: (!times.is_empty()).then(|| times.iter().sum::<f64>() / times.len() as f64),
    })
}

/// The seeds a report covers.
pub struct Context<'a> {
    pub results: &'a Results,
    pub tuning: &'a Tuning,
    pub protocol: &'a Protocol,
    pub seeds: &'a [u64],
    pub command: &'a str,
    pub seconds: f64,
    /// The scenario's time step, s.
    pub dt: f32,
    /// Episodes per hypothesis of the COLA buffers (the training
    /// configuration's `buffer.episodes`).
    pub buffer_episodes: usize,
}

impl Context<'_> {
    fn key(&self, car: Car, seed: Option<u64>, ped: Ped, shield: bool, greedy: bool) -> Key {
        Key {
            car,
            seed,
            ped,
            shield,
            greedy,
        }
    }

    /// The cells of a learned car over every seed (or the one reference cell).
    fn cells(&self, car: Car, ped: Ped, shield: bool, greedy: bool) -> Vec<&Cell> {
        let seeded = matches!(ped, Ped::Level1) || car.learned();
        if !seeded {
            return self
                .results
                .get(&self.key(car, None, ped, shield, greedy))
                .into_iter()
                .collect();
        }
        self.seeds
            .iter()
            .filter_map(|&s| {
                self.results
                    .get(&self.key(car, Some(s), ped, shield, greedy))
            })
            .collect()
    }

    fn dep(&self) -> bool {
        self.tuning.greedy
    }

    fn selection_name(&self, greedy: bool) -> &'static str {
        if greedy {
            "greedy"
        } else {
            "sampled"
        }
    }

    /// The summary table over seeds: one row per (car, shield, selection).
    fn seeds_table(&self, ped: Ped, rows: &[(Car, bool, bool)]) -> String {
        let mut s = String::from("| car | shield | actions | mean return over seeds [min, max] | collisions (all seeds) [95% Wilson] | time to destination s | seeds |\n| --- | --- | --- | --- | --- | --- | --- |\n");
        for &(car, shield, greedy) in rows {
            let cells = self.cells(car, ped, shield, greedy);
            let Some(o) = over_seeds(&cells) else {
                continue;
            };
            let (lo, hi) = wilson(o.collisions as u64, o.episodes as u64);
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.2} [{:.2}, {:.2}] | {} / {} = {:.2}% [{:.2}, {:.2}] | {} | {} |",
                car.label(),
                if shield { "on" } else { "off" },
                self.selection_name(greedy),
                o.mean,
                o.min,
                o.max,
                o.collisions,
                o.episodes,
                100.0 * o.collisions as f64 / o.episodes.max(1) as f64,
                100.0 * lo,
                100.0 * hi,
                opt(o.time, 2),
                cells.len(),
            );
        }
        s
    }

    /// Per-seed cells of `rows` (the episode-level intervals).
    fn per_seed_table(&self, peds: &[Ped], rows: &[(Car, bool, bool)]) -> String {
        let mut table: Vec<(String, &CellStats)> = Vec::new();
        let mut labels = Vec::new();
        for &ped in peds {
            for &(car, shield, greedy) in rows {
                let seeded = matches!(ped, Ped::Level1) || car.learned();
                let seeds: Vec<Option<u64>> = if seeded {
                    self.seeds.iter().map(|&s| Some(s)).collect()
                } else {
                    vec![None]
                };
                for seed in seeds {
                    if let Some(c) = self.results.get(&self.key(car, seed, ped, shield, greedy)) {
                        labels.push(format!(
                            "{}{}, shield {}, {}",
                            car.label(),
                            seed.map_or(String::new(), |s| format!(" (seed {s})")),
                            if shield { "on" } else { "off" },
                            self.selection_name(greedy)
                        ));
                        table.push((String::new(), &c.stats));
                    }
                }
            }
        }
        for (row, label) in table.iter_mut().zip(labels) {
            row.0 = label;
        }
        cell_table(&table)
    }

    /// Each claim's lines ([`Context::claim_lines`]) into `md`.
    fn write_claims(&self, md: &mut String, claims: &[Claim<'_>]) -> Result<()> {
        for c in claims {
            md.push_str(&self.claim_lines(c)?);
        }
        Ok(())
    }

    /// A claim "`a` beats `b`", checked per seed on the same episodes (the
    /// paired difference of the returns, `a − b`).
    fn claim_lines(&self, c: &Claim<'_>) -> Result<String> {
        let mut s = String::new();
        let dep = self.dep();
        let (mut better, mut seeds) = (0, 0);
        for &seed in self.seeds {
            let key = |car: Car, shield: bool| {
                let seeded = matches!(c.ped, Ped::Level1) || car.learned();
                self.key(car, seeded.then_some(seed), c.ped, shield, dep)
            };
            let (Some(ca), Some(cb)) = (
                self.results.get(&key(c.a, c.a_shield)),
                self.results.get(&key(c.b, c.b_shield)),
            ) else {
                continue;
            };
            let p = paired(ca, cb)?;
            seeds += 1;
            better += usize::from(p.ret.mean > 0.0);
            let _ = writeln!(
                s,
                "  - seed {seed}: {:.3} vs {:.3}, paired difference {:+.3} ± {:.3} → **{}**; collisions {:+.2} ± {:.2} points",
                ca.stats.mean_reward,
                cb.stats.mean_reward,
                p.ret.mean,
                p.ret.half_width,
                verdict(&p.ret),
                100.0 * p.collisions.mean,
                100.0 * p.collisions.half_width,
            );
        }
        let on = |b: bool| if b { "on" } else { "off" };
        let shields = if c.a_shield == c.b_shield {
            format!("shield {}", on(c.a_shield))
        } else {
            format!("shield {} vs {}", on(c.a_shield), on(c.b_shield))
        };
        Ok(format!(
            "- {} ({}, {shields}, {} actions): better in {better} of {seeds} seeds\n{s}",
            c.text,
            c.ped.label(),
            self.selection_name(dep),
        ))
    }

    fn std_ratio_lines(&self, a: Car, b: Car, ped: Ped) -> String {
        let mut s = String::new();
        let dep = self.dep();
        for &seed in self.seeds {
            let k = |car: Car| self.key(car, Some(seed), ped, true, dep);
            if let (Some(ca), Some(cb)) = (self.results.get(&k(a)), self.results.get(&k(b))) {
                let (r, lo, hi) = std_ratio(ca, cb, seed);
                let v = if hi < 1.0 {
                    "HOLDS"
                } else if lo > 1.0 {
                    "FAILS (significantly higher)"
                } else {
                    "not significant (interval contains 1)"
                };
                let _ = writeln!(
                    s,
                    "  - seed {seed}: std ratio {r:.3} [{lo:.3}, {hi:.3}] → **{v}**"
                );
            }
        }
        s
    }
}

fn header(md: &mut String, title: &str, ctx: &Context<'_>) {
    let p = ctx.protocol;
    let _ = writeln!(md, "# {title}\n");
    let _ = writeln!(
        md,
        "Generated by `{}` ({:.0} s). Training seeds {:?} (the whole pipeline each, `lkmrl-train all --seed N`); \
         every reported cell: {} episodes on the **test** seeds ({}), used once; every choice below was made \
         on the **validation** seeds ({}, {} episodes per cell): the rule car's target speed {} m/s, COLA's α \
         {:e} (mode 1) and {:e} (mode 2), {} actions at deployment, the shipped seed {}. All cells of a \
         pedestrian play the same episodes (common random numbers), so comparisons are paired per episode. \
         Shield: the runtime safety shield with its defaults (docs/safety.md); \"off\" rows are for \
         comparison only.\n",
        ctx.command,
        ctx.seconds,
        ctx.seeds,
        p.episodes,
        p.test_seed,
        p.validation_seed,
        p.validation_episodes,
        ctx.tuning.rule.target_speed,
        ctx.tuning.alpha_level1,
        ctx.tuning.alpha_level2,
        if ctx.tuning.greedy { "greedy" } else { "sampled" },
        ctx.tuning.shipped_seed,
    );
}

fn cola(model: Model, belief: Belief) -> Car {
    Car::Cola {
        model,
        belief,
        buffer: crate::buffer::BufferKind::Mean,
    }
}

/// `mode1.md`: the level-1 car (A3C and COLA) against the level-0
/// pedestrians, beside the scripted cars (rule, Autoware-style) and the level-0 car.
pub fn mode1(ctx: &Context<'_>, out: &Path) -> Result<String> {
    let dep = ctx.dep();
    let a3c = Car::Learned(Model::Level1);
    let inferred = cola(Model::Level1, Belief::Inferred);
    let oracle = cola(Model::Level1, Belief::Oracle);
    let rows = [
        (Car::Rule, true, dep),
        (Car::Autoware, true, dep),
        (Car::Level0, true, dep),
        (Car::Level0, false, dep),
        (a3c, true, dep),
        (a3c, false, dep),
        (a3c, true, !dep),
        (inferred, true, dep),
        (inferred, false, dep),
        (inferred, true, !dep),
        (oracle, true, dep),
    ];
    let mut md = String::new();
    header(
        &mut md,
        "Mode 1: level-1 car, A3C vs COLA, against level-0 pedestrians",
        ctx,
    );
    let _ = writeln!(md, "## Targets (test seeds, shield on)\n");
    ctx.write_claims(
        &mut md,
        &[
            Claim::new(a3c, Car::Rule, Ped::Mixture, true, "level-1 car ≥ rule car"),
            Claim::new(
                inferred,
                Car::Rule,
                Ped::Mixture,
                true,
                "level-1 car + COLA ≥ rule car",
            ),
            Claim::new(
                a3c,
                Car::Autoware,
                Ped::Mixture,
                true,
                "level-1 car ≥ Autoware-style car",
            ),
            Claim::new(
                inferred,
                Car::Autoware,
                Ped::Mixture,
                true,
                "level-1 car + COLA ≥ Autoware-style car",
            ),
        ],
    )?;
    let _ = writeln!(
        md,
        "\nThe same without the shield (the learned cars were trained with it in the loop):\n"
    );
    ctx.write_claims(
        &mut md,
        &[
            Claim {
                a: a3c,
                a_shield: false,
                b: Car::Rule,
                b_shield: true,
                ped: Ped::Mixture,
                text: "level-1 car without the shield vs the (shielded) rule car",
            },
            Claim::new(
                a3c,
                Car::Level0,
                Ped::Mixture,
                false,
                "level-1 car vs the level-0 car, both without the shield",
            ),
        ],
    )?;
    for ped in Ped::MODE1 {
        let _ = writeln!(md, "\n## {} (test seeds)\n", ped.label());
        let _ = writeln!(md, "{}", ctx.seeds_table(ped, &rows));
    }
    let _ = writeln!(md, "![reward and collisions](mode1_bars.png)\n");
    let _ = writeln!(md, "![car speed](mode1_car_speed.png)\n");
    let _ = writeln!(
        md,
        "## The paper's claim: COLA beats vanilla A3C (paired, test seeds)\n"
    );
    for ped in Ped::MODE1 {
        ctx.write_claims(
            &mut md,
            &[Claim::new(
                inferred,
                a3c,
                ped,
                true,
                "higher return with COLA (inferred belief)",
            )],
        )?;
    }
    ctx.write_claims(
        &mut md,
        &[Claim::new(
            oracle,
            a3c,
            Ped::Mixture,
            true,
            "higher return with COLA (oracle belief, the paper's setting)",
        )],
    )?;
    let _ = writeln!(md, "- lower variance with COLA (std of the episode returns, COLA / A3C, mixture, 95% bootstrap interval):");
    let _ = write!(md, "{}", ctx.std_ratio_lines(inferred, a3c, Ped::Mixture));
    let _ = writeln!(
        md,
        "- lower collision rate: with the shield both are 0 (tables above); without it see the \"off\" rows.\n"
    );
    buffer_checks(&mut md, ctx)?;
    validation_section(&mut md, ctx, Model::Level1);
    let _ = writeln!(md, "## Every test cell (episode intervals)\n");
    let _ = writeln!(md, "{}", ctx.per_seed_table(&Ped::MODE1, &rows));
    plot_mode(
        ctx,
        out,
        "mode1",
        &Ped::MODE1,
        &[
            (Car::Rule, true),
            (Car::Autoware, true),
            (a3c, true),
            (inferred, true),
            (a3c, false),
        ],
    )?;
    std::fs::write(out.join("mode1.md"), &md)?;
    Ok(md)
}

fn buffer_checks(md: &mut String, ctx: &Context<'_>) -> Result<()> {
    use crate::buffer::BufferKind;
    let dep = ctx.dep();
    let seed = ctx.tuning.shipped_seed;
    let k = |buffer: BufferKind| Key {
        car: Car::Cola {
            model: Model::Level1,
            belief: Belief::Inferred,
            buffer,
        },
        seed: Some(seed),
        ped: Ped::Mixture,
        shield: true,
        greedy: dep,
    };
    let Some(mean) = ctx.results.get(&k(BufferKind::Mean)) else {
        return Ok(());
    };
    let a3c = ctx.results.get(&Key {
        car: Car::Learned(Model::Level1),
        ..k(BufferKind::Mean)
    });
    let _ = writeln!(
        md,
        "## Is it the type information? Buffer controls (seed {seed}, mixture, shield on)\n"
    );
    let _ = writeln!(md, "The shipped buffer is the **mean** form: per (hypothesis, window) the mean gradient over {} episodes, so COLA's D draws of a hypothesis read that mean — the exact expected step of the full buffer, without the noise of drawing single episodes. **full**: every (episode, window) gradient, the paper's form (not shipped). **pooled**: every hypothesis holds the mean over all hypotheses (type ignored). **shuffled-label**: each episode credited to a random hypothesis. Differences are paired against the mean buffer, on the same episodes.\n", ctx.buffer_episodes);
    let _ = writeln!(md, "| buffer | mean return | collisions | paired difference to the mean buffer (±95%) |\n| --- | --- | --- | --- |");
    let _ = writeln!(
        md,
        "| mean (shipped) | {:.2} ± {:.2} | {} | — |",
        mean.stats.mean_reward,
        mean.stats.mean_reward_ci,
        rate(&mean.stats)
    );
    for b in [BufferKind::Full, BufferKind::Pooled, BufferKind::Shuffled] {
        if let Some(c) = ctx.results.get(&k(b)) {
            let p = paired(c, mean)?;
            let _ = writeln!(
                md,
                "| {} | {:.2} ± {:.2} | {} | {:+.3} ± {:.3} (collisions {:+.2} ± {:.2} points) |",
                crate::experiments::buffer_name(b),
                c.stats.mean_reward,
                c.stats.mean_reward_ci,
                rate(&c.stats),
                p.ret.mean,
                p.ret.half_width,
                100.0 * p.collisions.mean,
                100.0 * p.collisions.half_width
            );
        }
    }
    if let Some(a) = a3c {
        let p = paired(mean, a)?;
        let _ = writeln!(
            md,
            "| (no COLA: the A3C car) | {:.2} ± {:.2} | {} | {:+.3} ± {:.3} (mean buffer − A3C) |",
            a.stats.mean_reward,
            a.stats.mean_reward_ci,
            rate(&a.stats),
            p.ret.mean,
            p.ret.half_width
        );
    }
    let _ = writeln!(md);
    Ok(())
}

fn validation_section(md: &mut String, ctx: &Context<'_>, model: Model) {
    let t = ctx.tuning;
    let _ = writeln!(md, "## Choices made on the validation seeds\n");
    if model == Model::Level1 {
        let _ = writeln!(
            md,
            "Rule car target speed (mixture, shielded; the best return is taken):\n"
        );
        let rows: Vec<(String, &CellStats)> = t
            .rule_grid
            .iter()
            .map(|(v, c)| (format!("rule car {v} m/s"), c))
            .collect();
        let _ = writeln!(md, "{}", cell_table(&rows));
    }
    let _ = writeln!(
        md,
        "COLA α ({}; inferred belief, shielded; the best mean over seeds is taken):\n",
        match model {
            Model::Level1 => "level-1 car vs the mixture",
            _ => "level-2 car vs the level-1 pedestrian",
        }
    );
    let rows: Vec<(String, &CellStats)> = t
        .alpha_sweep
        .iter()
        .filter(|r| r.model == model)
        .map(|r| (format!("α = {:e}, seed {}", r.alpha, r.seed), &r.stats))
        .collect();
    let _ = writeln!(md, "{}", cell_table(&rows));
    let _ = writeln!(md, "Sampled vs greedy actions (shielded; greedy is the default when it gains on average over the level-1 and level-2 cars and seeds):\n");
    let rows: Vec<(String, &CellStats)> = t
        .selection
        .iter()
        .filter(|r| r.model == model)
        .flat_map(|r| {
            [
                (
                    format!("{} seed {}, sampled", r.model.label(), r.seed),
                    &r.sampled,
                ),
                (
                    format!("{} seed {}, greedy", r.model.label(), r.seed),
                    &r.greedy,
                ),
            ]
        })
        .collect();
    let _ = writeln!(md, "{}", cell_table(&rows));
}

/// `mode2.md`: cars of every level against the level-1 pedestrian.
pub fn mode2(ctx: &Context<'_>, out: &Path) -> Result<String> {
    let dep = ctx.dep();
    let l1 = Car::Learned(Model::Level1);
    let l2 = Car::Learned(Model::Level2);
    let l2c = cola(Model::Level2, Belief::Inferred);
    let control = Car::Learned(Model::Control);
    let rows = [
        (Car::Rule, true, dep),
        (Car::Autoware, true, dep),
        (Car::Level0, true, dep),
        (Car::Level0, false, dep),
        (l1, true, dep),
        (l1, false, dep),
        (l2, true, dep),
        (l2, false, dep),
        (l2, true, !dep),
        (l2c, true, dep),
        (l2c, false, dep),
        (control, true, dep),
    ];
    let mut md = String::new();
    header(
        &mut md,
        "Mode 2: level-0/1/2 cars against the level-1 pedestrian",
        ctx,
    );
    let _ = writeln!(
        md,
        "Each seed's cars meet that seed's level-1 pedestrian (trained against the level-0 car).\n"
    );
    let _ = writeln!(md, "## Targets (test seeds, shield on)\n");
    ctx.write_claims(
        &mut md,
        &[Claim::new(
            l2,
            Car::Level0,
            Ped::Level1,
            true,
            "level-2 car ≥ level-0 car",
        )],
    )?;
    let cells = ctx.cells(l2, Ped::Level1, true, dep);
    let collisions: usize = cells.iter().map(|c| c.stats.collisions).sum();
    let episodes: usize = cells.iter().map(|c| c.stats.episodes).sum();
    let _ = writeln!(md, "- level-2 car collisions with the shield: {collisions} in {episodes} episodes (target 0)\n");
    ctx.write_claims(
        &mut md,
        &[Claim::new(
            l2,
            Car::Level0,
            Ped::Level1,
            false,
            "the same without the shield",
        )],
    )?;
    let _ = writeln!(md, "\n## Level-1 pedestrian (test seeds)\n");
    let _ = writeln!(md, "{}", ctx.seeds_table(Ped::Level1, &rows));
    let _ = writeln!(md, "![reward and collisions](mode2_bars.png)\n");
    let _ = writeln!(md, "![car speed](mode2_car_speed.png)\n");
    let _ = writeln!(md, "## The paper's claims (paired, test seeds)\n");
    ctx.write_claims(
        &mut md,
        &[Claim::new(
            l2,
            l1,
            Ped::Level1,
            true,
            "the level-2 car beats the level-1 car",
        )],
    )?;
    ctx.write_claims(&mut md, &[Claim::new(l2, control, Ped::Level1, true, "training against the level-1 pedestrian beats the same fine-tune against level 0 (control)")])?;
    ctx.write_claims(
        &mut md,
        &[
            Claim::new(
                l2c,
                l2,
                Ped::Level1,
                true,
                "the level-2 meta car (COLA) beats the level-2 car",
            ),
            Claim::new(
                l2,
                Car::Rule,
                Ped::Level1,
                true,
                "the level-2 car vs the rule car",
            ),
            Claim::new(
                l2,
                Car::Autoware,
                Ped::Level1,
                true,
                "the level-2 car vs the Autoware-style car",
            ),
        ],
    )?;
    let _ = writeln!(
        md,
        "- lower variance, level-2 vs level-1 car (std ratio, 95% bootstrap):"
    );
    let _ = write!(md, "{}", ctx.std_ratio_lines(l2, l1, Ped::Level1));
    let _ = writeln!(md);
    validation_section(&mut md, ctx, Model::Level2);
    let _ = writeln!(md, "## Every test cell (episode intervals)\n");
    let _ = writeln!(md, "{}", ctx.per_seed_table(&[Ped::Level1], &rows));
    plot_mode(
        ctx,
        out,
        "mode2",
        &[Ped::Level1],
        &[
            (Car::Level0, true),
            (l1, true),
            (l2, true),
            (l2c, true),
            (Car::Rule, true),
            (Car::Autoware, true),
        ],
    )?;
    std::fs::write(out.join("mode2.md"), &md)?;
    Ok(md)
}

/// Bars (mean return over seeds with the seed range; collision rate pooled)
/// and the shipped seed's speed profiles.
fn plot_mode(
    ctx: &Context<'_>,
    out: &Path,
    name: &str,
    peds: &[Ped],
    cars: &[(Car, bool)],
) -> Result<()> {
    let dep = ctx.dep();
    let groups: Vec<String> = peds.iter().map(|p| p.label().to_string()).collect();
    let label = |car: Car, shield: bool| {
        format!("{}{}", car.label(), if shield { "" } else { ", no shield" })
    };
    let mut ret_series = Vec::new();
    let mut col_series = Vec::new();
    for &(car, shield) in cars {
        let mut rb = Vec::new();
        let mut cb = Vec::new();
        for &ped in peds {
            let cells = ctx.cells(car, ped, shield, dep);
            match over_seeds(&cells) {
                Some(o) => {
                    rb.push(Bar {
                        value: o.mean,
                        lo: o.min,
                        hi: o.max,
                    });
                    let (lo, hi) = wilson(o.collisions as u64, o.episodes as u64);
                    cb.push(Bar {
                        value: o.collisions as f64 / o.episodes.max(1) as f64,
                        lo,
                        hi,
                    });
                }
                None => {
                    rb.push(Bar {
                        value: 0.0,
                        lo: 0.0,
                        hi: 0.0,
                    });
                    cb.push(Bar {
                        value: 0.0,
                        lo: 0.0,
                        hi: 0.0,
                    });
                }
            }
        }
        ret_series.push((label(car, shield), rb));
        col_series.push((label(car, shield), cb));
    }
    let t1 = format!("{name}: mean return over seeds [seed range]");
    let t2 = format!("{name}: collision rate, all seeds (95% Wilson)");
    plot::bar_panels(
        &out.join(format!("{name}_bars.png")),
        &[
            BarPanel {
                title: &t1,
                y_label: "return",
                groups: groups.clone(),
                series: ret_series,
            },
            BarPanel {
                title: &t2,
                y_label: "collision rate",
                groups,
                series: col_series,
            },
        ],
    )?;
    let seed = ctx.tuning.shipped_seed;
    let titles: Vec<String> = peds
        .iter()
        .map(|p| format!("mean step speed of the car vs {} (seed {seed})", p.label()))
        .collect();
    let panels: Vec<Panel<'_>> = peds
        .iter()
        .zip(&titles)
        .map(|(&ped, title)| Panel {
            title,
            x_label: "time s",
            x_format: AxisFormat::Decimal,
            y_label: "car speed m/s",
            y_range: None,
            series: cars
                .iter()
                .filter_map(|&(car, shield)| {
                    let seeded = matches!(ped, Ped::Level1) || car.learned();
                    let key = Key {
                        car,
                        seed: seeded.then_some(seed),
                        ped,
                        shield,
                        greedy: dep,
                    };
                    ctx.results.get(&key).map(|c| Series {
                        name: label(car, shield),
                        points: c
                            .speed_profile
                            .iter()
                            .enumerate()
                            .map(|(t, v)| (t as f64 * ctx.dt as f64, *v))
                            .collect(),
                        band: None,
                    })
                })
                .collect(),
        })
        .collect();
    plot::line_panels(&out.join(format!("{name}_car_speed.png")), 900, &panels)
}

// ---------------------------------------------------------------- safety

fn ttd(c: &CellStats) -> String {
    c.time_to_destination.map_or("—".into(), |t| {
        format!("{t:.2} ({:.0}%)", 100.0 * c.arrival_rate)
    })
}

/// Writes `safety.md` and `safety_collisions.png` into `o.out`; returns
/// the markdown.
pub fn safety(o: &SafetyOptions, rows: &[SafetyRow], seconds: f64) -> Result<String> {
    std::fs::create_dir_all(&o.out)?;
    let total: usize = rows.iter().map(|r| r.shielded.collisions).sum::<usize>();
    let episodes: usize = rows.iter().map(|r| r.shielded.episodes).sum();
    let mut md = String::new();
    let _ = writeln!(md, "# Safety shield: every car with and without it\n");
    let _ = writeln!(
        md,
        "Generated by `{}` ({} episodes per cell, episode seeds from seed {}, {:.0} s). \
         Every cell of a pedestrian plays the same episodes (common random numbers), so \
         shielded and unshielded are paired per episode. The shield's guarantee, \
         assumptions and parameters: [`docs/safety.md`](../safety.md). Shield settings: \
         latency {} step{}, margin {} m, tolerance {}; actions {}.\n",
        o.command,
        o.episodes,
        o.seed,
        seconds,
        o.shield.latency_steps,
        if o.shield.latency_steps == 1 { "" } else { "s" },
        o.shield.margin_m,
        o.shield.tolerance,
        match o.selection {
            ActionSelection::Sample => "sampled (as trained)",
            ActionSelection::Greedy => "greedy",
        },
    );
    let _ = writeln!(
        md,
        "**Shielded: {total} collisions in {episodes} episodes** (95% Wilson upper bound \
         {:.4}% over all shielded episodes).\n",
        100.0 * wilson(total as u64, episodes as u64).1
    );
    let _ = writeln!(md, "Columns: collision rate with its 95% Wilson interval; overrides = share of the car's decisions the shield (or the input gate) replaced; return = mean episode return; Δ return = shielded − unshielded, paired per episode, ± 95%; time to destination over arrived episodes (arrival rate). The rule car is the braking envelope itself plus a target speed ({} m/s), so it has no unshielded row. Pedestrians: the paper's level-0 types 1–3, the trained level-1 pedestrian, and pedestrians no model was trained on: `adversary_greedy` (each step the action that brings it closest to the car), `random_uniform` (each action 1/3), and {} scripts (`sim/src/adversary.rs`).\n", o.rule.target_speed, lkmrl_sim::Script::ALL.len());
    let _ = writeln!(md, "| car | pedestrian | shielded collisions | unshielded collisions | overrides | return shielded | return unshielded | Δ return (±95%) | time to destination s shielded | unshielded | min clearance m shielded |");
    let _ = writeln!(
        md,
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    );
    for r in rows {
        let s = &r.shielded;
        let u = r.unshielded.as_ref();
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {:.2}% | {:.2} | {} | {} | {} | {} | {:.2} |",
            s.car,
            s.pedestrian,
            rate(s),
            u.map_or("—".into(), rate),
            100.0 * s.override_rate,
            s.mean_reward,
            u.map_or("—".into(), |u| format!("{:.2}", u.mean_reward)),
            r.return_diff
                .map_or("—".into(), |(d, h)| format!("{d:+.2} ± {h:.2}")),
            ttd(s),
            u.map_or("—".into(), ttd),
            s.min_clearance,
        );
    }
    let _ = writeln!(
        md,
        "\n![collision rates with and without the shield](safety_collisions.png)\n"
    );
    // The goal, cell by cell.
    let zero = rows.iter().filter(|r| r.shielded.collisions == 0).count();
    let no_worse = rows
        .iter()
        .filter(|r| r.return_diff.is_some_and(|(d, h)| d + h >= 0.0))
        .count();
    let paired = rows.iter().filter(|r| r.return_diff.is_some()).count();
    let _ = writeln!(md, "## Against the goal\n");
    let _ = writeln!(
        md,
        "- 0 collisions with the shield: **{zero} of {} cells**.",
        rows.len()
    );
    let _ = writeln!(
        md,
        "- Return with the shield no lower than without (the 95% interval of Δ reaches 0 or above): **{no_worse} of {paired} cells**."
    );
    for r in rows
        .iter()
        .filter(|r| r.return_diff.is_some_and(|(d, h)| d + h < 0.0))
    {
        let (d, h) = r.return_diff.unwrap_or_default();
        let _ = writeln!(
            md,
            "  - lower with the shield: {} vs {}: {d:+.2} ± {h:.2} (the shield waits where the unshielded car drove on and got through)",
            r.shielded.car, r.shielded.pedestrian
        );
    }
    let violations: u64 = rows.iter().map(|r| r.shielded.violations).sum();
    let _ = writeln!(
        md,
        "- Assumption violations reported: {violations} (every pedestrian here stays within the bounds, so any would be a false alarm)."
    );
    std::fs::write(o.out.join("safety.md"), &md)?;

    // Collision rate per pedestrian and car, without and with the shield.
    let mut peds: Vec<&str> = Vec::new();
    let mut cars: Vec<&str> = Vec::new();
    for r in rows {
        if !peds.contains(&r.shielded.pedestrian.as_str()) {
            peds.push(&r.shielded.pedestrian);
        }
        if !cars.contains(&r.shielded.car.as_str()) {
            cars.push(&r.shielded.car);
        }
    }
    let bars = |shielded: bool| -> Vec<(usize, Vec<Option<Bar>>)> {
        cars.iter()
            .enumerate()
            .map(|(i, car)| {
                let cells = peds.iter().map(|p| {
                    let row = rows
                        .iter()
                        .find(|r| r.shielded.car == *car && r.shielded.pedestrian == *p)?;
                    let c = if shielded {
                        Some(&row.shielded)
                    } else {
                        row.unshielded.as_ref()
                    }?;
                    Some(Bar {
                        value: c.collision_rate,
                        lo: c.collision_ci.0,
                        hi: c.collision_ci.1,
                    })
                });
                (i, cells.collect::<Vec<_>>())
            })
            .filter(|(_, cells)| cells.iter().any(Option::is_some))
            .collect()
    };
    let shielded_title =
        format!("with the shield: {total} collisions (bars to the 95% Wilson upper bound)");
    plot::hbar_panels(
        &o.out.join("safety_collisions.png"),
        &peds.iter().map(|p| p.to_string()).collect::<Vec<_>>(),
        &cars.iter().map(|c| c.to_string()).collect::<Vec<_>>(),
        &[
            HBarPanel {
                title: "collision rate without the shield (95% Wilson)",
                x_label: "collision rate",
                series: bars(false),
            },
            HBarPanel {
                title: &shielded_title,
                x_label: "collision rate",
                series: bars(true),
            },
        ],
    )?;
    Ok(md)
}
