//! What an artifact type promises whoever reads it. Built-in kinds keep their own contracts in
//! code; an artifact made by a user's program (a `command` stage declaring `outputs = { fit =
//! "brrdf" }`) is checked against the type's schema before it is stored, so a consumer never
//! meets a `brrdf` without `brrdf.npy`.

use crate::Artifact;

#[derive(Debug, Clone, Copy)]
pub struct ArtifactSchema {
    pub artifact_type: &'static str,
    /// Files every artifact of the type holds (others may be present and are kept).
    pub required_files: &'static [&'static str],
    /// Checks the content beyond presence (records parse, arrays have the element type and
    /// shape consumers read); the message says what is wrong with which file.
    pub check: fn(&Artifact) -> Result<(), String>,
    /// One sentence for `pipeline kinds` and error messages.
    pub doc: &'static str,
}

impl ArtifactSchema {
    /// Whether `artifact` keeps the type's promise; the error names the file and what to change.
    pub fn validate(&self, artifact: &Artifact) -> Result<(), String> {
        let missing: Vec<&str> =
            self.required_files.iter().copied().filter(|name| !artifact.files.contains_key(*name)).collect();
        if !missing.is_empty() {
            return Err(format!(
                "an artifact of type `{}` must hold {}; missing: {} ({})",
                self.artifact_type,
                self.required_files.join(", "),
                missing.join(", "),
                self.doc
            ));
        }
        (self.check)(artifact).map_err(|message| format!("not a valid `{}`: {message}", self.artifact_type))
    }
}
