//! Trust in what the store hands back: keys cover the content of every file a stage reads, the
//! file cache cannot be fooled by restored timestamps, corrupt objects are healed on use, `check`
//! finds a stale result, `--force` replaces one, gc and fsck survive damaged records, and a
//! read-only store that is fully cached still runs. Each of these was a way to get a stale or
//! corrupt result without a warning.

mod common;
use common::{
    events, pipeline, replay_pipeline, status_of, stderr, tree_snapshot, Workspace, NUMBER_CHAIN, SMALL_CAPTURE,
};
use std::path::Path;
use std::time::{Duration, SystemTime};

fn set_mtime(path: &Path, mtime: SystemTime) {
    std::fs::File::options().write(true).open(path).unwrap().set_modified(mtime).unwrap();
}

fn mtime(path: &Path) -> SystemTime {
    std::fs::metadata(path).unwrap().modified().unwrap()
}

#[test]
fn a_replayed_dataset_is_keyed_by_its_content() {
    let ws = Workspace::new();
    ws.write("capture.toml", SMALL_CAPTURE);
    assert!(pipeline(&ws, &["run", "capture.toml"]).status.success());
    assert!(pipeline(&ws, &["export", "capture.toml", "dense", "recorded"]).status.success());
    ws.write("replay.toml", &replay_pipeline("recorded"));
    let first = events(&String::from_utf8(pipeline(&ws, &["run", "replay.toml", "--json"]).stdout).unwrap());
    assert_eq!(status_of(&first, "dense"), "ran");

    // Swap two frames in place (same names, same sizes, new content).
    let (a, b) = (ws.path().join("recorded/frames/000001.png"), ws.path().join("recorded/frames/000002.png"));
    let (bytes_a, bytes_b) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_ne!(bytes_a, bytes_b);
    std::fs::write(&a, &bytes_b).unwrap();
    std::fs::write(&b, &bytes_a).unwrap();
    let plan = String::from_utf8(pipeline(&ws, &["plan", "replay.toml"]).stdout).unwrap();
    let dense = plan.lines().find(|l| l.starts_with("dense")).unwrap();
    assert!(dense.contains("will run") && dense.contains("the files it reads changed"), "{plan}");
    let second = events(&String::from_utf8(pipeline(&ws, &["run", "replay.toml", "--json"]).stdout).unwrap());
    assert_eq!(status_of(&second, "dense"), "ran");
    assert_ne!(second["merged"]["outputs"], first["merged"]["outputs"], "the merge sees the swapped frames");

    // An edit of dataset.json that changes no meaning reruns the replay; early cutoff stops there.
    let manifest = ws.path().join("recorded/dataset.json");
    let text = std::fs::read_to_string(&manifest).unwrap();
    std::fs::write(&manifest, format!("{text}\n")).unwrap();
    let third = events(&String::from_utf8(pipeline(&ws, &["run", "replay.toml", "--json"]).stdout).unwrap());
    assert_eq!(status_of(&third, "dense"), "ran");
    assert_eq!(third["dense"]["outputs"], second["dense"]["outputs"]);
    assert_eq!(status_of(&third, "merged"), "cached");
}

#[test]
fn a_rewrite_that_restores_size_and_mtime_is_seen() {
    let ws = Workspace::new();
    ws.write("p.toml", "[stage.input]\nkind = \"file\"\npath = \"data.txt\"\n");
    let data = ws.write("data.txt", "alpha");
    let old = SystemTime::now() - Duration::from_secs(3600);
    set_mtime(&data, old);
    assert_eq!(status_of(&events(&ws.ok(&["run", "p.toml", "--json"])), "input"), "ran");
    // Two writes in one timestamp tick: same size, same mtime. The first hash was taken within a
    // tick of the file's last change, so it is not trusted (git's racy-clean rule).
    std::fs::write(&data, "bravo").unwrap();
    set_mtime(&data, old);
    let second = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(status_of(&second, "input"), "ran", "the rewrite must be seen");
    // Once the cache trusts the stamp (a full tick later), `cp -p` still cannot hide a rewrite:
    // it restores mtime, not ctime.
    std::thread::sleep(Duration::from_millis(2100));
    assert_eq!(status_of(&events(&ws.ok(&["run", "p.toml", "--json"])), "input"), "cached");
    let copy = ws.write("copy.txt", "delta");
    set_mtime(&copy, old);
    let status = std::process::Command::new("cp").arg("-p").arg(&copy).arg(&data).status().unwrap();
    assert!(status.success());
    assert_eq!(mtime(&data), old);
    let third = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(status_of(&third, "input"), "ran");
    ws.ok(&["export", "p.toml", "input", "out"]);
    assert_eq!(std::fs::read_to_string(ws.path().join("out/data.txt")).unwrap(), "delta");
}

#[test]
fn a_flipped_byte_in_a_cached_result_is_healed_by_run() {
    let ws = Workspace::new();
    ws.write("p.toml", NUMBER_CHAIN);
    ws.ok(&["run", "p.toml"]);
    let object = ws.object_of("p.toml", "total");
    let good = std::fs::read(&object).unwrap();
    let mut bad = good.clone();
    bad[0] ^= 0x01;
    std::fs::write(&object, &bad).unwrap(); // same size
    ws.clear_log();
    let out = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(status_of(&out, "total"), "ran", "a corrupt cached result is recomputed, not served");
    assert_eq!(status_of(&out, "start"), "cached");
    assert_eq!(ws.log(), ["total"]);
    assert_eq!(std::fs::read(&object).unwrap(), good, "the object was written anew, not trusted by its size");
    assert_eq!(std::fs::read_dir(ws.store().join("quarantine")).unwrap().count(), 1);
    assert!(ws.ok(&["fsck"]).contains(": 0 problems"));
}

#[test]
fn a_write_never_reuses_an_unverified_object() {
    let ws = Workspace::new();
    ws.write("p.toml", NUMBER_CHAIN);
    ws.ok(&["run", "p.toml"]);
    let object = ws.object_of("p.toml", "start");
    let good = std::fs::read(&object).unwrap();
    std::fs::write(&object, vec![b'x'; good.len()]).unwrap();
    // Recomputing the stage writes the same content: it must replace the corrupt object.
    ws.ok(&["run", "p.toml", "--force", "start"]);
    assert_eq!(std::fs::read(&object).unwrap(), good);
    assert!(ws.ok(&["fsck"]).contains(": 0 problems"));
}

#[test]
fn check_finds_a_stale_result_and_force_replaces_it() {
    let ws = Workspace::new();
    ws.write("p.toml", NUMBER_CHAIN);
    ws.ok(&["run", "p.toml"]);
    let clean = ws.run(&["check", "p.toml"]);
    assert!(clean.status.success(), "{}", stderr(&clean));
    assert!(String::from_utf8_lossy(&clean.stdout).contains("2 stages recomputed: every output is identical"));

    // A stale cache: `total`'s record points at `start`'s output (what a key that missed an
    // input would serve).
    let total_key = events(&ws.ok(&["run", "p.toml", "--json"]))["total"]["key"].as_str().unwrap().to_string();
    let start_key = events(&ws.ok(&["run", "p.toml", "--json"]))["start"]["key"].as_str().unwrap().to_string();
    let record_path = |key: &str| ws.store().join("actions").join(&key[..2]).join(format!("{}.json", &key[2..]));
    let start: serde_json::Value = serde_json::from_slice(&std::fs::read(record_path(&start_key)).unwrap()).unwrap();
    let mut total: serde_json::Value =
        serde_json::from_slice(&std::fs::read(record_path(&total_key)).unwrap()).unwrap();
    total["outputs"]["sum"] = start["outputs"]["value"].clone();
    total["output_files"]["sum"] = start["output_files"]["value"].clone();
    std::fs::write(record_path(&total_key), serde_json::to_vec(&total).unwrap()).unwrap();
    let stale = ws.run(&["check", "p.toml", "total"]);
    assert_eq!(stale.status.code(), Some(1));
    let report = String::from_utf8_lossy(&stale.stdout);
    assert!(report.contains("total: DIFFERS") && report.contains("sum/value.json"), "{report}");
    assert!(stderr(&stale).contains("--force STAGE"), "{}", stderr(&stale));

    ws.clear_log();
    let forced = events(&ws.ok(&["run", "p.toml", "--json", "--force", "total"]));
    assert_eq!(status_of(&forced, "total"), "ran");
    assert_eq!(forced["total"]["metrics"]["sum"], 11.2);
    assert_eq!(ws.log(), ["total"]);
    assert!(ws.run(&["check", "p.toml"]).status.success());
}

#[test]
fn force_and_recapture_are_refused_for_the_other_kind_of_stage() {
    let ws = Workspace::new();
    ws.write("p.toml", "[stage.reading]\nkind = \"probe\"\nsensor = \"s.txt\"\n\n[stage.sum]\nkind = \"add\"\ninputs = { a = \"reading\" }\n");
    let out = ws.run(&["run", "p.toml", "--force", "reading"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("write `--recapture reading`"), "{}", stderr(&out));
    let out = ws.run(&["run", "p.toml", "--recapture", "sum"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("write `--force sum`"), "{}", stderr(&out));
    let out = ws.run(&["check", "p.toml", "reading"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("is a source"), "{}", stderr(&out));
    assert!(!ws.store().exists());
}

#[test]
fn gc_and_fsck_skip_damaged_records_and_repair_heals() {
    let ws = Workspace::new();
    ws.write("p.toml", NUMBER_CHAIN);
    ws.write("s.toml", "[stage.reading]\nkind = \"probe\"\nsensor = \"s.txt\"\n");
    ws.write("s.txt", "5");
    ws.ok(&["run", "p.toml"]);
    ws.ok(&["run", "s.toml"]);
    // A truncated action record (of `total`: which file that is depends on the keys) and a
    // corrupt object (of `start`).
    let object = ws.object_of("p.toml", "start");
    let actions: Vec<_> = walk(&ws.store().join("actions"));
    let truncated = actions
        .iter()
        .find(|path| std::fs::read_to_string(path).unwrap().contains("\"stage\":\"total\""))
        .expect("the action record of `total`");
    let text = std::fs::read(truncated).unwrap();
    std::fs::write(truncated, &text[..text.len() / 2]).unwrap();
    std::fs::write(&object, b"9.9").unwrap();
    let fsck = ws.run(&["fsck"]);
    assert_eq!(fsck.status.code(), Some(1));
    let report = String::from_utf8_lossy(&fsck.stdout).to_string();
    assert!(report.contains("bad record") && report.contains("corrupt:"), "{report}");
    let gc = ws.ok(&["gc"]);
    assert!(gc.contains("skipped unreadable record"), "{gc}");
    assert!(!ws.store().join("locks").read_dir().unwrap().any(|_| true), "gc empties locks/");

    let repaired = ws.run(&["fsck", "--repair"]);
    let text = String::from_utf8_lossy(&repaired.stdout).to_string();
    assert!(
        text.contains("repaired: moved corrupt object") && text.contains("repaired: moved unreadable record"),
        "{text}"
    );
    assert!(ws.ok(&["fsck"]).contains(": 0 problems"), "after --repair the store is clean");
    let again = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(again["total"]["metrics"]["sum"], 11.2);
    assert!(ws.ok(&["fsck"]).contains(": 0 problems"));

    // A capture record that cannot be read: gc keeps every object rather than lose a capture.
    let capture = walk(&ws.store().join("captures")).pop().unwrap();
    std::fs::write(&capture, b"{\"sequence\": 0, \"act").unwrap();
    let before = tree_snapshot(&ws.store().join("objects"));
    let gc = ws.ok(&["gc"]);
    assert!(gc.contains("kept every object"), "{gc}");
    assert_eq!(before, tree_snapshot(&ws.store().join("objects")));
}

fn walk(dir: &Path) -> Vec<std::path::PathBuf> {
    let mut files: Vec<_> = tree_snapshot(dir).into_iter().filter(|(p, _)| p.is_file()).map(|(p, _)| p).collect();
    files.sort();
    files
}

/// A store this user cannot write (another owner, no write bits) that is fully cached: `run`,
/// `plan` and `fsck` work, as they need no write lock. Runs as `nobody` through `setpriv`.
#[test]
fn a_read_only_store_that_is_fully_cached_runs() {
    if unsafe { libc::geteuid() } != 0 || !Path::new("/usr/bin/setpriv").exists() {
        eprintln!("skipped: needs root and setpriv to run as another user");
        return;
    }
    let ws = Workspace::new();
    ws.write("p.toml", NUMBER_CHAIN);
    ws.ok(&["run", "p.toml"]);
    let status = std::process::Command::new("chmod").args(["-R", "a+rX,go-w"]).arg(ws.path()).status().unwrap();
    assert!(status.success());
    let before = tree_snapshot(&ws.store());
    let as_nobody = |args: &[&str]| {
        std::process::Command::new("/usr/bin/setpriv")
            .args(["--reuid=65534", "--regid=65534", "--clear-groups", common::testkit()])
            .args(args)
            .current_dir(ws.path())
            .env_remove("PIPELINE_STORE")
            .output()
            .unwrap()
    };
    let run = as_nobody(&["run", "p.toml", "--json"]);
    assert!(run.status.success(), "{}", stderr(&run));
    let ev = events(&String::from_utf8(run.stdout).unwrap());
    assert_eq!((status_of(&ev, "start").as_str(), status_of(&ev, "total").as_str()), ("cached", "cached"));
    assert!(as_nobody(&["plan", "p.toml"]).status.success());
    let fsck = as_nobody(&["fsck"]);
    assert!(fsck.status.success(), "{}", stderr(&fsck));
    // A stage that must compute says why it cannot, and nothing is changed.
    let blocked = as_nobody(&["run", "p.toml", "--set", "total.offset=3"]);
    assert_eq!(blocked.status.code(), Some(1));
    assert!(stderr(&blocked).contains("Permission denied"), "{}", stderr(&blocked));
    assert_eq!(before, tree_snapshot(&ws.store()));
}

/// The store fills up right after a capture: the frames are written beside the pipeline, never
/// lost. A 1 MiB tmpfs is the store (needs root to mount; CI runs as root).
#[test]
fn a_capture_the_store_cannot_take_is_kept_in_partial_captures() {
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: needs root to mount a small tmpfs");
        return;
    }
    let ws = Workspace::new();
    let store = ws.path().join("tiny-store");
    std::fs::create_dir(&store).unwrap();
    let mounted = std::process::Command::new("mount")
        .args(["-t", "tmpfs", "-o", "size=256k", "tmpfs"])
        .arg(&store)
        .status()
        .unwrap();
    assert!(mounted.success(), "mount a tmpfs");
    struct Unmount<'a>(&'a Path);
    impl Drop for Unmount<'_> {
        fn drop(&mut self) {
            let _ = std::process::Command::new("umount").arg(self.0).status();
        }
    }
    let _unmount = Unmount(&store);
    ws.write("capture.toml", &SMALL_CAPTURE.replace("width = 32\nheight = 24", "width = 96\nheight = 96"));
    let out = pipeline(&ws, &["run", "capture.toml", "--json", "--store", store.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let ev = events(&String::from_utf8(out.stdout).unwrap());
    let message = ev["dense"]["message"].as_str().unwrap();
    assert!(message.contains("could not be stored") && message.contains("partial-captures"), "{message}");
    let kept = std::fs::read_dir(ws.path().join("partial-captures")).unwrap().next().unwrap().unwrap().path();
    let dataset = kept.join("capture");
    assert!(dataset.join("dataset.json").exists());
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dataset.join("dataset.json")).unwrap()).unwrap();
    let named = manifest["frames"].as_array().unwrap().len();
    assert_eq!(std::fs::read_dir(dataset.join("frames")).unwrap().count(), named, "every frame is kept");
    // The kept dataset replays (into a store with room).
    let relative = dataset.strip_prefix(ws.path()).unwrap().to_str().unwrap().to_string();
    ws.write("replay.toml", &replay_pipeline(&relative));
    let replayed = pipeline(&ws, &["run", "replay.toml"]);
    assert!(replayed.status.success(), "{}", stderr(&replayed));
}
