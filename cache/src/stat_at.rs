//! Stats of files under one of the store's directories through an open handle of that
//! directory, so that each lookup walks the two components under it instead of the store's whole
//! path again (a no-op check stats every record and every object; `perf` put the kernel's path
//! walk at a fifth of such a run).

use crate::filecache::FileStamp;
use std::fs::File;
use std::io;
use std::os::fd::AsRawFd;
use std::path::PathBuf;
use std::sync::OnceLock;

pub(crate) struct StatDir {
    path: PathBuf,
    handle: OnceLock<Option<File>>,
}

/// Long enough for `ab/<62 hex>.json`; longer names take the ordinary path.
const NAME_CAPACITY: usize = 128;

impl StatDir {
    pub(crate) fn new(path: PathBuf) -> StatDir {
        StatDir { path, handle: OnceLock::new() }
    }

    /// The stamp of the file named by `parts` joined (`None`: it does not exist), exactly what
    /// `FileStamp::of(&std::fs::metadata(path))` gives (symbolic links followed).
    pub(crate) fn stamp(&self, parts: &[&str]) -> io::Result<Option<FileStamp>> {
        let mut name = [0u8; NAME_CAPACITY];
        let mut length = 0;
        for part in parts {
            let bytes = part.as_bytes();
            if length + bytes.len() >= NAME_CAPACITY || bytes.contains(&0) {
                return self.stamp_by_path(parts);
            }
            name[length..length + bytes.len()].copy_from_slice(bytes);
            length += bytes.len();
        }
        let Some(dir) = self.handle.get_or_init(|| File::open(&self.path).ok()) else {
            return self.stamp_by_path(parts);
        };
        // SAFETY: `name` is NUL-terminated (zeroed past `length`), `stat` is plain data that
        // fstatat fills, and `dir` is an open directory for the whole call.
        let mut stat: libc::stat = unsafe { std::mem::zeroed() };
        let result = unsafe { libc::fstatat(dir.as_raw_fd(), name.as_ptr().cast(), &mut stat, 0) };
        if result != 0 {
            let error = io::Error::last_os_error();
            return if error.kind() == io::ErrorKind::NotFound { Ok(None) } else { Err(error) };
        }
        Ok(Some(FileStamp {
            size: stat.st_size as u64,
            mtime_ns: stat.st_mtime as i128 * 1_000_000_000 + stat.st_mtime_nsec as i128,
            ctime_ns: stat.st_ctime as i128 * 1_000_000_000 + stat.st_ctime_nsec as i128,
            inode: stat.st_ino,
        }))
    }

    fn stamp_by_path(&self, parts: &[&str]) -> io::Result<Option<FileStamp>> {
        FileStamp::of_path(&self.path.join(parts.concat()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stamp_through_the_handle_is_the_stamp_by_path() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir(dir.path().join("ab")).unwrap();
        std::fs::write(dir.path().join("ab/cdef.json"), b"{}").unwrap();
        let stat_dir = StatDir::new(dir.path().to_path_buf());
        let by_path = FileStamp::of(&std::fs::metadata(dir.path().join("ab/cdef.json")).unwrap());
        assert_eq!(stat_dir.stamp(&["ab", "/", "cdef", ".json"]).unwrap(), Some(by_path));
        assert_eq!(stat_dir.stamp(&["ab/", "missing"]).unwrap(), None);
        let long = "x".repeat(NAME_CAPACITY);
        assert_eq!(stat_dir.stamp(&["ab/", &long]).unwrap(), None, "a long name takes the ordinary path");
        // A directory that is not there yet: every name is simply missing.
        assert_eq!(StatDir::new(dir.path().join("none")).stamp(&["ab/cdef.json"]).unwrap(), None);
    }
}
