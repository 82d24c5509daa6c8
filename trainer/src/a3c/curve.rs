//! The training curve's files: `<model>.curve.csv` (one row per block of
//! `log_every` episodes) and its plot `<model>.curve.png`.

use super::{CurveRow, Learner};
use crate::plot::{self, AxisFormat, Panel, Series};
use anyhow::{bail, Context, Result};
use std::path::Path;

/// The columns of the CSV, in order, with how each is printed.
const COLUMNS: [&str; 12] = [
    "episodes",
    "env_steps",
    "updates",
    "wall_s",
    "lr",
    "mean_return",
    "std_return",
    "collision_rate",
    "arrival_rate",
    "crossing_rate",
    "mean_episode_steps",
    "override_rate",
];

/// Columns that curve files written before them lack.
const ADDED_LATER: [&str; 2] = ["crossing_rate", "override_rate"];

fn fields(r: &CurveRow) -> [String; 12] {
    [
        r.episodes.to_string(),
        r.env_steps.to_string(),
        r.updates.to_string(),
        format!("{:.2}", r.wall_s),
        format!("{:e}", r.lr),
        format!("{:.4}", r.mean_return),
        format!("{:.4}", r.std_return),
        format!("{:.4}", r.collision_rate),
        format!("{:.4}", r.arrival_rate),
        format!("{:.4}", r.crossing_rate),
        format!("{:.1}", r.mean_episode_steps),
        format!("{:.6}", r.override_rate),
    ]
}

/// Writes the curve as CSV (every [`CurveRow`] field, header first).
pub fn write_curve_csv(path: &Path, curve: &[CurveRow]) -> Result<()> {
    let mut out = COLUMNS.join(",") + "\n";
    for r in curve {
        out.push_str(&fields(r).join(","));
        out.push('\n');
    }
    std::fs::write(path, out).with_context(|| format!("writing {}", path.display()))
}

/// A curve read back from its CSV.
#[derive(Debug, Clone, PartialEq)]
pub struct CurveFile {
    pub rows: Vec<CurveRow>,
    /// Columns of [`ADDED_LATER`] the file does not have (their fields
    /// read as NaN): the file was written before they existed.
    pub missing: Vec<&'static str>,
}

impl CurveFile {
    pub fn has(&self, column: &str) -> bool {
        !self.missing.contains(&column)
    }
}

/// Reads a curve CSV written by [`write_curve_csv`] (or by an earlier
/// trainer, without the columns added later).
pub fn read_curve_csv(path: &Path) -> Result<CurveFile> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    parse_curve_csv(&text).with_context(|| format!("parsing {}", path.display()))
}

fn parse_curve_csv(text: &str) -> Result<CurveFile> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().context("empty file")?.split(',').collect();
    let mut at = [usize::MAX; 12];
    let mut missing = Vec::new();
    for (i, name) in COLUMNS.iter().enumerate() {
        match header.iter().position(|h| h == name) {
            Some(p) => at[i] = p,
            None if ADDED_LATER.contains(name) => missing.push(*name),
            None => bail!("no column `{name}` in the header"),
        }
    }
    let mut rows = Vec::new();
    for (n, line) in lines.enumerate() {
        let cells: Vec<&str> = line.split(',').collect();
        anyhow::ensure!(
            cells.len() == header.len(),
            "row {}: {} fields, the header has {}",
            n + 1,
            cells.len(),
            header.len()
        );
        let get = |i: usize| -> Result<&str> { Ok(cells.get(at[i]).copied().unwrap_or("NaN")) };
        let int = |i: usize| -> Result<u64> {
            get(i)?
                .parse()
                .with_context(|| format!("row {}: `{}` is not a count", n + 1, COLUMNS[i]))
        };
        let float = |i: usize| -> Result<f64> {
            get(i)?
                .parse()
                .with_context(|| format!("row {}: `{}` is not a number", n + 1, COLUMNS[i]))
        };
        rows.push(CurveRow {
            episodes: int(0)?,
            env_steps: int(1)?,
            updates: int(2)?,
            wall_s: float(3)?,
            lr: float(4)?,
            mean_return: float(5)? as f32,
            std_return: float(6)? as f32,
            collision_rate: float(7)? as f32,
            arrival_rate: float(8)? as f32,
            crossing_rate: float(9)? as f32,
            mean_episode_steps: float(10)? as f32,
            override_rate: float(11)? as f32,
        });
    }
    Ok(CurveFile { rows, missing })
}

/// What the curve's plot needs to know about its run.
#[derive(Debug, Clone)]
pub struct CurveInfo<'a> {
    pub name: &'a str,
    pub learner: Learner,
    /// The shield was in the loop (its override rate is a panel).
    pub shielded: bool,
}

/// The learning rates of a curve and the episode each took over at, e.g.
/// "lr 1e-3" or "lr 1e-3, 3e-4 from episode 40000".
fn lr_text(rows: &[CurveRow]) -> String {
    let mut text = String::new();
    let mut last = None;
    for r in rows {
        if last != Some(r.lr) {
            if last.is_none() {
                text = format!("lr {:e}", r.lr);
            } else {
                text += &format!(", {:e} from episode {}", r.lr, r.episodes);
            }
            last = Some(r.lr);
        }
    }
    text
}

/// The training-curve PNG of one model: the return per block, how the
/// block's episodes ended, and (shield in the loop) the shield's override
/// rate. Outcome lines that are 0 in every block are left out (say so in
/// the panel's title), as is any column the file lacks.
pub fn plot_curve(path: &Path, info: &CurveInfo<'_>, curve: &CurveFile) -> Result<()> {
    let rows = &curve.rows;
    let x = |r: &CurveRow| r.episodes as f64;
    let line = |name: &str, f: &dyn Fn(&CurveRow) -> f32| Series {
        name: name.into(),
        points: rows.iter().map(|r| (x(r), f64::from(f(r)))).collect(),
        band: None,
    };
    let block = rows.first().map_or(0, |r| r.episodes);
    let title_return = format!(
        "{}: mean episode return ± std, blocks of {block} episodes ({})",
        info.name,
        lr_text(rows)
    );
    let mut ends = Vec::new();
    let mut never = Vec::new();
    let mut keep = |name: &str, f: &dyn Fn(&CurveRow) -> f32, always: bool| {
        if always || rows.iter().any(|r| f(r) > 0.0) {
            ends.push(line(name, f));
        } else {
            never.push(name.to_string());
        }
    };
    match info.learner {
        Learner::Car => keep("arrived", &|r| r.arrival_rate, true),
        Learner::Pedestrian if curve.has("crossing_rate") => {
            keep("pedestrian crossed", &|r| r.crossing_rate, true);
            keep("car arrived first", &|r| r.arrival_rate, false);
        }
        // Files written before the crossing had its own column counted it
        // as an arrival.
        Learner::Pedestrian => keep(
            "crossed or car arrived (not told apart in this file)",
            &|r| r.arrival_rate,
            true,
        ),
    }
    keep("collision", &|r| r.collision_rate, false);
    let timeout = |r: &CurveRow| {
        let crossed = if r.crossing_rate.is_nan() {
            0.0
        } else {
            r.crossing_rate
        };
        (1.0 - r.arrival_rate - crossed - r.collision_rate).max(0.0)
    };
    // Rates are printed with 4 decimals: below half of the last one is 0.
    keep(
        "timeout",
        &|r| if timeout(r) < 5e-5 { 0.0 } else { timeout(r) },
        false,
    );
    let overrides = info.shielded && curve.has("override_rate");
    let mut title_ends = String::from("how the block's episodes ended");
    if !never.is_empty() {
        title_ends += &format!(" (never: {})", never.join(", "));
    }
    if info.shielded && !overrides {
        title_ends += "; shield override rate not recorded in this file";
    }
    let mut panels = vec![
        Panel {
            title: &title_return,
            x_label: "episodes",
            x_format: AxisFormat::Integer,
            y_label: "return",
            y_range: None,
            series: vec![Series {
                name: String::new(),
                points: rows
                    .iter()
                    .map(|r| (x(r), f64::from(r.mean_return)))
                    .collect(),
                band: Some(rows.iter().map(|r| f64::from(r.std_return)).collect()),
            }],
        },
        Panel {
            title: &title_ends,
            x_label: "episodes",
            x_format: AxisFormat::Integer,
            y_label: "share of the block's episodes",
            y_range: Some((0.0, 1.02)),
            series: ends,
        },
    ];
    if overrides {
        panels.push(Panel {
            title: "safety shield: share of the learner's steps it overrode",
            x_label: "episodes",
            x_format: AxisFormat::Integer,
            y_label: "override rate",
            y_range: None,
            series: vec![line("", &|r| r.override_rate)],
        });
    }
    plot::line_panels(path, 900, &panels)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(k: u64) -> CurveRow {
        CurveRow {
            episodes: 500 * k,
            env_steps: 70_000 * k + 3,
            updates: 1000 * k + 1,
            wall_s: 1.25 * k as f64,
            lr: if k < 3 { 1e-3 } else { 3e-4 },
            mean_return: 5.5 + k as f32 * 0.125,
            std_return: 0.25,
            collision_rate: 0.0,
            arrival_rate: 0.875,
            crossing_rate: 0.0625,
            mean_episode_steps: 140.5,
            override_rate: 0.031_25,
        }
    }

    /// Every field goes out and comes back (the override rate used to be
    /// dropped from the file), with the printed precision.
    #[test]
    fn the_csv_keeps_every_field() {
        let dir = std::env::temp_dir().join(format!("lkmrl-curve-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("x.curve.csv");
        let curve: Vec<CurveRow> = (1..=4).map(row).collect();
        write_curve_csv(&path, &curve).unwrap();
        let back = read_curve_csv(&path).unwrap();
        assert!(back.missing.is_empty());
        // The chosen values print exactly at the CSV's precision.
        assert_eq!(back.rows, curve);
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(
            text.lines().next().unwrap().split(',').count(),
            COLUMNS.len()
        );
        assert!(text.lines().nth(1).unwrap().ends_with(",140.5,0.031250"));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A file written before `crossing_rate` and `override_rate` existed
    /// (the shipped models' curves) reads with those as NaN, named missing.
    #[test]
    fn an_older_csv_reads_with_its_missing_columns_named() {
        let old = "episodes,env_steps,updates,wall_s,lr,mean_return,std_return,collision_rate,arrival_rate,mean_episode_steps\n\
                   5000,1381601,2193,2.06,1e-3,5.3444,3.3057,0.0000,0.9726,272.7\n";
        let c = parse_curve_csv(old).unwrap();
        assert_eq!(c.missing, vec!["crossing_rate", "override_rate"]);
        assert!(!c.has("override_rate") && c.has("arrival_rate"));
        let r = &c.rows[0];
        assert_eq!(
            (r.episodes, r.env_steps, r.updates),
            (5000, 1_381_601, 2193)
        );
        assert_eq!((r.mean_return, r.arrival_rate), (5.3444, 0.9726));
        assert!(r.crossing_rate.is_nan() && r.override_rate.is_nan());
        let e = parse_curve_csv("episodes,lr\n1,1e-3\n").unwrap_err();
        assert_eq!(e.to_string(), "no column `env_steps` in the header");
        let e = parse_curve_csv(&old.replace("2193", "x")).unwrap_err();
        assert_eq!(e.to_string(), "row 1: `updates` is not a count");
        let e = parse_curve_csv(&old.replace(",272.7", "")).unwrap_err();
        assert_eq!(e.to_string(), "row 1: 9 fields, the header has 10");
    }

    #[test]
    fn the_learning_rates_are_named_with_where_they_changed() {
        let rows: Vec<CurveRow> = (1..=4).map(row).collect();
        assert_eq!(lr_text(&rows), "lr 1e-3, 3e-4 from episode 1500");
        assert_eq!(lr_text(&rows[..2]), "lr 1e-3");
    }
}
