//! Crash-safe file replacement: a reader sees the old file or the complete new one, never a torn
//! one, whatever instant the process or the machine dies.

use std::fs::{self, File};
use std::io::{self, Write};
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};

static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Writes `bytes` to `path` via a temporary file in the same directory: write, fsync, rename,
/// fsync of the directory. The temporary name carries the pid so concurrent writers never share
/// one, and a leftover from a crash is recognisable (it starts with `.tmp-`).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> io::Result<()> {
    let dir = path.parent().expect("store paths always have a parent directory");
    let temp = temp_path(dir);
    let result = (|| {
        let mut file = File::create(&temp)?;
        file.write_all(bytes)?;
        file.sync_all()?;
        drop(file);
        fs::rename(&temp, path)?;
        sync_dir(dir)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&temp);
    }
    result
}

/// A temporary file's path in `dir`, unique to this process and call (threads store at once).
pub(crate) fn temp_path(dir: &Path) -> std::path::PathBuf {
    let unique = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    dir.join(format!(".tmp-{}-{}", std::process::id(), unique))
}

/// Makes a rename or unlink in `dir` durable.
pub fn sync_dir(dir: &Path) -> io::Result<()> {
    File::open(dir)?.sync_all()
}

/// True for names `write_atomic` uses for its temporary files.
pub fn is_temp_name(name: &str) -> bool {
    name.starts_with(".tmp-")
}
