//! The small JSON records the store keeps beside its objects.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// A stored object: its blake3 hash (hex) and its size in bytes.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ObjectRef {
    pub hash: String,
    pub bytes: u64,
}

/// A tree groups the files of one artifact (one output port) under one hash, as git's trees do.
/// Its hash is the blake3 of its canonical JSON, so equal content gives an equal hash.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Tree {
    /// The artifact type the producing port declared (e.g. `frames`, `reradiation`).
    pub artifact_type: String,
    pub files: BTreeMap<String, ObjectRef>,
}

impl Tree {
    pub fn total_bytes(&self) -> u64 {
        self.files.values().map(|f| f.bytes).sum()
    }
}

/// A metric value; JSON has no NaN or infinity, so those are written as `null`.
pub type Metrics = BTreeMap<String, MetricValue>;

#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(transparent)]
pub struct MetricValue(#[serde(with = "finite_or_null")] pub f64);

mod finite_or_null {
    use serde::{Deserialize, Deserializer, Serializer};
    pub fn serialize<S: Serializer>(value: &f64, s: S) -> Result<S::Ok, S::Error> {
        if value.is_finite() {
            s.serialize_f64(*value)
        } else {
            s.serialize_none()
        }
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

/// Where and how a stage result was made.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub pipeline_file: String,
    pub pipeline_hash: String,
    pub tool_version: String,
    /// Seconds since the Unix epoch.
    pub start_unix: f64,
    pub end_unix: f64,
    pub wall_seconds: f64,
    /// Process CPU time consumed while the stage ran (exact when no other stage overlapped it).
    pub cpu_seconds: f64,
    pub host: String,
}

/// Maps a stage key to what running the stage produced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ActionRecord {
    pub key: String,
    pub stage: String,
    pub kind: String,
    pub kind_version: u32,
    pub params: serde_json::Value,
    /// Input content hashes in port order.
    pub inputs: Vec<(String, String)>,
    pub outputs: BTreeMap<String, ObjectRef>,
    /// Output port -> total bytes of the artifact's files.
    #[serde(default)]
    pub output_bytes: BTreeMap<String, u64>,
    /// Output port -> the files of its tree, so that checking a cached result needs no reads.
    #[serde(default)]
    pub output_files: BTreeMap<String, BTreeMap<String, ObjectRef>>,
    pub metrics: Metrics,
    /// What the stage warned of when it ran (see `stage_api::Outputs::warnings`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
    /// The kind's code fingerprint that entered the key (absent for hardware captures).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub code: Option<String>,
    /// The hash of the files read outside the store that entered the key.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub content: Option<String>,
    pub provenance: Provenance,
}

/// One capture of a source stage. Captures are appended, never replaced.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CaptureRecord {
    pub sequence: u64,
    pub action: ActionRecord,
}

/// The last run of one pipeline file: the roots of garbage collection and the baseline that
/// `plan` explains changes against.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub pipeline_file: String,
    pub stages: BTreeMap<String, RunStage>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunStage {
    pub key: String,
    pub kind: String,
    pub kind_version: u32,
    pub params: serde_json::Value,
    /// Input port -> content hash.
    pub inputs: BTreeMap<String, String>,
    pub outputs: BTreeMap<String, ObjectRef>,
    /// The kind's code fingerprint (absent for hardware captures and for records of older tools).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub code: Option<String>,
    /// The hash of the files read outside the store, for kinds that read any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub content: Option<String>,
}
