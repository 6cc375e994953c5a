//! The content-addressed store: objects named by the blake3 hash of their bytes, action records
//! that map a stage key to its outputs, append-only capture records for source stages, and the
//! last run of every pipeline file. Every write is atomic, so a crash leaves the old state or the
//! complete new one.
//!
//! Layout under the store root:
//! ```text
//! objects/ab/cdef…        blobs and trees, by blake3 of their bytes
//! actions/ab/cdef….json   action records, by stage key
//! action-index/<id>.jsonl the records one pipeline file's last run used, in one file (a cache)
//! captures/<key>/<seq>.json  capture records of source stages (pinned roots)
//! runs/<id>.json          last run of each pipeline file (roots)
//! run-stamps/<id>.jsonl   what a no-op run of that file found, with the stamps that prove it (a cache)
//! locks/                  per-key lock files
//! quarantine/             corrupt objects moved aside, for inspection
//! filecache.json          (path, size, mtime, ctime, inode) -> hash, so unchanged inputs are not rehashed
//! verified.json           object -> the stamp it had when its hash was last checked
//! store.lock              shared by runs, exclusive for gc
//! ```

mod action_index;
mod atomic;
mod filecache;
mod maintenance;
mod mapped;
mod records;
mod stat_at;
mod verified;

pub use atomic::{is_temp_name, sync_dir, write_atomic};
pub use filecache::{hash_file, now_ns, FileCache, FileStamp, TIMESTAMP_GRANULARITY_NS};
pub use maintenance::{FsckProblem, FsckReport, GcReport};
pub use records::*;

use std::fs::{self, File};
use std::io;
use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("store I/O error at {path}: {source}")]
    Io { path: PathBuf, source: io::Error },
    #[error("object {hash} is missing from the store")]
    Missing { hash: String },
    #[error("object {hash} is corrupt ({detail}); it was moved to {quarantined}")]
    Corrupt { hash: String, detail: String, quarantined: PathBuf },
    #[error("record {path} is unreadable: {detail}")]
    BadRecord { path: PathBuf, detail: String },
}

pub type Result<T> = std::result::Result<T, StoreError>;

/// One file of an artifact to be stored: bytes in memory, or a finished file on disk.
#[derive(Debug, Clone, Copy)]
pub enum Content<'a> {
    Bytes(&'a [u8]),
    File { path: &'a Path, hash: Option<&'a str> },
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> StoreError + '_ {
    move |source| StoreError::Io { path: path.to_path_buf(), source }
}

/// Hex blake3 of `bytes`.
pub fn hash_bytes(bytes: &[u8]) -> String {
    blake3::hash(bytes).to_hex().to_string()
}

/// The store's two stamp caches (see the layout above), named once for every reader and gc.
const VERIFIED_STAMPS_FILE: &str = "verified.json";
const FILE_CACHE_FILE: &str = "filecache.json";

/// A store's verification stamps and file cache, read without opening the store (nothing is
/// created or locked: both are hints that every use checks against a file's stamp), so that a
/// command can read them while it parses its pipeline file on a core that would otherwise wait,
/// and hand them over with [`Store::adopt_stamp_caches`].
pub struct StampCaches {
    root: PathBuf,
    verified: verified::VerifiedStamps,
    file_cache: FileCache,
}

impl StampCaches {
    /// Reads both caches of the store at `root` (missing or unreadable ones are empty).
    pub fn read(root: impl Into<PathBuf>) -> StampCaches {
        let root = root.into();
        // Side by side: two files, two parses.
        let (verified, file_cache) = std::thread::scope(|scope| {
            let verified = scope.spawn(|| verified::VerifiedStamps::load(root.join(VERIFIED_STAMPS_FILE)));
            let file_cache = FileCache::load(root.join(FILE_CACHE_FILE));
            (verified.join().expect("loading stamps never panics: a bad file is an empty cache"), file_cache)
        });
        StampCaches { root, verified, file_cache }
    }
}

#[derive(Clone)]
pub struct Store {
    root: PathBuf,
    /// Objects whose hash was checked, by the stamp they had then (`verified.json`): a cached
    /// result is trusted on a stat, and rehashed when the object's stamp moved.
    verified: std::sync::Arc<std::sync::OnceLock<verified::VerifiedStamps>>,
    /// The action records of one pipeline file's last run (`use_action_index`), checked by stamp.
    action_index: std::sync::Arc<std::sync::OnceLock<action_index::ActionIndex>>,
    /// The file cache, loaded beside the action index for the run that will ask for it.
    preloaded_file_cache: std::sync::Arc<std::sync::Mutex<Option<FileCache>>>,
    /// How many action records were read from their own files (the index saves these reads).
    action_files_read: std::sync::Arc<std::sync::atomic::AtomicUsize>,
    /// `objects/` and `actions/`, statted through open handles (see `stat_at.rs`).
    objects_dir: std::sync::Arc<stat_at::StatDir>,
    actions_dir: std::sync::Arc<stat_at::StatDir>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store").field("root", &self.root).finish()
    }
}

/// Held for the duration of a lock; the lock is released when dropped (or when the process dies).
/// `None` inside: a read-only store, where nothing can be written and no lock file created.
pub struct LockGuard {
    _file: Option<File>,
}

impl Store {
    /// Opens the store at `root`, creating its directories if needed (a read-only store that
    /// has them all opens too).
    pub fn open(root: impl Into<PathBuf>) -> Result<Store> {
        let root = root.into();
        for dir in ["objects", "actions", "captures", "runs", "locks", "quarantine"] {
            let path = root.join(dir);
            if !path.is_dir() {
                create_dir_durable(&path)?;
            }
        }
        Ok(Store {
            verified: Default::default(),
            action_index: Default::default(),
            preloaded_file_cache: Default::default(),
            action_files_read: Default::default(),
            objects_dir: std::sync::Arc::new(stat_at::StatDir::new(root.join("objects"))),
            actions_dir: std::sync::Arc::new(stat_at::StatDir::new(root.join("actions"))),
            root,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    pub fn object_path(&self, hash: &str) -> PathBuf {
        self.root.join("objects").join(sharded(hash).concat())
    }

    fn action_path(&self, key: &str) -> PathBuf {
        self.root.join("actions").join(format!("{}.json", sharded(key).concat()))
    }

    /// Stores `bytes` and returns its reference. An object already present is kept only once
    /// verified (its hash checked now, or its stamp unchanged since it last was): a corrupt one
    /// is quarantined and written anew, so a rerun heals the store instead of pointing at it.
    pub fn put_blob(&self, bytes: &[u8]) -> Result<ObjectRef> {
        let hash = hash_bytes(bytes);
        let reference = ObjectRef { hash, bytes: bytes.len() as u64 };
        match self.verify_object(&reference) {
            Ok(()) => return Ok(reference),
            Err(StoreError::Missing { .. } | StoreError::Corrupt { .. }) => {}
            Err(e) => return Err(e),
        }
        let path = self.object_path(&reference.hash);
        create_dir_durable(path.parent().unwrap())?;
        let started = filecache::now_ns();
        write_atomic(&path, bytes).map_err(io_err(&path))?;
        self.remember_verified(&path, &reference.hash, started);
        Ok(reference)
    }

    /// True when the object exists with the recorded size (a stat; see `verify_object`).
    pub fn blob_present(&self, reference: &ObjectRef) -> bool {
        fs::metadata(self.object_path(&reference.hash)).map(|m| m.len() == reference.bytes).unwrap_or(false)
    }

    fn verified_stamps(&self) -> &verified::VerifiedStamps {
        self.verified.get_or_init(|| verified::VerifiedStamps::load(self.root.join(VERIFIED_STAMPS_FILE)))
    }

    fn remember_verified(&self, path: &Path, hash: &str, hashed_at_ns: i128) {
        if let Ok(metadata) = fs::metadata(path) {
            self.verified_stamps().record(hash, FileStamp::of(&metadata), hashed_at_ns);
        }
    }

    /// Checks that an object is intact: a stat when its stamp is the one it had when last
    /// verified, else a rehash. A corrupt object is quarantined.
    pub fn verify_object(&self, reference: &ObjectRef) -> Result<()> {
        self.verify_stored(&reference.hash, reference.bytes)
    }

    /// [`verify_object`](Self::verify_object) of the object `hash` of `bytes` bytes.
    pub fn verify_stored(&self, hash: &str, bytes: u64) -> Result<()> {
        let stamp = match self.objects_dir.stamp(&sharded(hash)) {
            Ok(Some(stamp)) => stamp,
            Ok(None) => return Err(StoreError::Missing { hash: hash.to_string() }),
            Err(e) => return Err(io_err(&self.object_path(hash))(e)),
        };
        if stamp.size != bytes {
            let detail = format!("{} bytes, expected {}", stamp.size, bytes);
            return Err(self.quarantine(hash, detail));
        }
        if self.verified_stamps().is_verified(hash, stamp) {
            return Ok(());
        }
        let path = self.object_path(hash);
        let started = filecache::now_ns();
        let actual = hash_file(&path).map_err(io_err(&path))?;
        if actual != hash {
            return Err(self.quarantine(hash, format!("content hashes to {actual}")));
        }
        self.verified_stamps().record(hash, stamp, started);
        Ok(())
    }

    /// Writes the stamp caches learned in this process: verification stamps and the action index
    /// (a read-only store keeps its old ones: they only save rehashing and reads).
    pub fn save_stamp_caches(&self) {
        if let Some(cache) = self.verified.get() {
            let _ = cache.save();
        }
        if let Some(index) = self.action_index.get() {
            let _ = index.save();
        }
    }

    /// Reads an object and checks its size and hash. A corrupt object is moved to quarantine so
    /// that it is never used again and the producing stage can be recomputed.
    pub fn get_blob(&self, reference: &ObjectRef) -> Result<Vec<u8>> {
        let path = self.object_path(&reference.hash);
        let started = filecache::now_ns();
        let bytes = match fs::read(&path) {
            Ok(bytes) => bytes,
            Err(e) if e.kind() == io::ErrorKind::NotFound => {
                return Err(StoreError::Missing { hash: reference.hash.clone() })
            }
            Err(e) => return Err(io_err(&path)(e)),
        };
        if bytes.len() as u64 != reference.bytes {
            let detail = format!("{} bytes, expected {}", bytes.len(), reference.bytes);
            return Err(self.quarantine(&reference.hash, detail));
        }
        let actual = hash_bytes(&bytes);
        if actual != reference.hash {
            return Err(self.quarantine(&reference.hash, format!("content hashes to {actual}")));
        }
        self.remember_verified(&path, &actual, started);
        Ok(bytes)
    }

    /// Opens an object for reading in place (to be memory-mapped) after checking it as
    /// `verify_object` does: a stat when it is unchanged since it was last verified, else a
    /// rehash that streams the file instead of reading it whole.
    pub fn open_blob(&self, reference: &ObjectRef) -> Result<File> {
        self.verify_object(reference)?;
        let path = self.object_path(&reference.hash);
        File::open(&path).map_err(|e| match e.kind() {
            io::ErrorKind::NotFound => StoreError::Missing { hash: reference.hash.clone() },
            _ => io_err(&path)(e),
        })
    }

    /// Moves a corrupt object aside and returns the error that reports it.
    pub fn quarantine(&self, hash: &str, detail: String) -> StoreError {
        let from = self.object_path(hash);
        let to = self.root.join("quarantine").join(hash);
        let _ = fs::rename(&from, &to);
        StoreError::Corrupt { hash: hash.to_string(), detail, quarantined: to }
    }

    /// Stores the files of one artifact and the tree that names them (borrowed: an output is
    /// never copied to be stored; a file streamed to disk is moved in, not read).
    pub fn put_tree<'a>(
        &self,
        artifact_type: &str,
        files: impl IntoIterator<Item = (&'a String, Content<'a>)>,
    ) -> Result<(ObjectRef, Tree)> {
        let files: Vec<(&String, Content)> = files.into_iter().collect();
        let mut tree = Tree { artifact_type: artifact_type.to_string(), files: Default::default() };
        for ((name, _), reference) in files.iter().zip(self.put_contents(&files)?) {
            tree.files.insert((*name).clone(), reference);
        }
        Ok((self.put_blob(&tree_bytes(&tree))?, tree))
    }

    /// Stores every file of an artifact, several at once: each store waits on its fsyncs (file
    /// and directory), which the file system's journal commits together, so a capture of
    /// hundreds of frames is not stored one fsync after another. The references come back in
    /// the files' order, and the first error in that order is the one returned.
    fn put_contents(&self, files: &[(&String, Content)]) -> Result<Vec<ObjectRef>> {
        // Waiting on the disk, not the CPU: more writers than cores.
        const WRITERS: usize = 8;
        let put = |content: &Content| match *content {
            Content::Bytes(bytes) => self.put_blob(bytes),
            Content::File { path, hash } => self.put_file(path, hash),
        };
        if files.len() < 2 {
            return files.iter().map(|(_, content)| put(content)).collect();
        }
        let next = std::sync::atomic::AtomicUsize::new(0);
        let results: Vec<std::sync::OnceLock<Result<ObjectRef>>> = files.iter().map(|_| Default::default()).collect();
        std::thread::scope(|scope| {
            for _ in 0..WRITERS.min(files.len()) {
                scope.spawn(|| loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    let Some((_, content)) = files.get(i) else { break };
                    let _ = results[i].set(put(content));
                });
            }
        });
        results.into_iter().map(|r| r.into_inner().expect("every file was stored by a writer")).collect()
    }

    /// Where streamed outputs are written before they are moved into `objects/` (the same file
    /// system, so the move is a rename). Leftovers of a crash carry the temporary-name prefix and
    /// are removed by `gc`.
    pub fn temp_dir(&self) -> Result<PathBuf> {
        let dir = self.root.join("tmp");
        if !dir.is_dir() {
            create_dir_durable(&dir)?;
        }
        Ok(dir)
    }

    /// Moves a finished file into the store as an object (`hash`: its blake3 when the writer
    /// computed it while writing; otherwise it is hashed here). The file is made durable before
    /// the rename; an intact object already present is kept and the file left to its owner.
    pub fn put_file(&self, path: &Path, hash: Option<&str>) -> Result<ObjectRef> {
        let hash = match hash {
            Some(hash) => hash.to_string(),
            None => hash_file(path).map_err(io_err(path))?,
        };
        let bytes = fs::metadata(path).map_err(io_err(path))?.len();
        let reference = ObjectRef { hash, bytes };
        match self.verify_object(&reference) {
            Ok(()) => return Ok(reference),
            Err(StoreError::Missing { .. } | StoreError::Corrupt { .. }) => {}
            Err(e) => return Err(e),
        }
        let target = self.object_path(&reference.hash);
        let dir = target.parent().unwrap();
        create_dir_durable(dir)?;
        let started = filecache::now_ns();
        File::open(path).and_then(|f| f.sync_all()).map_err(io_err(path))?;
        match fs::rename(path, &target) {
            Ok(()) => {}
            // Not on the store's file system (a stage run outside the engine): copy, atomically.
            Err(e) if e.raw_os_error() == Some(libc::EXDEV) => {
                let temp = atomic::temp_path(dir);
                let copied = fs::copy(path, &temp)
                    .and_then(|_| File::open(&temp)?.sync_all())
                    .and_then(|_| fs::rename(&temp, &target));
                if let Err(e) = copied {
                    let _ = fs::remove_file(&temp);
                    return Err(io_err(&target)(e));
                }
            }
            Err(e) => return Err(io_err(&target)(e)),
        }
        sync_dir(dir).map_err(io_err(dir))?;
        self.remember_verified(&target, &reference.hash, started);
        Ok(reference)
    }

    /// Verifies every object of an action's outputs, trees and files (stats for objects verified
    /// before and unchanged since; see `verify_object`). Records from before `output_files`
    /// existed read their trees.
    pub fn verify_outputs(&self, record: &ActionRecord) -> Result<()> {
        for (port, tree) in &record.outputs {
            self.verify_object(tree)?;
            let read;
            let files = match record.output_files.get(port) {
                Some(files) => files,
                None => {
                    read = self.get_tree(tree)?.files;
                    &read
                }
            };
            for file in files.values() {
                self.verify_object(file)?;
            }
        }
        Ok(())
    }

    pub fn get_tree(&self, reference: &ObjectRef) -> Result<Tree> {
        let bytes = self.get_blob(reference)?;
        serde_json::from_slice(&bytes).map_err(|e| StoreError::BadRecord {
            path: self.object_path(&reference.hash),
            detail: format!("not a tree: {e}"),
        })
    }

    /// True when a tree and every file it names are present with their recorded sizes.
    pub fn tree_present(&self, reference: &ObjectRef) -> bool {
        if !self.blob_present(reference) {
            return false;
        }
        match fs::read(self.object_path(&reference.hash)) {
            Ok(bytes) => match serde_json::from_slice::<Tree>(&bytes) {
                Ok(tree) => tree.files.values().all(|f| self.blob_present(f)),
                Err(_) => false,
            },
            Err(_) => false,
        }
    }

    pub fn put_action(&self, record: &ActionRecord) -> Result<()> {
        let path = self.action_path(&record.key);
        write_json(&path, record)
    }

    /// Serves action records through the index named `id` (one per pipeline file and run
    /// subset) for the rest of this process; `save_stamp_caches` writes it back.
    ///
    /// A run consults three independent stamp caches (this index, the verification stamps and
    /// the file cache); they are loaded side by side here, as the run will need all three.
    pub fn use_action_index(&self, id: &str) {
        let name = format!("{}.jsonl", &hash_bytes(id.as_bytes())[..32]);
        let path = self.root.join("action-index").join(name);
        std::thread::scope(|scope| {
            scope.spawn(|| self.preload_stamp_caches());
            let _ = self.action_index.set(action_index::ActionIndex::load(path));
        });
    }

    /// Takes stamp caches read before the store was opened, when they were read from this
    /// store (`false`, and nothing taken, for another directory).
    pub fn adopt_stamp_caches(&self, caches: StampCaches) -> bool {
        if caches.root != self.root {
            return false;
        }
        let _ = self.verified.set(caches.verified);
        let mut slot = self.preloaded_file_cache.lock().unwrap();
        if slot.is_none() {
            *slot = Some(caches.file_cache);
        }
        true
    }

    /// Loads the verification stamps and the file cache side by side, unless loaded already.
    pub fn preload_stamp_caches(&self) {
        if self.verified.get().is_some() && self.preloaded_file_cache.lock().unwrap().is_some() {
            return;
        }
        self.adopt_stamp_caches(StampCaches::read(&self.root));
    }

    /// The action record of `key`: from the index when it holds the record for the file's
    /// current stamp (a stat), else read from its file.
    pub fn get_action(&self, key: &str) -> Result<Option<ActionRecord>> {
        Ok(self.get_action_proven(key)?.map(|(record, _)| record))
    }

    /// [`get_action`](Self::get_action), with the record file's stamp when it proves the
    /// content: the file was read under that stamp a full tick after its last change, so any
    /// later change gives it another stamp (the file cache's rule). `None` for a racy read.
    pub fn get_action_proven(&self, key: &str) -> Result<Option<(ActionRecord, Option<FileStamp>)>> {
        let path = self.action_path(key);
        let Some(index) = self.action_index.get() else {
            self.action_files_read.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
            return Ok(read_json_opt(&path)?.map(|record| (record, None)));
        };
        match self.action_stamp(key)? {
            Some(stamp) => {
                // The index serves an entry only when it is trusted for this very stamp.
                if let Some(record) = index.lookup(key, stamp) {
                    return Ok(Some((record, Some(stamp))));
                }
            }
            None => return Ok(None),
        }
        let started = filecache::now_ns();
        let mut file = match File::open(&path) {
            Ok(file) => file,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(io_err(&path)(e)),
        };
        // The stamp of the file actually read (it may have been replaced since the stat).
        let stamp = FileStamp::of(&file.metadata().map_err(io_err(&path))?);
        let mut bytes = vec![];
        io::Read::read_to_end(&mut file, &mut bytes).map_err(io_err(&path))?;
        self.action_files_read.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let record: ActionRecord = serde_json::from_slice(&bytes)
            .map_err(|e| StoreError::BadRecord { path: path.clone(), detail: e.to_string() })?;
        index.learn(key, stamp, started, &bytes);
        let proven = stamp.settled_at(started).then_some(stamp);
        Ok(Some((record, proven)))
    }

    /// The current stamp of `key`'s action record file (`None`: there is none).
    pub fn action_stamp(&self, key: &str) -> Result<Option<FileStamp>> {
        let [shard, slash, rest] = sharded(key);
        // The path is built only for an error: the no-op check calls this for every stage.
        self.actions_dir.stamp(&[shard, slash, rest, ".json"]).map_err(|e| io_err(&self.action_path(key))(e))
    }

    /// How many action records this process read from their own files (not from the index).
    pub fn action_files_read(&self) -> usize {
        self.action_files_read.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn capture_dir(&self, key: &str) -> PathBuf {
        self.root.join("captures").join(key)
    }

    /// Appends a capture of a source stage; earlier captures are kept.
    pub fn add_capture(&self, action: ActionRecord) -> Result<CaptureRecord> {
        let dir = self.capture_dir(&action.key);
        create_dir_durable(&dir)?;
        let sequence = self.capture_sequences(&action.key)?.last().map_or(0, |s| s + 1);
        let record = CaptureRecord { sequence, action };
        write_json(&dir.join(format!("{sequence:06}.json")), &record)?;
        Ok(record)
    }

    fn capture_sequences(&self, key: &str) -> Result<Vec<u64>> {
        let dir = self.capture_dir(key);
        let mut sequences: Vec<u64> = match fs::read_dir(&dir) {
            Ok(entries) => entries
                .filter_map(|e| e.ok())
                .filter_map(|e| e.file_name().to_str()?.strip_suffix(".json")?.parse().ok())
                .collect(),
            Err(e) if e.kind() == io::ErrorKind::NotFound => vec![],
            Err(e) => return Err(io_err(&dir)(e)),
        };
        sequences.sort_unstable();
        Ok(sequences)
    }

    /// The most recent capture for a source key.
    pub fn latest_capture(&self, key: &str) -> Result<Option<CaptureRecord>> {
        match self.capture_sequences(key)?.last() {
            Some(seq) => read_json_opt(&self.capture_dir(key).join(format!("{seq:06}.json"))),
            None => Ok(None),
        }
    }

    /// [`latest_capture`](Self::latest_capture), with the stamp of the key's capture directory
    /// when it proves the answer: taken before the listing, a full tick after the directory's
    /// last change, so a capture appended or moved aside since gives it another stamp (captures
    /// are written by renaming into the directory, which changes it).
    pub fn latest_capture_proven(&self, key: &str) -> Result<Option<(CaptureRecord, Option<FileStamp>)>> {
        let before = filecache::now_ns();
        let stamp = self.capture_dir_stamp(key)?;
        let proven = stamp.filter(|s| s.settled_at(before));
        Ok(self.latest_capture(key)?.map(|capture| (capture, proven)))
    }

    /// The current stamp of a source key's capture directory (`None`: it has no captures).
    pub fn capture_dir_stamp(&self, key: &str) -> Result<Option<FileStamp>> {
        stamp_of(&self.capture_dir(key))
    }

    /// Every capture of every source stage.
    pub fn all_captures(&self) -> Result<Vec<CaptureRecord>> {
        let mut out = vec![];
        for key in list_dir_names(&self.root.join("captures"))? {
            for seq in self.capture_sequences(&key)? {
                if let Some(r) = read_json_opt(&self.capture_dir(&key).join(format!("{seq:06}.json")))? {
                    out.push(r);
                }
            }
        }
        Ok(out)
    }

    /// Removes every capture of a source key from the roots (objects go at the next gc).
    pub fn unpin_captures(&self, key: &str) -> Result<usize> {
        let sequences = self.capture_sequences(key)?;
        let dir = self.capture_dir(key);
        fs::remove_dir_all(&dir).map_err(io_err(&dir))?;
        Ok(sequences.len())
    }

    fn run_path(&self, run_id: &str) -> PathBuf {
        self.root.join("runs").join(format!("{run_id}.json"))
    }

    pub fn put_run(&self, run_id: &str, record: &RunRecord) -> Result<()> {
        write_json(&self.run_path(run_id), record)
    }

    /// Writes a run record unless the stored one has the same bytes (a no-op run writes nothing,
    /// so it also works on a read-only store).
    pub fn put_run_if_changed(&self, run_id: &str, record: &RunRecord) -> Result<()> {
        let path = self.run_path(run_id);
        if File::open(&path).is_ok_and(|old| same_bytes(old, record)) {
            return Ok(());
        }
        let bytes = serde_json::to_vec(record).expect("records always serialize");
        create_dir_durable(path.parent().unwrap())?;
        write_atomic(&path, &bytes).map_err(io_err(&path))
    }

    pub fn get_run(&self, run_id: &str) -> Result<Option<RunRecord>> {
        read_json_opt(&self.run_path(run_id))
    }

    /// The current stamp of a run record's file.
    pub fn run_record_stamp(&self, run_id: &str) -> Result<Option<FileStamp>> {
        stamp_of(&self.run_path(run_id))
    }

    fn run_stamp_path(&self, run_id: &str) -> PathBuf {
        self.root.join("run-stamps").join(format!("{run_id}.jsonl"))
    }

    /// A run's stamp (what the engine's `run_stamp` module wrote), open for reading, if any.
    pub fn open_run_stamp(&self, run_id: &str) -> Option<File> {
        File::open(self.run_stamp_path(run_id)).ok()
    }

    /// Writes a run's stamp atomically (a read-only store simply keeps none: it is a cache).
    pub fn put_run_stamp(&self, run_id: &str, bytes: &[u8]) -> Result<()> {
        let path = self.run_stamp_path(run_id);
        create_dir_durable(path.parent().unwrap())?;
        write_atomic(&path, bytes).map_err(io_err(&path))
    }

    /// Removes a run's stamp (a run that did not end with every stage up to date leaves none).
    pub fn remove_run_stamp(&self, run_id: &str) {
        let _ = fs::remove_file(self.run_stamp_path(run_id));
    }

    pub fn all_runs(&self) -> Result<Vec<RunRecord>> {
        let mut out = vec![];
        for name in list_dir_names(&self.root.join("runs"))? {
            if let Some(id) = name.strip_suffix(".json") {
                out.extend(self.get_run(id)?);
            }
        }
        Ok(out)
    }

    /// Blocks until this process holds the lock of `key`, so a stage is never computed twice at
    /// the same time, by threads or by processes.
    pub fn lock_key(&self, key: &str) -> Result<LockGuard> {
        self.lock_file(&self.root.join("locks").join(key), true)
    }

    /// Held (shared) by every run; gc takes it exclusively, so gc never races a run.
    pub fn lock_store(&self, exclusive: bool) -> Result<LockGuard> {
        self.lock_file(&self.root.join("store.lock"), exclusive)
    }

    fn lock_file(&self, path: &Path, exclusive: bool) -> Result<LockGuard> {
        let file = match fs::OpenOptions::new().create(true).truncate(false).write(true).open(path) {
            Ok(file) => file,
            // A shared lock needs no write access: a read-only store is read under the lock file
            // it has, or, without one, unlocked (nothing can collect a read-only store meanwhile).
            Err(e) if !exclusive && is_read_only(&e) => match File::open(path) {
                Ok(file) => file,
                Err(_) => return Ok(LockGuard { _file: None }),
            },
            Err(e) => return Err(io_err(path)(e)),
        };
        if exclusive { file.lock() } else { file.lock_shared() }.map_err(io_err(path))?;
        Ok(LockGuard { _file: Some(file) })
    }

    /// The file cache (`filecache.json`): the one `use_action_index` loaded, else read now.
    pub fn file_cache(&self) -> FileCache {
        self.preloaded_file_cache.lock().unwrap().take().unwrap_or_else(|| self.load_file_cache())
    }

    /// Hands a file cache back for the next [`file_cache`](Self::file_cache) (what it learned
    /// is kept, and saved by whoever takes it last).
    pub fn keep_file_cache(&self, cache: FileCache) {
        *self.preloaded_file_cache.lock().unwrap() = Some(cache);
    }

    fn load_file_cache(&self) -> FileCache {
        FileCache::load(self.root.join(FILE_CACHE_FILE))
    }
}

/// The canonical bytes of a tree (serde_json writes struct fields in declaration order and
/// BTreeMap keys sorted, so equal trees give equal bytes).
pub fn tree_bytes(tree: &Tree) -> Vec<u8> {
    serde_json::to_vec(tree).expect("trees always serialize")
}

/// True for the errors a write to a read-only store gives.
pub fn is_read_only(e: &io::Error) -> bool {
    e.kind() == io::ErrorKind::PermissionDenied || e.raw_os_error() == Some(libc::EROFS)
}

/// Creates a directory (and its missing parents) so that it survives a crash: each new
/// directory's parent is fsynced after it is made, or a power loss can forget an entry that
/// records already point into.
pub fn create_dir_durable(dir: &Path) -> Result<()> {
    if dir.as_os_str().is_empty() || dir.is_dir() {
        return Ok(());
    }
    if let Some(parent) = dir.parent() {
        create_dir_durable(parent)?;
    }
    match fs::create_dir(dir) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::AlreadyExists && dir.is_dir() => return Ok(()),
        Err(e) => return Err(io_err(dir)(e)),
    }
    let parent = dir.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    sync_dir(parent).map_err(io_err(parent))
}

/// True when `value` serializes to exactly the bytes of `old`, compared as they are made (the
/// no-op check's run record is a megabyte at 2,000 stages: neither copy is held whole).
fn same_bytes(old: File, value: &impl serde::Serialize) -> bool {
    struct Compare<R> {
        old: R,
        buffer: Vec<u8>,
    }
    impl<R: io::Read> io::Write for Compare<R> {
        fn write(&mut self, new: &[u8]) -> io::Result<usize> {
            self.buffer.resize(new.len(), 0);
            self.old.read_exact(&mut self.buffer)?;
            if self.buffer != new {
                // Stops the serializer at the first difference.
                return Err(io::Error::other("differs"));
            }
            Ok(new.len())
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }
    let mut compare = Compare { old: io::BufReader::new(old), buffer: vec![] };
    let mut writer = io::BufWriter::with_capacity(1 << 16, &mut compare);
    if serde_json::to_writer(&mut writer, value).is_err() || io::Write::flush(&mut writer).is_err() {
        return false;
    }
    drop(writer);
    // The same prefix is not enough: the old file must end there too.
    matches!(io::Read::read(&mut compare.old, &mut [0u8; 1]), Ok(0))
}

fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<()> {
    let dir = path.parent().unwrap();
    create_dir_durable(dir)?;
    let bytes = serde_json::to_vec(value).expect("records always serialize");
    write_atomic(path, &bytes).map_err(io_err(path))
}

fn read_json_opt<T: serde::de::DeserializeOwned>(path: &Path) -> Result<Option<T>> {
    match fs::read(path) {
        Ok(bytes) => serde_json::from_slice(&bytes)
            .map(Some)
            .map_err(|e| StoreError::BadRecord { path: path.to_path_buf(), detail: e.to_string() }),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io_err(path)(e)),
    }
}

/// `ab/cdef…`: objects and action records are kept in a directory per first two characters of
/// their name (a hash), the parts as `object_path`, `action_path` and the handle stats join them.
fn sharded(name: &str) -> [&str; 3] {
    [&name[..2], "/", &name[2..]]
}

/// A path's stamp, `None` when it does not exist.
fn stamp_of(path: &Path) -> Result<Option<FileStamp>> {
    FileStamp::of_path(path).map_err(io_err(path))
}

fn list_dir_names(dir: &Path) -> Result<Vec<String>> {
    match fs::read_dir(dir) {
        Ok(entries) => {
            let mut names: Vec<String> = entries
                .filter_map(|e| e.ok())
                .filter_map(|e| e.file_name().into_string().ok())
                .filter(|n| !is_temp_name(n))
                .collect();
            names.sort();
            Ok(names)
        }
        Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(vec![]),
        Err(e) => Err(io_err(dir)(e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_tree_stored_by_several_writers_is_the_tree_stored_by_one() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        // 40 files, some with equal content (one object, stored by two writers at once).
        let names: Vec<String> = (0..40).map(|i| format!("frame{i:03}.png")).collect();
        let bodies: Vec<Vec<u8>> = (0..40).map(|i| format!("content {}", i % 25).into_bytes()).collect();
        let files = names.iter().zip(&bodies).map(|(n, b)| (n, Content::Bytes(b)));
        let (reference, tree) = store.put_tree("frames", files).unwrap();
        for (name, body) in names.iter().zip(&bodies) {
            assert_eq!(tree.files[name], ObjectRef { hash: hash_bytes(body), bytes: body.len() as u64 });
            assert_eq!(&store.get_blob(&tree.files[name]).unwrap(), body);
        }
        assert_eq!(reference.hash, hash_bytes(&tree_bytes(&tree)));
        assert_eq!(store.object_files().unwrap().len(), 26, "25 distinct files and the tree");
        // The first failure in the files' order is the one reported.
        let missing = [dir.path().join("gone-a"), dir.path().join("gone-b")];
        let files = [
            (&names[0], Content::Bytes(b"fine")),
            (&names[1], Content::File { path: &missing[0], hash: None }),
            (&names[2], Content::File { path: &missing[1], hash: None }),
        ];
        let error = store.put_tree("frames", files.iter().map(|(n, c)| (*n, *c))).unwrap_err().to_string();
        assert!(error.contains("gone-a"), "{error}");
    }

    #[test]
    fn a_finished_file_is_moved_in_by_its_hash_and_a_present_one_is_kept() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path().join("store")).unwrap();
        let write = |bytes: &[u8]| {
            let path = store.temp_dir().unwrap().join(".tmp-test");
            std::fs::write(&path, bytes).unwrap();
            path
        };
        let path = write(b"streamed");
        let reference = store.put_file(&path, None).unwrap();
        assert_eq!(reference, ObjectRef { hash: hash_bytes(b"streamed"), bytes: 8 });
        assert!(!path.exists(), "moved, not copied");
        assert_eq!(store.get_blob(&reference).unwrap(), b"streamed");
        // Already present and intact: kept, the new file left to its owner.
        let again = write(b"streamed");
        assert_eq!(store.put_file(&again, Some(&reference.hash)).unwrap(), reference);
        assert!(again.exists());
        // Present but corrupt: replaced by the new file.
        std::fs::write(store.object_path(&reference.hash), b"streamex").unwrap();
        assert_eq!(store.put_file(&again, None).unwrap(), reference);
        assert_eq!(store.get_blob(&reference).unwrap(), b"streamed");
    }

    #[test]
    fn blob_roundtrip_and_corruption_is_quarantined() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let r = store.put_blob(b"hello").unwrap();
        assert_eq!(r.hash, blake3::hash(b"hello").to_hex().to_string());
        assert_eq!(store.get_blob(&r).unwrap(), b"hello");
        fs::write(store.object_path(&r.hash), b"jello").unwrap();
        match store.get_blob(&r) {
            Err(StoreError::Corrupt { .. }) => {}
            other => panic!("expected corrupt, got {other:?}"),
        }
        assert!(!store.blob_present(&r), "a corrupt object must leave the object directory");
        assert!(matches!(store.get_blob(&r), Err(StoreError::Missing { .. })));
    }

    #[test]
    fn a_run_record_is_written_only_when_its_bytes_change() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let mut record = RunRecord { pipeline_file: "p.toml".into(), stages: Default::default() };
        store.put_run_if_changed("r", &record).unwrap();
        let path = store.run_path("r");
        let stamp = || FileStamp::of(&fs::metadata(&path).unwrap());
        let written = stamp();
        store.put_run_if_changed("r", &record).unwrap();
        assert_eq!(stamp(), written, "the same bytes: not written again");
        // A longer old file with the same prefix is a change, and so is a shorter one.
        fs::write(&path, [serde_json::to_vec(&record).unwrap(), b" ".to_vec()].concat()).unwrap();
        store.put_run_if_changed("r", &record).unwrap();
        assert_eq!(fs::read(&path).unwrap(), serde_json::to_vec(&record).unwrap());
        record.pipeline_file = "q.toml".into();
        store.put_run_if_changed("r", &record).unwrap();
        assert_eq!(store.get_run("r").unwrap().unwrap(), record);
        fs::write(&path, b"{").unwrap();
        store.put_run_if_changed("r", &record).unwrap();
        assert_eq!(store.get_run("r").unwrap().unwrap(), record);
    }

    #[test]
    fn captures_are_appended_not_replaced() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let mut action = sample_action("k".repeat(64));
        store.add_capture(action.clone()).unwrap();
        action.stage = "second".into();
        let second = store.add_capture(action).unwrap();
        assert_eq!(second.sequence, 1);
        assert_eq!(store.all_captures().unwrap().len(), 2);
        assert_eq!(store.latest_capture(&"k".repeat(64)).unwrap().unwrap().action.stage, "second");
    }

    #[test]
    fn stamp_caches_read_before_a_store_opens_are_taken_only_by_that_store() {
        let dir = tempfile::tempdir().unwrap();
        let (root, other_root) = (dir.path().join("store"), dir.path().join("other"));
        let file = dir.path().join("input.txt");
        let stamp = FileStamp { size: 1, mtime_ns: 1_000, ctime_ns: 1_000, inode: 7 };
        let hash = "ab".repeat(32);
        let seeding = Store::open(&root).unwrap().file_cache();
        seeding.insert(&file, stamp, hash.clone(), 1_000 + 10 * TIMESTAMP_GRANULARITY_NS);
        seeding.save().unwrap();

        let other = Store::open(&other_root).unwrap();
        assert!(!other.adopt_stamp_caches(StampCaches::read(&root)));
        assert_eq!(other.file_cache().lookup(&file, stamp), None, "another store's cache is not taken");

        let own = Store::open(&root).unwrap();
        let read_before = StampCaches::read(&root);
        // Emptied after the read: what the store serves is what was read, not a second load.
        fs::write(root.join("filecache.json"), b"{}").unwrap();
        assert!(own.adopt_stamp_caches(read_before));
        own.preload_stamp_caches();
        assert_eq!(own.file_cache().lookup(&file, stamp), Some(hash));
    }

    #[test]
    fn the_action_index_serves_a_record_by_its_stamp_and_never_a_rewritten_or_removed_one() {
        let dir = tempfile::tempdir().unwrap();
        let key = "ab".repeat(32);
        let record = sample_action(key.clone());
        Store::open(dir.path()).unwrap().put_action(&record).unwrap();
        // A record is trusted by its stamp only once it is a tick old, as a user's records are.
        std::thread::sleep(std::time::Duration::from_nanos(TIMESTAMP_GRANULARITY_NS as u64 + 100_000_000));
        let first = Store::open(dir.path()).unwrap();
        first.use_action_index("p.toml");
        assert_eq!(first.get_action(&key).unwrap(), Some(record.clone()));
        assert_eq!(first.action_files_read(), 1, "nothing indexed yet: read from its file");
        first.save_stamp_caches();

        let second = Store::open(dir.path()).unwrap();
        second.use_action_index("p.toml");
        assert_eq!(second.get_action(&key).unwrap(), Some(record.clone()));
        assert_eq!(second.action_files_read(), 0, "served from the index, by a stat");
        // Rewritten (a `--force`, another process): read again, never the stale entry.
        let mut rewritten = record.clone();
        rewritten.stage = "rewritten".into();
        second.put_action(&rewritten).unwrap();
        assert_eq!(second.get_action(&key).unwrap().unwrap().stage, "rewritten");
        assert_eq!(second.action_files_read(), 1);
        // Removed: missing, whatever the index holds.
        fs::remove_file(second.action_path(&key)).unwrap();
        assert_eq!(second.get_action(&key).unwrap(), None);

        // An unreadable index is no index; gc removes the indexes with the records they cache.
        let index_dir = dir.path().join("action-index");
        for entry in fs::read_dir(&index_dir).unwrap() {
            fs::write(entry.unwrap().path(), b"{not json").unwrap();
        }
        second.put_action(&record).unwrap();
        let third = Store::open(dir.path()).unwrap();
        third.use_action_index("p.toml");
        assert_eq!(third.get_action(&key).unwrap(), Some(record));
        assert_eq!(third.action_files_read(), 1);
        third.gc().unwrap();
        assert!(!index_dir.exists());
    }

    pub(crate) fn sample_action(key: String) -> ActionRecord {
        ActionRecord {
            key,
            stage: "s".into(),
            kind: "k".into(),
            kind_version: 1,
            params: serde_json::json!({}),
            inputs: vec![],
            outputs: Default::default(),
            output_bytes: Default::default(),
            output_files: Default::default(),
            metrics: Default::default(),
            warnings: vec![],
            code: None,
            content: None,
            provenance: Provenance {
                pipeline_file: "p.toml".into(),
                pipeline_hash: "0".into(),
                tool_version: "0".into(),
                start_unix: 0.0,
                end_unix: 0.0,
                wall_seconds: 0.0,
                cpu_seconds: 0.0,
                host: "h".into(),
            },
        }
    }
}
