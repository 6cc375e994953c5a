//! What a run would do and why, computed without running anything: for each stage, cached or
//! will run, with the reasons found by comparing against the last run of the same file.

use crate::executor::{is_cached, node_key, Dag};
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
    pub reasons: Vec<String>,
}

pub fn evaluate(
    store: &Store,
    dag: &Dag,
    last_run: Option<&RunRecord>,
    recapture: &BTreeSet<String>,
) -> Vec<Evaluation> {
    let mut file_cache = store.file_cache();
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
            reasons.push(format!(
                "waits for {}, which will run; skipped if it reproduces identical output (early cutoff)",
                waiting_on.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(", ")
            ));
            Evaluation { verdict: Verdict::Depends, key: None, record: None, reasons }
        } else {
            match node_key(node, &inputs, &mut file_cache) {
                Err(message) => Evaluation { verdict: Verdict::Error, key: None, record: None, reasons: vec![message] },
                Ok(key) => {
                    let recapture_asked = recapture.contains(&node.label);
                    match is_cached(store, node, &key, recapture_asked) {
                        Some(record) => Evaluation {
                            verdict: Verdict::Cached,
                            key: Some(key),
                            record: Some(record),
                            reasons: vec![],
                        },
                        None => {
                            if recapture_asked {
                                reasons.insert(0, "recapture asked (--recapture)".into());
                            }
                            explain_miss(&mut reasons, node, previous, &inputs, &key);
                            Evaluation { verdict: Verdict::WillRun, key: Some(key), record: None, reasons }
                        }
                    }
                }
            }
        };
        evaluations[n] = Some(evaluation);
    }
    evaluations.into_iter().map(|e| e.expect("every node evaluated in order")).collect()
}

/// Differences of kind version and parameters against the previous run.
fn changes_since(node: &crate::executor::Node, previous: Option<&RunStage>) -> Vec<String> {
    let stage = node.stage();
    let Some(previous) = previous else { return vec![] };
    let mut reasons = vec![];
    if previous.kind != stage.kind.kind() {
        reasons.push(format!("kind changed from `{}` to `{}`", previous.kind, stage.kind.kind()));
    } else if previous.kind_version != stage.kind.version() {
        reasons.push(format!("kind version bumped from {} to {}", previous.kind_version, stage.kind.version()));
    }
    let empty = serde_json::Map::new();
    let old = previous.params.as_object().unwrap_or(&empty);
    let new = stage.params_json.as_object().unwrap_or(&empty);
    let names: BTreeSet<&String> = old.keys().chain(new.keys()).collect();
    for name in names {
        let (before, after) = (old.get(name), new.get(name));
        if before != after {
            let show = |v: Option<&serde_json::Value>| v.map_or("(unset)".to_string(), |v| v.to_string());
            reasons.push(format!("parameter `{name}` changed from {} to {}", show(before), show(after)));
        }
    }
    reasons
}

fn explain_miss(
    reasons: &mut Vec<String>,
    node: &crate::executor::Node,
    previous: Option<&RunStage>,
    inputs: &[(String, ObjectRef)],
    key: &str,
) {
    let Some(previous) = previous else {
        if reasons.is_empty() {
            reasons.push("never run".into());
        }
        return;
    };
    for (port, output) in inputs {
        if previous.inputs.get(port) != Some(&output.hash) {
            reasons.push(format!("input `{port}` changed"));
        }
    }
    if reasons.is_empty() {
        if previous.key == key {
            reasons.push("its outputs are no longer in the store (collected, or corrupt and quarantined)".into());
        } else if node.stage().kind.kind() == crate::file_source::KIND {
            reasons.push("the content of `path` changed".into());
        } else {
            reasons.push("its key changed".into());
        }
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
    }
}
