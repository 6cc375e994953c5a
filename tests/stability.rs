//! Numerical stability end to end: hard inputs give an accurate result or a specific, clear
//! error, and results do not depend on the thread count or the number of parallel stages. The
//! README's "Numerical stability" section indexes these with the hard cases tested beside each
//! stage.

mod common;
use common::{events, main_job_args, stderr, Workspace};
use std::collections::BTreeMap;
use std::process::Command;

fn pipeline(ws: &Workspace, args: &[&str], threads: &str) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pipeline"))
        .args(args)
        .current_dir(ws.path())
        .env("RAYON_NUM_THREADS", threads)
        .env_remove("PIPELINE_STORE")
        .output()
        .unwrap()
}

fn output_hashes(stdout: &[u8]) -> BTreeMap<String, serde_json::Value> {
    events(&String::from_utf8_lossy(stdout))
        .into_iter()
        .filter(|(_, e)| e["event"] == "stage")
        .map(|(stage, e)| (stage, e["outputs"].clone()))
        .collect()
}

#[test]
fn every_output_of_the_main_job_is_the_same_on_one_thread_and_many() {
    let ws = Workspace::new();
    let run = |store: &str, threads: &str, jobs: &str| {
        let args = main_job_args(store, &["--jobs", jobs]);
        let out = pipeline(&ws, &args.iter().map(String::as_str).collect::<Vec<_>>(), threads);
        assert!(out.status.success(), "{}", stderr(&out));
        output_hashes(&out.stdout)
    };
    let serial = run("serial", "1", "1");
    let parallel = run("parallel", "2", "4");
    assert_eq!(serial.len(), 16);
    for (stage, outputs) in &serial {
        assert_eq!(outputs, &parallel[stage], "stage {stage} differs between 1 and 2 threads");
    }
}

#[test]
fn sixty_four_cubed_bins_from_two_angles_converge_and_stay_finite() {
    let ws = Workspace::new();
    let args = main_job_args("store", &["--only", "binned", "--set", "binned.bins=64"]);
    let out = pipeline(&ws, &args.iter().map(String::as_str).collect::<Vec<_>>(), "2");
    assert!(out.status.success(), "{}", stderr(&out));
    let metrics = &events(&String::from_utf8_lossy(&out.stdout))["binned"]["metrics"];
    let m = |name: &str| metrics[name].as_f64().unwrap_or(f64::NAN);
    // Two angles of 32² pixels reach under 1 % of 64³ bins; the diffusion fill converges and the
    // filled bins stay as accurate off the highlight as at 32³. Measured off the highlight 5.25 %
    // at 64³ (5.68 % at 32³), the measured bins 0.94 % (1.10 %). Margins: a quarter (the run is
    // deterministic; the margin is for code changes that move the noise draws).
    assert!(m("filled_fraction") > 0.99, "{metrics}");
    assert!(m("solver_residual") <= 1e-6, "{metrics}");
    // The multigrid-preconditioned fill: 15 iterations measured (2026-12-25; the diagonal
    // preconditioner took 370 here, 52 s against 9 s for the stage); margin a third.
    assert!(m("solver_iterations") <= 20.0, "{metrics}");
    assert!(m("rel_rmse_nonhighlight") < 0.066 && m("rel_rmse_measured") < 0.012, "{metrics}");
}

const EXTREME_EXPOSURES: &str = r#"
[stage.bright]
kind = "capture"
material = "spectralon"
angles_deg = [10.0]
pairs = [[560.0, 560.0], [600.0, 600.0]]
exposure = [30.0]
width = 16
height = 16

[stage.dark]
kind = "capture"
material = "dull_red"
angles_deg = [10.0]
pairs = [[400.0, 400.0], [420.0, 420.0]]
exposure = [0.0001]
width = 16
height = 16

[stage.bright_merged]
kind = "hdr_merge"
inputs = { capture = "bright" }

[stage.dark_merged]
kind = "hdr_merge"
inputs = { capture = "dark" }
"#;

#[test]
fn exposure_series_saturated_or_dark_everywhere_are_flagged_or_unbiased() {
    let ws = Workspace::new();
    ws.write("extreme.toml", EXTREME_EXPOSURES);
    let out = pipeline(&ws, &["run", "extreme.toml", "--json"], "2");
    assert!(out.status.success(), "{}", stderr(&out));
    let events = events(&String::from_utf8_lossy(&out.stdout));
    let bright = &events["bright_merged"]["metrics"];
    let dark = &events["dark_merged"]["metrics"];
    // The sphere covers 64 % of the frame; every pixel of it saturates.
    assert!(events["bright"]["metrics"]["saturated_fraction"].as_f64().unwrap() > 0.6, "{}", events["bright"]);
    // Every lit pixel saturates its only exposure: flagged invalid, never guessed.
    assert_eq!(bright["invalid_fraction"].as_f64(), Some(1.0), "{bright}");
    assert!(bright["rel_rmse"].is_null(), "no valid pixel, no error figure: {bright}");
    // 0.1 ms of a 4 % reflectance in the weak violet of the lamp collects about nothing: the merge
    // stays valid and finite, its error is read noise (large), not a clipped or absurd value.
    assert_eq!(dark["invalid_fraction"].as_f64(), Some(0.0), "{dark}");
    let error = dark["rel_rmse"].as_f64().unwrap();
    assert!(error > 0.5 && error < 100.0, "{dark}");
    // Even there the noise-aware merge stays within a factor 3 of the Cramér–Rao bound (2.0).
    assert!(dark["variance_to_crlb"].as_f64().unwrap() < 3.0, "{dark}");
}

/// merge.json's settings and radiance.npy of an exported merge.
fn merged(dir: &std::path::Path) -> (Vec<serde_json::Value>, Vec<f32>) {
    let info: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join("merge.json")).unwrap()).unwrap();
    let radiance = stage_api::npy::decode::<f32>(&std::fs::read(dir.join("radiance.npy")).unwrap()).unwrap();
    (info["settings"].as_array().unwrap().clone(), radiance.data)
}

#[test]
fn the_merge_is_stable_under_a_permutation_of_the_recorded_frames() {
    let ws = Workspace::new();
    let ok = |args: &[&str]| {
        let out = pipeline(&ws, args, "2");
        assert!(out.status.success(), "{args:?}: {}", stderr(&out));
    };
    ws.write("capture.toml", common::SMALL_CAPTURE);
    ok(&["run", "capture.toml"]);
    ok(&["export", "capture.toml", "dense", "recorded"]);
    ok(&["export", "capture.toml", "merged", "original"]);
    // The same frames listed in reverse order: series and exposures arrive the other way round.
    let manifest_path = ws.path().join("recorded/dataset.json");
    let mut manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(&manifest_path).unwrap()).unwrap();
    manifest["frames"].as_array_mut().unwrap().reverse();
    std::fs::write(&manifest_path, serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
    ws.write("replay.toml", &common::replay_pipeline("recorded"));
    ok(&["run", "replay.toml", "--store", "replay-store"]);
    ok(&["export", "replay.toml", "merged", "permuted", "--store", "replay-store"]);
    let (settings_a, radiance_a) = merged(&ws.path().join("original"));
    let (settings_b, radiance_b) = merged(&ws.path().join("permuted"));
    assert_eq!(settings_a.len(), 6);
    assert_ne!(settings_a, settings_b, "the permutation must change the order the merge sees");
    let pixels = radiance_a.len() / settings_a.len();
    for (a, setting) in settings_a.iter().enumerate() {
        let b = settings_b.iter().position(|s| s == setting).expect("every setting is merged from either order");
        let (x, y) = (&radiance_a[a * pixels..(a + 1) * pixels], &radiance_b[b * pixels..(b + 1) * pixels]);
        let scale = x.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        for (p, (u, v)) in x.iter().zip(y).enumerate() {
            assert!((u - v).abs() <= 1e-5 * scale, "setting {setting}, pixel {p}: {u} vs {v}");
        }
    }
}

#[test]
fn the_longest_stokes_shift_is_calibrated_and_reconstructed() {
    // large_stokes_red absorbs in the first excitation band (380 nm) and emits in the last
    // emission bands (≈705 nm): all of its fluorescence lies more than 280 nm below the diagonal.
    let ws = Workspace::new();
    let material = ["--set", "dense.material=\"large_stokes_red\"", "--set", "sparse.material=\"large_stokes_red\""];
    let mut extra: Vec<&str> = material.to_vec();
    extra.extend(["--only", "reconstructed"]);
    let args = main_job_args("store", &extra);
    let out = pipeline(&ws, &args.iter().map(String::as_str).collect::<Vec<_>>(), "2");
    assert!(out.status.success(), "{}", stderr(&out));
    let stages = events(&String::from_utf8_lossy(&out.stdout));
    let metric = |stage: &str, name: &str| stages[stage]["metrics"][name].as_f64().unwrap();
    // Measured directly (the noise floor at 32² frames), and reconstructed from 5 pairs.
    assert!(metric("calibrated", "rel_rmse_fluorescence_far") < 0.10, "{}", stages["calibrated"]);
    assert!(metric("calibrated", "rel_rmse_diagonal") < 0.03, "{}", stages["calibrated"]);
    let far = metric("reconstructed", "rel_rmse_fluorescence_far");
    assert!(far < 0.10 && far < 1.5 * metric("calibrated", "rel_rmse_fluorescence_far"), "{}", stages["reconstructed"]);
    // Per pair (own peak), measured: median 48.7 dB on and off the highlight, minimum 18.7 dB;
    // pooled over pairs 51.4 dB. Margins 1.5 dB (the run is deterministic).
    for region in ["nonspecular", "specular"] {
        let median = metric("reconstructed", &format!("psnr_{region}_median_db"));
        let min = metric("reconstructed", &format!("psnr_{region}_min_db"));
        let pooled = metric("reconstructed", &format!("psnr_{region}_pooled_db"));
        assert!(median > 47.2 && min > 16.5 && pooled > 49.9, "{region}: {}", stages["reconstructed"]);
    }
}
