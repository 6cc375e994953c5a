//! Remembers the blake3 of files by their stat stamp (size, mtime, ctime, inode), as git's index
//! does, so an unchanged large file is not rehashed on every run. Two rules keep it honest:
//!
//! - **ctime is in the stamp.** `cp -p` or `rsync -t` can put a rewritten file's mtime back;
//!   nothing can set its ctime, which moves on every write or metadata change.
//! - **Racy entries are not trusted** (git's "racy clean" rule). A file written within
//!   [`TIMESTAMP_GRANULARITY_NS`] before it was hashed could be written again in the same
//!   timestamp tick without its stamp changing, so such an entry is rehashed, and trusted only
//!   once a hash was taken a full tick after the last change.
//!
//! The same cache, over store objects, records which objects were verified (their hash checked)
//! and under which stamp: a cached result is trusted by a stat, and rehashed when the stamp moved.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::RwLock;

type Entries = std::collections::HashMap<String, Entry, foldhash::fast::RandomState>;

/// The coarsest file timestamp tick this cache allows for: ext3 and HFS+ keep whole seconds,
/// FAT two; kernels stamp files from a coarse clock even on nanosecond file systems.
pub const TIMESTAMP_GRANULARITY_NS: i128 = 2_000_000_000;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileStamp {
    pub size: u64,
    pub mtime_ns: i128,
    #[serde(default)]
    pub ctime_ns: i128,
    pub inode: u64,
}

impl FileStamp {
    pub fn of(metadata: &std::fs::Metadata) -> FileStamp {
        use std::os::unix::fs::MetadataExt;
        FileStamp {
            size: metadata.len(),
            mtime_ns: metadata.mtime() as i128 * 1_000_000_000 + metadata.mtime_nsec() as i128,
            ctime_ns: metadata.ctime() as i128 * 1_000_000_000 + metadata.ctime_nsec() as i128,
            inode: metadata.ino(),
        }
    }

    /// The stamp of the file at `path` now (symbolic links followed), `None` when there is none.
    pub fn of_path(path: &Path) -> std::io::Result<Option<FileStamp>> {
        match std::fs::metadata(path) {
            Ok(metadata) => Ok(Some(FileStamp::of(&metadata))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }

    fn last_change_ns(&self) -> i128 {
        self.mtime_ns.max(self.ctime_ns)
    }

    /// True when a file observed with this stamp at `observed_at_ns` (taken before the
    /// observation) cannot change again without its stamp changing: a full tick had passed
    /// since its last change.
    pub fn settled_at(&self, observed_at_ns: i128) -> bool {
        observed_at_ns > self.last_change_ns() + TIMESTAMP_GRANULARITY_NS
    }
}

/// One file's hash and the stamp it was taken under, stored compactly as
/// `[hash, size, mtime_ns, ctime_ns, inode, hashed_at_ns]` (the no-op check parses it every run).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(from = "PackedEntry", into = "PackedEntry")]
struct Entry {
    stamp: FileStamp,
    hash: String,
    /// Wall clock (ns since the epoch) just before the file was read for `hash`.
    hashed_at_ns: i128,
}

type PackedEntry = (String, u64, i64, i64, u64, i64);

impl From<PackedEntry> for Entry {
    fn from(p: PackedEntry) -> Entry {
        let stamp = FileStamp { size: p.1, mtime_ns: p.2 as i128, ctime_ns: p.3 as i128, inode: p.4 };
        Entry { stamp, hash: p.0, hashed_at_ns: p.5 as i128 }
    }
}

impl From<Entry> for PackedEntry {
    fn from(e: Entry) -> PackedEntry {
        let s = e.stamp;
        (e.hash, s.size, s.mtime_ns as i64, s.ctime_ns as i64, s.inode, e.hashed_at_ns as i64)
    }
}

impl Entry {
    fn trusted_for(&self, stamp: FileStamp) -> bool {
        trusted(self.stamp, self.hashed_at_ns, stamp)
    }
}

/// A hash recorded under `recorded` at `hashed_at_ns` still holds for a file whose stamp is now
/// `now`: the stamp is unchanged, and the hash was taken a full tick after the last change.
pub(crate) fn trusted(recorded: FileStamp, hashed_at_ns: i128, now: FileStamp) -> bool {
    recorded == now && now.settled_at(hashed_at_ns)
}

/// Thread-safe: key computations and cache checks look it up from several threads at once.
pub struct FileCache {
    path: PathBuf,
    /// Read-locked by lookups (every stage's key, side by side), write-locked by a rehash.
    /// Hashed, not ordered: paths share long prefixes, which every ordered comparison rescans.
    entries: RwLock<Entries>,
    dirty: std::sync::atomic::AtomicBool,
}

pub fn now_ns() -> i128 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos() as i128).unwrap_or(0)
}

/// blake3 of a file's bytes, read in chunks (files can be larger than memory).
pub fn hash_file(path: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(path)?;
    let mut hasher = blake3::Hasher::new();
    let mut buffer = vec![0u8; 1 << 20];
    loop {
        let read = file.read(&mut buffer)?;
        if read == 0 {
            break;
        }
        hasher.update(&buffer[..read]);
    }
    Ok(hasher.finalize().to_hex().to_string())
}

impl FileCache {
    /// Loads the cache; an unreadable cache is treated as empty (it only saves work).
    pub fn load(path: PathBuf) -> FileCache {
        let entries = crate::mapped::parse_json(&path).unwrap_or_default();
        FileCache { path, entries: RwLock::new(entries), dirty: false.into() }
    }

    /// The remembered hash of `file`, if its stamp is unchanged and was taken a tick after its
    /// last change.
    pub fn lookup(&self, file: &Path, stamp: FileStamp) -> Option<String> {
        let entries = self.entries.read().unwrap();
        let entry = entries.get(file.to_str()?)?;
        entry.trusted_for(stamp).then(|| entry.hash.clone())
    }

    /// Remembers `hash` for `file` as read at `hashed_at_ns` (taken before reading).
    pub fn insert(&self, file: &Path, stamp: FileStamp, hash: String, hashed_at_ns: i128) {
        if let Some(name) = file.to_str() {
            self.entries.write().unwrap().insert(name.to_string(), Entry { stamp, hash, hashed_at_ns });
            self.dirty.store(true, std::sync::atomic::Ordering::Relaxed);
        }
    }

    /// The content hash of `file` with the stamp it had: from the cache when trusted, else read.
    pub fn hash(&self, file: &Path, metadata: &std::fs::Metadata) -> std::io::Result<String> {
        let stamp = FileStamp::of(metadata);
        if let Some(hash) = self.lookup(file, stamp) {
            return Ok(hash);
        }
        let started = now_ns();
        let hash = hash_file(file)?;
        self.insert(file, stamp, hash.clone(), started);
        Ok(hash)
    }

    /// Drops the entries that can never be trusted again: files that are gone, or whose stamp
    /// moved since they were hashed (their next hash replaces the entry anyway). Returns how
    /// many went.
    pub fn prune_stale(&self) -> usize {
        let mut entries = self.entries.write().unwrap();
        let before = entries.len();
        entries.retain(|path, entry| FileStamp::of_path(Path::new(path)).ok().flatten() == Some(entry.stamp));
        let removed = before - entries.len();
        if removed > 0 {
            self.dirty.store(true, std::sync::atomic::Ordering::Relaxed);
        }
        removed
    }

    /// Writes the cache back if it changed. Concurrent runs may overwrite each other's additions;
    /// that costs a rehash, never a wrong result, because a stale entry fails the stamp check. A
    /// read-only store keeps its old cache.
    pub fn save(&self) -> std::io::Result<()> {
        if self.dirty.swap(false, std::sync::atomic::Ordering::Relaxed) {
            // Sorted, so that equal caches are equal files.
            let entries = self.entries.read().unwrap();
            let sorted: BTreeMap<&String, &Entry> = entries.iter().collect();
            let bytes = serde_json::to_vec(&sorted).expect("file cache serializes");
            crate::write_atomic(&self.path, &bytes)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn set_mtime(path: &Path, mtime: std::time::SystemTime) {
        std::fs::File::options().write(true).open(path).unwrap().set_modified(mtime).unwrap();
    }

    #[test]
    fn a_rewrite_with_its_old_size_and_mtime_is_seen() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("input.bin");
        std::fs::write(&file, b"aaaa").unwrap();
        let old = std::time::SystemTime::now() - std::time::Duration::from_secs(3600);
        set_mtime(&file, old);
        let cache = FileCache::load(dir.path().join("cache.json"));
        let first = FileStamp::of(&std::fs::metadata(&file).unwrap());
        // As if hashed long after the last change: trusted.
        cache.insert(&file, first, hash_file(&file).unwrap(), first.last_change_ns() + 10 * TIMESTAMP_GRANULARITY_NS);
        assert!(cache.lookup(&file, first).is_some());
        // `cp -p`: same size, the old mtime restored; only ctime moves.
        std::thread::sleep(std::time::Duration::from_millis(20));
        std::fs::write(&file, b"bbbb").unwrap();
        set_mtime(&file, old);
        let second = FileStamp::of(&std::fs::metadata(&file).unwrap());
        assert_eq!((first.size, first.mtime_ns, first.inode), (second.size, second.mtime_ns, second.inode));
        assert_eq!(cache.lookup(&file, second), None, "ctime moved: the entry must not be trusted");
        assert_eq!(cache.hash(&file, &std::fs::metadata(&file).unwrap()).unwrap(), hash_file(&file).unwrap());
        assert_eq!(hash_file(&file).unwrap(), blake3::hash(b"bbbb").to_hex().to_string());
    }

    #[test]
    fn a_file_changed_just_before_hashing_is_racy() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("input.bin");
        std::fs::write(&file, b"aaaa").unwrap();
        let cache = FileCache::load(dir.path().join("cache.json"));
        cache.hash(&file, &std::fs::metadata(&file).unwrap()).unwrap();
        let stamp = FileStamp::of(&std::fs::metadata(&file).unwrap());
        assert_eq!(cache.lookup(&file, stamp), None, "hashed within one tick of its last change: not trusted");
        // Hashed a full tick after its last change: trusted.
        cache.insert(&file, stamp, "h".into(), stamp.last_change_ns() + TIMESTAMP_GRANULARITY_NS + 1);
        assert_eq!(cache.lookup(&file, stamp).as_deref(), Some("h"));
    }
}
