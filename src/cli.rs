//! The `pipeline` command line.

use crate::config::{self, Override, Pipeline};
use crate::diagnostics::ConfigError;
use crate::executor::{Dag, Executor, NodeResult, RemoteRunner, RunContext, RunOptions, Status};
use crate::plan::{self, Verdict};
use crate::report::{Reporter, Summary};
use crate::slurm::{SlurmOptions, SlurmRunner};
use crate::sweep_run;
use crate::{commands, keys};
use clap::{Args, Parser, Subcommand, ValueEnum};
use pipeline_cache::{RunRecord, Store};
use stage_api::Registry;
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

#[derive(Parser)]
#[command(name = "pipeline", version, about = "Run content-hashed pipelines of bispectral BRRDF stages", long_about = None)]
pub struct Cli {
    /// More log detail (-v info, -vv debug); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    #[command(subcommand)]
    command: Command,
}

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

#[derive(Subcommand)]
enum Command {
    /// Run a pipeline, reusing every cached stage.
    Run {
        #[command(flatten)]
        target: Target,
        #[command(flatten)]
        execution: Execution,
    },
    /// Show every stage, whether it is cached or will run, and why.
    Plan {
        #[command(flatten)]
        target: Target,
        /// Stages whose recapture to assume.
        #[arg(long, value_name = "STAGE")]
        recapture: Vec<String>,
    },
    /// Recompute cached pure stages (all, or those named) in a scratch store and compare their
    /// outputs with the stored ones; exit 1 if any differs (non-determinism or a stale cache).
    Check {
        #[command(flatten)]
        target: Target,
        /// Stages to check [default: every cached pure stage].
        stages: Vec<String>,
    },
    /// Print the DAG as Graphviz DOT, stages coloured by cached / will run.
    Graph {
        #[command(flatten)]
        target: Target,
    },
    /// Run a sweep as one merged DAG and tabulate metrics: the cartesian product of `--set
    /// S.P=V1,V2,…` over a pipeline, or every series of a sweep file (`pipelines/sweep.toml`).
    Sweep {
        #[command(flatten)]
        target: Target,
        #[command(flatten)]
        execution: Execution,
        /// Columns: STAGE.METRIC or METRIC, comma separated [default: every metric].
        #[arg(long, value_delimiter = ',')]
        metrics: Vec<String>,
        /// Table format [default: markdown].
        #[arg(long, value_enum)]
        format: Option<TableFormat>,
    },
    /// Run a sweep file (or a pipeline) and write an HTML report of its records: the sweep file's
    /// plots as SVG with the same numbers as tables, stage times, and the records as JSON and CSV.
    Report {
        #[command(flatten)]
        target: Target,
        #[command(flatten)]
        execution: Execution,
        /// Directory for index.html, the plots and the records.
        #[arg(long, default_value = "report")]
        out: PathBuf,
    },
    /// Run one stage whose inputs are in the store (what a Slurm batch job runs on its node).
    Exec {
        #[command(flatten)]
        target: Target,
        /// The stage to run.
        #[arg(long)]
        stage: String,
        /// The key it was submitted with; the run fails if its inputs or parameters changed since.
        #[arg(long)]
        key: Option<String>,
    },
    /// Show one stage: key, status, metrics, provenance, where its outputs are.
    Show {
        #[command(flatten)]
        target: Target,
        /// The stage name.
        stage: String,
    },
    /// Write a computed stage's outputs as ordinary files into DIR.
    Export {
        #[command(flatten)]
        target: Target,
        /// The stage name.
        stage: String,
        /// Destination directory (created if needed).
        dir: PathBuf,
    },
    /// Remove objects that no root reaches (the last run of every pipeline, every capture).
    Gc {
        /// Store directory [default: ./.pipeline].
        #[arg(long, env = "PIPELINE_STORE")]
        store: Option<PathBuf>,
        /// Also drop the captures of this source key (see `pipeline show`), which are otherwise pinned.
        #[arg(long, value_name = "KEY")]
        unpin: Vec<String>,
    },
    /// Rehash every object and check that every record's objects exist.
    Fsck {
        /// Store directory [default: ./.pipeline].
        #[arg(long, env = "PIPELINE_STORE")]
        store: Option<PathBuf>,
        /// Quarantine corrupt objects, drop the action records that need them (the next run
        /// recomputes those) and move unreadable records aside; lost captures are listed.
        #[arg(long)]
        repair: bool,
    },
    /// List stage kinds, or describe one: ports, parameters and defaults.
    Kinds {
        /// A kind to describe.
        kind: Option<String>,
    },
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

/// Entry point of a `pipeline` binary with the given stage kinds.
pub fn main_with(domain: Registry, args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    // Like other Unix tools, end quietly when the reader of stdout goes away (`| head`).
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    let cli = match Cli::try_parse_from(args) {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    init_tracing(cli.verbose);
    let registry = crate::engine_registry(domain);
    match dispatch(cli.command, &registry) {
        Ok(code) => code,
        Err(Failure::Config(e)) => {
            if std::io::IsTerminal::is_terminal(&std::io::stderr()) {
                eprintln!("{:?}", miette::Report::new(e));
            } else {
                eprint!("{}", crate::diagnostics::render_plain(&e));
            }
            ExitCode::from(2)
        }
        Err(Failure::Runtime(message)) => {
            eprintln!("error: {message}");
            ExitCode::from(1)
        }
    }
}

fn init_tracing(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .with_target(false)
        .try_init();
}

fn dispatch(command: Command, registry: &Registry) -> Result<ExitCode, Failure> {
    match command {
        Command::Run { target, execution } => run(&target, &execution, registry),
        Command::Plan { target, recapture } => commands::plan(&target, &recapture, registry),
        Command::Graph { target } => commands::graph(&target, registry),
        Command::Check { target, stages } => crate::check::check(&target, &stages, registry),
        Command::Sweep { target, execution, metrics, format } => {
            sweep_run::sweep_command(&target, &execution, &metrics, format, registry)
        }
        Command::Report { target, execution, out } => sweep_run::report_command(&target, &execution, &out, registry),
        Command::Exec { target, stage, key } => exec(&target, &stage, key, registry),
        Command::Show { target, stage } => commands::show(&target, &stage, registry),
        Command::Export { target, stage, dir } => commands::export(&target, &stage, &dir, registry),
        Command::Gc { store, unpin } => commands::gc(&store_dir(store.as_deref(), None), &unpin),
        Command::Fsck { store, repair } => commands::fsck(&store_dir(store.as_deref(), None), repair),
        Command::Kinds { kind } => commands::kinds(kind.as_deref(), registry),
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

fn cancel_flag() -> Arc<AtomicBool> {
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
fn run_dag(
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

/// `pipeline exec`: one stage, its inputs found in the store by key (a batch job's work).
fn exec(target: &Target, stage: &str, key: Option<String>, registry: &Registry) -> Result<ExitCode, Failure> {
    let full = load(target, registry)?;
    check_stage_names(&full, &[stage.to_string()], "--stage")?;
    let pipeline = Arc::new(full.restricted_to(&[stage.to_string()]));
    if let Some(s) = pipeline.stages.iter().find(|s| s.name == stage && s.role != stage_api::Role::Pure) {
        return Err(Failure::Config(ConfigError::plain(
            format!(
                "stage `{}` is a source (it reads hardware or a dataset): it runs on the submit host, not as a job",
                s.name
            ),
            format!("run it with `pipeline run {} --only {}`", pipeline.path.display(), s.name),
        )));
    }
    let store = open_store(target, &pipeline)?;
    let _store_lock = store.lock_store(false)?;
    let dag = Dag::from_pipeline(pipeline.clone());
    let mut options = RunOptions::new(1, false, cancel_flag());
    options.require_cached = pipeline.stages.iter().map(|s| s.name.clone()).filter(|n| n != stage).collect();
    options.expected_key = key.map(|k| (stage.to_string(), k));
    let reporter = Reporter::new(false, kinds_of(&dag));
    let results = run_dag(&store, &dag, &pipeline, &options, &reporter, None);
    print_failures(&dag, &results, &reporter);
    let target_node = dag.nodes.iter().position(|n| n.label == stage).expect("the stage is in its own DAG");
    let result = &results[target_node];
    eprintln!("{stage}: {} on {} in {:.2} s", result.status.as_str(), crate::executor::host_name(), result.seconds);
    Ok(if matches!(result.status, Status::Ran | Status::Cached) { ExitCode::SUCCESS } else { ExitCode::from(1) })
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

fn run(target: &Target, execution: &Execution, registry: &Registry) -> Result<ExitCode, Failure> {
    check_executor(execution)?;
    let started = std::time::Instant::now();
    let full = load(target, registry)?;
    check_stage_names(&full, &execution.only, "--only")?;
    let pipeline = Arc::new(full.restricted_to(&execution.only));
    tracing::debug!("loaded {} stages in {:.1} ms", pipeline.stages.len(), started.elapsed().as_secs_f64() * 1e3);
    check_recompute_flags(&pipeline, execution)?;
    let store = open_store(target, &pipeline)?;
    let _store_lock = store.lock_store(false)?;
    let dag = Dag::from_pipeline(pipeline.clone());
    let options = run_options(execution);
    let reporter = Reporter::new(execution.json, kinds_of(&dag));
    let results = execute(&store, &dag, &pipeline, &options, execution, &reporter);
    tracing::debug!("executed at {:.1} ms", started.elapsed().as_secs_f64() * 1e3);
    let entries = dag.nodes.iter().zip(&results).map(|(n, r)| (n.label.clone(), n, r)).collect();
    // A partial run keeps its own record, so it neither shrinks the full run's (which `plan`
    // compares with and `gc` keeps) nor loses what it computed.
    let record_id =
        if execution.only.is_empty() { String::new() } else { format!("#only:{}", execution.only.join(",")) };
    save_run_record(&store, &keys::run_id(&pipeline.path, &record_id), &pipeline.path, entries)?;
    tracing::debug!("recorded the run at {:.1} ms", started.elapsed().as_secs_f64() * 1e3);
    let summary = Summary::of(&results);
    let seconds = reporter.elapsed();
    if execution.json {
        println!("{}", summary.json(seconds));
    }
    print_failures(&dag, &results, &reporter);
    eprintln!(
        "{}: {} ran, {} cached, {} failed, {} skipped in {:.2} s",
        pipeline.name, summary.ran, summary.cached, summary.failed, summary.skipped, seconds
    );
    Ok(exit_code(&summary, &options))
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

pub fn last_run(store: &Store, pipeline: &Pipeline) -> Result<Option<RunRecord>, Failure> {
    Ok(store.get_run(&keys::run_id(&pipeline.path, ""))?)
}

pub fn verdict_color(verdict: &Verdict) -> &'static str {
    match verdict {
        Verdict::Cached => "palegreen",
        Verdict::WillRun => "orange",
        Verdict::Depends => "khaki",
        Verdict::Error => "tomato",
    }
}
