//! `pipeline sweep` and `pipeline report`: build the merged DAG of a sweep (command-line axes or
//! a sweep file), run it, and tabulate or report what its points recorded.

use crate::config::Override;
use crate::diagnostics::ConfigError;
use crate::executor::NodeResult;
use crate::html_report::{self, PlotSpec};
use crate::invocation::{
    check_executor, execute, exit_code, kinds_of, open_store, print_failures, run_options, save_run_record, Execution,
    Failure, TableFormat, Target,
};
use crate::report::{Reporter, Summary};
use crate::sweep::{self, Sweep};
use crate::sweep_file;
use crate::{commands, keys, records};
use stage_api::Registry;
use std::path::Path;
use std::process::ExitCode;

struct Built {
    sweep: Sweep,
    title: String,
    description: String,
    plots: Vec<PlotSpec>,
}

/// A sweep file's series, or the command line's `--set` axes over a pipeline file.
fn build(target: &Target, execution: &Execution, registry: &Registry) -> Result<Built, Failure> {
    let axes: Vec<sweep::Axis> = target.set.iter().map(|s| sweep::Axis::parse(s)).collect::<Result<_, _>>()?;
    let (swept, fixed): (Vec<sweep::Axis>, Vec<sweep::Axis>) = axes.into_iter().partition(|a| a.values.len() > 1);
    let fixed: Vec<Override> = fixed.iter().flat_map(|a| a.overrides(0)).collect();
    if !sweep_file::is_sweep_file(&target.file) {
        let sweep = sweep::build(&target.file, &fixed, swept, &execution.only, registry)?;
        let title = format!("Report: {}", target.file.display());
        let description = sweep.points[0].pipeline.name.clone();
        return Ok(Built { sweep, title, description, plots: vec![] });
    }
    if let Some(axis) = swept.first() {
        return Err(ConfigError::plain(
            format!("--set {}=… has several values, but {} is a sweep file", axis.name, target.file.display()),
            "declare the values as an [axis.NAME] of the file and add it to a series' `axes`; --set here takes one value",
        )
        .into());
    }
    if !execution.only.is_empty() {
        return Err(ConfigError::plain(
            format!("--only does not apply to the sweep file {}", target.file.display()),
            "give a series `only = [\"STAGE\", …]` in the file instead",
        )
        .into());
    }
    let file = sweep_file::load(&target.file)?;
    let mut builder = sweep::Builder::default();
    for series in &file.series {
        let fixed: Vec<Override> = series.fixed.iter().chain(&fixed).cloned().collect();
        let spec = sweep::Series {
            name: &series.name,
            path: &series.pipeline,
            fixed: &fixed,
            axes: &series.axes,
            only: &series.only,
        };
        builder.add(&spec, registry).map_err(|e| {
            let message = format!("in series `{}` of {}: {}", series.name, target.file.display(), e.message);
            Failure::Config(e.rename(message))
        })?;
    }
    let title = format!("Sweep: {}", target.file.display());
    Ok(Built { sweep: builder.finish(), title, description: file.description, plots: file.plots })
}

struct Ran {
    results: Vec<NodeResult>,
    summary: Summary,
    seconds: f64,
}

fn run(target: &Target, execution: &Execution, sweep: &Sweep, reporter: &Reporter) -> Result<Ran, Failure> {
    let first = sweep.points[0].pipeline.clone();
    let store = open_store(target, &first)?;
    let _store_lock = store.lock_store(false)?;
    let record_id = format!(
        "#sweep{}",
        if execution.only.is_empty() { String::new() } else { format!("#only:{}", execution.only.join(",")) }
    );
    let run_id = keys::run_id(&target.file, &record_id);
    store.use_action_index(&run_id);
    let options = run_options(execution);
    let results = execute(&store, &sweep.dag, &first, &options, execution, reporter);
    let mut entries = vec![];
    for (i, point) in sweep.points.iter().enumerate() {
        for (s, &n) in point.nodes.iter().enumerate() {
            entries.push((format!("point{i}/{}", point.pipeline.stages[s].name), &sweep.dag.nodes[n], &results[n]));
        }
    }
    save_run_record(&store, &run_id, &target.file, entries)?;
    print_failures(&sweep.dag, &results, reporter);
    let summary = Summary::of(&results);
    Ok(Ran { results, summary, seconds: reporter.elapsed() })
}

fn describe_run(sweep: &Sweep, ran: &Ran) -> String {
    format!(
        "sweep of {} points: {} distinct stage runs for {} stage instances ({} ran, {} cached, {} failed, {} skipped) in {:.2} s",
        sweep.points.len(),
        sweep.dag.nodes.len(),
        sweep.naive_stage_count,
        ran.summary.ran,
        ran.summary.cached,
        ran.summary.failed,
        ran.summary.skipped,
        ran.seconds
    )
}

pub fn sweep_command(
    target: &Target,
    execution: &Execution,
    metrics: &[String],
    format: Option<TableFormat>,
    registry: &Registry,
) -> Result<ExitCode, Failure> {
    check_executor(execution)?;
    let built = build(target, execution, registry)?;
    let reporter = Reporter::new(execution.json, kinds_of(&built.sweep.dag));
    let ran = run(target, execution, &built.sweep, &reporter)?;
    let records = records::collect(&built.sweep, &ran.results);
    let table = commands::sweep_table(&built.sweep.axes, &records, metrics);
    let format = format.unwrap_or(if execution.json { TableFormat::Json } else { TableFormat::Markdown });
    print!("{}", commands::render_table(&table, format));
    if execution.json {
        println!("{}", ran.summary.json(ran.seconds));
    }
    eprintln!("{}", describe_run(&built.sweep, &ran));
    Ok(exit_code(&ran.summary, &run_options(execution)))
}

pub fn report_command(
    target: &Target,
    execution: &Execution,
    out: &Path,
    registry: &Registry,
) -> Result<ExitCode, Failure> {
    check_executor(execution)?;
    let built = build(target, execution, registry)?;
    check_plots(target, &built)?;
    let reporter = Reporter::new(execution.json, kinds_of(&built.sweep.dag));
    let ran = run(target, execution, &built.sweep, &reporter)?;
    let records = records::collect(&built.sweep, &ran.results);
    if built.plots.is_empty() && built.sweep.points.len() == 1 && !sweep_file::is_sweep_file(&target.file) {
        return single_pipeline_report(target, execution, out, &built, ran, records);
    }
    let summary = html_report::Summary {
        title: built.title.clone(),
        description: built.description.clone(),
        points: built.sweep.points.len(),
        distinct_stage_runs: built.sweep.dag.nodes.len(),
        naive_stage_runs: built.sweep.naive_stage_count,
        ran: ran.summary.ran,
        cached: ran.summary.cached,
        failed: ran.summary.failed,
        seconds: ran.seconds,
    };
    let page = html_report::write(out, &summary, &built.plots, &records).map_err(Failure::Runtime)?;
    eprintln!("{}", describe_run(&built.sweep, &ran));
    eprintln!("report: {}", page.display());
    Ok(exit_code(&ran.summary, &run_options(execution)))
}

/// One pipeline (no swept axis): its DAG, every stage's status, time, metrics and pictures.
fn single_pipeline_report(
    target: &Target,
    execution: &Execution,
    out: &Path,
    built: &Built,
    ran: Ran,
    mut records: Vec<records::PointRecord>,
) -> Result<ExitCode, Failure> {
    let point = &built.sweep.points[0];
    let store = open_store(target, &point.pipeline)?;
    let summary = crate::pipeline_report::Summary {
        title: built.title.clone(),
        description: built.description.clone(),
        ran: ran.summary.ran,
        cached: ran.summary.cached,
        failed: ran.summary.failed,
        skipped: ran.summary.skipped,
        seconds: ran.seconds,
    };
    // The records list stages in pipeline order, the DAG's results by node: reorder by node.
    let stages = std::mem::take(&mut records[0].stages);
    let by_node: Vec<records::StageRecord> = (0..built.sweep.dag.nodes.len())
        .map(|n| {
            let name = &built.sweep.dag.nodes[n].label;
            stages.iter().find(|s| &s.stage == name).cloned().ok_or_else(|| {
                Failure::Runtime(format!("internal: stage `{name}` of the DAG has no record in this run"))
            })
        })
        .collect::<Result<_, _>>()?;
    let page = crate::pipeline_report::write(out, &summary, &built.sweep.dag, &ran.results, &by_node, &store)
        .map_err(Failure::Runtime)?;
    eprintln!("report: {}", page.display());
    Ok(exit_code(&ran.summary, &run_options(execution)))
}

/// Every plot layer names a series of the file, before anything runs.
fn check_plots(target: &Target, built: &Built) -> Result<(), Failure> {
    let series: Vec<&str> = built.sweep.points.iter().map(|p| p.series.as_str()).collect();
    for plot in &built.plots {
        for layer in &plot.layer {
            if !series.contains(&layer.series.as_str()) {
                let mut known = series.clone();
                known.dedup();
                return Err(ConfigError::plain(
                    format!(
                        "plot `{}` in {} draws series `{}`, which the file does not have",
                        plot.title,
                        target.file.display(),
                        layer.series
                    ),
                    crate::diagnostics::suggestion("series", &layer.series, known),
                )
                .into());
            }
        }
    }
    Ok(())
}
