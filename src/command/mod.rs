//! The built-in `command` kind: a stage that runs a user's program (a Python script, a shell
//! command, another tool) on any artifacts, so a pipeline can grow without recompiling.
//!
//! The program runs in a fresh sandbox (see [`sandbox`]) holding its inputs as directories of
//! files (hard links to the store's objects, never copies), `params.json`, an empty directory per
//! output port and the declared `script` files at their relative paths (an undeclared file is not
//! there, so nothing it reads can be missing from the key). Its key holds the argv, the
//! parameters, the content of every declared file, the program's own content (or a declared
//! `version`) and the inputs' hashes; never a path or an mtime.

mod process;
mod sandbox;

use crate::config::is_plain_name;
use crate::file_source;
use serde::{Deserialize, Serialize};
use stage_api::{Artifact, ContentFile, Context, Inputs, Outputs, ParamError, Params, Port, StageError, StageKind};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const KIND: &str = "command";
/// The output every command stage has besides its declared ones: its stdout and stderr.
pub const LOG_PORT: &str = "log";
pub const LOG_FILE: &str = "log.txt";
pub const LOG_TYPE: &str = "log";
pub use process::tail as log_tail;
/// The artifact type of an output declared without one.
pub const FILES_TYPE: &str = "files";

/// One name or several (`script = "fit.py"` or `script = ["fit.py", "helpers.py"]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum OneOrMany {
    One(String),
    Many(Vec<String>),
}

impl Default for OneOrMany {
    fn default() -> Self {
        OneOrMany::Many(vec![])
    }
}

impl OneOrMany {
    pub fn items(&self) -> Vec<&str> {
        match self {
            OneOrMany::One(one) => vec![one.as_str()],
            OneOrMany::Many(many) => many.iter().map(String::as_str).collect(),
        }
    }
}

/// `outputs = ["fit"]` (each of type `files`) or `outputs = { fit = "brrdf" }` (typed: the
/// output must keep that type's contract and can feed any input that takes it).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum OutputDecl {
    Names(Vec<String>),
    Typed(BTreeMap<String, String>),
}

impl Default for OutputDecl {
    fn default() -> Self {
        OutputDecl::Names(vec![])
    }
}

impl OutputDecl {
    /// (port, artifact type) in declaration order (names) or name order (a table).
    pub fn ports(&self) -> Vec<(String, String)> {
        match self {
            OutputDecl::Names(names) => names.iter().map(|n| (n.clone(), FILES_TYPE.to_string())).collect(),
            OutputDecl::Typed(table) => table.iter().map(|(n, t)| (n.clone(), t.clone())).collect(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CommandParams {
    /// The program and its arguments, run without a shell.
    pub run: Vec<String>,
    /// A shell command line instead of `run` (run as `sh -c LINE`).
    pub shell: String,
    /// Files (or directories) relative to the pipeline file whose content enters the key; they
    /// are laid out in the sandbox at the same relative paths.
    pub script: OneOrMany,
    /// Any TOML, handed to the program as `params.json`.
    pub params: serde_json::Value,
    pub outputs: OutputDecl,
    /// Stands for the program's identity in the key instead of its content (an interpreter
    /// whose libraries matter more than its binary: `version = "python3.11 numpy 1.26"`).
    pub version: String,
    /// Extra environment variables (they enter the key; the rest of the environment is not
    /// passed on, except PATH, HOME and the locale).
    pub env: BTreeMap<String, String>,
    /// Seconds before the program is killed (0: no limit).
    pub timeout_seconds: f64,
}

impl Default for CommandParams {
    fn default() -> Self {
        CommandParams {
            run: vec![],
            shell: String::new(),
            script: OneOrMany::default(),
            params: serde_json::Value::Object(Default::default()),
            outputs: OutputDecl::default(),
            version: String::new(),
            env: BTreeMap::new(),
            timeout_seconds: 0.0,
        }
    }
}

impl Params for CommandParams {
    fn validate(&self) -> Result<(), ParamError> {
        match (self.run.is_empty(), self.shell.trim().is_empty()) {
            (true, true) => {
                return Err(ParamError::new(
                    "run",
                    "give the program to run, e.g. `run = [\"python3\", \"scripts/fit.py\"]` (or `shell = \"…\"` \
                     for a shell command line)",
                ))
            }
            (false, false) => {
                return Err(ParamError::new("shell", "give either `run` (argv, no shell) or `shell`, not both"))
            }
            _ => {}
        }
        if self.run.first().is_some_and(|p| p.trim().is_empty()) {
            return Err(ParamError::new("run", "the program name (the first element) is empty"));
        }
        let outputs = self.outputs.ports();
        if outputs.is_empty() {
            return Err(ParamError::new(
                "outputs",
                "declare at least one output directory, e.g. `outputs = [\"result\"]` or `outputs = { fit = \"brrdf\" }`",
            ));
        }
        for (name, artifact_type) in &outputs {
            if !is_plain_name(name) {
                return Err(ParamError::new(
                    "outputs",
                    format!("output name `{name}`: use letters, digits, `_` and `-` (it names a directory)"),
                ));
            }
            if name == LOG_PORT {
                return Err(ParamError::new(
                    "outputs",
                    "`log` is the program's stdout and stderr, always an output: name yours differently",
                ));
            }
            if !is_plain_name(artifact_type) {
                return Err(ParamError::new(
                    "outputs",
                    format!("output `{name}`: `{artifact_type}` is not a type name"),
                ));
            }
        }
        for name in self.env.keys() {
            let valid = !name.is_empty()
                && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                && !name.starts_with(|c: char| c.is_ascii_digit());
            if !valid || name.starts_with("PIPELINE_") {
                return Err(ParamError::new(
                    "env",
                    format!("`{name}` cannot be set: use letters, digits and `_`, not starting with PIPELINE_"),
                ));
            }
        }
        for script in self.script.items() {
            sandbox::check_relative(script).map_err(|message| ParamError::new("script", message))?;
        }
        if !self.params.is_object() {
            return Err(ParamError::new("params", "write a table, e.g. `params = { lobes = 2 }`"));
        }
        if !(self.timeout_seconds >= 0.0 && self.timeout_seconds.is_finite()) {
            return Err(ParamError::new("timeout_seconds", "give seconds ≥ 0 (0: no limit)"));
        }
        Ok(())
    }
}

impl CommandParams {
    /// The argv as run: `sh -c LINE` for a shell line.
    pub fn argv(&self) -> Vec<String> {
        if self.run.is_empty() {
            vec!["sh".into(), "-c".into(), self.shell.clone()]
        } else {
            self.run.clone()
        }
    }
}

pub struct Command;

impl StageKind for Command {
    const KIND: &'static str = KIND;
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str = "Runs a program on any inputs (named by `inputs = { PORT = \"STAGE\" }`) in a \
        sandbox: inputs as read-only directories, params.json, one empty directory per declared output; what it \
        leaves there becomes the outputs, metrics.json its metrics, stdout and stderr the `log` output.";
    const OPEN_INPUTS: bool = true;
    type Params = CommandParams;

    fn inputs() -> Vec<Port> {
        vec![]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(LOG_PORT, LOG_TYPE, "log.txt: the program's stdout and stderr")]
    }
    fn output_ports(params: &CommandParams) -> Vec<Port> {
        let mut ports: Vec<Port> = params
            .outputs
            .ports()
            .into_iter()
            .map(|(name, artifact_type)| Port::named(name, artifact_type, "an output the program writes"))
            .collect();
        ports.extend(Self::outputs());
        ports
    }
    fn content_files(params: &CommandParams, pipeline_dir: &Path) -> Result<Option<Vec<ContentFile>>, ParamError> {
        let mut files = vec![];
        for script in params.script.items() {
            for (name, path, metadata) in
                sandbox::list_declared(pipeline_dir, script).map_err(|message| ParamError::new("script", message))?
            {
                files.push(ContentFile { name: format!("script:{name}"), path, metadata: Some(metadata) });
            }
        }
        if params.version.is_empty() {
            let argv = params.argv();
            match resolve_program(&argv[0], params, pipeline_dir) {
                Program::Declared => {}
                Program::External(path) => {
                    let metadata = std::fs::metadata(&path)
                        .map_err(|e| ParamError::new("run", format!("cannot read {}: {e}", path.display())))?;
                    files.push(ContentFile { name: format!("program:{}", argv[0]), path, metadata: Some(metadata) });
                }
                Program::Missing(message) => return Err(ParamError::new("run", message)),
            }
        }
        Ok(Some(files))
    }
    fn run(params: &CommandParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        let argv = params.argv();
        let resolved = resolve_program(&argv[0], params, ctx.pipeline_dir());
        if let Program::Missing(message) = resolved {
            return Err(StageError::Failed(message));
        }
        // Absolute: the program runs inside it, and the variables name paths within it.
        let root = ctx
            .scratch_dir()
            .and_then(std::fs::canonicalize)
            .map_err(|e| StageError::Failed(format!("cannot make the sandbox: {e}")))?;
        let ports = params.outputs.ports();
        let layout = sandbox::Sandbox::prepare(&root, inputs, params, ctx.pipeline_dir(), &ports)?;
        let program = match resolved {
            Program::External(path) => path,
            // Absolute: a relative program path would be resolved against the parent's directory.
            _ => layout.root().join(argv[0].trim_start_matches("./")),
        };
        let status = process::run(&program, &argv[1..], &layout, params, ctx)?;
        layout.check_inputs_untouched()?;
        if !status.success() {
            return Err(StageError::Failed(format!(
                "`{}` {}; the end of its log:\n{}",
                argv.join(" "),
                process::describe(status),
                process::tail(&layout.log_path(), 20)
            )));
        }
        let mut outputs = Outputs::default();
        for (port, artifact) in layout.collect_outputs(&ports)? {
            outputs = outputs.with(&port, artifact);
        }
        for (name, value) in layout.metrics()? {
            outputs = outputs.metric(&name, value);
        }
        let log = Artifact::new(LOG_TYPE).with_data(LOG_FILE, layout.take_log()?);
        Ok(outputs.with(LOG_PORT, log))
    }
}

enum Program {
    /// A declared script, run from the sandbox by its relative path.
    Declared,
    External(PathBuf),
    Missing(String),
}

/// Where argv[0] is: a declared script (`./fit.sh`), a path relative to the pipeline file, or a
/// name on PATH.
fn resolve_program(name: &str, params: &CommandParams, pipeline_dir: &Path) -> Program {
    let trimmed = name.trim_start_matches("./");
    if params.script.items().iter().any(|s| s.trim_start_matches("./") == trimmed) {
        return Program::Declared;
    }
    if name.contains('/') {
        let path = file_source::resolve(pipeline_dir, name);
        return if path.is_file() {
            Program::External(std::fs::canonicalize(&path).unwrap_or(path))
        } else {
            Program::Missing(format!("the program {} does not exist", path.display()))
        };
    }
    let path_var = std::env::var_os("PATH").unwrap_or_default();
    for dir in std::env::split_paths(&path_var) {
        let candidate = dir.join(name);
        if is_executable(&candidate) {
            return Program::External(std::fs::canonicalize(&candidate).unwrap_or(candidate));
        }
    }
    Program::Missing(format!(
        "`{name}` is not on PATH: install it, give its path (`run = [\"/usr/bin/{name}\", …]`), or declare it as a `script`"
    ))
}

fn is_executable(path: &Path) -> bool {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(path).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}
