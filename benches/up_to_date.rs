//! The up-to-date check: `pipeline run` on DAGs of trivial stages with everything cached, as a
//! whole process (start-up, parse, key computation, cache lookups, run record), the way a user
//! meets it. Prints the median of repeated runs and the cost per stage, answered by the run
//! stamp the previous no-op run left, and without one (the ordinary path, which writes it).
//!
//! `cargo bench --bench up_to_date` (add `-- quick` for fewer sizes).

use std::path::Path;
use std::process::Command;
use std::time::Instant;

fn file_stages(dir: &Path, count: usize) -> String {
    let inputs = dir.join("inputs");
    std::fs::create_dir_all(&inputs).unwrap();
    let mut text = String::from("[pipeline]\nname = \"files\"\n");
    for i in 0..count {
        std::fs::write(inputs.join(format!("{i}.txt")), format!("input {i}\n")).unwrap();
        text += &format!("\n[stage.f{i}]\nkind = \"file\"\npath = \"inputs/{i}.txt\"\n");
    }
    text
}

/// A chain-and-fan DAG of `number`/`add` stages: every `add` reads the previous stage.
fn compute_stages(count: usize) -> String {
    let mut text = String::from("[pipeline]\nname = \"compute\"\n\n[stage.s0]\nkind = \"number\"\nvalue = 1\n");
    for i in 1..count {
        text += &format!("\n[stage.s{i}]\nkind = \"add\"\ninputs = {{ a = \"s{}\" }}\noffset = 1\n", i - 1);
    }
    text
}

/// Median seconds of a no-op run: (with the last no-op run's stamp, without any stamp), the
/// two kinds of run alternated.
fn median_seconds(binary: &str, dir: &Path, repeats: usize) -> (f64, f64) {
    let run = || {
        let out = Command::new(binary).args(["run", "p.toml", "--jobs", "2"]).current_dir(dir).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    };
    run(); // populate the store
           // Inputs and objects changed within one timestamp tick of being hashed are not trusted by
           // their stamps (git's racy-clean rule): a user's inputs are older than that.
    std::thread::sleep(std::time::Duration::from_secs_f64(
        pipeline_cache::TIMESTAMP_GRANULARITY_NS as f64 * 1e-9 + 0.1,
    ));
    run(); // warm the file cache, the verified stamps and the page cache; writes the run stamp
    let stamps = dir.join(".pipeline/run-stamps");
    let (mut stamped, mut ordinary) = (vec![], vec![]);
    for _ in 0..repeats {
        let start = Instant::now();
        run();
        stamped.push(start.elapsed().as_secs_f64());
        std::fs::remove_dir_all(&stamps).unwrap();
        let start = Instant::now();
        run(); // the ordinary path, which writes the stamp again
        ordinary.push(start.elapsed().as_secs_f64());
    }
    for times in [&mut stamped, &mut ordinary] {
        times.sort_by(f64::total_cmp);
    }
    (stamped[repeats / 2], ordinary[repeats / 2])
}

fn main() {
    let quick = std::env::args().any(|a| a == "quick");
    let binary = env!("CARGO_BIN_EXE_pipeline-testkit");
    let sizes: &[usize] = if quick { &[10, 100, 2000] } else { &[10, 100, 1000, 2000, 10000] };
    println!("| DAG | stages | median wall (ms) | per stage (µs) | without a run stamp (ms) |");
    println!("|---|---:|---:|---:|---:|");
    for (label, build) in [("file", 0), ("number→add chain", 1)] {
        for &count in sizes {
            let dir = tempfile::tempdir().unwrap();
            let text = if build == 0 { file_stages(dir.path(), count) } else { compute_stages(count) };
            std::fs::write(dir.path().join("p.toml"), text).unwrap();
            let repeats = if count >= 2000 { 5 } else { 9 };
            let (seconds, ordinary) = median_seconds(binary, dir.path(), repeats);
            let per_stage = seconds * 1e6 / count as f64;
            println!("| {label} | {count} | {:.1} | {per_stage:.1} | {:.1} |", seconds * 1e3, ordinary * 1e3);
        }
    }
    let empty = tempfile::tempdir().unwrap();
    let start = Instant::now();
    let _ = Command::new(binary).arg("--version").current_dir(empty.path()).output().unwrap();
    println!("\nbaseline: process start-up (`--version`) {:.1} ms", start.elapsed().as_secs_f64() * 1e3);
}
