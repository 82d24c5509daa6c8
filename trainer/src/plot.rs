//! PNG plots (plotters, bitmap backend): training curves, grouped bars with
//! error bars, and step-indexed line curves (speed profiles).

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Colour of series `i`.
pub fn color(i: usize) -> RGBColor {
    PALETTE[i % PALETTE.len()]
}

fn err<E: std::fmt::Display>(e: E) -> anyhow::Error {
    anyhow!("plotting failed: {e}")
}

fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-9 {
        return (lo - 1.0, hi + 1.0);
    }
    let pad = 0.05 * (hi - lo);
    (lo - pad, hi + pad)
}

/// A named line, optionally with a ± band.
pub struct Series {
    pub name: String,
    pub points: Vec<(f64, f64)>,
    /// Half-width of a shaded band around each point.
    pub band: Option<Vec<f64>>,
}

/// How an axis' tick labels print.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxisFormat {
    /// Whole numbers (counts such as episodes: `50000`, not `50000.0`).
    Integer,
    /// plotters' default.
    Decimal,
}

/// One panel of lines.
pub struct Panel<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub x_format: AxisFormat,
    pub y_label: &'a str,
    /// A fixed y range (shares: 0 to 1) instead of the data's.
    pub y_range: Option<(f64, f64)>,
    pub series: Vec<Series>,
}

/// Several panels stacked vertically in one PNG.
pub fn line_panels(path: &Path, width: u32, panels: &[Panel<'_>]) -> Result<()> {
    let height = 320 * panels.len() as u32;
    let root = BitMapBackend::new(path, (width, height)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let areas = root.split_evenly((panels.len(), 1));
    for (area, panel) in areas.iter().zip(panels) {
        let xs = panel
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.0));
        let (x0, x1) = bounds(xs);
        let ys = panel.series.iter().flat_map(|s| {
            let band = s.band.clone().unwrap_or_else(|| vec![0.0; s.points.len()]);
            s.points
                .iter()
                .zip(band)
                .flat_map(|(p, b)| [p.1 - b, p.1 + b])
                .collect::<Vec<_>>()
        });
        let (y0, y1) = panel.y_range.unwrap_or_else(|| bounds(ys));
        let mut chart = ChartBuilder::on(area)
            .caption(panel.title, ("sans-serif", 18))
            .margin(8)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        let integer = |x: &f64| format!("{x:.0}");
        let mut mesh = chart.configure_mesh();
        mesh.x_desc(panel.x_label).y_desc(panel.y_label);
        if panel.x_format == AxisFormat::Integer {
            mesh.x_label_formatter(&integer);
        }
        mesh.draw().map_err(err)?;
        for (i, s) in panel.series.iter().enumerate() {
            let c = color(i);
            if let Some(band) = &s.band {
                let upper: Vec<(f64, f64)> = s
                    .points
                    .iter()
                    .zip(band)
                    .map(|(p, b)| (p.0, p.1 + b))
                    .collect();
                let lower: Vec<(f64, f64)> = s
                    .points
                    .iter()
                    .zip(band)
                    .rev()
                    .map(|(p, b)| (p.0, p.1 - b))
                    .collect();
                let poly: Vec<(f64, f64)> = upper.into_iter().chain(lower).collect();
                chart
                    .draw_series(std::iter::once(Polygon::new(poly, c.mix(0.15).filled())))
                    .map_err(err)?;
            }
            chart
                .draw_series(LineSeries::new(s.points.iter().copied(), c.stroke_width(2)))
                .map_err(err)?
                .label(s.name.clone())
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 16, y)], c.stroke_width(2))
                });
        }
        if panel.series.len() > 1 || !panel.series.is_empty() && !panel.series[0].name.is_empty() {
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.9))
                .border_style(BLACK)
                .position(legend_corner(panel, (x0, x1), (y0, y1)))
                .draw()
                .map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

/// The corner of a line panel whose legend box covers the fewest points
/// (the box is taken as a third of the width and, per series, a tenth of
/// the height; ties go to the upper right).
fn legend_corner(
    panel: &Panel<'_>,
    (x0, x1): (f64, f64),
    (y0, y1): (f64, f64),
) -> SeriesLabelPosition {
    let w = (x1 - x0) / 3.0;
    let h = (y1 - y0) * (0.1 * panel.series.len() as f64).min(0.5);
    let corners = [
        (SeriesLabelPosition::UpperRight, x1 - w, y1 - h),
        (SeriesLabelPosition::UpperLeft, x0, y1 - h),
        (SeriesLabelPosition::LowerRight, x1 - w, y0),
        (SeriesLabelPosition::LowerLeft, x0, y0),
        (
            SeriesLabelPosition::MiddleRight,
            x1 - w,
            0.5 * (y0 + y1) - 0.5 * h,
        ),
    ];
    let covered = |&(_, bx, by): &(SeriesLabelPosition, f64, f64)| {
        panel
            .series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|(x, y)| (bx..=bx + w).contains(x) && (by..=by + h).contains(y))
            .count()
    };
    corners
        .iter()
        .min_by_key(|c| covered(c))
        .map_or(SeriesLabelPosition::UpperRight, |c| c.0.clone())
}

/// A legend outside the charts: one row of entries (a colour swatch and
/// the series name) per `per_row` series, drawn into `area`.
fn legend_strip(
    area: &DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>,
    names: &[String],
    per_row: usize,
) -> Result<()> {
    let (w, _) = area.dim_in_pixel();
    let per_row = per_row.max(1);
    let col = w as i32 / per_row as i32;
    for (i, name) in names.iter().enumerate() {
        let (x, y) = (
            10 + col * (i % per_row) as i32,
            8 + 22 * (i / per_row) as i32,
        );
        area.draw(&Rectangle::new(
            [(x, y), (x + 14, y + 14)],
            color(i).filled(),
        ))
        .map_err(err)?;
        area.draw(&Text::new(name.clone(), (x + 20, y), ("sans-serif", 15)))
            .map_err(err)?;
    }
    Ok(())
}

/// Height in pixels of a [`legend_strip`] of `n` entries.
fn legend_height(n: usize, per_row: usize) -> u32 {
    16 + 22 * n.div_ceil(per_row.max(1)) as u32
}

/// One bar: value with an asymmetric interval `[lo, hi]`.
#[derive(Debug, Clone)]
pub struct Bar {
    pub value: f64,
    pub lo: f64,
    pub hi: f64,
}

/// Grouped bars: `groups` along x, one bar per series in each group.
pub struct BarPanel<'a> {
    pub title: &'a str,
    pub y_label: &'a str,
    pub groups: Vec<String>,
    pub series: Vec<(String, Vec<Bar>)>,
}

/// Several grouped-bar panels side by side in one PNG, with one legend
/// below them (the panels' series, in order, share their colours).
pub fn bar_panels(path: &Path, panels: &[BarPanel<'_>]) -> Result<()> {
    let width = 560 * panels.len() as u32;
    let names: Vec<String> = panels
        .first()
        .map(|p| p.series.iter().map(|s| s.0.clone()).collect())
        .unwrap_or_default();
    let per_row = (width as usize / 280).max(1);
    let legend = legend_height(names.len(), per_row);
    let root = BitMapBackend::new(path, (width, 420 + legend)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (charts, strip) = root.split_vertically(420);
    legend_strip(&strip, &names, per_row)?;
    let areas = charts.split_evenly((1, panels.len()));
    for (area, panel) in areas.iter().zip(panels) {
        let n_groups = panel.groups.len().max(1);
        let n_series = panel.series.len().max(1);
        let all = panel
            .series
            .iter()
            .flat_map(|(_, bars)| bars.iter().flat_map(|b| [b.lo, b.hi, b.value, 0.0]));
        let (y0, y1) = bounds(all);
        let groups = panel.groups.clone();
        let mut chart = ChartBuilder::on(area)
            .caption(panel.title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(56)
            .build_cartesian_2d(0f64..n_groups as f64, y0..y1)
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n_groups * 2 + 1)
            .x_label_formatter(&|x| {
                let i = (x - 0.5).round();
                if (x - 0.5 - i).abs() < 1e-6 && i >= 0.0 && (i as usize) < groups.len() {
                    groups[i as usize].clone()
                } else {
                    String::new()
                }
            })
            .y_desc(panel.y_label)
            .draw()
            .map_err(err)?;
        let width = 0.8 / n_series as f64;
        for (s, (_, bars)) in panel.series.iter().enumerate() {
            let c = color(s);
            let rects = bars.iter().enumerate().map(|(g, b)| {
                let x0 = g as f64 + 0.1 + s as f64 * width;
                Rectangle::new([(x0, 0.0), (x0 + width * 0.9, b.value)], c.filled())
            });
            chart.draw_series(rects).map_err(err)?;
            // Error bars: a vertical line with caps (the `errorbar` feature
            // of plotters is not enabled in the workspace).
            let errs = bars.iter().enumerate().flat_map(|(g, b)| {
                let xm = g as f64 + 0.1 + s as f64 * width + width * 0.45;
                let cap = width * 0.2;
                [
                    PathElement::new(vec![(xm, b.lo), (xm, b.hi)], BLACK.stroke_width(1)),
                    PathElement::new(
                        vec![(xm - cap, b.lo), (xm + cap, b.lo)],
                        BLACK.stroke_width(1),
                    ),
                    PathElement::new(
                        vec![(xm - cap, b.hi), (xm + cap, b.hi)],
                        BLACK.stroke_width(1),
                    ),
                ]
            });
            chart.draw_series(errs).map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

/// One panel of horizontal grouped bars: a row of bars per group (from
/// the top), one bar per series; a series may have no bar in a group.
pub struct HBarPanel<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    /// Per series (its index in the legend): a bar per group.
    pub series: Vec<(usize, Vec<Option<Bar>>)>,
}

/// Horizontal grouped-bar panels side by side, the group names on the
/// left of the first, one legend (`legend`, colour `i` for series `i`)
/// below them: long group names stay readable and nothing covers a bar.
pub fn hbar_panels(
    path: &Path,
    groups: &[String],
    legend: &[String],
    panels: &[HBarPanel<'_>],
) -> Result<()> {
    let rows = groups.len().max(1);
    let bars_per_row = panels
        .iter()
        .map(|p| p.series.len())
        .max()
        .unwrap_or(1)
        .max(1);
    let row_px = (10 * bars_per_row as u32).max(28);
    let chart_h = 70 + row_px * rows as u32;
    let width = 480 * panels.len() as u32 + 160;
    let per_row = (width as usize / 300).max(1);
    let legend_h = legend_height(legend.len(), per_row);
    let root = BitMapBackend::new(path, (width, chart_h + legend_h)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let (charts, strip) = root.split_vertically(chart_h);
    legend_strip(&strip, legend, per_row)?;
    let (label_area, charts) = charts.split_horizontally(160);
    let areas = charts.split_evenly((1, panels.len()));
    let n = rows as f64;
    for (k, (area, panel)) in areas.iter().zip(panels).enumerate() {
        let hi = panel
            .series
            .iter()
            .flat_map(|(_, bars)| bars.iter().flatten().flat_map(|b| [b.hi, b.value]))
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max);
        let x1 = if hi > 0.0 { hi * 1.08 } else { 1.0 };
        let mut chart = ChartBuilder::on(area)
            .caption(panel.title, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size(4)
            .build_cartesian_2d(0f64..x1, 0f64..n)
            .map_err(err)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .y_labels(0)
            .x_labels(5)
            .x_desc(panel.x_label)
            .draw()
            .map_err(err)?;
        let m = panel.series.len().max(1) as f64;
        let h = 0.8 / m;
        for (j, (colour, bars)) in panel.series.iter().enumerate() {
            let c = color(*colour);
            // Group g's row, counted from the top.
            let y0 = |g: usize| n - 1.0 - g as f64 + 0.1 + (m - 1.0 - j as f64) * h;
            chart
                .draw_series(bars.iter().enumerate().filter_map(|(g, b)| {
                    let b = b.as_ref()?;
                    Some(Rectangle::new(
                        [(0.0, y0(g)), (b.value, y0(g) + h * 0.9)],
                        c.filled(),
                    ))
                }))
                .map_err(err)?;
            chart
                .draw_series(bars.iter().enumerate().filter_map(|(g, b)| {
                    let b = b.as_ref()?;
                    let ym = y0(g) + h * 0.45;
                    Some(PathElement::new(
                        vec![(b.lo, ym), (b.hi, ym)],
                        BLACK.stroke_width(1),
                    ))
                }))
                .map_err(err)?;
        }
        if k == 0 {
            // The group names, level with the first panel's rows.
            let plot = chart.plotting_area();
            let (_, y_px) = plot.get_pixel_range();
            let (y_top, y_bottom) = (y_px.start, y_px.end);
            for (g, name) in groups.iter().enumerate() {
                let y = y_top + ((g as f64 + 0.5) / n * (y_bottom - y_top) as f64) as i32 - 8;
                label_area
                    .draw(&Text::new(name.clone(), (6, y), ("sans-serif", 15)))
                    .map_err(err)?;
            }
        }
    }
    root.present().map_err(err)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn panel(points: Vec<(f64, f64)>) -> Panel<'static> {
        Panel {
            title: "",
            x_label: "",
            x_format: AxisFormat::Integer,
            y_label: "",
            y_range: None,
            series: vec![
                Series {
                    name: "a".into(),
                    points,
                    band: None,
                },
                Series {
                    name: "b".into(),
                    points: Vec::new(),
                    band: None,
                },
            ],
        }
    }

    /// The legend goes where it covers no line: not over a rate that sits
    /// at 1 along the top (the curves' "arrived" line), nor over a rising
    /// curve's end.
    #[test]
    fn the_legend_avoids_the_lines() {
        let flat_top: Vec<(f64, f64)> = (0..=100).map(|i| (i as f64, 1.0)).collect();
        let pos = legend_corner(&panel(flat_top), (0.0, 100.0), (0.0, 1.0));
        assert!(
            !matches!(
                pos,
                SeriesLabelPosition::UpperRight | SeriesLabelPosition::UpperLeft
            ),
            "{pos:?}"
        );
        let rising: Vec<(f64, f64)> = (0..=100).map(|i| (i as f64, i as f64)).collect();
        let pos = legend_corner(&panel(rising), (0.0, 100.0), (0.0, 100.0));
        assert!(matches!(pos, SeriesLabelPosition::UpperLeft), "{pos:?}");
        let nothing = legend_corner(&panel(Vec::new()), (0.0, 1.0), (0.0, 1.0));
        assert!(
            matches!(nothing, SeriesLabelPosition::UpperRight),
            "{nothing:?}"
        );
    }
}
