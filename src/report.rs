//! How a run is shown: a live display on a terminal, `tracing` lines otherwise, and with `--json`
//! one JSON object per finished stage on stdout.

use crate::executor::{NodeResult, Observer, Status};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::sync::Mutex;
use std::time::Instant;

pub struct Reporter {
    json: bool,
    kinds: Vec<String>,
    live: Option<Live>,
    started: Instant,
}

struct Live {
    multi: MultiProgress,
    overall: ProgressBar,
    running: Mutex<BTreeMap<usize, ProgressBar>>,
}

impl Reporter {
    /// `kinds[n]` names the kind of node `n` (for the JSON events).
    pub fn new(json: bool, kinds: Vec<String>) -> Reporter {
        let live = std::io::stderr().is_terminal().then(|| {
            let multi = MultiProgress::with_draw_target(ProgressDrawTarget::stderr_with_hz(10));
            let overall = multi.add(ProgressBar::new(kinds.len() as u64));
            overall.set_style(
                ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} stages {msg}")
                    .expect("valid template"),
            );
            overall.enable_steady_tick(std::time::Duration::from_millis(100));
            Live { multi, overall, running: Mutex::new(BTreeMap::new()) }
        });
        Reporter { json, kinds, live, started: Instant::now() }
    }

    pub fn elapsed(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    pub fn finish(&self) {
        if let Some(live) = &self.live {
            live.overall.finish_and_clear();
        }
    }

    /// Prints a line without tearing the live display.
    pub fn println(&self, line: &str) {
        match &self.live {
            Some(live) => live.multi.suspend(|| eprintln!("{line}")),
            None => eprintln!("{line}"),
        }
    }
}

impl Observer for Reporter {
    fn started(&self, node: usize, label: &str) {
        match &self.live {
            Some(live) => {
                let bar = live.multi.add(ProgressBar::new(0));
                bar.set_style(
                    ProgressStyle::with_template("  {prefix:20} {bar:25} {pos}/{len} {elapsed}")
                        .expect("valid template"),
                );
                bar.set_prefix(label.to_string());
                live.running.lock().unwrap().insert(node, bar);
            }
            None => tracing::info!(stage = label, "started"),
        }
    }

    fn progress(&self, node: usize, done: u64, total: u64) {
        if let Some(live) = &self.live {
            if let Some(bar) = live.running.lock().unwrap().get(&node) {
                bar.set_length(total);
                bar.set_position(done);
            }
        }
    }

    fn finished(&self, node: usize, label: &str, result: &NodeResult) {
        let event = self.json.then(|| stage_event(label, &self.kinds[node], result).to_string());
        let text = match &result.message {
            Some(message) => format!("{} {label}: {message}", result.status.as_str()),
            None => format!("{} {label} ({:.2} s)", result.status.as_str(), result.seconds),
        };
        self.report(node, label, (result.status, result.seconds), &text, event.as_deref(), result.warnings());
    }
}

impl Reporter {
    /// Reports a stage a run stamp found up to date exactly as a cached result is reported:
    /// `event` is the stage's JSON event as the run that wrote the stamp made it.
    pub fn replay_cached(&self, node: usize, label: &str, event: &str, warnings: &[String]) {
        let text = format!("cached {label} (0.00 s)");
        self.report(node, label, (Status::Cached, 0.0), &text, self.json.then_some(event), warnings);
    }

    /// `(status, seconds)` of the result; `event` is printed when given (`--json`).
    fn report(
        &self,
        node: usize,
        label: &str,
        (status, seconds): (Status, f64),
        text: &str,
        event: Option<&str>,
        warnings: &[String],
    ) {
        if let Some(line) = event {
            let mut stdout = std::io::stdout().lock();
            let _ = writeln!(stdout, "{line}");
            let _ = stdout.flush();
        }
        for warning in warnings.iter().map(|w| format!("warning: stage `{label}`: {w}")) {
            match &self.live {
                Some(live) => live.multi.suspend(|| eprintln!("{warning}")),
                None => tracing::warn!(stage = label, "{warning}"),
            }
        }
        match &self.live {
            Some(live) => {
                if let Some(bar) = live.running.lock().unwrap().remove(&node) {
                    bar.finish_and_clear();
                    live.multi.remove(&bar);
                }
                live.overall.inc(1);
                if status != Status::Cached {
                    live.multi.suspend(|| eprintln!("{text}"));
                }
            }
            None => match status {
                Status::Failed => tracing::error!(stage = label, "{text}"),
                Status::Skipped => tracing::warn!(stage = label, "{text}"),
                Status::Ran => tracing::info!(stage = label, seconds, "ran"),
                Status::Cached => tracing::debug!(stage = label, "cached"),
            },
        }
    }
}

pub fn metrics_json(result: &NodeResult) -> Value {
    let metrics: serde_json::Map<String, Value> = result
        .metrics
        .iter()
        .map(|(k, v)| (k.clone(), serde_json::Number::from_f64(v.0).map_or(Value::Null, Value::Number)))
        .collect();
    Value::Object(metrics)
}

pub fn stage_event(label: &str, kind: &str, result: &NodeResult) -> Value {
    let outputs: serde_json::Map<String, Value> = result
        .outputs
        .iter()
        .map(|(port, r)| {
            let bytes = result.output_bytes.get(port).copied().unwrap_or(r.bytes);
            (port.clone(), json!({"hash": r.hash, "bytes": bytes}))
        })
        .collect();
    let mut event = json!({
        "event": "stage",
        "stage": label,
        "kind": kind,
        "key": result.key,
        "status": result.status.as_str(),
        "seconds": result.seconds,
        "metrics": metrics_json(result),
        "outputs": outputs,
    });
    if let Some(message) = &result.message {
        event["message"] = json!(message);
    }
    if !result.warnings().is_empty() {
        event["warnings"] = json!(result.warnings());
    }
    // What the stage's run took when it ran (for a cached stage, the run that made it).
    if let Some(record) = &result.record {
        event["wall_seconds"] = json!(record.provenance.wall_seconds);
        event["cpu_seconds"] = json!(record.provenance.cpu_seconds);
        event["kind_version"] = json!(record.kind_version);
        if let Some(code) = &record.code {
            event["code"] = json!(code);
        }
    }
    event
}

#[derive(Debug, Default, Clone, Copy)]
pub struct Summary {
    pub ran: usize,
    pub cached: usize,
    pub failed: usize,
    pub skipped: usize,
}

impl Summary {
    pub fn of<'a>(results: impl IntoIterator<Item = &'a NodeResult>) -> Summary {
        let mut s = Summary::default();
        for r in results {
            match r.status {
                Status::Ran => s.ran += 1,
                Status::Cached => s.cached += 1,
                Status::Failed => s.failed += 1,
                Status::Skipped => s.skipped += 1,
            }
        }
        s
    }

    pub fn json(&self, seconds: f64) -> Value {
        json!({"event": "summary", "ran": self.ran, "cached": self.cached, "failed": self.failed,
               "skipped": self.skipped, "seconds": seconds})
    }
}
