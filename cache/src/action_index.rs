//! The action records one pipeline file's last run looked up, kept together in one file
//! (`action-index/<id>.jsonl`), so that its up-to-date check reads one file instead of one per
//! stage (git's index, Bazel's action cache do the same).
//!
//! It is only a cache of `actions/`, never the truth: an entry is used while the record file has
//! the stamp it had when the entry was made, and was read a full tick after its last change (the
//! rules of `filecache.rs`). A record rewritten by another process, by `--force` or by hand gets
//! a new stamp and is read from its file again; a record gc removed is simply missing. So
//! concurrent runs (Slurm workers, two shells) need no coordination: whichever index is written
//! last can only be stale, and a stale entry is never served.
//!
//! One JSON array per line, `["<key>",size,mtime_ns,ctime_ns,inode,read_at_ns,{record}]`
//! (JSON Lines: `jq` and pandas read it). Loading splits each line at its first six commas and
//! keeps the record as a range of the file's bytes, parsed only when served: no scan of the
//! records' JSON (2 MB at 2,000 stages, which serde had to scan to find each record's end). The file holds only
//! what this run used, so it stays the size of the pipeline, not of the store.

use crate::filecache::{trusted, FileStamp};
use crate::ActionRecord;
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Mutex;

/// Where an entry's record is: in the loaded file's bytes, or learned in this process.
enum Json {
    Loaded(std::ops::Range<usize>),
    Learned(Vec<u8>),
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

/// A key that is written between quotes as it is and ends at the line's first comma (stage keys
/// are hex hashes; anything else is simply not indexed).
fn is_plain_key(key: &str) -> bool {
    key.bytes().all(|b| b.is_ascii_graphic() && !matches!(b, b'"' | b'\\' | b','))
}

/// One line's key, stamp, read-at time and the byte range of its record within the line, or
/// `None` for a line this format did not write (it is then skipped: the index only saves reads).
fn parse_line(line: &[u8]) -> Option<(&str, FileStamp, i128, std::ops::Range<usize>)> {
    let body = line.strip_prefix(b"[")?.strip_suffix(b"]")?;
    let mut fields = body.splitn(7, |&b| b == b',');
    let key = std::str::from_utf8(fields.next()?.strip_prefix(b"\"")?.strip_suffix(b"\"")?).ok()?;
    let mut number = || -> Option<i128> { std::str::from_utf8(fields.next()?).ok()?.parse().ok() };
    let (size, mtime_ns, ctime_ns, inode, read_at_ns) = (number()?, number()?, number()?, number()?, number()?);
    let record = fields.next()?;
    if !(record.starts_with(b"{") && record.ends_with(b"}") && is_plain_key(key)) {
        return None;
    }
    let stamp = FileStamp { size: u64::try_from(size).ok()?, mtime_ns, ctime_ns, inode: u64::try_from(inode).ok()? };
    let start = record.as_ptr() as usize - line.as_ptr() as usize;
    Some((key, stamp, read_at_ns, start..start + record.len()))
}

impl ActionIndex {
    /// Loads an index; a missing or unreadable one is empty (it only saves reads).
    pub(crate) fn load(path: PathBuf) -> ActionIndex {
        let bytes = std::fs::read(&path).unwrap_or_default();
        let entries = Self::parse(&bytes);
        ActionIndex { path, bytes, entries: Mutex::new(entries), learned: false.into() }
    }

    fn parse(bytes: &[u8]) -> HashMap<String, Entry> {
        let base = bytes.as_ptr() as usize;
        let mut entries = HashMap::new();
        let mut start = 0;
        // memchr finds the line ends at memory speed.
        for end in memchr::memchr_iter(b'\n', bytes).chain(std::iter::once(bytes.len())) {
            let line = &bytes[start..end];
            start = end + 1;
            let Some((key, stamp, read_at_ns, range)) = parse_line(line) else { continue };
            let offset = line.as_ptr() as usize - base;
            let record = Json::Loaded(range.start + offset..range.end + offset);
            entries.insert(key.to_string(), Entry { stamp, read_at_ns, record, used: false });
        }
        entries
    }

    fn json<'a>(&'a self, record: &'a Json) -> &'a [u8] {
        match record {
            Json::Loaded(range) => &self.bytes[range.clone()],
            Json::Learned(bytes) => bytes,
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
                Json::Learned(bytes) => return serde_json::from_slice(bytes).ok(),
            }
        };
        // Parsed outside the lock, straight from the file's bytes. An entry that no longer
        // parses (a record format change, a damaged line) is read from its file.
        serde_json::from_slice(&self.bytes[range]).ok()
    }

    /// Remembers a record read from its file, stamped `stamp`, the read having begun at `read_at_ns`.
    /// Only a record that is one line of JSON object can be kept (what `put_action` writes).
    pub(crate) fn learn(&self, key: &str, stamp: FileStamp, read_at_ns: i128, bytes: &[u8]) {
        let one_object = bytes.starts_with(b"{") && bytes.ends_with(b"}") && !bytes.contains(&b'\n');
        if !one_object || !is_plain_key(key) {
            return;
        }
        let entry = Entry { stamp, read_at_ns, record: Json::Learned(bytes.to_vec()), used: true };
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
        let kept: BTreeMap<&String, &Entry> = entries.iter().filter(|(_, e)| e.used).collect();
        let mut bytes = Vec::with_capacity(self.bytes.len());
        for (key, e) in kept {
            let s = e.stamp;
            write!(bytes, "[\"{key}\",{},{},{},{},{},", s.size, s.mtime_ns, s.ctime_ns, s.inode, e.read_at_ns)?;
            bytes.extend_from_slice(self.json(&e.record));
            bytes.extend_from_slice(b"]\n");
        }
        if let Some(dir) = self.path.parent() {
            crate::create_dir_durable(dir).map_err(|e| std::io::Error::other(e.to_string()))?;
        }
        crate::write_atomic(&self.path, &bytes)?;
        // The same index in the format before JSON Lines (`<id>.json`) is never read again.
        let earlier = self.path.with_extension("json");
        if earlier != self.path {
            let _ = std::fs::remove_file(earlier);
        }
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
        let index = ActionIndex::load(dir.path().join("index.jsonl"));
        let record = serde_json::to_vec(&crate::tests::sample_action("k".into())).unwrap();
        let written = 1_000 * TIMESTAMP_GRANULARITY_NS;
        // Read within the tick of its last change: it could change again unseen, so not served.
        index.learn("racy", stamp(written), written + TIMESTAMP_GRANULARITY_NS / 2, &record);
        assert!(index.lookup("racy", stamp(written)).is_none());
        index.learn("k", stamp(written), written + 2 * TIMESTAMP_GRANULARITY_NS, &record);
        assert_eq!(index.lookup("k", stamp(written)).unwrap().key, "k");
        assert!(index.lookup("k", stamp(written + 1)).is_none(), "a moved stamp is a different file");
        assert!(index.lookup("other", stamp(written)).is_none());
        // Saved and loaded, it keeps what this run used and serves it the same way; an index
        // of the same name in the earlier format goes.
        std::fs::write(dir.path().join("index.json"), b"{}").unwrap();
        index.save().unwrap();
        assert!(!dir.path().join("index.json").exists());
        let loaded = ActionIndex::load(dir.path().join("index.jsonl"));
        assert_eq!(loaded.lookup("k", stamp(written)).unwrap().key, "k");
    }

    #[test]
    fn a_damaged_or_foreign_line_is_skipped_and_the_others_are_served() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("index.jsonl");
        let written = 1_000 * TIMESTAMP_GRANULARITY_NS;
        let read_at = written + 2 * TIMESTAMP_GRANULARITY_NS;
        let index = ActionIndex::load(path.clone());
        // A record whose strings hold commas, brackets and an escaped quote, as parameters may.
        let mut record = crate::tests::sample_action("b".into());
        record.stage = "a, [b] \"c\"".into();
        index.learn("b", stamp(written), read_at, &serde_json::to_vec(&record).unwrap());
        index.learn("c", stamp(written), read_at, &serde_json::to_vec(&record).unwrap());
        assert!(!is_plain_key("a,b") && !is_plain_key("a\"b") && is_plain_key("ab12"));
        index.learn("a,b", stamp(written), read_at, &serde_json::to_vec(&record).unwrap());
        index.save().unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.lines().count(), 2, "one line per plain key: {text}");
        // Every line is a JSON array (jq, pandas): [key, size, mtime, ctime, inode, read-at, record].
        for line in text.lines() {
            let fields: Vec<serde_json::Value> = serde_json::from_str(line).unwrap();
            assert_eq!(fields.len(), 7);
            assert_eq!(fields[6]["stage"], "a, [b] \"c\"");
        }
        // A line cut short, a foreign line and a damaged record: skipped, or read from its file.
        let damaged = text.replacen("\"stage\"", "\"stage\"::", 1);
        std::fs::write(&path, format!("[\"x\",1,2\nnot json at all\n{damaged}")).unwrap();
        let loaded = ActionIndex::load(path);
        assert!(loaded.lookup("x", stamp(written)).is_none());
        assert!(loaded.lookup("b", stamp(written)).is_none(), "its record no longer parses");
        assert_eq!(loaded.lookup("c", stamp(written)).unwrap().stage, record.stage);
    }
}
