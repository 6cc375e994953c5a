//! Per-stage throughput at paper scale: 170 pairs, 512×512 frames, a Spectralon reference, HDR
//! merge, calibration and resampling at 32³ and 64³ bins (the fills preconditioned by multigrid,
//! and by the diagonal as the baseline), one angle (`-- angles=N` for more).
//! Runs the real `pipeline` binary on a fresh store and reads the stage times from `--json`.
//! `cargo bench --bench paper_scale`.

use std::process::Command;

fn main() {
    let angles: usize =
        std::env::args().find_map(|a| a.strip_prefix("angles=").and_then(|v| v.parse().ok())).unwrap_or(1);
    let list: Vec<String> = (0..angles).map(|k| format!("{:.1}", 30.0 + 40.0 * k as f64)).collect();
    let dir = tempfile::tempdir().unwrap();
    let pipeline = format!(
        r#"
[stage.sample]
kind = "capture"
material = "fluorescent_yellow"
angles_deg = [{angles}]
width = 512
height = 512

[stage.reference]
kind = "capture"
material = "spectralon"
angles_deg = [10.0]
width = 512
height = 512

[stage.sample_merged]
kind = "hdr_merge"
inputs = {{ capture = "sample" }}

[stage.reference_merged]
kind = "hdr_merge"
inputs = {{ capture = "reference" }}

[stage.calibrated]
kind = "calibrate"
inputs = {{ radiance = "sample_merged", reference = "reference_merged" }}

[stage.binned_32]
kind = "resample"
inputs = {{ samples = "calibrated" }}
bins = 32

[stage.binned_64]
kind = "resample"
inputs = {{ samples = "calibrated" }}
bins = 64

# The same fills with the diagonal preconditioner: the baseline, in the same run.
[stage.binned_32_jacobi]
kind = "resample"
inputs = {{ samples = "calibrated" }}
bins = 32
preconditioner = "jacobi"

[stage.binned_64_jacobi]
kind = "resample"
inputs = {{ samples = "calibrated" }}
bins = 64
preconditioner = "jacobi"
"#,
        angles = list.join(", ")
    );
    std::fs::write(dir.path().join("p.toml"), pipeline).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_pipeline"))
        .args(["run", "p.toml", "--json", "--jobs", "1"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    println!("| stage | kind | seconds | output MB | key metric |");
    println!("|---|---|---:|---:|---|");
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let e: serde_json::Value = serde_json::from_str(line).unwrap();
        if e["event"] != "stage" {
            continue;
        }
        let bytes: u64 = e["outputs"].as_object().unwrap().values().map(|o| o["bytes"].as_u64().unwrap()).sum();
        let metric = match e["kind"].as_str().unwrap() {
            "capture" => format!("{} frames", e["metrics"]["frames"]),
            "hdr_merge" => format!("rel_rmse {:.4}", e["metrics"]["rel_rmse"].as_f64().unwrap()),
            "calibrate" => format!("rel_rmse_diagonal {:.4}", e["metrics"]["rel_rmse_diagonal"].as_f64().unwrap()),
            _ => format!(
                "{} CG iterations, rel_rmse {:.6}",
                e["metrics"]["solver_iterations"],
                e["metrics"]["rel_rmse"].as_f64().unwrap()
            ),
        };
        println!(
            "| {} | {} | {:.1} | {:.0} | {metric} |",
            e["stage"].as_str().unwrap(),
            e["kind"].as_str().unwrap(),
            e["seconds"].as_f64().unwrap(),
            bytes as f64 / 1e6
        );
    }
    // SAFETY: getrusage writes into the struct we pass.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut usage) };
    println!("\npeak memory of the run: {:.0} MB (max RSS)", usage.ru_maxrss as f64 / 1024.0);
}
