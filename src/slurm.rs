//! Pure stages as Slurm batch jobs over a shared store.
//!
//! The submit host keeps the engine's own ready queue: a stage is submitted (`sbatch`) only once
//! its inputs are in the store, so its key is known exactly, and a stage whose key is already
//! recorded is never submitted at all (reuse and early cutoff, as locally). Each job runs
//! `pipeline exec` on the compute node: it reloads the pipeline with the same overrides, finds
//! the stage's inputs in the store by key, checks the key is still the one submitted, and runs
//! the stage with the local executor, which writes outputs and action record atomically.
//!
//! Completion is learned from the store (the job's action record appearing) and from one batched
//! `squeue` for every outstanding job at a backing-off interval: never one query per job. A job
//! that leaves the queue without a record failed; its exit status comes from one `scontrol` call
//! and the tail of its log is reported. Ctrl-C cancels every job submitted (`scancel`).

use crate::executor::{cached_result, Node, NodeResult, RemoteRunner, Status};
use crate::slurm_request::{job_request, query_partition, PartitionLimits};
use pipeline_cache::Store;
use stage_api::JobResources;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

pub struct SlurmOptions {
    pub partition: Option<String>,
    /// Passed to `sbatch` as they are (e.g. `--account=lab`, `--qos=short`).
    pub extra_args: Vec<String>,
    /// The binary the jobs run (`pipeline exec …`): this one.
    pub binary: PathBuf,
}

/// Where the queue stands for one job.
#[derive(Debug, Clone, PartialEq)]
enum JobState {
    Queued,
    /// Left the queue (or reached a final state) with this Slurm state name.
    Ended(String),
}

struct Outstanding {
    key: String,
    state: JobState,
}

pub struct SlurmRunner<'a> {
    store: &'a Store,
    options: SlurmOptions,
    jobs: Mutex<BTreeMap<String, Outstanding>>,
    changed: Condvar,
    /// When the queue was last asked and how long until the next time: shared, so that all
    /// outstanding jobs together cost one query per interval.
    clock: Mutex<(Instant, Duration)>,
    store_clock: Mutex<Instant>,
    /// Seconds spent in `sbatch` and in status queries, and how many of each (for the benchmark).
    pub submissions: Mutex<(usize, f64)>,
    pub status_queries: Mutex<(usize, f64)>,
    /// The partition's largest node, asked once per run (`None` if `sinfo` could not say).
    limits: OnceLock<Option<PartitionLimits>>,
}

const FIRST_POLL: Duration = Duration::from_millis(250);
const STORE_POLL: Duration = Duration::from_millis(200);
const LONGEST_POLL: Duration = Duration::from_secs(5);

impl<'a> SlurmRunner<'a> {
    pub fn new(store: &'a Store, options: SlurmOptions) -> SlurmRunner<'a> {
        SlurmRunner {
            store,
            options,
            jobs: Mutex::new(BTreeMap::new()),
            changed: Condvar::new(),
            clock: Mutex::new((Instant::now(), FIRST_POLL)),
            store_clock: Mutex::new(Instant::now()),
            submissions: Mutex::new((0, 0.0)),
            status_queries: Mutex::new((0, 0.0)),
            limits: OnceLock::new(),
        }
    }

    fn limits(&self) -> Option<&PartitionLimits> {
        self.limits
            .get_or_init(|| match query_partition(self.options.partition.as_deref()) {
                Ok(limits) => {
                    tracing::info!(partition = %limits.partition, cpus = limits.cpus, memory_mb = limits.memory_mb, "partition");
                    Some(limits)
                }
                Err(e) => {
                    tracing::warn!("{e}: job requests are not clamped to the partition");
                    None
                }
            })
            .as_ref()
    }

    /// The store as jobs name it: absolute, since they may start in another directory.
    fn store_root(&self) -> PathBuf {
        std::fs::canonicalize(self.store.root()).unwrap_or_else(|_| self.store.root().to_path_buf())
    }

    /// Scripts and logs, on the shared store.
    fn job_dir(&self) -> PathBuf {
        self.store_root().join("slurm")
    }

    /// The batch script of one stage: `pipeline exec` with the pipeline's overrides.
    fn script(&self, node: &Node, key: &str, job: &JobResources, log: &Path) -> String {
        let pipeline = &node.pipeline;
        let file = std::fs::canonicalize(&pipeline.path).unwrap_or_else(|_| pipeline.path.clone());
        let store = self.store_root();
        let mut command = vec![
            quote(&self.options.binary.display().to_string()),
            "exec".into(),
            quote(&file.display().to_string()),
            "--stage".into(),
            quote(&node.label),
            "--key".into(),
            quote(key),
            "--store".into(),
            quote(&store.display().to_string()),
        ];
        for o in &pipeline.overrides {
            command.push("--set".into());
            command.push(quote(&format!("{}.{}={}", o.stage, o.param, o.value)));
        }
        format!(
            "#!/bin/sh\n# stage `{label}` of {file}, key {key}\n#SBATCH --job-name={name}\n#SBATCH --output={log}\n\
             #SBATCH --cpus-per-task={cpus}\n#SBATCH --mem={mem}M\n#SBATCH --time={time}\n\
             export RAYON_NUM_THREADS=\"${{SLURM_CPUS_PER_TASK:-{cpus}}}\"\nexec {command}\n",
            label = node.label,
            file = file.display(),
            name = job_name(&node.label),
            log = log.display(),
            cpus = job.cpus,
            mem = job.memory_mb,
            time = job.time_limit_minutes,
            command = command.join(" "),
        )
    }

    fn submit(&self, node: &Node, key: &str, job: &JobResources) -> Result<(String, PathBuf), String> {
        let dir = self.job_dir();
        std::fs::create_dir_all(&dir).map_err(|e| format!("cannot create {}: {e}", dir.display()))?;
        let stamp = format!("{}-{}", &key[..16], std::process::id());
        let log = dir.join(format!("{}-{stamp}.log", node.label));
        let script = dir.join(format!("{}-{stamp}.sh", node.label));
        std::fs::write(&script, self.script(node, key, job, &log))
            .map_err(|e| format!("cannot write {}: {e}", script.display()))?;
        let mut command = Command::new("sbatch");
        command.arg("--parsable");
        if let Some(p) = &self.options.partition {
            command.arg(format!("--partition={p}"));
        }
        command.args(&self.options.extra_args).arg(&script);
        let started = Instant::now();
        let output = command
            .output()
            .map_err(|e| format!("cannot run sbatch ({e}): is Slurm installed on this host and SLURM_CONF set?"))?;
        let mut s = self.submissions.lock().unwrap();
        *s = (s.0 + 1, s.1 + started.elapsed().as_secs_f64());
        if !output.status.success() {
            let stderr = String::from_utf8_lossy(&output.stderr).trim().to_string();
            let hint = if stderr.contains("configuration source") || stderr.contains("Unable to contact") {
                "this host reaches no Slurm controller: run on a submit host, or set SLURM_CONF to its slurm.conf"
            } else {
                "check --partition, --slurm-arg and the stage's `slurm = { … }` request"
            };
            return Err(format!("sbatch refused stage `{}`: {stderr}\n{hint}", node.label));
        }
        let id = String::from_utf8_lossy(&output.stdout).trim().split(';').next().unwrap_or("").to_string();
        if id.is_empty() {
            return Err("sbatch printed no job id".into());
        }
        Ok((id, log))
    }

    /// Waits until job `id` has ended or has its record. Whichever waiting thread finds the
    /// shared interval elapsed polls for every job; the others sleep on the condition variable.
    fn poll_until(&self, id: &str, cancel: &AtomicBool) -> JobState {
        loop {
            {
                let jobs = self.jobs.lock().unwrap();
                let state = jobs.get(id).map(|j| j.state.clone()).unwrap_or(JobState::Ended("UNKNOWN".into()));
                if state != JobState::Queued {
                    return state;
                }
                let _ = self.changed.wait_timeout(jobs, FIRST_POLL / 5).unwrap();
            }
            if cancel.load(Ordering::SeqCst) {
                self.cancel_all();
                continue;
            }
            // The store (a file per record) is read often; the controller only at the backing-off
            // interval.
            let (store_due, queue_due) = {
                let mut store_clock = self.store_clock.lock().unwrap();
                let store_due = store_clock.elapsed() >= STORE_POLL;
                if store_due {
                    *store_clock = Instant::now();
                }
                let mut clock = self.clock.lock().unwrap();
                let queue_due = clock.0.elapsed() >= clock.1;
                if queue_due {
                    *clock = (Instant::now(), (clock.1 * 3 / 2).min(LONGEST_POLL));
                }
                (store_due, queue_due)
            };
            if store_due || queue_due {
                self.poll_once(queue_due);
            }
        }
    }

    /// One look at the store for every outstanding job, then (if `ask_queue`) one `squeue` for
    /// those still without a record.
    fn poll_once(&self, ask_queue: bool) {
        let pending: Vec<(String, String)> = {
            let jobs = self.jobs.lock().unwrap();
            jobs.iter()
                .filter(|(_, j)| j.state == JobState::Queued)
                .map(|(id, j)| (id.clone(), j.key.clone()))
                .collect()
        };
        if pending.is_empty() {
            return;
        }
        let mut ended: BTreeMap<String, String> = BTreeMap::new();
        for (id, key) in &pending {
            if matches!(self.store.get_action(key), Ok(Some(_))) {
                ended.insert(id.clone(), "COMPLETED".into());
            }
        }
        let ask: Vec<&str> =
            pending.iter().filter(|(id, _)| !ended.contains_key(id)).map(|(id, _)| id.as_str()).collect();
        if ask_queue && !ask.is_empty() {
            let started = Instant::now();
            let listed = squeue_states(&ask);
            let mut q = self.status_queries.lock().unwrap();
            *q = (q.0 + 1, q.1 + started.elapsed().as_secs_f64());
            if let Some(listed) = listed {
                let unrunnable: Vec<&str> =
                    listed.iter().filter(|(_, state)| state.starts_with(NEVER)).map(|(id, _)| id.as_str()).collect();
                if !unrunnable.is_empty() {
                    let _ = Command::new("scancel").args(&unrunnable).status();
                }
                for id in ask {
                    match listed.get(id).map(String::as_str) {
                        None => {
                            ended.insert(id.to_string(), "GONE".into());
                        }
                        Some(state) if is_final(state) => {
                            ended.insert(id.to_string(), state.to_string());
                        }
                        Some(_) => {}
                    }
                }
            }
        }
        if !ended.is_empty() {
            let mut jobs = self.jobs.lock().unwrap();
            for (id, state) in ended {
                if let Some(job) = jobs.get_mut(&id) {
                    job.state = JobState::Ended(state);
                }
            }
            self.changed.notify_all();
        }
    }

    fn cancel_all(&self) {
        let ids: Vec<String> = {
            let mut jobs = self.jobs.lock().unwrap();
            let ids = jobs.iter().filter(|(_, j)| j.state == JobState::Queued).map(|(id, _)| id.clone()).collect();
            for job in jobs.values_mut().filter(|j| j.state == JobState::Queued) {
                job.state = JobState::Ended("CANCELLED".into());
            }
            self.changed.notify_all();
            ids
        };
        if !ids.is_empty() {
            let _ = Command::new("scancel").args(&ids).status();
        }
    }
}

impl RemoteRunner for SlurmRunner<'_> {
    fn run(&self, node: &Node, key: &str, input_bytes: u64, cancel: &AtomicBool) -> NodeResult {
        let started = Instant::now();
        let job = job_request(node.stage(), input_bytes, self.limits());
        let (id, log) = match self.submit(node, key, &job) {
            Ok(job) => job,
            Err(message) => return NodeResult::failed(Some(key.into()), message),
        };
        tracing::info!(stage = %node.label, job = %id, "submitted");
        self.jobs.lock().unwrap().insert(id.clone(), Outstanding { key: key.into(), state: JobState::Queued });
        // A new job may finish soon: look again shortly, then back off.
        *self.clock.lock().unwrap() = (Instant::now(), FIRST_POLL);
        let state = self.poll_until(&id, cancel);
        self.jobs.lock().unwrap().remove(&id);
        match self.store.get_action(key) {
            Ok(Some(record)) => {
                let mut result = cached_result(record, None);
                result.status = Status::Ran;
                result.seconds = started.elapsed().as_secs_f64();
                result
            }
            _ if state == JobState::Ended("CANCELLED".into()) && cancel.load(Ordering::SeqCst) => {
                NodeResult::skipped(Some(key.into()), format!("cancelled (Slurm job {id})"))
            }
            _ => {
                let JobState::Ended(state) = state else { unreachable!("polled until ended") };
                if let Some(reason) = state.strip_prefix(NEVER) {
                    return NodeResult::failed(
                        Some(key.into()),
                        format!(
                            "Slurm cannot run stage `{}` ({reason}): it asks for {} CPUs, {} MB and {} minutes, more than \
                             the partition offers; lower it with `slurm = {{ cpus = …, memory_mb = …, \
                             time_limit_minutes = … }}` in the stage (or `--set {}.slurm={{ cpus = 1 }}`), or choose \
                             another --partition",
                            node.label, job.cpus, job.memory_mb, job.time_limit_minutes, node.label
                        ),
                    );
                }
                let message = format!(
                    "Slurm job {id} of stage `{}` ended {state} ({}) without a result; the end of its log {}:\n{}",
                    node.label,
                    exit_status(&id),
                    log.display(),
                    log_tail(&log, 15)
                );
                NodeResult::failed(Some(key.into()), message)
            }
        }
    }
}

/// Slurm job names are shown in `squeue`; keep them short and recognisable.
fn job_name(label: &str) -> String {
    let clean: String =
        label.chars().map(|c| if c.is_ascii_alphanumeric() || "-_/".contains(c) { c } else { '_' }).collect();
    format!("pipeline:{clean}")
}

/// Single-quoted for sh.
fn quote(text: &str) -> String {
    format!("'{}'", text.replace('\'', "'\\''"))
}

/// Pending reasons that mean the request exceeds what the partition has.
const NEVER_RUNS: [&str; 5] =
    ["PartitionConfig", "PartitionNodeLimit", "PartitionTimeLimit", "BadConstraints", "ReqNodeNotAvail"];
const NEVER: &str = "UNRUNNABLE:";

fn is_final(state: &str) -> bool {
    !matches!(state, "PENDING" | "RUNNING" | "CONFIGURING" | "COMPLETING" | "SUSPENDED" | "REQUEUED" | "RESIZING")
}

/// One `squeue` for the given jobs: id → state. `None` if squeue itself failed (try again
/// later rather than declare the jobs gone).
fn squeue_states(ids: &[&str]) -> Option<BTreeMap<String, String>> {
    let output = Command::new("squeue")
        .args(["--noheader", "--states=all", "--format=%i|%T|%r", "--jobs"])
        .arg(ids.join(","))
        .output()
        .ok()?;
    let text = String::from_utf8_lossy(&output.stdout);
    if !output.status.success() {
        // squeue exits non-zero when every listed job is unknown to it: they are all gone.
        let stderr = String::from_utf8_lossy(&output.stderr);
        return stderr.contains("Invalid job id").then(BTreeMap::new);
    }
    Some(
        text.lines()
            .filter_map(|line| {
                let mut fields = line.split('|').map(str::trim);
                let (id, state, reason) = (fields.next()?, fields.next()?, fields.next().unwrap_or(""));
                // A job no node of the partition can ever take waits forever: report it as such.
                let state = if state == "PENDING" && NEVER_RUNS.contains(&reason) {
                    format!("{NEVER}{reason}")
                } else {
                    state.to_string()
                };
                Some((id.to_string(), state))
            })
            .collect(),
    )
}

/// `ExitCode=…` of a finished job, from `scontrol` (only called for failures).
fn exit_status(id: &str) -> String {
    let output = Command::new("scontrol").args(["show", "job", "--oneliner", id]).output();
    let text = output.map(|o| String::from_utf8_lossy(&o.stdout).to_string()).unwrap_or_default();
    text.split_whitespace()
        .find_map(|field| field.strip_prefix("ExitCode="))
        .map_or("exit status unknown: the job is no longer known to Slurm".into(), |code| format!("exit status {code}"))
}

fn log_tail(path: &Path, lines: usize) -> String {
    match std::fs::read_to_string(path) {
        Ok(text) => {
            let all: Vec<&str> = text.lines().collect();
            all[all.len().saturating_sub(lines)..].iter().map(|l| format!("  | {l}")).collect::<Vec<_>>().join("\n")
        }
        Err(e) => format!("  (no log: {e})"),
    }
}
