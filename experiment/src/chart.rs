//! One bar chart per metric: a group per row, a bar per set with its 95 %
//! interval as a whisker, and the paper's value as a red tick.

use std::path::Path;

use anyhow::{Context, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::FontStyle;

use super::report::Cell;
use super::spec::{Experiment, Metric};

const COLORS: [RGBColor; 4] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
];

/// The chart's drawing area with its axes: row `i` spans `[i, i + 1)` on x.
type Chart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Draw `metric` (the sets that have it) for every row into `out`.
pub fn bar_chart(
    e: &Experiment,
    cells: &[Vec<Vec<Option<Cell>>>],
    m: Metric,
    out: &Path,
) -> Result<()> {
    register_font()?;
    let sets = metric_columns(e, m);
    let scale = if m.percent { 100.0 } else { 1.0 };
    let top = (y_top(cells, &sets, m) * scale * 1.1).max(1e-6);
    let (w, h) = (240 + 140 * e.rows.len() as u32, 560u32);
    let mut buf = vec![255u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        root.fill(&WHITE)?;
        let unit = if m.percent { " (%)" } else { "" };
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("{}: {}{unit}", e.header.name, m.label), ("sans-serif", 22))
            .margin(16)
            .x_label_area_size(60)
            .y_label_area_size(64)
            .build_cartesian_2d(0.0..e.rows.len() as f64, 0.0..top)?;
        draw_axes(&mut chart, e, &format!("{}{unit}", m.label))?;
        let width = 0.8 / sets.len().max(1) as f64;
        for (k, &(si, mi)) in sets.iter().enumerate() {
            let bars = SetBars { k, si, mi, width, scale, color: COLORS[k % COLORS.len()] };
            bars.draw(&mut chart, e, cells)?;
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .position(SeriesLabelPosition::UpperRight)
            .draw()?;
        root.draw(&Text::new(
            "bars: ours, whiskers: 95 % interval, red ticks: the paper",
            (70, (h - 18) as i32),
            ("sans-serif", 13),
        ))?;
        root.present()?;
    }
    save_png(w, h, buf, out)
}

/// `(set index, column index of the metric in that set)` for the sets that have `m`.
fn metric_columns(e: &Experiment, m: Metric) -> Vec<(usize, usize)> {
    e.sets
        .iter()
        .enumerate()
        .filter_map(|(si, s)| e.columns(s).iter().position(|c| c.key == m.key).map(|mi| (si, mi)))
        .collect()
}

/// The largest interval end or paper value to show (at least 1 for a percentage).
fn y_top(cells: &[Vec<Vec<Option<Cell>>>], sets: &[(usize, usize)], m: Metric) -> f64 {
    let mut top: f64 = if m.percent { 1.0 } else { 0.0 };
    for row in cells {
        for &(si, mi) in sets {
            if let Some(c) = &row[si][mi] {
                top = top.max(c.hi).max(c.paper.unwrap_or(0.0));
            }
        }
    }
    top
}

/// The mesh, the row names under their groups and the y label.
fn draw_axes(chart: &mut Chart, e: &Experiment, y_desc: &str) -> Result<()> {
    let names: Vec<String> = e.rows.iter().map(|r| r.name.clone()).collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(e.rows.len() * 2 + 1)
        .x_label_formatter(&|x| {
            let i = x.floor() as usize;
            if (x - i as f64 - 0.5).abs() < 1e-6 {
                names.get(i).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc(y_desc)
        .label_style(("sans-serif", 14))
        .draw()?;
    Ok(())
}

/// The `k`-th set's bars (set `si`, metric column `mi`), one per row.
struct SetBars {
    k: usize,
    si: usize,
    mi: usize,
    width: f64,
    scale: f64,
    color: RGBColor,
}

impl SetBars {
    /// A bar per row with a cell, its interval as a whisker, the paper's value as a red tick.
    fn draw(
        &self,
        chart: &mut Chart,
        e: &Experiment,
        cells: &[Vec<Vec<Option<Cell>>>],
    ) -> Result<()> {
        let (scale, width, color) = (self.scale, self.width, self.color);
        let mut bars = Vec::new();
        let mut whiskers = Vec::new();
        let mut ticks = Vec::new();
        for (ri, row) in cells.iter().enumerate() {
            let x0 = ri as f64 + 0.1 + self.k as f64 * width;
            let x1 = x0 + width * 0.9;
            let xm = 0.5 * (x0 + x1);
            if let Some(c) = &row[self.si][self.mi] {
                bars.push(Rectangle::new([(x0, 0.0), (x1, c.value * scale)], color.filled()));
                whiskers.push(PathElement::new(
                    vec![(xm, c.lo * scale), (xm, c.hi * scale)],
                    BLACK.stroke_width(2),
                ));
                if let Some(p) = c.paper {
                    ticks.push(PathElement::new(
                        vec![(x0, p * scale), (x1, p * scale)],
                        RED.stroke_width(3),
                    ));
                }
            }
        }
        let label = e.sets[self.si].name.clone();
        chart
            .draw_series(bars)?
            .label(label)
            .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 14, y + 6)], color.filled()));
        chart.draw_series(whiskers)?;
        chart.draw_series(ticks)?;
        Ok(())
    }
}

/// Write the RGB buffer as a PNG, whole or not at all.
fn save_png(w: u32, h: u32, buf: Vec<u8>, out: &Path) -> Result<()> {
    let img = image::RgbImage::from_raw(w, h, buf).context("image buffer size")?;
    let tmp = out.with_extension("png.tmp");
    img.save_with_format(&tmp, image::ImageFormat::Png)
        .with_context(|| format!("writing {}", tmp.display()))?;
    std::fs::rename(&tmp, out).with_context(|| format!("writing {}", out.display()))?;
    Ok(())
}

/// DejaVu Sans (Bitstream Vera licence, `assets/fonts/LICENSE-DejaVu.txt`), so text renders
/// without system fonts: every chart of the project draws with it.
static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Make the embedded font plotters' `sans-serif`.
pub fn register_font() -> Result<()> {
    plotters::style::register_font("sans-serif", FontStyle::Normal, FONT)
        .map_err(|_| anyhow::anyhow!("the embedded font does not load"))
}
