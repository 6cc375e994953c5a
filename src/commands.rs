//! The inspection and maintenance commands: plan, graph, show, export, gc, fsck, kinds.

use crate::executor::{load_artifact, Dag};
use crate::invocation::{last_run, load, open_store, verdict_color, Failure, TableFormat, Target};
use crate::plan::{evaluate, Evaluation, Verdict};
use crate::records::PointRecord;
use pipeline_cache::{FsckProblem, Store};
use stage_api::Registry;
use std::collections::BTreeSet;
use std::path::{Component, Path};
use std::process::ExitCode;
use std::sync::Arc;

/// The pipeline evaluated against its store. `stage`, when given, must be one of its stages:
/// checked before the store is opened, so a mistyped name touches nothing.
fn evaluated(
    target: &Target,
    recapture: &[String],
    stage: Option<&str>,
    registry: &Registry,
) -> Result<(Dag, Vec<Evaluation>, Store), Failure> {
    let pipeline = Arc::new(load(target, registry)?);
    if let Some(stage) = stage {
        crate::invocation::check_stage_names(&pipeline, &[stage.to_string()], "stage")?;
    }
    let store = open_store(target, &pipeline)?;
    let previous = last_run(&store, &pipeline)?;
    let dag = Dag::from_pipeline(pipeline);
    let recapture: BTreeSet<String> = recapture.iter().cloned().collect();
    let evaluations = evaluate(&store, &dag, previous.as_ref(), &recapture);
    Ok((dag, evaluations, store))
}

pub fn plan(target: &Target, recapture: &[String], registry: &Registry) -> Result<ExitCode, Failure> {
    let (dag, evaluations, store) = evaluated(target, recapture, None, registry)?;
    let width = dag.nodes.iter().map(|n| n.label.len()).max().unwrap_or(5);
    let kind_width = dag.nodes.iter().map(|n| n.stage().kind.kind().len()).max().unwrap_or(4);
    for &n in &dag.order {
        let e = &evaluations[n];
        let kind = dag.nodes[n].stage().kind.kind();
        println!(
            "{:width$}  {:8}  {:<kind_width$}  {}",
            dag.nodes[n].label,
            e.verdict.as_str(),
            kind,
            crate::plan::reasons_text(&e.reasons)
        );
        if e.verdict == Verdict::WillRun {
            if let Some(preview) = crate::plan::preview(&store, &dag, &evaluations, n) {
                println!("{:width$}  → {preview}", "");
            }
        }
    }
    let count = |v: Verdict| evaluations.iter().filter(|e| e.verdict == v).count();
    println!(
        "{} cached, {} will run, {} may run (depend on stages that will run), {} errors",
        count(Verdict::Cached),
        count(Verdict::WillRun),
        count(Verdict::Depends),
        count(Verdict::Error)
    );
    Ok(if count(Verdict::Error) > 0 { ExitCode::from(1) } else { ExitCode::SUCCESS })
}

pub fn graph(target: &Target, registry: &Registry) -> Result<ExitCode, Failure> {
    let (dag, evaluations, _) = evaluated(target, &[], None, registry)?;
    let pipeline = &dag.nodes[0].pipeline;
    println!("digraph \"{}\" {{", escape(&pipeline.name));
    println!("  rankdir=LR;\n  node [shape=box, style=\"rounded,filled\", fontname=\"Helvetica\"];");
    for &n in &dag.order {
        let node = &dag.nodes[n];
        let e = &evaluations[n];
        let shape = if matches!(node.stage().role, stage_api::Role::Source { .. }) { ", shape=cylinder" } else { "" };
        println!(
            "  \"{}\" [label=\"{}\\n({})\\n{}\", fillcolor={}{shape}];",
            escape(&node.label),
            escape(&node.label),
            escape(node.stage().kind.kind()),
            e.verdict.as_str(),
            verdict_color(&e.verdict)
        );
    }
    for &n in &dag.order {
        for (port, d, from_port) in &dag.nodes[n].deps {
            println!(
                "  \"{}\" -> \"{}\" [label=\"{} → {}\"];",
                escape(&dag.nodes[*d].label),
                escape(&dag.nodes[n].label),
                escape(from_port),
                escape(port)
            );
        }
    }
    println!("}}");
    Ok(ExitCode::SUCCESS)
}

fn escape(text: &str) -> String {
    text.replace('\\', "\\\\").replace('"', "\\\"")
}

fn find_node(dag: &Dag, stage: &str) -> Result<usize, Failure> {
    dag.nodes.iter().position(|n| n.label == stage).ok_or_else(|| {
        let known: Vec<&str> = dag.nodes.iter().map(|n| n.label.as_str()).collect();
        Failure::Config(crate::diagnostics::ConfigError::plain(
            format!("the pipeline has no stage `{stage}`"),
            crate::diagnostics::suggestion("stages", stage, known),
        ))
    })
}

pub fn show(target: &Target, stage: &str, registry: &Registry) -> Result<ExitCode, Failure> {
    let (dag, evaluations, store) = evaluated(target, &[], Some(stage), registry)?;
    let n = find_node(&dag, stage)?;
    let node = &dag.nodes[n];
    let e = &evaluations[n];
    println!("stage:    {}", node.label);
    println!("kind:     {} (version {})", node.stage().kind.kind(), node.stage().kind.version());
    println!("params:   {}", crate::keys::canonical_json(&node.stage().params_json));
    println!("key:      {}", e.key.as_deref().unwrap_or("(not known until its inputs are computed)"));
    println!(
        "status:   {}{}",
        e.verdict.as_str(),
        if e.reasons.is_empty() { String::new() } else { format!(" ({})", crate::plan::reasons_text(&e.reasons)) }
    );
    let Some(record) = &e.record else { return Ok(ExitCode::SUCCESS) };
    println!("metrics:");
    for (name, value) in &record.metrics {
        println!("  {name} = {}", value.0);
    }
    let p = &record.provenance;
    println!("provenance:");
    println!("  pipeline {} (blake3 {})", p.pipeline_file, &p.pipeline_hash[..16.min(p.pipeline_hash.len())]);
    println!(
        "  tool {} on {}, {:.3} s wall, {:.3} s CPU, started at unix {:.0}",
        p.tool_version, p.host, p.wall_seconds, p.cpu_seconds, p.start_unix
    );
    println!("outputs:");
    for (port, reference) in &record.outputs {
        println!("  {port}: tree {}", store.object_path(&reference.hash).display());
        if let Ok(tree) = store.get_tree(reference) {
            for (name, file) in &tree.files {
                println!("    {name} ({} bytes): {}", file.bytes, store.object_path(&file.hash).display());
            }
            // A program's log: the end of it is usually what one came for.
            if tree.artifact_type == crate::command::LOG_TYPE {
                for file in tree.files.values() {
                    println!("  the end of the log:\n{}", crate::command::log_tail(&store.object_path(&file.hash), 20));
                }
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub fn export(target: &Target, stage: &str, dir: &Path, registry: &Registry) -> Result<ExitCode, Failure> {
    let (dag, evaluations, store) = evaluated(target, &[], Some(stage), registry)?;
    let n = find_node(&dag, stage)?;
    let Some(record) = &evaluations[n].record else {
        return Err(Failure::Runtime(format!(
            "stage `{stage}` has not been computed for this configuration ({}); run `pipeline run {}` first",
            crate::plan::reasons_text(&evaluations[n].reasons),
            target.file.display()
        )));
    };
    let several = record.outputs.len() > 1;
    let mut written = 0;
    for (port, reference) in &record.outputs {
        let artifact = load_artifact(&store, reference)?;
        let base = if several { dir.join(port) } else { dir.to_path_buf() };
        for (name, bytes) in &artifact.files {
            let relative = Path::new(name);
            if relative.components().any(|c| !matches!(c, Component::Normal(_))) {
                return Err(Failure::Runtime(format!("refusing to export `{name}`: it leaves the export directory")));
            }
            let path = base.join(relative);
            std::fs::create_dir_all(path.parent().unwrap())
                .map_err(|e| Failure::Runtime(format!("{}: {e}", path.display())))?;
            std::fs::write(&path, bytes.as_bytes())
                .map_err(|e| Failure::Runtime(format!("{}: {e}", path.display())))?;
            written += 1;
        }
    }
    eprintln!("exported {written} files of stage `{stage}` to {}", dir.display());
    Ok(ExitCode::SUCCESS)
}

pub fn gc(store_dir: &Path, unpin: &[String]) -> Result<ExitCode, Failure> {
    let store = Store::open(store_dir)?;
    let _lock = store.lock_store(true)?;
    for key in unpin {
        let removed = store.unpin_captures(key).map_err(|e| Failure::Runtime(format!("--unpin {key}: {e}")))?;
        eprintln!("unpinned {removed} capture(s) of source key {key}");
    }
    let report = store.gc()?;
    for (path, detail) in &report.bad_records {
        println!("skipped unreadable record {} ({detail}); `pipeline fsck --repair` moves it aside", path.display());
    }
    if report.objects_kept_for_bad_capture {
        println!(
            "kept every object: a capture record is unreadable, and its objects cannot be told from garbage \
             (a capture is never collected by accident); restore the record or run `pipeline fsck --repair`, then gc again"
        );
    }
    println!(
        "removed {} objects ({:.1} MB), {} action records, {} leftover temporary files and {} lock files; kept {} objects",
        report.objects_removed,
        report.bytes_removed as f64 / 1e6,
        report.actions_removed,
        report.temp_files_removed,
        report.lock_files_removed,
        report.objects_kept
    );
    println!(
        "pruned {} verification stamps of removed objects and {} file-cache entries of files gone or changed",
        report.stamps_removed, report.file_cache_entries_removed
    );
    Ok(ExitCode::SUCCESS)
}

pub fn fsck(store_dir: &Path, repair: bool) -> Result<ExitCode, Failure> {
    let store = Store::open(store_dir)?;
    let _lock = store.lock_store(repair)?;
    let report = store.fsck(repair)?;
    for problem in &report.problems {
        match problem {
            FsckProblem::Corrupt { hash, path } => println!("corrupt: {hash} ({})", path.display()),
            FsckProblem::Missing { hash, referenced_by } => println!("missing: {hash}, needed by {referenced_by}"),
            FsckProblem::BadRecord { path, detail } => println!("bad record: {} ({detail})", path.display()),
        }
    }
    for line in &report.repairs {
        println!("repaired: {line}");
    }
    for stage in &report.lost_captures {
        println!(
            "lost capture: stage '{stage}) has damaged objects; a capture cannot be recomputed: take it again with \
             `pipeline run FILE --recapture STAGE`, or restore the store from a backup"
        );
    }
    println!(
        "checked {} objects ({:.1} MB): {} problems",
        report.objects_checked,
        report.bytes_checked as f64 / 1e6,
        report.problems.len()
    );
    if !report.problems.is_empty() && !repair {
        println!(
            "`pipeline fsck --repair` quarantines what is corrupt so the next `pipeline run` recomputes it \
             (a `run` also heals each stage it finds damaged); lost captures need `--recapture STAGE`"
        );
    }
    Ok(if report.problems.is_empty() { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

pub fn kinds(kind: Option<&str>, registry: &Registry) -> Result<ExitCode, Failure> {
    let Some(name) = kind else {
        let width = registry.names().map(str::len).max().unwrap_or(4);
        for name in registry.names() {
            let k = registry.get(name).unwrap();
            println!("{name:width$}  v{}  {}", k.version(), k.description());
        }
        return Ok(ExitCode::SUCCESS);
    };
    let k = registry.get(name).ok_or_else(|| {
        Failure::Config(crate::diagnostics::ConfigError::plain(
            format!("unknown stage kind `{name}`"),
            crate::diagnostics::suggestion("kinds", name, registry.names().collect()),
        ))
    })?;
    println!("{name} (version {}): {}", k.version(), k.description());
    println!("code fingerprint: {} (enters every key of this kind)", &k.code_fingerprint()[..16]);
    println!("inputs:");
    for p in k.inputs() {
        println!("  {} : {}{}  {}", p.name, p.artifact_type, if p.optional { " (optional)" } else { "" }, p.doc);
    }
    println!("outputs:");
    for p in k.outputs() {
        println!("  {} : {}  {}", p.name, p.artifact_type, p.doc);
    }
    println!("parameters (defaults):");
    if let Some(params) = k.default_params().as_object() {
        for (param, value) in params {
            println!("  {param} = {value}");
        }
    }
    let empty = toml::de::DeValue::Table(toml::de::DeTable::new());
    if let Ok(defaults) = k.parse_params(toml::de::ValueDeserializer::from(toml::Spanned::new(0..0, empty))) {
        let job = k.job_resources(&defaults);
        println!(
            "slurm job (with default parameters; a stage's `slurm = {{ … }}` overrides): cpus = {}, memory_mb = {} + {} per MB \
             of input, time_limit_minutes = {} (clamped to the partition's largest node)",
            job.cpus, job.memory_mb, job.memory_per_input_mb, job.time_limit_minutes
        );
    }
    Ok(ExitCode::SUCCESS)
}

pub struct Table {
    pub columns: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

/// One row per point: its series (if there are several), its axis values, then the metrics
/// asked for (`STAGE.METRIC` or `METRIC`), or every metric any point reported.
pub fn sweep_table(axes: &[String], records: &[PointRecord], metrics: &[String]) -> Table {
    let metric_names: Vec<String> = if metrics.is_empty() {
        let mut seen = vec![];
        for m in records.iter().flat_map(PointRecord::metric_names) {
            if !seen.contains(&m) {
                seen.push(m);
            }
        }
        seen
    } else {
        metrics.to_vec()
    };
    let series = records.iter().any(|p| p.series != records[0].series);
    let mut columns: Vec<String> = if series { vec!["series".into()] } else { vec![] };
    columns.extend(axes.iter().cloned());
    columns.extend(metric_names.iter().cloned());
    let rows = records
        .iter()
        .map(|point| {
            let mut row: Vec<String> = if series { vec![point.series.clone()] } else { vec![] };
            row.extend(axes.iter().map(|axis| point.setting(axis).unwrap_or("").to_string()));
            for m in &metric_names {
                row.push(point.metric(m).map_or("".into(), format_metric));
            }
            row
        })
        .collect();
    Table { columns, rows }
}

pub fn render_table(table: &Table, format: TableFormat) -> String {
    match format {
        TableFormat::Markdown => {
            let mut out = format!("| {} |\n", table.columns.join(" | "));
            out.push_str(&format!("|{}|\n", table.columns.iter().map(|_| "---").collect::<Vec<_>>().join("|")));
            for row in &table.rows {
                out.push_str(&format!("| {} |\n", row.join(" | ")));
            }
            out
        }
        TableFormat::Csv => {
            let quote =
                |s: &String| if s.contains([',', '"']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.clone() };
            let mut out = table.columns.iter().map(quote).collect::<Vec<_>>().join(",") + "\n";
            for row in &table.rows {
                out.push_str(&(row.iter().map(quote).collect::<Vec<_>>().join(",") + "\n"));
            }
            out
        }
        TableFormat::Json => {
            let points: Vec<serde_json::Value> = table
                .rows
                .iter()
                .map(|row| {
                    let object: serde_json::Map<String, serde_json::Value> = table
                        .columns
                        .iter()
                        .zip(row)
                        .map(|(c, v)| {
                            (
                                c.clone(),
                                v.parse::<f64>()
                                    .ok()
                                    .and_then(serde_json::Number::from_f64)
                                    .map_or(serde_json::Value::String(v.clone()), serde_json::Value::Number),
                            )
                        })
                        .collect();
                    serde_json::Value::Object(object)
                })
                .collect();
            format!("{}\n", serde_json::json!({"event": "sweep", "points": points}))
        }
    }
}

/// Six significant digits, in plain or scientific notation, whichever is shorter to read.
fn format_metric(value: f64) -> String {
    if value == 0.0 || !value.is_finite() {
        return format!("{value}");
    }
    let magnitude = value.abs().log10().floor() as i32;
    if (-3..6).contains(&magnitude) {
        let decimals = (5 - magnitude).max(0) as usize;
        let text = format!("{value:.decimals$}");
        if text.contains('.') {
            text.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            text
        }
    } else {
        format!("{value:.5e}")
    }
}
