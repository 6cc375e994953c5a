//! Reading the store's own JSON indexes (`verified.json`, `filecache.json`) in place.
//!
//! They are parsed once per run straight from the page cache: reading them into a buffer first
//! took fresh pages for it (a page fault and, where the kernel zeroes pages on allocation, a
//! zeroing each) and a copy: about 175 of a 2,000-stage no-op check's 3,190 page faults. They are only
//! ever replaced whole (`write_atomic` renames a new file over them), so a mapping always
//! shows one complete version.

use serde::de::DeserializeOwned;
use std::path::Path;

/// The file parsed as JSON; None when it is missing, unreadable or not valid.
pub fn parse_json<T: DeserializeOwned>(path: &Path) -> Option<T> {
    let file = std::fs::File::open(path).ok()?;
    if file.metadata().ok()?.len() == 0 {
        return None;
    }
    // SAFETY: the store replaces these files by rename, never in place (see above), so the
    // mapped bytes do not change while they are parsed.
    let bytes = unsafe { memmap2::Mmap::map(&file) }.ok()?;
    serde_json::from_slice(&bytes).ok()
}
