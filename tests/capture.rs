//! The `capture` source stage end to end through the `pipeline` binary: export to a dataset and
//! replay it, bad datasets, device time-outs and failures, thread-count independence.

mod common;
use common::{events, pipeline, replay_pipeline, stderr, tree_snapshot, Workspace, SMALL_CAPTURE};
use std::process::Command;

fn ok(ws: &Workspace, args: &[&str]) -> String {
    let out = pipeline(ws, args);
    assert!(out.status.success(), "{args:?}: {}", stderr(&out));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn an_exported_capture_replays_to_the_same_output() {
    let ws = Workspace::new();
    ws.write("capture.toml", SMALL_CAPTURE);
    let captured = events(&ok(&ws, &["run", "capture.toml", "--json"]));
    let metrics = &captured["dense"]["metrics"];
    assert_eq!(metrics["pairs"], 3.0);
    let frames = metrics["frames"].as_f64().unwrap();
    assert!(frames >= 2.0 * 3.0 + 2.0, "series plus dark frames: {metrics}");
    assert!(metrics["acquisition_hours"].as_f64().unwrap() > metrics["exposure_hours"].as_f64().unwrap());
    ok(&ws, &["export", "capture.toml", "dense", "recorded"]);
    assert!(ws.path().join("recorded/dataset.json").exists() && ws.path().join("recorded/frames/000000.png").exists());
    ws.write("replay.toml", &replay_pipeline("recorded"));
    let replayed = events(&ok(&ws, &["run", "replay.toml", "--json"]));
    assert_eq!(
        replayed["dense"]["outputs"], captured["dense"]["outputs"],
        "replay must reproduce the capture byte for byte"
    );
    assert_eq!(replayed["dense"]["metrics"], captured["dense"]["metrics"]);
    // Identical bytes give identical keys downstream: the merge of the replay is the original's.
    assert_eq!(replayed["merged"]["status"], "cached");
    assert_eq!(replayed["merged"]["outputs"], captured["merged"]["outputs"]);
    assert!(captured["merged"]["metrics"]["rel_rmse"].as_f64().unwrap() < 0.05);
}

/// Each light series' exposure times by (angle, excitation, emission), and the metering seconds
/// its frames record.
fn recorded_series(dir: &std::path::Path) -> std::collections::BTreeMap<String, (Vec<f64>, f64)> {
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("dataset.json")).unwrap()).unwrap();
    let mut series = std::collections::BTreeMap::<String, (Vec<f64>, f64)>::new();
    for frame in manifest["frames"].as_array().unwrap().iter().filter(|f| f["kind"] == "light") {
        let key = format!("{}|{}|{}", frame["angle_deg"], frame["excitation"], frame["emission_nm"]);
        let entry = series.entry(key).or_default();
        entry.0.push(frame["exposure_s"].as_f64().unwrap());
        entry.1 += frame["metering_s"].as_f64().unwrap_or(0.0);
    }
    series
}

/// Metering by timed, noisy test shots (`exposure = "test_shot"`) against the virtual camera's
/// noise-free meter, on every pair at two angles: the brackets agree (on the main job 331 of 340
/// series are identical, the rest one ladder step off at one end), the test shots' time is in
/// the acquisition hours and in the dataset, and a replay of the dataset costs it again.
#[test]
fn test_shots_meter_as_the_noise_free_meter_does_and_their_time_is_counted_and_replayed() {
    let ws = Workspace::new();
    let all_pairs =
        SMALL_CAPTURE.replace("pairs = [[440.0, 440.0], [440.0, 580.0], [520.0, 600.0]]", "pairs = \"all\"");
    ws.write("capture.toml", &all_pairs);
    let oracle = events(&ok(&ws, &["run", "capture.toml", "--json"]));
    ok(&ws, &["export", "capture.toml", "dense", "oracle"]);
    let test_shot = ["--set", "dense.exposure=\"test_shot\""];
    let metered = events(&ok(&ws, &[&["run", "capture.toml", "--json"][..], &test_shot].concat()));
    ok(&ws, &[&["export", "capture.toml", "dense", "metered"][..], &test_shot].concat());
    let (by_oracle, by_shots) =
        (recorded_series(&ws.path().join("oracle")), recorded_series(&ws.path().join("metered")));
    assert_eq!(by_oracle.len(), 340);
    let one_step = |a: f64, b: f64| (a / b).log2().abs() <= 1.0 + 1e-9;
    let mut identical = 0;
    for (key, (oracle_times, _)) in &by_oracle {
        let (times, metering_s) = &by_shots[key];
        identical += usize::from(times == oracle_times);
        assert!(
            one_step(times[0], oracle_times[0]) && one_step(*times.last().unwrap(), *oracle_times.last().unwrap()),
            "{key}: {times:?} against the noise-free meter's {oracle_times:?}"
        );
        // At least one shot (1 ms + 1 s readout), at most four (1.024 s + 1 s each).
        assert!((1.001..=4.0 * 2.024 + 1e-9).contains(metering_s), "{key}: {metering_s} s metering");
    }
    assert!(identical * 10 >= by_oracle.len() * 9, "{identical} of {} brackets identical", by_oracle.len());
    let (m, o) = (&metered["dense"]["metrics"], &oracle["dense"]["metrics"]);
    let metering_hours = m["metering_hours"].as_f64().unwrap();
    let recorded_s: f64 = by_shots.values().map(|s| s.1).sum();
    assert!((metering_hours * 3600.0 - recorded_s).abs() < 1e-6 * recorded_s, "{metering_hours} h, {recorded_s} s");
    assert!(o.get("metering_hours").is_none(), "the noise-free meter costs nothing: {o}");
    let without_metering = m["acquisition_hours"].as_f64().unwrap() - metering_hours;
    let oracle_hours = o["acquisition_hours"].as_f64().unwrap();
    assert!((without_metering / oracle_hours - 1.0).abs() < 0.05, "{without_metering} h against {oracle_hours} h");
    ws.write("replay.toml", &replay_pipeline("metered"));
    let replayed = events(&ok(&ws, &["run", "replay.toml", "--json"]));
    assert_eq!(replayed["dense"]["outputs"], metered["dense"]["outputs"], "byte for byte, metering times included");
    assert_eq!(replayed["dense"]["metrics"], metered["dense"]["metrics"]);
}

/// A recorded dataset reprocessed as if only some of its angles and pairs had been measured
/// (the paper's experiment on a dense capture): the replay plays exactly that subset — its
/// frames are the original's, its merge matches the original's on those settings, its hours are
/// the subset's — and a subset the dataset lacks is an error naming what is missing.
#[test]
fn a_replay_plays_the_angles_and_pairs_it_is_asked_for() {
    let ws = Workspace::new();
    ws.write("capture.toml", SMALL_CAPTURE);
    let captured = events(&ok(&ws, &["run", "capture.toml", "--json"]));
    ok(&ws, &["export", "capture.toml", "dense", "recorded"]);
    // The replay of one angle and one pair of the two angles × three pairs recorded. Merged
    // with each light frame minus its own dark frame, so that the same frames must give the
    // same rates (the default, a dark model fitted to every dark frame of the angle, sees fewer
    // of them in a subset).
    let text = String::from(
        "[stage.dense]\nkind = \"capture\"\ndevice = \"replay\"\ndataset = \"recorded\"\nangles_deg = [100.0]\npairs = [[440.0, 580.0]]\n\n[stage.merged]\nkind = \"hdr_merge\"\ninputs = { capture = \"dense\" }\ndark = \"frame\"\n",
    );
    ws.write("subset.toml", &text);
    let replayed = events(&ok(&ws, &["run", "subset.toml", "--json"]));
    let (sub, all) = (&replayed["dense"]["metrics"], &captured["dense"]["metrics"]);
    assert_eq!((sub["pairs"].as_f64(), sub["angles"].as_f64()), (Some(1.0), Some(1.0)), "{sub}");
    let (sub_hours, all_hours) =
        (sub["acquisition_hours"].as_f64().unwrap(), all["acquisition_hours"].as_f64().unwrap());
    assert!(sub_hours > 0.0 && sub_hours < 0.5 * all_hours, "one series of six: {sub_hours} h of {all_hours} h");
    ok(&ws, &["export", "subset.toml", "merged", "merged_subset"]);
    let per_frame = ["--set", "merged.dark=\"frame\""];
    ok(&ws, &[&["run", "capture.toml"][..], &per_frame].concat());
    ok(&ws, &[&["export", "capture.toml", "merged", "merged_all"][..], &per_frame].concat());
    let check = "import numpy as np, json, sys\n\
        d = sys.argv[1]\n\
        sub = json.load(open(d + '/merged_subset/merge.json'))['settings']\n\
        full = json.load(open(d + '/merged_all/merge.json'))['settings']\n\
        assert len(sub) == 1 and sub[0]['angle_deg'] == 100.0 and sub[0]['emission_nm'] == 580.0, sub\n\
        k = full.index(sub[0])\n\
        a = np.load(d + '/merged_subset/radiance.npy'); b = np.load(d + '/merged_all/radiance.npy')\n\
        assert a.shape[0] == 1 and np.array_equal(a[0], b[k]), 'the same frames merge to the same rates'\n\
        print('numpy ok')";
    common::check_with_numpy(check, ws.path());
    // A subset the dataset did not record names what is missing and what it has.
    ws.write("missing.toml", &text.replace("[[440.0, 580.0]]", "[[440.0, 580.0], [500.0, 660.0]]"));
    let out = pipeline(&ws, &["run", "missing.toml"]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let err = stderr(&out);
    assert!(err.contains("did not record 500→660 nm") && err.contains("440→580 nm"), "{err}");
    ws.write("missing_angle.toml", &text.replace("angles_deg = [100.0]", "angles_deg = [100.0, 45.0]"));
    let err = stderr(&pipeline(&ws, &["run", "missing_angle.toml"]));
    assert!(err.contains("angles_deg") && err.contains("did not record 45°") && err.contains("30°, 100°"), "{err}");
}

/// A lab dataset whose truth block names a material this project cannot build replays, and
/// says on every run — cached too — that its truth metrics are off, instead of dropping them in
/// silence.
#[test]
fn a_truth_naming_an_unknown_material_is_a_warning_on_every_run() {
    let ws = Workspace::new();
    ws.write("capture.toml", SMALL_CAPTURE);
    let captured = events(&ok(&ws, &["run", "capture.toml", "--json"]));
    assert!(captured["dense"].get("warnings").is_none(), "a known material warns of nothing: {}", captured["dense"]);
    ok(&ws, &["export", "capture.toml", "dense", "recorded"]);
    let manifest = ws.path().join("recorded/dataset.json");
    let mut dataset: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&manifest).unwrap()).unwrap();
    dataset["truth"]["material"] = "herpiora_coated".into();
    std::fs::write(&manifest, serde_json::to_string_pretty(&dataset).unwrap()).unwrap();
    ws.write("replay.toml", &replay_pipeline("recorded"));
    let replayed = events(&ok(&ws, &["run", "replay.toml", "--json"]));
    let warnings = replayed["dense"]["warnings"].as_array().cloned().unwrap_or_default();
    assert_eq!(warnings.len(), 1, "{}", replayed["dense"]);
    let warning = warnings[0].as_str().unwrap();
    assert!(warning.contains("`herpiora_coated`") && warning.contains("truth metrics are off"), "{warning}");
    let again = pipeline(&ws, &["run", "replay.toml"]);
    assert!(again.status.success());
    let err = stderr(&again);
    assert!(err.contains("warning: stage `dense`") && err.contains("herpiora_coated"), "cached, still said: {err}");
}

#[test]
fn session_dark_frames_are_taken_once_replay_and_merge_as_well() {
    let ws = Workspace::new();
    ws.write("capture.toml", SMALL_CAPTURE);
    let per_angle = events(&ok(&ws, &["run", "capture.toml", "--json"]));
    let once = events(&ok(&ws, &["run", "capture.toml", "--json", "--set", "dense.dark_frames=\"per_session\""]));
    let darks = |e: &std::collections::BTreeMap<String, serde_json::Value>| {
        e["dense"]["metrics"]["dark_frames"].as_f64().unwrap()
    };
    assert!(darks(&once) < darks(&per_angle), "{} vs {}", darks(&once), darks(&per_angle));
    let hours = |e: &std::collections::BTreeMap<String, serde_json::Value>| {
        e["dense"]["metrics"]["acquisition_hours"].as_f64().unwrap()
    };
    assert!(hours(&once) < hours(&per_angle));
    let rel = |e: &std::collections::BTreeMap<String, serde_json::Value>| {
        e["merged"]["metrics"]["rel_rmse"].as_f64().unwrap()
    };
    assert!(rel(&once) < 0.05 && (rel(&once) - rel(&per_angle)).abs() < 0.01, "{} vs {}", rel(&once), rel(&per_angle));
    ok(&ws, &["export", "capture.toml", "dense", "recorded", "--set", "dense.dark_frames=\"per_session\""]);
    ws.write("replay.toml", &replay_pipeline("recorded"));
    let replayed = events(&ok(&ws, &["run", "replay.toml", "--json"]));
    assert_eq!(replayed["dense"]["outputs"], once["dense"]["outputs"], "the replay keeps the session's darks");
    // The first angle alone: the session's darks were taken after the last angle, which this
    // subset does not reach; they still serve, and the merge is as good.
    ws.write(
        "first.toml",
        &replay_pipeline("recorded")
            .replace("dataset = \"recorded\"\n", "dataset = \"recorded\"\nangles_deg = [30.0]\n"),
    );
    let first = events(&ok(&ws, &["run", "first.toml", "--json"]));
    assert_eq!(first["dense"]["metrics"]["angles"], 1.0);
    // Only the exposure times this angle's series used (7 of the session's 10 measured).
    assert!(darks(&first) > 0.0 && darks(&first) < darks(&once), "{} of {}", darks(&first), darks(&once));
    assert!((rel(&first) - rel(&once)).abs() < 0.01, "{} vs {}", rel(&first), rel(&once));
}

#[test]
fn captures_do_not_depend_on_thread_count() {
    let hash = |threads: &str| {
        let ws = Workspace::new();
        ws.write("capture.toml", SMALL_CAPTURE);
        let out = Command::new(env!("CARGO_BIN_EXE_pipeline"))
            .args(["run", "capture.toml", "--json"])
            .current_dir(ws.path())
            .env("RAYON_NUM_THREADS", threads)
            .output()
            .unwrap();
        events(&String::from_utf8(out.stdout).unwrap())["dense"]["outputs"].clone()
    };
    assert_eq!(hash("1"), hash("3"));
}

fn exported_dataset(ws: &Workspace) -> std::path::PathBuf {
    ws.write("capture.toml", SMALL_CAPTURE);
    ok(ws, &["run", "capture.toml"]);
    ok(ws, &["export", "capture.toml", "dense", "recorded"]);
    ws.path().join("recorded")
}

fn edit_manifest(dir: &std::path::Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("dataset.json");
    let mut manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    edit(&mut manifest);
    std::fs::write(path, serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
}

/// Replays the damaged dataset and returns the failure message; asserts nothing was stored.
/// Problems with the files a replay reads (missing, escaping, unparsable manifest) are found
/// when the pipeline is loaded: a configuration error (exit 2) before the store is touched.
/// Problems inside the frames are found by the replay itself (exit 1).
fn replay_failure(ws: &Workspace) -> String {
    ws.write("replay.toml", &replay_pipeline("recorded"));
    let store = ws.path().join("replay-store");
    let before = tree_snapshot(&store);
    let out = pipeline(ws, &["run", "replay.toml", "--json", "--store", store.to_str().unwrap()]);
    match out.status.code() {
        Some(2) => {
            assert!(before == tree_snapshot(&store), "a configuration error must not touch the store");
            let message = stderr(&out);
            assert!(message.contains("stage `dense` cannot read its `dataset`"), "{message}");
            message
        }
        Some(1) => {
            let captures = store.join("captures");
            assert!(
                !captures.exists() || std::fs::read_dir(&captures).unwrap().count() == 0,
                "a failed validation must store nothing"
            );
            events(&String::from_utf8(out.stdout).unwrap())["dense"]["message"].as_str().unwrap().to_string()
        }
        other => panic!("exit {other:?}: {}", stderr(&out)),
    }
}

#[test]
fn a_missing_frame_is_named() {
    let ws = Workspace::new();
    let dir = exported_dataset(&ws);
    std::fs::remove_file(dir.join("frames/000003.png")).unwrap();
    let message = replay_failure(&ws);
    assert!(message.contains("frames[3] (frames/000003.png)") && message.contains("cannot read"), "{message}");
}

#[test]
fn a_frame_of_the_wrong_size_or_depth_is_named() {
    let ws = Workspace::new();
    let dir = exported_dataset(&ws);
    let wrong_size = fluoro_stages::schema::dataset::encode_frame(10, 10, &[0u16; 100]);
    std::fs::write(dir.join("frames/000001.png"), wrong_size).unwrap();
    let message = replay_failure(&ws);
    assert!(message.contains("frames[1]") && message.contains("10×10 pixels; the setup says 32×24"), "{message}");
    let eight_bit = fluoro_stages::images::heatmap::encode_rgb_png(&vec![0u8; 32 * 24 * 3], 32, 24);
    std::fs::write(dir.join("frames/000001.png"), eight_bit).unwrap();
    let message = replay_failure(&ws);
    assert!(message.contains("16-bit grayscale"), "{message}");
}

#[test]
fn duplicate_missing_dark_and_escaping_paths_are_named() {
    let ws = Workspace::new();
    let dir = exported_dataset(&ws);
    edit_manifest(&dir, |m| {
        let copy = m["frames"][0].clone();
        m["frames"].as_array_mut().unwrap().push(copy);
    });
    let message = replay_failure(&ws);
    assert!(message.contains("duplicates frames[0]"), "{message}");

    let ws = Workspace::new();
    let dir = exported_dataset(&ws);
    edit_manifest(&dir, |m| {
        let frames = m["frames"].as_array_mut().unwrap();
        frames.retain(|f| f["kind"] != "dark");
    });
    assert!(replay_failure(&ws).contains("no dark frame"));

    let ws = Workspace::new();
    let dir = exported_dataset(&ws);
    edit_manifest(&dir, |m| m["frames"][2]["file"] = serde_json::json!("../../etc/passwd"));
    let message = replay_failure(&ws);
    assert!(message.contains("frames[2]") && message.contains("leaves the dataset directory"), "{message}");

    let ws = Workspace::new();
    let dir = exported_dataset(&ws);
    edit_manifest(&dir, |m| m["frames"][1]["metering_s"] = serde_json::json!(-2.0));
    let message = replay_failure(&ws);
    assert!(message.contains("frames[1]") && message.contains("metering -2 s is not a time"), "{message}");
}

/// `spectra = "measured"`: the dataset carries each filter setting's spectrometer reading beside
/// the datasheet (and the measured lamp and QE in their place), a replay carries it on, and a damaged reading is named.
#[test]
fn filter_readings_are_recorded_replayed_and_checked() {
    let ws = Workspace::new();
    ws.write("capture.toml", SMALL_CAPTURE);
    let measured = ["--set", "dense.spectra=\"measured\""];
    ok(&ws, &[&["run", "capture.toml"][..], &measured].concat());
    ok(&ws, &[&["export", "capture.toml", "dense", "recorded"][..], &measured].concat());
    let dir = ws.path().join("recorded");
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("dataset.json")).unwrap()).unwrap();
    let readings = &manifest["spectra"]["filter_transmission"];
    assert_eq!(readings["resolution_fwhm_nm"], 1.5, "{readings}");
    let filters = readings["filters"].as_array().unwrap();
    assert_eq!(filters.len(), 18, "every setting from 380 to 720 nm");
    let lamp = manifest["spectra"]["lamp"].as_array().unwrap().len();
    assert!(filters.iter().all(|f| f["transmission"].as_array().unwrap().len() == lamp));
    // The datasheet capture records none (and its dataset is what it was before).
    ok(&ws, &["run", "capture.toml"]);
    ok(&ws, &["export", "capture.toml", "dense", "datasheet"]);
    let plain: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.path().join("datasheet/dataset.json")).unwrap()).unwrap();
    assert!(plain["spectra"].get("filter_transmission").is_none(), "{}", plain["spectra"]);
    // A replay with a reading connected carries it to the merge unchanged.
    ws.write("replay.toml", &replay_pipeline("recorded"));
    let replayed = events(&ok(&ws, &["run", "replay.toml", "--json"]));
    assert_eq!(replayed["merged"]["status"], "cached", "the replay is the capture, readings included");

    edit_manifest(&dir, |m| {
        m["spectra"]["filter_transmission"]["filters"][2]["transmission"].as_array_mut().unwrap().pop();
    });
    let message = replay_failure(&ws);
    assert!(message.contains("spectra.filter_transmission: filters[2] (centre_nm 420)"), "{message}");
    assert!(message.contains("460 transmission values, but the lamp has 461"), "{message}");
    edit_manifest(&dir, |m| {
        m["spectra"]["filter_transmission"]["filters"][2] = m["spectra"]["filter_transmission"]["filters"][1].clone();
    });
    assert!(replay_failure(&ws).contains("each filter setting is recorded once"));
    edit_manifest(&dir, |m| {
        m["spectra"]["filter_transmission"]["filters"][2]["centre_nm"] = serde_json::json!(420.0);
        m["spectra"]["filter_transmission"]["resolution_fwhm_nm"] = serde_json::json!(5.0);
    });
    let message = replay_failure(&ws);
    assert!(message.contains("resolution_fwhm_nm 5") && message.contains("finer spectrometer"), "{message}");
}

#[test]
fn non_finite_truth_and_bad_json_are_named() {
    let ws = Workspace::new();
    let dir = exported_dataset(&ws);
    let path = dir.join("truth/rates.npy");
    let mut rates = stage_api::npy::decode::<f32>(&std::fs::read(&path).unwrap()).unwrap();
    rates.data[5] = f32::NAN;
    std::fs::write(&path, stage_api::npy::encode(&rates)).unwrap();
    assert!(replay_failure(&ws).contains("NaN"));
    std::fs::write(dir.join("dataset.json"), "{ \"format\": ").unwrap();
    let message = replay_failure(&ws);
    assert!(message.contains("dataset.json") && message.contains("line 1"), "{message}");
}

#[test]
fn timeouts_are_retried_and_a_dead_camera_keeps_its_frames() {
    let ws = Workspace::new();
    ws.write("capture.toml", SMALL_CAPTURE);
    let clean = events(&ok(&ws, &["run", "capture.toml", "--json"]));
    let flaky = events(&ok(&ws, &["run", "capture.toml", "--json", "--set", "dense.fault_timeout_every=4"]));
    assert_eq!(flaky["dense"]["metrics"]["frames"], clean["dense"]["metrics"]["frames"], "every frame is still taken");
    let extra = flaky["dense"]["metrics"]["acquisition_hours"].as_f64().unwrap()
        - clean["dense"]["metrics"]["acquisition_hours"].as_f64().unwrap();
    assert!(extra > 0.0, "time-outs cost time");

    let out = pipeline(&ws, &["run", "capture.toml", "--json", "--set", "dense.fault_fail_after_frames=5"]);
    assert_eq!(out.status.code(), Some(1));
    let message = events(&String::from_utf8(out.stdout).unwrap())["dense"]["message"].as_str().unwrap().to_string();
    assert!(
        message.contains("5 frames were taken before the failure") && message.contains("partial-captures"),
        "{message}"
    );
    let partial = std::fs::read_dir(ws.path().join("partial-captures")).unwrap().next().unwrap().unwrap().path();
    assert_eq!(std::fs::read_dir(partial.join("frames")).unwrap().count(), 5);
}

#[test]
fn bad_capture_parameters_are_configuration_errors() {
    let ws = Workspace::new();
    ws.write("capture.toml", &SMALL_CAPTURE.replace("fluorescent_pink", "fluorescent_purple"));
    let out = pipeline(&ws, &["run", "capture.toml"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("unknown material; choose one of: fluorescent_yellow"), "{}", stderr(&out));
    ws.write("capture.toml", &SMALL_CAPTURE.replace("[520.0, 600.0]", "[600.0, 520.0]"));
    let out = pipeline(&ws, &["run", "capture.toml"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("not a measurable pair"), "{}", stderr(&out));
}

#[test]
fn float_exr_frames_replay_and_nan_is_named() {
    let ws = Workspace::new();
    let dir = exported_dataset(&ws);
    // Raw DN as floats, as some camera SDKs write them.
    let values: Vec<f32> = (0..32 * 24).map(|i| 200.0 + i as f32 * 0.5).collect();
    std::fs::write(dir.join("frames/000000.exr"), fluoro_stages::schema::dataset::encode_exr_frame(32, 24, &values))
        .unwrap();
    edit_manifest(&dir, |m| m["frames"][0]["file"] = serde_json::json!("frames/000000.exr"));
    ws.write("replay.toml", &replay_pipeline("recorded"));
    let replayed = events(&ok(&ws, &["run", "replay.toml", "--json"]));
    assert_eq!(replayed["dense"]["status"], "ran");
    let mut bad = values.clone();
    bad[40] = f32::NAN;
    std::fs::write(dir.join("frames/000000.exr"), fluoro_stages::schema::dataset::encode_exr_frame(32, 24, &bad))
        .unwrap();
    let message = replay_failure(&ws);
    assert!(message.contains("frames[0] (frames/000000.exr)") && message.contains("pixel (8, 1) is NaN"), "{message}");
}

const CALIBRATION: &str = r#"
[stage.sample]
kind = "capture"
material = "fluorescent_orange"
angles_deg = [40.0]
width = 48
height = 48

[stage.reference]
kind = "capture"
material = "spectralon"
angles_deg = [10.0]
width = 48
height = 48

[stage.sample_merged]
kind = "hdr_merge"
inputs = { capture = "sample" }

[stage.reference_merged]
kind = "hdr_merge"
inputs = { capture = "reference" }

[stage.calibrated]
kind = "calibrate"
inputs = { radiance = "sample_merged", reference = "reference_merged" }
"#;

#[test]
fn calibration_removes_crosstalk_and_matches_the_truth() {
    let ws = Workspace::new();
    ws.write("p.toml", CALIBRATION);
    let corrected = events(&ok(&ws, &["run", "p.toml", "--json"]))["calibrated"]["metrics"].clone();
    let raw = events(&ok(&ws, &["run", "p.toml", "--json", "--set", "calibrated.crosstalk_correction=false"]))
        ["calibrated"]["metrics"]
        .clone();
    let metric = |m: &serde_json::Value, name: &str| m[name].as_f64().unwrap();
    assert!(
        metric(&corrected, "crosstalk_residual") < metric(&raw, "crosstalk_residual") / 3.0,
        "{corrected} vs {raw}"
    );
    assert!(metric(&corrected, "rel_rmse_diagonal") < 0.02, "{corrected}");
    assert!(metric(&corrected, "rel_rmse_fluorescence_far") < 0.05, "{corrected}");
    assert!(metric(&corrected, "reciprocity_residual") < 0.05, "{corrected}");
    ok(&ws, &["export", "p.toml", "calibrated", "samples"]);
    let calibration: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ws.path().join("samples/calibration.json")).unwrap()).unwrap();
    assert_eq!(calibration["settings"].as_array().unwrap().len(), 170);
    let wi = stage_api::npy::decode::<f32>(&std::fs::read(ws.path().join("samples/wi.npy")).unwrap()).unwrap();
    assert_eq!(wi.shape, vec![1, 48, 48, 3]);
}

/// A sample captured with its optics measured and a Spectralon with the datasheet's: calibration
/// uses the sample's and says the two differ; with both measured it says nothing.
#[test]
fn calibration_warns_when_sample_and_reference_record_different_spectra() {
    let ws = Workspace::new();
    ws.write("p.toml", CALIBRATION);
    let warnings = |args: &[&str]| {
        let run = events(&ok(&ws, &[&["run", "p.toml", "--json"][..], args].concat()));
        run["calibrated"]["warnings"].as_array().cloned().unwrap_or_default()
    };
    let mixed = warnings(&["--set", "sample.spectra=\"measured\""]);
    assert_eq!(mixed.len(), 1, "{mixed:?}");
    let text = mixed[0].as_str().unwrap();
    assert!(text.contains("the radiance records measured spectra and the reference datasheet spectra"), "{text}");
    let both = warnings(&["--set", "sample.spectra=\"measured\"", "--set", "reference.spectra=\"measured\""]);
    assert!(both.is_empty(), "{both:?}");
}

#[test]
fn calibration_without_a_diagonal_reference_says_what_to_capture() {
    let ws = Workspace::new();
    ws.write(
        "p.toml",
        &CALIBRATION.replace("material = \"spectralon\"", "material = \"spectralon\"\npairs = [[440.0, 460.0]]"),
    );
    let out = pipeline(&ws, &["run", "p.toml", "--json"]);
    assert_eq!(out.status.code(), Some(1));
    let message =
        events(&String::from_utf8(out.stdout).unwrap())["calibrated"]["message"].as_str().unwrap().to_string();
    assert!(message.contains("holds no diagonal pair") && message.contains("pairs = \"all\""), "{message}");
}

#[test]
fn resampled_brrdf_exports_as_a_merl_file() {
    let ws = Workspace::new();
    ws.write("p.toml", &format!("{CALIBRATION}\n[stage.binned]\nkind = \"resample\"\ninputs = {{ samples = \"calibrated\" }}\nbins = 8\nmerl = true\n"));
    let run = events(&ok(&ws, &["run", "p.toml", "--json"]));
    assert!(run["binned"]["metrics"]["solver_residual"].as_f64().unwrap() <= 1e-6);
    ok(&ws, &["export", "p.toml", "binned", "brdf"]);
    let bytes = std::fs::read(ws.path().join("brdf/merl.binary")).unwrap();
    assert_eq!(bytes.len(), 12 + 3 * 1_458_000 * 8);
    assert_eq!(&bytes[..12], &[90, 0, 0, 0, 90, 0, 0, 0, 180, 0, 0, 0]);
    let red_at = |index: usize| f64::from_le_bytes(bytes[12 + 8 * index..20 + 8 * index].try_into().unwrap()) / 1500.0;
    let value = red_at(45 + 180 * 30 + 180 * 90 * 20);
    assert!(value > 0.05 && value < 1.0, "an orange paint reflects red light: {value} sr⁻¹");
    let tensor = stage_api::npy::decode::<f32>(&std::fs::read(ws.path().join("brdf/brrdf.npy")).unwrap()).unwrap();
    assert_eq!(tensor.shape, vec![170, 8, 8, 8]);
}

#[test]
fn pca_of_calibrated_samples_and_its_hard_cases() {
    let ws = Workspace::new();
    let with_pca = format!("{CALIBRATION}\n[stage.basis]\nkind = \"pca\"\ninputs = {{ samples = \"calibrated\" }}\n");
    ws.write("p.toml", &with_pca);
    let run = events(&ok(&ws, &["run", "p.toml", "--json"]));
    let m = &run["basis"]["metrics"];
    assert!(m["components_01pct"].as_f64().unwrap() >= m["components_1pct"].as_f64().unwrap());
    assert!(m["residual_energy"].as_f64().unwrap() < 1e-3, "auto picks enough components: {m}");
    ok(&ws, &["export", "p.toml", "basis", "basis"]);
    let basis = stage_api::npy::decode::<f64>(&std::fs::read(ws.path().join("basis/basis.npy")).unwrap()).unwrap();
    assert_eq!(basis.shape, vec![170, m["components"].as_f64().unwrap() as usize]);
    // Columns of the basis are orthonormal.
    let k = basis.shape[1];
    for a in 0..k {
        for b in 0..k {
            let dot: f64 = (0..170).map(|p| basis.data[p * k + a] * basis.data[p * k + b]).sum();
            assert!((dot - if a == b { 1.0 } else { 0.0 }).abs() < 1e-9);
        }
    }
    // A non-fluorescent sample: every off-diagonal column is (nearly) zero, the matrix rank-deficient.
    let plain = events(&ok(&ws, &["run", "p.toml", "--json", "--set", "sample.material=\"glossy_blue\""]));
    assert_eq!(plain["basis"]["status"], "ran", "{}", plain["basis"]);
    // Pairs missing at a dense angle: a clear error.
    let out = pipeline(&ws, &["run", "p.toml", "--json", "--set", "sample.pairs=[[440.0, 440.0]]"]);
    assert_eq!(out.status.code(), Some(1));
    let message = events(&String::from_utf8(out.stdout).unwrap())["basis"]["message"].as_str().unwrap().to_string();
    assert!(message.contains("PCA needs every pair"), "{message}");
}

/// The PCA-steered loop at test scale, from a single dense angle: basis, selection (with pairs
/// the rig cannot measure), a sparse capture, its calibration, and the reconstruction, compared
/// with the truth and with a dense capture at the sparse angles.
const STEERED: &str = r#"
[stage.select]
kind = "select_pairs"
inputs = { basis = "basis" }
pairs = 5
unavailable = [[560.0, 560.0], [600.0, 600.0]]

[stage.sparse]
kind = "capture"
inputs = { pairs = "select" }
material = "fluorescent_orange"
angles_deg = [70.0, 100.0]
width = 48
height = 48
seed = 7

[stage.sparse_merged]
kind = "hdr_merge"
inputs = { capture = "sparse" }

[stage.sparse_calibrated]
kind = "calibrate"
inputs = { radiance = "sparse_merged", reference = "reference_merged" }

[stage.check]
kind = "capture"
material = "fluorescent_orange"
angles_deg = [70.0, 100.0]
width = 48
height = 48
seed = 8

[stage.check_merged]
kind = "hdr_merge"
inputs = { capture = "check" }

[stage.check_calibrated]
kind = "calibrate"
inputs = { radiance = "check_merged", reference = "reference_merged" }

[stage.reconstructed]
kind = "reconstruct"
inputs = { basis = "basis", dense = "calibrated", sparse = "sparse_calibrated", reference = "check_calibrated" }
"#;

#[test]
fn pca_steered_reconstruction_from_one_dense_angle_matches_truth_and_a_dense_capture() {
    let ws = Workspace::new();
    let file =
        format!("{CALIBRATION}\n[stage.basis]\nkind = \"pca\"\ninputs = {{ samples = \"calibrated\" }}\n{STEERED}");
    ws.write("p.toml", &file);
    let run = events(&ok(&ws, &["run", "p.toml", "--json"]));
    let m = &run["reconstructed"]["metrics"];
    let metric = |name: &str| m[name].as_f64().unwrap_or(f64::NAN);
    assert_eq!(metric("measured_pairs"), 5.0, "{m}");
    // Measured: per pair (own peak) median 31.5 dB off the highlight, 29.6 dB on it (the worst
    // pairs are next to the diagonal: the filters' tails); pooled over pairs 54.8 and 67.1 dB;
    // 0.86 % overall and 0.66 % on the diagonal (27.5 / 22.8 / 52.7 / 55.6 dB, 2.4 % and 0.96 %
    // while the 380 nm leak was left in and pairs past k came in list order). Margins 1.5 dB
    // and a quarter of each error (the run is deterministic).
    assert!(metric("psnr_nonspecular_median_db") > 30.0 && metric("psnr_specular_median_db") > 28.1, "{m}");
    assert!(metric("psnr_nonspecular_pooled_db") > 53.3 && metric("psnr_specular_pooled_db") > 65.6, "{m}");
    assert!(metric("rel_rmse") < 0.011 && metric("rel_rmse_diagonal") < 0.0085, "{m}");
    // Against a dense capture of the same angles (with its own noise): close, not identical.
    assert!(metric("rel_rmse_vs_dense") < 0.03 && metric("rel_rmse_vs_dense") > 0.0, "{m}");
    assert!(metric("acquisition_speedup") > 1.0, "{m}");
    // The selection respected what the rig cannot measure.
    ok(&ws, &["export", "p.toml", "select", "sel"]);
    let chosen = std::fs::read_to_string(ws.path().join("sel/pairs.json")).unwrap();
    let list: serde_json::Value = serde_json::from_str(&chosen).unwrap();
    for pair in list["pairs"].as_array().unwrap() {
        let (e, o) = (pair["excitation"]["band"].as_f64().unwrap(), pair["emission"].as_f64().unwrap());
        assert!(!(e == o && (e == 560.0 || e == 600.0)), "{chosen}");
    }
    // A non-fluorescent material: the off-diagonal columns are all noise (rank-deficient); the
    // reconstruction still matches the truth on the diagonal.
    let set = |m: &str| ["sample", "sparse", "check"].map(|s| format!("{s}.material=\"{m}\""));
    let mut args = vec!["run", "p.toml", "--json"];
    let glossy = set("glossy_blue");
    for s in &glossy {
        args.extend(["--set", s.as_str()]);
    }
    let plain = events(&ok(&ws, &args));
    let m = &plain["reconstructed"]["metrics"];
    assert!(m["rel_rmse_diagonal"].as_f64().unwrap() < 0.015, "{m}");
    // Without fluorescence every scored pair is a reflection (measured: median 48.2 dB, minimum
    // 35.7 dB off the highlight; pooled 53.5 dB; 46.9 / 35.8 / 51.7 dB with pairs past k in list
    // order, 44.0 dB median when they minimised the summed rather than the relative noise).
    let plain_metric = |name: &str| m[name].as_f64().unwrap_or(f64::NAN);
    assert!(plain_metric("psnr_nonspecular_median_db") > 46.7 && plain_metric("psnr_nonspecular_min_db") > 34.2, "{m}");
    assert!(plain_metric("psnr_nonspecular_pooled_db") > 52.0, "{m}");
    assert!(m["rel_rmse_fluorescence"].is_null(), "no fluorescence to be relative to: {m}");
}
