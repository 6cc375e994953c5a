//! Submission and completion overhead per stage under Slurm against the local executor: a sweep
//! of trivial stages (a `number` → `add` pair per point, 30 points: 60 stage runs), each run on
//! a fresh store, median of 3. Needs a cluster: `tests/slurm/cluster.sh start DIR` and the
//! `SLURM_CONF` it prints. `cargo bench --bench slurm_overhead` (`-- points=N` for more).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

const PIPELINE: &str = r#"
[stage.start]
kind = "number"
value = 0.0

[stage.total]
kind = "add"
inputs = { a = "start" }
offset = 1
"#;

/// Wall seconds and the `slurm` event of one sweep on a fresh store.
fn sweep(binary: &str, dir: &Path, values: &str, slurm: bool, round: usize) -> (f64, serde_json::Value) {
    let store = dir.join(format!("store-{slurm}-{round}"));
    let mut command = Command::new(binary);
    command.current_dir(dir).args(["sweep", "p.toml", "--json", "--set", values, "--store"]).arg(&store);
    if slurm {
        command.args(["--executor", "slurm"]);
    }
    let started = Instant::now();
    let out = command.output().unwrap();
    let seconds = started.elapsed().as_secs_f64();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let event = String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .find(|e| e["event"] == "slurm")
        .unwrap_or_default();
    (seconds, event)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    if std::env::var_os("SLURM_CONF").is_none() {
        eprintln!("no cluster: run `tests/slurm/cluster.sh start /tmp/slurm` and export the SLURM_CONF it prints");
        return;
    }
    let points: usize =
        std::env::args().find_map(|a| a.strip_prefix("points=").and_then(|v| v.parse().ok())).unwrap_or(30);
    let binary = env!("CARGO_BIN_EXE_pipeline-testkit");
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("p.toml"), PIPELINE).unwrap();
    let values = format!("start.value={}", (0..points).map(|i| i.to_string()).collect::<Vec<_>>().join(","));
    let stages = 2 * points;
    let local = median((0..3).map(|r| sweep(binary, dir.path(), &values, false, r).0).collect());
    let runs: Vec<(f64, serde_json::Value)> = (0..3).map(|r| sweep(binary, dir.path(), &values, true, r)).collect();
    let slurm = median(runs.iter().map(|r| r.0).collect());
    let event = &runs[runs.len() / 2].1;
    let submitted = event["submitted"].as_f64().unwrap_or(0.0);
    println!("{stages} stage runs ({points} points), median of 3, fresh store each:");
    println!("  local executor: {local:.2} s ({:.1} ms per stage)", local * 1e3 / stages as f64);
    println!("  slurm executor: {slurm:.2} s ({:.1} ms per stage)", slurm * 1e3 / stages as f64);
    println!(
        "  overhead: {:.0} ms per stage; {submitted} jobs, sbatch {:.1} ms each, {} status queries ({:.1} ms each)",
        (slurm - local) * 1e3 / stages as f64,
        event["sbatch_seconds"].as_f64().unwrap_or(0.0) * 1e3 / submitted.max(1.0),
        event["status_queries"],
        event["status_seconds"].as_f64().unwrap_or(0.0) * 1e3
            / event["status_queries"].as_f64().unwrap_or(1.0).max(1.0),
    );
}
