//! What a stage's batch job asks Slurm for: the kind's CPUs and time, memory from the size of the
//! stage's inputs (a measured factor per kind), all clamped to what the partition's largest node
//! offers — except what the stage's `slurm = { … }` asks explicitly, which is passed as written
//! (and reported if the partition cannot run it).

use crate::config::Stage;
use stage_api::JobResources;
use std::process::Command;

/// Margin over the measured peak memory per input byte (peaks vary with the data).
pub const MEMORY_MARGIN: f64 = 1.25;

/// The largest node of a partition, as `sinfo` reports it.
#[derive(Debug, Clone, PartialEq)]
pub struct PartitionLimits {
    pub partition: String,
    pub cpus: u32,
    pub memory_mb: u64,
    /// `None`: no time limit.
    pub time_limit_minutes: Option<u64>,
}

/// Asks `sinfo` once for the partition (`None`: the default one).
pub fn query_partition(partition: Option<&str>) -> Result<PartitionLimits, String> {
    let mut command = Command::new("sinfo");
    command.args(["--noheader", "--format=%P|%c|%m|%l"]);
    if let Some(p) = partition {
        command.arg(format!("--partition={p}"));
    }
    let output = command.output().map_err(|e| format!("cannot run sinfo: {e}"))?;
    if !output.status.success() {
        return Err(format!("sinfo failed: {}", String::from_utf8_lossy(&output.stderr).trim()));
    }
    parse_sinfo(&String::from_utf8_lossy(&output.stdout), partition)
}

/// Lines `PARTITION|CPUS|MEMORY_MB|TIMELIMIT` (the default partition marked `*`); a partition
/// with several node groups has several lines, and the largest node counts.
pub fn parse_sinfo(text: &str, partition: Option<&str>) -> Result<PartitionLimits, String> {
    let mut found: Option<PartitionLimits> = None;
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let fields: Vec<&str> = line.trim().split('|').collect();
        let [name, cpus, memory, time] = fields[..] else { return Err(format!("unexpected sinfo line `{line}`")) };
        let is_default = name.ends_with('*');
        let name = name.trim_end_matches('*');
        let wanted = match partition {
            Some(p) => name == p,
            None => is_default,
        };
        if !wanted {
            continue;
        }
        let number =
            |text: &str| text.trim_end_matches('+').parse::<u64>().map_err(|_| format!("sinfo: `{text}` in `{line}`"));
        let limits = PartitionLimits {
            partition: name.to_string(),
            cpus: number(cpus)? as u32,
            memory_mb: number(memory)?,
            time_limit_minutes: parse_time_limit(time)?,
        };
        found = Some(match found {
            None => limits,
            Some(f) => PartitionLimits {
                cpus: f.cpus.max(limits.cpus),
                memory_mb: f.memory_mb.max(limits.memory_mb),
                time_limit_minutes: f.time_limit_minutes.max(limits.time_limit_minutes),
                ..f
            },
        });
    }
    found.ok_or_else(|| match partition {
        Some(p) => format!("sinfo lists no partition `{p}`"),
        None => "sinfo lists no default partition".to_string(),
    })
}

/// Slurm's time formats: `infinite`, `MM`, `MM:SS`, `HH:MM:SS`, `D-HH`, `D-HH:MM`, `D-HH:MM:SS`.
pub fn parse_time_limit(text: &str) -> Result<Option<u64>, String> {
    if text == "infinite" || text == "UNLIMITED" {
        return Ok(None);
    }
    let bad = || format!("sinfo: time limit `{text}`");
    let (days, rest) = match text.split_once('-') {
        Some((d, rest)) => (d.parse::<u64>().map_err(|_| bad())?, rest),
        None => (0, text),
    };
    let parts: Vec<u64> = rest.split(':').map(|p| p.parse::<u64>().map_err(|_| bad())).collect::<Result<_, _>>()?;
    let minutes = match (text.contains('-'), parts.as_slice()) {
        (false, [m]) => *m,
        (false, [m, _s]) => *m,
        (_, [h, m, _s]) => h * 60 + m,
        (true, [h]) => h * 60,
        (true, [h, m]) => h * 60 + m,
        _ => return Err(bad()),
    };
    Ok(Some(days * 24 * 60 + minutes))
}

/// The request for one job of `stage` with `input_bytes` of input, within `limits` when known.
pub fn job_request(stage: &Stage, input_bytes: u64, limits: Option<&PartitionLimits>) -> JobResources {
    let job = &stage.job;
    let input_mb = input_bytes as f64 / 1e6;
    let memory = job.memory_mb + (MEMORY_MARGIN * job.memory_per_input_mb * input_mb).ceil() as u64;
    let mut request = JobResources { memory_mb: memory, memory_per_input_mb: 0.0, ..job.clone() };
    if let Some(limits) = limits {
        if stage.slurm.cpus.is_none() {
            request.cpus = request.cpus.min(limits.cpus).max(1);
        }
        if stage.slurm.memory_mb.is_none() {
            request.memory_mb = request.memory_mb.min(limits.memory_mb).max(1);
        }
        if let (None, Some(time)) = (stage.slurm.time_limit_minutes, limits.time_limit_minutes) {
            request.time_limit_minutes = request.time_limit_minutes.min(time).max(1);
        }
    }
    request
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sinfo_lines_give_the_largest_node_of_the_partition() {
        let text = "test*|2|21000|infinite\nbig|16|128000+|1-00:00:00\nbig|64|512000|2-12:00:00\n";
        let default = parse_sinfo(text, None).unwrap();
        assert_eq!(
            default,
            PartitionLimits { partition: "test".into(), cpus: 2, memory_mb: 21000, time_limit_minutes: None }
        );
        let big = parse_sinfo(text, Some("big")).unwrap();
        assert_eq!((big.cpus, big.memory_mb, big.time_limit_minutes), (64, 512000, Some(3600)));
        assert!(parse_sinfo(text, Some("gpu")).unwrap_err().contains("no partition `gpu`"));
        assert!(parse_sinfo("x|y\n", None).is_err());
    }

    #[test]
    fn every_time_format_of_slurm_parses() {
        for (text, minutes) in [
            ("infinite", None),
            ("30", Some(30)),
            ("30:15", Some(30)),
            ("2:30:00", Some(150)),
            ("1-02", Some(1560)),
            ("1-02:30", Some(1590)),
            ("1-02:30:00", Some(1590)),
        ] {
            assert_eq!(parse_time_limit(text).unwrap(), minutes, "{text}");
        }
        assert!(parse_time_limit("soon").is_err());
    }
}
