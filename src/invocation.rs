//! What every command shares: the arguments that name a pipeline and how to run it, the failure
//! type with its exit code, loading, the store, and running a DAG with its run record. The CLI
//! (`cli.rs`) parses and dispatches; the commands (`commands.rs`, `sweep_run.rs`, `check.rs`) use
//! this, so none of them depends on the CLI.

use crate::config::{self, Override, Pipeline};
use crate::diagnostics::ConfigError;
use crate::executor::{Dag, Executor, NodeResult, RemoteRunner, RunContext, RunOptions, Status};
use crate::keys;
use crate::plan::{self, Verdict};
use crate::report::{Reporter, Summary};
use crate::slurm::{SlurmOptions, SlurmRunner};
use clap::{Args, ValueEnum};
use pipeline_cache::{RunRecord, Store};
use stage_api::Registry;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Args, Clone)]
pub struct Target {
    /// The pipeline file (TOML); `sweep` and `report` also take a sweep file.
    pub file: PathBuf,
    /// Override a parameter: STAGE.PARAM=VALUE, VALUE a TOML value (repeatable).
    #[arg(long = "set", value_name = "STAGE.PARAM=VALUE")]
    pub set: Vec<String>,
    /// Store directory [default: the pipeline's `store`, else ./.pipeline].
    #[arg(long, env = "PIPELINE_STORE")]
    pub store: Option<PathBuf>,
}

#[derive(Args, Clone)]
pub struct Execution {
    /// Stages run at once [default: all cores].
    #[arg(short, long)]
    pub jobs: Option<usize>,
    /// After a failure, still run every stage that does not depend on it.
    #[arg(long)]
    pub keep_going: bool,
    /// Capture this source stage again even if a capture exists (repeatable). Old captures are kept.
    #[arg(long, value_name = "STAGE")]
    pub recapture: Vec<String>,
    /// Compute this pure stage again even if cached, and replace its stored result (repeatable).
    #[arg(long, value_name = "STAGE")]
    pub force: Vec<String>,
    /// One JSON object per finished stage on stdout, then a summary line.
    #[arg(long)]
    pub json: bool,
    /// Run only this stage and what it depends on (repeatable).
    #[arg(long, value_name = "STAGE")]
    pub only: Vec<String>,
    /// Where pure stages run: in this process, or as Slurm batch jobs over a shared store
    /// (source stages always run here).
    #[arg(long, value_enum, default_value = "local")]
    pub executor: ExecutorKind,
    /// Slurm partition for the jobs.
    #[arg(long)]
    pub partition: Option<String>,
    /// An extra `sbatch` argument, e.g. `--slurm-arg=--account=lab` (repeatable).
    #[arg(long = "slurm-arg", value_name = "ARG", allow_hyphen_values = true)]
    pub slurm_args: Vec<String>,
}

#[derive(Clone, Copy, ValueEnum, PartialEq, Debug)]
pub enum ExecutorKind {
    Local,
    Slurm,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
pub enum TableFormat {
    Markdown,
    Csv,
    Json,
}

/// What went wrong, with the exit code it maps to.
pub enum Failure {
    Config(ConfigError),
    Runtime(String),
}

impl From<ConfigError> for Failure {
    fn from(e: ConfigError) -> Self {
        Failure::Config(e)
    }
}

impl From<pipeline_cache::StoreError> for Failure {
    fn from(e: pipeline_cache::StoreError) -> Self {
        Failure::Runtime(e.to_string())
    }
}

pub fn overrides(target: &Target) -> Result<Vec<Override>, ConfigError> {
    target.set.iter().map(|s| Override::parse(s)).collect()
}

pub fn load(target: &Target, registry: &Registry) -> Result<Pipeline, ConfigError> {
    config::load(&target.file, &overrides(target)?, registry)
}

/// `--store`/`PIPELINE_STORE`, else the pipeline's `store` (relative to its file), else ./.pipeline.
pub fn store_dir(flag: Option<&Path>, pipeline: Option<&Pipeline>) -> PathBuf {
    if let Some(dir) = flag {
        return dir.to_path_buf();
    }
    if let Some(p) = pipeline {
        if let Some(store) = &p.store {
            return if store.is_absolute() { store.clone() } else { p.dir.join(store) };
        }
    }
    PathBuf::from(".pipeline")
}

pub fn open_store(target: &Target, pipeline: &Pipeline) -> Result<Store, Failure> {
    Ok(Store::open(store_dir(target.store.as_deref(), Some(pipeline)))?)
}

pub(crate) fn check_stage_names(pipeline: &Pipeline, names: &[String], flag: &str) -> Result<(), Failure> {
    for name in names {
        if pipeline.stage_index(name).is_none() {
            let known: Vec<&str> = pipeline.stages.iter().map(|s| s.name.as_str()).collect();
            return Err(Failure::Config(ConfigError::plain(
                format!("{flag} {name}: the pipeline {} has no stage `{name}`", pipeline.path.display()),
                crate::diagnostics::suggestion("stages", name, known),
            )));
        }
    }
    Ok(())
}

pub(crate) fn cancel_flag() -> Arc<AtomicBool> {
    let flag = Arc::new(AtomicBool::new(false));
    let handler_flag = flag.clone();
    let _ = ctrlc::set_handler(move || {
        if handler_flag.swap(true, Ordering::SeqCst) {
            eprintln!("\ninterrupted twice: exiting now (the store stays consistent: every write is atomic)");
            std::process::exit(130);
        }
        eprintln!("\ninterrupt: finishing running stages, starting no new ones (Ctrl-C again to exit at once)");
    });
    flag
}

pub(crate) fn run_options(execution: &Execution) -> RunOptions {
    // Under Slurm a running stage is a thread waiting on its job: the cluster decides how many run.
    let default_jobs = match execution.executor {
        ExecutorKind::Local => std::thread::available_parallelism().map_or(1, |n| n.get()),
        ExecutorKind::Slurm => 512,
    };
    let jobs = execution.jobs.unwrap_or(default_jobs);
    RunOptions {
        recapture: execution.recapture.iter().chain(&execution.force).cloned().collect::<BTreeSet<_>>(),
        ..RunOptions::new(jobs, execution.keep_going, cancel_flag())
    }
}

pub(crate) fn kinds_of(dag: &Dag) -> Vec<String> {
    dag.nodes.iter().map(|n| n.stage().kind.kind().to_string()).collect()
}

pub(crate) fn execute(
    store: &Store,
    dag: &Dag,
    pipeline: &Pipeline,
    options: &RunOptions,
    execution: &Execution,
    reporter: &Reporter,
) -> Vec<NodeResult> {
    let slurm = (execution.executor == ExecutorKind::Slurm).then(|| {
        let binary = std::env::current_exe().unwrap_or_else(|_| PathBuf::from("pipeline"));
        let options =
            SlurmOptions { partition: execution.partition.clone(), extra_args: execution.slurm_args.clone(), binary };
        SlurmRunner::new(store, options)
    });
    let results = run_dag(store, dag, pipeline, options, reporter, slurm.as_ref().map(|s| s as &dyn RemoteRunner));
    if let Some(slurm) = &slurm {
        let (submitted, submit_seconds) = *slurm.submissions.lock().unwrap();
        let (queries, query_seconds) = *slurm.status_queries.lock().unwrap();
        tracing::info!(submitted, submit_seconds, queries, query_seconds, "slurm");
        if execution.json {
            println!(
                "{}",
                serde_json::json!({"event": "slurm", "submitted": submitted, "sbatch_seconds": submit_seconds,
                    "status_queries": queries, "status_seconds": query_seconds})
            );
        }
    }
    results
}

/// Runs the DAG (pure stages through `remote` when given) and closes the live display.
pub(crate) fn run_dag(
    store: &Store,
    dag: &Dag,
    pipeline: &Pipeline,
    options: &RunOptions,
    reporter: &Reporter,
    remote: Option<&dyn RemoteRunner>,
) -> Vec<NodeResult> {
    let context =
        RunContext { pipeline_file: pipeline.path.display().to_string(), pipeline_hash: pipeline.file_hash.clone() };
    let executor = Executor { store, dag, options, observer: reporter, context: &context, remote };
    let results = executor.run();
    reporter.finish();
    results.into_iter().map(|r| r.expect("every node has a result")).collect()
}

pub(crate) fn exit_code(summary: &Summary, options: &RunOptions) -> ExitCode {
    if options.cancel.load(Ordering::SeqCst) {
        ExitCode::from(130)
    } else if summary.failed > 0 || summary.skipped > 0 {
        ExitCode::from(1)
    } else {
        ExitCode::SUCCESS
    }
}

pub(crate) fn print_failures(dag: &Dag, results: &[NodeResult], reporter: &Reporter) {
    for (node, result) in dag.nodes.iter().zip(results) {
        if result.status == Status::Failed {
            reporter.println(&format!("FAILED {}: {}", node.label, result.message.as_deref().unwrap_or("")));
        }
    }
}

/// Records the last run of a file (merged with the previous record for stages that did not
/// finish this time), so gc keeps its outputs and `plan` can explain changes.
pub(crate) fn save_run_record(
    store: &Store,
    run_id: &str,
    pipeline_file: &Path,
    entries: Vec<(String, &crate::executor::Node, &NodeResult)>,
) -> Result<(), Failure> {
    // When every stage finished, the record is the new entries alone: the old one need not be
    // parsed (10 ms at 2,000 stages), only compared as bytes.
    let all_finished = entries.iter().all(|(_, _, r)| matches!(r.status, Status::Ran | Status::Cached));
    let previous = if all_finished { None } else { store.get_run(run_id)? };
    let mut record = previous.unwrap_or_default();
    record.pipeline_file = pipeline_file.display().to_string();
    // Stages no longer in the file stop being roots; unfinished ones keep their last result.
    let current: std::collections::BTreeSet<&String> = entries.iter().map(|(name, _, _)| name).collect();
    record.stages.retain(|name, _| current.contains(name));
    for (name, node, result) in entries {
        if let Some(action) = &result.record {
            if matches!(result.status, Status::Ran | Status::Cached) {
                record.stages.insert(name, plan::run_stage(node, action));
            }
        }
    }
    // A run in which nothing finished, of a file never run before, leaves no record.
    if record.stages.is_empty() && !all_finished && store.get_run(run_id)?.is_none() {
        return Ok(());
    }
    store.put_run_if_changed(run_id, &record)?;
    Ok(())
}

pub(crate) fn check_executor(execution: &Execution) -> Result<(), Failure> {
    if execution.executor == ExecutorKind::Local && (execution.partition.is_some() || !execution.slurm_args.is_empty())
    {
        return Err(Failure::Config(ConfigError::plain(
            "--partition and --slurm-arg are for Slurm jobs",
            "add `--executor slurm`, or drop them",
        )));
    }
    Ok(())
}

/// `--recapture` names source stages, `--force` pure ones: each flag asked of the other kind of
/// stage would be silently meaningless, so it is an error that says which flag to use.
pub(crate) fn check_recompute_flags(pipeline: &Pipeline, execution: &Execution) -> Result<(), Failure> {
    check_stage_names(pipeline, &execution.recapture, "--recapture")?;
    check_stage_names(pipeline, &execution.force, "--force")?;
    let role_of = |name: &String| &pipeline.stages[pipeline.stage_index(name).expect("checked")].role;
    if let Some(name) = execution.recapture.iter().find(|n| *role_of(n) == stage_api::Role::Pure) {
        return Err(Failure::Config(ConfigError::plain(
            format!("--recapture {name}: stage `{name}` is not a source (it captures nothing)"),
            format!("to compute a pure stage again and replace its result, write `--force {name}`"),
        )));
    }
    if let Some(name) = execution.force.iter().find(|n| *role_of(n) != stage_api::Role::Pure) {
        return Err(Failure::Config(ConfigError::plain(
            format!("--force {name}: stage `{name}` is a source; its captures are kept, never replaced"),
            format!("to capture it again (the old capture stays), write `--recapture {name}`"),
        )));
    }
    Ok(())
}

/// The last full run of a pipeline file; the store then serves action records through that
/// run's index (`plan` and `check` look up every stage, as a run does).
pub fn last_run(store: &Store, pipeline: &Pipeline) -> Result<Option<RunRecord>, Failure> {
    let run_id = keys::run_id(&pipeline.path, "");
    store.use_action_index(&run_id);
    Ok(store.get_run(&run_id)?)
}

pub fn verdict_color(verdict: &Verdict) -> &'static str {
    match verdict {
        Verdict::Cached => "palegreen",
        Verdict::WillRun => "orange",
        Verdict::Depends => "khaki",
        Verdict::Error => "tomato",
    }
}
