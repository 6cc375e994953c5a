//! Whole-store checks and garbage collection.

use crate::{hash_file, is_temp_name, list_dir_names, ObjectRef, Result, Store, Tree};
use std::collections::BTreeSet;
use std::fs;
use std::path::PathBuf;

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FsckProblem {
    /// An object whose bytes do not hash to its name.
    Corrupt { hash: String, path: PathBuf },
    /// A record names an object the store does not have.
    Missing { hash: String, referenced_by: String },
    /// A record that cannot be parsed (truncated, or not a record).
    BadRecord { path: PathBuf, detail: String },
}

#[derive(Debug, Default)]
pub struct FsckReport {
    pub objects_checked: usize,
    pub bytes_checked: u64,
    pub problems: Vec<FsckProblem>,
    /// What `--repair` did, one line each.
    pub repairs: Vec<String>,
    /// Captures whose objects are gone: they cannot be recomputed, only captured again.
    pub lost_captures: Vec<String>,
}

#[derive(Debug, Default)]
pub struct GcReport {
    pub objects_removed: usize,
    pub bytes_removed: u64,
    pub objects_kept: usize,
    pub actions_removed: usize,
    pub temp_files_removed: usize,
    pub lock_files_removed: usize,
    /// Records that could not be read; they were skipped.
    pub bad_records: Vec<(PathBuf, String)>,
    /// True when objects were kept because a capture record was unreadable (its objects cannot
    /// be told apart from garbage, and a capture must never be lost).
    pub objects_kept_for_bad_capture: bool,
    /// Verification stamps of objects no longer in the store.
    pub stamps_removed: usize,
    /// File-cache entries of files that are gone or changed since they were hashed.
    pub file_cache_entries_removed: usize,
}

/// Who refers to a set of objects.
#[derive(Debug, Clone, PartialEq)]
enum Owner {
    Action(PathBuf, String),
    Capture(PathBuf, String),
    /// A run record's stage: (record path, pipeline file, stage).
    Run(PathBuf, String, String),
}

impl Owner {
    fn describe(&self) -> String {
        match self {
            Owner::Action(_, stage) => format!("action of stage '{stage}'"),
            Owner::Capture(_, stage) => format!("capture of stage '{stage}'"),
            Owner::Run(_, file, stage) => format!("last run of {file} stage '{stage}'"),
        }
    }
}

struct References {
    owners: Vec<(Owner, Vec<ObjectRef>)>,
    bad: Vec<(PathBuf, String)>,
    bad_captures: usize,
}

impl Store {
    /// Rehashes every object and checks that every record's objects exist. Unreadable records
    /// are reported and skipped. With `repair`: corrupt objects go to quarantine, action records
    /// that name a missing or corrupt object are removed (the next run recomputes them),
    /// unreadable records are moved to `quarantine/records/`; lost captures are listed.
    pub fn fsck(&self, repair: bool) -> Result<FsckReport> {
        let mut report = FsckReport::default();
        let mut corrupt = BTreeSet::new();
        for (hash, path) in self.object_files()? {
            report.objects_checked += 1;
            let actual = match hash_file(&path) {
                Ok(actual) => actual,
                Err(e) => format!("unreadable: {e}"),
            };
            report.bytes_checked += fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            if actual != hash {
                report.problems.push(FsckProblem::Corrupt { hash: hash.clone(), path });
                if repair {
                    self.quarantine(&hash, "fsck --repair".into());
                    report.repairs.push(format!("moved corrupt object {hash} to quarantine/"));
                }
                corrupt.insert(hash);
            }
        }
        let references = self.references()?;
        for (path, detail) in &references.bad {
            report.problems.push(FsckProblem::BadRecord { path: path.clone(), detail: detail.clone() });
            if repair {
                let to = self.quarantine_record(path);
                report.repairs.push(format!("moved unreadable record {} to {}", path.display(), to.display()));
            }
        }
        for (owner, outputs) in &references.owners {
            let before = report.problems.len();
            for output in outputs {
                self.check_reference(output, &owner.describe(), &corrupt, &mut report.problems);
            }
            let broken = report.problems.len() > before || outputs.iter().any(|o| self.touches(o, &corrupt));
            if !broken {
                continue;
            }
            match owner {
                Owner::Action(path, stage) if repair => {
                    fs::remove_file(path).map_err(crate::io_err(path))?;
                    report
                        .repairs
                        .push(format!("removed the action record of stage '{stage}': the next run recomputes it"));
                }
                Owner::Run(path, file, stage) if repair => {
                    self.forget_run_stage(path, stage)?;
                    report.repairs.push(format!(
                        "dropped stage '{stage}' from the last run of {file}: the next run records it again"
                    ));
                }
                Owner::Capture(_, stage) => report.lost_captures.push(stage.clone()),
                _ => {}
            }
        }
        Ok(report)
    }

    fn forget_run_stage(&self, path: &std::path::Path, stage: &str) -> Result<()> {
        let Ok(mut record) = read_record::<crate::RunRecord>(path) else { return Ok(()) };
        record.stages.remove(stage);
        let bytes = serde_json::to_vec(&record).expect("records serialize");
        crate::write_atomic(path, &bytes).map_err(crate::io_err(path))
    }

    fn quarantine_record(&self, path: &std::path::Path) -> PathBuf {
        let dir = self.root.join("quarantine").join("records");
        let _ = fs::create_dir_all(&dir);
        let name = path.strip_prefix(&self.root).unwrap_or(path).to_string_lossy().replace('/', "_");
        let to = dir.join(name);
        let _ = fs::rename(path, &to);
        to
    }

    fn check_reference(
        &self,
        output: &ObjectRef,
        owner: &str,
        corrupt: &BTreeSet<String>,
        problems: &mut Vec<FsckProblem>,
    ) {
        if corrupt.contains(&output.hash) {
            return;
        }
        if !self.blob_present(output) {
            problems.push(FsckProblem::Missing { hash: output.hash.clone(), referenced_by: owner.into() });
            return;
        }
        if let Ok(tree) = self.read_tree_unchecked(output) {
            for file in tree.files.values() {
                if !corrupt.contains(&file.hash) && !self.blob_present(file) {
                    problems.push(FsckProblem::Missing {
                        hash: file.hash.clone(),
                        referenced_by: format!("{owner} (tree {})", output.hash),
                    });
                }
            }
        }
    }

    /// True when a tree or one of its files is among `corrupt`.
    fn touches(&self, output: &ObjectRef, corrupt: &BTreeSet<String>) -> bool {
        corrupt.contains(&output.hash)
            || self.read_tree_unchecked(output).is_ok_and(|t| t.files.values().any(|f| corrupt.contains(&f.hash)))
    }

    fn read_tree_unchecked(&self, reference: &ObjectRef) -> std::result::Result<Tree, ()> {
        let bytes = fs::read(self.object_path(&reference.hash)).map_err(|_| ())?;
        serde_json::from_slice(&bytes).map_err(|_| ())
    }

    /// Every action, capture and run record with the outputs it names; unreadable records are
    /// listed apart, never an error.
    fn references(&self) -> Result<References> {
        let mut refs = References { owners: vec![], bad: vec![], bad_captures: 0 };
        for path in self.action_files()? {
            match read_record::<crate::ActionRecord>(&path) {
                Ok(a) => refs.owners.push((Owner::Action(path, a.stage), a.outputs.into_values().collect())),
                Err(detail) => refs.bad.push((path, detail)),
            }
        }
        let captures = self.root.join("captures");
        for key in list_dir_names(&captures)? {
            for name in list_dir_names(&captures.join(&key))? {
                let path = captures.join(&key).join(name);
                match read_record::<crate::CaptureRecord>(&path) {
                    Ok(c) => refs.owners.push((
                        Owner::Capture(path, format!("{}' (capture {}", c.action.stage, c.sequence)),
                        c.action.outputs.into_values().collect(),
                    )),
                    Err(detail) => {
                        refs.bad_captures += 1;
                        refs.bad.push((path, detail));
                    }
                }
            }
        }
        let runs = self.root.join("runs");
        for name in list_dir_names(&runs)? {
            let path = runs.join(name);
            match read_record::<crate::RunRecord>(&path) {
                Ok(r) => {
                    for (stage, s) in r.stages {
                        refs.owners.push((
                            Owner::Run(path.clone(), r.pipeline_file.clone(), stage),
                            s.outputs.into_values().collect(),
                        ));
                    }
                }
                Err(detail) => refs.bad.push((path, detail)),
            }
        }
        Ok(refs)
    }

    pub(crate) fn object_files(&self) -> Result<Vec<(String, PathBuf)>> {
        let mut out = vec![];
        let objects = self.root.join("objects");
        for prefix in list_dir_names(&objects)? {
            for rest in list_dir_names(&objects.join(&prefix))? {
                out.push((format!("{prefix}{rest}"), objects.join(&prefix).join(&rest)));
            }
        }
        Ok(out)
    }

    fn action_files(&self) -> Result<Vec<PathBuf>> {
        let mut out = vec![];
        let actions = self.root.join("actions");
        for prefix in list_dir_names(&actions)? {
            for name in list_dir_names(&actions.join(&prefix))? {
                out.push(actions.join(&prefix).join(name));
            }
        }
        Ok(out)
    }

    /// Removes every object that no root reaches. Roots: the last run of every pipeline file and
    /// every capture of a source stage. Action records go first, then the objects they named, so
    /// a crash in between leaves no record pointing at nothing. Call with the store locked
    /// exclusively (no run holds a key lock then, so `locks/` is emptied too).
    pub fn gc(&self) -> Result<GcReport> {
        let mut report = GcReport::default();
        let references = self.references()?;
        let mut live = BTreeSet::new();
        for (owner, outputs) in &references.owners {
            if matches!(owner, Owner::Action(..)) {
                continue;
            }
            for root in outputs {
                live.insert(root.hash.clone());
                if let Ok(tree) = self.read_tree_unchecked(root) {
                    live.extend(tree.files.values().map(|f| f.hash.clone()));
                }
            }
        }
        for (owner, outputs) in &references.owners {
            if let Owner::Action(path, _) = owner {
                if !outputs.iter().all(|o| live.contains(&o.hash)) {
                    fs::remove_file(path).map_err(crate::io_err(path))?;
                    report.actions_removed += 1;
                }
            }
        }
        report.bad_records = references.bad;
        report.objects_kept_for_bad_capture = references.bad_captures > 0;
        let mut kept = BTreeSet::new();
        for (hash, path) in self.object_files()? {
            if live.contains(&hash) || report.objects_kept_for_bad_capture {
                report.objects_kept += 1;
                kept.insert(hash);
                continue;
            }
            report.bytes_removed += fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            fs::remove_file(&path).map_err(crate::io_err(&path))?;
            report.objects_removed += 1;
        }
        // The action indexes and run stamps are caches of records, some of which just went:
        // the next run of each pipeline rebuilds them.
        for cache in ["action-index", "run-stamps"] {
            let dir = self.root.join(cache);
            if dir.is_dir() {
                fs::remove_dir_all(&dir).map_err(crate::io_err(&dir))?;
            }
        }
        report.temp_files_removed = self.remove_temp_files()?;
        report.lock_files_removed = self.remove_lock_files()?;
        (report.stamps_removed, report.file_cache_entries_removed) = self.prune_stamp_caches(&kept)?;
        Ok(report)
    }

    /// The stamp caches gain an entry for every object ever verified and every file ever hashed,
    /// and every run loads them whole: gc keeps what can still be used, so that they follow
    /// what the store holds, not its history.
    fn prune_stamp_caches(&self, objects: &BTreeSet<String>) -> Result<(usize, usize)> {
        let stamps = self.verified_stamps();
        let stamps_removed = stamps.retain(|hash| objects.contains(hash));
        let path = self.root.join(crate::VERIFIED_STAMPS_FILE);
        stamps.save().map_err(crate::io_err(&path))?;
        let file_cache = self.file_cache();
        let entries_removed = file_cache.prune_stale();
        let path = self.root.join(crate::FILE_CACHE_FILE);
        file_cache.save().map_err(crate::io_err(&path))?;
        Ok((stamps_removed, entries_removed))
    }

    /// Per-key lock files of finished runs (under gc's exclusive lock no run holds one).
    fn remove_lock_files(&self) -> Result<usize> {
        let locks = self.root.join("locks");
        let mut removed = 0;
        for name in list_dir_names(&locks)? {
            let path = locks.join(name);
            fs::remove_file(&path).map_err(crate::io_err(&path))?;
            removed += 1;
        }
        Ok(removed)
    }

    /// Leftovers of writes interrupted by a crash; safe to delete under the exclusive lock.
    fn remove_temp_files(&self) -> Result<usize> {
        let mut removed = 0;
        let mut dirs = vec![self.root.clone()];
        while let Some(dir) = dirs.pop() {
            let Ok(entries) = fs::read_dir(&dir) else { continue };
            for entry in entries.flatten() {
                let path = entry.path();
                let temp = entry.file_name().to_str().is_some_and(is_temp_name);
                if entry.file_type().is_ok_and(|t| t.is_dir()) {
                    // A stage's scratch directory (a program's sandbox) left by a crash.
                    if temp {
                        fs::remove_dir_all(&path).map_err(crate::io_err(&path))?;
                        removed += 1;
                    } else {
                        dirs.push(path);
                    }
                } else if temp {
                    fs::remove_file(&path).map_err(crate::io_err(&path))?;
                    removed += 1;
                }
            }
        }
        Ok(removed)
    }
}

fn read_record<T: serde::de::DeserializeOwned>(path: &std::path::Path) -> std::result::Result<T, String> {
    let bytes = fs::read(path).map_err(|e| format!("unreadable: {e}"))?;
    serde_json::from_slice(&bytes).map_err(|e| format!("not a valid record ({} bytes): {e}", bytes.len()))
}

#[cfg(test)]
mod tests {
    use crate::tests::sample_action;
    use crate::*;

    fn bytes_of(
        files: &std::collections::BTreeMap<String, Vec<u8>>,
    ) -> impl Iterator<Item = (&String, Content<'_>)> + '_ {
        files.iter().map(|(name, bytes)| (name, Content::Bytes(bytes)))
    }

    #[test]
    fn gc_keeps_roots_and_removes_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let files = |name: &str, bytes: &[u8]| std::collections::BTreeMap::from([(name.to_string(), bytes.to_vec())]);
        let kept = store.put_tree("t", bytes_of(&files("a.bin", b"kept"))).unwrap().0;
        let captured = store.put_tree("t", bytes_of(&files("c.bin", b"captured"))).unwrap().0;
        let garbage = store.put_blob(b"garbage").unwrap();
        let mut run = RunRecord { pipeline_file: "p.toml".into(), ..Default::default() };
        run.stages.insert(
            "s".into(),
            RunStage {
                key: "0".repeat(64),
                kind: "k".into(),
                kind_version: 1,
                params: serde_json::json!({}),
                inputs: Default::default(),
                outputs: [("out".to_string(), kept.clone())].into(),
                code: None,
                content: None,
            },
        );
        store.put_run("p", &run).unwrap();
        let mut capture = sample_action("1".repeat(64));
        capture.outputs.insert("frames".into(), captured.clone());
        store.add_capture(capture).unwrap();

        let report = store.gc().unwrap();
        assert_eq!(report.objects_removed, 1);
        assert!(!store.blob_present(&garbage));
        assert!(store.tree_present(&kept));
        assert!(store.tree_present(&captured));
        assert!(store.fsck(false).unwrap().problems.is_empty());

        store.unpin_captures(&"1".repeat(64)).unwrap();
        store.gc().unwrap();
        assert!(!store.blob_present(&captured), "an unpinned capture is collected");
    }

    #[test]
    fn gc_prunes_the_stamp_caches_to_what_can_still_be_used() {
        let dir = tempfile::tempdir().unwrap();
        let root = dir.path().join("store");
        let store = Store::open(&root).unwrap();
        let garbage = store.put_blob(b"garbage").unwrap();
        store.save_stamp_caches();
        let (kept_file, gone_file) = (dir.path().join("kept.txt"), dir.path().join("gone.txt"));
        let file_cache = store.file_cache();
        for file in [&kept_file, &gone_file] {
            fs::write(file, file.to_str().unwrap()).unwrap();
            file_cache.hash(file, &fs::metadata(file).unwrap()).unwrap();
        }
        file_cache.save().unwrap();
        fs::remove_file(&gone_file).unwrap();
        let read = |name: &str| fs::read_to_string(root.join(name)).unwrap();
        assert!(read("verified.json").contains(&garbage.hash), "put_blob verified it");

        let report = Store::open(&root).unwrap().gc().unwrap();
        assert_eq!((report.objects_removed, report.stamps_removed, report.file_cache_entries_removed), (1, 1, 1));
        assert!(!read("verified.json").contains(&garbage.hash));
        let files = read("filecache.json");
        assert!(files.contains("kept.txt") && !files.contains("gone.txt"), "{files}");
        let again = Store::open(&root).unwrap().gc().unwrap();
        assert_eq!((again.stamps_removed, again.file_cache_entries_removed), (0, 0), "nothing left to prune");
    }

    #[test]
    fn fsck_finds_corrupt_and_missing_objects() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let files = std::collections::BTreeMap::from([
            ("a".to_string(), b"aaaa".to_vec()),
            ("b".to_string(), b"bbbb".to_vec()),
        ]);
        let tree = store.put_tree("t", bytes_of(&files)).unwrap().0;
        let mut action = sample_action("2".repeat(64));
        action.outputs.insert("out".into(), tree.clone());
        store.put_action(&action).unwrap();
        assert!(store.fsck(false).unwrap().problems.is_empty());
        let t = store.get_tree(&tree).unwrap();
        std::fs::write(store.object_path(&t.files["a"].hash), b"aaab").unwrap();
        std::fs::remove_file(store.object_path(&t.files["b"].hash)).unwrap();
        let problems = store.fsck(false).unwrap().problems;
        assert_eq!(problems.len(), 2, "{problems:?}");
        assert!(problems.iter().any(|p| matches!(p, FsckProblem::Corrupt { hash, .. } if *hash == t.files["a"].hash)));
        assert!(problems.iter().any(|p| matches!(p, FsckProblem::Missing { hash, .. } if *hash == t.files["b"].hash)));
    }
}
