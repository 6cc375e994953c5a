//! Whole-store checks and garbage collection.

use crate::{hash_bytes, is_temp_name, list_dir_names, ObjectRef, Result, Store, Tree};
use std::collections::BTreeSet;
use std::fs;
use std::path::PathBuf;

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FsckProblem {
    /// An object whose bytes do not hash to its name.
    Corrupt { hash: String, path: PathBuf },
    /// A record names an object the store does not have.
    Missing { hash: String, referenced_by: String },
    /// A record that cannot be parsed.
    BadRecord { path: PathBuf, detail: String },
}

#[derive(Debug, Default)]
pub struct FsckReport {
    pub objects_checked: usize,
    pub bytes_checked: u64,
    pub problems: Vec<FsckProblem>,
}

#[derive(Debug, Default)]
pub struct GcReport {
    pub objects_removed: usize,
    pub bytes_removed: u64,
    pub objects_kept: usize,
    pub actions_removed: usize,
    pub temp_files_removed: usize,
}

impl Store {
    /// Rehashes every object and checks that every record's objects exist.
    pub fn fsck(&self) -> Result<FsckReport> {
        let mut report = FsckReport::default();
        for (hash, path) in self.object_files()? {
            let bytes = fs::read(&path).map_err(crate::io_err(&path))?;
            report.objects_checked += 1;
            report.bytes_checked += bytes.len() as u64;
            if hash_bytes(&bytes) != hash {
                report.problems.push(FsckProblem::Corrupt { hash, path });
            }
        }
        let corrupt: BTreeSet<String> = report
            .problems
            .iter()
            .filter_map(|p| match p {
                FsckProblem::Corrupt { hash, .. } => Some(hash.clone()),
                _ => None,
            })
            .collect();
        for (owner, outputs) in self.referenced_outputs(&mut report.problems)? {
            for output in outputs {
                self.check_reference(&output, &owner, &corrupt, &mut report.problems);
            }
        }
        Ok(report)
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

    fn read_tree_unchecked(&self, reference: &ObjectRef) -> std::result::Result<Tree, ()> {
        let bytes = fs::read(self.object_path(&reference.hash)).map_err(|_| ())?;
        serde_json::from_slice(&bytes).map_err(|_| ())
    }

    /// (description, outputs) for every action, capture and run record.
    fn referenced_outputs(&self, problems: &mut Vec<FsckProblem>) -> Result<Vec<(String, Vec<ObjectRef>)>> {
        let mut out = vec![];
        for path in self.action_files()? {
            match fs::read(&path).ok().and_then(|b| serde_json::from_slice::<crate::ActionRecord>(&b).ok()) {
                Some(a) => out.push((format!("action of stage '{}'", a.stage), a.outputs.into_values().collect())),
                None => problems.push(FsckProblem::BadRecord { path, detail: "unparsable action record".into() }),
            }
        }
        for c in self.all_captures()? {
            out.push((
                format!("capture {} of stage '{}'", c.sequence, c.action.stage),
                c.action.outputs.into_values().collect(),
            ));
        }
        for r in self.all_runs()? {
            for (name, s) in r.stages {
                out.push((
                    format!("last run of {} stage '{name}'", r.pipeline_file),
                    s.outputs.into_values().collect(),
                ));
            }
        }
        Ok(out)
    }

    fn object_files(&self) -> Result<Vec<(String, PathBuf)>> {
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
    /// every capture of a source stage. Call with the store locked exclusively.
    pub fn gc(&self) -> Result<GcReport> {
        let mut report = GcReport::default();
        let mut live = BTreeSet::new();
        let mut ignored = vec![];
        let mut roots: Vec<ObjectRef> = vec![];
        for (owner, outputs) in self.referenced_outputs(&mut ignored)? {
            if !owner.starts_with("action") {
                roots.extend(outputs);
            }
        }
        for root in roots {
            live.insert(root.hash.clone());
            if let Ok(tree) = self.read_tree_unchecked(&root) {
                live.extend(tree.files.values().map(|f| f.hash.clone()));
            }
        }
        for (hash, path) in self.object_files()? {
            if live.contains(&hash) {
                report.objects_kept += 1;
                continue;
            }
            report.bytes_removed += fs::metadata(&path).map(|m| m.len()).unwrap_or(0);
            fs::remove_file(&path).map_err(crate::io_err(&path))?;
            report.objects_removed += 1;
        }
        for path in self.action_files()? {
            let keep = fs::read(&path)
                .ok()
                .and_then(|b| serde_json::from_slice::<crate::ActionRecord>(&b).ok())
                .is_some_and(|a| a.outputs.values().all(|o| live.contains(&o.hash)));
            if !keep {
                fs::remove_file(&path).map_err(crate::io_err(&path))?;
                report.actions_removed += 1;
            }
        }
        report.temp_files_removed = self.remove_temp_files()?;
        Ok(report)
    }

    /// Leftovers of writes interrupted by a crash; safe to delete under the exclusive lock.
    fn remove_temp_files(&self) -> Result<usize> {
        let mut removed = 0;
        let mut dirs = vec![self.root.clone()];
        while let Some(dir) = dirs.pop() {
            let Ok(entries) = fs::read_dir(&dir) else { continue };
            for entry in entries.flatten() {
                let path = entry.path();
                if entry.file_type().is_ok_and(|t| t.is_dir()) {
                    dirs.push(path);
                } else if entry.file_name().to_str().is_some_and(is_temp_name) {
                    fs::remove_file(&path).map_err(crate::io_err(&path))?;
                    removed += 1;
                }
            }
        }
        Ok(removed)
    }
}

#[cfg(test)]
mod tests {
    use crate::tests::sample_action;
    use crate::*;

    #[test]
    fn gc_keeps_roots_and_removes_the_rest() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let kept = store.put_tree("t", &[("a.bin".into(), b"kept".to_vec())]).unwrap().0;
        let captured = store.put_tree("t", &[("c.bin".into(), b"captured".to_vec())]).unwrap().0;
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
        assert!(store.fsck().unwrap().problems.is_empty());

        store.unpin_captures(&"1".repeat(64)).unwrap();
        store.gc().unwrap();
        assert!(!store.blob_present(&captured), "an unpinned capture is collected");
    }

    #[test]
    fn fsck_finds_corrupt_and_missing_objects() {
        let dir = tempfile::tempdir().unwrap();
        let store = Store::open(dir.path()).unwrap();
        let tree = store.put_tree("t", &[("a".into(), b"aaaa".to_vec()), ("b".into(), b"bbbb".to_vec())]).unwrap().0;
        let mut action = sample_action("2".repeat(64));
        action.outputs.insert("out".into(), tree.clone());
        store.put_action(&action).unwrap();
        assert!(store.fsck().unwrap().problems.is_empty());
        let t = store.get_tree(&tree).unwrap();
        std::fs::write(store.object_path(&t.files["a"].hash), b"aaab").unwrap();
        std::fs::remove_file(store.object_path(&t.files["b"].hash)).unwrap();
        let problems = store.fsck().unwrap().problems;
        assert_eq!(problems.len(), 2, "{problems:?}");
        assert!(problems.iter().any(|p| matches!(p, FsckProblem::Corrupt { hash, .. } if *hash == t.files["a"].hash)));
        assert!(problems.iter().any(|p| matches!(p, FsckProblem::Missing { hash, .. } if *hash == t.files["b"].hash)));
    }
}
