//! A command stage's sandbox: the directory its program sees, and reading back what it left.
//!
//! ```text
//! ROOT/params.json        the stage's `params`, as JSON
//! ROOT/inputs/PORT/…      each input artifact's files (hard links to store objects)
//! ROOT/outputs/PORT/      one empty directory per declared output
//! ROOT/metrics.json       written by the program, optional: { "name": number, … }
//! ROOT/tmp/               TMPDIR
//! ROOT/<script paths>     the declared `script` files, at their relative paths
//! ROOT/.log               stdout and stderr
//! ```

use super::CommandParams;
use stage_api::{Artifact, FileData, Inputs, StageError, WrittenFile};
use std::collections::BTreeMap;
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;
use std::time::SystemTime;

const RESERVED: [&str; 5] = ["params.json", "inputs", "outputs", "metrics.json", "tmp"];

fn failed(message: String) -> StageError {
    StageError::Failed(message)
}

/// A declared file's path must stay inside the pipeline's directory and not hide a sandbox entry.
pub fn check_relative(script: &str) -> Result<(), String> {
    let path = Path::new(script);
    let inside = !script.is_empty() && path.components().all(|c| matches!(c, Component::Normal(_) | Component::CurDir));
    if !inside {
        return Err(format!(
            "`{script}`: name files relative to the pipeline file, without `..` (they are laid out in the sandbox at \
             that path)"
        ));
    }
    let first = path.components().find_map(|c| match c {
        Component::Normal(name) => Some(name.to_string_lossy().to_string()),
        _ => None,
    });
    if let Some(first) = first.filter(|f| RESERVED.contains(&f.as_str()) || f == ".log") {
        return Err(format!("`{script}`: `{first}` is part of the sandbox; move the file to another directory"));
    }
    Ok(())
}

/// The regular files a declared path names: itself, or every file under a directory, by path
/// relative to the pipeline directory (listed as a `file` stage lists its path).
pub fn list_declared(pipeline_dir: &Path, script: &str) -> Result<Vec<(String, PathBuf, std::fs::Metadata)>, String> {
    let root = pipeline_dir.join(script);
    let base = script.trim_start_matches("./").trim_end_matches('/');
    let single_file = std::fs::metadata(&root).is_ok_and(|m| m.is_file());
    let files = crate::file_source::list_files(&root)?;
    Ok(files
        .into_iter()
        .map(|(relative, path, metadata)| {
            let name = if single_file { base.to_string() } else { format!("{base}/{relative}") };
            (name, path, metadata)
        })
        .collect())
}

/// Size and modification time of a linked input: a program that writes into it changes them.
type Stamp = (u64, Option<SystemTime>);

pub struct Sandbox {
    root: PathBuf,
    /// Inputs laid out as links: (name shown to the user, path in the sandbox, stamp before).
    linked: Vec<(String, PathBuf, Stamp)>,
}

fn stamp(path: &Path) -> Option<Stamp> {
    let m = std::fs::metadata(path).ok()?;
    Some((m.len(), m.modified().ok()))
}

fn io(what: &str, path: &Path) -> impl FnOnce(std::io::Error) -> StageError {
    let (what, path) = (what.to_string(), path.display().to_string());
    move |e| failed(format!("cannot {what} {path}: {e}"))
}

impl Sandbox {
    pub fn prepare(
        root: &Path,
        inputs: &Inputs,
        params: &CommandParams,
        pipeline_dir: &Path,
        outputs: &[(String, String)],
    ) -> Result<Sandbox, StageError> {
        let mut sandbox = Sandbox { root: root.to_path_buf(), linked: vec![] };
        for dir in ["inputs", "outputs", "tmp"] {
            std::fs::create_dir(root.join(dir)).map_err(io("create", &root.join(dir)))?;
        }
        let params_path = root.join("params.json");
        let params_text = serde_json::to_vec_pretty(&params.params).expect("JSON values serialize");
        std::fs::write(&params_path, params_text).map_err(io("write", &params_path))?;
        for (port, _) in outputs {
            let dir = sandbox.output_dir(port);
            std::fs::create_dir(&dir).map_err(io("create", &dir))?;
        }
        for (port, artifact) in &inputs.artifacts {
            sandbox.lay_out_input(port, artifact)?;
        }
        for script in params.script.items() {
            for (name, source, _) in list_declared(pipeline_dir, script).map_err(failed)? {
                let target = root.join(&name);
                if let Some(parent) = target.parent() {
                    std::fs::create_dir_all(parent).map_err(io("create", parent))?;
                }
                // Scripts are small; a copy keeps the original out of the program's reach.
                std::fs::copy(&source, &target).map_err(io("copy", &source))?;
            }
        }
        Ok(sandbox)
    }

    pub fn root(&self) -> &Path {
        &self.root
    }
    pub fn input_dir(&self, port: &str) -> PathBuf {
        self.root.join("inputs").join(port)
    }
    pub fn output_dir(&self, port: &str) -> PathBuf {
        self.root.join("outputs").join(port)
    }
    pub fn log_path(&self) -> PathBuf {
        self.root.join(".log")
    }
    pub fn metrics_path(&self) -> PathBuf {
        self.root.join("metrics.json")
    }

    /// Every file of the artifact at `inputs/PORT/NAME`: a hard link to its store object where
    /// the file system allows, else a symbolic link, else (bytes built in memory) a new file.
    fn lay_out_input(&mut self, port: &str, artifact: &Artifact) -> Result<(), StageError> {
        let dir = self.input_dir(port);
        for (name, data) in &artifact.files {
            let target = dir.join(name);
            if !Path::new(name).components().all(|c| matches!(c, Component::Normal(_))) {
                return Err(failed(format!("input `{port}` holds a file named `{name}`, which cannot be laid out")));
            }
            let parent = target.parent().expect("under the input directory");
            std::fs::create_dir_all(parent).map_err(io("create", parent))?;
            match data.path() {
                Some(source) => {
                    let linked =
                        std::fs::hard_link(source, &target).or_else(|_| std::os::unix::fs::symlink(source, &target));
                    linked.map_err(io("link", &target))?;
                    let before = stamp(source).unwrap_or((0, None));
                    self.linked.push((format!("{port}/{name}"), target, before));
                }
                None => std::fs::write(&target, data.as_bytes()).map_err(io("write", &target))?,
            }
        }
        Ok(())
    }

    /// Inputs are shared with the store: a program that wrote into one is a failure (and the
    /// store notices the changed object and computes it again when it is next used).
    pub fn check_inputs_untouched(&self) -> Result<(), StageError> {
        for (name, path, before) in &self.linked {
            if stamp(path).as_ref() != Some(before) {
                return Err(failed(format!(
                    "the program changed its input `{name}`: inputs are read-only (they are the store's objects); \
                     write results under $PIPELINE_OUTPUT_<PORT> instead"
                )));
            }
        }
        Ok(())
    }

    /// What the program left in each output directory, as artifacts of the declared types. A
    /// file or directory under `outputs/` that no output declares is an error (the contract: only
    /// declared outputs exist); symbolic links are refused (the store keeps content, not links).
    pub fn collect_outputs(&self, ports: &[(String, String)]) -> Result<Vec<(String, Artifact)>, StageError> {
        let outputs = self.root.join("outputs");
        for entry in std::fs::read_dir(&outputs).map_err(io("read", &outputs))? {
            let name = entry.map_err(io("read", &outputs))?.file_name().to_string_lossy().to_string();
            if !ports.iter().any(|(port, _)| *port == name) {
                let declared: Vec<&str> = ports.iter().map(|(p, _)| p.as_str()).collect();
                return Err(failed(format!(
                    "the program left `outputs/{name}`, which is not a declared output (declared: {}); add it to \
                     `outputs` or write it elsewhere",
                    declared.join(", ")
                )));
            }
        }
        let mut artifacts = vec![];
        for (port, artifact_type) in ports {
            let mut artifact = Artifact::new(artifact_type);
            for (name, path) in files_under(&self.output_dir(port), port)? {
                let written = WrittenFile::open(path.clone(), None).map_err(io("read", &path))?;
                artifact.files.insert(name, FileData::Written(Arc::new(written)));
            }
            artifacts.push((port.clone(), artifact));
        }
        Ok(artifacts)
    }

    /// `metrics.json`, if the program wrote one: an object of finite numbers.
    pub fn metrics(&self) -> Result<BTreeMap<String, f64>, StageError> {
        let path = self.metrics_path();
        let Ok(bytes) = std::fs::read(&path) else { return Ok(BTreeMap::new()) };
        let bad =
            |why: String| failed(format!("metrics.json: {why}; write an object of numbers, e.g. {{\"rmse\": 0.01}}"));
        let value: serde_json::Value = serde_json::from_slice(&bytes).map_err(|e| bad(e.to_string()))?;
        let object = value.as_object().ok_or_else(|| bad("not a JSON object".into()))?;
        let mut metrics = BTreeMap::new();
        for (name, value) in object {
            match value.as_f64().filter(|v| v.is_finite()) {
                Some(v) => metrics.insert(name.clone(), v),
                None => return Err(bad(format!("`{name}` is {value}, not a finite number"))),
            };
        }
        Ok(metrics)
    }

    /// The log as an output file (moved into the store, not read).
    pub fn take_log(&self) -> Result<FileData, StageError> {
        let path = self.log_path();
        let written = WrittenFile::open(path.clone(), None).map_err(io("read", &path))?;
        Ok(FileData::Written(Arc::new(written)))
    }
}

/// Regular files under `dir` by relative path (`/`-separated), sorted.
fn files_under(dir: &Path, port: &str) -> Result<Vec<(String, PathBuf)>, StageError> {
    let mut files = vec![];
    let mut pending = vec![dir.to_path_buf()];
    while let Some(current) = pending.pop() {
        for entry in std::fs::read_dir(&current).map_err(io("read", &current))? {
            let entry = entry.map_err(io("read", &current))?;
            let path = entry.path();
            let kind = entry.file_type().map_err(io("read", &path))?;
            let relative = path.strip_prefix(dir).expect("under dir").to_string_lossy().to_string();
            if kind.is_dir() {
                pending.push(path);
            } else if kind.is_file() {
                files.push((relative, path));
            } else {
                return Err(failed(format!(
                    "output `{port}`: `{relative}` is a symbolic link or special file; write the file's content instead"
                )));
            }
        }
    }
    files.sort();
    Ok(files)
}
