//! Rendering the protocol's results (`protocol.rs`) as
//! `docs/results/protocol.md` and its plots: no test runs here except the
//! paper's-mixture comparison ([`mixture`]); every number comes from a
//! [`TestResult`] or a mixture cell.

use crate::eval::{run_cell, stats, CarCell, CarSpec, CellStats, PedSpec};
use crate::plot::{self, AxisFormat, Panel, Series};
use crate::protocol::{
    points, verdicts, Band, ProtocolFile, RunPlan, TestCar, TestCarKind, TestResult,
};
use anyhow::{anyhow, Result};
use lkmrl_sim::{AutowareStyleConfig, RuleCarConfig, ScenarioConfig};
use plotters::prelude::*;
use std::fmt::Write as _;
use std::path::Path;

/// One car on the paper's mixture.
pub struct MixtureRow {
    pub car: String,
    pub stats: CellStats,
}

/// The shielded cars on the paper's random scenario against the level-0
/// mixture (SPEC §2, the trained cars' own task), each at its default
/// settings (the scripted cars at their validated target speeds).
pub fn mixture(
    cars: &[TestCar],
    episodes: usize,
    seed: u64,
    paper: &ScenarioConfig,
    progress: bool,
) -> Result<Vec<MixtureRow>> {
    if episodes == 0 {
        return Ok(Vec::new());
    }
    let shielded: Vec<&TestCar> = cars.iter().filter(|c| c.shielded).collect();
    let bar = if progress {
        indicatif::ProgressBar::new(shielded.len() as u64)
    } else {
        indicatif::ProgressBar::hidden()
    };
    let mut rows = Vec::new();
    for car in shielded {
        bar.set_message(car.label.clone());
        let spec = match &car.kind {
            TestCarKind::Rule(_) => CarSpec::Rule(RuleCarConfig::default()),
            TestCarKind::Autoware(_) => CarSpec::Autoware(AutowareStyleConfig::default()),
            TestCarKind::Learned(spec) => spec.clone(),
        };
        let cell = CarCell::new(car.label.clone(), spec);
        let recs = run_cell(&cell, &PedSpec::Mixture, paper, episodes, seed, false)?;
        rows.push(MixtureRow {
            car: car.label.clone(),
            stats: stats(&car.label, "mixture", &recs, paper.dt),
        });
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(rows)
}

/// Everything one report covers.
pub struct Context<'a> {
    pub files: &'a [ProtocolFile],
    pub results: &'a [TestResult],
    pub mixture: &'a [MixtureRow],
    pub plan: RunPlan,
    pub command: &'a str,
    pub seconds: f64,
}

impl Context<'_> {
    fn cars(&self) -> Vec<(&str, bool)> {
        let mut cars: Vec<(&str, bool)> = Vec::new();
        for r in self.results {
            if !cars.iter().any(|(c, _)| *c == r.car) {
                cars.push((&r.car, r.shielded));
            }
        }
        cars
    }

    fn result(&self, car: &str, test: &str) -> Option<&TestResult> {
        self.results.iter().find(|r| r.car == car && r.test == test)
    }
}

fn kmh(v: f32) -> String {
    if v.fract() == 0.0 {
        format!("{v:.0}")
    } else {
        format!("{v}")
    }
}

/// Writes `protocol.md`, `protocol_impact.png` and `protocol_grid.png` into
/// `out`; returns the verdict lines.
pub fn write(ctx: &Context<'_>, out: &Path) -> Result<String> {
    std::fs::create_dir_all(out)?;
    let md = markdown(ctx);
    std::fs::write(out.join("protocol.md"), &md)?;
    plot_impact(ctx, &out.join("protocol_impact.png"))?;
    plot_grid(ctx, &out.join("protocol_grid.png"))?;
    Ok(verdict_lines(ctx).join("\n"))
}

fn verdict_lines(ctx: &Context<'_>) -> Vec<String> {
    let mut lines = Vec::new();
    let shielded: Vec<&TestResult> = ctx.results.iter().filter(|r| r.shielded).collect();
    let (mut cells, mut hit) = (0, Vec::new());
    for r in &shielded {
        for s in &r.speeds {
            cells += 1;
            if s.avoided() < s.runs.len() {
                hit.push(format!("{} {} at {} km/h", r.car, r.test, kmh(s.speed_kmh)));
            }
        }
    }
    lines.push(if hit.is_empty() {
        format!(
            "Every test avoided at every speed with the shield on: **holds** ({cells} test speeds × cars, {} runs, 0 collisions).",
            shielded.iter().flat_map(|r| &r.speeds).map(|s| s.runs.len()).sum::<usize>()
        )
    } else {
        format!(
            "Every test avoided at every speed with the shield on: **fails** at {} of {cells}: {}.",
            hit.len(),
            hit.join("; ")
        )
    });
    lines.extend(baseline_lines(ctx));
    let autoware = ctx.mixture.iter().find(|m| m.car.starts_with("Autoware"));
    if let Some(a) = autoware {
        for m in ctx.mixture.iter().filter(|m| m.car.starts_with("level")) {
            let (Some(t), Some(ta)) = (m.stats.time_to_destination, a.stats.time_to_destination)
            else {
                continue;
            };
            let (h, ha) = (
                m.stats.time_to_destination_ci.unwrap_or(0.0),
                a.stats.time_to_destination_ci.unwrap_or(0.0),
            );
            let verdict = if t + h < ta - ha {
                "**holds** (faster)"
            } else if t - h > ta + ha {
                "**fails** (slower)"
            } else {
                "**not distinguishable** (95% intervals overlap)"
            };
            lines.push(format!(
                "{} at least as fast as the Autoware-style car on the paper's mixture: {verdict}: time to destination {t:.2} ± {h:.2} s vs {ta:.2} ± {ha:.2} s, mean step speed {:.2} vs {:.2} m/s ({} episodes each).",
                m.car, m.stats.mean_step_speed, a.stats.mean_step_speed, m.stats.episodes
            ));
        }
    }
    lines
}

/// A car's Euro NCAP-style total (sum of its tests' shares) and its mean
/// time lost over the test speeds where every run arrived.
fn car_summary(ctx: &Context<'_>, car: &str) -> (f32, Option<f32>) {
    let mut total = 0.0;
    for f in ncap_tests(ctx) {
        if let Some(r) = ctx.result(car, &f.test().name) {
            let (p, max) = points(r);
            total += p / max;
        }
    }
    let lost: Vec<f32> = ctx
        .results
        .iter()
        .filter(|r| r.car == car)
        .flat_map(|r| &r.speeds)
        .filter(|s| s.timeouts() == 0)
        .filter_map(|s| s.time_lost_s())
        .collect();
    let mean = (!lost.is_empty()).then(|| lost.iter().sum::<f32>() / lost.len() as f32);
    (total, mean)
}

/// The shielded baselines against the shielded learned cars, said plainly:
/// the rating and the time the protocol's pedestrians cost.
fn baseline_lines(ctx: &Context<'_>) -> Vec<String> {
    let shielded: Vec<&str> = ctx
        .cars()
        .into_iter()
        .filter(|(_, s)| *s)
        .map(|(c, _)| c)
        .collect();
    let (learned, baselines): (Vec<&str>, Vec<&str>) =
        shielded.into_iter().partition(|c| c.starts_with("level"));
    if learned.is_empty() || baselines.is_empty() {
        return Vec::new();
    }
    let summary = |cars: &[&str]| -> Vec<(String, f32, Option<f32>)> {
        cars.iter()
            .map(|c| {
                let (t, l) = car_summary(ctx, c);
                (c.to_string(), t, l)
            })
            .collect()
    };
    let (l, b) = (summary(&learned), summary(&baselines));
    let list = |v: &[(String, f32, Option<f32>)], time: bool| -> String {
        v.iter()
            .map(|(c, t, lost)| {
                if time {
                    format!("{c} {}", lost.map_or("—".into(), |x| format!("{x:.2} s")))
                } else {
                    format!("{c} {t:.2}")
                }
            })
            .collect::<Vec<_>>()
            .join(", ")
    };
    let best_l = l.iter().map(|e| e.1).fold(f32::NEG_INFINITY, f32::max);
    let best_b = b.iter().map(|e| e.1).fold(f32::NEG_INFINITY, f32::max);
    let n = ncap_tests(ctx).len();
    let rating = if best_b > best_l {
        "**a baseline beats the learned cars**"
    } else if best_b == best_l {
        "**a tie**: the best baseline rates as high as the best learned car"
    } else {
        "the learned cars rate higher"
    };
    let mut out = vec![format!(
        "Rating with the shield on (of {n}): {rating}: {}; {}.",
        list(&b, false),
        list(&l, false)
    )];
    let fastest = |v: &[(String, f32, Option<f32>)]| {
        v.iter().filter_map(|e| e.2).fold(f32::INFINITY, f32::min)
    };
    let (fl, fb) = (fastest(&l), fastest(&b));
    if fl.is_finite() && fb.is_finite() {
        let verdict = if fb < fl {
            "**a baseline loses less time than the learned cars**"
        } else {
            "the learned cars lose no more time than the baselines"
        };
        out.push(format!(
            "Time lost to the protocol's pedestrians, shielded, mean over the test speeds where every run arrived: {verdict}: {}; {}.",
            list(&b, true),
            list(&l, true)
        ));
    }
    out
}

fn markdown(ctx: &Context<'_>) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# Pedestrian test protocol: Euro NCAP AEB VRU and UN R152-style tests\n"
    );
    let _ = writeln!(
        s,
        "Generated by `{}` ({:.0} s); never edited by hand. The rules (timing, geometry, the test car, scoring, where this simulator differs from a test track) are in [docs/protocol.md](../protocol.md).\n",
        ctx.command, ctx.seconds
    );
    let _ = writeln!(
        s,
        "Every car decides through `CarController::decide` (the policy node's decision function) on the scene it sees; the rule car and the Autoware-style car hold the test speed as their target speed, the learned cars pick their own. The scripted cars are deterministic: one run per speed. The learned cars sample their actions: {} runs per speed (episode seeds `derive_seed({}, r)`, the same for every car), and a speed counts its worst run (highest impact speed). \"no shield\" rows are for comparison only.\n",
        ctx.plan.repeats, ctx.plan.seed
    );
    let _ = writeln!(s, "| file | test | version | car test speeds km/h | source |\n| --- | --- | --- | --- | --- |");
    for f in ctx.files {
        let t = f.test();
        let name = f
            .path
            .file_name()
            .map_or(String::new(), |n| n.to_string_lossy().into_owned());
        let speeds: Vec<String> = t.speeds_kmh.iter().map(|&v| kmh(v)).collect();
        let _ = writeln!(
            s,
            "| [{name}](../../scenarios/{name}) | {} | {} | {} | {} |",
            t.name,
            t.version,
            speeds.join(", "),
            t.source
        );
    }
    let _ = writeln!(s, "\n## Verdicts\n");
    for l in verdict_lines(ctx) {
        let _ = writeln!(s, "- {l}");
    }
    rating(ctx, &mut s);
    grids(ctx, &mut s);
    r152(ctx, &mut s);
    mixture_table(ctx, &mut s);
    details(ctx, &mut s);
    let _ = writeln!(
        s,
        "\n## Plots\n\n![impact speed against test speed](protocol_impact.png)\n\n![outcome grids](protocol_grid.png)"
    );
    s
}

fn ncap_tests<'a>(ctx: &Context<'a>) -> Vec<&'a ProtocolFile> {
    ctx.files
        .iter()
        .filter(|f| f.test().max_impact_kmh.is_empty())
        .collect()
}

fn rating(ctx: &Context<'_>, s: &mut String) {
    let tests = ncap_tests(ctx);
    let _ = writeln!(
        s,
        "\n## Rating in the manner of Euro NCAP\n\nPoints per test speed by colour band (green: avoided, 1; yellow: impact speed reduced by ≥ 75 % of the test speed, 0.75; orange ≥ 50 %, 0.5; brown ≥ 25 %, 0.25; red < 25 %, 0); per test the points over its speeds (of the number of speeds); the total is the sum of the tests' shares (of {} tests). This repository's rule, not Euro NCAP's point table (docs/protocol.md).\n",
        tests.len()
    );
    let mut header = String::from("| car |");
    let mut rule = String::from("| --- |");
    for f in &tests {
        let _ = write!(header, " {} |", f.test().name);
        rule.push_str(" --- |");
    }
    let _ = writeln!(s, "{header} total |\n{rule} --- |");
    for (car, _) in ctx.cars() {
        let mut row = format!("| {car} |");
        let mut total = 0.0;
        for f in &tests {
            match ctx.result(car, &f.test().name) {
                Some(r) => {
                    let (p, max) = points(r);
                    total += p / max;
                    let _ = write!(row, " {p:.2} / {max:.0} |");
                }
                None => row.push_str(" — |"),
            }
        }
        let _ = writeln!(s, "{row} {total:.2} / {} |", tests.len());
    }
}

fn grids(ctx: &Context<'_>, s: &mut String) {
    let _ = writeln!(
        s,
        "\n## Outcome grids\n\nPer test and car test speed: {} avoided, {} {} {} {} impact speed reduced by ≥ 75 / 50 / 25 / < 25 %; a hit shows the (worst) impact speed in km/h.",
        Band::Green.square(),
        Band::Yellow.square(),
        Band::Orange.square(),
        Band::Brown.square(),
        Band::Red.square()
    );
    for f in ctx.files {
        let t = f.test();
        let _ = writeln!(s, "\n### {} (version {})\n", t.name, t.version);
        let mut header = String::from("| car |");
        let mut rule = String::from("| --- |");
        for &v in &t.speeds_kmh {
            let _ = write!(header, " {} |", kmh(v));
            rule.push_str(" --- |");
        }
        let _ = writeln!(s, "{header}\n{rule}");
        for (car, _) in ctx.cars() {
            let Some(r) = ctx.result(car, &t.name) else {
                continue;
            };
            let mut row = format!("| {car} |");
            for sp in &r.speeds {
                let b = sp.band();
                if b == Band::Green {
                    let _ = write!(row, " {} |", b.square());
                } else {
                    let _ = write!(row, " {} {:.0} |", b.square(), sp.worst_impact_kmh());
                }
            }
            let _ = writeln!(s, "{row}");
        }
    }
}

fn r152(ctx: &Context<'_>, s: &mut String) {
    for f in ctx
        .files
        .iter()
        .filter(|f| !f.test().max_impact_kmh.is_empty())
    {
        let t = f.test();
        let _ = writeln!(
            s,
            "\n## {} pass/fail\n\nEach row: the highest impact speed allowed at the test speed (0: no collision), against the worst run's impact speed (km/h); the car passes when every row does.\n",
            t.name
        );
        let mut header = String::from("| car |");
        let mut rule = String::from("| --- |");
        for l in &t.max_impact_kmh {
            let _ = write!(
                header,
                " {} (≤ {}) |",
                kmh(l.speed_kmh),
                kmh(l.max_impact_kmh)
            );
            rule.push_str(" --- |");
        }
        let _ = writeln!(s, "{header} verdict |\n{rule} --- |");
        for (car, _) in ctx.cars() {
            let Some(r) = ctx.result(car, &t.name) else {
                continue;
            };
            let rows = verdicts(t, r);
            let mut line = format!("| {car} |");
            for v in &rows {
                let _ = write!(
                    line,
                    " {} {:.0} |",
                    if v.pass { "pass" } else { "**FAIL**" },
                    v.worst_impact_kmh
                );
            }
            let pass = rows.iter().all(|v| v.pass);
            let _ = writeln!(s, "{line} {} |", if pass { "**pass**" } else { "**fail**" });
        }
    }
}

fn mixture_table(ctx: &Context<'_>, s: &mut String) {
    if ctx.mixture.is_empty() {
        return;
    }
    let e = ctx.mixture[0].stats.episodes;
    let _ = writeln!(
        s,
        "\n## The paper's mixture\n\nThe same cars, shielded, on the paper's random scenario (SPEC §2: one pedestrian of a level-0 type drawn per episode, the SPEC car and road; {e} episodes on the test seeds, common to every car), the scripted cars at their validated target speeds. Time to destination over arrived episodes with its 95 % interval.\n\n| car | episodes | collisions | arrived | time to destination s (±95%) | mean step speed m/s | mean reward (±95%) | shield overrides |\n| --- | --- | --- | --- | --- | --- | --- | --- |"
    );
    for m in ctx.mixture {
        let c = &m.stats;
        let _ = writeln!(
            s,
            "| {} | {} | {} | {:.1}% | {} | {:.2} | {:.2} ± {:.2} | {:.1}% |",
            m.car,
            c.episodes,
            c.collisions,
            100.0 * c.arrival_rate,
            match (c.time_to_destination, c.time_to_destination_ci) {
                (Some(t), Some(h)) => format!("{t:.2} ± {h:.2}"),
                _ => "—".into(),
            },
            c.mean_step_speed,
            c.mean_reward,
            c.mean_reward_ci,
            100.0 * c.override_rate
        );
    }
}

fn details(ctx: &Context<'_>, s: &mut String) {
    let _ = writeln!(
        s,
        "\n## Every test speed\n\nAvoided: runs without a collision of all runs. Impact speed: the car's speed at the collision step (worst run). Speed reduction: test speed − worst impact speed. Minimum clearance: the smallest car–pedestrian gap of any run. Time lost: time to the destination minus the same car's on the empty road, same seed (mean over runs that arrived on both; \"timeout\" when a run did not arrive within the horizon). Shield overrides: decisions the shield replaced, mean per run."
    );
    for f in ctx.files {
        let t = f.test();
        let _ = writeln!(
            s,
            "\n### {}\n\n| car | speed km/h | avoided | impact km/h | speed reduction km/h | min clearance m | time lost s | shield overrides |\n| --- | --- | --- | --- | --- | --- | --- | --- |",
            t.name
        );
        for (car, _) in ctx.cars() {
            let Some(r) = ctx.result(car, &t.name) else {
                continue;
            };
            for sp in &r.speeds {
                let impact = sp.worst_impact_kmh();
                let lost = match (sp.time_lost_s(), sp.timeouts()) {
                    (Some(l), 0) => format!("{l:.2}"),
                    (Some(l), n) => format!("{l:.2} ({n} timeout)"),
                    (None, _) => "timeout".into(),
                };
                let _ = writeln!(
                    s,
                    "| {car} | {} | {}/{} | {} | {:.1} | {:.2} | {lost} | {:.1} |",
                    kmh(sp.speed_kmh),
                    sp.avoided(),
                    sp.runs.len(),
                    if sp.avoided() == sp.runs.len() {
                        "—".into()
                    } else {
                        format!("{impact:.1}")
                    },
                    sp.speed_reduction_kmh(),
                    sp.min_clearance(),
                    sp.shield_overrides()
                );
            }
        }
    }
}

/// Impact speed (worst run, 0 when avoided) against test speed, one panel
/// per test, one line per car.
fn plot_impact(ctx: &Context<'_>, path: &Path) -> Result<()> {
    let titles: Vec<String> = ctx
        .files
        .iter()
        .map(|f| format!("{}: impact speed (0 = avoided)", f.test().name))
        .collect();
    let panels: Vec<Panel<'_>> = ctx
        .files
        .iter()
        .zip(&titles)
        .map(|(f, title)| Panel {
            title,
            x_label: "car test speed km/h",
            x_format: AxisFormat::Integer,
            y_label: "impact speed km/h",
            y_range: None,
            series: ctx
                .cars()
                .into_iter()
                .filter_map(|(car, _)| {
                    let r = ctx.result(car, &f.test().name)?;
                    Some(Series {
                        name: car.to_string(),
                        points: r
                            .speeds
                            .iter()
                            .map(|s| (f64::from(s.speed_kmh), f64::from(s.worst_impact_kmh())))
                            .collect(),
                        band: None,
                    })
                })
                .collect(),
        })
        .collect();
    plot::line_panels(path, 900, &panels)
}

fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("plotting failed: {e}")
}

/// The outcome grids as one picture: per test a block of rows (cars) and
/// columns (test speeds), each cell coloured by its band.
fn plot_grid(ctx: &Context<'_>, path: &Path) -> Result<()> {
    let cars = ctx.cars();
    let (cell_w, cell_h, label_w, title_h) = (46i32, 22i32, 230i32, 30i32);
    let max_speeds = ctx
        .files
        .iter()
        .map(|f| f.test().speeds_kmh.len())
        .max()
        .unwrap_or(1) as i32;
    let block_h = title_h + cell_h * (cars.len() as i32 + 1) + 10;
    let width = (label_w + cell_w * max_speeds + 20) as u32;
    let height = (block_h * ctx.files.len() as i32 + 40) as u32;
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let font = ("sans-serif", 15).into_font();
    let bold = ("sans-serif", 17).into_font();
    for (k, f) in ctx.files.iter().enumerate() {
        let t = f.test();
        let top = 10 + k as i32 * block_h;
        root.draw(&Text::new(
            format!("{} (version {}) — car test speed km/h", t.name, t.version),
            (10, top),
            bold.clone(),
        ))
        .map_err(err)?;
        for (j, &v) in t.speeds_kmh.iter().enumerate() {
            let x = label_w + j as i32 * cell_w;
            root.draw(&Text::new(
                kmh(v),
                (x + 10, top + title_h - 8),
                font.clone(),
            ))
            .map_err(err)?;
        }
        for (i, (car, _)) in cars.iter().enumerate() {
            let y = top + title_h + 8 + i as i32 * cell_h;
            root.draw(&Text::new(car.to_string(), (10, y + 3), font.clone()))
                .map_err(err)?;
            let Some(r) = ctx.result(car, &t.name) else {
                continue;
            };
            for (j, sp) in r.speeds.iter().enumerate() {
                let x = label_w + j as i32 * cell_w;
                let (cr, cg, cb) = sp.band().rgb();
                root.draw(&Rectangle::new(
                    [(x, y), (x + cell_w - 3, y + cell_h - 3)],
                    RGBColor(cr, cg, cb).filled(),
                ))
                .map_err(err)?;
                if sp.band() != Band::Green {
                    root.draw(&Text::new(
                        format!("{:.0}", sp.worst_impact_kmh()),
                        (x + 10, y + 3),
                        font.clone().color(&WHITE),
                    ))
                    .map_err(err)?;
                }
            }
        }
    }
    let legend_y = height as i32 - 28;
    for (i, b) in Band::ALL.iter().enumerate() {
        let x = 10 + i as i32 * 145;
        let (cr, cg, cb) = b.rgb();
        root.draw(&Rectangle::new(
            [(x, legend_y), (x + 18, legend_y + 16)],
            RGBColor(cr, cg, cb).filled(),
        ))
        .map_err(err)?;
        let label = match b {
            Band::Green => "avoided",
            Band::Yellow => "reduced ≥ 75 %",
            Band::Orange => "reduced ≥ 50 %",
            Band::Brown => "reduced ≥ 25 %",
            Band::Red => "reduced < 25 %",
        };
        root.draw(&Text::new(label, (x + 24, legend_y), font.clone()))
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}
