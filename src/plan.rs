//! What a run would do and why, computed without running anything: for each stage, cached or
//! will run, with the reasons found by comparing against the last run of the same file.

use crate::executor::{is_cached, node_key, Dag, Keyed};
use pipeline_cache::{ActionRecord, ObjectRef, RunRecord, RunStage, Store};
use std::collections::{BTreeMap, BTreeSet};

#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    Cached,
    WillRun,
    /// Depends on a stage that will run; runs unless that stage reproduces its output.
    Depends,
    /// Its key cannot be computed (e.g. an input file is missing).
    Error,
}

impl Verdict {
    pub fn as_str(&self) -> &'static str {
        match self {
            Verdict::Cached => "cached",
            Verdict::WillRun => "will run",
            Verdict::Depends => "may run",
            Verdict::Error => "error",
        }
    }
}

pub struct Evaluation {
    pub verdict: Verdict,
    pub key: Option<String>,
    pub record: Option<ActionRecord>,
    pub reasons: Vec<Reason>,
}

/// Why a stage will run (or may): each difference from the last run of the same file, as
/// cargo's `DirtyReason` does for its units. Rendered to text in one place, `Display`.
#[derive(Debug, Clone, PartialEq)]
pub enum Reason {
    NeverRun,
    /// `--recapture` (a source) or `--force` (a pure stage).
    RecomputeAsked {
        source: bool,
    },
    KindChanged {
        from: String,
        to: String,
    },
    VersionBumped {
        from: u32,
        to: u32,
    },
    /// The code fingerprint of the kind (its module or anything it uses) changed.
    CodeChanged {
        kind: String,
    },
    ParamChanged {
        name: String,
        from: Option<serde_json::Value>,
        to: Option<serde_json::Value>,
    },
    InputChanged {
        port: String,
    },
    /// The files a stage reads outside the store changed.
    ContentChanged {
        stage_kind: String,
    },
    /// Same key as last time, but its objects are gone (collected, or quarantined as corrupt).
    OutputsGone,
    WaitsFor {
        stages: Vec<String>,
    },
    /// The key differs and none of the recorded parts explains it (a record of an older tool).
    KeyChanged,
    CannotKey {
        message: String,
    },
}

impl std::fmt::Display for Reason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let show = |v: &Option<serde_json::Value>| v.as_ref().map_or("(unset)".to_string(), |v| v.to_string());
        match self {
            Reason::NeverRun => write!(f, "never run"),
            Reason::RecomputeAsked { source: true } => write!(f, "recapture asked (--recapture)"),
            Reason::RecomputeAsked { source: false } => write!(f, "recomputation asked (--force)"),
            Reason::KindChanged { from, to } => write!(f, "kind changed from `{from}` to `{to}`"),
            Reason::VersionBumped { from, to } => write!(f, "kind version bumped from {from} to {to}"),
            Reason::CodeChanged { kind } => write!(f, "code of `{kind}` changed (its module or one it uses)"),
            Reason::ParamChanged { name, from, to } => {
                write!(f, "parameter `{name}` changed from {} to {}", show(from), show(to))
            }
            Reason::InputChanged { port } => write!(f, "input `{port}` changed"),
            Reason::ContentChanged { stage_kind } if stage_kind == crate::file_source::KIND => {
                write!(f, "the content of `path` changed")
            }
            Reason::ContentChanged { .. } => write!(f, "the files it reads changed"),
            Reason::OutputsGone => {
                write!(f, "its outputs are no longer in the store (collected, or corrupt and quarantined)")
            }
            Reason::WaitsFor { stages } => write!(
                f,
                "waits for {}, which will run; skipped if it reproduces identical output (early cutoff)",
                stages.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(", ")
            ),
            Reason::KeyChanged => write!(f, "its key changed"),
            Reason::CannotKey { message } => write!(f, "{message}"),
        }
    }
}

/// Reasons as one line of text.
pub fn reasons_text(reasons: &[Reason]) -> String {
    reasons.iter().map(Reason::to_string).collect::<Vec<_>>().join("; ")
}

pub fn evaluate(
    store: &Store,
    dag: &Dag,
    last_run: Option<&RunRecord>,
    recapture: &BTreeSet<String>,
) -> Vec<Evaluation> {
    let file_cache = store.file_cache();
    let mut evaluations: Vec<Option<Evaluation>> = (0..dag.nodes.len()).map(|_| None).collect();
    for &n in &dag.order {
        let node = &dag.nodes[n];
        let previous = last_run.and_then(|r| r.stages.get(&node.label));
        let mut reasons = changes_since(node, previous);
        let mut inputs: Vec<(String, ObjectRef)> = vec![];
        let mut waiting_on = vec![];
        for (port, d, from_port) in &node.deps {
            match evaluations[*d].as_ref().and_then(|e| e.record.as_ref()).and_then(|r| r.outputs.get(from_port)) {
                Some(output) => inputs.push((port.clone(), output.clone())),
                None => waiting_on.push(dag.nodes[*d].label.clone()),
            }
        }
        let evaluation = if !waiting_on.is_empty() {
            reasons.push(Reason::WaitsFor { stages: waiting_on });
            Evaluation { verdict: Verdict::Depends, key: None, record: None, reasons }
        } else {
            match node_key(node, &inputs, &file_cache) {
                Err(message) => Evaluation {
                    verdict: Verdict::Error,
                    key: None,
                    record: None,
                    reasons: vec![Reason::CannotKey { message }],
                },
                Ok(keyed) => {
                    let recapture_asked = recapture.contains(&node.label);
                    match is_cached(store, node, &keyed.key, recapture_asked) {
                        Some(record) => Evaluation {
                            verdict: Verdict::Cached,
                            key: Some(keyed.key),
                            record: Some(record),
                            reasons: vec![],
                        },
                        None => {
                            if recapture_asked {
                                let source = matches!(node.stage().role, stage_api::Role::Source { .. });
                                reasons.insert(0, Reason::RecomputeAsked { source });
                            }
                            explain_miss(&mut reasons, node, previous, &inputs, &keyed);
                            Evaluation { verdict: Verdict::WillRun, key: Some(keyed.key), record: None, reasons }
                        }
                    }
                }
            }
        };
        evaluations[n] = Some(evaluation);
    }
    let _ = file_cache.save();
    store.save_stamp_caches();
    evaluations.into_iter().map(|e| e.expect("every node evaluated in order")).collect()
}

/// What node `n`, which will run, would do with its stored inputs, in its kind's words (`plan`
/// only: the other commands that evaluate a DAG need no input loaded). None when the kind says
/// nothing or an input is not stored.
pub fn preview(store: &Store, dag: &Dag, evaluations: &[Evaluation], n: usize) -> Option<String> {
    let node = &dag.nodes[n];
    let mut artifacts = BTreeMap::new();
    for (port, d, from_port) in &node.deps {
        let object = evaluations[*d].record.as_ref()?.outputs.get(from_port)?;
        artifacts.insert(port.clone(), crate::store_output::load_artifact(store, object).ok()?);
    }
    let stage = node.stage();
    stage.kind.preview(&stage.params, &stage_api::Inputs { artifacts })
}

/// Differences of kind, version, code and parameters against the previous run.
fn changes_since(node: &crate::executor::Node, previous: Option<&RunStage>) -> Vec<Reason> {
    let stage = node.stage();
    let Some(previous) = previous else { return vec![] };
    let mut reasons = vec![];
    if previous.kind != stage.kind.kind() {
        reasons.push(Reason::KindChanged { from: previous.kind.clone(), to: stage.kind.kind().to_string() });
    } else if previous.kind_version != stage.kind.version() {
        reasons.push(Reason::VersionBumped { from: previous.kind_version, to: stage.kind.version() });
    }
    let code_keyed = match &stage.role {
        stage_api::Role::Pure => true,
        stage_api::Role::Source { simulated, .. } => *simulated,
    };
    let code_changed = previous.code.as_deref().is_some_and(|c| c != stage.kind.code_fingerprint());
    if previous.kind == stage.kind.kind() && code_keyed && code_changed {
        reasons.push(Reason::CodeChanged { kind: stage.kind.kind().to_string() });
    }
    let empty = serde_json::Map::new();
    let old = previous.params.as_object().unwrap_or(&empty);
    let new = stage.params_json.as_object().unwrap_or(&empty);
    let names: BTreeSet<&String> = old.keys().chain(new.keys()).collect();
    for name in names {
        let (before, after) = (old.get(name), new.get(name));
        if before != after {
            reasons.push(Reason::ParamChanged { name: name.clone(), from: before.cloned(), to: after.cloned() });
        }
    }
    reasons
}

fn explain_miss(
    reasons: &mut Vec<Reason>,
    node: &crate::executor::Node,
    previous: Option<&RunStage>,
    inputs: &[(String, ObjectRef)],
    keyed: &Keyed,
) {
    let Some(previous) = previous else {
        if reasons.is_empty() {
            reasons.push(Reason::NeverRun);
        }
        return;
    };
    for (port, output) in inputs {
        if previous.inputs.get(port) != Some(&output.hash) {
            reasons.push(Reason::InputChanged { port: port.clone() });
        }
    }
    if keyed.content.is_some() && previous.content.as_ref().is_none_or(|c| Some(c) != keyed.content.as_ref()) {
        reasons.push(Reason::ContentChanged { stage_kind: node.stage().kind.kind().to_string() });
    }
    if reasons.is_empty() {
        reasons.push(if previous.key == keyed.key { Reason::OutputsGone } else { Reason::KeyChanged });
    }
}

/// The run record entry for a finished stage.
pub fn run_stage(node: &crate::executor::Node, record: &ActionRecord) -> RunStage {
    let stage = node.stage();
    RunStage {
        key: record.key.clone(),
        kind: stage.kind.kind().to_string(),
        kind_version: stage.kind.version(),
        params: stage.params_json.clone(),
        inputs: record.inputs.iter().cloned().collect::<BTreeMap<_, _>>(),
        outputs: record.outputs.clone(),
        code: record.code.clone(),
        content: record.content.clone(),
    }
}
