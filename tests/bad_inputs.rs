//! A corpus of bad inputs: every one must end with its exit code (2 for a configuration error,
//! found before the store is touched; 1 for a problem found while running), a message that names
//! the file or entry at fault and says what to do, no panic, and a store exactly as it was.
//! For the few run-time cases the store is opened first (by `plan`) and the comparison leaves out
//! `filecache.json`, `verified.json` (caches of hashes, which reading bad files may add to) and
//! `locks/` (the lock files of the stages that tried).

mod common;
use common::{copy_tree, pipeline, replay_pipeline, stderr, tree_snapshot, Workspace, SMALL_CAPTURE};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

const GOOD: &str = "[stage.one]\nkind = \"number\"\nvalue = 1.5\n\n[stage.two]\nkind = \"round\"\ninputs = { x = \"one\" }\n\n[stage.sum]\nkind = \"add\"\ninputs = { a = \"two.rounded\" }\n";
const SOURCE: &str = "[stage.reading]\nkind = \"probe\"\nsensor = \"s.txt\"\n\n[stage.sum]\nkind = \"add\"\ninputs = { a = \"reading\" }\n";

#[derive(Clone, Copy, PartialEq)]
enum Binary {
    /// `pipeline-testkit` (engine-test kinds).
    Testkit,
    /// `pipeline` (the domain kinds).
    Product,
}

struct Case {
    name: &'static str,
    binary: Binary,
    /// Files to write (relative path, text).
    files: Vec<(&'static str, String)>,
    /// Extra preparation (datasets, FIFOs, symlinks).
    prepare: Option<fn(&Workspace)>,
    args: Vec<String>,
    code: i32,
    /// Every string must appear in stderr (or stdout): the place at fault and what to do.
    says: Vec<&'static str>,
}

fn case(name: &'static str, text: &str, says: &[&'static str]) -> Case {
    Case {
        name,
        binary: Binary::Testkit,
        files: vec![("p.toml", text.to_string())],
        prepare: None,
        args: vec!["run".into(), "p.toml".into()],
        code: 2,
        says: says.to_vec(),
    }
}

fn edit(from: &str, to: &str) -> String {
    assert!(GOOD.contains(from), "`{from}` not in GOOD");
    GOOD.replacen(from, to, 1)
}

impl Case {
    fn args(mut self, args: &[&str]) -> Case {
        self.args = args.iter().map(|s| s.to_string()).collect();
        self
    }
    fn more_args(mut self, args: &[&str]) -> Case {
        self.args.extend(args.iter().map(|s| s.to_string()));
        self
    }
    fn file(mut self, path: &'static str, text: &str) -> Case {
        self.files.push((path, text.to_string()));
        self
    }
    fn product(mut self) -> Case {
        self.binary = Binary::Product;
        self
    }
    fn prepare(mut self, f: fn(&Workspace)) -> Case {
        self.prepare = Some(f);
        self
    }
    fn code(mut self, code: i32) -> Case {
        self.code = code;
        self
    }
}

/// A small recorded dataset, made once and copied into each workspace that needs one.
fn dataset_template() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let ws = Box::leak(Box::new(Workspace::new()));
        ws.write("capture.toml", SMALL_CAPTURE);
        let out = pipeline(ws, &["run", "capture.toml", "--only", "dense"]);
        assert!(out.status.success(), "{}", stderr(&out));
        assert!(pipeline(ws, &["export", "capture.toml", "dense", "recorded"]).status.success());
        ws.path().join("recorded")
    })
}

fn with_dataset(ws: &Workspace) {
    copy_tree(dataset_template(), &ws.path().join("recorded"));
}

fn edit_manifest(ws: &Workspace, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = ws.path().join("recorded/dataset.json");
    let mut manifest: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    edit(&mut manifest);
    std::fs::write(path, serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
}

fn replay(name: &'static str, prepare: fn(&Workspace), says: &[&'static str]) -> Case {
    case(name, &replay_pipeline("recorded"), says).product().prepare(prepare)
}

fn fifo(path: &Path) {
    let status = std::process::Command::new("mkfifo").arg(path).status().unwrap();
    assert!(status.success());
}

fn corpus() -> Vec<Case> {
    let huge = "x".repeat(10 * 1024 * 1024);
    // One command-line argument can hold at most 128 KiB (Linux's MAX_ARG_STRLEN).
    let long_arg = "x".repeat(120_000);
    vec![
        // The pipeline file itself.
        case("no such file", GOOD, &["absent.toml", "check the path"]).args(&["run", "absent.toml"]),
        case("empty file", "", &["p.toml", "no stages", "add a stage"]),
        case("toml syntax", &edit("kind = \"round\"", "kind = \"round"), &["p.toml:", "invalid TOML", "fix the TOML"]),
        case(
            "unknown table",
            &format!("{GOOD}\n[stages.x]\nkind = \"number\"\n"),
            &["p.toml:", "unknown top-level table", "did you mean `stage`"],
        ),
        case("sweep file to run", "[sweep]\npipeline = \"p.toml\"\n", &["this is a sweep file", "pipeline sweep"]),
        case("stage is not a table", "stage = 3\n", &["p.toml:", "`stage` must hold"]),
        case("stage not a table", "[stage]\none = 3\n", &["p.toml:", "stage `one` must be a table"]),
        case("no kind", "[stage.one]\nvalue = 1\n", &["p.toml:", "has no `kind`", "add e.g. `kind ="]),
        case("kind not a string", "[stage.one]\nkind = 3\n", &["p.toml:", "`kind` must be a string", "double quotes"]),
        case(
            "unknown kind",
            &edit("kind = \"round\"", "kind = \"rund\""),
            &["p.toml:", "unknown stage kind `rund`", "did you mean `round`"],
        ),
        case(
            "unknown parameter",
            &edit("value = 1.5", "valeu = 1.5"),
            &["p.toml:", "unknown parameter `valeu`", "did you mean `value`"],
        ),
        case(
            "wrong type",
            &edit("value = 1.5", "value = \"1.5\""),
            &["p.toml:", "expected a number", "pipeline kinds number"],
        ),
        case(
            "out of range",
            &edit("value = 1.5", "value = 1.5\ndelay_ms = 9999999"),
            &["p.toml:", "out of range", "change `delay_ms`"],
        ),
        case("nan", &edit("value = 1.5", "value = nan"), &["p.toml:", "must be a finite number"]),
        case("infinity", &edit("value = 1.5", "value = -inf"), &["p.toml:", "must be a finite number"]),
        case("negative count", &edit("value = 1.5", "value = 1.5\ndelay_ms = -1"), &["p.toml:", "expected a whole"]),
        case(
            "inputs not a table",
            &edit("inputs = { x = \"one\" }", "inputs = \"one\""),
            &["p.toml:", "`inputs` must be a table", "inputs = { PORT"],
        ),
        case(
            "input no port",
            &edit("inputs = { x = \"one\" }", "inputs = { y = \"one\" }"),
            &["p.toml:", "has no input `y`", "did you mean `x`"],
        ),
        case(
            "input no stage",
            &edit("inputs = { x = \"one\" }", "inputs = { x = \"uno\" }"),
            &["p.toml:", "names no stage `uno`", "did you mean `one`"],
        ),
        case(
            "input not a string",
            &edit("inputs = { x = \"one\" }", "inputs = { x = 1 }"),
            &["p.toml:", "an input must be a string"],
        ),
        case(
            "output no port",
            &edit("a = \"two.rounded\"", "a = \"two.roundd\""),
            &["p.toml:", "has no output `roundd`", "did you mean `rounded`"],
        ),
        case(
            "ambiguous output",
            &edit("a = \"two.rounded\"", "a = \"two\""),
            &["p.toml:", "several outputs", "`two.rounded`"],
        ),
        case(
            "artifact type",
            &edit("a = \"two.rounded\"", "a = \"two.parity\""),
            &["p.toml:", "takes `number`", "connect a stage whose output is of type"],
        ),
        case(
            "missing input",
            &edit("inputs = { a = \"two.rounded\" }\n", ""),
            &["p.toml:", "needs its input `a` connected", "add `inputs = { a ="],
        ),
        case("cycle", &edit("inputs = { x = \"one\" }", "inputs = { x = \"sum\" }"), &["p.toml:", "cycle"]),
        case(
            "duplicate stage",
            &format!("{GOOD}\n[stage.one]\nkind = \"number\"\n"),
            &["p.toml:", "defined twice", "rename or remove"],
        ),
        case(
            "dotted stage name",
            &format!("{GOOD}\n[stage.\"mer.ged\"]\nkind = \"number\"\n"),
            &["p.toml:", "stage name `mer.ged` cannot be used", "e.g. `mer_ged`"],
        ),
        case(
            "spaced stage name",
            &format!("{GOOD}\n[stage.\"a b\"]\nkind = \"number\"\n"),
            &["p.toml:", "`a b` cannot be used", "e.g. `a_b`"],
        ),
        case(
            "empty stage name",
            &format!("{GOOD}\n[stage.\"\"]\nkind = \"number\"\n"),
            &["p.toml:", "cannot be used", "rename it"],
        ),
        case(
            "pipeline unknown key",
            &format!("[pipeline]\nnmae = \"x\"\n{GOOD}"),
            &["p.toml:", "unknown key `nmae`", "did you mean `name`"],
        ),
        case("pipeline name type", &format!("[pipeline]\nname = 3\n{GOOD}"), &["p.toml:", "`name` must be a string"]),
        case(
            "slurm unknown field",
            &edit("value = 1.5", "value = 1.5\nslurm = { cpu = 2 }"),
            &["p.toml:", "bad `slurm` table", "slurm = { cpus"],
        ),
        case(
            "slurm zero",
            &edit("value = 1.5", "value = 1.5\nslurm = { cpus = 0 }"),
            &["p.toml:", "zero CPUs", "at least 1"],
        ),
        case(
            "slurm type",
            &edit("value = 1.5", "value = 1.5\nslurm = { memory_mb = \"8G\" }"),
            &["p.toml:", "bad `slurm` table"],
        ),
        // The command line.
        case("set malformed", GOOD, &["--set one.value", "STAGE.PARAM=VALUE"]).more_args(&["--set", "one.value"]),
        case("set unknown stage", GOOD, &["--set uno.value", "did you mean `one`"])
            .more_args(&["--set", "uno.value=2"]),
        case("set bad type", GOOD, &["--set one.value=\"x\"", "the command line", "expected a number"])
            .more_args(&["--set", "one.value=\"x\""]),
        case("set bad toml", GOOD, &["the command line", "invalid TOML"]).more_args(&["--set", "one.value=[1,"]),
        case("set unknown parameter", GOOD, &["--set one.valeu", "did you mean `value`"])
            .more_args(&["--set", "one.valeu=2"]),
        case("set out of range", GOOD, &["--set one.delay_ms", "change `delay_ms`"])
            .more_args(&["--set", "one.delay_ms=9999999"]),
        case(
            "huge value",
            &edit("value = 1.5", &format!("value = \"{huge}\"")),
            &["p.toml", "expected a number", "more bytes not"],
        ),
        case(
            "huge unknown parameter",
            &edit("value = 1.5", &format!("value = 1.5\nnote = \"{huge}\"")),
            &["p.toml", "unknown parameter `note`"],
        ),
        case("huge set value", GOOD, &["the command line", "more bytes not"])
            .more_args(&["--set", &format!("one.value=\"{long_arg}\"")]),
        case("only unknown stage", GOOD, &["--only tow", "did you mean `two`"]).more_args(&["--only", "tow"]),
        case("recapture unknown stage", SOURCE, &["--recapture readin", "did you mean `reading`"])
            .more_args(&["--recapture", "readin"]),
        case("recapture a pure stage", SOURCE, &["--recapture sum", "write `--force sum`"])
            .more_args(&["--recapture", "sum"]),
        case("force a source", SOURCE, &["--force reading", "write `--recapture reading`"])
            .more_args(&["--force", "reading"]),
        case("force unknown stage", GOOD, &["--force som", "did you mean `sum`"]).more_args(&["--force", "som"]),
        case("partition without slurm", GOOD, &["--partition", "add `--executor slurm`"])
            .more_args(&["--partition", "debug"]),
        case("unknown flag", GOOD, &["--jbos", "--help"]).more_args(&["--jbos", "2"]),
        case("show unknown stage", GOOD, &["no stage `too`", "did you mean `two`"]).args(&["show", "p.toml", "too"]),
        case("export unknown stage", GOOD, &["no stage `sun`", "did you mean `sum`"])
            .args(&["export", "p.toml", "sun", "out"]),
        case("check unknown stage", GOOD, &["check one2", "did you mean"]).args(&["check", "p.toml", "one2"]),
        case("check a source", SOURCE, &["`reading` is a source", "pipeline fsck"])
            .args(&["check", "p.toml", "reading"]),
        case("kinds unknown", GOOD, &["unknown stage kind `nubmer`", "did you mean `number`"])
            .args(&["kinds", "nubmer"]),
        case("plan bad set", GOOD, &["the command line", "expected a number"]).args(&[
            "plan",
            "p.toml",
            "--set",
            "one.value=true",
        ]),
        // Files a `file` stage reads.
        case(
            "file missing",
            "[stage.input]\nkind = \"file\"\npath = \"absent.csv\"\n",
            &["p.toml:", "absent.csv", "cannot read its `path`"],
        ),
        case(
            "file path empty",
            "[stage.input]\nkind = \"file\"\npath = \"\"\n",
            &["p.toml:", "give the file or directory"],
        ),
        case(
            "file empty directory",
            "[stage.input]\nkind = \"file\"\npath = \"empty\"\n",
            &["p.toml:", "a directory with no files", "put the input files in it"],
        )
        .prepare(|ws| std::fs::create_dir(ws.path().join("empty")).unwrap()),
        case(
            "file fifo",
            "[stage.input]\nkind = \"file\"\npath = \"pipe\"\n",
            &["p.toml:", "not a regular file", "name a file"],
        )
        .prepare(|ws| fifo(&ws.path().join("pipe"))),
        case(
            "fifo in a directory",
            "[stage.input]\nkind = \"file\"\npath = \"data\"\n",
            &["p.toml:", "data/pipe", "not a regular file"],
        )
        .file("data/a.txt", "a")
        .prepare(|ws| fifo(&ws.path().join("data/pipe"))),
        // Recorded datasets (found when the pipeline is loaded).
        replay("dataset missing", |_| {}, &["p.toml:", "recorded", "dataset.json", "cannot read"]),
        replay(
            "zero frames",
            |ws| {
                with_dataset(ws);
                edit_manifest(ws, |m| m["frames"] = serde_json::json!([]));
            },
            &["p.toml:", "dataset.json", "names no frames"],
        ),
        replay(
            "frame link leaves the dataset",
            |ws| {
                with_dataset(ws);
                let frame = ws.path().join("recorded/frames/000002.png");
                let outside = ws.path().join("elsewhere.png");
                std::fs::rename(&frame, &outside).unwrap();
                std::os::unix::fs::symlink(&outside, &frame).unwrap();
            },
            &["p.toml:", "frames[2]", "outside the dataset directory", "copy the file"],
        ),
        replay(
            "frame path climbs out",
            |ws| {
                with_dataset(ws);
                edit_manifest(ws, |m| m["frames"][1]["file"] = serde_json::json!("../x.png"));
            },
            &["frames[1]", "leaves", "without `..`"],
        ),
        replay(
            "frame path absolute",
            |ws| {
                with_dataset(ws);
                edit_manifest(ws, |m| m["frames"][1]["file"] = serde_json::json!("/etc/hostname"));
            },
            &["frames[1]", "/etc/hostname", "leaves"],
        ),
        replay(
            "frame missing",
            |ws| {
                with_dataset(ws);
                std::fs::remove_file(ws.path().join("recorded/frames/000003.png")).unwrap();
            },
            &["frames[3] (frames/000003.png)", "cannot read"],
        ),
        replay(
            "frame is a directory",
            |ws| {
                with_dataset(ws);
                let f = ws.path().join("recorded/frames/000003.png");
                std::fs::remove_file(&f).unwrap();
                std::fs::create_dir(&f).unwrap();
            },
            &["frames[3]", "not a regular file"],
        ),
        replay(
            "manifest bad json",
            |ws| {
                with_dataset(ws);
                std::fs::write(ws.path().join("recorded/dataset.json"), "{ \"format\": ").unwrap();
            },
            &["dataset.json", "line 1"],
        ),
        replay(
            "manifest other format",
            |ws| {
                with_dataset(ws);
                edit_manifest(ws, |m| m["format"] = serde_json::json!("other"));
            },
            &["dataset.json", "format `other`", "bispectral-capture"],
        ),
        replay(
            "manifest newer version",
            |ws| {
                with_dataset(ws);
                edit_manifest(ws, |m| m["version"] = serde_json::json!(99));
            },
            &["dataset.json", "version 99"],
        ),
        replay(
            "truth file missing",
            |ws| {
                with_dataset(ws);
                std::fs::remove_file(ws.path().join("recorded/truth/rates.npy")).unwrap();
            },
            &["truth", "cannot read truth/rates.npy"],
        ),
        case(
            "replay without dataset",
            "[stage.dense]\nkind = \"capture\"\ndevice = \"replay\"\n",
            &["p.toml:", "replay needs `dataset = \"DIR\"`"],
        )
        .product(),
        // A replay plays what was recorded: a virtual-device setting is an error naming it,
        // never silently ignored; so is a dataset given to the virtual device.
        case(
            "replay with a material",
            "[stage.dense]\nkind = \"capture\"\ndevice = \"replay\"\ndataset = \"recorded\"\nmaterial = \"dull_red\"\n",
            &["p.toml:", "material", "applies to the virtual device only", "remove it"],
        )
        .product(),
        case(
            "replay with a frame size",
            "[stage.dense]\nkind = \"capture\"\ndevice = \"replay\"\ndataset = \"recorded\"\nwidth = 64\n",
            &["p.toml:", "width", "applies to the virtual device only"],
        )
        .product(),
        // A PCA target that the chosen rule does not use is an error, not ignored.
        case(
            "a residual target without the energy rule",
            "[stage.basis]\nkind = \"pca\"\ninputs = { samples = \"nowhere\" }\nresidual_target = 0.01\n",
            &["p.toml:", "residual_target", "applies only with components = \"energy\""],
        )
        .product(),
        case(
            "a dataset for the virtual device",
            "[stage.dense]\nkind = \"capture\"\ndataset = \"recorded\"\n",
            &["p.toml:", "dataset", "only with `device = \"replay\"`"],
        )
        .product(),
        case(
            "unknown material",
            &SMALL_CAPTURE.replace("fluorescent_pink", "fluorescent_purple"),
            &["p.toml:", "unknown material; choose one of"],
        )
        .product(),
        case(
            "bad pair",
            &SMALL_CAPTURE.replace("[520.0, 600.0]", "[600.0, 520.0]"),
            &["p.toml:", "not a measurable pair", "λ_o ≥ λ_i"],
        )
        .product(),
        case(
            "an angle twice",
            &SMALL_CAPTURE.replace("[30.0, 100.0]", "[30.0, 100.0, 30.0]"),
            &["p.toml:", "angles_deg", "names 30° twice", "remove the repeat"],
        )
        .product(),
        case(
            "a pair twice",
            &SMALL_CAPTURE.replace("[520.0, 600.0]]", "[520.0, 600.0], [440.0, 580.0]]"),
            &["p.toml:", "names [440, 580] twice", "remove the repeat"],
        )
        .product(),
        case(
            "led not on the wheel",
            &SMALL_CAPTURE.replace("width = 32", "leds_nm = [375.0]\nwidth = 32"),
            &["p.toml:", "no LED at 375 nm", "the wheel has"],
        )
        .product(),
        case(
            "exposure out of range",
            &SMALL_CAPTURE.replace("width = 32", "exposure = [0.0]\nwidth = 32"),
            &["p.toml:", "between 0.0001 and 60 seconds"],
        )
        .product(),
        case(
            "image too large",
            &SMALL_CAPTURE.replace("width = 32", "width = 100000"),
            &["p.toml:", "between 8 and 4096 pixels"],
        )
        .product(),
        case(
            "device unknown",
            &SMALL_CAPTURE.replace("material", "device = \"camera\"\nmaterial"),
            &["p.toml:", "unknown variant `camera`"],
        )
        .product(),
        // Found while replaying (exit 1): inside the frames.
        replay(
            "pixel above the ADC range",
            |ws| {
                with_dataset(ws);
                let manifest: serde_json::Value =
                    serde_json::from_slice(&std::fs::read(ws.path().join("recorded/dataset.json")).unwrap()).unwrap();
                let (w, h) = (
                    manifest["setup"]["width"].as_u64().unwrap() as usize,
                    manifest["setup"]["height"].as_u64().unwrap() as usize,
                );
                let mut pixels = vec![100u16; w * h];
                pixels[w + 2] = 65535;
                std::fs::write(
                    ws.path().join("recorded/frames/000001.png"),
                    fluoro_stages::schema::dataset::encode_frame(w, h, &pixels),
                )
                .unwrap();
            },
            &["frames[1]", "pixel (2, 1) is 65535", "sensor.bits"],
        )
        .code(1),
        replay(
            "frame of the wrong size",
            |ws| {
                with_dataset(ws);
                std::fs::write(
                    ws.path().join("recorded/frames/000001.png"),
                    fluoro_stages::schema::dataset::encode_frame(10, 10, &[0u16; 100]),
                )
                .unwrap();
            },
            &["frames[1]", "10×10 pixels; the setup says"],
        )
        .code(1),
        replay(
            "frame not a png",
            |ws| {
                with_dataset(ws);
                std::fs::write(ws.path().join("recorded/frames/000001.png"), b"not a png").unwrap();
            },
            &["frames[1]", "not a readable PNG"],
        )
        .code(1),
        replay(
            "duplicate frame",
            |ws| {
                with_dataset(ws);
                edit_manifest(ws, |m| {
                    let c = m["frames"][0].clone();
                    m["frames"].as_array_mut().unwrap().push(c);
                });
            },
            &["duplicates frames[0]"],
        )
        .code(1),
        replay(
            "no dark frames",
            |ws| {
                with_dataset(ws);
                edit_manifest(ws, |m| m["frames"].as_array_mut().unwrap().retain(|f| f["kind"] != "dark"));
            },
            &["no dark frame", "add one"],
        )
        .code(1),
    ]
}

/// The store's records and objects (caches of file hashes left out for run-time failures).
fn store_state(ws: &Workspace, with_caches: bool) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    let mut state = tree_snapshot(&ws.store());
    if !with_caches {
        let locks = ws.store().join("locks");
        state.retain(|p, _| {
            !p.ends_with("filecache.json")
                && !p.ends_with("verified.json")
                && !p.ends_with("store.lock")
                && !p.starts_with(&locks)
        });
    }
    state
}

#[test]
fn every_bad_input_is_refused_with_a_message_and_changes_nothing() {
    let cases = corpus();
    assert!(cases.len() >= 60, "the corpus has {} cases", cases.len());
    let mut failures = vec![];
    for case in &cases {
        let ws = Workspace::new();
        for (path, text) in &case.files {
            ws.write(path, text);
        }
        if let Some(prepare) = case.prepare {
            prepare(&ws);
        }
        let args: Vec<&str> = case.args.iter().map(String::as_str).collect();
        if case.code == 1 {
            let planned = pipeline(&ws, &["plan", args[1]]);
            assert!(planned.status.success(), "{}: plan: {}", case.name, stderr(&planned));
        }
        let before = store_state(&ws, case.code == 2);
        let out = match case.binary {
            Binary::Testkit => ws.run(&args),
            Binary::Product => pipeline(&ws, &args),
        };
        let text = format!("{}{}", stderr(&out), String::from_utf8_lossy(&out.stdout));
        let mut problems = vec![];
        if out.status.code() != Some(case.code) {
            problems.push(format!("exit {:?}, expected {}", out.status.code(), case.code));
        }
        if text.contains("panicked") {
            problems.push("panicked".into());
        }
        for needle in &case.says {
            if !text.contains(needle) {
                problems.push(format!("does not say `{needle}`"));
            }
        }
        if text.len() > 20_000 {
            problems.push(format!("{} bytes of output: a message must not echo its input whole", text.len()));
        }
        let after = store_state(&ws, case.code == 2);
        if before != after {
            let changed: Vec<_> = after.keys().filter(|k| before.get(*k) != after.get(*k)).collect();
            problems.push(format!("the store changed: {changed:?}"));
        }
        if !problems.is_empty() {
            let shown: String = text.chars().take(1500).collect();
            failures.push(format!("{}: {}\n{shown}", case.name, problems.join("; ")));
        }
    }
    assert!(failures.is_empty(), "{} of {} cases failed:\n\n{}", failures.len(), cases.len(), failures.join("\n\n"));
}
