//! Run stamps: what the last no-op run of a pipeline found, with the stamps that prove it still
//! holds, so that the next no-op run can say "every stage up to date" by a stat per record and
//! per object instead of reading and parsing every action record (ninja's log and git's index
//! answer "nothing to do" the same way).
//!
//! A run stamp (`run-stamps/<run id>.jsonl` in the store) is written only by a run in which
//! every stage was found cached, and it claims exactly that run's results. The next run takes
//! them as its own only when all of this still holds:
//!
//! - **The keys are the same.** Every stage's key is computed with the code that computes real
//!   keys ([`node_key`]), its inputs written as "output P of stage N" instead of their hashes;
//!   the digest of those symbolic keys and the stage names covers everything a key covers
//!   (kind, version, code fingerprint, parameters, device, the content of the files it reads,
//!   through the file cache and its racy-entry rule) without a list that could forget a field.
//!   The executable's stamp is in it too (a rebuilt tool may report differently).
//! - **The records are the same**, so the inputs' hashes are: each action record file (each
//!   source's capture directory) has the stamp it had when that run read it, and that stamp was
//!   settled (read a full tick after its last change, so any later change moves it).
//! - **The outputs are intact**: every object is verified as a cached result's are (a stat
//!   against its verification stamp, a rehash when it moved).
//! - **The run record is the one that run left** (its file's stamp), so nothing needs writing.
//!
//! Anything else (a different stamp, a missing record, a stale digest, an unreadable stamp file)
//! sends the run down the ordinary path, which rewrites or removes the stamp. With
//! `PIPELINE_VERIFY_RUN_STAMP=1` (the tests set it) a run whose stamp holds also takes the
//! ordinary path and fails if the two disagree in any stage's key, status or report.

use crate::executor::{node_key, Dag, NodeResult, Status};
use crate::report::{stage_event, Reporter};
use pipeline_cache::{FileCache, FileStamp, ObjectRef, Store};
use serde::{Deserialize, Serialize};
use serde_json::value::RawValue;
use stage_api::Role;
use std::io::Write;

/// 3: every stage's line, then every stage's event, so that a run that prints no event reads
/// only the lines (`lines_bytes` of them after the header).
const FORMAT: u32 = 3;

/// Set to check every stamp that holds against the ordinary path (see the module comment).
pub const VERIFY_VARIABLE: &str = "PIPELINE_VERIFY_RUN_STAMP";

#[derive(Serialize, Deserialize)]
struct Header {
    format: u32,
    digest: String,
    run_record: FileStamp,
    stages: usize,
    lines_bytes: usize,
}

/// One stage's line: `[key, size, mtime_ns, ctime_ns, inode, [[object, bytes], …], [warning, …]]`,
/// the stamp being its record file's (a source's: its capture directory's). Its JSON event is
/// the line of the same number in the events section: most of the file, and only printed.
#[derive(Deserialize)]
struct StageLine<'a>(#[serde(borrow)] &'a str, u64, i64, i64, u64, #[serde(borrow)] Vec<(&'a str, u64)>, Vec<String>);

impl StageLine<'_> {
    fn stamp(&self) -> FileStamp {
        FileStamp { size: self.1, mtime_ns: self.2 as i128, ctime_ns: self.3 as i128, inode: self.4 }
    }
}

/// The digest of every stage's symbolic key (see the module comment), or why there is none.
pub fn digest(dag: &Dag, file_cache: &FileCache) -> Result<String, String> {
    use rayon::prelude::*;
    let mut hasher = blake3::Hasher::new();
    let executable = std::env::current_exe().and_then(std::fs::metadata).map_err(|e| e.to_string())?;
    hasher.update(serde_json::to_string(&FileStamp::of(&executable)).expect("stamps serialize").as_bytes());
    hasher.update(env!("CARGO_PKG_VERSION").as_bytes());
    let keys: Vec<String> = dag
        .nodes
        .par_iter()
        .map(|node| {
            let symbolic: Vec<(String, ObjectRef)> = node
                .deps
                .iter()
                .map(|(port, from, from_port)| {
                    (port.clone(), ObjectRef { hash: format!("{from}:{from_port}"), bytes: 0 })
                })
                .collect();
            node_key(node, &symbolic, file_cache).map(|keyed| keyed.key)
        })
        .collect::<Result<_, String>>()?;
    for (node, key) in dag.nodes.iter().zip(&keys) {
        for part in [node.label.as_str(), key] {
            hasher.update(&(part.len() as u64).to_le_bytes());
            hasher.update(part.as_bytes());
        }
    }
    Ok(hasher.finalize().to_hex().to_string())
}

/// The results a stamp proves, to be reported as the run's own: per stage (in DAG node order)
/// its key, JSON event (read only when asked for) and warnings.
pub struct Proven {
    lines: String,
    events: Option<String>,
    stages: Vec<ProvenStage>,
}

struct ProvenStage {
    key: std::ops::Range<usize>,
    event: Option<std::ops::Range<usize>>,
    warnings: Vec<String>,
}

impl Proven {
    fn key(&self, stage: &ProvenStage) -> &str {
        &self.lines[stage.key.clone()]
    }

    /// The stage's event, empty when the events were not read (nothing prints them then).
    fn event(&self, stage: &ProvenStage) -> &str {
        match (&self.events, &stage.event) {
            (Some(events), Some(range)) => &events[range.clone()],
            _ => "",
        }
    }

    /// Reports every stage as the ordinary path reports a cached one.
    pub fn report(&self, dag: &Dag, reporter: &Reporter) {
        for (n, (node, stage)) in dag.nodes.iter().zip(&self.stages).enumerate() {
            reporter.replay_cached(n, &node.label, self.event(stage), &stage.warnings);
        }
        reporter.finish();
    }

    /// Where the ordinary path's results differ from what the stamp claimed: (stage, what).
    /// Needs the events (`check` with `with_events`).
    pub fn disagreement(&self, dag: &Dag, results: &[NodeResult]) -> Option<(String, String)> {
        for ((node, result), stage) in dag.nodes.iter().zip(results).zip(&self.stages) {
            let (key, claimed) = (self.key(stage), self.event(stage));
            if result.status != Status::Cached {
                return Some((node.label.clone(), format!("the ordinary path says {}", result.status.as_str())));
            }
            if result.key.as_deref() != Some(key) {
                return Some((node.label.clone(), format!("key {:?}, the stamp says {key}", result.key)));
            }
            let event = stage_event(&node.label, node.stage().kind.kind(), result).to_string();
            if event != claimed || result.warnings() != stage.warnings.as_slice() {
                return Some((node.label.clone(), format!("event {event}, the stamp says {claimed}")));
            }
        }
        None
    }
}

/// Why a stamp does not hold (said in the debug log, so a slow no-op run can be explained).
#[derive(Debug, Clone, PartialEq)]
pub enum Stale {
    /// No stamp: the last run computed something, or failed, or none ran.
    Missing,
    /// The stamp's file does not parse (or is of another format).
    Damaged,
    /// A stage's key, name, inputs or the tool changed.
    Digest,
    /// The run record was written since (or is gone).
    RunRecord,
    /// A stage's record (a source's capture directory) changed or is gone.
    Record(String),
    /// An object of a stage is missing or changed.
    Object(String),
}

impl std::fmt::Display for Stale {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Stale::Missing => write!(f, "there is no stamp"),
            Stale::Damaged => write!(f, "the stamp is damaged"),
            Stale::Digest => write!(f, "the stages' keys or the tool changed"),
            Stale::RunRecord => write!(f, "the run record changed"),
            Stale::Record(stage) => write!(f, "the record of stage `{stage}` changed"),
            Stale::Object(stage) => write!(f, "an output of stage `{stage}` changed or is missing"),
        }
    }
}

/// The stamp's results when it still holds for this run (`digest` from [`digest`]), else why
/// not, and the ordinary path decides. `with_events`: read the stages' events too (`--json`
/// prints them, the verification compares them); otherwise only the lines before them are read.
pub fn check(store: &Store, run_id: &str, dag: &Dag, digest: &str, with_events: bool) -> Result<Proven, Stale> {
    use rayon::prelude::*;
    let (header, lines, events) = read_stamp(store, run_id, with_events)?;
    if header.digest != digest || header.stages != dag.nodes.len() {
        return Err(Stale::Digest);
    }
    if store.run_record_stamp(run_id).ok().flatten() != Some(header.run_record) {
        return Err(Stale::RunRecord);
    }
    let stage_lines = line_ranges(&lines, header.stages)?;
    let event_ranges = match &events {
        Some(events) => {
            let ranges = line_ranges(events, header.stages)?;
            if ranges.iter().any(|r| serde_json::from_str::<&RawValue>(&events[r.clone()]).is_err()) {
                return Err(Stale::Damaged);
            }
            Some(ranges)
        }
        None => None,
    };
    let base = lines.as_ptr() as usize;
    let within = |part: &str| part.as_ptr() as usize - base..part.as_ptr() as usize - base + part.len();
    let holds = |n: usize| -> Result<ProvenStage, Stale> {
        let line: StageLine = serde_json::from_str(&lines[stage_lines[n].clone()]).map_err(|_| Stale::Damaged)?;
        // A damaged stamp names no paths outside the store.
        if !(is_hash(line.0) && line.5.iter().all(|(hash, _)| is_hash(hash))) {
            return Err(Stale::Damaged);
        }
        let label = || dag.nodes[n].label.clone();
        let current = match dag.nodes[n].stage().role {
            Role::Pure => store.action_stamp(line.0),
            Role::Source { .. } => store.capture_dir_stamp(line.0),
        };
        if current.ok().flatten() != Some(line.stamp()) {
            return Err(Stale::Record(label()));
        }
        for &(hash, bytes) in &line.5 {
            store.verify_stored(hash, bytes).map_err(|_| Stale::Object(label()))?;
        }
        let event = event_ranges.as_ref().map(|ranges| ranges[n].clone());
        Ok(ProvenStage { key: within(line.0), event, warnings: line.6 })
    };
    let stages = (0..dag.nodes.len()).into_par_iter().map(holds).collect::<Result<Vec<_>, Stale>>()?;
    Ok(Proven { lines, events, stages })
}

/// The stamp's header, its stage lines, and its events when asked for (each part read as UTF-8
/// once; the events, most of the file, are not read at all otherwise).
fn read_stamp(store: &Store, run_id: &str, with_events: bool) -> Result<(Header, String, Option<String>), Stale> {
    use std::io::{BufRead, Read};
    let file = store.open_run_stamp(run_id).ok_or(Stale::Missing)?;
    let length = file.metadata().map_err(|_| Stale::Damaged)?.len() as usize;
    let mut reader = std::io::BufReader::new(file);
    let mut first = String::new();
    reader.read_line(&mut first).map_err(|_| Stale::Damaged)?;
    let header: Header = serde_json::from_str(first.trim_end()).map_err(|_| Stale::Damaged)?;
    if header.format != FORMAT || header.lines_bytes > length {
        return Err(Stale::Damaged);
    }
    let mut lines = String::with_capacity(header.lines_bytes);
    (&mut reader).take(header.lines_bytes as u64).read_to_string(&mut lines).map_err(|_| Stale::Damaged)?;
    if lines.len() != header.lines_bytes {
        return Err(Stale::Damaged);
    }
    let events = match with_events {
        true => {
            let mut events = String::with_capacity(length - header.lines_bytes);
            reader.read_to_string(&mut events).map_err(|_| Stale::Damaged)?;
            Some(events)
        }
        false => None,
    };
    Ok((header, lines, events))
}

/// The ranges of `text`'s lines, which must be exactly `count`, each ended by a newline.
fn line_ranges(text: &str, count: usize) -> Result<Vec<std::ops::Range<usize>>, Stale> {
    let mut ranges = Vec::with_capacity(count);
    let mut start = 0;
    for end in memchr::memchr_iter(b'\n', text.as_bytes()) {
        ranges.push(start..end);
        start = end + 1;
    }
    if ranges.len() != count || start != text.len() {
        return Err(Stale::Damaged);
    }
    Ok(ranges)
}

fn is_hash(text: &str) -> bool {
    text.len() == 64 && text.bytes().all(|b| b.is_ascii_hexdigit())
}

/// After an ordinary run: writes the stamp when every stage was found cached under a settled
/// record stamp and the run record is settled, else removes any stamp (it could only be stale).
pub fn write(store: &Store, run_id: &str, dag: &Dag, results: &[NodeResult], digest: Option<&str>) {
    match digest.and_then(|digest| stamp_bytes(store, run_id, dag, results, digest)) {
        Some(bytes) => {
            if let Err(e) = store.put_run_stamp(run_id, &bytes) {
                tracing::debug!("no run stamp written: {e}");
            }
        }
        None => store.remove_run_stamp(run_id),
    }
}

fn stamp_bytes(store: &Store, run_id: &str, dag: &Dag, results: &[NodeResult], digest: &str) -> Option<Vec<u8>> {
    let run_record = store.run_record_stamp(run_id).ok()??;
    if !run_record.settled_at(pipeline_cache::now_ns()) {
        return None;
    }
    let (mut lines, mut events) = (vec![], vec![]);
    for (node, result) in dag.nodes.iter().zip(results) {
        let (Status::Cached, Some(key), Some(stamp), Some(record)) =
            (result.status, &result.key, result.record_stamp, &result.record)
        else {
            return None;
        };
        let mut objects: Vec<(&str, u64)> = vec![];
        for (port, tree) in &record.outputs {
            objects.push((&tree.hash, tree.bytes));
            // Records from before `output_files` existed are verified through their trees.
            objects.extend(record.output_files.get(port)?.values().map(|f| (f.hash.as_str(), f.bytes)));
        }
        let event = stage_event(&node.label, node.stage().kind.kind(), result);
        let line = serde_json::json!([
            key,
            stamp.size,
            stamp.mtime_ns as i64,
            stamp.ctime_ns as i64,
            stamp.inode,
            objects,
            result.warnings()
        ]);
        writeln!(lines, "{line}").expect("writing to memory");
        writeln!(events, "{event}").expect("writing to memory");
    }
    let stages = dag.nodes.len();
    let header = Header { format: FORMAT, digest: digest.to_string(), run_record, stages, lines_bytes: lines.len() };
    let mut bytes = serde_json::to_vec(&header).expect("headers serialize");
    bytes.push(b'\n');
    bytes.extend_from_slice(&lines);
    bytes.extend_from_slice(&events);
    Some(bytes)
}
