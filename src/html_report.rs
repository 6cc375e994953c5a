//! `pipeline report`: an HTML page of a sweep's (or one run's) records, with SVG plots and the
//! same numbers as tables. What to plot is declared in the sweep file (`[[plot]]`), so the engine
//! knows no metric by name.
//!
//! ```toml
//! [[plot]]
//! title = "Residual energy against components"
//! x_label = "components"
//! y_label = "residual energy"
//! log_y = true
//! pareto = "lower"        # mark the Pareto front: x lower and y lower (or "higher") is better
//! facet = "material"      # optional: one plot per value of this axis
//! [[plot.layer]]
//! series = "components"
//! x = "components"        # an axis, STAGE.METRIC (also STAGE.wall_seconds / cpu_seconds),
//! y = "basis.residual_energy"   # or wall_seconds / cpu_seconds of the whole point
//! group = ["saturated"]   # one line per combination of these axes
//! each = []               # optional: "{}" in x and y replaced by each entry, one point each
//! label = ""              # prefix of the line labels
//! ```

use crate::plots::{self, Axes, Line};
use crate::records::PointRecord;
use serde::Deserialize;
use std::fmt::Write as _;
use std::path::Path;

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlotSpec {
    pub title: String,
    #[serde(default)]
    pub caption: String,
    pub x_label: String,
    pub y_label: String,
    #[serde(default)]
    pub log_x: bool,
    #[serde(default)]
    pub log_y: bool,
    pub pareto: Option<Better>,
    pub facet: Option<String>,
    /// Join each line's points (sorted by x); `false` draws markers only.
    #[serde(default = "yes")]
    pub lines: bool,
    pub layer: Vec<LayerSpec>,
}

#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Better {
    Lower,
    Higher,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayerSpec {
    pub series: String,
    pub x: String,
    pub y: String,
    #[serde(default)]
    pub group: Vec<String>,
    #[serde(default)]
    pub each: Vec<String>,
    #[serde(default)]
    pub label: String,
    /// Only the points whose axes have these values, e.g. `{ method = "greedy_cond" }`.
    #[serde(default)]
    pub filter: std::collections::BTreeMap<String, String>,
}

fn yes() -> bool {
    true
}

/// What the page says about the run above its plots.
pub struct Summary {
    pub title: String,
    pub description: String,
    pub points: usize,
    pub distinct_stage_runs: usize,
    pub naive_stage_runs: usize,
    pub ran: usize,
    pub cached: usize,
    pub failed: usize,
    pub seconds: f64,
}

struct PlottedPoint {
    line: String,
    /// Which point: the settings not shown by the line, or the `each` entry.
    tag: String,
    /// The Pareto group: the line's `group` values.
    group: String,
    x: f64,
    y: f64,
    pareto: bool,
}

struct Figure {
    title: String,
    caption: String,
    x_label: String,
    y_label: String,
    file: String,
    points: Vec<PlottedPoint>,
    missing: usize,
}

/// Writes `index.html`, one SVG per plot, `records.json` and `records.csv` into `out`, and
/// returns the page's path.
pub fn write(
    out: &Path,
    summary: &Summary,
    specs: &[PlotSpec],
    records: &[PointRecord],
) -> Result<std::path::PathBuf, String> {
    std::fs::create_dir_all(out).map_err(|e| format!("cannot create {}: {e}", out.display()))?;
    let save = |name: &str, bytes: &[u8]| {
        std::fs::write(out.join(name), bytes).map_err(|e| format!("cannot write {}: {e}", out.join(name).display()))
    };
    let mut figures = vec![];
    for spec in specs {
        for facet in facets(spec, records) {
            let mut figure = figure(spec, facet.as_deref(), records, figures.len());
            let title = figure.title.clone();
            let svg = draw(spec, &title, &mut figure)?;
            save(&figure.file, svg.as_bytes())?;
            figures.push(figure);
        }
    }
    let times =
        plots::bar_plot("Wall time per stage kind (all points, as run)", "wall time (s)", &kind_times(records))?;
    save("stage-times.svg", times.as_bytes())?;
    let json = serde_json::to_string_pretty(records).map_err(|e| e.to_string())?;
    save("records.json", json.as_bytes())?;
    save("records.csv", crate::records::to_csv(records).as_bytes())?;
    let page = out.join("index.html");
    save("index.html", html(summary, &figures, records).as_bytes())?;
    Ok(page)
}

fn facets(spec: &PlotSpec, records: &[PointRecord]) -> Vec<Option<String>> {
    let Some(axis) = &spec.facet else { return vec![None] };
    let mut values: Vec<Option<String>> = vec![];
    for record in records {
        let series_used = spec.layer.iter().any(|l| l.series == record.series);
        if let Some(v) = record.setting(axis).filter(|_| series_used) {
            if !values.iter().any(|x| x.as_deref() == Some(v)) {
                values.push(Some(v.to_string()));
            }
        }
    }
    values
}

fn figure(spec: &PlotSpec, facet: Option<&str>, records: &[PointRecord], index: usize) -> Figure {
    let title = match facet {
        Some(value) => format!("{} — {value}", spec.title),
        None => spec.title.clone(),
    };
    let mut points = vec![];
    let mut missing = 0;
    for layer in &spec.layer {
        let chosen = records
            .iter()
            .filter(|r| r.series == layer.series)
            .filter(|r| match (facet, &spec.facet) {
                (Some(value), Some(axis)) => r.setting(axis) == Some(value),
                _ => true,
            })
            .filter(|r| layer.filter.iter().all(|(axis, value)| r.setting(axis) == Some(value.as_str())));
        let entries: Vec<Option<&str>> =
            if layer.each.is_empty() { vec![None] } else { layer.each.iter().map(|e| Some(e.as_str())).collect() };
        for record in chosen {
            let group: Vec<String> = layer.group.iter().map(|g| group_label(g, record.setting(g))).collect();
            let mut hidden = layer.group.clone();
            hidden.extend(spec.facet.iter().cloned());
            for entry in &entries {
                let substitute = |name: &str| entry.map_or(name.to_string(), |e| name.replace("{}", e));
                let (x, y) = (record.value(&substitute(&layer.x)), record.value(&substitute(&layer.y)));
                let usable = |v: Option<f64>, log: bool| v.filter(|v| v.is_finite() && (!log || *v > 0.0));
                let (Some(x), Some(y)) = (usable(x, spec.log_x), usable(y, spec.log_y)) else {
                    missing += 1;
                    continue;
                };
                let line: Vec<&str> = [layer.label.as_str()]
                    .into_iter()
                    .chain(group.iter().map(String::as_str))
                    .filter(|s| !s.is_empty())
                    .collect();
                // A line with no label or group is named by its series: a legend has no empty entry.
                let line = if line.is_empty() { layer.series.clone() } else { line.join(" ") };
                points.push(PlottedPoint {
                    line,
                    tag: entry.map_or_else(|| record.describe(&hidden), str::to_string),
                    group: group.join(" "),
                    x,
                    y,
                    pareto: false,
                });
            }
        }
    }
    if let Some(better) = spec.pareto {
        mark_pareto(&mut points, better);
    }
    Figure {
        title,
        caption: spec.caption.clone(),
        x_label: spec.x_label.clone(),
        y_label: spec.y_label.clone(),
        file: format!("plot-{:02}.svg", index + 1),
        points,
        missing,
    }
}

/// A value that names itself ("dull_red") stands alone; a number or flag gets its axis name.
fn group_label(axis: &str, value: Option<&str>) -> String {
    match value {
        None => "?".into(),
        Some(v) if v.parse::<f64>().is_ok() || v == "true" || v == "false" => format!("{axis}={v}"),
        Some(v) => v.into(),
    }
}

/// A point is on the front if no point of its group is at most as costly (x) and at least as good
/// (y), and strictly better in one of them.
fn mark_pareto(points: &mut [PlottedPoint], better: Better) {
    let good = |a: f64, b: f64| match better {
        Better::Lower => a <= b,
        Better::Higher => a >= b,
    };
    let flags: Vec<bool> = points
        .iter()
        .map(|p| {
            !points.iter().any(|q| q.group == p.group && q.x <= p.x && good(q.y, p.y) && (q.x < p.x || q.y != p.y))
        })
        .collect();
    for (p, flag) in points.iter_mut().zip(flags) {
        p.pareto = flag;
    }
}

fn draw(spec: &PlotSpec, title: &str, figure: &mut Figure) -> Result<String, String> {
    let named = spec.layer.iter().any(|l| !l.each.is_empty());
    let mut lines: Vec<Line> = vec![];
    for p in &figure.points {
        let name = if named { p.tag.clone() } else { String::new() };
        match lines.iter_mut().find(|l| l.label == p.line) {
            Some(line) => line.points.push((p.x, p.y, name)),
            // A Pareto plot shows points and their front; a line through them in x order would
            // zig-zag across the trade-off.
            None => lines.push(Line {
                label: p.line.clone(),
                points: vec![(p.x, p.y, name)],
                joined: spec.lines && spec.pareto.is_none(),
            }),
        }
    }
    for line in &mut lines {
        line.points.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    let mut fronts: Vec<(String, Vec<(f64, f64)>)> = vec![];
    for p in figure.points.iter().filter(|p| p.pareto) {
        match fronts.iter_mut().find(|(g, _)| *g == p.group) {
            Some((_, front)) => front.push((p.x, p.y)),
            None => fronts.push((p.group.clone(), vec![(p.x, p.y)])),
        }
    }
    let mut fronts: Vec<Vec<(f64, f64)>> = fronts.into_iter().map(|(_, f)| f).collect();
    for front in &mut fronts {
        front.sort_by(|a, b| a.0.total_cmp(&b.0));
    }
    let axes = Axes { title, x_label: &spec.x_label, y_label: &spec.y_label, log_x: spec.log_x, log_y: spec.log_y };
    plots::line_plot(&axes, &lines, &fronts).map_err(|e| format!("plot `{title}`: {e}"))
}

fn kind_times(records: &[PointRecord]) -> Vec<(String, f64)> {
    let mut seen: std::collections::BTreeSet<&str> = Default::default();
    let mut totals: Vec<(String, f64)> = vec![];
    for stage in records.iter().flat_map(|r| &r.stages) {
        // A stage shared by several points ran once.
        if stage.key.as_deref().is_some_and(|key| !seen.insert(key)) {
            continue;
        }
        match totals.iter_mut().find(|(k, _)| *k == stage.kind) {
            Some(total) => total.1 += stage.wall_seconds.unwrap_or(0.0),
            None => totals.push((stage.kind.clone(), stage.wall_seconds.unwrap_or(0.0))),
        }
    }
    totals
}

fn html(summary: &Summary, figures: &[Figure], records: &[PointRecord]) -> String {
    let mut page = String::new();
    let _ = write!(
        page,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n<title>{title}</title>\n<style>{STYLE}</style></head><body>\n<h1>{title}</h1>\n<p>{description}</p>\n<p>{points} points; {distinct} distinct stage runs for {naive} stage instances (shared prefixes run once); in this run {ran} ran, {cached} were cached, {failed} failed ({seconds:.1} s). Records: <a href=\"records.json\">records.json</a>, <a href=\"records.csv\">records.csv</a>.</p>\n",
        title = escape(&summary.title),
        description = escape(&summary.description),
        points = summary.points,
        distinct = summary.distinct_stage_runs,
        naive = summary.naive_stage_runs,
        ran = summary.ran,
        cached = summary.cached,
        failed = summary.failed,
        seconds = summary.seconds,
    );
    page.push_str("<nav><ol>");
    for (i, f) in figures.iter().enumerate() {
        let _ = write!(page, "<li><a href=\"#figure-{}\">{}</a></li>", i + 1, escape(&f.title));
    }
    page.push_str("<li><a href=\"#stage-times\">Stage times</a></li></ol></nav>\n");
    for (i, f) in figures.iter().enumerate() {
        figure_html(&mut page, i + 1, f);
    }
    page.push_str("<section id=\"stage-times\"><h2>Stage times</h2><img src=\"stage-times.svg\" alt=\"wall time per stage kind\">\n");
    stage_table(&mut page, records);
    page.push_str("</section>\n");
    page.push_str(IMAGE_CHECK);
    page.push_str("</body></html>\n");
    page
}

fn figure_html(page: &mut String, index: usize, f: &Figure) {
    let _ = write!(
        page,
        "<section id=\"figure-{index}\"><h2>{index}. {title}</h2>\n<img src=\"{file}\" alt=\"{title}\">\n<p class=\"caption\">{caption}</p>\n",
        title = escape(&f.title),
        file = f.file,
        caption = escape(&f.caption),
    );
    if !pivot_table(page, f) {
        long_table(page, f);
    }
    if f.missing > 0 {
        let _ = writeln!(
            page,
            "<p class=\"note\">{} points have no value here (failed, not run, or not finite).</p>",
            f.missing
        );
    }
    page.push_str("</section>\n");
}

/// x down, one column per line, when every line has one point at each x and no front is marked.
fn pivot_table(page: &mut String, f: &Figure) -> bool {
    let mut lines: Vec<&str> = vec![];
    let mut xs: Vec<f64> = vec![];
    for p in &f.points {
        if !lines.contains(&p.line.as_str()) {
            lines.push(&p.line);
        }
        if !xs.contains(&p.x) {
            xs.push(p.x);
        }
    }
    xs.sort_by(f64::total_cmp);
    let at =
        |line: &str, x: f64| f.points.iter().filter(|p| p.line == line && p.x == x).map(|p| p.y).collect::<Vec<_>>();
    let complete = lines.iter().all(|l| xs.iter().all(|&x| at(l, x).len() == 1));
    if !complete || f.points.iter().any(|p| p.pareto) || f.points.is_empty() {
        return false;
    }
    let _ = write!(page, "<table><caption>{}</caption><tr><th>{}</th>", escape(&f.y_label), escape(&f.x_label));
    for line in &lines {
        let _ = write!(page, "<th>{}</th>", escape(line));
    }
    page.push_str("</tr>\n");
    for &x in &xs {
        let _ = write!(page, "<tr><td>{}</td>", number(x));
        for line in &lines {
            let _ = write!(page, "<td>{}</td>", number(at(line, x)[0]));
        }
        page.push_str("</tr>\n");
    }
    page.push_str("</table>\n");
    true
}

fn long_table(page: &mut String, f: &Figure) {
    let pareto = f.points.iter().any(|p| p.pareto);
    let _ = write!(
        page,
        "<table><tr><th>line</th><th>point</th><th>{}</th><th>{}</th>",
        escape(&f.x_label),
        escape(&f.y_label)
    );
    if pareto {
        page.push_str("<th>Pareto</th>");
    }
    page.push_str("</tr>\n");
    for p in &f.points {
        let _ = write!(
            page,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td>",
            escape(&p.line),
            escape(&p.tag),
            number(p.x),
            number(p.y)
        );
        if pareto {
            page.push_str(if p.pareto { "<td>✓</td>" } else { "<td></td>" });
        }
        page.push_str("</tr>\n");
    }
    page.push_str("</table>\n");
}

fn stage_table(page: &mut String, records: &[PointRecord]) {
    page.push_str(
        "<table><tr><th>series</th><th>point</th><th>stage</th><th>status</th><th>wall s</th><th>CPU s</th></tr>\n",
    );
    for r in records {
        for s in &r.stages {
            let _ = writeln!(
                page,
                "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                escape(&r.series),
                escape(&r.describe(&[])),
                escape(&s.stage),
                s.status,
                s.wall_seconds.map_or(String::new(), number),
                s.cpu_seconds.map_or(String::new(), number)
            );
        }
    }
    page.push_str("</table>\n");
}

pub(crate) fn number(v: f64) -> String {
    if v != 0.0 && (v.abs() >= 1e5 || v.abs() < 1e-3) {
        format!("{v:.4e}")
    } else {
        format!("{}", (v * 1e4).round() / 1e4)
    }
}

pub(crate) fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

pub(crate) const STYLE: &str = "body{font-family:system-ui,sans-serif;max-width:70em;margin:2em auto;padding:0 1em;color:#222}\
img{max-width:100%;border:1px solid #ddd}table{border-collapse:collapse;font-size:90%;margin:.5em 0 2em}\
td,th{border:1px solid #ccc;padding:.2em .5em;text-align:right}td:first-child,td:nth-child(2){text-align:left}\
.caption{color:#444;max-width:50em}caption{text-align:left;font-weight:bold;padding:.2em 0}.note{color:#a40}#image-check{color:#666;font-size:85%}\
figure{margin:1em 0}figcaption{color:#555;font-size:90%}section.stage{border-top:1px solid #ddd;margin-top:1.5em}h2 small{font-weight:normal;color:#555}";

/// Says at the foot of the page whether every plot loaded (the headless-browser test reads it).
pub(crate) const IMAGE_CHECK: &str = "<p id=\"image-check\">checking plots…</p>\n<script>\nwindow.addEventListener('load', () => {\n  const images = Array.from(document.images);\n  const broken = images.filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.getAttribute('src'));\n  document.getElementById('image-check').textContent = broken.length === 0\n    ? `all ${images.length} plots loaded` : `plots that did not load: ${broken.join(', ')}`;\n});\n</script>\n";

#[cfg(test)]
mod tests {
    use super::*;

    fn point(group: &str, x: f64, y: f64) -> PlottedPoint {
        PlottedPoint { line: group.into(), tag: String::new(), group: group.into(), x, y, pareto: false }
    }

    #[test]
    fn the_pareto_front_keeps_the_points_no_other_beats_in_both() {
        let mut points = vec![point("a", 1.0, 5.0), point("a", 2.0, 3.0), point("a", 3.0, 4.0), point("a", 4.0, 1.0)];
        mark_pareto(&mut points, Better::Lower);
        let front: Vec<bool> = points.iter().map(|p| p.pareto).collect();
        assert_eq!(front, [true, true, false, true]);
        mark_pareto(&mut points, Better::Higher);
        let front: Vec<bool> = points.iter().map(|p| p.pareto).collect();
        assert_eq!(front, [true, false, false, false]);
    }

    #[test]
    fn pareto_fronts_are_per_group_and_ties_do_not_dominate() {
        let mut points = vec![point("a", 1.0, 1.0), point("b", 2.0, 2.0), point("b", 2.0, 2.0), point("b", 3.0, 2.0)];
        mark_pareto(&mut points, Better::Lower);
        let front: Vec<bool> = points.iter().map(|p| p.pareto).collect();
        assert_eq!(front, [true, true, true, false]);
    }
}
