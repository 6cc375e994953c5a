//! Stages run in bounded memory: inputs are memory maps of store objects and large outputs are
//! streamed into the store, so the heavy stages of the main job fit under a heap limit that the
//! whole-artifact design exceeded.
//!
//! The limit is `RLIMIT_DATA` (Linux ≥ 4.7): it caps the process's private writable memory —
//! heap, anonymous maps, thread stacks — and not the read-only maps of store objects, whose pages
//! the kernel can drop and reread at will. That is exactly the memory a stage cannot give back.

mod common;
use std::os::unix::process::CommandExt;
use std::process::Command;

/// The heap limit each stage is run under, in MB. At 64² frames these stages first pass at
/// 96–128 MB with this design (tried in 32 MB steps; the margin covers allocator and
/// thread-count variation). The whole-artifact design needed 96–128 MB for the merges and
/// calibrations too at this size (their fixed cost dominates), but 576–640 MB for
/// `reconstruct`, which held every reconstructed angle and encoded copies of the output. The
/// limit counts reserved, not touched, memory: in debug builds the allocator's 64 MiB
/// reservations made `sparse_calibrated` fail at 192 MB in two runs out of four (2026-12-18, once
/// calibration built its bandpass rectifier), while alone it passes at 128 MB; 256 MB keeps the
/// margin and stays far below the old design's 576–640 MB.
const HEAP_LIMIT_MB: u64 = 256;

fn main_job_at_64(store: &str, extra: &[&str]) -> Vec<String> {
    let mut args = common::main_job_args(store, &[]);
    for value in args.iter_mut() {
        for stage in ["dense", "spectralon", "sparse"] {
            for side in ["width", "height"] {
                if *value == format!("{stage}.{side}=32") {
                    *value = format!("{stage}.{side}=64");
                }
            }
        }
    }
    args.extend(extra.iter().map(|s| s.to_string()));
    args
}

fn limit_heap(command: &mut Command, limit_mb: u64) {
    let bytes = limit_mb * 1024 * 1024;
    // SAFETY: setrlimit is async-signal-safe; it only changes the child's own limit.
    unsafe {
        command.pre_exec(move || {
            let limit = libc::rlimit { rlim_cur: bytes, rlim_max: bytes };
            if libc::setrlimit(libc::RLIMIT_DATA, &limit) == 0 {
                Ok(())
            } else {
                Err(std::io::Error::last_os_error())
            }
        });
    }
}

fn run_with_heap_limit(args: &[String], limit_mb: Option<u64>) -> std::process::Output {
    let mut command = Command::new(env!("CARGO_BIN_EXE_pipeline"));
    command.args(args);
    if let Some(mb) = limit_mb {
        limit_heap(&mut command, mb);
    }
    command.output().unwrap()
}

#[test]
fn heavy_stages_run_under_a_heap_limit_the_old_design_exceeded() {
    let ws = common::Workspace::new();
    let store = ws.store();
    let store = store.to_str().unwrap();
    let first = run_with_heap_limit(&main_job_at_64(store, &["--only", "reconstructed"]), None);
    assert!(first.status.success(), "{}", common::stderr(&first));
    for stage in ["merged", "calibrated", "sparse_calibrated", "reconstructed"] {
        let args = main_job_at_64(store, &["--only", stage, "--force", stage, "--jobs", "1"]);
        let limited = run_with_heap_limit(&args, Some(HEAP_LIMIT_MB));
        assert!(
            limited.status.success(),
            "`{stage}` did not fit in {HEAP_LIMIT_MB} MB of heap: {}",
            common::stderr(&limited)
        );
        let events = common::events(&String::from_utf8_lossy(&limited.stdout));
        assert_eq!(common::status_of(&events, stage), "ran", "{events:?}");
    }
    // The limit does bite: a stage that needs more than it fails instead of passing by luck. (A
    // process starved this hard can hang in the standard library's out-of-memory report, whose
    // backtrace lock a failing panic already holds: it is given a minute and then killed.)
    let args = main_job_at_64(store, &["--only", "reconstructed", "--force", "reconstructed", "--jobs", "1"]);
    assert!(!finishes_successfully(&args, 24, std::time::Duration::from_secs(60)), "reconstruct ran in 24 MB of heap");
}

/// Runs `pipeline ARGS` under a heap limit of `limit_mb`; false if it fails or is still running
/// after `timeout` (then it is killed).
fn finishes_successfully(args: &[String], limit_mb: u64, timeout: std::time::Duration) -> bool {
    let mut command = Command::new(env!("CARGO_BIN_EXE_pipeline"));
    command.args(args).stdout(std::process::Stdio::null()).stderr(std::process::Stdio::null());
    limit_heap(&mut command, limit_mb);
    let mut child = command.spawn().unwrap();
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return status.success();
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            return false;
        }
        std::thread::sleep(std::time::Duration::from_millis(100));
    }
}
