//! End-to-end behaviour of the engine through the `pipeline-testkit` binary: caching, early
//! cutoff, failures, sources, file inputs, corruption repair, plan reasons, sweeps, gc, export.

mod common;
use common::{events, status_of, stderr, Workspace};

const CHAIN: &str = r#"[pipeline]
name = "chain"

[stage.start]
kind = "number"
value = 1.2
tag = "start"

[stage.rounded]
kind = "round"
inputs = { x = "start" }
tag = "rounded"

[stage.total]
kind = "add"
inputs = { a = "rounded.rounded", b = "start" }
offset = 10
tag = "total"

[stage.side]
kind = "add"
inputs = { a = "rounded.rounded" }
tag = "side"
"#;

#[test]
fn second_run_is_fully_cached_and_json_events_are_complete() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    let first = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(first["summary"]["ran"], 4);
    assert_eq!(first["total"]["metrics"]["sum"], 12.2);
    let event = &first["total"];
    for field in ["event", "stage", "kind", "key", "status", "seconds", "metrics", "outputs"] {
        assert!(event.get(field).is_some(), "event lacks `{field}`: {event}");
    }
    assert_eq!(event["kind"], "add");
    assert_eq!(event["key"].as_str().unwrap().len(), 64);
    assert!(event["outputs"]["sum"]["bytes"].as_u64().unwrap() > 0);
    ws.clear_log();
    let second = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(second["summary"]["cached"], 4);
    assert_eq!(second["summary"]["ran"], 0);
    assert_eq!(second["total"]["metrics"]["sum"], 12.2, "cached stages report the metrics recorded when they ran");
    assert!(ws.log().is_empty(), "nothing may recompute: {:?}", ws.log());
}

#[test]
fn early_cutoff_stops_at_identical_output() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    ws.ok(&["run", "p.toml"]);
    ws.clear_log();
    // 1.2 -> 1.4 still rounds to 1: `rounded` reruns, but `side` sees identical bytes.
    let out = events(&ws.ok(&["run", "p.toml", "--json", "--set", "start.value=1.4"]));
    assert_eq!(status_of(&out, "start"), "ran");
    assert_eq!(status_of(&out, "rounded"), "ran");
    assert_eq!(status_of(&out, "side"), "cached");
    assert_eq!(status_of(&out, "total"), "ran", "total also reads `start` directly");
    assert_eq!(ws.log(), vec!["start", "rounded", "total"]);
}

#[test]
fn only_runs_the_named_stages_and_their_inputs_and_keeps_the_full_run_record() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    ws.ok(&["run", "p.toml"]);
    ws.clear_log();
    let partial = events(&ws.ok(&["run", "p.toml", "--json", "--only", "side", "--set", "start.value=2.6"]));
    assert_eq!(ws.log(), vec!["start", "rounded", "side"], "`total` is not needed by `side`");
    assert_eq!(partial["summary"]["ran"], 3);
    assert!(!partial.contains_key("total"));
    // gc keeps the full run's outputs: the partial run did not replace its record.
    ws.ok(&["gc"]);
    ws.clear_log();
    ws.ok(&["run", "p.toml"]);
    assert!(ws.log().is_empty(), "{:?}", ws.log());
    // A sweep restricted the same way.
    let out = ws.ok(&["sweep", "p.toml", "--only", "total", "--set", "start.value=1.2,3.7", "--format", "csv"]);
    assert!(out.contains("total.sum") && !out.contains("side.sum"), "{out}");
    let error = ws.run(&["run", "p.toml", "--only", "totl"]);
    assert_eq!(error.status.code(), Some(2));
    assert!(common::stderr(&error).contains("did you mean `total`"), "{}", common::stderr(&error));
}

#[test]
fn parameter_spelling_does_not_change_keys() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    ws.ok(&["run", "p.toml"]);
    let respelled = CHAIN
        .replace("value = 1.2", "# same value, other spelling\nvalue = 1.20\ndelay_ms = 0")
        .replace("offset = 10", "offset = 10.0");
    ws.write("p.toml", &respelled);
    ws.clear_log();
    let out = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(out["summary"]["cached"], 4, "{out:?}");
}

#[test]
fn output_hashes_do_not_depend_on_jobs() {
    let hashes = |jobs: &str| {
        let ws = Workspace::new();
        ws.write("p.toml", CHAIN);
        let out = events(&ws.ok(&["run", "p.toml", "--json", "--jobs", jobs]));
        out.iter()
            .filter(|(k, _)| *k != "summary")
            .map(|(k, v)| (k.clone(), (v["key"].clone(), v["outputs"].clone())))
            .collect::<Vec<_>>()
    };
    assert_eq!(hashes("1"), hashes("8"));
}

#[test]
fn failure_skips_descendants_and_keep_going_finishes_the_rest() {
    let ws = Workspace::new();
    ws.write(
        "p.toml",
        r#"
[stage.broken]
kind = "fail"
message = "the lamp did not ignite"

[stage.after]
kind = "add"
inputs = { a = "broken" }

[stage.independent]
kind = "number"
value = 3
delay_ms = 200
"#,
    );
    let out = ws.run(&["run", "p.toml", "--json", "--keep-going", "--jobs", "1"]);
    assert_eq!(out.status.code(), Some(1));
    let ev = events(&String::from_utf8(out.stdout.clone()).unwrap());
    assert_eq!(status_of(&ev, "broken"), "failed");
    assert!(ev["broken"]["message"].as_str().unwrap().contains("the lamp did not ignite"));
    assert_eq!(status_of(&ev, "after"), "skipped");
    assert!(ev["after"]["message"].as_str().unwrap().contains("broken"));
    assert_eq!(status_of(&ev, "independent"), "ran");
    assert_eq!(ev["summary"]["failed"], 1);
    assert!(common::stderr(&out).contains("FAILED broken: the lamp did not ignite"));
}

#[test]
fn without_keep_going_no_new_stage_starts_after_a_failure() {
    let ws = Workspace::new();
    ws.write(
        "p.toml",
        r#"
[stage.broken]
kind = "fail"
message = "boom"

[stage.later]
kind = "number"
value = 1
"#,
    );
    let out = ws.run(&["run", "p.toml", "--json", "--jobs", "1"]);
    assert_eq!(out.status.code(), Some(1));
    let ev = events(&String::from_utf8(out.stdout.clone()).unwrap());
    assert_eq!(status_of(&ev, "later"), "skipped");
    assert!(ev["later"]["message"].as_str().unwrap().contains("--keep-going"));
}

const SOURCE: &str = r#"
[stage.reading]
kind = "probe"
sensor = "sensor.txt"

[stage.scaled]
kind = "add"
inputs = { a = "reading" }
offset = 1
"#;

#[test]
fn sources_capture_once_and_recapture_keeps_the_old_capture() {
    let ws = Workspace::new();
    ws.write("p.toml", SOURCE);
    ws.write("sensor.txt", "5");
    let first = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(first["scaled"]["metrics"]["sum"], 6.0);
    // The world changes, but a capture is a record of the past: it is reused.
    ws.write("sensor.txt", "7");
    let second = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(status_of(&second, "reading"), "cached");
    assert_eq!(second["scaled"]["metrics"]["sum"], 6.0);
    let third = events(&ws.ok(&["run", "p.toml", "--json", "--recapture", "reading"]));
    assert_eq!(status_of(&third, "reading"), "ran");
    assert_eq!(third["scaled"]["metrics"]["sum"], 8.0);
    let captures = std::fs::read_dir(ws.store().join("captures")).unwrap().next().unwrap().unwrap().path();
    assert_eq!(std::fs::read_dir(captures).unwrap().count(), 2, "a new capture never overwrites an old one");
    ws.ok(&["gc"]);
    let fsck = ws.ok(&["fsck"]);
    assert!(fsck.contains(": 0 problems"), "{fsck}");
}

#[test]
fn recapture_of_unknown_stage_is_a_configuration_error() {
    let ws = Workspace::new();
    ws.write("p.toml", SOURCE);
    let out = ws.run(&["run", "p.toml", "--recapture", "readng"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(common::stderr(&out).contains("did you mean `reading`"), "{}", common::stderr(&out));
}

#[test]
fn exclusive_resources_never_overlap() {
    let ws = Workspace::new();
    ws.write(
        "p.toml",
        r#"
[stage.a]
kind = "probe"
sensor = "s.txt"
delay_ms = 150
tag = "a"

[stage.b]
kind = "probe"
sensor = "s.txt"
delay_ms = 150
tag = "b"
"#,
    );
    ws.write("s.txt", "1");
    ws.ok(&["run", "p.toml", "--jobs", "4"]);
    let mut spans = vec![];
    for dir in std::fs::read_dir(ws.store().join("captures")).unwrap() {
        for file in std::fs::read_dir(dir.unwrap().path()).unwrap() {
            let record: serde_json::Value =
                serde_json::from_slice(&std::fs::read(file.unwrap().path()).unwrap()).unwrap();
            let p = &record["action"]["provenance"];
            spans.push((p["start_unix"].as_f64().unwrap(), p["end_unix"].as_f64().unwrap()));
        }
    }
    spans.sort_by(|x, y| x.0.total_cmp(&y.0));
    assert_eq!(spans.len(), 2);
    assert!(spans[0].1 <= spans[1].0, "stages holding `turntable` overlapped: {spans:?}");
}

#[test]
fn file_stage_key_follows_content_not_timestamps() {
    let ws = Workspace::new();
    ws.write("p.toml", "[stage.input]\nkind = \"file\"\npath = \"data\"\n");
    ws.write("data/a.txt", "alpha");
    ws.write("data/sub/b.txt", "beta");
    let first = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(status_of(&first, "input"), "ran");
    // Rewriting identical bytes changes the mtime: rehashed, same key, cached.
    ws.write("data/a.txt", "alpha");
    let second = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(status_of(&second, "input"), "cached");
    ws.write("data/sub/b.txt", "beta2");
    let third = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(status_of(&third, "input"), "ran");
    ws.ok(&["export", "p.toml", "input", "out"]);
    assert_eq!(std::fs::read_to_string(ws.path().join("out/sub/b.txt")).unwrap(), "beta2");
}

#[test]
fn missing_input_file_is_a_configuration_error_with_its_path() {
    let ws = Workspace::new();
    ws.write("p.toml", "[stage.input]\nkind = \"file\"\npath = \"absent.csv\"\n");
    let out = ws.run(&["run", "p.toml", "--json"]);
    assert_eq!(out.status.code(), Some(2), "found when the pipeline is loaded, before the store is touched");
    let message = stderr(&out);
    assert!(message.contains("absent.csv") && message.contains("stage `input` cannot read its `path`"), "{message}");
    assert!(!ws.store().exists());
}

#[test]
fn corrupt_object_is_detected_quarantined_and_recomputed() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    ws.ok(&["run", "p.toml"]);
    let object = ws.object_of("p.toml", "start");
    std::fs::write(&object, "9.9").unwrap(); // same size as "1.2": only a rehash can tell
    let fsck = ws.run(&["fsck"]);
    assert_eq!(fsck.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&fsck.stdout).contains("corrupt:"));
    ws.clear_log();
    // `total` must rerun (offset changed) and so reads the corrupt input.
    let out = events(&ws.ok(&["run", "p.toml", "--json", "--set", "total.offset=20"]));
    assert_eq!(out["total"]["metrics"]["sum"], 22.2, "the corrupt value must never be used");
    assert!(ws.log().contains(&"start".to_string()), "the producer is recomputed: {:?}", ws.log());
    assert!(ws.store().join("quarantine").read_dir().unwrap().count() >= 1);
    assert!(ws.ok(&["fsck"]).contains(": 0 problems"));
}

#[test]
fn corrupt_capture_is_reported_as_lost() {
    let ws = Workspace::new();
    ws.write("p.toml", SOURCE);
    ws.write("sensor.txt", "5");
    ws.ok(&["run", "p.toml"]);
    std::fs::write(ws.object_of("p.toml", "reading"), "4.0").unwrap(); // same size: found only by rehashing
                                                                       // Found on the cached hit itself (its stamp moved, so it is rehashed), not only when a
                                                                       // downstream stage reads it: nothing downstream reruns here.
    let out = ws.run(&["run", "p.toml", "--json"]);
    assert_eq!(out.status.code(), Some(1));
    let ev = events(&String::from_utf8(out.stdout.clone()).unwrap());
    let message = ev["reading"]["message"].as_str().unwrap();
    assert!(message.contains("cannot be recomputed") && message.contains("--recapture reading"), "{message}");
    assert_eq!(ev["scaled"]["status"], "skipped");
    // Capturing again writes the object anew (the corrupt one was quarantined, never reused).
    let again = events(&ws.ok(&["run", "p.toml", "--json", "--recapture", "reading"]));
    assert_eq!(again["reading"]["metrics"]["value"], 5.0);
    assert!(ws.ok(&["fsck"]).contains(": 0 problems"));
}

#[test]
fn plan_explains_why() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    let never = ws.ok(&["plan", "p.toml"]);
    assert!(never.lines().next().unwrap().contains("never run"), "{never}");
    ws.ok(&["run", "p.toml"]);
    let plan = ws.ok(&["plan", "p.toml", "--set", "total.offset=11"]);
    let total = plan.lines().find(|l| l.starts_with("total")).unwrap();
    assert!(total.contains("will run") && total.contains("parameter `offset` changed from 10.0 to 11.0"), "{plan}");
    assert!(plan.lines().find(|l| l.starts_with("start")).unwrap().contains("cached"));
    let plan = ws.ok(&["plan", "p.toml", "--set", "start.value=3.0"]);
    let rounded = plan.lines().find(|l| l.starts_with("rounded")).unwrap();
    assert!(rounded.contains("may run") && rounded.contains("early cutoff"), "{plan}");
    // The last run saw other inputs: a stage whose own inputs differ says which.
    ws.ok(&["run", "p.toml", "--set", "start.value=2.6"]);
    let plan = ws.ok(&["plan", "p.toml", "--set", "total.offset=11"]);
    assert!(plan.lines().find(|l| l.starts_with("start")).unwrap().contains("cached"), "1.2 is still stored: {plan}");
    let total = plan.lines().find(|l| l.starts_with("total")).unwrap();
    assert!(total.contains("input `a` changed") && total.contains("input `b` changed"), "{plan}");
}

#[test]
fn plan_reports_a_kind_version_bump() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    ws.ok(&["run", "p.toml"]);
    // Simulate results recorded by an older implementation of `add`.
    let runs = ws.store().join("runs");
    let path = std::fs::read_dir(&runs).unwrap().next().unwrap().unwrap().path();
    let mut record: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    record["stages"]["total"]["kind_version"] = serde_json::json!(0);
    record["stages"]["total"]["key"] = serde_json::json!("0".repeat(64));
    std::fs::write(&path, serde_json::to_vec(&record).unwrap()).unwrap();
    let action = ws.store().join("actions");
    let mut removed = false;
    for prefix in std::fs::read_dir(&action).unwrap() {
        for file in std::fs::read_dir(prefix.unwrap().path()).unwrap() {
            let file = file.unwrap().path();
            let a: serde_json::Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
            if a["stage"] == "total" {
                std::fs::remove_file(file).unwrap();
                removed = true;
            }
        }
    }
    assert!(removed);
    let plan = ws.ok(&["plan", "p.toml"]);
    assert!(
        plan.lines().find(|l| l.starts_with("total")).unwrap().contains("kind version bumped from 0 to 1"),
        "{plan}"
    );
}

#[test]
fn plan_names_recapture() {
    let ws = Workspace::new();
    ws.write("p.toml", SOURCE);
    ws.write("sensor.txt", "5");
    ws.ok(&["run", "p.toml"]);
    let plan = ws.ok(&["plan", "p.toml", "--recapture", "reading"]);
    assert!(plan.lines().next().unwrap().contains("recapture asked"), "{plan}");
}

#[test]
fn graph_is_dot_coloured_by_status() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    ws.ok(&["run", "p.toml"]);
    let dot = ws.ok(&["graph", "p.toml", "--set", "total.offset=1"]);
    assert!(dot.starts_with("digraph \"chain\" {"), "{dot}");
    assert!(dot.contains("\"start\" -> \"rounded\""));
    assert!(dot.contains("\"start\" [label=\"start\\n(number)\\ncached\", fillcolor=palegreen]"), "{dot}");
    assert!(dot.contains("fillcolor=orange"), "total will run: {dot}");
}

#[test]
fn sweep_runs_shared_prefixes_once() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    let out = ws.run(&[
        "sweep",
        "p.toml",
        "--set",
        "total.offset=1,2,3",
        "--set",
        "side.offset=0,5",
        "--metrics",
        "total.sum,side.sum",
        "--format",
        "csv",
    ]);
    assert!(out.status.success(), "{}", common::stderr(&out));
    let table = String::from_utf8(out.stdout.clone()).unwrap();
    let mut lines = table.lines();
    assert_eq!(lines.next().unwrap(), "total.offset,side.offset,total.sum,side.sum");
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 6);
    assert!(rows.contains(&"3,5,5.2,6"), "{table}");
    let log = ws.log();
    let count = |tag: &str| log.iter().filter(|t| *t == tag).count();
    assert_eq!((count("start"), count("rounded"), count("total"), count("side")), (1, 1, 3, 2), "{log:?}");
    assert!(common::stderr(&out).contains("7 distinct stage runs for 24 stage instances"), "{}", common::stderr(&out));
    // The whole sweep is cached now, and sweep results are gc roots.
    ws.ok(&["gc"]);
    ws.clear_log();
    ws.ok(&["sweep", "p.toml", "--set", "total.offset=1,2,3", "--set", "side.offset=0,5"]);
    assert!(ws.log().is_empty());
}

#[test]
fn gc_removes_what_no_run_reaches() {
    let ws = Workspace::new();
    ws.write("p.toml", &CHAIN.replace("value = 1.2", "value = 1.2\npadding_bytes = 100000"));
    ws.ok(&["run", "p.toml"]);
    ws.ok(&["run", "p.toml", "--set", "start.value=2.5"]);
    let report = ws.ok(&["gc"]);
    assert!(report.starts_with("removed ") && !report.starts_with("removed 0 "), "{report}");
    assert!(ws.ok(&["fsck"]).contains(": 0 problems"));
    ws.clear_log();
    ws.ok(&["run", "p.toml", "--set", "start.value=2.5"]);
    assert!(ws.log().is_empty(), "the last run's results survive gc");
}

#[test]
fn every_command_has_help() {
    let ws = Workspace::new();
    for command in ["run", "plan", "graph", "sweep", "show", "export", "gc", "fsck", "kinds"] {
        let help = ws.ok(&[command, "--help"]);
        assert!(help.contains("Usage:"), "{command}: {help}");
    }
}

#[test]
fn store_location_follows_flag_then_env_then_file() {
    let ws = Workspace::new();
    ws.write(
        "p.toml",
        &format!("[pipeline]\nstore = \"from-file\"\n{CHAIN}").replace("[pipeline]\nname = \"chain\"\n", ""),
    );
    ws.ok(&["run", "p.toml"]);
    assert!(ws.path().join("from-file/actions").exists());
    let out = ws.command(&["run", "p.toml"]).env("PIPELINE_STORE", ws.path().join("from-env")).output().unwrap();
    assert!(out.status.success());
    assert!(ws.path().join("from-env/actions").exists());
    ws.ok(&["run", "p.toml", "--store", "from-flag"]);
    assert!(ws.path().join("from-flag/actions").exists());
}

#[test]
fn a_stage_removed_from_the_file_is_no_longer_a_root() {
    let ws = Workspace::new();
    ws.write("p.toml", &CHAIN.replace("value = 1.2", "value = 1.2\npadding_bytes = 50000"));
    ws.ok(&["run", "p.toml"]);
    let without_side = CHAIN.replace("value = 1.2", "value = 1.2\npadding_bytes = 50000");
    let cut = without_side.find("[stage.side]").unwrap();
    ws.write("p.toml", &without_side[..cut]);
    ws.ok(&["run", "p.toml"]);
    let runs = std::fs::read_dir(ws.store().join("runs")).unwrap().next().unwrap().unwrap().path();
    let record: serde_json::Value = serde_json::from_slice(&std::fs::read(runs).unwrap()).unwrap();
    assert!(record["stages"].get("side").is_none(), "{record}");
    assert!(record["stages"].get("total").is_some());
}

/// `pipeline exec`, what a batch job runs: one stage from inputs already in the store.
#[test]
fn exec_runs_one_stage_from_stored_inputs_and_checks_its_key() {
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    // Nothing stored yet: the inputs are missing, and exec never computes them.
    let out = ws.run(&["exec", "p.toml", "--stage", "total"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(common::stderr(&out).contains("is not in the store"), "{}", common::stderr(&out));
    let first = events(&ws.ok(&["run", "p.toml", "--json", "--only", "rounded"]));
    assert_eq!(first["summary"]["ran"], 2);
    // The key `total` will have, from a full run elsewhere.
    let other = Workspace::new();
    other.write("p.toml", CHAIN);
    let key = events(&other.ok(&["run", "p.toml", "--json"]))["total"]["key"].as_str().unwrap().to_string();
    ws.clear_log();
    let wrong = ws.run(&["exec", "p.toml", "--stage", "total", "--key", &key, "--set", "total.offset=3"]);
    assert_eq!(wrong.status.code(), Some(1));
    assert!(common::stderr(&wrong).contains("not the") && common::stderr(&wrong).contains("submit it again"));
    assert!(ws.log().is_empty(), "a stale job computes nothing: {:?}", ws.log());
    ws.ok(&["exec", "p.toml", "--stage", "total", "--key", &key]);
    assert_eq!(ws.log(), vec!["total"], "only the stage itself runs");
    let after = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(after["total"]["status"], "cached");
    assert_eq!(after["total"]["key"], key.as_str());
    ws.write("s.toml", SOURCE);
    let source = ws.run(&["exec", "s.toml", "--stage", "reading"]);
    assert_eq!(source.status.code(), Some(2));
    assert!(common::stderr(&source).contains("runs on the submit host"), "{}", common::stderr(&source));
}
