//! `pipelines/active.toml` end to end (at 32²): rounds of `choose_angles` → capture → merge →
//! calibrate, joined by `concat_samples`, then reconstruction. What it must do: choose angles
//! that were not measured, join every round's angles into the reconstruction, re-acquire nothing
//! on a rerun, and stop (an empty round) when the target is met.

mod common;
use common::{active_job_args, events, stderr, Workspace};

fn run(ws: &Workspace, extra: &[&str]) -> std::collections::BTreeMap<String, serde_json::Value> {
    let mut args = active_job_args("store");
    args.extend(extra.iter().map(|s| s.to_string()));
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_pipeline")).args(&args).current_dir(ws.path()).output().unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    events(&String::from_utf8_lossy(&out.stdout))
}

fn metric(e: &std::collections::BTreeMap<String, serde_json::Value>, stage: &str, name: &str) -> f64 {
    e[stage]["metrics"][name].as_f64().unwrap_or_else(|| panic!("{stage}.{name} missing: {}", e[stage]))
}

#[test]
fn rounds_choose_new_angles_join_them_and_rerun_from_the_store() {
    let ws = Workspace::new();
    let first = run(&ws, &[]);
    // Round 1 has one dense angle to go on: it spreads out; later rounds estimate the error.
    assert_eq!(metric(&first, "plan1", "angles_chosen"), 4.0);
    assert!(first["plan1"]["metrics"].get("predicted_rel_rmse_before").is_none());
    let mut chosen = 0.0;
    for r in 2..=7 {
        let plan = format!("plan{r}");
        // (Between rounds the prediction may rise: each round re-estimates the curvature from
        // what the last one measured.)
        let before = metric(&first, &plan, "predicted_rel_rmse_before");
        if metric(&first, &plan, "angles_chosen") == 0.0 {
            // A round may find the target already met, and then it must say so rather than choose.
            assert!(r > 2, "{plan} chose nothing: {}", first[&plan]);
            assert!(before <= 0.0019 && metric(&first, &plan, "stopped") == 1.0, "{plan}: {}", first[&plan]);
            continue;
        }
        let after = metric(&first, &plan, "predicted_rel_rmse_after");
        assert!(after < before, "{plan}: predicted error {before} → {after} did not fall");
        assert_eq!(metric(&first, &format!("sparse{r}"), "angles"), metric(&first, &plan, "angles_chosen"));
        chosen += metric(&first, &plan, "angles_chosen");
    }
    assert!(chosen >= 20.0, "rounds 2–7 chose {chosen} angles");
    let (start, end) =
        (metric(&first, "plan2", "predicted_rel_rmse_before"), metric(&first, "plan7", "predicted_rel_rmse_after"));
    assert!(end < 0.5 * start, "six rounds took the prediction from {start} only to {end}");
    // Every round's angles reach the reconstruction, none twice (concat_samples refuses repeats).
    assert_eq!(metric(&first, "joined7", "angles"), 4.0 + chosen);
    let speedup = metric(&first, "reconstructed", "acquisition_speedup");
    // Measured 15.2× at 32² and 16.05× at 128² (README "Choosing the angles"): one dense angle,
    // 28 sparse, in 7 rounds (each a capture session of its own).
    assert!(speedup > 15.0, "speed-up {speedup} against a 31-angle dense capture");
    let again = run(&ws, &[]);
    assert_eq!(again["summary"]["ran"], 0, "a rerun must re-acquire and recompute nothing: {}", again["summary"]);
}

#[test]
fn a_plan_that_meets_its_target_captures_nothing_and_the_rest_still_runs() {
    let ws = Workspace::new();
    let e = run(&ws, &["--set", "plan2.target_rel_rmse=0.9"]);
    assert_eq!(metric(&e, "plan2", "angles_chosen"), 0.0);
    assert_eq!(metric(&e, "plan2", "stopped"), 1.0);
    assert_eq!(metric(&e, "sparse2", "frames"), 0.0);
    assert_eq!(metric(&e, "joined2", "angles"), 4.0, "the empty round adds no angle");
    let warned = e["sparse2_calibrated"]["warnings"].to_string();
    assert!(warned.contains("no settings"), "calibrating an empty round must say so: {warned}");
}

#[test]
fn plan_says_what_the_next_capture_would_measure_and_why() {
    let ws = Workspace::new();
    let planned = run(&ws, &["--only", "plan2"]);
    assert_eq!(metric(&planned, "plan2", "angles_chosen"), 4.0);
    let mut args = active_job_args("store");
    args[0] = "plan".into();
    args.retain(|a| a != "--json");
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_pipeline")).args(&args).current_dir(ws.path()).output().unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = text.lines().collect();
    let at = lines.iter().position(|l| l.starts_with("sparse2 ")).unwrap_or_else(|| panic!("{text}"));
    assert!(lines[at].contains("will run"), "{}", lines[at]);
    let preview = lines[at + 1].trim();
    assert!(preview.starts_with("→ captures 5 pairs at 4 angles:"), "{preview}");
    assert!(preview.contains("largest predicted error") && preview.contains("predicted relative RMSE"), "{preview}");
    // Nothing measured yet for round 3: its capture waits, with nothing to preview.
    let round3 = lines.iter().position(|l| l.starts_with("sparse3 ")).unwrap();
    assert!(lines[round3].contains("may run") && !lines[round3 + 1].trim().starts_with('→'), "{}", lines[round3]);
}

/// A recorded dense dataset drives the choice as the virtual rig does: its replay at one angle is
/// the dense part, and the capture fed by `choose_angles` replays the chosen subset of the
/// recorded angles (candidates on the recorded 25° grid).
#[test]
fn a_replayed_dense_dataset_drives_the_choice_of_angles() {
    let ws = Workspace::new();
    let size = "width = 24\nheight = 24\ndark_frames = \"per_session\"\n";
    ws.write(
        "record.toml",
        &format!(
            "[stage.dense]\nkind = \"capture\"\nmaterial = \"fluorescent_pink\"\n\
             angles_deg = [0.0, 25.0, 50.0, 75.0, 100.0, 125.0, 150.0]\n{size}"
        ),
    );
    let recorded = common::pipeline(&ws, &["run", "record.toml"]);
    assert!(recorded.status.success(), "{}", stderr(&recorded));
    let exported = common::pipeline(&ws, &["export", "record.toml", "dense", "recorded"]);
    assert!(exported.status.success(), "{}", stderr(&exported));
    let replay = format!(
        "[stage.dense]\nkind = \"capture\"\ndevice = \"replay\"\ndataset = \"recorded\"\nangles_deg = [50.0]\n\n\
         [stage.spectralon]\nkind = \"capture\"\nmaterial = \"spectralon\"\nangles_deg = [10.0]\nseed = 2\n{size}\n\
         [stage.merged]\nkind = \"hdr_merge\"\ninputs = {{ capture = \"dense\" }}\n\n\
         [stage.spectralon_merged]\nkind = \"hdr_merge\"\ninputs = {{ capture = \"spectralon\" }}\n\n\
         [stage.calibrated]\nkind = \"calibrate\"\ninputs = {{ radiance = \"merged\", reference = \"spectralon_merged\" }}\n\n\
         [stage.basis]\nkind = \"pca\"\ninputs = {{ samples = \"calibrated\" }}\n\n\
         [stage.select]\nkind = \"select_pairs\"\ninputs = {{ basis = \"basis\" }}\npairs = 3\n\n\
         [stage.plan1]\nkind = \"choose_angles\"\ninputs = {{ dense = \"calibrated\", pairs = \"select\" }}\n\
         step_deg = 25.0\nmin_gap_deg = 25.0\nper_round = 3\n\n\
         [stage.sparse1]\nkind = \"capture\"\ndevice = \"replay\"\ndataset = \"recorded\"\n\
         inputs = {{ pairs = \"select\", angles = \"plan1\" }}\n\n\
         [stage.plan_pairs]\nkind = \"choose_angles\"\n\
         inputs = {{ dense = \"calibrated\", pairs = \"select\", basis = \"basis\" }}\n\
         step_deg = 25.0\nmin_gap_deg = 25.0\nper_round = 3\npairs_per_angle = 2\nmin_pairs = 1\n\n\
         [stage.sparse_pairs]\nkind = \"capture\"\ndevice = \"replay\"\ndataset = \"recorded\"\n\
         inputs = {{ pairs = \"select\", angles = \"plan_pairs\" }}\n"
    );
    ws.write("replay.toml", &replay);
    let out = common::pipeline(&ws, &["run", "replay.toml", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let e = events(&String::from_utf8_lossy(&out.stdout));
    // One angle measured: the first round spreads out over the recorded grid.
    assert_eq!(metric(&e, "plan1", "angles_chosen"), 3.0);
    let (angles, pairs) = (metric(&e, "sparse1", "angles"), metric(&e, "sparse1", "pairs"));
    assert_eq!((angles, pairs), (3.0, 3.0), "the replay plays the 3 chosen angles × 3 selected pairs");
    assert!(metric(&e, "sparse1", "frames") > 0.0);
    // With pairs chosen per angle the replay plays each angle's own pairs: 2 per angle on
    // average, at least 1, of the 3 selected.
    let spent = metric(&e, "plan_pairs", "pair_angles_chosen");
    assert!((3.0..=6.0).contains(&spent), "{}", e["plan_pairs"]);
    assert_eq!(metric(&e, "sparse_pairs", "pair_angles"), spent);
    assert_eq!(metric(&e, "sparse_pairs", "angles"), 3.0);
    // What it measured, exported as a dataset, replays whole and byte for byte, each angle its
    // own pairs.
    let exported = common::pipeline(&ws, &["export", "replay.toml", "sparse_pairs", "uneven"]);
    assert!(exported.status.success(), "{}", stderr(&exported));
    ws.write("again.toml", "[stage.again]\nkind = \"capture\"\ndevice = \"replay\"\ndataset = \"uneven\"\n");
    let out = common::pipeline(&ws, &["run", "again.toml", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let again = events(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(again["again"]["outputs"], e["sparse_pairs"]["outputs"], "the replay of the uneven dataset differs");
}

#[test]
fn a_basis_without_theta_d_bins_is_refused_naming_what_to_change() {
    // The basis models the noise of the table's θ_d bins; with `theta_d_bins = 0` there are none,
    // so the input would be ignored: an error, not silence.
    let ws = Workspace::new();
    let mut args = active_job_args("store");
    args.extend(["--only", "plan1", "--set", "plan1.theta_d_bins=0"].map(String::from));
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_pipeline")).args(&args).current_dir(ws.path()).output().unwrap();
    assert!(!out.status.success(), "a basis with theta_d_bins = 0 was accepted");
    let text = stderr(&out);
    assert!(text.contains("theta_d_bins") && text.contains("basis") && text.contains("plan1"), "{text}");
}

/// `pipelines/active_pairs.toml`: select_pairs ranks 8 pairs, each round spends 4 per chosen
/// angle on average among them, and every capture measures at each angle the leading pairs its
/// plan names; the uneven rounds join and reach the reconstruction.
#[test]
fn each_chosen_angle_measures_the_pairs_its_plan_spends_there() {
    let ws = Workspace::new();
    let args = common::pipeline_job_args("active_pairs.toml", "store");
    let out =
        std::process::Command::new(env!("CARGO_BIN_EXE_pipeline")).args(&args).current_dir(ws.path()).output().unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    let e = events(&String::from_utf8_lossy(&out.stdout));
    // Export takes the same overrides as the run, or it would name other keys.
    let sets: Vec<String> = args.windows(2).filter(|w| w[0] == "--set").flat_map(|w| w.to_vec()).collect();
    let export = |stage: &str| {
        let mut args = vec!["export", "--store", "store", &args[1], stage, stage];
        args.extend(sets.iter().map(String::as_str));
        let out = common::pipeline(&ws, &args);
        assert!(out.status.success(), "{}", stderr(&out));
    };
    let selected: serde_json::Value = {
        export("select");
        serde_json::from_str(&std::fs::read_to_string(ws.path().join("select/pairs.json")).unwrap()).unwrap()
    };
    let selected = selected["pairs"].as_array().unwrap().clone();
    assert_eq!(selected.len(), 8);
    let file: toml::Table = std::fs::read_to_string(&args[1]).unwrap().parse().unwrap();
    let per_angle = file["stage"]["plan1"]["pairs_per_angle"].as_integer().unwrap() as f64;
    assert_eq!(per_angle, 4.0);
    let mut uneven = false;
    for r in 1..=7 {
        let (plan, sparse) = (format!("plan{r}"), format!("sparse{r}"));
        let angles = metric(&e, &plan, "angles_chosen");
        if angles == 0.0 {
            continue;
        }
        export(&plan);
        let angles_json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(ws.path().join(&plan).join("angles.json")).unwrap()).unwrap();
        let counts: Vec<usize> = angles_json["steps"]
            .as_array()
            .unwrap()
            .iter()
            .map(|step| {
                let pairs = step["pairs"].as_array().unwrap();
                // Each angle measures a leading part of the ranked pairs, at least the basis's k.
                assert_eq!(pairs[..], selected[..pairs.len()], "{plan}: {step}");
                pairs.len()
            })
            .collect();
        let k = metric(&e, "basis", "components") as usize;
        assert!(counts.iter().all(|&c| (k..=8).contains(&c)), "{plan}: {counts:?} (k = {k})");
        let total: usize = counts.iter().sum();
        assert!(total as f64 <= per_angle * angles, "{plan} spent {total} pairs on {angles} angles");
        assert_eq!(metric(&e, &plan, "pair_angles_chosen"), total as f64);
        // The capture measures exactly what the plan spent.
        assert_eq!(metric(&e, &sparse, "pair_angles"), total as f64, "{sparse}");
        uneven |= counts.iter().any(|&c| c != counts[0]);
    }
    assert!(uneven, "no round spent its pairs unevenly: nothing was chosen");
    assert!(metric(&e, "reconstructed", "acquisition_speedup") > 15.0);
    assert!(metric(&e, "brrdf", "rel_rmse_nonhighlight").is_finite());
}

fn active_file() -> &'static str {
    concat!(env!("CARGO_MANIFEST_DIR"), "/pipelines/active.toml")
}

#[test]
fn pairs_per_angle_that_cannot_be_honoured_is_refused_naming_what_to_change() {
    let ws = Workspace::new();
    // plan1 without its basis input, in a copy of the file.
    let text = std::fs::read_to_string(active_file()).unwrap();
    let with_basis = r#"inputs = { dense = "calibrated", pairs = "select", basis = "basis" }"#;
    assert!(text.contains(with_basis));
    ws.write("no_basis.toml", &text.replacen(with_basis, r#"inputs = { dense = "calibrated", pairs = "select" }"#, 1));
    let refused_in = |file: Option<&str>, sets: &[&str]| {
        let mut args = active_job_args("store");
        if let Some(file) = file {
            args[1] = ws.path().join(file).to_string_lossy().into_owned();
        }
        args.extend(["--only", "plan1"].map(String::from));
        for set in sets {
            args.extend(["--set".to_string(), set.to_string()]);
        }
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_pipeline"))
            .args(&args)
            .current_dir(ws.path())
            .output()
            .unwrap();
        assert!(!out.status.success(), "{sets:?} was accepted");
        stderr(&out)
    };
    let refused = |sets: &[&str]| refused_in(None, sets);
    // Five selected pairs and five per angle: nothing to choose among.
    let text = refused(&["plan1.pairs_per_angle=5"]);
    assert!(text.contains("plan1") && text.contains("holds 5 pairs") && text.contains("select_pairs"), "{text}");
    // `min_pairs` alone would be ignored.
    let text = refused(&["plan1.min_pairs=3"]);
    assert!(text.contains("min_pairs") && text.contains("pairs_per_angle"), "{text}");
    // Spent by the basis's noise: without the basis there is nothing to spend them by.
    let text = refused_in(Some("no_basis.toml"), &["select.pairs=8", "plan1.pairs_per_angle=5"]);
    assert!(text.contains("connect `basis`") && text.contains("plan1"), "{text}");
    // Every angle needs the basis's k pairs at least.
    let text = refused(&["select.pairs=8", "plan1.pairs_per_angle=1"]);
    assert!(text.contains("raise `pairs_per_angle`"), "{text}");
}
