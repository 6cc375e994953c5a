//! What a trivial `command` stage costs beyond its program: N stages running `true` (distinct
//! params, so distinct keys) on a fresh store with `--jobs 1`, against one such stage, against
//! starting `true` directly. Per stage: (T(N) − T(1)) / (N − 1); overhead: that minus the direct
//! start. Median of 5 rounds. `cargo bench --bench command_overhead` (`-- stages=N`).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

fn pipeline(stages: usize) -> String {
    (0..stages)
        .map(|k| {
            format!(
                "[stage.s{k}]\nkind = \"command\"\nrun = [\"true\"]\nparams = {{ k = {k} }}\noutputs = [\"out\"]\n\n"
            )
        })
        .collect()
}

fn run_seconds(binary: &str, dir: &Path, file: &str, round: usize) -> f64 {
    let store = dir.join(format!("store-{file}-{round}"));
    let started = Instant::now();
    let out = Command::new(binary)
        .current_dir(dir)
        .args(["run", file, "--jobs", "1", "--store"])
        .arg(&store)
        .output()
        .unwrap();
    let seconds = started.elapsed().as_secs_f64();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    seconds
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let stages: usize =
        std::env::args().find_map(|a| a.strip_prefix("stages=").and_then(|v| v.parse().ok())).unwrap_or(40);
    let binary = env!("CARGO_BIN_EXE_pipeline-testkit");
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("many.toml"), pipeline(stages)).unwrap();
    std::fs::write(dir.path().join("one.toml"), pipeline(1)).unwrap();
    let mut per_stage = vec![];
    let mut direct = vec![];
    for round in 0..5 {
        let many = run_seconds(binary, dir.path(), "many.toml", round);
        let one = run_seconds(binary, dir.path(), "one.toml", round);
        per_stage.push((many - one) / (stages - 1) as f64);
        let started = Instant::now();
        for _ in 0..stages {
            assert!(Command::new("true").status().unwrap().success());
        }
        direct.push(started.elapsed().as_secs_f64() / stages as f64);
    }
    let (stage, spawn) = (median(per_stage), median(direct));
    println!("command stage running `true`, {stages} stages, --jobs 1, fresh store, median of 5:");
    println!("  per stage                {:6.2} ms", stage * 1e3);
    println!("  `true` started directly  {:6.2} ms", spawn * 1e3);
    println!("  overhead of the stage    {:6.2} ms (target < 5 ms)", (stage - spawn) * 1e3);
}
