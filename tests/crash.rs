//! Crash safety and concurrency: SIGKILL at random instants never leaves a torn object or record,
//! the rerun recomputes exactly the stages that had not finished, and `fsck` is clean; two runs
//! on one store at once compute every stage once and agree.

mod common;
use common::{events, Workspace};
use std::collections::BTreeSet;
use std::time::Duration;

/// Twelve stages in three layers; large outputs so that kills land inside writes too.
fn layered_pipeline() -> String {
    let mut text = String::from("[pipeline]\nname = \"crash\"\n");
    for i in 0..4 {
        text += &format!(
            "\n[stage.n{i}]\nkind = \"number\"\nvalue = {i}\ndelay_ms = {}\npadding_bytes = 3000000\ntag = \"n{i}\"\n",
            20 + 10 * i
        );
    }
    for i in 0..4 {
        text += &format!(
            "\n[stage.a{i}]\nkind = \"add\"\ninputs = {{ a = \"n{i}\", b = \"n{}\" }}\ndelay_ms = 30\ntag = \"a{i}\"\n",
            (i + 1) % 4
        );
    }
    for i in 0..4 {
        text += &format!(
            "\n[stage.b{i}]\nkind = \"add\"\ninputs = {{ a = \"a{i}\", b = \"a{}\" }}\ndelay_ms = 20\ntag = \"b{i}\"\n",
            (i + 2) % 4
        );
    }
    text
}

/// A deterministic pseudo-random sequence (xorshift), so a failure can be replayed.
struct Sequence(u64);
impl Sequence {
    fn next_below(&mut self, bound: u64) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0 % bound
    }
}

#[test]
fn sigkill_at_random_instants_then_resume() {
    let mut random = Sequence(0x5eed_cafe);
    let ws = Workspace::new();
    ws.write("p.toml", &layered_pipeline());
    let mut interrupted_midway = 0;
    for round in 0..10 {
        // Each round changes the padding, so every round has work to interrupt.
        let set = format!("n{}.padding_bytes={}", round % 4, 3_000_000 + round);
        let logged_before = ws.log().len();
        let mut child = ws.command(&["run", "p.toml", "--jobs", "2", "--set", &set]).spawn().unwrap();
        // Kill after a random number of stages have computed, plus a random delay, so kills land
        // mid-run (inside computations and writes) however fast or loaded the machine is.
        let wanted = logged_before + 1 + random.next_below(10) as usize;
        let deadline = std::time::Instant::now() + Duration::from_secs(20);
        while ws.log().len() < wanted && std::time::Instant::now() < deadline && child.try_wait().unwrap().is_none() {
            std::thread::sleep(Duration::from_millis(2));
        }
        std::thread::sleep(Duration::from_millis(random.next_below(40)));
        let _ = child.kill(); // SIGKILL on Unix
        let _ = child.wait();
        let finished_before = cached_in_plan_with(&ws, &set);
        if !finished_before.is_empty() && finished_before.len() < 12 {
            interrupted_midway += 1;
        }
        let out = events(&ws.ok(&["run", "p.toml", "--json", "--jobs", "2", "--set", &set]));
        let cached: BTreeSet<String> =
            out.iter().filter(|(_, e)| e["status"] == "cached").map(|(k, _)| k.clone()).collect();
        let ran: BTreeSet<String> = out.iter().filter(|(_, e)| e["status"] == "ran").map(|(k, _)| k.clone()).collect();
        assert_eq!(cached.len() + ran.len(), 12, "round {round}: every stage finishes: {out:?}");
        assert!(finished_before.is_subset(&cached), "round {round}: a stage finished before the kill was recomputed");
        // Stages downstream of unfinished ones may still be cached through early cutoff, so
        // `ran` is at most, not exactly, the complement.
        assert!(ran.is_disjoint(&finished_before));
        let fsck = ws.run(&["fsck"]);
        assert!(fsck.status.success(), "round {round}: fsck after a crash: {}", String::from_utf8_lossy(&fsck.stdout));
    }
    assert!(interrupted_midway >= 3, "only {interrupted_midway} kills landed mid-run: the test lost its teeth");
}

fn cached_in_plan_with(ws: &Workspace, set: &str) -> BTreeSet<String> {
    ws.ok(&["plan", "p.toml", "--set", set])
        .lines()
        .filter(|l| l.split_whitespace().nth(1) == Some("cached"))
        .map(|l| l.split_whitespace().next().unwrap().to_string())
        .collect()
}

#[test]
fn two_processes_on_one_store() {
    let ws = Workspace::new();
    ws.write("p.toml", &layered_pipeline().replace("padding_bytes = 3000000", "padding_bytes = 1000"));
    let first =
        ws.command(&["run", "p.toml", "--json", "--jobs", "2"]).stdout(std::process::Stdio::piped()).spawn().unwrap();
    let second =
        ws.command(&["run", "p.toml", "--json", "--jobs", "3"]).stdout(std::process::Stdio::piped()).spawn().unwrap();
    let first = first.wait_with_output().unwrap();
    let second = second.wait_with_output().unwrap();
    assert!(first.status.success() && second.status.success());
    let outputs = |o: &std::process::Output| {
        events(&String::from_utf8_lossy(&o.stdout))
            .into_iter()
            .filter(|(k, _)| k != "summary")
            .map(|(k, e)| (k, e["outputs"].clone()))
            .collect::<Vec<_>>()
    };
    assert_eq!(outputs(&first), outputs(&second), "both runs finish with the same results");
    let mut log = ws.log();
    log.sort();
    let unique: BTreeSet<&String> = log.iter().collect();
    assert_eq!(log.len(), unique.len(), "a stage was computed twice: {log:?}");
    assert_eq!(unique.len(), 12);
    assert!(ws.run(&["fsck"]).status.success());
}

#[test]
fn ctrl_c_stops_cleanly_and_the_rerun_finishes() {
    let ws = Workspace::new();
    ws.write(
        "p.toml",
        "[stage.quick]\nkind = \"number\"\nvalue = 1\ntag = \"quick\"\n\n[stage.slow]\nkind = \"number\"\nvalue = 2\ndelay_ms = 20000\ntag = \"slow\"\n\n[stage.after]\nkind = \"add\"\ninputs = { a = \"slow\" }\ntag = \"after\"\n",
    );
    let child =
        ws.command(&["run", "p.toml", "--json", "--jobs", "2"]).stdout(std::process::Stdio::piped()).spawn().unwrap();
    // Once `quick` has computed, the run is under way (and its interrupt handler installed).
    let deadline = std::time::Instant::now() + Duration::from_secs(20);
    while !ws.log().contains(&"quick".to_string()) && std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(100));
    // SAFETY: sending a signal to our own child process.
    unsafe { libc::kill(child.id() as i32, libc::SIGINT) };
    let started = std::time::Instant::now();
    let out = child.wait_with_output().unwrap();
    assert!(started.elapsed() < Duration::from_secs(5), "the slow stage must notice the interrupt");
    assert_eq!(out.status.code(), Some(130));
    let ev = events(&String::from_utf8_lossy(&out.stdout));
    assert_eq!(ev["quick"]["status"], "ran");
    assert_eq!(ev["slow"]["status"], "skipped");
    assert_eq!(ev["after"]["status"], "skipped");
    assert!(ws.run(&["fsck"]).status.success());
    ws.write(
        "p.toml",
        &std::fs::read_to_string(ws.path().join("p.toml")).unwrap().replace("delay_ms = 20000", "delay_ms = 50"),
    );
    let rerun = events(&ws.ok(&["run", "p.toml", "--json"]));
    assert_eq!(rerun["quick"]["status"], "cached");
    assert_eq!(rerun["after"]["status"], "ran");
}
