//! `pipeline check`: recompute cached pure stages in a scratch store and compare their output
//! hashes with the store's (Nix's `--check`). A difference means the stage is not deterministic,
//! or the cache served a stale result (a key that missed something its output depends on).

use crate::executor::{load_artifact, Dag};
use crate::invocation::{last_run, load, open_store, Failure, Target};
use crate::plan::{evaluate, Verdict};
use pipeline_cache::{ActionRecord, ObjectRef, Store};
use stage_api::{Context, Inputs, Registry, Role};
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

/// A file whose hash differs: (name, stored hash, recomputed hash); `None` where it is absent.
pub type FileDifference = (String, Option<String>, Option<String>);

/// What one stage's check found.
pub enum Outcome {
    Same,
    /// Output port → the files whose hashes differ.
    Differs(BTreeMap<String, Vec<FileDifference>>),
    Failed(String),
}

struct CheckContext<'a> {
    scratch: &'a Store,
    dir: &'a Path,
    cancel: &'a AtomicBool,
}

impl Context for CheckContext<'_> {
    fn progress(&self, _done: u64, _total: u64) {}
    fn cancelled(&self) -> bool {
        self.cancel.load(Ordering::Relaxed)
    }
    fn pipeline_dir(&self) -> &Path {
        self.dir
    }
    fn create_output(&self) -> std::io::Result<Box<dyn stage_api::OutputSink>> {
        crate::store_output::create_output(self.scratch)
    }
}

pub fn check(target: &Target, stages: &[String], registry: &Registry) -> Result<ExitCode, Failure> {
    let pipeline = Arc::new(load(target, registry)?);
    crate::invocation::check_stage_names(&pipeline, stages, "check")?;
    for name in stages {
        let stage = &pipeline.stages[pipeline.stage_index(name).expect("checked")];
        if matches!(stage.role, Role::Source { .. }) {
            return Err(Failure::Config(crate::diagnostics::ConfigError::plain(
                format!("stage `{name}` is a source: a capture is a recorded fact and cannot be recomputed to compare"),
                "check the pure stages that use it; `pipeline fsck` verifies the capture's objects",
            )));
        }
    }
    let store = open_store(target, &pipeline)?;
    let _lock = store.lock_store(false)?;
    let previous = last_run(&store, &pipeline)?;
    let dag = Dag::from_pipeline(pipeline.clone());
    let evaluations = evaluate(&store, &dag, previous.as_ref(), &BTreeSet::new());
    // Which stages to check, and whether each is cached: a named stage that is not cached is an
    // error before anything is recomputed.
    let mut selected = vec![];
    let mut unchecked = vec![];
    for &n in &dag.order {
        let node = &dag.nodes[n];
        let wanted = if stages.is_empty() { node.stage().role == Role::Pure } else { stages.contains(&node.label) };
        match evaluations[n].record.as_ref().filter(|_| evaluations[n].verdict == Verdict::Cached) {
            Some(record) if wanted => selected.push((n, record)),
            None if wanted => unchecked.push(node.label.clone()),
            _ => {}
        }
    }
    if !stages.is_empty() && !unchecked.is_empty() {
        let names = unchecked.iter().map(|s| format!("`{s}`")).collect::<Vec<_>>().join(", ");
        return Err(Failure::Runtime(format!(
            "{names} not checked: not cached for this configuration; run `pipeline run {}` first",
            target.file.display()
        )));
    }
    let scratch_root = store.root().join("scratch").join(format!("check-{}", std::process::id()));
    let scratch = Store::open(&scratch_root)?;
    let cancel = AtomicBool::new(false);
    let mut differing = 0;
    let checked = selected.len();
    for (n, record) in selected {
        let node = &dag.nodes[n];
        let inputs = node
            .deps
            .iter()
            .map(|(port, d, from_port)| {
                let output = evaluations[*d].record.as_ref().and_then(|r| r.outputs.get(from_port));
                (port.clone(), output.cloned().expect("a cached stage's inputs are cached"))
            })
            .collect::<Vec<_>>();
        let ctx = CheckContext { scratch: &scratch, dir: &node.pipeline.dir, cancel: &cancel };
        match recompute(&store, &scratch, node, record, &inputs, &ctx) {
            Outcome::Same => println!("{}: same output", node.label),
            Outcome::Differs(ports) => {
                differing += 1;
                println!("{}: DIFFERS from the stored result (key {})", node.label, record.key);
                for (port, files) in ports {
                    for (name, stored, now) in files {
                        let show =
                            |h: &Option<String>| h.as_deref().map_or("(none)".to_string(), |h| h[..16].to_string());
                        println!("  {port}/{name}: stored {} recomputed {}", show(&stored), show(&now));
                    }
                }
            }
            Outcome::Failed(message) => {
                differing += 1;
                println!("{}: recomputing failed: {message}", node.label);
            }
        }
    }
    if !unchecked.is_empty() {
        println!("not cached, not checked: {}", unchecked.join(", "));
    }
    if differing == 0 {
        let _ = std::fs::remove_dir_all(&scratch_root);
        println!("{checked} stages recomputed: every output is identical to the stored one");
        return Ok(ExitCode::SUCCESS);
    }
    eprintln!(
        "error: {differing} of {checked} stages did not reproduce their stored output (non-determinism, or a stale \
         cache). The recomputed objects are in {}; `pipeline run --force STAGE` replaces a stored result",
        scratch_root.display()
    );
    Ok(ExitCode::from(1))
}

fn recompute(
    store: &Store,
    scratch: &Store,
    node: &crate::executor::Node,
    record: &ActionRecord,
    inputs: &[(String, ObjectRef)],
    ctx: &CheckContext,
) -> Outcome {
    let stage = node.stage();
    let mut artifacts = BTreeMap::new();
    for (port, reference) in inputs {
        match load_artifact(store, reference) {
            Ok(artifact) => {
                artifacts.insert(port.clone(), artifact);
            }
            Err(e) => return Outcome::Failed(format!("input `{port}`: {e}")),
        }
    }
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        stage.kind.run(&stage.params, &Inputs { artifacts }, ctx)
    }));
    let outputs = match run {
        Ok(Ok(outputs)) => outputs,
        Ok(Err(e)) => return Outcome::Failed(e.to_string()),
        Err(_) => return Outcome::Failed("the stage panicked".into()),
    };
    let mut differences = BTreeMap::new();
    for (port, stored) in &record.outputs {
        let Some(artifact) = outputs.artifacts.get(port) else {
            return Outcome::Failed(format!("no output `{port}`"));
        };
        let (tree_ref, tree) = match scratch.put_tree(&artifact.artifact_type, crate::store_output::contents(artifact))
        {
            Ok(t) => t,
            Err(e) => return Outcome::Failed(e.to_string()),
        };
        if tree_ref.hash == stored.hash {
            continue;
        }
        let stored_files = match store.get_tree(stored) {
            Ok(t) => t.files,
            Err(e) => return Outcome::Failed(e.to_string()),
        };
        let names: BTreeSet<&String> = stored_files.keys().chain(tree.files.keys()).collect();
        let diff: Vec<_> = names
            .into_iter()
            .filter_map(|name| {
                let before = stored_files.get(name).map(|r| r.hash.clone());
                let after = tree.files.get(name).map(|r| r.hash.clone());
                (before != after).then(|| (name.clone(), before, after))
            })
            .collect();
        differences.insert(port.clone(), diff);
    }
    if differences.is_empty() {
        Outcome::Same
    } else {
        Outcome::Differs(differences)
    }
}
