//! The built-in `file` source kind: how user inputs (measured spectra, environment maps, recorded
//! datasets) enter a pipeline. Its key is the content it reads (`content_files`, hashed through
//! the store's stat cache so that unchanged large inputs are not rehashed).

use pipeline_cache::FileCache;
use serde::{Deserialize, Serialize};
use stage_api::{Artifact, ContentFile, Context, Inputs, Outputs, ParamError, Params, Port, StageError, StageKind};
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
    fn content_files(params: &FileParams, pipeline_dir: &Path) -> Result<Option<Vec<ContentFile>>, ParamError> {
        let root = resolve(pipeline_dir, &params.path);
        let files = list_files(&root).map_err(|message| ParamError::new("path", message))?;
        if files.is_empty() {
            return Err(ParamError::new(
                "path",
                format!("{} is a directory with no files: put the input files in it, or name a file", root.display()),
            ));
        }
        Ok(Some(
            files
                .into_iter()
                .map(|(name, path, metadata)| ContentFile { name, path, metadata: Some(metadata) })
                .collect(),
        ))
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

/// (name in the artifact, path on disk, its metadata), sorted by name. A file is named by its file
/// name. Only regular files are read: a FIFO would block the run and a device has no content to key.
pub(crate) fn list_files(root: &Path) -> Result<Vec<(String, PathBuf, std::fs::Metadata)>, String> {
    let cannot = |path: &Path, e: std::io::Error| format!("cannot read {}: {e}", path.display());
    let metadata = std::fs::metadata(root).map_err(|e| cannot(root, e))?;
    let not_regular = |path: &Path| {
        format!(
            "{} is not a regular file (a FIFO, socket or device): name a file or a directory of files",
            path.display()
        )
    };
    if !metadata.is_dir() {
        if !metadata.is_file() {
            return Err(not_regular(root));
        }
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
            } else if metadata.is_file() {
                let relative = path.strip_prefix(root).expect("listed under root").to_string_lossy().to_string();
                files.push((relative, path, metadata));
            } else {
                return Err(not_regular(&path));
            }
        }
    }
    files.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(files)
}

/// The content hash of files a stage reads: every (name, blake3) in order, the hashes found
/// through the store's stat cache so unchanged files are not reread.
pub fn content_hash(files: &[ContentFile], cache: &FileCache) -> Result<String, String> {
    let mut combined = blake3::Hasher::new();
    for file in files {
        let cannot = |e: std::io::Error| format!("cannot read {}: {e}", file.path.display());
        // The listing's own stat, taken when the pipeline was loaded, a few ms ago.
        let metadata = match &file.metadata {
            Some(m) => m.clone(),
            None => std::fs::metadata(&file.path).map_err(cannot)?,
        };
        let hash = cache.hash(&file.path, &metadata).map_err(cannot)?;
        combined.update(file.name.as_bytes());
        combined.update(&[0]);
        combined.update(hash.as_bytes());
        combined.update(&[0]);
    }
    Ok(combined.finalize().to_hex().to_string())
}
