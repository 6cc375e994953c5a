//! The README's main job runs from a clean store, and its arrays open in numpy unchanged.

mod common;
use std::process::Command;

fn pipeline_binary() -> &'static str {
    env!("CARGO_BIN_EXE_pipeline")
}

#[test]
fn reradiation_pipeline_runs_and_exports_numpy_arrays() {
    let ws = common::Workspace::new();
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let file = repo.join("pipelines/reradiation.toml");
    let store = ws.path().join("store");
    let run = Command::new(pipeline_binary())
        .args(["run", file.to_str().unwrap(), "--json", "--store", store.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", common::stderr(&run));
    let events = common::events(&String::from_utf8_lossy(&run.stdout));
    assert_eq!(events["summary"]["ran"], 6);
    // TEXTYELL: its 380 nm reflectance is 0.133, and it fluoresces strongly.
    let yellow = &events["textile_yellow"]["metrics"];
    assert!(yellow["fluorescence_ratio"].as_f64().unwrap() > 0.2, "{yellow}");
    assert!(yellow["negative_entries"].as_f64().unwrap() > 0.0, "the measurement's noise is counted, not hidden");
    let out = ws.path().join("yellow");
    let export = Command::new(pipeline_binary())
        .args([
            "export",
            file.to_str().unwrap(),
            "textile_yellow",
            out.to_str().unwrap(),
            "--store",
            store.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(export.status.success(), "{}", common::stderr(&export));
    let check = "import numpy as np, sys\n\
        m = np.load(sys.argv[1] + '/matrix.npy'); e = np.load(sys.argv[1] + '/emission_nm.npy'); x = np.load(sys.argv[1] + '/excitation_nm.npy')\n\
        assert m.shape == (41, 49) and m.dtype == np.float64, m.shape\n\
        assert e[0] == 380 and x[0] == 300 and abs(m[0, 8] - 0.133453) < 1e-12\n\
        assert (m >= 0).all(), 'negatives are clamped by default'\n\
        print('numpy ok')";
    common::check_with_numpy(check, &out);
}

#[test]
fn capture_pipeline_runs_as_the_readme_says() {
    let ws = common::Workspace::new();
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/capture.toml");
    let store = ws.path().join("store");
    let run = |extra: &[&str]| {
        let mut args = vec!["run", file.to_str().unwrap(), "--json", "--store", store.to_str().unwrap()];
        args.extend_from_slice(extra);
        let out = Command::new(pipeline_binary()).args(&args).output().unwrap();
        assert!(out.status.success(), "{}", common::stderr(&out));
        common::events(&String::from_utf8_lossy(&out.stdout))
    };
    let first = run(&[]);
    let metrics = &first["dense"]["metrics"];
    assert_eq!(metrics["pairs"], 170.0);
    assert_eq!(metrics["angles"], 2.0);
    let hours = metrics["acquisition_hours"].as_f64().unwrap();
    assert!((0.5..10.0).contains(&hours), "two dense angles take hours, not minutes or days: {hours}");
    assert!(metrics["saturated_fraction"].as_f64().unwrap() < 1e-3, "auto exposure keeps the highlight: {metrics}");
    let merged = &first["merged"]["metrics"];
    let ratio = merged["variance_to_crlb"].as_f64().unwrap();
    assert!((0.9..1.2).contains(&ratio), "the noise-aware merge is near the Cramér–Rao bound: {merged}");
    // Pooled, bright pixels dominate; by brightness quarter the fitted dark keeps the dim ones at
    // the bound too (measured 1.03, 1.06, 1.00, 0.95; one dark frame per exposure gave 2.02 in
    // the dimmest quarter and 1.43 in the next).
    for quarter in ["dimmest", "second", "third", "brightest"] {
        let q = merged[format!("variance_to_crlb_{quarter}_quarter")].as_f64().unwrap();
        assert!((0.88..1.15).contains(&q), "{quarter} quarter {q}: {merged}");
    }
    assert!(merged["rel_rmse"].as_f64().unwrap() < 0.02, "{merged}");
    let calibrated = &first["calibrated"]["metrics"];
    let value = |name: &str| calibrated[name].as_f64().unwrap();
    assert!(value("crosstalk_residual") < 0.02 && value("rel_rmse_diagonal") < 0.02, "{calibrated}");
    assert!(value("rel_rmse_fluorescence_far") < 0.05 && value("reciprocity_residual") < 0.05, "{calibrated}");
    // Next to the diagonal (Stokes shift ≤ 40 nm): measured 3.6 % with bandpass rectification
    // (13.2 % pair by pair; 99 % while the 380 → 400 nm leak was left in); diagonal 0.62 %, far
    // 0.75 % with the fluorescence deconvolved too (2.24 % with the reflection alone), crosstalk
    // residual 0.08 %. Margins: a quarter (the run is deterministic; the margin is for code
    // changes that move the noise draws).
    assert!(value("rel_rmse_fluorescence_near") < 0.045 && value("crosstalk_residual") < 0.002, "{calibrated}");
    assert!(value("rel_rmse_diagonal") < 0.0078 && value("rel_rmse_fluorescence_far") < 0.0094, "{calibrated}");
    assert_eq!(value("uncorrected_crosstalk_settings"), 0.0, "{calibrated}");
    // Band by band off the highlight, each band against its own level (measured: the worst 1.01 %
    // at 440 nm, the median 0.58 %, all bands pooled 0.57 %). Same margins.
    assert_eq!(value("diagonal_bands_scored"), 17.0, "{calibrated}");
    assert!(value("rel_rmse_diagonal_band_max_nonspecular") < 0.0127, "{calibrated}");
    assert!(value("rel_rmse_diagonal_band_median_nonspecular") < 0.0073, "{calibrated}");
    assert!(value("rel_rmse_diagonal_nonspecular") < 0.0072, "{calibrated}");
    let binned = &first["binned"]["metrics"];
    let dense_only = |name: &str| binned[name].as_f64().unwrap();
    assert!(dense_only("filled_fraction") > 0.9, "two angles leave most bins empty: {binned}");
    assert!(dense_only("solver_residual") <= 1e-6, "the fill converged: {binned}");
    // The coat's highlight is a fitted GGX lobe with the bins holding the rest: measured 0.19 %
    // off at θ_h < 10° where the turntable reached (78.8 % with bins alone: the lobe is narrower
    // than a bin) and α = 0.0300 (the coat's 0.03). Margins: 3× on the error, 2 % on α.
    assert_eq!(dense_only("highlight_lobe"), 1.0, "{binned}");
    assert!(dense_only("rel_rmse_highlight_reached") < 0.006, "{binned}");
    assert!((dense_only("highlight_alpha") / 0.03 - 1.0).abs() < 0.02, "{binned}");
    let basis = &first["basis"]["metrics"];
    assert!(basis["residual_energy"].as_f64().unwrap() < 1e-3, "{basis}");
    // k against the noise, pair by pair (whitened): 3 components stand out (the residual-energy
    // rule, 10⁻⁴ of the energy being noise, stops at 2 and costs the reconstruction half its far
    // accuracy).
    assert_eq!(basis["components"], 3.0, "{basis}");
    assert_eq!(basis["components_noise_energy"], 2.0, "{basis}");
    assert!((5e-5..2e-4).contains(&basis["noise_energy"].as_f64().unwrap()), "{basis}");
    let select = &first["select"]["metrics"];
    assert_eq!(select["cond_p"].as_f64().map(|c| c < 10.0), Some(true), "{select}");
    assert_eq!(select["uncorrectable_leak_pairs_chosen"], 0.0, "{select}");
    assert_eq!(first["sparse"]["metrics"]["pairs"], 5.0, "the sparse capture measures the selected pairs");
    // At the intermediate angle from 5 pairs, at ≥ 11× less acquisition time (measured 11.4×;
    // 9.6× before). PSNR per pair, each with its own peak (the field's definition): measured
    // median 47.8 dB off the highlight, 46.2 dB on it, minimum 25.9 dB (33.5 / 33.8 / 11.0 dB
    // with the reflection alone rectified, 29.6 / 29.9 / 3.1 dB pair by pair with k = 2). Pooled
    // over pairs with the brightest pair's peak (what was quoted before, against targets of 45
    // and 22 dB): 59.8 and 75.9 dB. Margins: 1.5 dB for code changes (the run is deterministic).
    let reconstructed = &first["reconstructed"]["metrics"];
    let r = |name: &str| reconstructed[name].as_f64().unwrap();
    assert_eq!(r("measured_pairs"), 5.0);
    assert!(r("psnr_nonspecular_median_db") >= 46.3 && r("psnr_specular_median_db") >= 44.7, "{reconstructed}");
    assert!(r("psnr_nonspecular_min_db") >= 24.4, "{reconstructed}");
    // At its noise ceiling (the PSNR the propagated variance alone leaves; measured 47.7 dB
    // against 47.9): the main job is noise-limited, not biased. Margins 1.5 dB.
    let ceiling = r("psnr_nonspecular_noise_ceiling_db");
    assert!((46.2..49.2).contains(&ceiling), "{reconstructed}");
    assert!((r("psnr_nonspecular_median_db") - ceiling).abs() < 1.5, "{reconstructed}");
    assert!(r("psnr_nonspecular_pooled_db") >= 58.3 && r("psnr_specular_pooled_db") >= 74.4, "{reconstructed}");
    assert!(r("acquisition_speedup") >= 11.0, "{reconstructed}");
    // Pair by pair off the highlight, over every sparse angle, each pair against its own level:
    // measured median 0.50 % (the pooled 0.58 % is the highlight's), the worst 5.9 % at
    // 540 → 560 nm (fluorescence 0.2 % of the reflection leaking into it). Margins: a quarter.
    assert!(r("rel_rmse_nonspecular_pair_median") < 0.0062, "{reconstructed}");
    assert!(r("rel_rmse_nonspecular_pair_max") < 0.074, "{reconstructed}");
    assert_eq!(r("nonspecular_pair_max_excitation_nm"), 540.0, "{reconstructed}");
    // Measured 0.58 % (diagonal), 0.51 % (far) and 1.55 % (near); with the reflection alone
    // rectified 0.56 %, 2.3 % and 2.3 %; pair by pair with k = 2: 0.57 %, 4.6 % and 13.3 %
    // (213 % with the 380 → 400 nm leak left in). Margins: a quarter.
    assert!(r("rel_rmse_diagonal") < 0.0073 && r("rel_rmse_fluorescence_far") < 0.0064, "{reconstructed}");
    assert!(r("rel_rmse_fluorescence_near") < 0.0194 && r("rel_rmse") < 0.0073, "{reconstructed}");
    // The sparse angles fill the grid: off the highlight the full BRRDF is far better than the
    // dense angles alone.
    let brrdf = &first["brrdf"]["metrics"];
    let full = |name: &str| brrdf[name].as_f64().unwrap();
    assert!(full("filled_fraction") < 0.6, "{brrdf}");
    assert!(full("rel_rmse_nonhighlight") < dense_only("rel_rmse_nonhighlight") / 5.0, "{brrdf} vs {binned}");
    // With all 31 angles: measured 0.14 % in the highlight where reached (bins alone: 83.7 %),
    // 0.14 % past the reach (the fitted lobe extrapolates; bins alone: 99.6 %), 0.55 % off it
    // (0.94 % with bins alone, 0.67 % with the reflection alone rectified). Margins: 3× and a
    // quarter.
    assert!(full("rel_rmse_highlight_reached") < 0.0045 && full("rel_rmse_highlight") < 0.004, "{brrdf}");
    assert!(full("rel_rmse_nonhighlight") < 0.0069, "{brrdf}");
    // Pair by pair off the highlight (each against its own level): measured median 1.45 %, the
    // worst 7.2 % at 540 → 560 nm (fluorescence next to the diagonal), 65 pairs carrying signal.
    // Pooled, the bright reflection sets the 0.55 %. Margins: a quarter.
    assert_eq!(full("nonhighlight_pairs_scored"), 65.0, "{brrdf}");
    assert!(full("rel_rmse_nonhighlight_pair_median") < 0.0181, "{brrdf}");
    assert!(full("rel_rmse_nonhighlight_pair_max") < 0.09, "{brrdf}");
    // The main job ends in pictures of the reconstructed material beside its analytic original
    // (measured: ΔE2000 0.22 under daylight, 0.47 under UV light, where the spectral model is
    // useless; 0.23 and 1.83 with the reflection alone rectified, 0.63 and 2.07 with the
    // highlight in bins too, 0.74 and 2.1 before any rectification). Margins: a third.
    let daylight = &first["render_daylight"]["metrics"];
    let d = |name: &str| daylight[name].as_f64().unwrap();
    assert!(d("delta_e_mean_vs_analytic") < 0.3 && d("delta_e_mean_pca3") < 1.0, "{daylight}");
    // The highlight on its own (the measured sphere's brightest 0.5 % of pixels): measured 0.034
    // (1.26 with the highlight in bins alone). Margin: a third.
    assert!(d("delta_e_mean_vs_analytic_highlight") < 0.045, "{daylight}");
    // A small area light's reflection, importance-sampled by the fitted lobe: measured noise of
    // the measured sphere's brightest pixels 0.084 (0.135 with a cosine-like α = 1), ΔE 0.19.
    let highlight = &first["render_highlight"]["metrics"];
    let h = |name: &str| highlight[name].as_f64().unwrap();
    assert!(h("relative_noise_measured_highlight") < 0.11 && h("delta_e_mean_vs_analytic") < 0.27, "{highlight}");
    // Its brightest pixels: measured ΔE 0.031 (0.70 with the highlight in bins alone).
    assert!(h("delta_e_mean_vs_analytic_highlight") < 0.042, "{highlight}");
    let uv = &first["render_uv"]["metrics"];
    let u = |name: &str| uv[name].as_f64().unwrap();
    assert!(u("delta_e_mean_vs_analytic") < 0.62 && u("delta_e_mean_spectral") > 10.0, "{uv}");
    assert!(u("budget_delta_e_p95_max") <= 1.0 && u("budget_cost_ratio") < 0.5, "{uv}");
    let second = run(&[]);
    for stage in [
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
        "render_highlight",
    ] {
        assert_eq!(second[stage]["status"], "cached", "{stage}");
    }
    energy_check_reads_the_main_jobs_brrdf(&store);
}

/// `pipelines/energy_check.toml`: numpy's own reading of the exported BRRDF. The coated yellow
/// reflects at most ~0.9 × (1 − F)² plus its highlight, so every directional albedo is below 1;
/// measured 0.826 (700 nm, 45°) at 128². The tolerance is the
/// physical bound above and a floor that a misread layout (zeros, wrong pairs) would miss.
fn energy_check_reads_the_main_jobs_brrdf(store: &std::path::Path) {
    if Command::new("python3").args(["-c", "import numpy"]).output().map_or(true, |o| !o.status.success()) {
        eprintln!("python3 with numpy is not installed here: the energy check is skipped (CI runs it)");
        assert!(std::env::var_os("CI").is_none(), "CI must have numpy");
        return;
    }
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let export = store.parent().unwrap().join("export/brrdf");
    let capture = repo.join("pipelines/capture.toml");
    let out = Command::new(pipeline_binary())
        .args([
            "export",
            capture.to_str().unwrap(),
            "brrdf",
            export.to_str().unwrap(),
            "--store",
            store.to_str().unwrap(),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", common::stderr(&out));
    let path = format!("brrdf.path={:?}", export.display().to_string());
    let file = repo.join("pipelines/energy_check.toml");
    let args = ["run", file.to_str().unwrap(), "--json", "--store", store.to_str().unwrap(), "--set", &path];
    let out = Command::new(pipeline_binary()).args(args).output().unwrap();
    assert!(out.status.success(), "{}", common::stderr(&out));
    let run = common::events(&String::from_utf8_lossy(&out.stdout));
    let energy = &run["energy"]["metrics"];
    let albedo = energy["albedo_max"].as_f64().unwrap();
    assert!((0.7..1.0).contains(&albedo) && energy["cases_over_limit"] == 0.0, "{energy}");
    let render = &run["render"]["metrics"];
    assert!(render["delta_e_mean_vs_analytic"].as_f64().unwrap() < 1.5, "{render}");
}

/// The other example pipelines run as they are (at a smaller frame size, to keep the suite
/// short; the README's numbers come from the full size).
#[test]
fn dense_and_components_pipelines_run() {
    let ws = common::Workspace::new();
    let repo = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    let store = ws.path().join("store");
    let run = |file: &str, extra: &[&str]| {
        let path = repo.join(file);
        let mut args = vec!["run", path.to_str().unwrap(), "--json", "--store", store.to_str().unwrap()];
        args.extend_from_slice(extra);
        let out = Command::new(pipeline_binary()).args(&args).output().unwrap();
        assert!(out.status.success(), "{file}: {}", common::stderr(&out));
        common::events(&String::from_utf8_lossy(&out.stdout))
    };
    let small = ["dense.width=32", "dense.height=32", "spectralon.width=32", "spectralon.height=32"];
    let mut args = vec![];
    for s in &small {
        args.extend(["--set", s]);
    }
    let dense = run("pipelines/dense.toml", &args);
    assert_eq!(dense["dense"]["metrics"]["angles"], 31.0);
    let hours = dense["dense"]["metrics"]["acquisition_hours"].as_f64().unwrap();
    assert!((15.0..40.0).contains(&hours), "the dense reference takes about a day: {hours}");
    assert!(dense["calibrated"]["metrics"]["rel_rmse_diagonal"].as_f64().unwrap() < 0.03, "{}", dense["calibrated"]);
    assert_eq!(dense["brrdf"]["status"], "ran");
    let components = run("pipelines/components.toml", &args);
    let standard = &components["standard"]["metrics"];
    assert!(standard["components_01pct"].as_f64().unwrap() <= 3.0, "{standard}");
    assert_eq!(components["saturated"]["status"], "ran");
}

/// `reconstructed.model_error` weighs each pixel's fit by its measurements' variance plus a
/// relative model-error floor, so the coat's highlight no longer dictates the far fluorescence.
/// On a measured Donaldson matrix at 32² (not the main job's material): measured far
/// fluorescence 2.90 % plain and 0.75 % weighted, all pairs 0.84 % and 0.62 %. Margins: a
/// third on the weighted error; the plain fit must stay at least twice as far off, or the
/// option has stopped doing what README says.
#[test]
fn weighting_by_model_error_recovers_far_fluorescence_under_a_highlight() {
    let ws = common::Workspace::new();
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/capture.toml");
    let store = ws.path().join("store");
    let material = "\"measured_brightened_plastic_ciba12\"";
    let mut sets: Vec<String> = ["dense", "spectralon", "sparse"]
        .iter()
        .flat_map(|s| [format!("{s}.width=32"), format!("{s}.height=32")])
        .collect();
    sets.extend(["dense", "sparse"].map(|s| format!("{s}.material={material}")));
    let reconstruct = |extra: Option<&str>| {
        let mut args = vec!["run", file.to_str().unwrap(), "--json", "--store", store.to_str().unwrap()];
        args.extend(["--only", "reconstructed"]);
        for s in sets.iter().map(String::as_str).chain(extra) {
            args.extend(["--set", s]);
        }
        let out = Command::new(pipeline_binary()).args(&args).output().unwrap();
        assert!(out.status.success(), "{}", common::stderr(&out));
        common::events(&String::from_utf8_lossy(&out.stdout))["reconstructed"]["metrics"].clone()
    };
    let plain = reconstruct(None);
    let weighted = reconstruct(Some("reconstructed.model_error=0.01"));
    let far = |m: &serde_json::Value| m["rel_rmse_fluorescence_far"].as_f64().unwrap();
    let all = |m: &serde_json::Value| m["rel_rmse"].as_f64().unwrap();
    assert!(far(&weighted) < 0.010 && all(&weighted) < 0.0083, "{weighted}");
    assert!(far(&plain) > 2.0 * far(&weighted) && all(&plain) > all(&weighted), "{plain} vs {weighted}");
}

/// A rig off its datasheet (`instrument_seed = 7`) characterized before the session
/// (`spectra = "measured"`): the main job at 32² gets back what the datasheet cost it. Measured,
/// datasheet → measured: calibrated far fluorescence 4.32 → 0.87 %, near 9.1 → 2.2 %, diagonal
/// 0.89 → 0.63 %; reconstructed far 4.29 → 0.80 %, per-pair PSNR off the highlight (median)
/// 25.7 → 43.7 dB. Margins: a quarter on errors, 1.5 dB (the runs are deterministic; the margin
/// is for code changes that move the noise draws).
#[test]
fn a_characterized_rig_closes_the_datasheet_gap_end_to_end() {
    let ws = common::Workspace::new();
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/capture.toml");
    let store = ws.path().join("store");
    let run = |spectra: &str| {
        let mut args = vec!["run".to_string(), file.display().to_string(), "--json".into(), "--store".into()];
        args.extend([store.display().to_string(), "--only".into(), "reconstructed".into()]);
        for stage in ["dense", "spectralon", "sparse"] {
            for set in ["width=32", "height=32", "instrument_seed=7", &format!("spectra=\"{spectra}\"")] {
                args.extend(["--set".into(), format!("{stage}.{set}")]);
            }
        }
        let out = Command::new(pipeline_binary()).args(&args).output().unwrap();
        assert!(out.status.success(), "{}", common::stderr(&out));
        common::events(&String::from_utf8_lossy(&out.stdout))
    };
    let (datasheet, measured) = (run("datasheet"), run("measured"));
    type Events = std::collections::BTreeMap<String, serde_json::Value>;
    let metric = |run: &Events, stage: &str, name: &str| run[stage]["metrics"][name].as_f64().unwrap();
    let calibrated = |name: &str| metric(&measured, "calibrated", name);
    assert!(calibrated("rel_rmse_fluorescence_far") < 0.011, "{}", measured["calibrated"]);
    assert!(calibrated("rel_rmse_fluorescence_near") < 0.028, "{}", measured["calibrated"]);
    assert!(calibrated("rel_rmse_diagonal") < 0.0079, "{}", measured["calibrated"]);
    let far_datasheet = metric(&datasheet, "calibrated", "rel_rmse_fluorescence_far");
    assert!(far_datasheet > 3.0 * calibrated("rel_rmse_fluorescence_far"), "{}", datasheet["calibrated"]);
    let reconstructed = |name: &str| metric(&measured, "reconstructed", name);
    assert!(reconstructed("rel_rmse_fluorescence_far") < 0.010, "{}", measured["reconstructed"]);
    assert!(reconstructed("psnr_nonspecular_median_db") > 42.2, "{}", measured["reconstructed"]);
}
