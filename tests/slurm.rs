//! Pipelines and sweeps as Slurm jobs, against a real single-node cluster that `.ci/run` starts
//! with `tests/slurm/cluster.sh` (SLURM_CONF points at it). Without one these tests say so and
//! pass, except under CI, where a missing cluster is a failure.

mod common;
use common::{events, stderr, Workspace};
use std::collections::BTreeMap;
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn cluster_available() -> bool {
    if std::env::var_os("SLURM_CONF").is_some() {
        return true;
    }
    assert!(std::env::var_os("CI").is_none(), "CI must start the test cluster (.ci/run does) and set SLURM_CONF");
    eprintln!("no Slurm cluster (SLURM_CONF unset): start one with `tests/slurm/cluster.sh start DIR`");
    false
}

fn run(binary: &str, ws: &Workspace, args: &[&str]) -> Output {
    Command::new(binary).args(args).current_dir(ws.path()).env_remove("PIPELINE_STORE").output().unwrap()
}

/// stage → output hashes, from `--json` events.
fn outputs(stdout: &[u8]) -> BTreeMap<String, serde_json::Value> {
    events(&String::from_utf8_lossy(stdout))
        .into_iter()
        .filter(|(_, e)| e["event"] == "stage")
        .map(|(stage, e)| (stage, e["outputs"].clone()))
        .collect()
}

/// The main job at 32² frames, with no `slurm` overrides: the stages that ask for 4 CPUs are
/// clamped to the test node's 2 by the executor, which asks `sinfo` what the partition offers.
/// The main job exactly as `pipelines/capture.toml` declares it (128² frames), no overrides.
fn main_job_args(store: &str) -> Vec<String> {
    let file = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/capture.toml");
    vec!["run".into(), file.display().to_string(), "--json".into(), "--store".into(), store.into()]
}

/// The id of the job named `name` once `squeue` lists it (in `state`, if not empty).
fn wait_for_job(name: &str, state: &str) -> String {
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let queue = Command::new("squeue").args(["--noheader", "--format=%i|%j|%T"]).output().unwrap();
        let text = String::from_utf8_lossy(&queue.stdout).to_string();
        let found = text.lines().find(|l| l.contains(&format!("|{name}|")) && l.ends_with(state));
        if let Some(line) = found {
            return line.split('|').next().unwrap().to_string();
        }
        assert!(Instant::now() < deadline, "job {name} never reached the queue{}: {text}", state);
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn the_main_job_under_slurm_gives_the_local_run_s_hashes() {
    if !cluster_available() {
        return;
    }
    let ws = Workspace::new();
    let pipeline = env!("CARGO_BIN_EXE_pipeline");
    let local_args = main_job_args("local");
    let local = run(pipeline, &ws, &local_args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(local.status.success(), "{}", stderr(&local));
    let mut slurm_args = main_job_args("shared");
    slurm_args.extend(["--executor".into(), "slurm".into()]);
    let slurm = run(pipeline, &ws, &slurm_args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(slurm.status.success(), "{}", stderr(&slurm));
    let (local_hashes, remote) = (outputs(&local.stdout), outputs(&slurm.stdout));
    assert_eq!(local_hashes.len(), 16);
    assert_eq!(local_hashes, remote, "every output hash must equal the local run's");
    let summary = events(&String::from_utf8_lossy(&slurm.stdout));
    assert_eq!(summary["slurm"]["submitted"], 13, "the 13 pure stages are jobs; the 3 captures ran here");
    // The merge's kind asks for 4 CPUs: clamped to the node's 2. Its memory comes from its input
    // (256 MB + 1.25 × 1.0 × the capture's MB), not from a fixed 8 GB.
    let script = std::fs::read_dir(ws.path().join("shared/slurm"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.file_name().unwrap().to_string_lossy().starts_with("merged-") && p.extension().unwrap() == "sh")
        .expect("the merge's batch script");
    let text = std::fs::read_to_string(script).unwrap();
    assert!(text.contains("#SBATCH --cpus-per-task=2\n"), "{text}");
    let capture_bytes =
        events(&String::from_utf8_lossy(&local.stdout))["dense"]["outputs"]["capture"]["bytes"].as_f64().unwrap();
    let memory: f64 = text.split("#SBATCH --mem=").nth(1).unwrap().split('M').next().unwrap().parse().unwrap();
    let expected = 256.0 + (1.25 * 1.0 * capture_bytes / 1e6).ceil();
    assert_eq!(memory, expected, "{text}");
    // The action records were written on the compute node by `pipeline exec`, and a rerun
    // under Slurm submits nothing.
    let again = run(pipeline, &ws, &slurm_args.iter().map(String::as_str).collect::<Vec<_>>());
    let again = events(&String::from_utf8_lossy(&again.stdout));
    assert_eq!(again["summary"]["cached"], 16);
    assert_eq!(again["slurm"]["submitted"], 0);
}

const CHAIN: &str = r#"
[stage.start]
kind = "number"
value = 1.2

[stage.rounded]
kind = "round"
inputs = { x = "start" }

[stage.total]
kind = "add"
inputs = { a = "rounded.rounded", b = "start" }
offset = 10
"#;

#[test]
fn a_sweep_under_slurm_matches_the_local_sweep() {
    if !cluster_available() {
        return;
    }
    let ws = Workspace::new();
    ws.write("p.toml", CHAIN);
    let testkit = common::testkit();
    let sweep = |store: &str, extra: &[&str]| {
        let mut args = vec!["sweep", "p.toml", "--json", "--store", store, "--set", "start.value=1.2,1.4,2.6"];
        args.extend_from_slice(extra);
        let out = run(testkit, &ws, &args);
        assert!(out.status.success(), "{}", stderr(&out));
        out
    };
    let local = sweep("local", &[]);
    let remote = sweep("shared", &["--executor", "slurm"]);
    let hashes = |out: &Output| -> Vec<String> {
        String::from_utf8_lossy(&out.stdout)
            .lines()
            .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
            .filter(|e| e["event"] == "stage")
            .map(|e| format!("{} {}", e["key"], e["outputs"]))
            .collect::<std::collections::BTreeSet<_>>()
            .into_iter()
            .collect()
    };
    assert_eq!(hashes(&local).len(), 9, "3 points of 3 distinct stages");
    assert_eq!(hashes(&local), hashes(&remote), "keys and output hashes equal the local sweep's");
    let events = events(&String::from_utf8_lossy(&remote.stdout));
    assert_eq!(events["summary"]["failed"], 0);
}

#[test]
fn a_killed_job_is_reported_with_its_stage_and_the_rest_finishes() {
    if !cluster_available() {
        return;
    }
    let ws = Workspace::new();
    ws.write(
        "k.toml",
        r#"
[stage.victim_source]
kind = "number"
value = 3.0

[stage.victim]
kind = "add"
inputs = { a = "victim_source" }
delay_ms = 60000

[stage.bystander]
kind = "add"
inputs = { a = "victim_source" }
offset = 1
"#,
    );
    let child = Command::new(common::testkit())
        .args(["run", "k.toml", "--executor", "slurm", "--keep-going", "--json"])
        .current_dir(ws.path())
        .env_remove("PIPELINE_STORE")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let id = wait_for_job("pipeline:victim", "RUNNING");
    assert!(Command::new("scancel").arg(&id).status().unwrap().success());
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let events = events(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(events["victim"]["status"], "failed");
    let message = events["victim"]["message"].as_str().unwrap();
    assert!(message.contains("stage `victim`") && message.contains("CANCELLED"), "{message}");
    assert!(message.contains("exit status") && message.contains(".log"), "{message}");
    assert_eq!(events["bystander"]["status"], "ran", "--keep-going finishes the rest");
}

#[test]
fn a_request_the_cluster_cannot_meet_and_a_missing_cluster_are_clear_errors() {
    if !cluster_available() {
        return;
    }
    let ws = Workspace::new();
    ws.write("big.toml", "[stage.huge]\nkind = \"number\"\nvalue = 1.0\nslurm = { cpus = 64 }\n");
    let out = run(common::testkit(), &ws, &["run", "big.toml", "--executor", "slurm"]);
    assert_eq!(out.status.code(), Some(1));
    let text = stderr(&out);
    assert!(text.contains("asks for 64 CPUs") && text.contains("huge.slurm"), "{text}");
    let out = Command::new(common::testkit())
        .args(["run", "big.toml", "--executor", "slurm", "--store", "other"])
        .current_dir(ws.path())
        .env("SLURM_CONF", "/nonexistent/slurm.conf")
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(stderr(&out).contains("sbatch refused stage `huge`"), "{}", stderr(&out));
    let out = run(common::testkit(), &ws, &["run", "big.toml", "--partition", "x"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(stderr(&out).contains("--executor slurm"), "{}", stderr(&out));
}

#[test]
fn ctrl_c_on_the_submit_host_cancels_what_it_submitted() {
    if !cluster_available() {
        return;
    }
    let ws = Workspace::new();
    ws.write("c.toml", "[stage.interrupted]\nkind = \"number\"\nvalue = 5.0\ndelay_ms = 60000\n");
    let child = Command::new(common::testkit())
        .args(["run", "c.toml", "--executor", "slurm"])
        .current_dir(ws.path())
        .env_remove("PIPELINE_STORE")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let id = wait_for_job("pipeline:interrupted", "");
    // SAFETY: signalling our own child process.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let out = child.wait_with_output().unwrap();
    assert_eq!(out.status.code(), Some(130), "{}", stderr(&out));
    let state =
        Command::new("squeue").args(["--noheader", "--states=all", "--format=%T", "--jobs", &id]).output().unwrap();
    assert_eq!(String::from_utf8_lossy(&state.stdout).trim(), "CANCELLED");
}

/// Where the test cluster enforces memory (task/cgroup, see `tests/slurm/cluster.sh`), a job
/// that asks for less than its stage needs is killed and reported as such; the request the
/// executor computes from the inputs (the main-job test above) fits.
#[test]
fn a_memory_request_that_is_too_small_fails_under_enforcement() {
    if !cluster_available() {
        return;
    }
    let enforcement = std::env::var("PIPELINE_SLURM_MEMORY").unwrap_or_else(|_| "none: not reported".into());
    if !enforcement.starts_with("cgroup") {
        eprintln!("the test cluster does not enforce memory ({enforcement}): skipped");
        return;
    }
    let ws = Workspace::new();
    // The 32³ resample holds its grid of sums, 170 × 32³ × 16 bytes = 89 MB, whatever the frame
    // size. (A merge would not do: it streams, and at 128² fits in 8 MB of heap.)
    let mut args = main_job_args("shared");
    args.extend(
        ["--only", "binned", "--executor", "slurm", "--set", "binned.slurm={ memory_mb = 40 }"].map(String::from),
    );
    let out = run(env!("CARGO_BIN_EXE_pipeline"), &ws, &args.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    let events = events(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(events["binned"]["status"], "failed");
    let message = events["binned"]["message"].as_str().unwrap();
    assert!(message.contains("OUT_OF_MEMORY"), "{message}");
}

/// A `command` stage runs on the node like any stage: the same keys and output hashes as a
/// local run, its log stored, its metrics reported.
#[test]
fn a_command_stage_runs_on_a_node_as_it_runs_locally() {
    if !cluster_available() {
        return;
    }
    let ws = Workspace::new();
    ws.write("numbers.csv", "1\n2\n3\n");
    ws.write(
        "p.toml",
        "[stage.table]\nkind = \"file\"\npath = \"numbers.csv\"\n\n[stage.count]\nkind = \"command\"\ninputs = { table = \"table\" }\n\
         shell = \"wc -l < \\\"$PIPELINE_INPUT_TABLE/numbers.csv\\\" > \\\"$PIPELINE_OUTPUT_OUT/n.txt\\\"; echo '{\\\"lines\\\": 3}' > \\\"$PIPELINE_METRICS\\\"\"\noutputs = [\"out\"]\n",
    );
    let testkit = common::testkit();
    let local = run(testkit, &ws, &["run", "p.toml", "--json", "--store", "local"]);
    assert!(local.status.success(), "{}", stderr(&local));
    let remote = run(testkit, &ws, &["run", "p.toml", "--json", "--store", "shared", "--executor", "slurm"]);
    assert!(remote.status.success(), "{}", stderr(&remote));
    assert_eq!(outputs(&local.stdout), outputs(&remote.stdout));
    let events = events(&String::from_utf8_lossy(&remote.stdout));
    assert_eq!(events["count"]["metrics"]["lines"], 3.0, "{}", events["count"]);
}
