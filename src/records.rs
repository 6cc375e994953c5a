//! What every point of a sweep recorded: its settings and, per stage, status, wall and CPU time
//! and metrics. Reports are drawn from these, and they are written beside a report as JSON and
//! CSV so that other tools can read them.

use crate::executor::NodeResult;
use crate::sweep::Sweep;
use serde::Serialize;
use std::collections::BTreeMap;

#[derive(Debug, Clone, Serialize)]
pub struct PointRecord {
    pub series: String,
    /// (axis, value)
    pub settings: Vec<(String, String)>,
    pub stages: Vec<StageRecord>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StageRecord {
    pub stage: String,
    pub kind: String,
    /// The stage's cache key: points that share a stage share its key.
    pub key: Option<String>,
    /// ran, cached, failed or skipped (in the run that made the report).
    pub status: String,
    /// What the stage's run took when it ran, also if it is cached now.
    pub wall_seconds: Option<f64>,
    pub cpu_seconds: Option<f64>,
    pub metrics: BTreeMap<String, f64>,
    pub message: Option<String>,
    /// What the stage warned of when it ran.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub warnings: Vec<String>,
}

/// Besides its own metrics every stage has these: what its run took (from its record, so also
/// for a cached stage).
pub const TIME_METRICS: [&str; 2] = ["wall_seconds", "cpu_seconds"];

pub fn collect(sweep: &Sweep, results: &[NodeResult]) -> Vec<PointRecord> {
    sweep
        .points
        .iter()
        .map(|point| PointRecord {
            series: point.series.clone(),
            settings: point.settings.clone(),
            stages: point
                .pipeline
                .order
                .iter()
                .map(|&s| {
                    let result = &results[point.nodes[s]];
                    let stage = &point.pipeline.stages[s];
                    StageRecord {
                        stage: stage.name.clone(),
                        kind: stage.kind.kind().to_string(),
                        key: result.key.clone(),
                        status: result.status.as_str().to_string(),
                        wall_seconds: result.record.as_ref().map(|r| r.provenance.wall_seconds),
                        cpu_seconds: result.record.as_ref().map(|r| r.provenance.cpu_seconds),
                        metrics: result.metrics.iter().map(|(k, v)| (k.clone(), v.0)).collect(),
                        message: result.message.clone(),
                        warnings: result.warnings().to_vec(),
                    }
                })
                .collect(),
        })
        .collect()
}

impl PointRecord {
    pub fn setting(&self, axis: &str) -> Option<&str> {
        self.settings.iter().find(|(name, _)| name == axis).map(|(_, v)| v.as_str())
    }

    /// A coordinate: an axis (its value as a number), or else a [`metric`](Self::metric).
    pub fn value(&self, name: &str) -> Option<f64> {
        match self.setting(name) {
            Some(setting) => setting.parse().ok(),
            None => self.metric(name),
        }
    }

    /// `STAGE.METRIC` (including the stage's [`TIME_METRICS`]); a bare time metric, summed over
    /// the point's stages; or a bare `METRIC`, from the last stage that has it.
    pub fn metric(&self, name: &str) -> Option<f64> {
        if let Some((stage, metric)) = name.split_once('.') {
            if let Some(stage) = self.stages.iter().find(|s| s.stage == stage) {
                return stage.value(metric);
            }
        }
        if TIME_METRICS.contains(&name) {
            let times: Option<Vec<f64>> = self.stages.iter().map(|s| s.value(name)).collect();
            return times.map(|t| t.iter().sum());
        }
        self.stages.iter().rev().find_map(|s| s.value(name))
    }

    /// Every metric a stage of the point reported, as `STAGE.METRIC`.
    pub fn metric_names(&self) -> impl Iterator<Item = String> + '_ {
        self.stages.iter().flat_map(|s| s.metrics.keys().map(move |m| format!("{}.{m}", s.stage)))
    }

    /// The settings as `axis=value` pairs.
    pub fn describe(&self, skip: &[String]) -> String {
        let parts: Vec<String> =
            self.settings.iter().filter(|(a, _)| !skip.contains(a)).map(|(a, v)| format!("{a}={v}")).collect();
        parts.join(" ")
    }
}

impl StageRecord {
    fn value(&self, metric: &str) -> Option<f64> {
        match metric {
            "wall_seconds" => self.wall_seconds,
            "cpu_seconds" => self.cpu_seconds,
            _ => self.metrics.get(metric).copied(),
        }
    }
}

/// One row per point and stage; metrics as `name=value` pairs separated by `;`.
pub fn to_csv(records: &[PointRecord]) -> String {
    let mut out = String::from("series,settings,stage,kind,status,wall_seconds,cpu_seconds,metrics\n");
    let number = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
    for point in records {
        for stage in &point.stages {
            let metrics: Vec<String> = stage.metrics.iter().map(|(k, v)| format!("{k}={v}")).collect();
            out.push_str(&format!(
                "{},\"{}\",{},{},{},{},{},\"{}\"\n",
                point.series,
                point.describe(&[]),
                stage.stage,
                stage.kind,
                stage.status,
                number(stage.wall_seconds),
                number(stage.cpu_seconds),
                metrics.join(";")
            ));
        }
    }
    out
}
