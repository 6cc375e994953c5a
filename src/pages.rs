//! This process asks the kernel for ordinary 4 KiB pages, not transparent huge pages.
//!
//! mimalloc marks its arenas for huge pages, so the first touch of any byte of a 2 MiB region
//! makes the kernel zero all of it, and a kernel that zeroes pages on allocation (`init_on_alloc`,
//! common on cloud machines) pays for that on every fresh region. A 2,000-stage no-op check uses
//! about 7 MB but touched 24 MB in twelve huge pages; `perf` put a fifth of its samples in that
//! zeroing, and more right after another program had run (the harness's condition, and a
//! user's). Measured on 2026-12-24 on the 2-core machine, alternated: that no-op check 41 ms
//! with small pages against 71 ms with huge ones, right after Snakemake had run (make: 17.9 ms);
//! run back to back 43 against 37 ms (3,000 small-page faults then cost more than twelve warm
//! huge pages). The main job cold, 7 rounds: median 14.2 against 15.1 s, system time 3.2–4.4
//! against 4.8–6.4 s (README, "Memory: artifacts on disk").
//!
//! The setting is the process's (every thread) and children inherit it, so programs that
//! `command` stages start get the system's default back ([`restore_default_in_child`]).

/// Turns transparent huge pages off for this process (Linux; elsewhere nothing to do).
pub fn use_small_pages() {
    #[cfg(target_os = "linux")]
    // SAFETY: PR_SET_THP_DISABLE takes plain integers and changes only this process's policy.
    unsafe {
        libc::prctl(libc::PR_SET_THP_DISABLE, 1, 0, 0, 0);
    }
}

/// Gives a child the system's default back; called between fork and exec, so it does nothing
/// but one system call (async-signal-safe).
pub fn restore_default_in_child() {
    #[cfg(target_os = "linux")]
    // SAFETY: as above; prctl is a plain system call, safe between fork and exec.
    unsafe {
        libc::prctl(libc::PR_SET_THP_DISABLE, 0, 0, 0, 0);
    }
}
