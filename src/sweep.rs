//! Parameter sweeps: the cartesian product of `--set S.P=V1,V2,…` values, merged into one DAG in
//! which stages that are identical across points (same kind, parameters and upstream stages) are
//! one node, so shared prefixes are computed once.

use crate::config::{self, Override, Pipeline};
use crate::diagnostics::ConfigError;
use crate::executor::{Dag, Node};
use crate::keys::canonical_json;
use stage_api::Registry;
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// One swept parameter and its values (TOML value texts).
#[derive(Debug, Clone)]
pub struct Axis {
    pub stage: String,
    pub param: String,
    pub values: Vec<String>,
}

impl Axis {
    pub fn parse(arg: &str) -> Result<Axis, ConfigError> {
        let single = Override::parse(arg)?;
        let values = split_top_level(&single.value);
        if values.iter().any(|v| v.is_empty()) {
            return Err(ConfigError::plain(
                format!("`--set {arg}` has an empty value"),
                "separate values with commas, e.g. `--set resample.bins=16,32,64`",
            ));
        }
        Ok(Axis { stage: single.stage, param: single.param, values })
    }

    pub fn name(&self) -> String {
        format!("{}.{}", self.stage, self.param)
    }
}

/// Splits on commas that are not inside quotes, brackets or braces.
fn split_top_level(text: &str) -> Vec<String> {
    let mut parts = vec![];
    let mut depth = 0i32;
    let mut quote: Option<char> = None;
    let mut current = String::new();
    for c in text.chars() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), _) => {}
            (None, '"' | '\'') => quote = Some(c),
            (None, '[' | '{') => depth += 1,
            (None, ']' | '}') => depth -= 1,
            (None, ',') if depth == 0 => {
                parts.push(current.trim().to_string());
                current.clear();
                continue;
            }
            _ => {}
        }
        current.push(c);
    }
    parts.push(current.trim().to_string());
    parts
}

pub struct Point {
    /// (axis name, value text)
    pub settings: Vec<(String, String)>,
    pub pipeline: Arc<Pipeline>,
    /// Stage index in `pipeline` -> node in the merged DAG.
    pub nodes: Vec<usize>,
}

pub struct Sweep {
    pub axes: Vec<Axis>,
    pub points: Vec<Point>,
    pub dag: Dag,
    /// Stage instances if every point ran on its own.
    pub naive_stage_count: usize,
}

/// `only`: the stages to run (with what they depend on); empty for all.
pub fn build(
    path: &Path,
    fixed: &[Override],
    axes: Vec<Axis>,
    only: &[String],
    registry: &Registry,
) -> Result<Sweep, ConfigError> {
    let mut combos: Vec<Vec<(String, String)>> = vec![vec![]];
    for axis in &axes {
        combos = combos
            .into_iter()
            .flat_map(|c| axis.values.iter().map(move |v| [c.clone(), vec![(axis.name(), v.clone())]].concat()))
            .collect();
    }
    let mut nodes: Vec<Node> = vec![];
    let mut by_identity: BTreeMap<String, usize> = BTreeMap::new();
    let mut points = vec![];
    let mut naive_stage_count = 0;
    for settings in combos {
        let mut overrides = fixed.to_vec();
        for (axis, (_, value)) in axes.iter().zip(&settings) {
            overrides.push(Override { stage: axis.stage.clone(), param: axis.param.clone(), value: value.clone() });
        }
        let full = config::load(path, &overrides, registry)?;
        if let Some(unknown) = only.iter().find(|name| full.stage_index(name).is_none()) {
            let known: Vec<&str> = full.stages.iter().map(|s| s.name.as_str()).collect();
            return Err(ConfigError::plain(
                format!("--only {unknown}: the pipeline {} has no stage `{unknown}`", path.display()),
                crate::diagnostics::suggestion("stages", unknown, known),
            ));
        }
        let pipeline = Arc::new(full.restricted_to(only));
        naive_stage_count += pipeline.stages.len();
        let mut identities: Vec<String> = vec![String::new(); pipeline.stages.len()];
        let mut point_nodes = vec![usize::MAX; pipeline.stages.len()];
        for &s in &pipeline.order {
            let stage = &pipeline.stages[s];
            let deps: Vec<(String, usize, String)> =
                stage.inputs.iter().map(|e| (e.port.clone(), point_nodes[e.from], e.from_port.clone())).collect();
            let upstream: Vec<String> =
                stage.inputs.iter().map(|e| format!("{}:{}:{}", e.port, identities[e.from], e.from_port)).collect();
            let identity = blake3::hash(
                format!(
                    "{}\0{}\0{}\0{}\0{}",
                    stage.name,
                    stage.kind.kind(),
                    stage.kind.version(),
                    canonical_json(&stage.params_json),
                    upstream.join("\0")
                )
                .as_bytes(),
            )
            .to_hex()
            .to_string();
            let node = *by_identity.entry(identity.clone()).or_insert_with(|| {
                nodes.push(Node { label: stage.name.clone(), pipeline: pipeline.clone(), stage: s, deps });
                nodes.len() - 1
            });
            identities[s] = identity;
            point_nodes[s] = node;
        }
        points.push(Point { settings, pipeline, nodes: point_nodes });
    }
    let order = merged_order(&points, nodes.len());
    Ok(Sweep { axes, points, dag: Dag { nodes, order }, naive_stage_count })
}

/// Nodes were created in per-point dependency order, so creation order is a valid order.
fn merged_order(_points: &[Point], count: usize) -> Vec<usize> {
    (0..count).collect()
}

/// Which metric each table column shows: `STAGE.METRIC`, or a bare `METRIC` found in any stage.
pub fn metric_value(point: &Point, results: &[Option<crate::executor::NodeResult>], metric: &str) -> Option<f64> {
    let (stage, name) = match metric.split_once('.') {
        Some((s, m)) if point.pipeline.stage_index(s).is_some() => (Some(s), m),
        _ => (None, metric),
    };
    for &s in point.pipeline.order.iter().rev() {
        if stage.is_some_and(|wanted| point.pipeline.stages[s].name != wanted) {
            continue;
        }
        if let Some(value) = results[point.nodes[s]].as_ref().and_then(|r| r.metrics.get(name)) {
            return Some(value.0);
        }
    }
    None
}

/// Every metric any stage of the point reported, as `STAGE.METRIC`.
pub fn all_metrics(point: &Point, results: &[Option<crate::executor::NodeResult>]) -> Vec<String> {
    let mut names = vec![];
    for &s in &point.pipeline.order {
        if let Some(result) = results[point.nodes[s]].as_ref() {
            for metric in result.metrics.keys() {
                names.push(format!("{}.{metric}", point.pipeline.stages[s].name));
            }
        }
    }
    names
}
