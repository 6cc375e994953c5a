//! An artifact is what flows along one edge: a typed set of named files (`.npy` arrays, `.json`
//! records, images). Named files keep every payload in an open format; the store hashes them.

use crate::npy::{self, Element};
use std::collections::BTreeMap;

#[derive(Debug, Clone, PartialEq, Default)]
pub struct Artifact {
    pub artifact_type: String,
    pub files: BTreeMap<String, Vec<u8>>,
}

#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("artifact of type `{artifact_type}` has no file `{name}`")]
    MissingFile { artifact_type: String, name: String },
    #[error("file `{name}`: {message}")]
    BadFile { name: String, message: String },
}

impl Artifact {
    pub fn new(artifact_type: &str) -> Artifact {
        Artifact { artifact_type: artifact_type.to_string(), files: BTreeMap::new() }
    }

    pub fn with_file(mut self, name: &str, bytes: Vec<u8>) -> Artifact {
        self.files.insert(name.to_string(), bytes);
        self
    }

    pub fn with_json<T: serde::Serialize>(self, name: &str, value: &T) -> Artifact {
        let bytes = serde_json::to_vec_pretty(value).expect("artifact JSON serializes");
        self.with_file(name, bytes)
    }

    pub fn with_npy<T: Element>(self, name: &str, array: &npy::Array<T>) -> Artifact {
        self.with_file(name, npy::encode(array))
    }

    /// An array from its shape and a borrowed slice (nothing is copied to encode it).
    pub fn with_npy_slice<T: Element>(self, name: &str, shape: &[usize], data: &[T]) -> Artifact {
        self.with_file(name, npy::encode_slice(shape, data))
    }

    pub fn file(&self, name: &str) -> Result<&[u8], ArtifactError> {
        self.files.get(name).map(Vec::as_slice).ok_or_else(|| ArtifactError::MissingFile {
            artifact_type: self.artifact_type.clone(),
            name: name.to_string(),
        })
    }

    pub fn json<T: serde::de::DeserializeOwned>(&self, name: &str) -> Result<T, ArtifactError> {
        serde_json::from_slice(self.file(name)?)
            .map_err(|e| ArtifactError::BadFile { name: name.to_string(), message: e.to_string() })
    }

    pub fn npy<T: Element>(&self, name: &str) -> Result<npy::Array<T>, ArtifactError> {
        npy::decode(self.file(name)?)
            .map_err(|e| ArtifactError::BadFile { name: name.to_string(), message: e.to_string() })
    }
}
