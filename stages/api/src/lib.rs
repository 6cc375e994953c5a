//! The stage API: what a stage kind sees and returns. It knows nothing of scheduling, keys or
//! storage; the engine adapts every kind through [`Registry`].
//!
//! A stage kind is one type implementing [`StageKind`]: typed parameters with defaults (serde),
//! declared input and output ports with artifact types, and a `run` from inputs to outputs and
//! metrics. Adding one is one file plus `registry.add::<MyKind>()`.

mod artifact;
mod code;
pub mod npy;
mod output;
mod registry;
mod schema;

pub use artifact::{Artifact, ArtifactError, FileData, MappedFile, WrittenFile};
pub use code::CodeFingerprints;
pub use npy::{ArrayView, Element};
pub use output::{temp_sink, unique_temp_path, NpyWriter, OutputSink};
pub use registry::{DynKind, ParsedParams, Registry};
pub use schema::ArtifactSchema;

use std::borrow::Cow;
use std::collections::BTreeMap;

/// Typed parameters of a stage kind. `Default` gives the documented defaults; the engine rejects
/// unknown parameters before deserializing, so implementors only add range checks.
pub trait Params: serde::Serialize + serde::de::DeserializeOwned + Default + Send + Sync + 'static {
    /// Checks values that types cannot express (ranges, consistency between parameters).
    fn validate(&self) -> Result<(), ParamError> {
        Ok(())
    }
}

/// A parameter value the stage kind cannot accept.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("parameter `{param}`: {message}")]
pub struct ParamError {
    pub param: String,
    pub message: String,
}

impl ParamError {
    pub fn new(param: &str, message: impl Into<String>) -> ParamError {
        ParamError { param: param.to_string(), message: message.into() }
    }
}

/// An input or output of a stage kind. `artifact_type` is checked when a pipeline is loaded:
/// an input only accepts an upstream output of the same type (or any type, for `"any"`).
/// Names are usually fixed by the kind; a kind whose ports depend on its parameters (`command`)
/// builds them at load time ([`Port::named`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Port {
    pub name: Cow<'static, str>,
    pub artifact_type: Cow<'static, str>,
    /// An optional input may be left unconnected.
    pub optional: bool,
    pub doc: &'static str,
}

impl Port {
    pub const fn new(name: &'static str, artifact_type: &'static str, doc: &'static str) -> Port {
        Port { name: Cow::Borrowed(name), artifact_type: Cow::Borrowed(artifact_type), optional: false, doc }
    }
    /// A port whose name and type are only known from a stage's parameters.
    pub fn named(name: String, artifact_type: String, doc: &'static str) -> Port {
        Port { name: Cow::Owned(name), artifact_type: Cow::Owned(artifact_type), optional: false, doc }
    }
    pub fn optional(self) -> Port {
        Port { optional: true, ..self }
    }
}

/// The artifact type an input port declares to take whatever it is connected to.
pub const ANY_ARTIFACT: &str = "any";

/// How a stage relates to the world.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Role {
    /// Output is a pure function of kind, code, version, parameters and inputs.
    Pure,
    /// Reads the world (a camera, a turntable, a dataset): the output is recorded once and reused
    /// until the parameters change or a recapture is asked for. `device` identifies the hardware
    /// (it enters the key, so two devices never share captures).
    Source {
        device: String,
        /// A simulation or a replay is code: its code fingerprint joins the device identity, so
        /// a change of the simulator captures anew. A hardware capture is a pinned fact: driver
        /// code never re-keys it.
        simulated: bool,
    },
}

/// A file outside the store whose content a stage's output depends on (a dataset's frames, a
/// user's input file): the engine hashes it into the key, through the store's stat cache.
#[derive(Debug, Clone)]
pub struct ContentFile {
    /// The name it is known by (relative to what the stage reads), part of the key.
    pub name: String,
    pub path: std::path::PathBuf,
    /// Its metadata when the listing already read it (saves the key computation a stat).
    pub metadata: Option<std::fs::Metadata>,
}

/// Cluster resources a stage asks for, when run as a batch job. The memory asked for is
/// `memory_mb + memory_per_input_mb × (MB of input)` (with a margin, see the Slurm executor), so a
/// stage asks for what its inputs need; CPUs, memory and time are clamped to what the partition
/// offers unless the stage's `slurm = { … }` asks explicitly.
#[derive(Debug, Clone, PartialEq)]
pub struct JobResources {
    pub cpus: u32,
    /// The fixed part: the process, and memory that does not grow with the inputs.
    pub memory_mb: u64,
    /// Peak memory per byte of input, measured (README "Running on a Slurm cluster").
    pub memory_per_input_mb: f64,
    pub time_limit_minutes: u64,
}

impl Default for JobResources {
    fn default() -> Self {
        JobResources { cpus: 1, memory_mb: 256, memory_per_input_mb: 4.0, time_limit_minutes: 60 }
    }
}

/// The connected inputs of one run, by port name.
#[derive(Debug, Default)]
pub struct Inputs {
    pub artifacts: BTreeMap<String, Artifact>,
}

impl Inputs {
    pub fn get(&self, port: &str) -> Result<&Artifact, StageError> {
        self.artifacts
            .get(port)
            .ok_or_else(|| StageError::Input { port: port.to_string(), message: "not connected".into() })
    }
    pub fn optional(&self, port: &str) -> Option<&Artifact> {
        self.artifacts.get(port)
    }
}

/// What a run returns: one artifact per output port, numeric metrics, and warnings.
#[derive(Debug, Default)]
pub struct Outputs {
    pub artifacts: BTreeMap<String, Artifact>,
    pub metrics: BTreeMap<String, f64>,
    /// What the user should know that is not an error (a figure that could not be computed,
    /// part of an input that could not be used): kept with the result and shown on every run,
    /// cached or not, so that nothing is left out in silence.
    pub warnings: Vec<String>,
}

impl Outputs {
    pub fn with(mut self, port: &str, artifact: Artifact) -> Outputs {
        self.artifacts.insert(port.to_string(), artifact);
        self
    }
    pub fn metric(mut self, name: &str, value: f64) -> Outputs {
        self.metrics.insert(name.to_string(), value);
        self
    }
    pub fn warning(mut self, text: impl Into<String>) -> Outputs {
        self.warnings.push(text.into());
        self
    }
}

#[derive(Debug, thiserror::Error)]
pub enum StageError {
    #[error("input `{port}`: {message}")]
    Input { port: String, message: String },
    #[error("{0}")]
    Failed(String),
    #[error("device `{device}` failed: {message}")]
    Device { device: String, message: String },
    #[error("cancelled")]
    Cancelled,
}

impl From<ArtifactError> for StageError {
    fn from(e: ArtifactError) -> Self {
        StageError::Failed(e.to_string())
    }
}

/// What the engine offers a running stage.
pub trait Context: Send + Sync {
    /// Reports progress of long work (frames captured, samples rendered).
    fn progress(&self, done: u64, total: u64);
    /// True once the user asked to stop; long stages should return `StageError::Cancelled`.
    fn cancelled(&self) -> bool;
    /// Where the stage's pipeline file lives, for resolving relative paths in parameters.
    fn pipeline_dir(&self) -> &std::path::Path;
    /// A new file for streaming one output into (see [`NpyWriter`]). The engine's lives in the
    /// store and is hashed while written; the default is a temporary file.
    fn create_output(&self) -> std::io::Result<Box<dyn OutputSink>> {
        temp_sink(&std::env::temp_dir())
    }
    /// A new empty directory for a stage's working files (a program's sandbox), on the file
    /// system of [`Context::create_output`]'s files so that a file left there can be stored by
    /// rename. The engine removes it once the run's outputs are stored; the default (unit
    /// tests) is a directory under the system's temporary directory, removed by the caller.
    fn scratch_dir(&self) -> std::io::Result<std::path::PathBuf> {
        let dir = unique_temp_path(&std::env::temp_dir());
        std::fs::create_dir(&dir)?;
        Ok(dir)
    }
}

/// A stage kind: the unit a pipeline file names with `kind = "..."`.
pub trait StageKind: Send + Sync + 'static {
    const KIND: &'static str;
    /// Bump when the output *format* changes on purpose. Code changes need no bump: the build
    /// computes a fingerprint of the kind's code and of everything it uses, which enters the key.
    const VERSION: u32;
    const DESCRIPTION: &'static str;
    type Params: Params;

    fn inputs() -> Vec<Port>;
    fn outputs() -> Vec<Port>;
    /// What a run with these inputs would do, in a sentence for `pipeline plan` (e.g. a capture
    /// naming the angles a planning stage chose and why); None: nothing beyond the reasons.
    fn preview(_params: &Self::Params, _inputs: &Inputs) -> Option<String> {
        None
    }
    /// The input ports of a stage with these parameters (the kind's fixed ports unless it says
    /// otherwise).
    fn input_ports(_params: &Self::Params) -> Vec<Port> {
        Self::inputs()
    }
    /// The output ports of a stage with these parameters.
    fn output_ports(_params: &Self::Params) -> Vec<Port> {
        Self::outputs()
    }
    /// True for a kind that takes whatever inputs a stage names, of any type, under the port
    /// names the pipeline gives them (`inputs = { brrdf = "resample" }`): then `input_ports` is
    /// not consulted and every named input is required.
    const OPEN_INPUTS: bool = false;

    fn role(_params: &Self::Params) -> Role {
        Role::Pure
    }
    /// Named resources held exclusively while running (e.g. `turntable`).
    fn exclusive_resources(_params: &Self::Params) -> Vec<String> {
        vec![]
    }
    fn job_resources(_params: &Self::Params) -> JobResources {
        JobResources::default()
    }
    /// Files outside the store the output depends on, listed when the pipeline is loaded (a
    /// problem is a configuration error at that parameter); `None` when it reads none. Their
    /// content enters the key.
    fn content_files(
        _params: &Self::Params,
        _pipeline_dir: &std::path::Path,
    ) -> Result<Option<Vec<ContentFile>>, ParamError> {
        Ok(None)
    }

    fn run(params: &Self::Params, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError>;
}

/// A context for unit tests of stage kinds: progress is dropped, nothing is cancelled, and the
/// pipeline directory is the working directory.
pub struct TestContext;

impl Context for TestContext {
    fn progress(&self, _done: u64, _total: u64) {}
    fn cancelled(&self) -> bool {
        false
    }
    fn pipeline_dir(&self) -> &std::path::Path {
        std::path::Path::new(".")
    }
}
