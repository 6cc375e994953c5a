//! The action records one pipeline file's last run looked up, kept together in one file
//! (`action-index/<id>.json`), so that its up-to-date check reads one file instead of one per
//! stage (git's index, Bazel's action cache do the same).
//!
//! It is only a cache of `actions/`, never the truth: an entry is used while the record file has
//! the stamp it had when the entry was made, and was read a full tick after its last change (the
//! rules of `filecache.rs`). A record rewritten by another process, by `--force` or by hand gets
//! a new stamp and is read from its file again; a record gc removed is simply missing. So
//! concurrent runs (Slurm workers, two shells) need no coordination: whichever index is written
//! last can only be stale, and a stale entry is never served.
//!
//! Entries are kept as raw JSON (in the loaded file's bytes) and parsed only when served, and the
//! file holds only what this run used, so it stays the size of the pipeline, not of the store.

use crate::filecache::{trusted, FileStamp};
use crate::ActionRecord;
use serde_json::value::RawValue;
use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// (size, mtime ns, ctime ns, inode, read-at ns, the record's JSON), borrowed from the file's bytes.
type Packed<'a> = (u64, i64, i64, u64, i64, &'a RawValue);

/// Where an entry's record is: in the loaded file's bytes, or learned in this process.
enum Json {
    Loaded(std::ops::Range<usize>),
    Learned(Box<RawValue>),
}

struct Entry {
    stamp: FileStamp,
    read_at_ns: i128,
    record: Json,
    used: bool,
}

pub(crate) struct ActionIndex {
    path: PathBuf,
    /// The index file as read; loaded entries point into it (no copy per record).
    bytes: Vec<u8>,
    entries: Mutex<HashMap<String, Entry>>,
    /// Set when an entry was learned this run (a record read from its file).
    learned: AtomicBool,
}

impl ActionIndex {
    /// Loads an index; a missing or unreadable one is empty (it only saves reads).
    pub(crate) fn load(path: PathBuf) -> ActionIndex {
        let bytes = std::fs::read(&path).unwrap_or_default();
        let entries = Self::parse(&bytes).unwrap_or_default();
        ActionIndex { path, bytes, entries: Mutex::new(entries), learned: false.into() }
    }

    fn parse(bytes: &[u8]) -> Option<HashMap<String, Entry>> {
        let packed: HashMap<String, Packed> = serde_json::from_slice(bytes).ok()?;
        let base = bytes.as_ptr() as usize;
        let entries = packed
            .into_iter()
            .map(|(key, (size, mtime, ctime, inode, read_at, record))| {
                let start = record.get().as_ptr() as usize - base;
                let stamp = FileStamp { size, mtime_ns: mtime as i128, ctime_ns: ctime as i128, inode };
                let record = Json::Loaded(start..start + record.get().len());
                (key, Entry { stamp, read_at_ns: read_at as i128, record, used: false })
            })
            .collect();
        Some(entries)
    }

    fn json<'a>(&'a self, record: &'a Json) -> Option<&'a str> {
        match record {
            // The range was cut from this buffer at a parsed value's boundaries.
            Json::Loaded(range) => std::str::from_utf8(&self.bytes[range.clone()]).ok(),
            Json::Learned(raw) => Some(raw.get()),
        }
    }

    /// The record of `key` when the index holds it for a record file now stamped `stamp`.
    pub(crate) fn lookup(&self, key: &str, stamp: FileStamp) -> Option<ActionRecord> {
        let range = {
            let mut entries = self.entries.lock().unwrap();
            let entry = entries.get_mut(key).filter(|e| trusted(e.stamp, e.read_at_ns, stamp))?;
            entry.used = true;
            match &entry.record {
                Json::Loaded(range) => range.clone(),
                // Learned in this process: just read from its file, so rarely looked up again.
                Json::Learned(raw) => return serde_json::from_str(raw.get()).ok(),
            }
        };
        // Parsed outside the lock, straight from the file's bytes. An entry that no longer
        // parses (a record format change) is read from its file.
        serde_json::from_slice(&self.bytes[range]).ok()
    }

    /// Remembers a record read from its file, stamped `stamp`, the read having begun at `read_at_ns`.
    pub(crate) fn learn(&self, key: &str, stamp: FileStamp, read_at_ns: i128, bytes: &[u8]) {
        let Ok(record) =
            std::str::from_utf8(bytes).map_err(drop).and_then(|s| RawValue::from_string(s.into()).map_err(drop))
        else {
            return;
        };
        let entry = Entry { stamp, read_at_ns, record: Json::Learned(record), used: true };
        self.entries.lock().unwrap().insert(key.to_string(), entry);
        self.learned.store(true, Ordering::Relaxed);
    }

    /// Writes the entries this run used, when they differ from what was loaded (a no-op run
    /// writes nothing). A read-only store keeps its old index.
    pub(crate) fn save(&self) -> std::io::Result<()> {
        let entries = self.entries.lock().unwrap();
        let unused = entries.values().any(|e| !e.used);
        if !self.learned.load(Ordering::Relaxed) && !unused {
            return Ok(());
        }
        let kept: BTreeMap<&String, Packed> = entries
            .iter()
            .filter(|(_, e)| e.used)
            .filter_map(|(key, e)| {
                let s = e.stamp;
                let record: &RawValue = serde_json::from_str(self.json(&e.record)?).ok()?;
                Some((key, (s.size, s.mtime_ns as i64, s.ctime_ns as i64, s.inode, e.read_at_ns as i64, record)))
            })
            .collect();
        if let Some(dir) = self.path.parent() {
            crate::create_dir_durable(dir).map_err(|e| std::io::Error::other(e.to_string()))?;
        }
        let bytes = serde_json::to_vec(&kept).expect("an index always serializes");
        crate::write_atomic(&self.path, &bytes)?;
        self.learned.store(false, Ordering::Relaxed);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TIMESTAMP_GRANULARITY_NS;

    fn stamp(mtime_ns: i128) -> FileStamp {
        FileStamp { size: 10, mtime_ns, ctime_ns: mtime_ns, inode: 7 }
    }

    #[test]
    fn an_entry_is_served_only_for_its_stamp_and_only_when_read_a_tick_after_its_last_change() {
        let dir = tempfile::tempdir().unwrap();
        let index = ActionIndex::load(dir.path().join("index.json"));
        let record = serde_json::to_vec(&crate::tests::sample_action("k".into())).unwrap();
        let written = 1_000 * TIMESTAMP_GRANULARITY_NS;
        // Read within the tick of its last change: it could change again unseen, so not served.
        index.learn("racy", stamp(written), written + TIMESTAMP_GRANULARITY_NS / 2, &record);
        assert!(index.lookup("racy", stamp(written)).is_none());
        index.learn("k", stamp(written), written + 2 * TIMESTAMP_GRANULARITY_NS, &record);
        assert_eq!(index.lookup("k", stamp(written)).unwrap().key, "k");
        assert!(index.lookup("k", stamp(written + 1)).is_none(), "a moved stamp is a different file");
        assert!(index.lookup("other", stamp(written)).is_none());
        // Saved and loaded, it keeps what this run used and serves it the same way.
        index.save().unwrap();
        let loaded = ActionIndex::load(dir.path().join("index.json"));
        assert_eq!(loaded.lookup("k", stamp(written)).unwrap().key, "k");
    }
}
