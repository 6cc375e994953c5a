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

/// One swept axis: one or more parameters that move together, value by value (e.g. the material
/// of the dense and of the sparse capture). Values are TOML value texts.
#[derive(Debug, Clone)]
pub struct Axis {
    pub name: String,
    /// (stage, parameter)
    pub params: Vec<(String, String)>,
    /// `values[i][j]`: value `i` of parameter `j`.
    pub values: Vec<Vec<String>>,
}

impl Axis {
    /// `STAGE.PARAM=V1,V2,…` from the command line.
    pub fn parse(arg: &str) -> Result<Axis, ConfigError> {
        let single = Override::parse(arg)?;
        let values = split_top_level(&single.value);
        if values.iter().any(|v| v.is_empty()) {
            return Err(ConfigError::plain(
                format!("`--set {arg}` has an empty value"),
                "separate values with commas, e.g. `--set resample.bins=16,32,64`",
            ));
        }
        Ok(Axis {
            name: format!("{}.{}", single.stage, single.param),
            params: vec![(single.stage, single.param)],
            values: values.into_iter().map(|v| vec![v]).collect(),
        })
    }

    pub fn overrides(&self, index: usize) -> impl Iterator<Item = Override> + '_ {
        self.params.iter().zip(&self.values[index]).map(|((stage, param), value)| Override {
            stage: stage.clone(),
            param: param.clone(),
            value: value.clone(),
        })
    }

    /// How a value shows in tables: the first parameter's value, strings unquoted.
    pub fn label(&self, index: usize) -> String {
        let text = &self.values[index][0];
        match format!("v = {text}").parse::<toml::Table>() {
            Ok(table) => match &table["v"] {
                toml::Value::String(s) => s.clone(),
                _ => text.clone(),
            },
            Err(_) => text.clone(),
        }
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
    /// The series (of a sweep file) the point belongs to; empty on the command line.
    pub series: String,
    /// (axis name, value label)
    pub settings: Vec<(String, String)>,
    pub pipeline: Arc<Pipeline>,
    /// Stage index in `pipeline` -> node in the merged DAG.
    pub nodes: Vec<usize>,
}

impl Point {
    pub fn setting(&self, axis: &str) -> Option<&str> {
        self.settings.iter().find(|(name, _)| name == axis).map(|(_, v)| v.as_str())
    }
}

pub struct Sweep {
    /// Every axis name of every series, in order of first appearance.
    pub axes: Vec<String>,
    pub points: Vec<Point>,
    pub dag: Dag,
    /// Stage instances if every point ran on its own.
    pub naive_stage_count: usize,
}

/// One series: the cartesian product of its axes over one pipeline file.
pub struct Series<'a> {
    pub name: &'a str,
    pub path: &'a Path,
    pub fixed: &'a [Override],
    pub axes: &'a [Axis],
    /// The stages to run (with what they depend on); empty for all.
    pub only: &'a [String],
}

/// Merges the points of any number of series into one DAG: a stage that is identical across
/// points (same name, kind, version, parameters and upstream stages) is one node.
#[derive(Default)]
pub struct Builder {
    nodes: Vec<Node>,
    by_identity: BTreeMap<String, usize>,
    points: Vec<Point>,
    axes: Vec<String>,
    naive_stage_count: usize,
}

impl Builder {
    pub fn add(&mut self, series: &Series, registry: &Registry) -> Result<(), ConfigError> {
        for axis in series.axes {
            if !self.axes.contains(&axis.name) {
                self.axes.push(axis.name.clone());
            }
        }
        for choice in cartesian(series.axes) {
            let mut overrides = series.fixed.to_vec();
            for (axis, &i) in series.axes.iter().zip(&choice) {
                overrides.extend(axis.overrides(i));
            }
            let settings = series.axes.iter().zip(&choice).map(|(a, &i)| (a.name.clone(), a.label(i))).collect();
            let pipeline = Arc::new(load_restricted(series.path, &overrides, series.only, registry)?);
            self.add_point(series.name, settings, pipeline);
        }
        Ok(())
    }

    fn add_point(&mut self, series: &str, settings: Vec<(String, String)>, pipeline: Arc<Pipeline>) {
        self.naive_stage_count += pipeline.stages.len();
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
            let nodes = &mut self.nodes;
            let node = *self.by_identity.entry(identity.clone()).or_insert_with(|| {
                nodes.push(Node { label: stage.name.clone(), pipeline: pipeline.clone(), stage: s, deps });
                nodes.len() - 1
            });
            identities[s] = identity;
            point_nodes[s] = node;
        }
        self.points.push(Point { series: series.to_string(), settings, pipeline, nodes: point_nodes });
    }

    pub fn finish(self) -> Sweep {
        // Nodes were created in per-point dependency order, so creation order is a valid order.
        let order = (0..self.nodes.len()).collect();
        Sweep {
            axes: self.axes,
            points: self.points,
            dag: Dag { nodes: self.nodes, order },
            naive_stage_count: self.naive_stage_count,
        }
    }
}

/// Every combination of value indices, the last axis varying fastest.
fn cartesian(axes: &[Axis]) -> Vec<Vec<usize>> {
    let mut combos: Vec<Vec<usize>> = vec![vec![]];
    for axis in axes {
        combos = combos
            .into_iter()
            .flat_map(|c| (0..axis.values.len()).map(move |i| [c.clone(), vec![i]].concat()))
            .collect();
    }
    combos
}

fn load_restricted(
    path: &Path,
    overrides: &[Override],
    only: &[String],
    registry: &Registry,
) -> Result<Pipeline, ConfigError> {
    let full = config::load(path, overrides, registry)?;
    if let Some(unknown) = only.iter().find(|name| full.stage_index(name).is_none()) {
        let known: Vec<&str> = full.stages.iter().map(|s| s.name.as_str()).collect();
        return Err(ConfigError::plain(
            format!("--only {unknown}: the pipeline {} has no stage `{unknown}`", path.display()),
            crate::diagnostics::suggestion("stages", unknown, known),
        ));
    }
    Ok(full.restricted_to(only))
}

/// The command line's sweep: one series.
pub fn build(
    path: &Path,
    fixed: &[Override],
    axes: Vec<Axis>,
    only: &[String],
    registry: &Registry,
) -> Result<Sweep, ConfigError> {
    let mut builder = Builder::default();
    builder.add(&Series { name: "", path, fixed, axes: &axes, only }, registry)?;
    Ok(builder.finish())
}
