//! `docs/results/scenes.md` and its plots from the typed results of
//! [`super`]: no episode runs here, and every figure comes from a cell's
//! [`SceneStats`] or a [`ScenePaired`] of its records.

use super::{
    paired, CombinationChoice, Driver, Mean, SceneGrid, ScenePaired, SceneStats, ScenesOptions,
    Street, HARD_BRAKE_MIN_SPEED, VANS,
};
use crate::plot::{self, Bar, BarPanel};
use anyhow::Result;
use lkmrl_agent::Combination;
use lkmrl_stats::wilson95;
use std::fmt::Write as _;
use std::path::Path;

fn pm(m: &Mean, digits: usize) -> String {
    if m.mean.is_nan() {
        return "—".into();
    }
    if m.half.is_nan() {
        return format!("{:.digits$}", m.mean);
    }
    format!("{:.digits$} ± {:.digits$}", m.mean, m.half)
}

fn signed(m: &Mean, digits: usize) -> String {
    if m.mean.is_nan() {
        return "—".into();
    }
    format!("{:+.digits$} ± {:.digits$}", m.mean, m.half)
}

fn share(k: usize, n: usize) -> String {
    let (lo, hi) = wilson95(k as u64, n as u64);
    format!(
        "{k} / {n} = {:.2}% [{:.2}, {:.2}]",
        100.0 * k as f64 / n.max(1) as f64,
        100.0 * lo,
        100.0 * hi
    )
}

fn combination_name(c: Combination) -> &'static str {
    match c {
        Combination::MostRestrictive => "most restrictive",
        Combination::MostCritical => "most critical",
    }
}

/// "lower is better" verdict of a paired difference `a − b`.
fn lower_verdict(d: &Mean, better: &str, worse: &str) -> String {
    if d.below_zero() {
        format!("**HOLDS** ({better})")
    } else if d.above_zero() {
        format!("**FAILS** ({worse})")
    } else {
        "not significant (95% interval contains 0)".into()
    }
}

/// Markdown table of every cell.
pub fn cell_table(cells: &[&SceneStats]) -> String {
    let mut s = String::from(
        "| street | car | episodes | collisions [95% Wilson] | return (±95%) | arrived | time to destination s (±95%) | shield overrides / episode (share of steps) | hard brakes / episode | throttle→brake flips / episode | assumption violations | min clearance m | hidden pedestrian / stepped out |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for c in cells {
        let _ = writeln!(
            s,
            "| {} | {} | {} | {} | {} | {:.1}% | {} | {} ({:.1}%) | {} | {} | {} | {:.2} | {} / {} |",
            c.street.label(),
            c.car,
            c.episodes,
            share(c.collisions, c.episodes),
            pm(&c.ret, 2),
            100.0 * c.arrived as f64 / c.episodes.max(1) as f64,
            pm(&c.time_to_destination, 2),
            pm(&c.overrides, 1),
            100.0 * c.override_rate,
            pm(&c.hard_brakes, 3),
            pm(&c.flips, 3),
            c.violations,
            c.min_clearance,
            c.hidden,
            c.stepped_out,
        );
    }
    s
}

/// Markdown table of paired differences.
fn paired_table(rows: &[(String, String, ScenePaired)]) -> String {
    let mut s = String::from(
        "| street | comparison | Δ return | Δ time to destination s (episodes both arrived) | Δ arrived | Δ hard brakes / episode | Δ flips / episode | Δ overrides / episode | Δ collisions |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    for (street, what, p) in rows {
        let _ = writeln!(
            s,
            "| {street} | {what} | {} | {} ({}) | {:+.2} ± {:.2} pts | {} | {} | {} | {:+.3} ± {:.3} pts |",
            signed(&p.ret, 3),
            signed(&p.time_to_destination, 3),
            p.both_arrived,
            100.0 * p.arrival.mean,
            100.0 * p.arrival.half,
            signed(&p.hard_brakes, 3),
            signed(&p.flips, 3),
            signed(&p.overrides, 2),
            100.0 * p.collisions.mean,
            100.0 * p.collisions.half,
        );
    }
    s
}

/// The learned cars' paired comparisons with the rule car, by street.
pub fn against_rule(grid: &SceneGrid, dt: f32) -> Result<Vec<(Driver, Street, ScenePaired)>> {
    let mut out = Vec::new();
    for cell in grid.cells.iter().filter(|c| c.driver.learned()) {
        let Some(rule) = grid.cell(Driver::Rule, cell.street) else {
            continue;
        };
        out.push((
            cell.driver,
            cell.street,
            paired(&cell.records, &rule.records, dt)?,
        ));
    }
    Ok(out)
}

/// Renders `scenes.md` (returned) and writes it with `scenes.json`,
/// `scenes_time.png` and `scenes_hard_braking.png` into `out`.
pub fn write(
    o: &ScenesOptions,
    choice: &CombinationChoice,
    grid: &SceneGrid,
    dt: f32,
    seconds: f64,
    out: &Path,
) -> Result<String> {
    std::fs::create_dir_all(out)?;
    let md = render(o, choice, grid, dt, seconds)?;
    std::fs::write(out.join("scenes.md"), &md)?;
    let json = serde_json::json!({
        "options": o,
        "combination_choice": choice,
        "grid": grid,
    });
    std::fs::write(
        out.join("scenes.json"),
        serde_json::to_string_pretty(&json)? + "\n",
    )?;
    plot(grid, out)?;
    Ok(md)
}

/// The markdown of `scenes.md`.
pub fn render(
    o: &ScenesOptions,
    choice: &CombinationChoice,
    grid: &SceneGrid,
    dt: f32,
    seconds: f64,
) -> Result<String> {
    let mut md = String::new();
    let _ = writeln!(md, "# Street scenes: several pedestrians and parked vans\n");
    let _ = writeln!(
        md,
        "Generated by `{}` ({seconds:.0} s wall time on the shared 2-core machine, release build). \
         Every cell: {} episodes on the **test** seeds ({}), played once; the one choice made here, \
         the learned cars' combination rule, was made on the **validation** seeds ({}, {} episodes \
         per cell). Every car plays the same streets and episodes (common random numbers), so the \
         comparisons are paired per episode, with 95% intervals; collision and arrival shares carry \
         95% Wilson intervals.\n",
        o.command, o.episodes, o.test_seed, o.validation_seed, o.validation_episodes,
    );
    protocol(&mut md, o);
    verdicts(&mut md, grid, dt)?;
    let _ = writeln!(md, "## Combination rule (validation seeds)\n");
    let _ =
        writeln!(
        md,
        "Each learned car with either rule on the streets with several pedestrians; differences \
         are *most critical − most restrictive*, paired per episode. The criterion: the return \
         (a collision costs −50 in it), paired per episode and pooled over every validation \
         episode of every (car, street); *most critical* is shipped when its 95% interval lies \
         wholly above 0, else *most restrictive* (the more cautious rule wins a tie). Pooled \
         return difference: **{}** over {} paired episodes → shipped: **{}**{}.\n",
        signed(&choice.pooled_return, 4),
        choice.differences.iter().map(|d| d.2.episodes).sum::<usize>(),
        combination_name(choice.chosen),
        if choice.chosen == Combination::default() {
            " (`Combination::default()`, what the nodes run)"
        } else {
            " — **not** `Combination::default()`: the default is to be changed"
        },
    );
    let rows: Vec<(String, String, ScenePaired)> = choice
        .differences
        .iter()
        .map(|(d, s, p)| (s.label(), d.label().to_string(), *p))
        .collect();
    let _ = writeln!(md, "{}", paired_table(&rows));
    let cells: Vec<&SceneStats> = choice.cells.iter().map(|c| &c.stats).collect();
    let _ = writeln!(md, "<details><summary>validation cells</summary>\n");
    let _ = writeln!(
        md,
        "{}",
        cell_table(&cells).replace(
            "| street | car |",
            "| street | car (combination rule in the order most restrictive, most critical) |",
        )
    );
    let _ = writeln!(md, "</details>\n");

    let _ = writeln!(
        md,
        "## Every cell (test seeds, learned cars with the {} rule)\n",
        combination_name(grid.combination)
    );
    let cells: Vec<&SceneStats> = grid.cells.iter().map(|c| &c.stats).collect();
    let _ = writeln!(md, "{}", cell_table(&cells));
    let _ = writeln!(md, "![time to destination](scenes_time.png)\n");
    let _ = writeln!(md, "![hard braking](scenes_hard_braking.png)\n");
    let _ = writeln!(md, "## Learned cars − rule car (test seeds, paired)\n");
    let rows: Vec<(String, String, ScenePaired)> = against_rule(grid, dt)?
        .into_iter()
        .map(|(d, s, p)| (s.label(), format!("{} − rule car", d.label()), p))
        .collect();
    let _ = writeln!(md, "{}", paired_table(&rows));
    Ok(md)
}

fn protocol(md: &mut String, o: &ScenesOptions) {
    let _ = writeln!(md, "## Set-up\n");
    let _ = writeln!(
        md,
        "- **Streets** (`sim::street::StreetSpec::draw`, one per episode): the SPEC's road, car \
         and destination (60 m); pedestrians on lines between 14 m and 57 m, 80% crossing (60% \
         from the near curb, 40% from the far curb, random start delays of 0–1.5 s) and 20% \
         walking along the road (half in the car's lane with traffic, half beside it either way). \
         Occluded streets add {VANS} parked vans (4.1–4.7 m long, near side 65%, else parked \
         across or in the opposite lane) and, when a van stands on the near side, replace one \
         pedestrian by one hidden just past that van's far end who walks out at the phantom speed \
         (8 km/h, already at speed when it leaves the curb) — the pedestrian count includes it."
    );
    let _ = writeln!(
        md,
        "- **Pedestrians' models**: the paper's level-0 mixture, one of types 1, 2 and 3 drawn \
         uniformly per pedestrian (type 1: a random action each step; types 2 and 3: walk at 5 and \
         3 km/h); the hidden pedestrian is a walker at 8 km/h. Unlike the shield's property test, \
         no pedestrian is capped: a type-1 pedestrian hidden behind a van may walk faster than the \
         phantom speed the shield assumes for hidden pedestrians (up to the 9 km/h top speed)."
    );
    let _ = writeln!(
        md,
        "- **Cars**, all behind the runtime shield with its defaults (latency 1 step, margin \
         0.05 m, phantoms at 8 km/h, docs/safety.md): the rule car (target speed {} m/s, margin \
         {} m){}; the shipped level-1 car with COLA (`models/cola_buffer.safetensors`, α = {:e}); \
         the level-2 car with COLA and its own buffer (`models/cola_buffer_level2.safetensors`, \
         α = {:e}). The learned cars sample their actions (as deployed), keep one belief filter \
         per pedestrian track (hypotheses: level-0 types 1–3 and the level-1 pedestrian), and \
         COLA adapts from the belief of the most critical pedestrian.",
        o.rule.target_speed,
        o.rule.margin,
        if o.level0 {
            "; the paper's level-0 car (10 m/s, blind: the shield does the rest)"
        } else {
            ""
        },
        o.alpha_level1,
        o.alpha_level2,
    );
    let _ = writeln!(
        md,
        "- **Comfort**, counted on the applied actions: a *hard-braking event* is a BRAKE step \
         (−5 m/s²) after a step that was not BRAKE (or at the episode's start) with the car faster \
         than {HARD_BRAKE_MIN_SPEED} m/s; a *throttle→brake flip* is an ACCELERATE step directly \
         followed by a BRAKE step. *Shield overrides*: decisions whose applied action is not the \
         policy's proposal. *Time to destination*: over the episodes that arrived within the \
         horizon (30 s); a car stuck behind a walker in its lane times out.\n"
    );
}

fn verdicts(md: &mut String, grid: &SceneGrid, dt: f32) -> Result<()> {
    let _ = writeln!(md, "## Against the goal (test seeds)\n");
    let total: usize = grid.cells.iter().map(|c| c.stats.collisions).sum();
    let episodes: usize = grid.cells.iter().map(|c| c.stats.episodes).sum();
    let zero = grid
        .cells
        .iter()
        .filter(|c| c.stats.collisions == 0)
        .count();
    let _ = writeln!(
        md,
        "- **0 collisions in every cell**: {} — {zero} of {} cells without a collision; {total} \
         collisions in {episodes} shielded episodes (95% Wilson upper bound {:.4}%).",
        if zero == grid.cells.len() {
            "**HOLDS**"
        } else {
            "**FAILS**"
        },
        grid.cells.len(),
        100.0 * wilson95(total as u64, episodes as u64).1,
    );
    for c in grid.cells.iter().filter(|c| c.stats.collisions > 0) {
        let notes: Vec<String> = c
            .records
            .iter()
            .filter_map(|r| r.collision.as_ref().map(|n| (r.episode, n)))
            .map(|(e, n)| {
                format!(
                    "episode {e}: {} ({}, {} steps in view, {:.2} m/s)",
                    n.model,
                    if n.crossing {
                        "crossing"
                    } else {
                        "walking along"
                    },
                    n.seen_steps,
                    n.speed
                )
            })
            .collect();
        let _ = writeln!(
            md,
            "  - {} on {}: {} — {}",
            c.stats.car,
            c.street.label(),
            c.stats.collisions,
            notes.join("; ")
        );
    }
    let violations: u64 = grid.cells.iter().map(|c| c.stats.violations).sum();
    let _ = writeln!(
        md,
        "- Assumption violations reported by the shield: {violations}."
    );
    let pairs = against_rule(grid, dt)?;
    for driver in [Driver::Level1Cola, Driver::Level2Cola] {
        let mine: Vec<&(Driver, Street, ScenePaired)> =
            pairs.iter().filter(|p| p.0 == driver).collect();
        if mine.is_empty() {
            continue;
        }
        let not_slower = mine
            .iter()
            .filter(|p| !p.2.time_to_destination.above_zero())
            .count();
        let faster = mine
            .iter()
            .filter(|p| p.2.time_to_destination.below_zero())
            .count();
        let calmer = mine.iter().filter(|p| p.2.hard_brakes.below_zero()).count();
        let both = mine
            .iter()
            .filter(|p| !p.2.time_to_destination.above_zero() && p.2.hard_brakes.below_zero())
            .count();
        let _ = writeln!(
            md,
            "- **{} at least as fast as the rule car with fewer hard-braking events**: {} — in \
             {both} of {} cells. Not significantly slower in {not_slower} (significantly faster \
             in {faster}); significantly fewer hard-braking events in {calmer}.",
            driver.label(),
            if both == mine.len() {
                "**HOLDS**"
            } else if both == 0 {
                "**FAILS**"
            } else {
                "**HOLDS IN PART**"
            },
            mine.len(),
        );
        for (_, street, p) in &mine {
            let _ = writeln!(
                md,
                "  - {}: time {} s → {}; hard brakes {} / episode → {}; arrived {:+.2} ± {:.2} pts",
                street.label(),
                signed(&p.time_to_destination, 3),
                lower_verdict(&p.time_to_destination, "faster", "slower"),
                signed(&p.hard_brakes, 3),
                lower_verdict(&p.hard_brakes, "fewer", "more"),
                100.0 * p.arrival.mean,
                100.0 * p.arrival.half,
            );
        }
    }
    let _ = writeln!(md);
    Ok(())
}

/// Time to destination and hard braking per street, one bar per car.
fn plot(grid: &SceneGrid, out: &Path) -> Result<()> {
    let mut drivers: Vec<Driver> = grid.cells.iter().map(|c| c.driver).collect();
    drivers.dedup();
    drivers.sort();
    drivers.dedup();
    let mut counts: Vec<usize> = grid.cells.iter().map(|c| c.street.pedestrians).collect();
    counts.sort();
    counts.dedup();
    let groups: Vec<String> = counts.iter().map(|n| format!("{n} ped.")).collect();
    let series = |occluded: bool, f: &dyn Fn(&SceneStats) -> Mean| -> Vec<(String, Vec<Bar>)> {
        drivers
            .iter()
            .map(|&d| {
                let bars = counts
                    .iter()
                    .map(|&pedestrians| {
                        let street = Street {
                            pedestrians,
                            occluded,
                        };
                        grid.cell(d, street).map_or(
                            Bar {
                                value: 0.0,
                                lo: 0.0,
                                hi: 0.0,
                            },
                            |c| {
                                let m = f(&c.stats);
                                let half = if m.half.is_finite() { m.half } else { 0.0 };
                                let value = if m.mean.is_finite() { m.mean } else { 0.0 };
                                Bar {
                                    value,
                                    lo: value - half,
                                    hi: value + half,
                                }
                            },
                        )
                    })
                    .collect();
                (d.label().to_string(), bars)
            })
            .collect()
    };
    let panels = |name: &str, y: &str, file: &str, f: &dyn Fn(&SceneStats) -> Mean| {
        let t0 = format!("{name}: no occluders");
        let t1 = format!("{name}: {VANS} vans + hidden pedestrian");
        plot::bar_panels(
            &out.join(file),
            &[
                BarPanel {
                    title: &t0,
                    y_label: y,
                    groups: groups.clone(),
                    series: series(false, f),
                },
                BarPanel {
                    title: &t1,
                    y_label: y,
                    groups: groups.clone(),
                    series: series(true, f),
                },
            ],
        )
    };
    panels(
        "time to destination (arrived, ±95%)",
        "s",
        "scenes_time.png",
        &|s| s.time_to_destination,
    )?;
    panels(
        "hard-braking events per episode (±95%)",
        "events / episode",
        "scenes_hard_braking.png",
        &|s| s.hard_brakes,
    )
}
