//! Which store objects had their hash checked, and under which stamp (`verified.json`): a cached
//! result is then trusted on a stat, and rehashed when its stamp moved (see `filecache.rs` for why
//! a stamp can be trusted: ctime is in it, and racy entries are not).
//!
//! Kept apart from the file cache and compact (hash → five numbers): the no-op check loads it
//! for every run, and at 2,000 stages it holds 4,000 objects.

use crate::filecache::{trusted, FileStamp};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::RwLock;

/// (size, mtime ns, ctime ns, inode, hashed-at ns).
type Stamped = (u64, i64, i64, u64, i64);

/// Keyed by content hashes, which are uniform already: a fast hasher instead of SipHash (the
/// no-op check looks up two objects per stage, and loading inserts thousands).
type Entries = std::collections::HashMap<String, Stamped, foldhash::fast::RandomState>;

pub struct VerifiedStamps {
    path: PathBuf,
    /// Read by every stage's check at once (a no-op run checks thousands side by side), written
    /// only after a rehash.
    entries: RwLock<Entries>,
    dirty: AtomicBool,
}

fn pack(stamp: FileStamp, hashed_at_ns: i128) -> Stamped {
    (stamp.size, stamp.mtime_ns as i64, stamp.ctime_ns as i64, stamp.inode, hashed_at_ns as i64)
}

fn unpack(s: Stamped) -> (FileStamp, i128) {
    (FileStamp { size: s.0, mtime_ns: s.1 as i128, ctime_ns: s.2 as i128, inode: s.3 }, s.4 as i128)
}

impl VerifiedStamps {
    /// Loads the stamps; an unreadable file is treated as empty (it only saves rehashing).
    pub fn load(path: PathBuf) -> VerifiedStamps {
        let entries = crate::mapped::parse_json(&path).unwrap_or_default();
        VerifiedStamps { path, entries: RwLock::new(entries), dirty: false.into() }
    }

    /// True when the object `hash` was verified under `stamp`, a tick after its last change.
    pub fn is_verified(&self, hash: &str, stamp: FileStamp) -> bool {
        let entries = self.entries.read().unwrap();
        entries.get(hash).is_some_and(|&s| {
            let (recorded, hashed_at) = unpack(s);
            trusted(recorded, hashed_at, stamp)
        })
    }

    pub fn record(&self, hash: &str, stamp: FileStamp, hashed_at_ns: i128) {
        self.entries.write().unwrap().insert(hash.to_string(), pack(stamp, hashed_at_ns));
        self.dirty.store(true, Ordering::Relaxed);
    }

    /// Keeps only the stamps of objects for which `keep` holds (gc, after removing objects);
    /// returns how many went.
    pub fn retain(&self, keep: impl Fn(&str) -> bool) -> usize {
        let mut entries = self.entries.write().unwrap();
        let before = entries.len();
        entries.retain(|hash, _| keep(hash));
        let removed = before - entries.len();
        if removed > 0 {
            self.dirty.store(true, Ordering::Relaxed);
        }
        removed
    }

    /// Writes the stamps back if they changed (a read-only store keeps its old ones).
    pub fn save(&self) -> std::io::Result<()> {
        if self.dirty.swap(false, Ordering::Relaxed) {
            let entries = self.entries.read().unwrap();
            let sorted: std::collections::BTreeMap<&String, &Stamped> = entries.iter().collect();
            crate::write_atomic(&self.path, &serde_json::to_vec(&sorted).expect("stamps serialize"))?;
        }
        Ok(())
    }
}
