//! Helpers for tests that drive the `pipeline-testkit` binary in a scratch directory.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// Two testkit stages: a number and a sum that reads it (the smallest chain with an input).
pub const NUMBER_CHAIN: &str = r#"
[stage.start]
kind = "number"
value = 1.2
tag = "start"

[stage.total]
kind = "add"
inputs = { a = "start" }
offset = 10
tag = "total"
"#;

pub fn testkit() -> &'static str {
    env!("CARGO_BIN_EXE_pipeline-testkit")
}

pub struct Workspace {
    pub dir: tempfile::TempDir,
}

impl Workspace {
    pub fn new() -> Workspace {
        Workspace { dir: tempfile::tempdir().expect("temp dir") }
    }

    pub fn path(&self) -> &Path {
        self.dir.path()
    }

    pub fn store(&self) -> PathBuf {
        self.path().join(".pipeline")
    }

    pub fn write(&self, name: &str, text: &str) -> PathBuf {
        let path = self.path().join(name);
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, text).unwrap();
        path
    }

    pub fn command(&self, args: &[&str]) -> Command {
        let mut command = Command::new(testkit());
        command
            .args(args)
            .current_dir(self.path())
            .env("PIPELINE_TESTKIT_LOG", self.path().join("runs.log"))
            // Every run whose stamp holds is also run the ordinary way and must agree with it.
            .env("PIPELINE_VERIFY_RUN_STAMP", "1")
            .env_remove("PIPELINE_STORE")
            .env_remove("RUST_LOG");
        command
    }

    pub fn run(&self, args: &[&str]) -> Output {
        self.command(args).output().expect("testkit runs")
    }

    /// Runs and asserts the exit code, returning stdout.
    pub fn ok(&self, args: &[&str]) -> String {
        let out = self.run(args);
        assert!(out.status.success(), "{args:?} failed: {}\n{}", stderr(&out), String::from_utf8_lossy(&out.stdout));
        String::from_utf8(out.stdout).unwrap()
    }

    /// Tags logged by stages that computed, in order.
    pub fn log(&self) -> Vec<String> {
        std::fs::read_to_string(self.path().join("runs.log")).unwrap_or_default().lines().map(str::to_string).collect()
    }

    /// The store path of a stage's `value.json` (as `show` lists it).
    pub fn object_of(&self, pipeline: &str, stage: &str) -> PathBuf {
        let shown = self.ok(&["show", pipeline, stage]);
        let line = shown.lines().find(|l| l.contains("value.json")).expect("an output file line");
        self.path().join(line.rsplit(": ").next().unwrap().trim())
    }

    pub fn clear_log(&self) {
        let _ = std::fs::remove_file(self.path().join("runs.log"));
    }
}

/// Runs the product binary `pipeline` in the workspace (no store from the environment).
pub fn pipeline(ws: &Workspace, args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pipeline"))
        .args(args)
        .current_dir(ws.path())
        .env("PIPELINE_VERIFY_RUN_STAMP", "1")
        .env_remove("PIPELINE_STORE")
        .output()
        .unwrap()
}

pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).to_string()
}

/// The JSON events of a `--json` run, by stage name (the summary under "summary", Slurm's
/// counts under "slurm").
pub fn events(stdout: &str) -> std::collections::BTreeMap<String, serde_json::Value> {
    stdout
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .map(|v| {
            let name = if v["event"] == "summary" || v["event"] == "slurm" {
                v["event"].as_str().unwrap().to_string()
            } else {
                v["stage"].as_str().unwrap_or("").to_string()
            };
            (name, v)
        })
        .collect()
}

pub fn status_of(events: &std::collections::BTreeMap<String, serde_json::Value>, stage: &str) -> String {
    events[stage]["status"].as_str().unwrap().to_string()
}

/// Runs a Python script with numpy on an exported directory (its `sys.argv[1]`). Without numpy
/// or python3 the check is skipped with a note, except under CI, which installs numpy.
pub fn check_with_numpy(script: &str, dir: &Path) {
    match Command::new("python3").args(["-c", script, dir.to_str().unwrap()]).output() {
        Ok(o) if String::from_utf8_lossy(&o.stderr).contains("No module named 'numpy'") => {
            eprintln!("numpy not installed here: the numpy check is skipped (CI installs numpy and runs it)");
            assert!(std::env::var_os("CI").is_none(), "CI must have numpy");
        }
        Ok(o) => assert!(o.status.success(), "numpy could not read the export: {}", String::from_utf8_lossy(&o.stderr)),
        Err(e) => assert!(std::env::var_os("CI").is_none(), "python3 is needed in CI: {e}"),
    }
}

/// A small capture (three pairs at two angles, 32 × 24) and its merge.
pub const SMALL_CAPTURE: &str = r#"
[stage.dense]
kind = "capture"
material = "fluorescent_pink"
angles_deg = [30.0, 100.0]
pairs = [[440.0, 440.0], [440.0, 580.0], [520.0, 600.0]]
width = 32
height = 24

[stage.merged]
kind = "hdr_merge"
inputs = { capture = "dense" }
"#;

/// The replay of a dataset directory and its merge, stage names as in [`SMALL_CAPTURE`].
pub fn replay_pipeline(dir: &str) -> String {
    format!("[stage.dense]\nkind = \"capture\"\ndevice = \"replay\"\ndataset = \"{dir}\"\n\n[stage.merged]\nkind = \"hdr_merge\"\ninputs = {{ capture = \"dense\" }}\n")
}

/// Every file under `dir` with its bytes (empty when `dir` does not exist): two snapshots are
/// equal when nothing in the tree was written, added or removed.
pub fn tree_snapshot(dir: &Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut pending = vec![dir.to_path_buf()];
    while let Some(d) = pending.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for entry in entries.flatten() {
            let path = entry.path();
            if entry.file_type().unwrap().is_dir() {
                out.insert(path.clone(), vec![]);
                pending.push(path);
            } else {
                out.insert(path.clone(), std::fs::read(&path).unwrap_or_default());
            }
        }
    }
    out
}

/// `run` of the main job at 32² frames and small renders, into `store`, with `--json`.
pub fn main_job_args(store: &str, extra: &[&str]) -> Vec<String> {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/capture.toml");
    let mut args: Vec<String> =
        vec!["run".into(), file.display().to_string(), "--json".into(), "--store".into(), store.into()];
    for stage in ["dense", "spectralon", "sparse"] {
        args.extend(["--set".into(), format!("{stage}.width=32"), "--set".into(), format!("{stage}.height=32")]);
    }
    for stage in ["render_daylight", "render_uv"] {
        for set in ["width=48", "height=24", "samples=4"] {
            args.extend(["--set".into(), format!("{stage}.{set}")]);
        }
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

/// `pipelines/active.toml` (the chosen-angle rounds) at 32².
pub fn active_job_args(store: &str) -> Vec<String> {
    pipeline_job_args("active.toml", store)
}

/// `run pipelines/NAME --json --store STORE` with every capture of the file at 32².
pub fn pipeline_job_args(name: &str, store: &str) -> Vec<String> {
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines").join(name);
    let mut args: Vec<String> = ["run", file.to_str().unwrap(), "--json", "--store", store].map(String::from).to_vec();
    // Every capture of the file, however many rounds it has.
    let pipeline: toml::Table = std::fs::read_to_string(&file).unwrap().parse().unwrap();
    let stages = pipeline["stage"].as_table().unwrap();
    for (stage, _) in stages.iter().filter(|(_, s)| s["kind"].as_str() == Some("capture")) {
        args.extend(["--set".into(), format!("{stage}.width=32"), "--set".into(), format!("{stage}.height=32")]);
    }
    args
}

/// Copies a directory tree (files and folders).
pub fn copy_tree(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_tree(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}
