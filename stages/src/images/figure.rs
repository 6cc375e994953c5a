//! Labelled figures a person can read without the README: a grid of pictures with a title, row
//! labels, column headings and colour bars with numeric ticks, and heat maps of matrices on
//! labelled axes. Each figure is one SVG document (text as `<text>`, so tests and search find
//! the words) and the PNG resvg draws from it with the shipped font.

use super::svg::{Svg, TextStyle};
use rayon::prelude::*;

/// A figure in both forms: the SVG (vector, self-contained) and its PNG.
pub struct Drawn {
    pub svg: String,
    pub png: Vec<u8>,
}

impl Drawn {
    fn of(svg: Svg) -> Result<Drawn, String> {
        let svg = svg.finish();
        let png = super::raster::png(&svg)?;
        Ok(Drawn { svg, png })
    }
}

/// A colour scale: what it measures (with units) and ticks at positions `t` ∈ [0, 1] of the ramp.
pub struct ColourBar {
    pub label: String,
    pub colours: fn(f64) -> [u8; 3],
    pub ticks: Vec<(f64, String)>,
}

impl ColourBar {
    /// `colours` from `min` to `max`, ticks at round values.
    pub fn linear(label: &str, colours: fn(f64) -> [u8; 3], min: f64, max: f64) -> ColourBar {
        let ticks = round_ticks(min, max, 6).into_iter().map(|v| ((v - min) / (max - min), number(v))).collect();
        ColourBar { label: label.into(), colours, ticks }
    }

    /// `colours` over `decades` below `max` on a log scale, a tick at each power of ten.
    pub fn logarithmic(label: &str, colours: fn(f64) -> [u8; 3], max: f64, decades: f64) -> ColourBar {
        let mut ticks = vec![];
        if max > 0.0 && max.is_finite() {
            let top = max.log10().floor() as i32;
            for k in (top - decades.ceil() as i32..=top).rev() {
                let t = 1.0 + (10f64.powi(k) / max).log10() / decades;
                if (-1e-9..=1.0 + 1e-9).contains(&t) {
                    ticks.push((t.clamp(0.0, 1.0), power_of_ten(k)));
                }
            }
        }
        ColourBar { label: label.into(), colours, ticks }
    }

    const HEIGHT: f64 = 14.0;
    /// Room it takes: label, ramp, tick labels.
    const BLOCK: f64 = 18.0 + Self::HEIGHT + 22.0;

    fn draw(&self, svg: &mut Svg, x: f64, y: f64, width: f64) {
        svg.text(x, y + 13.0, &self.label, TextStyle::new(13.0));
        let top = y + 18.0;
        let ramp: Vec<u8> = (0..256).flat_map(|i| (self.colours)(i as f64 / 255.0)).collect();
        let png = super::heatmap::encode_rgb_png(&ramp, 256, 1);
        svg.png_image(x, top, width, Self::HEIGHT, &png, false);
        svg.rect(x, top, width, Self::HEIGHT, "none", Some("#555"));
        for (t, text) in &self.ticks {
            let at = x + t * width;
            svg.line((at, top + Self::HEIGHT), (at, top + Self::HEIGHT + 4.0), "#333", 1.0);
            svg.text(at, top + Self::HEIGHT + 17.0, text, TextStyle::new(12.0).middle());
        }
    }
}

/// One row of a grid: its label (first line bold) and a PNG per column (`None` leaves it empty).
pub struct Row {
    pub label: Vec<String>,
    pub panels: Vec<Option<Vec<u8>>>,
}

pub struct Grid {
    pub title: String,
    /// Lines under the title (what the scene is, the light, the units).
    pub notes: Vec<String>,
    pub columns: Vec<String>,
    pub rows: Vec<Row>,
    /// Pixel size of every panel image, and how much it is enlarged on the page.
    pub cell: (usize, usize),
    pub zoom: f64,
    pub colour_bars: Vec<ColourBar>,
}

const MARGIN: f64 = 16.0;
const GAP: f64 = 6.0;
const TITLE: TextStyle = TextStyle::new(18.0).bold();
const NOTE: TextStyle = TextStyle::new(13.0).colour("#444");
const HEADING: TextStyle = TextStyle::new(13.0).bold();

/// Title and notes; returns the y below them.
fn heading(svg: &mut Svg, title: &str, notes: &[String]) -> f64 {
    svg.text(MARGIN, MARGIN + 16.0, title, TITLE);
    let mut y = MARGIN + 22.0;
    for note in notes {
        y += 17.0;
        svg.text(MARGIN, y, note, NOTE);
    }
    y + 12.0
}

pub fn grid(grid: &Grid) -> Result<Drawn, String> {
    let (cell_w, cell_h) = (grid.cell.0 as f64 * grid.zoom, grid.cell.1 as f64 * grid.zoom);
    let label_lines = grid.rows.iter().map(|r| r.label.len()).max().unwrap_or(0) as f64;
    // Room for the longest label line (about 7.4 px per character at 12–13 px).
    let longest_label = grid.rows.iter().flat_map(|r| r.label.iter()).map(|l| l.chars().count()).max();
    let label_width = longest_label.map_or(0.0, |chars| (chars as f64 * 7.4 + 24.0).clamp(60.0, 300.0));
    let row_height = cell_h.max(label_lines * 17.0);
    let columns = grid.columns.len().max(grid.rows.iter().map(|r| r.panels.len()).max().unwrap_or(0));
    let body_width = label_width + columns as f64 * (cell_w + GAP);
    let longest_note = grid.notes.iter().chain([&grid.title]).map(|n| n.chars().count()).max().unwrap_or(0);
    let width = (2.0 * MARGIN + body_width).max(2.0 * MARGIN + longest_note as f64 * 7.6).max(2.0 * MARGIN + 320.0);
    let bars = grid.colour_bars.len() as f64 * (ColourBar::BLOCK + 8.0);
    let head = MARGIN + 22.0 + 17.0 * grid.notes.len() as f64 + 12.0;
    let height = head + 20.0 + grid.rows.len() as f64 * (row_height + GAP) + bars + MARGIN;
    let mut svg = Svg::new(width, height);
    let mut y = heading(&mut svg, &grid.title, &grid.notes) + 14.0;
    let left = MARGIN + label_width;
    for (c, name) in grid.columns.iter().enumerate() {
        svg.text(left + c as f64 * (cell_w + GAP) + cell_w / 2.0, y, name, HEADING.middle());
    }
    y += 6.0;
    for row in &grid.rows {
        for (l, line) in row.label.iter().enumerate() {
            let style = if l == 0 { HEADING } else { TextStyle::new(12.0).colour("#333") };
            svg.text(MARGIN, y + 15.0 + 17.0 * l as f64, line, style);
        }
        for (c, panel) in row.panels.iter().enumerate() {
            if let Some(png) = panel {
                let x = left + c as f64 * (cell_w + GAP);
                svg.png_image(x, y, cell_w, cell_h, png, true);
                svg.rect(x, y, cell_w, cell_h, "none", Some("#999"));
            }
        }
        y += row_height + GAP;
    }
    let bar_width = (body_width - label_width - GAP).clamp(200.0, 420.0);
    for bar in &grid.colour_bars {
        y += 8.0;
        bar.draw(&mut svg, left, y, bar_width);
        y += ColourBar::BLOCK;
    }
    Drawn::of(svg)
}

/// A matrix shown cell by cell, row 0 at the top.
pub struct HeatMap {
    pub title: String,
    pub values: Vec<f64>,
    pub rows: usize,
    pub columns: usize,
    pub scale: Scale,
    /// What the values are, with units (the colour bar's label).
    pub quantity: String,
}

#[derive(Debug, Clone, Copy)]
pub enum Scale {
    /// Viridis over `decades` below `max`; values ≤ 0 are drawn black.
    Log { max: f64, decades: f64 },
    /// Blue through white to red, −limit to +limit.
    Diverging { limit: f64 },
}

impl Scale {
    fn colour(&self, v: f64) -> [u8; 3] {
        match *self {
            Scale::Log { max, decades } if v > 0.0 && v.is_finite() && max > 0.0 => {
                super::heatmap::viridis(1.0 + (v / max).log10() / decades)
            }
            Scale::Log { .. } => [0, 0, 0],
            Scale::Diverging { limit } if v.is_finite() => diverging(0.5 + 0.5 * v / limit.max(f64::MIN_POSITIVE)),
            Scale::Diverging { .. } => [160, 160, 160],
        }
    }

    fn bar(&self, label: &str) -> ColourBar {
        match *self {
            Scale::Log { max, decades } => ColourBar::logarithmic(label, super::heatmap::viridis, max, decades),
            Scale::Diverging { limit } => ColourBar::linear(label, diverging, -limit, limit),
        }
    }
}

/// Heat maps side by side on shared axes (for instance measured, truth and their difference).
pub struct Matrices {
    pub title: String,
    pub notes: Vec<String>,
    pub x_label: String,
    pub y_label: String,
    /// (cell coordinate along the axis, text); a cell's centre is at `index + 0.5`.
    pub x_ticks: Vec<(f64, String)>,
    pub y_ticks: Vec<(f64, String)>,
    pub panels: Vec<HeatMap>,
    /// Pixels per cell on the page.
    pub cell: f64,
}

pub fn matrices(figure: &Matrices) -> Result<Drawn, String> {
    let Some(first) = figure.panels.first() else { return Err("a matrix figure needs a panel".into()) };
    let (panel_w, panel_h) = (first.columns as f64 * figure.cell, first.rows as f64 * figure.cell);
    let axis = 62.0;
    let panel_step = (axis + panel_w + 24.0).max(250.0);
    let head = MARGIN + 22.0 + 17.0 * figure.notes.len() as f64 + 12.0;
    let width =
        (2.0 * MARGIN + panel_step * figure.panels.len() as f64).max(2.0 * MARGIN + 7.6 * figure.title.len() as f64);
    let height = head + 24.0 + panel_h + 44.0 + ColourBar::BLOCK + MARGIN;
    let mut svg = Svg::new(width, height);
    let top = heading(&mut svg, &figure.title, &figure.notes) + 24.0;
    for (p, panel) in figure.panels.iter().enumerate() {
        if panel.values.len() != panel.rows * panel.columns {
            return Err(format!(
                "heat map `{}`: {} values for {} × {}",
                panel.title,
                panel.values.len(),
                panel.rows,
                panel.columns
            ));
        }
        let left = MARGIN + p as f64 * panel_step + axis;
        svg.text(left + panel_w / 2.0, top - 8.0, &panel.title, HEADING.middle());
        let pixels: Vec<u8> = panel.values.iter().flat_map(|&v| panel.scale.colour(v)).collect();
        let png = super::heatmap::encode_rgb_png(&pixels, panel.columns, panel.rows);
        svg.png_image(left, top, panel_w, panel_h, &png, true);
        svg.rect(left, top, panel_w, panel_h, "none", Some("#555"));
        axes(&mut svg, figure, (left, top), (panel_w, panel_h));
        panel.scale.bar(&panel.quantity).draw(&mut svg, left, top + panel_h + 44.0, panel_w.max(180.0));
    }
    Drawn::of(svg)
}

fn axes(svg: &mut Svg, figure: &Matrices, (left, top): (f64, f64), (w, h): (f64, f64)) {
    let tick = TextStyle::new(11.0);
    for (at, text) in &figure.x_ticks {
        let x = left + at * figure.cell;
        svg.line((x, top + h), (x, top + h + 4.0), "#333", 1.0);
        svg.text(x, top + h + 16.0, text, tick.middle());
    }
    for (at, text) in &figure.y_ticks {
        let y = top + at * figure.cell;
        svg.line((left - 4.0, y), (left, y), "#333", 1.0);
        svg.text(left - 6.0, y + 4.0, text, tick.end());
    }
    svg.text(left + w / 2.0, top + h + 33.0, &figure.x_label, TextStyle::new(13.0).middle());
    svg.text(left - 46.0, top + h / 2.0, &figure.y_label, TextStyle::new(13.0).middle().vertical());
}

/// Images on one shared log scale in grey (`decades` below the largest value of all; ≤ 0 and
/// non-finite black), as PNGs, with the colour bar that reads them.
pub fn log_tiles(
    images: &[&[f32]],
    width: usize,
    height: usize,
    decades: f64,
    quantity: &str,
) -> (Vec<Vec<u8>>, ColourBar) {
    let max = images.iter().flat_map(|i| i.iter()).filter(|v| v.is_finite()).fold(0.0f32, |m, &v| m.max(v)) as f64;
    // Each tile's PNG on its own thread (a capture's preview encodes 145 of them).
    let tiles = images
        .par_iter()
        .map(|image| {
            let pixels: Vec<u8> = image
                .iter()
                .flat_map(|&v| {
                    let v = v as f64;
                    let level =
                        if v > 0.0 && v.is_finite() && max > 0.0 { 1.0 + (v / max).log10() / decades } else { 0.0 };
                    grey(level)
                })
                .collect();
            super::heatmap::encode_rgb_png(&pixels, width, height)
        })
        .collect();
    (tiles, ColourBar::logarithmic(quantity, grey, max, decades))
}

pub fn grey(t: f64) -> [u8; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.0 };
    [(t * 255.0).round() as u8; 3]
}

/// Blue (0) through white (0.5) to red (1).
pub fn diverging(t: f64) -> [u8; 3] {
    let t = if t.is_finite() { t.clamp(0.0, 1.0) } else { 0.5 };
    let (blue, white, red) = ([33.0, 102.0, 172.0], [247.0, 247.0, 247.0], [178.0, 24.0, 43.0]);
    let (a, b, f) = if t < 0.5 { (blue, white, t * 2.0) } else { (white, red, t * 2.0 - 1.0) };
    std::array::from_fn(|c| (a[c] + (b[c] - a[c]) * f).round() as u8)
}

/// About `count` round values (1, 2 or 5 × 10^k apart) from `min` to `max`, both ends included
/// when they are round.
pub fn round_ticks(min: f64, max: f64, count: usize) -> Vec<f64> {
    if !(max > min) || !min.is_finite() || !max.is_finite() {
        return vec![min];
    }
    let raw = (max - min) / count.max(2) as f64;
    let magnitude = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0].into_iter().map(|m| m * magnitude).find(|s| *s >= raw).unwrap_or(10.0 * magnitude);
    let first = (min / step - 1e-9).ceil() as i64;
    let last = (max / step + 1e-9).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// A tick value in few characters: 0.5, 10, 2.5e-4.
pub fn number(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    if v.abs() >= 1e4 || v.abs() < 1e-2 {
        return format!("{v:.1e}");
    }
    let text = format!("{v:.3}");
    text.trim_end_matches('0').trim_end_matches('.').to_string()
}

fn power_of_ten(k: i32) -> String {
    match k {
        -2..=0 => format!("{}", 10f64.powi(k)),
        1..=4 => format!("{}", 10i64.pow(k as u32)),
        _ => format!("1e{k}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_ticks_are_round_and_cover_the_range() {
        assert_eq!(round_ticks(0.0, 10.0, 5), [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
        let ticks = round_ticks(-0.3, 0.3, 6);
        assert_eq!(ticks.len(), 7);
        assert!((ticks[0] + 0.3).abs() < 1e-12 && (ticks[6] - 0.3).abs() < 1e-12);
        assert_eq!(round_ticks(f64::NAN, 1.0, 5).len(), 1);
        assert_eq!(number(0.25), "0.25");
        assert_eq!(number(2.5e-4), "2.5e-4");
    }

    #[test]
    fn a_log_bar_ticks_each_power_of_ten_it_spans() {
        let bar = ColourBar::logarithmic("rate", super::super::heatmap::viridis, 300.0, 3.0);
        let names: Vec<&str> = bar.ticks.iter().map(|t| t.1.as_str()).collect();
        assert_eq!(names, ["100", "10", "1"]);
        assert!((bar.ticks[0].0 - (1.0 - 300f64.log10().fract() / 3.0)).abs() < 1e-12);
    }

    #[test]
    fn a_grid_names_its_rows_columns_and_ticks() {
        let png = super::super::heatmap::encode_rgb_png(&[10; 12], 2, 2);
        let drawn = grid(&Grid {
            title: "Scene".into(),
            notes: vec!["light: daylight".into()],
            columns: vec!["picture".into(), "ΔE2000".into()],
            rows: vec![Row {
                label: vec!["spectral".into(), "ΔE mean 0.50".into()],
                panels: vec![Some(png.clone()), None],
            }],
            cell: (2, 2),
            zoom: 20.0,
            colour_bars: vec![ColourBar::linear("ΔE2000", super::super::heatmap::viridis, 0.0, 10.0)],
        })
        .unwrap();
        for word in ["Scene", "light: daylight", "picture", "ΔE2000", "spectral", "ΔE mean 0.50", ">0<", ">10<"] {
            assert!(drawn.svg.contains(word), "`{word}` missing");
        }
        assert_eq!(&drawn.png[..4], b"\x89PNG");
    }
}
