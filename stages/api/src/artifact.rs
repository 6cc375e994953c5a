//! An artifact is what flows along one edge: a typed set of named files (`.npy` arrays, `.json`
//! records, images). Named files keep every payload in an open format; the store hashes them.
//!
//! A file's bytes live where they are cheapest: in memory for small records a stage builds, in a
//! read-only memory map of the store object for inputs (nothing is read until touched, and the
//! kernel may drop clean pages under pressure), or in a file a stage streamed to disk for large
//! outputs (see [`crate::NpyWriter`]). Arrays are read as views ([`Artifact::array`]) that borrow
//! the mapped bytes, so a stage never holds a copy of an input it only scans.

use crate::npy::{self, Element};
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;

#[derive(Debug, Clone, PartialEq, Default)]
pub struct Artifact {
    pub artifact_type: String,
    pub files: BTreeMap<String, FileData>,
}

/// The bytes of one file of an artifact.
#[derive(Clone)]
pub enum FileData {
    /// Built in memory (small records, images).
    Bytes(Vec<u8>),
    /// A read-only map of a file (an input's store object).
    Mapped(Arc<MappedFile>),
    /// A file a stage streamed to disk; the engine moves it into the store without reading it.
    Written(Arc<WrittenFile>),
}

/// A read-only map of a file that is never modified in place, with its path when known (a store
/// object: a program that needs the input as a file can link it rather than copy it).
pub struct MappedFile {
    map: memmap2::Mmap,
    path: Option<PathBuf>,
}

/// A finished output file on disk, mapped read-only so that it can be read back.
pub struct WrittenFile {
    pub path: PathBuf,
    /// Its blake3 (hex), when the writer hashed while writing; otherwise the store hashes it.
    pub hash: Option<String>,
    map: memmap2::Mmap,
}

impl WrittenFile {
    /// Maps a finished file. The file is removed when the last reference is dropped unless the
    /// store has moved it (a rename leaves nothing at `path`).
    pub fn open(path: PathBuf, hash: Option<String>) -> std::io::Result<WrittenFile> {
        let file = std::fs::File::open(&path)?;
        // SAFETY: the file is private to this run (a fresh temporary name) and finished: nobody
        // writes it while it is mapped. Renaming it into the store keeps the same inode.
        let map = unsafe { memmap2::Mmap::map(&file)? };
        Ok(WrittenFile { path, hash, map })
    }
}

impl Drop for WrittenFile {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

impl FileData {
    /// Maps a file read-only. The caller promises nobody modifies it while mapped (store
    /// objects are never modified in place: they are written once under a new name).
    pub fn map(file: &std::fs::File) -> std::io::Result<FileData> {
        // SAFETY: see above; the store writes objects atomically by rename and never in place.
        let map = unsafe { memmap2::Mmap::map(file)? };
        Ok(FileData::Mapped(Arc::new(MappedFile { map, path: None })))
    }

    /// Maps `file`, which lives at `path` (same promise as [`FileData::map`]).
    pub fn map_at(file: &std::fs::File, path: PathBuf) -> std::io::Result<FileData> {
        // SAFETY: as for `map`.
        let map = unsafe { memmap2::Mmap::map(file)? };
        Ok(FileData::Mapped(Arc::new(MappedFile { map, path: Some(path) })))
    }

    /// The file on disk that holds these bytes, if there is one (a store object, a streamed
    /// output); bytes built in memory have none.
    pub fn path(&self) -> Option<&std::path::Path> {
        match self {
            FileData::Mapped(mapped) => mapped.path.as_deref(),
            FileData::Written(file) => Some(&file.path),
            FileData::Bytes(_) => None,
        }
    }

    pub fn as_bytes(&self) -> &[u8] {
        match self {
            FileData::Bytes(bytes) => bytes,
            FileData::Mapped(mapped) => &mapped.map,
            FileData::Written(file) => &file.map,
        }
    }

    /// Tells the kernel that the pages of `range` (bytes) will not be read again soon: a mapped
    /// file gives them back (they are reread from the file if touched again), so a stage that
    /// scans a large input in order keeps only the part it is working on resident.
    pub fn release(&self, range: std::ops::Range<usize>) {
        let map = match self {
            FileData::Mapped(mapped) => &mapped.map,
            FileData::Written(file) => &file.map,
            FileData::Bytes(_) => return,
        };
        let page = page_size();
        let start = range.start.div_ceil(page) * page;
        let end = (range.end.min(map.len()) / page) * page;
        if end > start {
            // SAFETY: the map is a read-only shared file mapping: dropping its pages loses
            // nothing (a later read faults them in from the file, with the same bytes).
            unsafe {
                let _ = map.unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, start, end - start);
            }
        }
    }
}

fn page_size() -> usize {
    static PAGE: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    // SAFETY: sysconf reads a constant of the system.
    *PAGE.get_or_init(|| usize::try_from(unsafe { libc::sysconf(libc::_SC_PAGESIZE) }).unwrap_or(4096).max(1))
}

impl std::ops::Deref for FileData {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        self.as_bytes()
    }
}

impl PartialEq for FileData {
    fn eq(&self, other: &FileData) -> bool {
        self.as_bytes() == other.as_bytes()
    }
}

impl std::fmt::Debug for FileData {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let place = match self {
            FileData::Bytes(_) => "in memory",
            FileData::Mapped(_) => "mapped",
            FileData::Written(_) => "written",
        };
        write!(f, "FileData({} bytes, {place})", self.len())
    }
}

impl From<Vec<u8>> for FileData {
    fn from(bytes: Vec<u8>) -> FileData {
        FileData::Bytes(bytes)
    }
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

    pub fn with_file(self, name: &str, bytes: Vec<u8>) -> Artifact {
        self.with_data(name, FileData::Bytes(bytes))
    }

    /// A file from any source (a finished [`crate::NpyWriter`], a passed-through input).
    pub fn with_data(mut self, name: &str, data: FileData) -> Artifact {
        self.files.insert(name.to_string(), data);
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
        self.data(name).map(FileData::as_bytes)
    }

    pub fn data(&self, name: &str) -> Result<&FileData, ArtifactError> {
        self.files.get(name).ok_or_else(|| ArtifactError::MissingFile {
            artifact_type: self.artifact_type.clone(),
            name: name.to_string(),
        })
    }

    pub fn json<T: serde::de::DeserializeOwned>(&self, name: &str) -> Result<T, ArtifactError> {
        serde_json::from_slice(self.file(name)?)
            .map_err(|e| ArtifactError::BadFile { name: name.to_string(), message: e.to_string() })
    }

    /// An owned copy of an array (for small arrays; large ones are read with [`Artifact::array`]).
    pub fn npy<T: Element>(&self, name: &str) -> Result<npy::Array<T>, ArtifactError> {
        npy::decode(self.file(name)?)
            .map_err(|e| ArtifactError::BadFile { name: name.to_string(), message: e.to_string() })
    }

    /// A view of an array in place: its shape and its elements borrowed from the file's bytes
    /// (copied only when they are misaligned or the machine is big-endian).
    pub fn array<T: Element>(&self, name: &str) -> Result<npy::ArrayView<'_, T>, ArtifactError> {
        let data = self.data(name)?;
        npy::view(data).map_err(|e| ArtifactError::BadFile { name: name.to_string(), message: e.to_string() })
    }

    /// An array's view checked against the shape a stage expects (`None` for any extent).
    pub fn array_shaped<T: Element>(
        &self,
        name: &str,
        expected: &[Option<usize>],
    ) -> Result<npy::ArrayView<'_, T>, ArtifactError> {
        let view = self.array::<T>(name)?;
        let fits = view.shape.len() == expected.len()
            && view.shape.iter().zip(expected).all(|(&n, e)| e.is_none_or(|e| e == n));
        if !fits {
            let wanted: Vec<String> =
                expected.iter().map(|e| e.map_or_else(|| "any".to_string(), |n| n.to_string())).collect();
            return Err(ArtifactError::BadFile {
                name: name.to_string(),
                message: format!("has shape {:?}, expected ({})", view.shape, wanted.join(", ")),
            });
        }
        Ok(view)
    }
}
