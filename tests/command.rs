//! The `command` kind end to end: a user's Python (numpy) and shell programs as stages, keyed by
//! their scripts' content, failing with their exit status and log, killed with their process
//! group, and feeding built-in stages through typed outputs.

mod common;
use common::{events, status_of, stderr, Workspace};
use std::time::{Duration, Instant};

const NUMBERS: &str = "x\n1.5\n2.5\n4.0\n8.0\n";

const NUMPY_SCRIPT: &str = r#"import json, os, pathlib
import numpy as np
params = json.load(open(os.environ["PIPELINE_PARAMS"]))
x = np.loadtxt(pathlib.Path(os.environ["PIPELINE_INPUT_TABLE"]) / "numbers.csv", skiprows=1)
out = pathlib.Path(os.environ["PIPELINE_OUTPUT_STATS"])
np.save(out / "scaled.npy", x * params["scale"])
json.dump({"mean": float(x.mean()) * params["scale"], "std": float(x.std())}, open(os.environ["PIPELINE_METRICS"], "w"))
print("read", x.size, "numbers")
"#;

const NUMPY_PIPELINE: &str = r#"
[stage.table]
kind = "file"
path = "numbers.csv"

[stage.stats]
kind = "command"
inputs = { table = "table" }
run = ["python3", "scripts/stats.py"]
script = "scripts/stats.py"
params = { scale = 2.0 }
outputs = ["stats"]
"#;

fn has_numpy() -> bool {
    let ok =
        std::process::Command::new("python3").args(["-c", "import numpy"]).output().is_ok_and(|o| o.status.success());
    if !ok {
        eprintln!("python3 with numpy is not installed here: skipped (CI installs numpy and runs it)");
        assert!(std::env::var_os("CI").is_none(), "CI must have numpy");
    }
    ok
}

fn workspace(pipeline: &str) -> Workspace {
    let ws = Workspace::new();
    ws.write("p.toml", pipeline);
    ws.write("numbers.csv", NUMBERS);
    ws
}

#[test]
fn a_numpy_stage_runs_is_cached_and_reruns_when_its_script_params_or_input_change() {
    if !has_numpy() {
        return;
    }
    let ws = workspace(NUMPY_PIPELINE);
    ws.write("scripts/stats.py", NUMPY_SCRIPT);
    let first = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(status_of(&first, "stats"), "ran");
    // Independent arithmetic: mean 4.0, population std of (1.5, 2.5, 4, 8).
    let values = [1.5f64, 2.5, 4.0, 8.0];
    let mean = values.iter().sum::<f64>() / 4.0;
    let std = (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / 4.0).sqrt();
    assert!((first["stats"]["metrics"]["mean"].as_f64().unwrap() - 2.0 * mean).abs() < 1e-12);
    assert!((first["stats"]["metrics"]["std"].as_f64().unwrap() - std).abs() < 1e-12);
    let shown = ws.ok(&["show", "p.toml", "stats"]);
    assert!(
        shown.contains("scaled.npy") && shown.contains("read 4 numbers"),
        "show lists outputs and the log's tail: {shown}"
    );

    assert_eq!(status_of(&events(&ws.ok(&["run", "p.toml", "--json"])), "stats"), "cached");
    ws.write("scripts/stats.py", &format!("{NUMPY_SCRIPT}# an edit\n"));
    assert_eq!(
        status_of(&events(&ws.ok(&["run", "p.toml", "--json"])), "stats"),
        "ran",
        "script content is in the key"
    );
    assert_eq!(
        status_of(&events(&ws.ok(&["run", "p.toml", "--json", "--set", "stats.params={ scale = 3.0 }"])), "stats"),
        "ran"
    );
    ws.write("numbers.csv", "x\n1.0\n");
    let changed = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(status_of(&changed, "stats"), "ran", "input content is in the key");
    assert_eq!(changed["stats"]["metrics"]["mean"].as_f64(), Some(2.0));

    let out = ws.path().join("export");
    ws.ok(&["export", "p.toml", "stats", out.to_str().unwrap()]);
    let npy = std::fs::read(out.join("stats/scaled.npy")).unwrap();
    assert!(npy.starts_with(b"\x93NUMPY") && String::from_utf8_lossy(&npy[..128]).contains("<f8"));
}

#[test]
fn an_undeclared_script_is_not_in_the_sandbox() {
    if !has_numpy() {
        return;
    }
    let ws = workspace(&NUMPY_PIPELINE.replace("script = \"scripts/stats.py\"\n", ""));
    ws.write("scripts/stats.py", NUMPY_SCRIPT);
    let out = ws.run(&["run", "p.toml"]);
    assert!(!out.status.success());
    let text = stderr(&out);
    assert!(text.contains("exited with status 2") && text.contains("scripts/stats.py"), "{text}");
}

const SHELL_PIPELINE: &str = r#"
[stage.table]
kind = "file"
path = "numbers.csv"

[stage.count]
kind = "command"
inputs = { table = "table" }
shell = "wc -l < \"$PIPELINE_INPUT_TABLE/numbers.csv\" > \"$PIPELINE_OUTPUT_COUNT/lines.txt\"; mkdir -p \"$PIPELINE_OUTPUT_COUNT/extra\"; echo kept > \"$PIPELINE_OUTPUT_COUNT/extra/note.txt\"; echo counted"
outputs = ["count"]
"#;

#[test]
fn a_shell_stage_writes_its_outputs_and_extra_files_in_a_declared_output_are_kept() {
    let ws = workspace(SHELL_PIPELINE);
    ws.ok(&["run", "p.toml"]);
    let out = ws.path().join("export");
    ws.ok(&["export", "p.toml", "count", out.to_str().unwrap()]);
    assert_eq!(std::fs::read_to_string(out.join("count/lines.txt")).unwrap().trim(), "5");
    assert_eq!(std::fs::read_to_string(out.join("count/extra/note.txt")).unwrap().trim(), "kept");
    assert_eq!(std::fs::read_to_string(out.join("log/log.txt")).unwrap().trim(), "counted");
    let store_tmp = ws.store().join("tmp");
    let left: Vec<_> = std::fs::read_dir(&store_tmp).map(|d| d.flatten().collect()).unwrap_or_default();
    assert!(left.is_empty(), "the sandbox is removed after the run: {left:?}");
}

/// The engine runs with transparent huge pages off (`src/pages.rs`); the programs it starts get
/// the system's policy back, whatever it is.
#[test]
fn a_program_gets_the_systems_huge_page_policy_not_the_engines() {
    let own = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    let Some(own) = own.lines().find(|l| l.starts_with("THP_enabled:")).map(|l| l.trim().to_string()) else {
        eprintln!("skipped: this kernel's /proc/PID/status has no THP_enabled line");
        return;
    };
    let ws = workspace(
        r#"
[pipeline]
name = "pages"

[stage.pages]
kind = "command"
shell = "grep THP_enabled /proc/self/status > \"$PIPELINE_OUTPUT_PAGES/child.txt\"; grep THP_enabled /proc/$PPID/status > \"$PIPELINE_OUTPUT_PAGES/engine.txt\""
outputs = ["pages"]
"#,
    );
    ws.ok(&["run", "p.toml"]);
    let out = ws.path().join("export");
    ws.ok(&["export", "p.toml", "pages", out.to_str().unwrap()]);
    let read = |name: &str| std::fs::read_to_string(out.join("pages").join(name)).unwrap().trim().replace('\t', " ");
    assert_eq!(read("child.txt"), own.replace('\t', " "), "the program sees the system's policy");
    assert_eq!(read("engine.txt"), "THP_enabled: 0", "the engine itself runs without huge pages");
}

#[test]
fn anything_under_outputs_that_no_output_declares_is_an_error() {
    let ws = workspace(&SHELL_PIPELINE.replace("echo counted\"", "echo stray > \\\"$PIPELINE_OUTPUTS/stray.txt\\\"\""));
    let out = ws.run(&["run", "p.toml"]);
    let text = stderr(&out);
    assert!(!out.status.success() && text.contains("`outputs/stray.txt`, which is not a declared output"), "{text}");
}

#[test]
fn a_failing_program_reports_its_exit_status_and_the_end_of_its_log() {
    let ws = workspace(
        r#"
[stage.fail]
kind = "command"
shell = "for i in $(seq 1 40); do echo line $i; done; echo 'bad input' >&2; exit 3"
outputs = ["out"]
"#,
    );
    let out = ws.run(&["run", "p.toml"]);
    assert!(!out.status.success());
    let text = stderr(&out);
    assert!(text.contains("exited with status 3"), "{text}");
    assert!(text.contains("| bad input") && text.contains("| line 40"), "the tail of the log: {text}");
    assert!(!text.contains("| line 10\n"), "only the end of the log: {text}");
}

#[test]
fn a_program_that_writes_into_its_input_fails_and_the_store_heals() {
    let ws = workspace(
        r#"
[stage.table]
kind = "file"
path = "numbers.csv"

[stage.vandal]
kind = "command"
inputs = { table = "table" }
shell = "echo 99 >> \"$PIPELINE_INPUT_TABLE/numbers.csv\"; echo done > \"$PIPELINE_OUTPUT_OUT/x\""
outputs = ["out"]
"#,
    );
    let out = ws.run(&["run", "p.toml"]);
    let text = stderr(&out);
    assert!(!out.status.success() && text.contains("changed its input `table/numbers.csv`"), "{text}");
    // The damaged object is noticed and the file stage computed again: the original content.
    ws.write(
        "p.toml",
        &std::fs::read_to_string(ws.path().join("p.toml")).unwrap().replace(
            "echo 99 >> \\\"$PIPELINE_INPUT_TABLE/numbers.csv\\\"; echo done",
            "cat \\\"$PIPELINE_INPUT_TABLE/numbers.csv\\\"",
        ),
    );
    ws.ok(&["run", "p.toml"]);
    let export = ws.path().join("export");
    ws.ok(&["export", "p.toml", "vandal", export.to_str().unwrap()]);
    assert_eq!(std::fs::read_to_string(export.join("out/x")).unwrap(), NUMBERS);
}

#[test]
fn a_timeout_kills_the_program() {
    let ws = workspace(
        r#"
[stage.slow]
kind = "command"
run = ["sleep", "30"]
timeout_seconds = 0.5
outputs = ["out"]
"#,
    );
    let started = Instant::now();
    let out = ws.run(&["run", "p.toml"]);
    assert!(started.elapsed() < Duration::from_secs(10));
    let text = stderr(&out);
    assert!(!out.status.success() && text.contains("ran longer than timeout_seconds = 0.5"), "{text}");
}

fn alive(pid: i32) -> bool {
    // A zombie has exited; only a running process counts.
    std::fs::read_to_string(format!("/proc/{pid}/stat"))
        .is_ok_and(|stat| stat.rsplit(')').next().is_some_and(|rest| !rest.trim_start().starts_with('Z')))
}

#[test]
fn ctrl_c_kills_the_programs_whole_process_group() {
    let ws = Workspace::new();
    let pid_file = ws.path().join("background.pid");
    ws.write(
        "p.toml",
        &format!(
            "[stage.hang]\nkind = \"command\"\nshell = \"sleep 300 & echo $! > {}; wait\"\noutputs = [\"out\"]\n",
            pid_file.display()
        ),
    );
    let mut child = ws.command(&["run", "p.toml"]).spawn().unwrap();
    let deadline = Instant::now() + Duration::from_secs(20);
    while std::fs::read_to_string(&pid_file).map_or(true, |t| t.trim().is_empty()) {
        assert!(Instant::now() < deadline, "the program never started");
        std::thread::sleep(Duration::from_millis(20));
    }
    let background: i32 = std::fs::read_to_string(&pid_file).unwrap().trim().parse().unwrap();
    assert!(alive(background));
    // SAFETY: signals the child we spawned.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let started = Instant::now();
    let status = child.wait().unwrap();
    assert!(started.elapsed() < Duration::from_secs(10), "stopped promptly");
    assert!(!status.success());
    let deadline = Instant::now() + Duration::from_secs(5);
    while alive(background) {
        assert!(Instant::now() < deadline, "the program's background job {background} survived Ctrl-C");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn a_typed_output_must_keep_its_types_contract() {
    let ws = workspace(
        r#"
[stage.fake]
kind = "command"
shell = "echo '{}' > \"$PIPELINE_OUTPUT_BRRDF/resample.json\""
outputs = { brrdf = "brrdf" }

[stage.render]
kind = "render"
inputs = { brrdf = "fake.brrdf" }
width = 16
height = 12
samples = 1
spheres = [{ centre = [0.0, 0.0, 0.0], material = "measured" }]
"#,
    );
    let out = common::pipeline(&ws, &["run", "p.toml"]);
    let text = stderr(&out);
    assert!(!out.status.success());
    assert!(text.contains("output `brrdf` of stage `fake`") && text.contains("missing: brrdf.npy, mask.npy"), "{text}");
}

#[test]
fn keys_hold_the_argv_and_the_program_or_its_declared_version() {
    let ws = workspace(
        r#"
[stage.tool]
kind = "command"
run = ["./tool.sh", "first"]
script = "tool.sh"
outputs = ["out"]
"#,
    );
    let tool = ws.write("tool.sh", "#!/bin/sh\necho \"$1\" > \"$PIPELINE_OUTPUT_OUT/arg.txt\"\n");
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&tool, std::fs::Permissions::from_mode(0o755)).unwrap();
    assert_eq!(status_of(&events(&ws.ok(&["run", "p.toml", "--json"])), "tool"), "ran");
    assert_eq!(status_of(&events(&ws.ok(&["run", "p.toml", "--json"])), "tool"), "cached");
    let second = events(&ws.ok(&["run", "p.toml", "--json", "--set", "tool.run=[\"./tool.sh\", \"second\"]"]));
    assert_eq!(status_of(&second, "tool"), "ran", "the argv is in the key");
    // A program on PATH is keyed by its content; a declared version stands in for it.
    ws.write("p.toml", "[stage.t]\nkind = \"command\"\nrun = [\"true\"]\noutputs = [\"out\"]\n");
    let plan = ws.ok(&["run", "p.toml", "--json"]);
    assert_eq!(status_of(&events(&plan), "t"), "ran");
    assert_eq!(
        status_of(&events(&ws.ok(&["run", "p.toml", "--json", "--set", "t.version=\"coreutils 9\""])), "t"),
        "ran"
    );
    assert_eq!(
        status_of(&events(&ws.ok(&["run", "p.toml", "--json", "--set", "t.version=\"coreutils 9\""])), "t"),
        "cached"
    );
}

#[test]
fn bad_command_stages_are_configuration_errors() {
    for (body, expected) in [
        ("outputs = [\"out\"]", "give the program to run"),
        ("run = [\"no-such-program-anywhere\"]\noutputs = [\"out\"]", "is not on PATH"),
        ("run = [\"true\"]", "declare at least one output"),
        ("run = [\"true\"]\noutputs = [\"log\"]", "`log` is the program's stdout"),
        ("run = [\"true\"]\noutputs = [\"out\"]\nscript = \"../outside.py\"", "without `..`"),
        ("run = [\"true\"]\noutputs = [\"out\"]\nscript = \"missing.py\"", "cannot read"),
        ("run = [\"true\"]\nshell = \"true\"\noutputs = [\"out\"]", "not both"),
        ("run = [\"true\"]\noutputs = [\"out\"]\nenv = { PIPELINE_X = \"1\" }", "not starting with PIPELINE_"),
    ] {
        let ws = Workspace::new();
        ws.write("p.toml", &format!("[stage.c]\nkind = \"command\"\n{body}\n"));
        let out = ws.run(&["run", "p.toml"]);
        let text = stderr(&out);
        assert!(!out.status.success() && text.contains(expected), "{body}: expected `{expected}` in {text}");
    }
}

/// A Lambertian BRRDF written by numpy from scratch: R = 0.99/π on the diagonal pairs, 0 off it
/// (the Spectralon target's analytic model, which the renderer knows independently).
const LAMBERT_BRRDF: &str = r#"import json, os, pathlib
import numpy as np
out = pathlib.Path(os.environ["PIPELINE_OUTPUT_BRRDF"])
bins = json.load(open(os.environ["PIPELINE_PARAMS"]))["bins"]
pairs = [{"excitation": {"band": float(e)}, "emission": float(o)}
         for e in range(380, 721, 20) for o in range(400, 721, 20) if o >= e]
tensor = np.zeros((len(pairs), bins, bins, bins), dtype=np.float32)
for k, p in enumerate(pairs):
    if p["excitation"]["band"] == p["emission"]:
        tensor[k] = 0.99 / np.pi
np.save(out / "brrdf.npy", tensor)
np.save(out / "mask.npy", np.ones(tensor.shape, dtype=np.uint8))
json.dump({"units": "sr^-1", "layout": "brrdf[pair, a, b, c]", "parameterization": "rusinkiewicz",
           "bins": bins, "pairs": pairs, "material": "spectralon",
           "solver_iterations_max": 0, "solver_residual_max": 0.0}, open(out / "resample.json", "w"))
"#;

#[test]
fn a_typed_output_from_numpy_feeds_the_renderer() {
    if !has_numpy() {
        return;
    }
    let ws = workspace(
        r#"
[stage.lambert]
kind = "command"
run = ["python3", "lambert.py"]
script = "lambert.py"
params = { bins = 8 }
outputs = { brrdf = "brrdf" }

[stage.render]
kind = "render"
inputs = { brrdf = "lambert.brrdf" }
width = 48
height = 32
samples = 4
compare = []
spheres = [{ centre = [-1.15, 0.0, 0.0], material = "measured" }, { centre = [1.15, 0.0, 0.0], material = "spectralon" }]
"#,
    );
    ws.write("lambert.py", LAMBERT_BRRDF);
    let out = common::pipeline(&ws, &["run", "p.toml", "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let run = events(&String::from_utf8_lossy(&out.stdout));
    let delta_e = run["render"]["metrics"]["delta_e_mean_vs_analytic"].as_f64().unwrap();
    // The same samples on both sides and a constant looked up from bins is exact: measured
    // 7e-7 (float32 rounding of 0.99/π); a misread pair order or layout would be ΔE > 1.
    assert!(delta_e < 1e-4, "the numpy-written Lambertian renders as the analytic Spectralon: ΔE {delta_e}");
}
