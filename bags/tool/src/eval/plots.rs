//! PNG plots of `lkmrl-bag eval` (plotters, bitmap backend).

use super::report::{EpisodeEval, StepTrace};
use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

/// Largest axis end drawn. A corrupt recording can hold a speed of 1e30 or
/// time stamps decades apart; plotters cannot tick such an f32 axis (it
/// loops for ever), so axes end at most here and points beyond are drawn
/// at the edge. Real episodes are far inside (seconds, metres, m/s).
const AXIS_CAP: f32 = 1e4;

/// The upper end of an axis holding `values`: the largest finite one, at
/// least `floor`, at most [`AXIS_CAP`].
fn axis_end(values: impl Iterator<Item = f32>, floor: f32) -> f32 {
    values
        .filter(|v| v.is_finite())
        .fold(floor, f32::max)
        .min(AXIS_CAP)
}

/// `v` on an axis `lo..hi`: clamped to it, `None` (not drawn) when not finite.
fn on_axis(v: f32, lo: f32, hi: f32) -> Option<f32> {
    v.is_finite().then(|| v.clamp(lo, hi))
}

/// The time axis' end of an episode's trace.
fn time_end(trace: &[StepTrace]) -> f32 {
    axis_end(trace.iter().map(|s| s.t as f32), 0.05)
}

/// A trace point `(t, y)` on axes `0..t_max` and `lo..hi`.
fn point(t: f64, y: f32, t_max: f32, lo: f32, hi: f32) -> Option<(f32, f32)> {
    Some((on_axis(t as f32, 0.0, t_max)?, on_axis(y, lo, hi)?))
}

fn err<E: std::fmt::Debug>(path: &Path) -> impl Fn(E) -> anyhow::Error + '_ {
    move |e| anyhow!("cannot draw {}: {e:?}", path.display())
}

/// Belief per hypothesis over time (solid: replayed, dotted: recorded),
/// the true model's line thicker.
pub(crate) fn belief_plot(
    path: &Path,
    id: u32,
    trace: &[StepTrace],
    hypotheses: &[String],
    truth: Option<usize>,
) -> Result<()> {
    let root = BitMapBackend::new(path, (900, 480)).into_drawing_area();
    root.fill(&WHITE).map_err(err(path))?;
    let t_max = time_end(trace);
    let title = match truth {
        Some(t) => format!(
            "episode {id}: belief, lines replayed, dots recorded (true model {})",
            hypotheses[t]
        ),
        None => format!("episode {id}: belief, lines replayed, dots recorded"),
    };
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(0f32..t_max, 0f32..1.02f32)
        .map_err(err(path))?;
    chart
        .configure_mesh()
        .x_desc("simulation time since episode start (s)")
        .y_desc("probability")
        .draw()
        .map_err(err(path))?;
    for (h, name) in hypotheses.iter().enumerate() {
        let color = COLORS[h % COLORS.len()];
        let width = if truth == Some(h) { 3 } else { 1 };
        chart
            .draw_series(LineSeries::new(
                trace
                    .iter()
                    .filter_map(|s| point(s.t, s.belief[h], t_max, 0.0, 1.02)),
                color.stroke_width(width),
            ))
            .map_err(err(path))?
            .label(name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
        if trace.iter().any(|s| s.recorded_belief.is_some()) {
            chart
                .draw_series(
                    trace
                        .iter()
                        .filter_map(|s| {
                            point(s.t, *s.recorded_belief.as_ref()?.get(h)?, t_max, 0.0, 1.02)
                        })
                        .step_by(2)
                        .map(|p| Circle::new(p, 1, color.filled())),
                )
                .map_err(err(path))?;
        }
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err(path))?;
    root.present().map_err(err(path))?;
    Ok(())
}

/// Clearance, time to collision and speed over time, with the replayed
/// and recorded actions.
pub(crate) fn safety_plot(path: &Path, id: u32, trace: &[StepTrace]) -> Result<()> {
    let root = BitMapBackend::new(path, (900, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(err(path))?;
    let (upper, lower) = root.split_vertically(420);
    let t_max = time_end(trace);
    let y_max = axis_end(trace.iter().flat_map(|s| [s.clearance, s.speed]), 1.0) * 1.05;
    let mut chart = ChartBuilder::on(&upper)
        .caption(format!("episode {id}: safety margins"), ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(45)
        .build_cartesian_2d(0f32..t_max, 0f32..y_max)
        .map_err(err(path))?;
    chart
        .configure_mesh()
        .y_desc("m, m/s, s")
        .draw()
        .map_err(err(path))?;
    chart
        .draw_series(LineSeries::new(
            trace
                .iter()
                .filter_map(|s| point(s.t, s.clearance, t_max, 0.0, y_max)),
            COLORS[0].stroke_width(2),
        ))
        .map_err(err(path))?
        .label("clearance (m)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], COLORS[0].stroke_width(2)));
    chart
        .draw_series(LineSeries::new(
            trace
                .iter()
                .filter_map(|s| point(s.t, s.speed, t_max, 0.0, y_max)),
            COLORS[1].stroke_width(1),
        ))
        .map_err(err(path))?
        .label("car speed (m/s)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], COLORS[1].stroke_width(2)));
    chart
        .draw_series(
            trace
                .iter()
                .filter_map(|s| point(s.t, s.ttc?, t_max, 0.0, y_max))
                .map(|p| Circle::new(p, 2, COLORS[3].filled())),
        )
        .map_err(err(path))?
        .label("time to collision (s)")
        .legend(|(x, y)| Circle::new((x + 10, y), 3, COLORS[3].filled()));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err(path))?;

    let mut actions = ChartBuilder::on(&lower)
        .caption(
            "actions (+1 accelerate, 0 cruise, -1 brake)",
            ("sans-serif", 16),
        )
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(0f32..t_max, -1.3f32..1.3f32)
        .map_err(err(path))?;
    actions
        .configure_mesh()
        .x_desc("simulation time since episode start (s)")
        .y_labels(3)
        .draw()
        .map_err(err(path))?;
    actions
        .draw_series(LineSeries::new(
            trace
                .iter()
                .filter_map(|s| point(s.t, s.action as f32 + 0.05, t_max, -1.3, 1.3)),
            COLORS[2].stroke_width(2),
        ))
        .map_err(err(path))?
        .label("replayed")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], COLORS[2].stroke_width(2)));
    actions
        .draw_series(LineSeries::new(
            trace
                .iter()
                .filter_map(|s| point(s.t, s.recorded_action? as f32 - 0.05, t_max, -1.3, 1.3)),
            COLORS[4].stroke_width(1),
        ))
        .map_err(err(path))?
        .label("recorded")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], COLORS[4].stroke_width(2)));
    actions
        .configure_series_labels()
        .position(SeriesLabelPosition::LowerRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(err(path))?;
    root.present().map_err(err(path))?;
    Ok(())
}

/// Agreement and belief accuracy per episode (bars).
pub(crate) fn summary_plot(path: &Path, episodes: &[EpisodeEval]) -> Result<()> {
    let root = BitMapBackend::new(path, (900, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(err(path))?;
    let n = episodes.len() as f32;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "per episode: agreement (blue), belief accuracy (orange)",
            ("sans-serif", 18),
        )
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(0f32..n, 0f32..1.05f32)
        .map_err(err(path))?;
    // The episode ids under their bars (at most about 20 labels).
    let every = episodes.len().div_ceil(20).max(1);
    let label = |x: &f32| {
        let i = (x - 0.5).round();
        let on_centre = (x - 0.5 - i).abs() < 1e-3 && i >= 0.0;
        match episodes.get(i as usize) {
            Some(e) if on_centre && (i as usize).is_multiple_of(every) => e.episode_id.to_string(),
            _ => String::new(),
        }
    };
    chart
        .configure_mesh()
        .x_desc("episode id (in bag order)")
        .y_desc("fraction of steps")
        .disable_x_mesh()
        .x_labels(2 * episodes.len() + 1)
        .x_label_formatter(&label)
        .draw()
        .map_err(err(path))?;
    // One bar per value and episode: (value, bar's left and right edge, colour).
    type Value = fn(&EpisodeEval) -> Option<f64>;
    let bars: [(Value, f32, f32, RGBColor); 2] = [
        (|e| e.agreement, 0.1, 0.48, COLORS[0]),
        (|e| e.belief_accuracy, 0.52, 0.9, COLORS[1]),
    ];
    for (value, left, right, color) in bars {
        chart
            .draw_series(episodes.iter().enumerate().filter_map(|(i, e)| {
                value(e).map(|a| {
                    Rectangle::new(
                        [(i as f32 + left, 0.0), (i as f32 + right, a as f32)],
                        color.filled(),
                    )
                })
            }))
            .map_err(err(path))?;
    }
    root.present().map_err(err(path))?;
    Ok(())
}
