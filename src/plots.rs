//! SVG plots for reports, drawn with `plotters`: lines of points with an optional Pareto front,
//! and horizontal bars. Logarithmic axes are drawn as log10 of the data with 10^k tick labels.

use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

/// Tableau's ten categorical colours: distinguishable, also in greyscale print.
const COLOURS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

pub struct Line {
    pub label: String,
    /// (x, y, name written beside the marker), sorted by x.
    pub points: Vec<(f64, f64, String)>,
    /// Join the points, or markers only.
    pub joined: bool,
}

pub struct Axes<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub log_x: bool,
    pub log_y: bool,
}

const SIZE: (u32, u32) = (720, 460);
const LEGEND_WIDTH: u32 = 260;
const FONT: &str = "sans-serif";
/// Readable at the report's page width (70 em, the SVG shown at its own size or smaller).
const TITLE_SIZE: u32 = 20;
const LABEL_SIZE: u32 = 16;
const TICK_SIZE: u32 = 14;

/// `fronts`: Pareto fronts (points sorted by x), each drawn as a thick grey path under the lines.
pub fn line_plot(axes: &Axes, lines: &[Line], fronts: &[Vec<(f64, f64)>]) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (SIZE.0 + LEGEND_WIDTH, SIZE.1)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let (plot_area, legend_area) = root.split_horizontally(SIZE.0);
        let transform = |(x, y): (f64, f64)| (scale(x, axes.log_x), scale(y, axes.log_y));
        let all: Vec<(f64, f64)> = lines.iter().flat_map(|l| l.points.iter().map(|p| transform((p.0, p.1)))).collect();
        let (x_range, y_range) = (padded(all.iter().map(|p| p.0)), padded(all.iter().map(|p| p.1)));
        let mut chart = ChartBuilder::on(&plot_area)
            .caption(axes.title, (FONT, TITLE_SIZE))
            .margin(12)
            .x_label_area_size(50)
            .y_label_area_size(80)
            .build_cartesian_2d(x_range, y_range)
            .map_err(|e| e.to_string())?;
        let x_format = |v: &f64| tick(*v, axes.log_x);
        let y_format = |v: &f64| tick(*v, axes.log_y);
        chart
            .configure_mesh()
            .x_desc(axes.x_label)
            .y_desc(axes.y_label)
            .x_label_formatter(&x_format)
            .y_label_formatter(&y_format)
            .label_style((FONT, TICK_SIZE))
            .axis_desc_style((FONT, LABEL_SIZE))
            .light_line_style(RGBColor(235, 235, 235))
            .draw()
            .map_err(|e| e.to_string())?;
        let grey = RGBColor(200, 200, 200);
        for front in fronts {
            let path: Vec<(f64, f64)> = front.iter().copied().map(transform).collect();
            chart.draw_series(LineSeries::new(path, grey.stroke_width(8))).map_err(|e| e.to_string())?;
        }
        for (i, line) in lines.iter().enumerate() {
            let colour = COLOURS[i % COLOURS.len()];
            let points: Vec<(f64, f64)> = line.points.iter().map(|p| transform((p.0, p.1))).collect();
            if line.joined {
                chart
                    .draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))
                    .map_err(|e| e.to_string())?;
            }
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 4, colour.filled()))).map_err(|e| e.to_string())?;
            let names = points.iter().zip(&line.points).filter(|(_, p)| !p.2.is_empty());
            chart
                .draw_series(names.map(|(&at, p)| {
                    EmptyElement::at(at) + Text::new(p.2.clone(), (6, -14), (FONT, 12).into_font().color(&colour))
                }))
                .map_err(|e| e.to_string())?;
        }
        // The legend beside the plot, where it hides no point.
        let mut entries: Vec<(String, ShapeStyle)> =
            lines.iter().enumerate().map(|(i, l)| (l.label.clone(), COLOURS[i % COLOURS.len()].filled())).collect();
        if !fronts.is_empty() {
            entries.push(("Pareto front".into(), grey.filled()));
        }
        for (i, (label, style)) in entries.iter().enumerate() {
            let y = 50 + 22 * i as i32;
            legend_area.draw(&Circle::new((10, y), 5, *style)).map_err(|e| e.to_string())?;
            legend_area
                .draw(&Text::new(label.clone(), (22, y - 8), (FONT, 14).into_font()))
                .map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

/// One bar per (name, value), top to bottom, each named on the axis and its value written at
/// its end (plotters' own y labels fall on its tick positions, not on the bars).
pub fn bar_plot(title: &str, x_label: &str, bars: &[(String, f64)]) -> Result<String, String> {
    let mut svg = String::new();
    {
        let count = bars.len().max(1);
        let height = (90 + 26 * count as u32).max(200);
        let longest = bars.iter().map(|b| b.0.chars().count()).max().unwrap_or(4) as u32;
        let name_width = (longest * 8 + 20).clamp(90, 320);
        let root = SVGBackend::with_string(&mut svg, (SIZE.0, height)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| e.to_string())?;
        let top = bars.iter().map(|b| b.1).fold(0.0, f64::max).max(1e-9) * 1.15;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, (FONT, TITLE_SIZE))
            .margin(12)
            .x_label_area_size(48)
            .y_label_area_size(name_width)
            .build_cartesian_2d(0.0..top, 0.0..count as f64)
            .map_err(|e| e.to_string())?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .label_style((FONT, TICK_SIZE))
            .axis_desc_style((FONT, LABEL_SIZE))
            .y_labels(0)
            .disable_y_mesh()
            .draw()
            .map_err(|e| e.to_string())?;
        let row_of = |i: usize| (count - 1 - i) as f64;
        chart
            .draw_series(bars.iter().enumerate().map(|(i, (_, value))| {
                Rectangle::new([(0.0, row_of(i) + 0.15), (*value, row_of(i) + 0.85)], COLOURS[0].filled())
            }))
            .map_err(|e| e.to_string())?;
        let name_style = TextStyle::from((FONT, TICK_SIZE).into_font()).pos(Pos::new(HPos::Right, VPos::Center));
        let value_style = TextStyle::from((FONT, TICK_SIZE - 1).into_font()).pos(Pos::new(HPos::Left, VPos::Center));
        for (i, (name, value)) in bars.iter().enumerate() {
            let (x0, y) = chart.backend_coord(&(0.0, row_of(i) + 0.5));
            root.draw(&Text::new(name.clone(), (x0 - 8, y), name_style.clone())).map_err(|e| e.to_string())?;
            let (x1, _) = chart.backend_coord(&(*value, row_of(i) + 0.5));
            root.draw(&Text::new(tick(*value, false), (x1 + 6, y), value_style.clone())).map_err(|e| e.to_string())?;
        }
        root.present().map_err(|e| e.to_string())?;
    }
    Ok(svg)
}

fn scale(v: f64, log: bool) -> f64 {
    if log {
        v.log10()
    } else {
        v
    }
}

fn tick(v: f64, log: bool) -> String {
    let value = if log { 10f64.powf(v) } else { v };
    if value == 0.0 {
        return "0".into();
    }
    if value.abs() >= 1e4 || value.abs() < 1e-3 {
        return format!("{value:.1e}");
    }
    // Two significant digits on log axes (their ticks fall between round numbers), three on linear.
    let digits = if log { 2 } else { 3 };
    let decimals = (digits - 1 - value.abs().log10().floor() as i32).max(0) as usize;
    let text = format!("{value:.decimals$}");
    if text.contains('.') {
        text.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        text
    }
}

/// The data range with 5 % room on each side (a unit range around a single value).
fn padded(values: impl Iterator<Item = f64>) -> std::ops::Range<f64> {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() || !hi.is_finite() {
        return 0.0..1.0;
    }
    let room = if hi > lo { (hi - lo) * 0.05 } else { 0.5 };
    (lo - room)..(hi + room)
}
