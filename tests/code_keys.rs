//! Code enters keys by build-time fingerprints (the `code-fingerprint` crate). Two kinds of test:
//!
//! - **Granularity, on the real sources.** A copy of `stages/` is edited the way a developer
//!   would, and the fingerprint of every stage kind's module recomputed: a shared module re-keys
//!   every kind that uses it, a renderer edit re-keys no capture, merge or calibration, a comment
//!   or reformat re-keys nothing, an embedded data table re-keys its users.
//! - **The net under the fingerprints.** `tests/golden/kind_outputs.json` records, for every stage
//!   of a small main job and of `pipelines/reradiation.toml`, its kind's VERSION, code fingerprint
//!   and output hashes. The test fails when an output changed while neither fingerprint nor
//!   VERSION did (something the output depends on is missing from the key), and when the file is
//!   stale (run `UPDATE_GOLDEN=1 cargo test --test code_keys` after a code change and commit it).

mod common;
use common::{active_job_args, copy_tree, events, main_job_args, stderr, Workspace};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Stage kind → the module that defines it (as `stages/src/lib.rs` registers them).
const KIND_MODULES: [(&str, &str); 11] = [
    ("calibrate", "processing::calibrate"),
    ("capture", "acquisition::capture"),
    ("choose_angles", "steering::choose_angles"),
    ("concat_samples", "processing::concat_samples"),
    ("hdr_merge", "processing::hdr_merge"),
    ("import_reradiation", "acquisition::import_reradiation"),
    ("pca", "steering::pca"),
    ("reconstruct", "steering::reconstruct"),
    ("render", "render"),
    ("resample", "processing::resample"),
    ("select_pairs", "steering::select_pairs"),
];

struct SourceCopy {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

impl SourceCopy {
    fn new() -> SourceCopy {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("stages");
        let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
        copy_tree(&repo.join("stages/src"), &root.join("src"));
        copy_tree(&repo.join("stages/data"), &root.join("data"));
        SourceCopy { _dir: dir, root }
    }

    fn kind_fingerprints(&self) -> BTreeMap<&'static str, String> {
        let graph =
            code_fingerprint::crate_graph(&self.root.join("src/lib.rs"), BTreeMap::new(), "test".into()).unwrap();
        KIND_MODULES.iter().map(|(kind, module)| (*kind, graph.fingerprint(module))).collect()
    }

    fn edit(&self, file: &str, from: &str, to: &str) {
        let path = self.root.join(file);
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.contains(from), "{file} no longer contains `{from}`: update this test");
        std::fs::write(&path, text.replacen(from, to, 1)).unwrap();
    }
}

fn rekeyed(before: &BTreeMap<&str, String>, after: &BTreeMap<&str, String>) -> Vec<String> {
    before.keys().filter(|k| before[*k] != after[*k]).map(|k| k.to_string()).collect()
}

#[test]
fn a_renderer_edit_rekeys_only_render() {
    let copy = SourceCopy::new();
    let before = copy.kind_fingerprints();
    copy.edit("src/render/integrator.rs", "fn ", "fn __renamed_for_the_test() {}\nfn ");
    assert_eq!(rekeyed(&before, &copy.kind_fingerprints()), ["render"]);
}

#[test]
fn a_shared_module_rekeys_every_kind_that_uses_it() {
    let copy = SourceCopy::new();
    let before = copy.kind_fingerprints();
    copy.edit("src/acquisition/materials.rs", "fn ", "fn __added_for_the_test() {}\nfn ");
    let changed = rekeyed(&before, &copy.kind_fingerprints());
    for kind in ["capture", "hdr_merge", "calibrate", "pca", "reconstruct", "resample", "render", "select_pairs"] {
        assert!(changed.contains(&kind.to_string()), "{kind} uses materials.rs but was not re-keyed: {changed:?}");
    }
    assert!(!changed.contains(&"import_reradiation".to_string()), "{changed:?}");
}

#[test]
fn comments_docs_and_formatting_rekey_nothing() {
    let copy = SourceCopy::new();
    let before = copy.kind_fingerprints();
    copy.edit("src/acquisition/materials.rs", "fn ", "// a new comment\n/// a new doc line\n  fn  ");
    copy.edit("src/acquisition/spectra.rs", "\n", "\n\n\n");
    assert!(rekeyed(&before, &copy.kind_fingerprints()).is_empty());
}

#[test]
fn an_embedded_data_table_rekeys_its_users() {
    let copy = SourceCopy::new();
    let before = copy.kind_fingerprints();
    copy.edit("data/cie/cie_d65_300_830_5nm.csv", "\n", "\n ");
    assert_eq!(rekeyed(&before, &copy.kind_fingerprints()), ["render"]);
    copy.edit("data/reradiation/TEXTYELL.BFC", "\n", "\n ");
    let changed = rekeyed(&before, &copy.kind_fingerprints());
    // `materials.rs` embeds the measured matrices; `import_reradiation` reads them through its
    // `file` input (their content is in that key), and only `bfc.rs`'s tests embed one.
    assert!(changed.contains(&"capture".to_string()), "{changed:?}");
    assert!(!changed.contains(&"import_reradiation".to_string()), "{changed:?}");
}

#[test]
fn every_kind_shows_its_fingerprint() {
    // Every registered domain kind is in KIND_MODULES, so the granularity tests see it.
    let listing = std::process::Command::new(env!("CARGO_BIN_EXE_pipeline")).arg("kinds").output().unwrap();
    let registered: Vec<String> = String::from_utf8_lossy(&listing.stdout)
        .lines()
        .filter_map(|l| l.split_whitespace().next().map(String::from))
        .filter(|k| k != "file" && k != "command")
        .collect();
    let listed: Vec<String> = KIND_MODULES.iter().map(|(k, _)| k.to_string()).collect();
    assert_eq!(registered, listed, "add every registered kind to KIND_MODULES");
    for (kind, _) in KIND_MODULES.iter().chain(&[("file", "file_source")]) {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_pipeline")).args(["kinds", kind]).output().unwrap();
        let text = String::from_utf8_lossy(&out.stdout);
        let line = text.lines().find(|l| l.starts_with("code fingerprint: ")).unwrap_or_else(|| panic!("{text}"));
        assert_eq!(line.split_whitespace().nth(2).unwrap().len(), 16, "{line}");
    }
}

type Golden = BTreeMap<String, serde_json::Value>;

fn run_stages(ws: &Workspace, args: &[String]) -> Golden {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_pipeline"))
        .args(args)
        .current_dir(ws.path())
        .env_remove("PIPELINE_STORE")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    events(&String::from_utf8_lossy(&out.stdout))
        .into_iter()
        .filter(|(_, e)| e["event"] == "stage")
        .map(|(stage, e)| {
            let entry = serde_json::json!({
                "kind": e["kind"], "version": e["kind_version"], "code": e["code"], "outputs": e["outputs"],
            });
            (stage, entry)
        })
        .collect()
}

#[test]
fn no_output_changes_without_its_code_or_version_changing() {
    let ws = Workspace::new();
    let mut now = run_stages(&ws, &main_job_args("store", &[]));
    let reradiation = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/reradiation.toml");
    let args: Vec<String> =
        ["run", reradiation.to_str().unwrap(), "--json", "--store", "store"].iter().map(|s| s.to_string()).collect();
    for (stage, entry) in run_stages(&ws, &args) {
        now.insert(format!("reradiation.{stage}"), entry);
    }
    for (stage, entry) in run_stages(&ws, &active_job_args("store")) {
        now.insert(format!("active.{stage}"), entry);
    }
    let golden_path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden/kind_outputs.json");
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        std::fs::write(&golden_path, serde_json::to_string_pretty(&now).unwrap() + "\n").unwrap();
    }
    let golden: Golden = serde_json::from_slice(&std::fs::read(&golden_path).unwrap()).unwrap();
    let mut holes = vec![];
    let mut stale = vec![];
    for (stage, entry) in &now {
        let Some(old) = golden.get(stage) else {
            stale.push(format!("{stage}: not in the golden file"));
            continue;
        };
        let same_code =
            old["kind"] == entry["kind"] && old["version"] == entry["version"] && old["code"] == entry["code"];
        if same_code && old["outputs"] != entry["outputs"] {
            holes.push(format!("{stage} ({}): outputs changed, code fingerprint and VERSION did not", entry["kind"]));
        } else if !same_code {
            stale.push(format!("{stage} ({}): code or VERSION changed", entry["kind"]));
        }
    }
    assert!(
        holes.is_empty(),
        "KEY HOLE: an output changed although its key did not; something it depends on is not in the \
         fingerprint (a file read at run time, an impl in a module nothing names):\n{}",
        holes.join("\n")
    );
    assert!(
        stale.is_empty() && golden.len() == now.len(),
        "tests/golden/kind_outputs.json is stale; rerun with UPDATE_GOLDEN=1 and commit it:\n{}",
        stale.join("\n")
    );
}

/// The engine's built-in kinds are keyed by their own modules, not by the whole engine: an edit
/// to the report re-keys neither `file` nor `command` (a `pub(crate)` once made `file_source` use
/// the crate root, and so every module of the engine).
#[test]
fn an_engine_edit_outside_the_built_in_kinds_rekeys_neither() {
    let dir = tempfile::tempdir().unwrap();
    copy_tree(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"), &dir.path().join("src"));
    let builtins = || {
        let graph =
            code_fingerprint::crate_graph(&dir.path().join("src/lib.rs"), BTreeMap::new(), "test".into()).unwrap();
        ["file_source", "command"].map(|m| graph.fingerprint(m))
    };
    let before = builtins();
    let report = dir.path().join("src/pipeline_report.rs");
    let text = std::fs::read_to_string(&report).unwrap();
    std::fs::write(&report, text.replacen("fn ", "fn __added_for_the_test() {}\nfn ", 1)).unwrap();
    assert_eq!(builtins(), before);
    let source = dir.path().join("src/file_source.rs");
    let text = std::fs::read_to_string(&source).unwrap();
    std::fs::write(&source, text.replacen("fn ", "fn __added_for_the_test() {}\nfn ", 1)).unwrap();
    assert_ne!(builtins()[0], before[0], "an edit to file_source.rs must re-key `file`");
}
