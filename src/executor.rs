//! The incremental parallel executor. A stage runs when its inputs are done; its key is computed
//! from their content hashes, so an upstream stage that reran but produced the same bytes leaves
//! its descendants cached (early cutoff). Results never depend on `--jobs`: the engine adds no
//! nondeterminism, and stages must not either.

use crate::config::Pipeline;
use crate::file_source;
use crate::keys::{stage_key, KeyInputs};
use pipeline_cache::{
    ActionRecord, FileCache, FileStamp, MetricValue, Metrics, ObjectRef, Provenance, Store, StoreError,
};
use serde::{Deserialize, Serialize};
use stage_api::{Artifact, Context, Inputs, Role, StageError};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc, Mutex};
use std::time::Instant;

/// One stage instance to run. In a sweep, points that share a stage share its node.
pub struct Node {
    pub label: String,
    pub pipeline: Arc<Pipeline>,
    pub stage: usize,
    /// (input port, producing node, its output port), in the kind's port order.
    pub deps: Vec<(String, usize, String)>,
}

impl Node {
    pub fn stage(&self) -> &crate::config::Stage {
        &self.pipeline.stages[self.stage]
    }
}

pub struct Dag {
    pub nodes: Vec<Node>,
    /// Node indices in dependency order.
    pub order: Vec<usize>,
}

impl Dag {
    pub fn from_pipeline(pipeline: Arc<Pipeline>) -> Dag {
        let nodes = (0..pipeline.stages.len())
            .map(|i| Node {
                label: pipeline.stages[i].name.clone(),
                pipeline: pipeline.clone(),
                stage: i,
                deps: pipeline.stages[i].inputs.iter().map(|e| (e.port.clone(), e.from, e.from_port.clone())).collect(),
            })
            .collect();
        Dag { nodes, order: pipeline.order.clone() }
    }

    /// Every node that depends on `node`, transitively.
    pub fn descendants(&self, node: usize) -> BTreeSet<usize> {
        let mut found = BTreeSet::new();
        for &n in &self.order {
            if self.nodes[n].deps.iter().any(|(_, d, _)| *d == node || found.contains(d)) {
                found.insert(n);
            }
        }
        found
    }
}

pub struct RunOptions {
    pub jobs: usize,
    pub keep_going: bool,
    /// Stages (by label) to compute anew even if cached: source stages capture again
    /// (`--recapture`; old captures are kept), pure stages replace their record (`--force`).
    pub recapture: BTreeSet<String>,
    pub cancel: Arc<AtomicBool>,
    /// Stages (by label) that must be found in the store, never computed: a batch job's inputs.
    pub require_cached: BTreeSet<String>,
    /// (label, key): the stage a batch job was submitted for must still have that key.
    pub expected_key: Option<(String, String)>,
}

impl RunOptions {
    pub fn new(jobs: usize, keep_going: bool, cancel: Arc<AtomicBool>) -> RunOptions {
        RunOptions {
            jobs,
            keep_going,
            recapture: BTreeSet::new(),
            cancel,
            require_cached: BTreeSet::new(),
            expected_key: None,
        }
    }
}

/// Runs a pure stage somewhere else (a cluster job) and returns once its result is known. The
/// stage's outputs and action record land in the shared store exactly as a local run writes them.
pub trait RemoteRunner: Sync {
    /// `input_bytes`: the total size of the stage's inputs (a job asks for memory from it).
    fn run(&self, node: &Node, key: &str, input_bytes: u64, cancel: &AtomicBool) -> NodeResult;
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Status {
    Ran,
    Cached,
    Failed,
    Skipped,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Ran => "ran",
            Status::Cached => "cached",
            Status::Failed => "failed",
            Status::Skipped => "skipped",
        }
    }
}

#[derive(Debug, Clone)]
pub struct NodeResult {
    pub status: Status,
    pub key: Option<String>,
    pub outputs: BTreeMap<String, ObjectRef>,
    /// Output port -> total bytes of the artifact's files.
    pub output_bytes: BTreeMap<String, u64>,
    pub metrics: Metrics,
    pub seconds: f64,
    pub message: Option<String>,
    pub record: Option<ActionRecord>,
    /// For a cached result, the stamp of the record it was read from (for a source, of its
    /// capture directory) when that stamp proves the record: what a run stamp checks next time.
    pub record_stamp: Option<FileStamp>,
}

impl NodeResult {
    /// What the stage warned of when it ran (kept in its record).
    pub fn warnings(&self) -> &[String] {
        self.record.as_ref().map_or(&[], |r| r.warnings.as_slice())
    }

    pub fn failed(key: Option<String>, message: String) -> NodeResult {
        NodeResult::without_output(Status::Failed, key, message)
    }
    pub fn skipped(key: Option<String>, message: String) -> NodeResult {
        NodeResult::without_output(Status::Skipped, key, message)
    }
    fn without_output(status: Status, key: Option<String>, message: String) -> NodeResult {
        NodeResult {
            status,
            key,
            outputs: BTreeMap::new(),
            output_bytes: BTreeMap::new(),
            metrics: Metrics::new(),
            seconds: 0.0,
            message: Some(message),
            record: None,
            record_stamp: None,
        }
    }
}

/// Live reporting of a run (terminal display, log lines, JSON events).
pub trait Observer: Sync {
    fn started(&self, node: usize, label: &str);
    fn progress(&self, node: usize, done: u64, total: u64);
    fn finished(&self, node: usize, label: &str, result: &NodeResult);
}

/// What the provenance of new action records says.
pub struct RunContext {
    pub pipeline_file: String,
    pub pipeline_hash: String,
}

enum Lookup {
    /// The record, and the stamp that proves it (see `NodeResult::record_stamp`).
    Hit(Box<ActionRecord>, Option<FileStamp>),
    Miss,
    Lost(String),
}

enum WorkerOutcome {
    Done(Box<NodeResult>),
    CorruptInput { port: String, error: String },
}

pub struct Executor<'a> {
    pub store: &'a Store,
    pub dag: &'a Dag,
    pub options: &'a RunOptions,
    pub observer: &'a dyn Observer,
    pub context: &'a RunContext,
    /// Where pure stages run when not in this process; sources always run here.
    pub remote: Option<&'a dyn RemoteRunner>,
}

#[derive(Clone, PartialEq)]
enum State {
    Waiting,
    /// Key known, not cached: waiting for a job slot or an exclusive resource.
    Checked(Keyed),
    Running,
    Finished,
}

/// Scheduling state. Readiness is tracked incrementally (a count of unfinished inputs per
/// stage), so a long chain costs O(stages), not O(stages²).
struct Schedule {
    state: Vec<State>,
    results: Vec<Option<NodeResult>>,
    unfinished_inputs: Vec<usize>,
    dependents: Vec<Vec<usize>>,
    /// Position of each node in dependency order, so ready sets iterate in file order.
    position: Vec<usize>,
    ready: BTreeSet<(usize, usize)>,
    checked: BTreeSet<(usize, usize)>,
}

impl Schedule {
    fn new(dag: &Dag) -> Schedule {
        let count = dag.nodes.len();
        let mut dependents = vec![vec![]; count];
        for (n, node) in dag.nodes.iter().enumerate() {
            for (_, d, _) in &node.deps {
                dependents[*d].push(n);
            }
        }
        let mut position = vec![0; count];
        for (i, &n) in dag.order.iter().enumerate() {
            position[n] = i;
        }
        let mut schedule = Schedule {
            state: vec![State::Waiting; count],
            results: vec![None; count],
            unfinished_inputs: vec![0; count],
            dependents,
            position,
            ready: BTreeSet::new(),
            checked: BTreeSet::new(),
        };
        schedule.recount(dag);
        schedule
    }

    fn succeeded(&self, n: usize) -> bool {
        matches!(self.results[n].as_ref().map(|r| r.status), Some(Status::Ran) | Some(Status::Cached))
    }

    /// Rebuilds the counts and the ready set from the states (at start and after a repair).
    fn recount(&mut self, dag: &Dag) {
        self.ready.clear();
        for (n, node) in dag.nodes.iter().enumerate() {
            self.unfinished_inputs[n] = node.deps.iter().filter(|(_, d, _)| !self.succeeded(*d)).count();
            if self.unfinished_inputs[n] == 0 && self.state[n] == State::Waiting {
                self.ready.insert((self.position[n], n));
            }
        }
    }

    fn finish(&mut self, n: usize, result: NodeResult) {
        let success = matches!(result.status, Status::Ran | Status::Cached);
        self.state[n] = State::Finished;
        self.checked.remove(&(self.position[n], n));
        self.results[n] = Some(result);
        if success {
            for i in 0..self.dependents[n].len() {
                let d = self.dependents[n][i];
                self.unfinished_inputs[d] -= 1;
                if self.unfinished_inputs[d] == 0 && self.state[d] == State::Waiting {
                    self.ready.insert((self.position[d], d));
                }
            }
        }
    }

    fn mark_checked(&mut self, n: usize, keyed: Keyed) {
        self.state[n] = State::Checked(keyed);
        self.checked.insert((self.position[n], n));
    }

    fn mark_running(&mut self, n: usize) {
        self.state[n] = State::Running;
        self.checked.remove(&(self.position[n], n));
    }
}

impl Executor<'_> {
    pub fn run(&self) -> Vec<Option<NodeResult>> {
        let mut schedule = Schedule::new(self.dag);
        let mut repairs = vec![0u32; self.dag.nodes.len()];
        let mut held: BTreeSet<String> = BTreeSet::new();
        let mut recaptured: BTreeSet<usize> = BTreeSet::new();
        let file_cache = self.store.file_cache();
        let mut stop_scheduling = false;
        let mut running = 0usize;
        let (sender, receiver) = mpsc::channel::<(usize, WorkerOutcome)>();
        std::thread::scope(|scope| loop {
            stop_scheduling |= self.options.cancel.load(Ordering::SeqCst);
            if !stop_scheduling {
                stop_scheduling |= self.check_ready(&mut schedule, &file_cache, &recaptured);
            }
            let candidates: Vec<usize> = schedule.checked.iter().map(|&(_, n)| n).collect();
            for n in candidates {
                let resources = &self.dag.nodes[n].stage().resources;
                if stop_scheduling || running >= self.options.jobs.max(1) || resources.iter().any(|r| held.contains(r))
                {
                    continue;
                }
                let State::Checked(keyed) = schedule.state[n].clone() else {
                    unreachable!("checked set holds checked nodes")
                };
                let recapture = self.recapture_asked(n, &recaptured);
                if recapture {
                    recaptured.insert(n);
                }
                held.extend(resources.iter().cloned());
                schedule.mark_running(n);
                running += 1;
                self.observer.started(n, &self.dag.nodes[n].label);
                let inputs = self.input_refs(n, &schedule.results);
                let input_bytes = self.input_bytes(n, &schedule.results);
                let sender = sender.clone();
                scope.spawn(move || {
                    let node = &self.dag.nodes[n];
                    let outcome = match (self.remote, &node.stage().role) {
                        (Some(remote), Role::Pure) => WorkerOutcome::Done(Box::new(remote.run(
                            node,
                            &keyed.key,
                            input_bytes,
                            &self.options.cancel,
                        ))),
                        _ => self.work(n, keyed, inputs, recapture),
                    };
                    let _ = sender.send((n, outcome));
                });
            }
            if running == 0 {
                if stop_scheduling || schedule.ready.is_empty() {
                    break;
                }
                continue;
            }
            let Ok((n, outcome)) = receiver.recv() else { break };
            running -= 1;
            for r in &self.dag.nodes[n].stage().resources {
                held.remove(r);
            }
            match outcome {
                WorkerOutcome::Done(result) => {
                    let failed = result.status == Status::Failed;
                    self.finish(&mut schedule, n, *result);
                    stop_scheduling |= failed && !self.options.keep_going;
                }
                WorkerOutcome::CorruptInput { port, error } => {
                    let repaired = self.repair(&mut schedule, n, &port, error, &mut repairs);
                    stop_scheduling |= !repaired && !self.options.keep_going;
                }
            }
        });
        let _ = file_cache.save();
        self.store.save_stamp_caches();
        let mut results = schedule.results;
        self.skip_unfinished(&mut results);
        results
    }

    fn recapture_asked(&self, n: usize, recaptured: &BTreeSet<usize>) -> bool {
        self.options.recapture.contains(&self.dag.nodes[n].label) && !recaptured.contains(&n)
    }

    /// Computes keys and looks up the cache for every ready stage, in parallel (the up-to-date
    /// check is mostly syscalls), repeating while cache hits make more stages ready. Returns true
    /// if a failure should stop scheduling.
    fn check_ready(&self, schedule: &mut Schedule, file_cache: &FileCache, recaptured: &BTreeSet<usize>) -> bool {
        use rayon::prelude::*;
        let mut stop = false;
        while !stop && !schedule.ready.is_empty() {
            let ready: Vec<usize> = std::mem::take(&mut schedule.ready).into_iter().map(|(_, n)| n).collect();
            let results = &schedule.results;
            let checks: Vec<(usize, Result<Keyed, String>, Option<Lookup>)> = ready
                .par_iter()
                .map(|&n| {
                    let inputs = self.input_refs(n, results);
                    let keyed = node_key(&self.dag.nodes[n], &inputs, file_cache);
                    let lookup =
                        keyed.as_ref().ok().map(|k| self.lookup(n, &k.key, self.recapture_asked(n, recaptured)));
                    (n, keyed, lookup)
                })
                .collect();
            for (n, keyed, lookup) in checks {
                let keyed = match keyed {
                    Ok(k) => k,
                    Err(message) => {
                        self.finish(schedule, n, NodeResult::without_output(Status::Failed, None, message));
                        stop |= !self.options.keep_going;
                        continue;
                    }
                };
                let key = keyed.key.clone();
                let label = &self.dag.nodes[n].label;
                if let Some((_, expected)) = self.options.expected_key.as_ref().filter(|(l, _)| l == label) {
                    if *expected != key {
                        let message = format!(
                            "stage `{label}` now has key {key}, not the {expected} it was submitted with: \
                             its inputs or parameters changed since; submit it again"
                        );
                        self.finish(schedule, n, NodeResult::without_output(Status::Failed, Some(key), message));
                        stop = true;
                        continue;
                    }
                }
                let lookup = lookup.expect("looked up when keyed");
                if matches!(lookup, Lookup::Miss) && self.options.require_cached.contains(label) {
                    let message = format!(
                        "input stage `{label}` (key {key}) is not in the store: the submit host computes a job's \
                         inputs before submitting it; is the store shared with this node?"
                    );
                    self.finish(schedule, n, NodeResult::without_output(Status::Failed, Some(key), message));
                    stop = true;
                    continue;
                }
                match lookup {
                    Lookup::Hit(record, stamp) => self.finish(schedule, n, cached_result(*record, stamp)),
                    Lookup::Lost(message) => {
                        self.finish(schedule, n, NodeResult::without_output(Status::Failed, Some(key), message));
                        stop |= !self.options.keep_going;
                    }
                    Lookup::Miss => schedule.mark_checked(n, keyed),
                }
            }
        }
        stop
    }

    fn finish(&self, schedule: &mut Schedule, n: usize, result: NodeResult) {
        self.observer.finished(n, &self.dag.nodes[n].label, &result);
        schedule.finish(n, result);
    }

    /// A corrupt input was quarantined: recompute its producer, then this stage. A source's
    /// capture cannot be recomputed, so that is reported as lost.
    fn repair(&self, schedule: &mut Schedule, n: usize, port: &str, error: String, repairs: &mut [u32]) -> bool {
        let node = &self.dag.nodes[n];
        let producer = node.deps.iter().find(|(p, _, _)| p == port).map(|(_, d, _)| *d).expect("port of a dep");
        let producer_label = self.dag.nodes[producer].label.clone();
        tracing::warn!("stage `{}`: input `{port}` from `{producer_label}` is corrupt: {error}", node.label);
        let is_source = matches!(self.dag.nodes[producer].stage().role, Role::Source { .. });
        repairs[n] += 1;
        if is_source || repairs[n] > 2 {
            let message = if is_source {
                format!(
                    "input `{port}` comes from capture stage `{producer_label}`, whose stored capture is corrupt ({error}). \
                     A capture cannot be recomputed: it is lost. Capture again with `--recapture {producer_label}`, \
                     or restore the object from a backup of the store"
                )
            } else {
                format!("input `{port}` from `{producer_label}` stayed corrupt after recomputing it: {error}; check the disk")
            };
            self.finish(schedule, n, NodeResult::without_output(Status::Failed, None, message));
            return false;
        }
        schedule.state[producer] = State::Waiting;
        schedule.results[producer] = None;
        schedule.state[n] = State::Waiting;
        schedule.recount(self.dag);
        true
    }

    fn input_bytes(&self, n: usize, results: &[Option<NodeResult>]) -> u64 {
        let bytes = |d: usize, port: &String| results[d].as_ref().and_then(|r| r.output_bytes.get(port)).copied();
        self.dag.nodes[n].deps.iter().map(|(_, d, from_port)| bytes(*d, from_port).unwrap_or(0)).sum()
    }

    fn input_refs(&self, n: usize, results: &[Option<NodeResult>]) -> Vec<(String, ObjectRef)> {
        self.dag.nodes[n]
            .deps
            .iter()
            .map(|(port, d, from_port)| {
                let output = results[*d].as_ref().and_then(|r| r.outputs.get(from_port)).expect("inputs done");
                (port.clone(), output.clone())
            })
            .collect()
    }

    fn lookup(&self, n: usize, key: &str, recapture: bool) -> Lookup {
        lookup(self.store, &self.dag.nodes[n], key, recapture)
    }

    fn work(&self, n: usize, keyed: Keyed, inputs: Vec<(String, ObjectRef)>, recapture: bool) -> WorkerOutcome {
        let node = &self.dag.nodes[n];
        let key = keyed.key.clone();
        let _lock = match self.store.lock_key(&key) {
            Ok(lock) => lock,
            Err(e) => {
                return WorkerOutcome::Done(Box::new(NodeResult::without_output(
                    Status::Failed,
                    Some(key),
                    e.to_string(),
                )))
            }
        };
        let _resource_locks = match lock_resources(self.store, &node.stage().resources) {
            Ok(locks) => locks,
            Err(e) => {
                return WorkerOutcome::Done(Box::new(NodeResult::without_output(
                    Status::Failed,
                    Some(key),
                    e.to_string(),
                )))
            }
        };
        // Another process may have finished this key while we waited for the lock.
        if !recapture {
            if let Lookup::Hit(record, stamp) = self.lookup(n, &key, false) {
                return WorkerOutcome::Done(Box::new(cached_result(*record, stamp)));
            }
        }
        let mut artifacts = BTreeMap::new();
        for (port, reference) in &inputs {
            match load_artifact(self.store, reference) {
                Ok(artifact) => {
                    artifacts.insert(port.clone(), artifact);
                }
                Err(e @ (StoreError::Corrupt { .. } | StoreError::Missing { .. })) => {
                    return WorkerOutcome::CorruptInput { port: port.clone(), error: e.to_string() };
                }
                Err(e) => {
                    return WorkerOutcome::Done(Box::new(NodeResult::without_output(
                        Status::Failed,
                        Some(key),
                        e.to_string(),
                    )))
                }
            }
        }
        let ctx = StageContext {
            store: self.store,
            node: n,
            observer: self.observer,
            cancel: &self.options.cancel,
            dir: &node.pipeline.dir,
            scratch: Mutex::new(vec![]),
        };
        WorkerOutcome::Done(Box::new(self.compute(node, keyed, &inputs, Inputs { artifacts }, &ctx)))
    }

    fn compute(
        &self,
        node: &Node,
        keyed: Keyed,
        input_refs: &[(String, ObjectRef)],
        inputs: Inputs,
        ctx: &StageContext,
    ) -> NodeResult {
        let stage = node.stage();
        let key = keyed.key.clone();
        let start_unix = unix_now();
        let started = Instant::now();
        let cpu_before = process_cpu_seconds();
        let outcome =
            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| stage.kind.run(&stage.params, &inputs, ctx)));
        let wall_seconds = started.elapsed().as_secs_f64();
        let cpu_seconds = process_cpu_seconds() - cpu_before;
        let outputs = match outcome {
            Ok(Ok(outputs)) => outputs,
            Ok(Err(StageError::Cancelled)) => {
                return NodeResult::without_output(Status::Skipped, Some(key), "cancelled".into());
            }
            Ok(Err(e)) => return NodeResult::without_output(Status::Failed, Some(key), e.to_string()),
            Err(panic) => {
                let text = panic
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                return NodeResult::without_output(Status::Failed, Some(key), format!("stage panicked: {text}"));
            }
        };
        let mut stored = BTreeMap::new();
        let mut output_files = BTreeMap::new();
        for (port, schema) in &stage.output_ports {
            let Some(artifact) = outputs.artifacts.get(port.name.as_ref()) else {
                let message = format!(
                    "stage kind `{}` returned no output `{}` (a bug in the kind)",
                    stage.kind.kind(),
                    port.name
                );
                return NodeResult::without_output(Status::Failed, Some(key), message);
            };
            if let Some(problem) = schema.as_ref().and_then(|schema| schema.validate(artifact).err()) {
                let mut message = format!("output `{}` of stage `{}`: {problem}", port.name, node.label);
                if matches!(stage.role, Role::Source { .. }) {
                    message = format!("{message}; {}", rescue_capture(node, &outputs.artifacts));
                }
                return NodeResult::without_output(Status::Failed, Some(key), message);
            }
            match self.store.put_tree(&port.artifact_type, crate::store_output::contents(artifact)) {
                Ok((reference, tree)) => {
                    stored.insert(port.name.to_string(), reference);
                    output_files.insert(port.name.to_string(), tree.files);
                }
                Err(e) if matches!(stage.role, Role::Source { .. }) => {
                    let kept = rescue_capture(node, &outputs.artifacts);
                    return NodeResult::without_output(
                        Status::Failed,
                        Some(key),
                        format!("the capture could not be stored ({e}); {kept}"),
                    );
                }
                Err(e) => return NodeResult::without_output(Status::Failed, Some(key), e.to_string()),
            };
        }
        let output_bytes: BTreeMap<String, u64> = outputs
            .artifacts
            .iter()
            .map(|(port, a)| (port.clone(), a.files.values().map(|f| f.len() as u64).sum()))
            .collect();
        let record = ActionRecord {
            key: key.clone(),
            stage: node.label.clone(),
            kind: stage.kind.kind().to_string(),
            kind_version: stage.kind.version(),
            params: stage.params_json.clone(),
            inputs: input_refs.iter().map(|(p, r)| (p.clone(), r.hash.clone())).collect(),
            outputs: stored,
            output_bytes: output_bytes.clone(),
            output_files,
            metrics: outputs.metrics.iter().map(|(k, v)| (k.clone(), MetricValue(*v))).collect(),
            warnings: outputs.warnings.clone(),
            code: keyed.code,
            content: keyed.content,
            provenance: Provenance {
                pipeline_file: self.context.pipeline_file.clone(),
                pipeline_hash: self.context.pipeline_hash.clone(),
                tool_version: env!("CARGO_PKG_VERSION").to_string(),
                start_unix,
                end_unix: unix_now(),
                wall_seconds,
                cpu_seconds,
                host: host_name(),
            },
        };
        let saved = match stage.role {
            Role::Source { .. } => self.store.add_capture(record.clone()).map(|_| ()),
            Role::Pure => self.store.put_action(&record),
        };
        if let Err(e) = saved {
            let message = match stage.role {
                Role::Source { .. } => {
                    format!(
                        "the capture record could not be stored ({e}); {}",
                        rescue_capture(node, &outputs.artifacts)
                    )
                }
                Role::Pure => e.to_string(),
            };
            return NodeResult::without_output(Status::Failed, Some(key), message);
        }
        NodeResult {
            status: Status::Ran,
            key: Some(key),
            outputs: record.outputs.clone(),
            output_bytes,
            metrics: record.metrics.clone(),
            seconds: wall_seconds,
            message: None,
            record: Some(record),
            record_stamp: None,
        }
    }

    fn skip_unfinished(&self, results: &mut [Option<NodeResult>]) {
        let cancelled = self.options.cancel.load(Ordering::SeqCst);
        for &n in &self.dag.order {
            if results[n].is_some() {
                continue;
            }
            let failed_input = self.dag.nodes[n].deps.iter().find(|(_, d, _)| {
                matches!(results[*d].as_ref().map(|r| r.status), Some(Status::Failed) | Some(Status::Skipped))
            });
            let message = match failed_input {
                Some((port, d, _)) => format!("input `{port}` from `{}` was not produced", self.dag.nodes[*d].label),
                None if cancelled => "cancelled (Ctrl-C)".to_string(),
                None => {
                    "not started: the run stopped at the first failure (pass --keep-going to run independent stages)"
                        .to_string()
                }
            };
            let result = NodeResult::without_output(Status::Skipped, None, message);
            self.observer.finished(n, &self.dag.nodes[n].label, &result);
            results[n] = Some(result);
        }
    }
}

/// A capture that the store could not take (a full disk, a failing store) is written beside the
/// pipeline as plain files, `partial-captures/STAGE-UNIXTIME/PORT/…`, so nothing measured is lost;
/// returns the sentence that says where (or that this failed too).
fn rescue_capture(node: &Node, artifacts: &BTreeMap<String, Artifact>) -> String {
    let stamp = unix_now() as u64;
    let dir = node.pipeline.dir.join("partial-captures").join(format!("{}-{stamp}", node.label));
    let write = || -> std::io::Result<usize> {
        let mut written = 0;
        for (port, artifact) in artifacts {
            for (name, bytes) in &artifact.files {
                let relative = Path::new(name);
                if relative.components().any(|c| !matches!(c, std::path::Component::Normal(_))) {
                    continue;
                }
                let path = dir.join(port).join(relative);
                std::fs::create_dir_all(path.parent().expect("a file under the rescue directory"))?;
                std::fs::write(&path, bytes.as_bytes())?;
                written += 1;
            }
        }
        Ok(written)
    };
    match write() {
        Ok(files) => format!(
            "its {files} files are kept in {} (free space in the store, then replay them with device = \"replay\")",
            dir.display()
        ),
        Err(e) => format!("saving its files to {} failed too: {e}", dir.display()),
    }
}

/// A stage's key and the fingerprints that went into it (recorded, so `plan` can say which
/// changed).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Keyed {
    pub key: String,
    /// The kind's code fingerprint; `None` for a hardware capture.
    pub code: Option<String>,
    /// The hash of the files read outside the store, for kinds that read any.
    pub content: Option<String>,
}

/// The key of a node given its inputs' content. Files a stage reads outside the store are
/// hashed through `file_cache` (safe to share between threads).
pub fn node_key(node: &Node, inputs: &[(String, ObjectRef)], file_cache: &FileCache) -> Result<Keyed, String> {
    let stage = node.stage();
    let content = match &stage.content_files {
        Some(files) => Some(
            file_source::content_hash(files, file_cache)
                .map_err(|e| format!("{e}; check the files stage `{}` reads", node.label))?,
        ),
        None => None,
    };
    let fingerprint = stage.kind.code_fingerprint().to_string();
    let (device, code) = match &stage.role {
        Role::Source { device, simulated } => (Some(device.as_str()), simulated.then_some(fingerprint)),
        Role::Pure => (None, Some(fingerprint)),
    };
    let inputs: Vec<(String, String)> = inputs.iter().map(|(p, r)| (p.clone(), r.hash.clone())).collect();
    let key = stage_key(&KeyInputs {
        kind: stage.kind.kind(),
        version: stage.kind.version(),
        params: &stage.params_json,
        inputs: &inputs,
        device,
        content: content.as_deref(),
        code: code.as_deref(),
    });
    Ok(Keyed { key, code, content })
}

/// A cached result, its objects verified (a stat each when verified before; see
/// `Store::verify_object`). A corrupt object is quarantined on the way: a pure stage is then
/// computed again, a capture is reported lost with the command that takes it again.
fn lookup(store: &Store, node: &Node, key: &str, recapture: bool) -> Lookup {
    match node.stage().role {
        _ if recapture => Lookup::Miss,
        Role::Pure => match store.get_action_proven(key) {
            Ok(Some((record, stamp))) => match store.verify_outputs(&record) {
                Ok(()) => Lookup::Hit(Box::new(record), stamp),
                Err(e) => {
                    if matches!(e, StoreError::Corrupt { .. }) {
                        tracing::warn!("stage `{}`: {e}; computing it again", node.label);
                    }
                    Lookup::Miss
                }
            },
            Ok(None) => Lookup::Miss,
            Err(e) => {
                tracing::warn!("stage `{}`: {e}; computing it again", node.label);
                Lookup::Miss
            }
        },
        Role::Source { .. } => match store.latest_capture_proven(key) {
            Ok(Some((capture, stamp))) => match store.verify_outputs(&capture.action) {
                Ok(()) => Lookup::Hit(Box::new(capture.action), stamp),
                Err(e) => Lookup::Lost(format!(
                    "capture {} of stage `{}` is damaged in the store ({e}). A capture cannot be recomputed: \
                     capture again with `--recapture {}`, or restore the object from a backup of the store",
                    capture.sequence, node.label, node.label
                )),
            },
            Ok(None) => Lookup::Miss,
            Err(e) => Lookup::Lost(format!(
                "{e}; move the damaged capture record aside (or restore it from a backup) and capture again with \
                 `--recapture {}`",
                node.label
            )),
        },
    }
}

/// Classifies a node without running anything (for `plan` and `graph`).
pub fn is_cached(store: &Store, node: &Node, key: &str, recapture: bool) -> Option<ActionRecord> {
    match lookup(store, node, key, recapture) {
        Lookup::Hit(record, _) => Some(*record),
        _ => None,
    }
}

pub fn cached_result(record: ActionRecord, record_stamp: Option<FileStamp>) -> NodeResult {
    NodeResult {
        status: Status::Cached,
        key: Some(record.key.clone()),
        outputs: record.outputs.clone(),
        output_bytes: record.output_bytes.clone(),
        metrics: record.metrics.clone(),
        seconds: 0.0,
        message: None,
        record: Some(record),
        record_stamp,
    }
}

pub use crate::store_output::load_artifact;

fn lock_resources(store: &Store, resources: &[String]) -> Result<Vec<pipeline_cache::LockGuard>, StoreError> {
    let mut sorted: Vec<&String> = resources.iter().collect();
    sorted.sort();
    sorted.into_iter().map(|r| store.lock_key(&format!("resource-{r}"))).collect()
}

struct StageContext<'a> {
    store: &'a Store,
    node: usize,
    observer: &'a dyn Observer,
    cancel: &'a AtomicBool,
    dir: &'a Path,
    /// Scratch directories handed out, removed when the run is over.
    scratch: Mutex<Vec<std::path::PathBuf>>,
}

impl Drop for StageContext<'_> {
    fn drop(&mut self) {
        for dir in self.scratch.get_mut().map(std::mem::take).unwrap_or_default() {
            if let Err(e) = std::fs::remove_dir_all(&dir) {
                tracing::warn!("could not remove the scratch directory {}: {e}", dir.display());
            }
        }
    }
}

impl Context for StageContext<'_> {
    fn progress(&self, done: u64, total: u64) {
        self.observer.progress(self.node, done, total);
    }
    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
    fn pipeline_dir(&self) -> &Path {
        self.dir
    }
    fn create_output(&self) -> std::io::Result<Box<dyn stage_api::OutputSink>> {
        crate::store_output::create_output(self.store)
    }
    fn scratch_dir(&self) -> std::io::Result<std::path::PathBuf> {
        let temp = self.store.temp_dir().map_err(|e| std::io::Error::other(e.to_string()))?;
        let dir = stage_api::unique_temp_path(&temp);
        std::fs::create_dir(&dir)?;
        self.scratch.lock().unwrap_or_else(|e| e.into_inner()).push(dir.clone());
        Ok(dir)
    }
}

pub fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

fn process_cpu_seconds() -> f64 {
    // Children count too: a `command` stage's work is done by its program.
    let seconds = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    [libc::RUSAGE_SELF, libc::RUSAGE_CHILDREN]
        .into_iter()
        .map(|who| {
            // SAFETY: an all-zero rusage is valid, and getrusage only writes into the struct we pass.
            let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
            unsafe { libc::getrusage(who, &mut usage) };
            seconds(usage.ru_utime) + seconds(usage.ru_stime)
        })
        .sum()
}

pub fn host_name() -> String {
    static HOST: Mutex<Option<String>> = Mutex::new(None);
    let mut cached = HOST.lock().unwrap();
    cached
        .get_or_insert_with(|| {
            let mut buffer = [0u8; 256];
            // SAFETY: the buffer outlives the call and its length is passed.
            let ok = unsafe { libc::gethostname(buffer.as_mut_ptr().cast(), buffer.len()) } == 0;
            let end = buffer.iter().position(|&b| b == 0).unwrap_or(buffer.len());
            if ok {
                String::from_utf8_lossy(&buffer[..end]).to_string()
            } else {
                "unknown".into()
            }
        })
        .clone()
}
