//! Between artifacts and the store: inputs are opened as memory maps of their store objects, and
//! outputs a stage streams are written into the store's temporary directory and hashed as they
//! are written, so storing them is a rename.

use pipeline_cache::{Content, ObjectRef, Store, StoreError};
use stage_api::{Artifact, FileData, OutputSink, WrittenFile};
use std::io::{self, Write};
use std::path::PathBuf;
use std::sync::Arc;

/// Opens a stored artifact: its tree is read, every file is mapped (checked first, see
/// `Store::open_blob`), nothing else is read until the stage touches it.
pub fn load_artifact(store: &Store, reference: &ObjectRef) -> Result<Artifact, StoreError> {
    let tree = store.get_tree(reference)?;
    let mut artifact = Artifact::new(&tree.artifact_type);
    for (name, file) in &tree.files {
        let opened = store.open_blob(file)?;
        let path = store.object_path(&file.hash);
        let data = FileData::map_at(&opened, path.clone()).map_err(|source| StoreError::Io { path, source })?;
        artifact.files.insert(name.clone(), data);
    }
    Ok(artifact)
}

/// The files of an artifact as the store takes them (streamed files by path, never read).
pub fn contents(artifact: &Artifact) -> impl Iterator<Item = (&String, Content<'_>)> {
    artifact.files.iter().map(|(name, data)| {
        let content = match data {
            FileData::Written(file) => Content::File { path: &file.path, hash: file.hash.as_deref() },
            other => Content::Bytes(other.as_bytes()),
        };
        (name, content)
    })
}

/// An output file in the store's temporary directory, hashed while it is written.
struct StoreSink {
    file: std::fs::File,
    path: PathBuf,
    hasher: blake3::Hasher,
}

/// Writes of at least this many bytes are hashed on another thread while they are written
/// (a stage's large arrays arrive in its 1 MiB buffer's chunks or larger).
const HASH_BESIDE_WRITE: usize = 256 * 1024;

impl Write for StoreSink {
    fn write(&mut self, bytes: &[u8]) -> io::Result<usize> {
        if bytes.len() < HASH_BESIDE_WRITE {
            let written = self.file.write(bytes)?;
            self.hasher.update(&bytes[..written]);
            return Ok(written);
        }
        // The same bytes, the same order: the hash is the one a single thread computes.
        let (file, hasher) = (&mut self.file, &mut self.hasher);
        let written = if rayon::current_thread_index().is_some() {
            rayon::join(|| file.write_all(bytes), || hasher.update(bytes)).0
        } else {
            // Outside the pool (a stage's own writer thread, beside its solver) a join would
            // wait for the pool's work to finish first.
            std::thread::scope(|scope| {
                scope.spawn(|| hasher.update(bytes));
                file.write_all(bytes)
            })
        };
        written.map(|()| bytes.len())
    }
    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()
    }
}

impl OutputSink for StoreSink {
    fn finish(mut self: Box<Self>) -> io::Result<FileData> {
        self.file.flush()?;
        let hash = self.hasher.finalize().to_hex().to_string();
        // From here the file belongs to the WrittenFile (which removes it unless it is stored).
        let path = std::mem::take(&mut self.path);
        Ok(FileData::Written(Arc::new(WrittenFile::open(path, Some(hash))?)))
    }
}

/// A stream abandoned before `finish` (a failed or cancelled stage) leaves nothing behind.
impl Drop for StoreSink {
    fn drop(&mut self) {
        if !self.path.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// A new output file in `store`'s temporary directory.
pub fn create_output(store: &Store) -> io::Result<Box<dyn OutputSink>> {
    let dir = store.temp_dir().map_err(|e| io::Error::other(e.to_string()))?;
    let path = stage_api::unique_temp_path(&dir);
    let file = std::fs::OpenOptions::new().write(true).create_new(true).open(&path)?;
    Ok(Box::new(StoreSink { file, path, hasher: blake3::Hasher::new() }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use stage_api::FileData;

    #[test]
    fn a_streamed_file_hashes_to_its_bytes_whatever_the_write_sizes() {
        // Written from a thread of its own (large writes hashed on a scoped thread) and from the
        // pool (hashed by a join).
        streamed_file_hashes_to_its_bytes();
        rayon::ThreadPoolBuilder::new().num_threads(2).build().unwrap().install(streamed_file_hashes_to_its_bytes);
    }

    fn streamed_file_hashes_to_its_bytes() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let mut sink = create_output(&store).unwrap();
        // Small writes (hashed in line), large ones (hashed beside the write), and one exactly at
        // the threshold, in an order that interleaves both paths.
        let mut expected = blake3::Hasher::new();
        for (k, size) in [17, HASH_BESIDE_WRITE, 3 << 20, 1, HASH_BESIDE_WRITE - 1, 5 << 20].into_iter().enumerate() {
            let chunk: Vec<u8> = (0..size).map(|i| (i * 31 + k * 7) as u8).collect();
            sink.write_all(&chunk).unwrap();
            expected.update(&chunk);
        }
        let FileData::Written(file) = sink.finish().unwrap() else { panic!("a streamed output is a written file") };
        let expected = expected.finalize().to_hex().to_string();
        assert_eq!(file.hash.as_deref(), Some(expected.as_str()));
        assert_eq!(blake3::hash(&std::fs::read(&file.path).unwrap()).to_hex().to_string(), expected);
    }
}
