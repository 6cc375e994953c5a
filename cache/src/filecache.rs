//! Remembers the hash of input files by (size, mtime, inode), as git's index does, so an
//! unchanged large input is not rehashed on every run. A stamp that differs in any field means
//! the file is hashed again.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileStamp {
    pub size: u64,
    pub mtime_ns: i128,
    pub inode: u64,
}

impl FileStamp {
    pub fn of(metadata: &std::fs::Metadata) -> FileStamp {
        use std::os::unix::fs::MetadataExt;
        FileStamp {
            size: metadata.len(),
            mtime_ns: metadata.mtime() as i128 * 1_000_000_000 + metadata.mtime_nsec() as i128,
            inode: metadata.ino(),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
struct Entry {
    stamp: FileStamp,
    hash: String,
}

pub struct FileCache {
    path: PathBuf,
    entries: BTreeMap<String, Entry>,
    dirty: bool,
}

impl FileCache {
    /// Loads the cache; an unreadable cache is treated as empty (it only saves work).
    pub fn load(path: PathBuf) -> FileCache {
        let entries = std::fs::read(&path).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default();
        FileCache { path, entries, dirty: false }
    }

    pub fn lookup(&self, file: &Path, stamp: FileStamp) -> Option<&str> {
        let entry = self.entries.get(file.to_str()?)?;
        // Nanosecond mtimes make a same-size rewrite within one tick vanishingly unlikely.
        (entry.stamp == stamp).then_some(entry.hash.as_str())
    }

    pub fn insert(&mut self, file: &Path, stamp: FileStamp, hash: String) {
        if let Some(name) = file.to_str() {
            self.entries.insert(name.to_string(), Entry { stamp, hash });
            self.dirty = true;
        }
    }

    /// Writes the cache back if it changed. Concurrent runs may overwrite each other's additions;
    /// that costs a rehash, never a wrong result, because a stale entry fails the stamp check.
    pub fn save(&mut self) -> std::io::Result<()> {
        if self.dirty {
            let bytes = serde_json::to_vec(&self.entries).expect("file cache serializes");
            crate::write_atomic(&self.path, &bytes)?;
            self.dirty = false;
        }
        Ok(())
    }
}
