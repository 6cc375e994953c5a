//! The main job (PCA-steered acquisition, `pipelines/capture.toml`) at paper scale: 170 pairs at
//! two dense angles, 5 pairs at the main job's 29 sparse angles, 512×512 frames, resampled at 32³
//! and 64³, then its up-to-date check. Each stage runs in its own `pipeline run --only STAGE
//! --jobs 1` process (the ones before it cached), so that process's peak RSS is the stage's peak
//! memory, loading its inputs included. `cargo bench --bench steered_pipeline` (`-- size=N` for
//! N×N frames, `-- sparse=0,25,50` for other sparse angles, e.g. to see how memory grows with
//! their number).

use std::os::unix::process::ExitStatusExt;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

const STAGES: [&str; 15] = [
    "dense",
    "spectralon",
    "merged",
    "spectralon_merged",
    "calibrated",
    "binned",
    "basis",
    "select",
    "sparse",
    "sparse_merged",
    "sparse_calibrated",
    "reconstructed",
    "brrdf",
    "render_daylight",
    "render_uv",
];

struct Run {
    stdout: String,
    seconds: f64,
    peak_mb: f64,
}

/// Runs `pipeline ARGS` and reads its peak RSS from `wait4`.
fn pipeline(dir: &Path, args: &[String]) -> Run {
    let started = Instant::now();
    let child = Command::new(env!("CARGO_BIN_EXE_pipeline"))
        .args(args)
        .current_dir(dir)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id() as libc::pid_t;
    let reader = std::thread::spawn(move || child.wait_with_output_without_reaping());
    let mut status = 0;
    // SAFETY: wait4 writes the exit status and the child's resource usage into our locals.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let reaped = unsafe { libc::wait4(pid, &mut status, 0, &mut usage) };
    assert_eq!(reaped, pid, "wait4 failed");
    let (stdout, stderr) = reader.join().unwrap();
    let seconds = started.elapsed().as_secs_f64();
    let exit = std::process::ExitStatus::from_raw(status);
    assert!(exit.success(), "pipeline {args:?} failed: {stderr}");
    Run { stdout, seconds, peak_mb: usage.ru_maxrss as f64 / 1024.0 }
}

/// Reads a child's pipes to the end without waiting for it (the caller reaps it with wait4).
trait OutputWithoutReaping {
    fn wait_with_output_without_reaping(self) -> (String, String);
}

impl OutputWithoutReaping for std::process::Child {
    fn wait_with_output_without_reaping(mut self) -> (String, String) {
        use std::io::Read;
        let mut stderr_pipe = self.stderr.take().unwrap();
        let errors = std::thread::spawn(move || {
            let mut text = String::new();
            stderr_pipe.read_to_string(&mut text).unwrap();
            text
        });
        let mut stdout = String::new();
        self.stdout.take().unwrap().read_to_string(&mut stdout).unwrap();
        (stdout, errors.join().unwrap())
    }
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

fn main() {
    let size: usize =
        std::env::args().find_map(|a| a.strip_prefix("size=").and_then(|v| v.parse().ok())).unwrap_or(512);
    let sparse =
        std::env::args().find_map(|a| a.strip_prefix("sparse=").map(str::to_string)).unwrap_or_else(|| "all".into());
    let dir = tempfile::tempdir().unwrap();
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/capture.toml");
    let mut base: Vec<String> = vec!["run".into(), file.display().to_string(), "--store".into(), "store".into()];
    for stage in ["dense", "spectralon", "sparse"] {
        for (param, value) in [("width", size), ("height", size)] {
            base.extend(["--set".into(), format!("{stage}.{param}={value}")]);
        }
    }
    if sparse != "all" {
        base.extend(["--set".into(), format!("sparse.angles_deg=[{sparse}]")]);
    }
    println!("PCA-steered main job, {size}×{size} frames, 2 dense angles + sparse angles {sparse}, --jobs 1\n");
    println!("| stage | kind | seconds | CPU s | peak RSS MB | output MB |");
    println!("|---|---|---:|---:|---:|---:|");
    let mut total = 0.0;
    let mut peak: f64 = 0.0;
    let mut report = |label: &str, extra: &[String]| {
        let mut args = base.clone();
        args.extend(extra.iter().cloned());
        args.extend(["--jobs".into(), "1".into(), "--json".into()]);
        let run = pipeline(dir.path(), &args);
        for line in run.stdout.lines() {
            let e: serde_json::Value = serde_json::from_str(line).unwrap();
            if e["event"] != "stage" || e["status"] != "ran" {
                continue;
            }
            let bytes: u64 = e["outputs"].as_object().unwrap().values().map(|o| o["bytes"].as_u64().unwrap()).sum();
            let seconds = e["seconds"].as_f64().unwrap();
            total += seconds;
            peak = peak.max(run.peak_mb);
            println!(
                "| {label} | {} | {seconds:.1} | {:.1} | {:.0} | {:.0} |",
                e["kind"].as_str().unwrap(),
                e["cpu_seconds"].as_f64().unwrap_or(f64::NAN),
                run.peak_mb,
                bytes as f64 / 1e6
            );
        }
    };
    for stage in STAGES {
        report(stage, &["--only".into(), stage.into()]);
    }
    report("brrdf 64³", &["--only".into(), "brrdf".into(), "--set".into(), "brrdf.bins=64".into()]);
    println!("\nstage time in all: {total:.0} s; the largest peak RSS of one stage: {peak:.0} MB");

    // The up-to-date check of the whole job (everything cached), against a process that loads
    // nothing: the same binary listing its stage kinds.
    let repeats = 7;
    let cached: Vec<f64> = (0..repeats).map(|_| pipeline(dir.path(), &base).seconds).collect();
    let mut plan_args = base.clone();
    plan_args[0] = "plan".into();
    let plan: Vec<f64> = (0..repeats).map(|_| pipeline(dir.path(), &plan_args).seconds).collect();
    let startup: Vec<f64> = (0..repeats).map(|_| pipeline(dir.path(), &["kinds".into()]).seconds).collect();
    let (cached, plan, startup) = (median(cached), median(plan), median(startup));
    println!("\nup-to-date check, median of {repeats}:");
    println!("| command | seconds | ratio to `pipeline kinds` |");
    println!("|---|---:|---:|");
    println!("| `pipeline kinds` (process start, no store) | {startup:.3} | 1.0 |");
    println!("| `pipeline run` (15 stages cached) | {cached:.3} | {:.1} |", cached / startup);
    println!("| `pipeline plan` | {plan:.3} | {:.1} |", plan / startup);
    println!("\nthe up-to-date run takes {:.5} of computing the job ({total:.0} s)", cached / total);
}
