//! The built-in `file` source kind: how user inputs (measured spectra, environment maps, recorded
//! datasets) enter a pipeline. Its key is the content it reads, found through the store's file
//! cache so that unchanged large inputs are not rehashed.

use pipeline_cache::{FileCache, FileStamp};
use serde::{Deserialize, Serialize};
use stage_api::{Artifact, Context, Inputs, Outputs, ParamError, Params, Port, StageError, StageKind};
use std::path::{Path, PathBuf};

pub const KIND: &str = "file";

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FileParams {
    /// A file or a directory, relative to the pipeline file's directory.
    pub path: String,
}

impl Params for FileParams {
    fn validate(&self) -> Result<(), ParamError> {
        if self.path.trim().is_empty() {
            return Err(ParamError::new(
                "path",
                "give the file or directory to read, e.g. `path = \"data/sample.BFC\"`",
            ));
        }
        Ok(())
    }
}

pub struct FileSource;

impl StageKind for FileSource {
    const KIND: &'static str = KIND;
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str = "Reads a file or a directory into the pipeline; its key is the content read.";
    type Params = FileParams;

    fn inputs() -> Vec<Port> {
        vec![]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new("file", "file", "the file's bytes, or every file of the directory by relative path")]
    }
    fn run(params: &FileParams, _inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        let root = resolve(ctx.pipeline_dir(), &params.path);
        let mut artifact = Artifact::new("file");
        for (relative, path, _) in list_files(&root).map_err(StageError::Failed)? {
            let bytes =
                std::fs::read(&path).map_err(|e| StageError::Failed(format!("cannot read {}: {e}", path.display())))?;
            artifact = artifact.with_file(&relative, bytes);
        }
        Ok(Outputs::default().with("file", artifact))
    }
}

pub fn resolve(pipeline_dir: &Path, path: &str) -> PathBuf {
    let path = Path::new(path);
    if path.is_absolute() {
        path.to_path_buf()
    } else {
        pipeline_dir.join(path)
    }
}

/// (name in the artifact, path on disk, metadata), sorted by name. A file is named by its file name.
fn list_files(root: &Path) -> Result<Vec<(String, PathBuf, std::fs::Metadata)>, String> {
    let cannot = |path: &Path, e: std::io::Error| format!("cannot read {}: {e}", path.display());
    let metadata = std::fs::metadata(root).map_err(|e| cannot(root, e))?;
    if metadata.is_file() {
        let name = root.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        return Ok(vec![(name, root.to_path_buf(), metadata)]);
    }
    let mut files = vec![];
    let mut dirs = vec![root.to_path_buf()];
    while let Some(dir) = dirs.pop() {
        for entry in std::fs::read_dir(&dir).map_err(|e| cannot(&dir, e))? {
            let entry = entry.map_err(|e| cannot(&dir, e))?;
            let path = entry.path();
            let metadata = std::fs::metadata(&path).map_err(|e| cannot(&path, e))?;
            if metadata.is_dir() {
                dirs.push(path);
            } else {
                let relative = path.strip_prefix(root).expect("listed under root").to_string_lossy().to_string();
                files.push((relative, path, metadata));
            }
        }
    }
    files.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(files)
}

/// A file hash computed because the cache did not know it: (path, stamp, hash).
pub type LearnedHash = (PathBuf, FileStamp, String);

/// The content hash of what a `file` stage would read, using (size, mtime, inode) stamps to skip
/// rehashing unchanged files. `pipeline_dir` should be absolute, so cache entries are too.
pub fn fingerprint(pipeline_dir: &Path, path: &str, cache: &FileCache) -> Result<(String, Vec<LearnedHash>), String> {
    let root = resolve(pipeline_dir, path);
    let mut combined = blake3::Hasher::new();
    let mut learned = vec![];
    for (relative, path, metadata) in list_files(&root)? {
        let stamp = FileStamp::of(&metadata);
        let hash = match cache.lookup(&path, stamp) {
            Some(hash) => hash.to_string(),
            None => {
                let bytes = std::fs::read(&path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
                let hash = pipeline_cache::hash_bytes(&bytes);
                learned.push((path.clone(), stamp, hash.clone()));
                hash
            }
        };
        combined.update(relative.as_bytes());
        combined.update(&[0]);
        combined.update(hash.as_bytes());
        combined.update(&[0]);
    }
    Ok((combined.finalize().to_hex().to_string(), learned))
}
