//! Ending the process once `main` is done.
//!
//! By then everything the program owns has been dropped: its files are closed and flushed, its
//! temporary directories removed. What the C runtime's exit handlers would still do is
//! mimalloc's: it collects every thread's pages and gives them back to the kernel, about 140
//! `madvise` calls after a 2,000-stage no-op check, for memory the kernel reclaims at exit
//! anyway. `_exit` skips them.

use std::io::Write;
use std::process::ExitCode;

/// Variables that ask for something an exit handler does, so that with any of them set the
/// ordinary exit is kept: LLVM coverage runs (`cargo llvm-cov`) write their profile there, and
/// mimalloc prints its statistics there.
const EXIT_HANDLER_VARIABLES: [&str; 3] = ["LLVM_PROFILE_FILE", "MIMALLOC_SHOW_STATS", "MIMALLOC_VERBOSE"];

/// Flushes stdout and stderr and ends the process with `code`, without exit handlers.
pub fn now(code: ExitCode) -> ! {
    let _ = std::io::stdout().flush();
    let _ = std::io::stderr().flush();
    // ExitCode keeps its number private; it compares by value.
    let status = i32::from((0..=u8::MAX).find(|&n| ExitCode::from(n) == code).unwrap_or(1));
    if EXIT_HANDLER_VARIABLES.iter().any(|name| std::env::var_os(name).is_some()) {
        std::process::exit(status)
    }
    // SAFETY: _exit ends the process at once; nothing after main relies on running.
    unsafe { libc::_exit(status) }
}
