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
        let (y0, y1) = bounds(ys);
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
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(err)?;
        }
    }
    root.present().map_err(err)?;
    Ok(())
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

/// Several grouped-bar panels side by side in one PNG.
pub fn bar_panels(path: &Path, panels: &[BarPanel<'_>]) -> Result<()> {
    let width = 560 * panels.len() as u32;
    let root = BitMapBackend::new(path, (width, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(err)?;
    let areas = root.split_evenly((1, panels.len()));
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
        for (s, (name, bars)) in panel.series.iter().enumerate() {
            let c = color(s);
            let rects = bars.iter().enumerate().map(|(g, b)| {
                let x0 = g as f64 + 0.1 + s as f64 * width;
                Rectangle::new([(x0, 0.0), (x0 + width * 0.9, b.value)], c.filled())
            });
            chart
                .draw_series(rects)
                .map_err(err)?
                .label(name.clone())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], c.filled()));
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
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(err)?;
    }
    root.present().map_err(err)?;
    Ok(())
}
