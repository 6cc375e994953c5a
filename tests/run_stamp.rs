//! Run stamps (`src/run_stamp.rs`): a no-op run is answered by the stamp the last no-op run
//! left, and only while every stamp in it still holds. Each test changes one thing a stamp
//! must notice and checks that the run went the ordinary way and did what that change needs;
//! the helpers set `PIPELINE_VERIFY_RUN_STAMP=1`, so every run whose stamp holds is checked
//! against the ordinary path too (here and in every other test that reruns a pipeline).

mod common;
use common::{events, status_of, stderr, Workspace, NUMBER_CHAIN};
use std::time::Duration;

/// The chain, a `file` stage and a source.
fn pipeline_text() -> String {
    format!(
        "{NUMBER_CHAIN}\n[stage.data]\nkind = \"file\"\npath = \"data.txt\"\n\n\
         [stage.reading]\nkind = \"probe\"\nsensor = \"sensor.txt\"\ntag = \"reading\"\n"
    )
}

/// Past the store's timestamp granularity (2 s), so what the last run wrote is settled and the
/// next no-op run may write a stamp.
fn settle() {
    std::thread::sleep(Duration::from_millis(2_100));
}

const HOLDS: &str = "holds";
const NO_STAMP: &str = "there is no stamp";
const DIGEST: &str = "the stages' keys or the tool changed";

/// Runs with the stamp's debug line; returns (stdout, "holds" or why the stamp does not hold).
fn run(ws: &Workspace, args: &[&str]) -> (String, String) {
    let out = ws.command(args).env("RUST_LOG", "pipeline::cli=debug").output().unwrap();
    let err = stderr(&out);
    assert!(out.status.success(), "{args:?}: {err}");
    let verdict = if err.contains("run stamp holds") {
        HOLDS.to_string()
    } else if err.contains("run stamp not used") {
        "not used".to_string()
    } else {
        let line = err.lines().find(|l| l.contains("run stamp does not hold: ")).unwrap_or_else(|| panic!("{err}"));
        line.split("run stamp does not hold: ").nth(1).unwrap().trim().to_string()
    };
    (String::from_utf8(out.stdout).unwrap(), verdict)
}

fn holds(ws: &Workspace) -> bool {
    run(ws, &["run", "p.toml"]).1 == HOLDS
}

/// The one file in `dir` (a store directory this test wrote one file into).
fn only_file_in(dir: &std::path::Path) -> std::path::PathBuf {
    let files: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    assert_eq!(files.len(), 1, "{files:?}");
    files.into_iter().next().unwrap()
}

/// A workspace whose pipeline ran, then ran again once settled (writing the stamp), so that a
/// third run is answered by the stamp.
fn stamped() -> Workspace {
    let ws = Workspace::new();
    ws.write("p.toml", &pipeline_text());
    ws.write("data.txt", "abc");
    ws.write("sensor.txt", "4.5");
    assert_eq!(run(&ws, &["run", "p.toml"]).1, NO_STAMP, "a first run has none");
    settle();
    // The first run computed everything, so it left no stamp; this no-op run writes one.
    assert_eq!(run(&ws, &["run", "p.toml"]).1, NO_STAMP);
    assert!(holds(&ws), "a settled no-op run is answered by its stamp");
    ws.clear_log();
    ws
}

#[test]
fn the_stamp_reports_exactly_what_the_ordinary_path_reports() {
    let ws = stamped();
    let ordinary = ws.command(&["run", "p.toml", "--json"]).env("PIPELINE_VERIFY_RUN_STAMP", "1").output().unwrap();
    let fast = ws.command(&["run", "p.toml", "--json"]).env_remove("PIPELINE_VERIFY_RUN_STAMP").output().unwrap();
    assert!(ordinary.status.success() && fast.status.success(), "{}", stderr(&fast));
    let (ordinary, fast) = (String::from_utf8(ordinary.stdout).unwrap(), String::from_utf8(fast.stdout).unwrap());
    let (ordinary, fast) = (events(&ordinary), events(&fast));
    for stage in ["start", "total", "data", "reading"] {
        assert_eq!(status_of(&fast, stage), "cached");
        assert_eq!(fast[stage], ordinary[stage], "stage {stage}");
    }
    assert_eq!(fast["total"]["metrics"]["sum"], 11.2);
    assert_eq!(fast["summary"]["cached"], 4);
    assert!(ws.log().is_empty(), "nothing ran: {:?}", ws.log());
}

#[test]
fn an_input_file_changed_at_equal_size_changes_the_digest() {
    let ws = stamped();
    // Same size, new content: the file cache's stamp rules, through the digest.
    ws.write("data.txt", "abd");
    let (out, why) = run(&ws, &["run", "p.toml", "--json"]);
    assert_eq!(why, DIGEST);
    assert_eq!(status_of(&events(&out), "data"), "ran");
}

#[test]
fn a_parameter_set_on_the_command_line_changes_the_digest() {
    let ws = stamped();
    let (out, why) = run(&ws, &["run", "p.toml", "--json", "--set", "total.offset=11"]);
    assert_eq!(why, DIGEST);
    let events = events(&out);
    assert_eq!(status_of(&events, "total"), "ran");
    assert_eq!(events["total"]["metrics"]["sum"], 12.2);
}

#[test]
fn a_subset_has_a_stamp_of_its_own() {
    let ws = stamped();
    let (out, why) = run(&ws, &["run", "p.toml", "--json", "--only", "start"]);
    assert_eq!(why, NO_STAMP, "never the whole pipeline's");
    assert_eq!(events_count(&out), 1);
    // `--force` and `--recapture` never take a stamp.
    assert_eq!(run(&ws, &["run", "p.toml", "--force", "total"]).1, "not used");
}

fn events_count(stdout: &str) -> usize {
    events(stdout).keys().filter(|k| *k != "summary").count()
}

#[test]
fn a_replaced_record_a_lost_object_or_a_new_capture_is_noticed() {
    let ws = stamped();
    // Another pipeline file with the same stages shares their records and captures.
    ws.write("other.toml", &pipeline_text());
    // It replaces `total`'s record (`--force` writes a new file): this file's stamp names the old.
    run(&ws, &["run", "other.toml", "--force", "total"]);
    assert_eq!(run(&ws, &["run", "p.toml"]).1, "the record of stage `total` changed");

    // An object of `total` removed behind the store's back: recomputed, not reported cached.
    settle();
    run(&ws, &["run", "p.toml"]);
    assert!(holds(&ws));
    ws.clear_log();
    std::fs::remove_file(ws.object_of("p.toml", "total")).unwrap();
    let (out, why) = run(&ws, &["run", "p.toml", "--json"]);
    assert_eq!(why, "an output of stage `total` changed or is missing");
    assert_eq!(status_of(&events(&out), "total"), "ran");
    assert_eq!(ws.log(), vec!["total"]);

    // A new capture of the source, taken by the other file: this file must use it.
    settle();
    run(&ws, &["run", "p.toml"]);
    assert!(holds(&ws));
    ws.write("sensor.txt", "5.5");
    run(&ws, &["run", "other.toml", "--recapture", "reading"]);
    let (out, why) = run(&ws, &["run", "p.toml", "--json"]);
    assert_eq!(why, "the record of stage `reading` changed", "its capture directory");
    assert_eq!(events(&out)["reading"]["metrics"]["value"], 5.5);
}

#[test]
fn a_damaged_stamp_or_a_changed_run_record_sends_the_run_the_ordinary_way() {
    let ws = stamped();
    let stamp = only_file_in(&ws.store().join("run-stamps"));
    let good = std::fs::read(&stamp).unwrap();
    for damaged in [b"not json\n".to_vec(), good[..good.len() / 2].to_vec(), vec![]] {
        std::fs::write(&stamp, &damaged).unwrap();
        let (out, why) = run(&ws, &["run", "p.toml", "--json"]);
        assert_eq!(why, "the stamp is damaged");
        assert_eq!(events(&out)["summary"]["cached"], 4);
    }
    // A broken event is only printed by `--json`: damaged for it, unread without it.
    let text = String::from_utf8(good.clone()).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 1 + 4 + 4, "a header, each stage's line, then each stage's event: {text}");
    let broken = format!("{{\"broken{}", lines[5]);
    lines[5] = &broken;
    std::fs::write(&stamp, lines.join("\n") + "\n").unwrap();
    // (Unverified: the verification would compare the broken event with the ordinary path's.)
    let mut quiet = ws.command(&["run", "p.toml"]);
    let quiet = quiet.env("RUST_LOG", "pipeline::cli=debug").env_remove("PIPELINE_VERIFY_RUN_STAMP").output().unwrap();
    assert!(stderr(&quiet).contains("run stamp holds"), "unparsed when nothing prints them: {}", stderr(&quiet));
    let (out, why) = run(&ws, &["run", "p.toml", "--json"]);
    assert_eq!(why, "the stamp is damaged");
    assert_eq!(events(&out)["summary"]["cached"], 4);
    // The run record rewritten (another run of the same file did so): not the one it proves.
    std::fs::write(&stamp, &good).unwrap();
    assert!(holds(&ws));
    let record = only_file_in(&ws.store().join("runs"));
    let bytes = std::fs::read(&record).unwrap();
    std::fs::write(&record, &bytes).unwrap();
    assert_eq!(run(&ws, &["run", "p.toml"]).1, "the run record changed");
    assert!(ws.log().is_empty(), "nothing needed computing: {:?}", ws.log());
}

#[test]
fn the_verification_catches_a_stamp_that_lies() {
    let ws = stamped();
    let stamp = only_file_in(&ws.store().join("run-stamps"));
    // Every stamp the check looks at still holds; only the reported metric is false.
    let text = std::fs::read_to_string(&stamp).unwrap();
    assert!(text.contains("\"sum\":11.2"), "{text}");
    std::fs::write(&stamp, text.replace("\"sum\":11.2", "\"sum\":99.0")).unwrap();
    let lied = ws.command(&["run", "p.toml", "--json"]).env_remove("PIPELINE_VERIFY_RUN_STAMP").output().unwrap();
    assert_eq!(events(&String::from_utf8(lied.stdout).unwrap())["total"]["metrics"]["sum"], 99.0);
    let verified = ws.run(&["run", "p.toml", "--json"]);
    assert_eq!(verified.status.code(), Some(1), "{}", stderr(&verified));
    let message = stderr(&verified);
    assert!(message.contains("claimed every stage up to date") && message.contains("`total`"), "{message}");
}

#[test]
fn gc_removes_the_stamps_with_the_records_they_name() {
    let ws = stamped();
    assert!(ws.store().join("run-stamps").is_dir());
    ws.ok(&["gc"]);
    assert!(!ws.store().join("run-stamps").exists());
    let (out, why) = run(&ws, &["run", "p.toml", "--json"]);
    assert_eq!(why, NO_STAMP);
    assert_eq!(events(&out)["summary"]["cached"], 4, "gc kept every output of the last run");
}
