//! Running the program: its own process group (so Ctrl-C, a timeout or a cancelled run kills it
//! and everything it started), a small fixed environment, stdout and stderr into one log.

use super::sandbox::Sandbox;
use super::CommandParams;
use stage_api::{Context, StageError};
use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::Path;
use std::process::{ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// Inherited from the caller's environment; everything else a program sees is set here.
const PASSED_ON: [&str; 5] = ["PATH", "HOME", "LANG", "LC_ALL", "TZ"];
/// How often a waiting stage looks at Ctrl-C and the clock.
const POLL: Duration = Duration::from_millis(20);
/// How long a program has to exit after SIGTERM before it is killed.
const GRACE: Duration = Duration::from_secs(2);

fn failed(message: String) -> StageError {
    StageError::Failed(message)
}

/// `PIPELINE_INPUT_BRRDF` for port `brrdf` (`-` becomes `_`).
fn variable(prefix: &str, port: &str) -> String {
    format!("{prefix}{}", port.to_ascii_uppercase().replace('-', "_"))
}

pub fn run(
    program: &Path,
    args: &[String],
    sandbox: &Sandbox,
    params: &CommandParams,
    ctx: &dyn Context,
) -> Result<ExitStatus, StageError> {
    let log_path = sandbox.log_path();
    let log = std::fs::File::create(&log_path).map_err(|e| failed(format!("cannot create the log: {e}")))?;
    let log_err = log.try_clone().map_err(|e| failed(format!("cannot share the log: {e}")))?;
    let root = sandbox.root();
    let mut command = std::process::Command::new(program);
    command.args(args).current_dir(root).env_clear().stdin(Stdio::null()).stdout(log).stderr(log_err).process_group(0);
    for name in PASSED_ON {
        if let Some(value) = std::env::var_os(name) {
            command.env(name, value);
        }
    }
    command
        .env("PIPELINE_WORK_DIR", root)
        .env("PIPELINE_PARAMS", root.join("params.json"))
        .env("PIPELINE_METRICS", sandbox.metrics_path())
        .env("PIPELINE_INPUTS", root.join("inputs"))
        .env("PIPELINE_OUTPUTS", root.join("outputs"))
        .env("TMPDIR", root.join("tmp"));
    for entry in std::fs::read_dir(root.join("inputs")).map_err(|e| failed(e.to_string()))? {
        let port = entry.map_err(|e| failed(e.to_string()))?.file_name().to_string_lossy().to_string();
        command.env(variable("PIPELINE_INPUT_", &port), sandbox.input_dir(&port));
    }
    for (port, _) in params.outputs.ports() {
        command.env(variable("PIPELINE_OUTPUT_", &port), sandbox.output_dir(&port));
    }
    command.envs(&params.env);
    // SAFETY: the hook makes one system call between fork and exec (see `pages`).
    unsafe {
        command.pre_exec(|| {
            crate::pages::restore_default_in_child();
            Ok(())
        });
    }
    let mut child = command.spawn().map_err(|e| failed(format!("cannot start {}: {e}", program.display())))?;
    let group = child.id() as i32;
    let (done, exited) = mpsc::channel();
    let waiter = std::thread::spawn(move || {
        let _ = done.send(child.wait());
    });
    let started = Instant::now();
    let limit = (params.timeout_seconds > 0.0).then(|| Duration::from_secs_f64(params.timeout_seconds));
    let outcome = loop {
        match exited.recv_timeout(POLL) {
            Ok(status) => break Ok(status.map_err(|e| failed(format!("waiting for the program failed: {e}")))?),
            Err(mpsc::RecvTimeoutError::Disconnected) => break Err(failed("the program's waiter vanished".into())),
            Err(mpsc::RecvTimeoutError::Timeout) => {}
        }
        if ctx.cancelled() {
            stop_group(group, &exited);
            break Err(StageError::Cancelled);
        }
        if limit.is_some_and(|limit| started.elapsed() > limit) {
            stop_group(group, &exited);
            break Err(failed(format!(
                "`{}` ran longer than timeout_seconds = {} and was killed; the end of its log:\n{}",
                program.display(),
                params.timeout_seconds,
                tail(&log_path, 20)
            )));
        }
    };
    // Whatever the program left running in its group (a background job) goes with it.
    signal_group(group, libc::SIGKILL);
    let _ = waiter.join();
    outcome
}

fn signal_group(group: i32, signal: i32) {
    // SAFETY: kill(2) with a negative pid signals that process group; no memory is involved.
    unsafe {
        libc::kill(-group, signal);
    }
}

/// SIGTERM to the whole group, then SIGKILL if the leader has not exited within the grace time.
fn stop_group(group: i32, exited: &mpsc::Receiver<std::io::Result<ExitStatus>>) {
    signal_group(group, libc::SIGTERM);
    if exited.recv_timeout(GRACE).is_err() {
        signal_group(group, libc::SIGKILL);
        let _ = exited.recv();
    }
}

/// "exited with status 3" / "was killed by signal 9".
pub fn describe(status: ExitStatus) -> String {
    match (status.code(), status.signal()) {
        (Some(code), _) => format!("exited with status {code}"),
        (None, Some(signal)) => format!("was killed by signal {signal}"),
        _ => "failed".into(),
    }
}

/// The last `lines` lines of a log (reading only its end), indented.
pub fn tail(path: &Path, lines: usize) -> String {
    use std::io::{Read, Seek, SeekFrom};
    const WINDOW: u64 = 16 * 1024;
    let Ok(mut file) = std::fs::File::open(path) else { return "  (no log)".into() };
    let length = file.metadata().map(|m| m.len()).unwrap_or(0);
    let _ = file.seek(SeekFrom::Start(length.saturating_sub(WINDOW)));
    let mut bytes = vec![];
    let _ = file.read_to_end(&mut bytes);
    let text = String::from_utf8_lossy(&bytes);
    let all: Vec<&str> = text.lines().collect();
    if all.is_empty() {
        return "  (the log is empty)".into();
    }
    all[all.len().saturating_sub(lines)..].iter().map(|l| format!("  | {l}")).collect::<Vec<_>>().join("\n")
}
