//! `pipeline report PIPELINE.toml`: one static directory showing what one pipeline did and how
//! well — its DAG as a picture, each stage's status, time and metrics, and the pictures among
//! its outputs (previews, renders, comparison figures), copied beside the page so that it opens
//! from disk.
//!
//! The DAG is laid out by Graphviz (`dot -Tsvg`) when `dot` is on PATH, otherwise by the layered
//! layout below (top to bottom, the order of the layers by one barycentre pass); `dag.dot` is
//! written either way.

use crate::executor::{Dag, NodeResult, Status};
use crate::html_report::{escape, number, IMAGE_CHECK, STYLE};
use crate::records::StageRecord;
use pipeline_cache::Store;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// What the page says above the DAG.
pub struct Summary {
    pub title: String,
    pub description: String,
    pub ran: usize,
    pub cached: usize,
    pub failed: usize,
    pub skipped: usize,
    pub seconds: f64,
}

/// A picture an output holds, copied to `file` (relative to the page).
struct Picture {
    port: String,
    name: String,
    file: String,
    /// The PNG drawn from the same figure, when `file` is its SVG.
    png: Option<String>,
    /// Its size, when it is over [`LARGEST_PICTURE`] and left out (the page says so).
    left_out: Option<u64>,
}

/// Pictures larger than this are left out of the report (it stays small enough to mail).
const LARGEST_PICTURE: u64 = 32 << 20;

/// Writes `index.html`, `dag.svg`, `dag.dot`, `stage-times.svg`, the stages' pictures under
/// `stages/` and `records.json` into `out`; returns the page's path.
pub fn write(
    out: &Path,
    summary: &Summary,
    dag: &Dag,
    results: &[NodeResult],
    stages: &[StageRecord],
    store: &Store,
) -> Result<PathBuf, String> {
    let save = |name: &str, bytes: &[u8]| save(out, name, bytes);
    std::fs::create_dir_all(out).map_err(|e| format!("cannot create {}: {e}", out.display()))?;
    let dot = dot_text(dag, results);
    save("dag.dot", dot.as_bytes())?;
    let (dag_svg, layout) = match graphviz(&dot) {
        Some(svg) => (svg, "laid out by Graphviz dot"),
        None => (layered_svg(dag, results), "laid out by the project: Graphviz dot is not installed"),
    };
    save("dag.svg", dag_svg.as_bytes())?;
    // Stages in dependency order from here on; `stages[n]` is node n's record.
    let ordered: Vec<&StageRecord> = dag.order.iter().map(|&n| &stages[n]).collect();
    let bars: Vec<(String, f64)> =
        ordered.iter().map(|s| (format!("{} ({})", s.stage, s.kind), s.wall_seconds.unwrap_or(0.0))).collect();
    let times =
        crate::plots::bar_plot("Wall time per stage (as run, cached stages: their run)", "wall time (s)", &bars)?;
    save("stage-times.svg", times.as_bytes())?;
    let mut pictures = vec![];
    for &n in &dag.order {
        pictures.push(copy_pictures(out, &dag.nodes[n].label, &results[n], store)?);
    }
    let json = serde_json::to_string_pretty(&ordered).map_err(|e| e.to_string())?;
    save("records.json", json.as_bytes())?;
    let page = html(summary, layout, &ordered, &pictures);
    save("index.html", page.as_bytes())?;
    Ok(out.join("index.html"))
}

/// The top-level `.png` and `.svg` files of a stage's outputs (not the raw frames under
/// `frames/`), an SVG shown in place of its PNG twin.
fn copy_pictures(out: &Path, stage: &str, result: &NodeResult, store: &Store) -> Result<Vec<Picture>, String> {
    let mut pictures = vec![];
    for (port, reference) in &result.outputs {
        let tree = store.get_tree(reference).map_err(|e| format!("stage `{stage}` output `{port}`: {e}"))?;
        let is_picture = |name: &str| !name.contains('/') && (name.ends_with(".png") || name.ends_with(".svg"));
        for (name, file) in tree.files.iter().filter(|(name, _)| is_picture(name)) {
            let stem = name.trim_end_matches(".png").trim_end_matches(".svg");
            if name.ends_with(".png") && tree.files.contains_key(&format!("{stem}.svg")) {
                continue;
            }
            let relative = format!("stages/{stage}/{port}/{name}");
            if file.bytes > LARGEST_PICTURE {
                let (port, name) = (port.clone(), name.clone());
                pictures.push(Picture { port, name, file: String::new(), png: None, left_out: Some(file.bytes) });
                continue;
            }
            let copy = |relative: &str, file: &pipeline_cache::ObjectRef| {
                let bytes = store.get_blob(file).map_err(|e| format!("stage `{stage}` picture {relative}: {e}"))?;
                save(out, relative, &bytes)
            };
            copy(&relative, file)?;
            let twin = format!("{stem}.png");
            let png = match tree.files.get(&twin) {
                Some(png_file) if name.ends_with(".svg") => {
                    let twin_path = format!("stages/{stage}/{port}/{twin}");
                    copy(&twin_path, png_file)?;
                    Some(twin_path)
                }
                _ => None,
            };
            pictures.push(Picture { port: port.clone(), name: name.clone(), file: relative, png, left_out: None });
        }
    }
    Ok(pictures)
}

/// Writes `bytes` to `relative` under `out`, making its directories.
fn save(out: &Path, relative: &str, bytes: &[u8]) -> Result<(), String> {
    let path = out.join(relative);
    std::fs::create_dir_all(path.parent().unwrap_or(out))
        .and_then(|_| std::fs::write(&path, bytes))
        .map_err(|e| format!("cannot write {}: {e}", path.display()))
}

fn status_colour(status: Status) -> &'static str {
    match status {
        Status::Ran => "#b9e3a8",
        Status::Cached => "#cfe2f3",
        Status::Failed => "#f4b6b6",
        Status::Skipped => "#e6e6e6",
    }
}

fn dot_text(dag: &Dag, results: &[NodeResult]) -> String {
    let quote = |s: &str| s.replace('\\', "\\\\").replace('"', "\\\"");
    let mut dot = String::from(
        "digraph pipeline {\n  rankdir=TB;\n  node [shape=box, style=\"rounded,filled\", fontname=\"DejaVu Sans\"];\n",
    );
    for &n in &dag.order {
        let node = &dag.nodes[n];
        let _ = writeln!(
            dot,
            "  \"{}\" [label=\"{}\\n{}\\n{}\", fillcolor=\"{}\"];",
            quote(&node.label),
            quote(&node.label),
            quote(node.stage().kind.kind()),
            results[n].status.as_str(),
            status_colour(results[n].status)
        );
    }
    for &n in &dag.order {
        for (port, from, from_port) in &dag.nodes[n].deps {
            let label = if port == from_port { port.clone() } else { format!("{from_port} → {port}") };
            let _ = writeln!(
                dot,
                "  \"{}\" -> \"{}\" [label=\"{}\", fontsize=10];",
                quote(&dag.nodes[*from].label),
                quote(&dag.nodes[n].label),
                quote(&label)
            );
        }
    }
    dot.push_str("}\n");
    dot
}

/// `dot -Tsvg`, if Graphviz is installed and lays the graph out.
fn graphviz(dot: &str) -> Option<String> {
    use std::io::Write;
    let mut child = std::process::Command::new("dot")
        .arg("-Tsvg")
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::null())
        .spawn()
        .ok()?;
    child.stdin.take()?.write_all(dot.as_bytes()).ok()?;
    let output = child.wait_with_output().ok()?;
    let svg = String::from_utf8(output.stdout).ok()?;
    (output.status.success() && svg.contains("<svg")).then_some(svg)
}

const BOX: (f64, f64) = (178.0, 54.0);
/// Distance between box corners: across a layer, and from one layer to the next.
const STEP: (f64, f64) = (198.0, 86.0);

/// Top to bottom by longest path from a source; within a layer, ordered by the mean position of
/// the inputs (one barycentre pass, enough for pipelines of tens of stages). Returns
/// (layer, position in it) per node.
fn layered_positions(dag: &Dag) -> Vec<(usize, f64)> {
    let mut layer = vec![0usize; dag.nodes.len()];
    for &n in &dag.order {
        layer[n] = dag.nodes[n].deps.iter().map(|(_, d, _)| layer[*d] + 1).max().unwrap_or(0);
    }
    let layers = layer.iter().max().map_or(0, |m| m + 1);
    let mut position = vec![0.0f64; dag.nodes.len()];
    for l in 0..layers {
        let mut members: Vec<(f64, usize)> = dag
            .order
            .iter()
            .filter(|&&n| layer[n] == l)
            .enumerate()
            .map(|(i, &n)| {
                let inputs: Vec<f64> = dag.nodes[n].deps.iter().map(|(_, d, _)| position[*d]).collect();
                let wish = if inputs.is_empty() { i as f64 } else { inputs.iter().sum::<f64>() / inputs.len() as f64 };
                (wish, n)
            })
            .collect();
        members.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        for (i, (_, n)) in members.into_iter().enumerate() {
            position[n] = i as f64;
        }
    }
    layer.into_iter().zip(position).collect()
}

fn layered_svg(dag: &Dag, results: &[NodeResult]) -> String {
    let at = layered_positions(dag);
    let layers = at.iter().map(|p| p.0).max().map_or(1, |m| m + 1);
    let across = at.iter().map(|p| p.1 as usize).max().map_or(1, |m| m + 1);
    let (width, height) = (24.0 + across as f64 * STEP.0, 24.0 + layers as f64 * STEP.1);
    let corner = |n: usize| (12.0 + at[n].1 * STEP.0, 12.0 + at[n].0 as f64 * STEP.1);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{width}\" height=\"{height}\" viewBox=\"0 0 {width} {height}\" font-family=\"DejaVu Sans, sans-serif\">\n<rect width=\"100%\" height=\"100%\" fill=\"#fff\"/>\n"
    );
    for (n, node) in dag.nodes.iter().enumerate() {
        for (port, from, _) in &node.deps {
            let (fx, fy) = corner(*from);
            let (tx, ty) = corner(n);
            let (x1, y1, x2, y2) = (fx + BOX.0 / 2.0, fy + BOX.1, tx + BOX.0 / 2.0, ty);
            let mid = (y1 + y2) / 2.0;
            let _ = writeln!(
                svg,
                "<path d=\"M{x1:.1},{y1:.1} C{x1:.1},{mid:.1} {x2:.1},{mid:.1} {x2:.1},{y2:.1}\" stroke=\"#777\" fill=\"none\" stroke-width=\"1.2\"><title>{}</title></path>",
                escape(port)
            );
            let _ = writeln!(svg, "<circle cx=\"{x2:.1}\" cy=\"{y2:.1}\" r=\"3\" fill=\"#777\"/>");
        }
    }
    for &n in &dag.order {
        let (x, y) = corner(n);
        let node = &dag.nodes[n];
        let status = results[n].status;
        let seconds =
            results[n].record.as_ref().map_or(String::new(), |r| format!(", {:.2} s", r.provenance.wall_seconds));
        let _ = writeln!(
            svg,
            "<g><rect x=\"{x:.1}\" y=\"{y:.1}\" width=\"{}\" height=\"{}\" rx=\"8\" fill=\"{}\" stroke=\"#555\"/>\
             <text x=\"{:.1}\" y=\"{:.1}\" font-size=\"14\" font-weight=\"bold\" text-anchor=\"middle\">{}</text>\
             <text x=\"{:.1}\" y=\"{:.1}\" font-size=\"12\" text-anchor=\"middle\" fill=\"#333\">{} · {}{}</text></g>",
            BOX.0,
            BOX.1,
            status_colour(status),
            x + BOX.0 / 2.0,
            y + 22.0,
            escape(&node.label),
            x + BOX.0 / 2.0,
            y + 41.0,
            escape(node.stage().kind.kind()),
            status.as_str(),
            seconds
        );
    }
    svg.push_str("</svg>\n");
    svg
}

fn html(summary: &Summary, layout: &str, stages: &[&StageRecord], pictures: &[Vec<Picture>]) -> String {
    let mut page = String::new();
    let _ = write!(
        page,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\n<title>{title}</title>\n<style>{STYLE}</style></head><body>\n<h1>{title}</h1>\n<p>{description}</p>\n<p>{count} stages: {ran} ran, {cached} cached, {failed} failed, {skipped} skipped ({seconds:.1} s). Records: <a href=\"records.json\">records.json</a>, <a href=\"dag.dot\">dag.dot</a>.</p>\n",
        title = escape(&summary.title),
        description = escape(&summary.description),
        count = stages.len(),
        ran = summary.ran,
        cached = summary.cached,
        failed = summary.failed,
        skipped = summary.skipped,
        seconds = summary.seconds,
    );
    let _ = writeln!(
        page,
        "<section id=\"dag\"><h2>Pipeline</h2><img src=\"dag.svg\" alt=\"the pipeline's stages and their inputs\"><p class=\"caption\">Stages and the artifacts between them ({layout}); colour: green ran, blue cached, red failed, grey skipped.</p></section>"
    );
    page.push_str("<section id=\"stages\"><h2>Stages</h2><table><tr><th>stage</th><th>kind</th><th>status</th><th>wall s</th><th>CPU s</th><th>metrics</th><th>pictures</th></tr>\n");
    for (s, found) in stages.iter().zip(pictures) {
        let _ = writeln!(
            page,
            "<tr><td><a href=\"#stage-{id}\">{name}</a></td><td>{kind}</td><td>{status}</td><td>{wall}</td><td>{cpu}</td><td>{metrics}</td><td>{pictures}</td></tr>",
            id = anchor(&s.stage),
            name = escape(&s.stage),
            kind = escape(&s.kind),
            status = s.status,
            wall = s.wall_seconds.map_or(String::new(), number),
            cpu = s.cpu_seconds.map_or(String::new(), number),
            metrics = s.metrics.len(),
            pictures = found.iter().filter(|p| p.left_out.is_none()).count(),
        );
    }
    page.push_str("</table><img src=\"stage-times.svg\" alt=\"wall time per stage\"></section>\n");
    for (s, found) in stages.iter().zip(pictures) {
        stage_section(&mut page, s, found);
    }
    page.push_str(IMAGE_CHECK);
    page.push_str("</body></html>\n");
    page
}

fn stage_section(page: &mut String, s: &StageRecord, pictures: &[Picture]) {
    let time = s.wall_seconds.map_or(String::new(), |w| format!(", {} s", number(w)));
    let _ = writeln!(
        page,
        "<section id=\"stage-{}\" class=\"stage\"><h2>{} <small>({}, {}{})</small></h2>",
        anchor(&s.stage),
        escape(&s.stage),
        escape(&s.kind),
        s.status,
        time
    );
    if let Some(message) = &s.message {
        let _ = writeln!(page, "<pre class=\"note\">{}</pre>", escape(message));
    }
    for warning in &s.warnings {
        let _ = writeln!(page, "<p class=\"note\">warning: {}</p>", escape(warning));
    }
    if !s.metrics.is_empty() {
        page.push_str("<table class=\"metrics\"><tr><th>metric</th><th>value</th></tr>\n");
        for (name, value) in &s.metrics {
            let _ = writeln!(page, "<tr><td>{}</td><td>{}</td></tr>", escape(name), number(*value));
        }
        page.push_str("</table>\n");
    }
    for p in pictures {
        if let Some(bytes) = p.left_out {
            let _ = writeln!(
                page,
                "<p class=\"note\">{port}/{name} ({mb:.1} MB) is left out: over the report's {limit} MB limit for a \
                 picture. <code>pipeline export</code> writes it with the stage's other files.</p>",
                port = escape(&p.port),
                name = escape(&p.name),
                mb = bytes as f64 / (1u64 << 20) as f64,
                limit = LARGEST_PICTURE >> 20,
            );
            continue;
        }
        let twin = p.png.as_ref().map_or(String::new(), |png| format!(" (<a href=\"{png}\">PNG</a>)"));
        let _ = writeln!(
            page,
            "<figure><img src=\"{file}\" alt=\"{stage}: {name}\"><figcaption>{port}/{name}{twin}</figcaption></figure>",
            file = p.file,
            stage = escape(&s.stage),
            name = escape(&p.name),
            port = escape(&p.port),
        );
    }
    page.push_str("</section>\n");
}

fn anchor(stage: &str) -> String {
    stage.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '-' }).collect()
}
