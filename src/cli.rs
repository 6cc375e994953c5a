//! The `pipeline` command line: parses the arguments and dispatches to the commands.

use crate::diagnostics::ConfigError;
use crate::executor::{Dag, RunOptions, Status};
use crate::invocation::{
    cancel_flag, check_executor, check_recompute_flags, check_stage_names, execute, exit_code, kinds_of, load,
    open_store, print_failures, run_dag, run_options, save_run_record, store_dir, Execution, Failure, TableFormat,
    Target,
};
use crate::report::{Reporter, Summary};
use crate::sweep_run;
use crate::{commands, keys, run_stamp};
use clap::{Parser, Subcommand};
use stage_api::Registry;
use std::path::PathBuf;
use std::process::ExitCode;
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
    /// Remove objects that no root reaches (the last run of every pipeline, every capture), and
    /// prune the stamp caches of removed objects and of files gone or changed.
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

/// Entry point of a `pipeline` binary with the given stage kinds.
pub fn main_with(domain: Registry, args: impl IntoIterator<Item = std::ffi::OsString>) -> ExitCode {
    // Like other Unix tools, end quietly when the reader of stdout goes away (`| head`).
    // SAFETY: restoring the default disposition of SIGPIPE before any thread starts.
    unsafe { libc::signal(libc::SIGPIPE, libc::SIG_DFL) };
    crate::pages::use_small_pages();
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

fn run(target: &Target, execution: &Execution, registry: &Registry) -> Result<ExitCode, Failure> {
    check_executor(execution)?;
    let started = std::time::Instant::now();
    // The store's stamp caches are read beside the parse, which keeps one core (of two) busy;
    // they are used only if the store turns out to be where they were read from (the pipeline
    // file may name another).
    let likely_store = store_dir(target.store.as_deref(), None);
    let stamp_caches = std::thread::spawn(move || pipeline_cache::StampCaches::read(likely_store));
    let full = load(target, registry)?;
    check_stage_names(&full, &execution.only, "--only")?;
    let pipeline = Arc::new(full.restricted_to(&execution.only));
    tracing::debug!("loaded {} stages in {:.1} ms", pipeline.stages.len(), started.elapsed().as_secs_f64() * 1e3);
    check_recompute_flags(&pipeline, execution)?;
    let store = open_store(target, &pipeline)?;
    let _store_lock = store.lock_store(false)?;
    if let Ok(caches) = stamp_caches.join() {
        if !store.adopt_stamp_caches(caches) {
            tracing::debug!("the stamp caches read beside the parse are another directory's");
        }
    }
    // A partial run keeps its own record, so it neither shrinks the full run's (which `plan`
    // compares with and `gc` keeps) nor loses what it computed; and its own action index.
    let record_id =
        if execution.only.is_empty() { String::new() } else { format!("#only:{}", execution.only.join(",")) };
    let run_id = keys::run_id(&pipeline.path, &record_id);
    let dag = Dag::from_pipeline(pipeline.clone());
    let options = run_options(execution);
    let reporter = Reporter::new(execution.json, kinds_of(&dag));
    // A run that asks to compute something again, or runs elsewhere, is never a no-op.
    let stampable = execution.executor == crate::invocation::ExecutorKind::Local
        && execution.recapture.is_empty()
        && execution.force.is_empty();
    store.preload_stamp_caches();
    let digest = stampable.then(|| run_stamp_digest(&store, &dag)).flatten();
    let verify = std::env::var_os(run_stamp::VERIFY_VARIABLE).is_some_and(|v| v == "1");
    let with_events = execution.json || verify;
    let proven = match digest.as_deref().map(|digest| run_stamp::check(&store, &run_id, &dag, digest, with_events)) {
        Some(Ok(proven)) => {
            tracing::debug!("run stamp holds at {:.1} ms", started.elapsed().as_secs_f64() * 1e3);
            Some(proven)
        }
        Some(Err(why)) => {
            tracing::debug!("run stamp does not hold: {why}");
            None
        }
        None => {
            tracing::debug!("run stamp not used: the run asks to compute again, runs on Slurm, or a key fails");
            None
        }
    };
    if let (Some(proven), false) = (&proven, verify) {
        proven.report(&dag, &reporter);
        let _ = store.file_cache().save();
        store.save_stamp_caches();
        let summary = Summary { cached: dag.nodes.len(), ..Summary::default() };
        finish_run(&pipeline.name, &summary, &reporter, execution.json);
        let code = exit_code(&summary, &options);
        std::mem::forget((proven, dag, pipeline));
        return Ok(code);
    }
    store.use_action_index(&run_id);
    let results = execute(&store, &dag, &pipeline, &options, execution, &reporter);
    tracing::debug!("executed at {:.1} ms", started.elapsed().as_secs_f64() * 1e3);
    if let Some((stage, what)) = proven.as_ref().and_then(|p| p.disagreement(&dag, &results)) {
        return Err(Failure::Runtime(format!(
            "the run stamp of {} claimed every stage up to date, but for stage `{stage}` {what} (a bug: please report it)",
            pipeline.path.display()
        )));
    }
    let entries = dag.nodes.iter().zip(&results).map(|(n, r)| (n.label.clone(), n, r)).collect();
    save_run_record(&store, &run_id, &pipeline.path, entries)?;
    run_stamp::write(&store, &run_id, &dag, &results, digest.as_deref());
    tracing::debug!("recorded the run at {:.1} ms", started.elapsed().as_secs_f64() * 1e3);
    let summary = Summary::of(&results);
    print_failures(&dag, &results, &reporter);
    finish_run(&pipeline.name, &summary, &reporter, execution.json);
    let code = exit_code(&summary, &options);
    // The process ends with this command: freeing every record and stage one by one is work
    // the operating system does at once (about 2 % of a 2,000-stage no-op check's CPU).
    std::mem::forget((results, dag, pipeline));
    Ok(code)
}

/// The digest a run stamp must match (see `run_stamp`); `None` when a stage's key cannot be
/// computed (the ordinary path then reports why).
fn run_stamp_digest(store: &pipeline_cache::Store, dag: &Dag) -> Option<String> {
    let cache = store.file_cache();
    let digest = run_stamp::digest(dag, &cache);
    store.keep_file_cache(cache);
    digest.ok()
}

fn finish_run(name: &str, summary: &Summary, reporter: &Reporter, json: bool) {
    let seconds = reporter.elapsed();
    if json {
        println!("{}", summary.json(seconds));
    }
    // Formatted first: stderr is unbuffered, and `eprintln!` writes each piece with a call.
    let line = format!(
        "{name}: {} ran, {} cached, {} failed, {} skipped in {:.2} s\n",
        summary.ran, summary.cached, summary.failed, summary.skipped, seconds
    );
    eprint!("{line}");
}
