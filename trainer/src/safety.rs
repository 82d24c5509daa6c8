//! The safety experiment (`lkmrl-train eval --mode safety`): every car with
//! and without the runtime safety shield, against the level-0 types, the
//! level-1 pedestrian and pedestrians no model was trained on (the greedy
//! adversary, a uniformly random walker, five scripted behaviours), on
//! common random numbers. Running returns typed rows; [`report`] renders
//! `docs/results/safety.md` and its plot.

use crate::eval::{run_cell, stats, wilson, CarCell, CarSpec, CellStats, EpisodeRecord, PedSpec};
use crate::pipeline::{load_net, LEVEL1_CAR, LEVEL1_PEDESTRIAN, LEVEL2_CAR};
use crate::plot::{self, Bar, BarPanel};
use anyhow::{Context, Result};
use lkmrl_agent::{ColaConfig, GradientBuffer};
use lkmrl_sim::{PedestrianType, RuleCarConfig, ScenarioConfig, Script};
use serde::Serialize;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::sync::Arc;

pub struct SafetyOptions {
    pub models: PathBuf,
    pub buffer: PathBuf,
    pub out: PathBuf,
    pub episodes: usize,
    /// Episode seeds (held out: no choice is made on them).
    pub seed: u64,
    /// The command line, for the report.
    pub command: String,
}

/// Mean of `a − b` over paired episodes, with its 95 % half-width.
pub fn paired_diff(a: &[f64], b: &[f64]) -> (f64, f64) {
    let n = a.len().min(b.len());
    if n < 2 {
        return (f64::NAN, f64::NAN);
    }
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    let m = d.iter().sum::<f64>() / n as f64;
    let v = d.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n as f64 - 1.0);
    (m, 1.96 * (v / n as f64).sqrt())
}

/// One car against one pedestrian, shielded and (for the learned and the
/// level-0 car) unshielded, on the same episode seeds.
#[derive(Debug, Clone, Serialize)]
pub struct SafetyRow {
    pub shielded: CellStats,
    pub unshielded: Option<CellStats>,
    /// Shielded − unshielded return, paired per episode.
    pub return_diff: Option<(f64, f64)>,
}

fn returns(recs: &[EpisodeRecord]) -> Vec<f64> {
    recs.iter().map(|r| r.ret as f64).collect()
}

/// The cars of the experiment (shielded), and whether to run each
/// unshielded too (the rule car is built on the envelope itself).
fn cars(o: &SafetyOptions) -> Result<Vec<(CarCell, bool)>> {
    let (car1, _) = load_net(&o.models.join(LEVEL1_CAR))?;
    let (car2, _) = load_net(&o.models.join(LEVEL2_CAR))?;
    let (ped1, _) = load_net(&o.models.join(LEVEL1_PEDESTRIAN))?;
    let buffer = Arc::new(
        GradientBuffer::load(&o.buffer)
            .with_context(|| format!("loading {}", o.buffer.display()))?,
    );
    Ok(vec![
        (
            CarCell::new("rule car", CarSpec::Rule(RuleCarConfig::default())),
            false,
        ),
        (CarCell::new("level-0 car", CarSpec::Level0), true),
        (
            CarCell::new(
                "level-1 car (A3C)",
                CarSpec::Network(Box::new(car1.clone())),
            ),
            true,
        ),
        (
            CarCell::new(
                "level-1 car + COLA (inferred)",
                CarSpec::Cola {
                    net: Box::new(car1),
                    level1: Some(Box::new(ped1)),
                    buffer,
                    config: ColaConfig::default(),
                    oracle: false,
                },
            ),
            true,
        ),
        (
            CarCell::new("level-2 car", CarSpec::Network(Box::new(car2))),
            true,
        ),
    ])
}

fn pedestrians(o: &SafetyOptions) -> Result<Vec<PedSpec>> {
    let (ped1, _) = load_net(&o.models.join(LEVEL1_PEDESTRIAN))?;
    Ok(PedestrianType::ALL
        .into_iter()
        .map(PedSpec::Level0)
        .chain([PedSpec::Level1(ped1), PedSpec::Greedy, PedSpec::Uniform])
        .chain(Script::ALL.into_iter().map(PedSpec::Scripted))
        .collect())
}

/// Runs every cell.
pub fn run(o: &SafetyOptions, scenario: &ScenarioConfig) -> Result<Vec<SafetyRow>> {
    let cars = cars(o)?;
    let peds = pedestrians(o)?;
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
                    Some(paired_diff(&returns(&recs), &returns(&free))),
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

fn rate(c: &CellStats) -> String {
    format!(
        "{:.2}% [{:.2}, {:.2}]",
        100.0 * c.collision_rate,
        100.0 * c.collision_ci.0,
        100.0 * c.collision_ci.1
    )
}

fn ttd(c: &CellStats) -> String {
    c.time_to_destination.map_or("—".into(), |t| {
        format!("{t:.2} ({:.0}%)", 100.0 * c.arrival_rate)
    })
}

/// Writes `safety.md` and `safety_collisions.png` into `o.out`; returns
/// the markdown.
pub fn report(o: &SafetyOptions, rows: &[SafetyRow], seconds: f64) -> Result<String> {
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
         assumptions and parameters: [`docs/safety.md`](../safety.md). Defaults: latency 1 \
         step, margin 0.05 m; actions sampled (as trained).\n",
        o.command, o.episodes, o.seed, seconds
    );
    let _ = writeln!(
        md,
        "**Shielded: {total} collisions in {episodes} episodes** (95% Wilson upper bound \
         {:.4}% over all shielded episodes).\n",
        100.0 * wilson(total, episodes).1
    );
    let _ = writeln!(md, "Columns: collision rate with its 95% Wilson interval; overrides = share of the car's decisions the shield (or the input gate) replaced; return = mean episode return; Δ return = shielded − unshielded, paired per episode, ± 95%; time to destination over arrived episodes (arrival rate). The rule car is the braking envelope itself plus a target speed ({} m/s), so it has no unshielded row. Pedestrians: the paper's level-0 types 1–3, the trained level-1 pedestrian, and pedestrians no model was trained on: `adversary_greedy` (each step the action that brings it closest to the car), `random_uniform` (each action 1/3), and five scripts (`sim/src/adversary.rs`).\n", RuleCarConfig::default().target_speed);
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

    // Collision rate per pedestrian and car, unshielded vs shielded.
    let peds: Vec<String> = {
        let mut v: Vec<String> = Vec::new();
        for r in rows {
            if !v.contains(&r.shielded.pedestrian) {
                v.push(r.shielded.pedestrian.clone());
            }
        }
        v
    };
    let mut series: Vec<(String, Vec<Bar>)> = Vec::new();
    let cars: Vec<String> = {
        let mut v: Vec<String> = Vec::new();
        for r in rows {
            if !v.contains(&r.shielded.car) {
                v.push(r.shielded.car.clone());
            }
        }
        v
    };
    for car in &cars {
        for shielded in [false, true] {
            let bars: Vec<Bar> = peds
                .iter()
                .map(|p| {
                    let row = rows
                        .iter()
                        .find(|r| &r.shielded.car == car && &r.shielded.pedestrian == p);
                    let cell = row.and_then(|r| {
                        if shielded {
                            Some(&r.shielded)
                        } else {
                            r.unshielded.as_ref()
                        }
                    });
                    cell.map_or(
                        Bar {
                            value: 0.0,
                            lo: 0.0,
                            hi: 0.0,
                        },
                        |c| Bar {
                            value: c.collision_rate,
                            lo: c.collision_ci.0,
                            hi: c.collision_ci.1,
                        },
                    )
                })
                .collect();
            if !shielded
                && rows
                    .iter()
                    .all(|r| &r.shielded.car != car || r.unshielded.is_none())
            {
                continue;
            }
            series.push((
                format!("{car}{}", if shielded { " + shield" } else { "" }),
                bars,
            ));
        }
    }
    plot::bar_panels(
        &o.out.join("safety_collisions.png"),
        &[BarPanel {
            title: "collision rate (95% Wilson): unshielded vs shielded",
            y_label: "collision rate",
            groups: peds,
            series,
        }],
    )?;
    Ok(md)
}

/// Collisions of shielded cells, for the command's exit status.
pub fn shielded_collisions(rows: &[SafetyRow]) -> usize {
    rows.iter().map(|r| r.shielded.collisions).sum()
}
