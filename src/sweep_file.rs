//! Sweep files: several sweeps (series) over one or more pipelines, declared in TOML, run as one
//! merged DAG, with the plots a report draws from their records.
//!
//! ```toml
//! [sweep]
//! pipeline = "capture.toml"           # relative to this file
//! description = "…"
//!
//! [set]                               # every point
//! "dense.width" = 32
//!
//! [axis.material]                     # parameters that move together, value by value
//! "dense.material" = ["dull_red", "speckled"]
//! "sparse.material" = ["dull_red", "speckled"]
//!
//! [axis.bins]
//! "brrdf.bins" = [16, 32, 64]
//!
//! [[series]]                          # the cartesian product of its axes
//! name = "bins"
//! axes = ["material", "bins"]
//! only = ["brrdf"]                    # optional: these stages and what they need
//!
//! [[plot]]                            # see `report::PlotSpec`
//! ```

use crate::config::{self, Override};
use crate::diagnostics::{ConfigError, SourceText};
use crate::html_report::PlotSpec;
use crate::sweep::Axis;
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use toml::Spanned;

pub struct SweepFile {
    pub path: PathBuf,
    pub description: String,
    pub series: Vec<SeriesSpec>,
    pub plots: Vec<PlotSpec>,
}

pub struct SeriesSpec {
    pub name: String,
    pub pipeline: PathBuf,
    pub fixed: Vec<Override>,
    pub axes: Vec<Axis>,
    pub only: Vec<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FileToml {
    sweep: Header,
    #[serde(default)]
    set: BTreeMap<String, toml::Value>,
    #[serde(default)]
    axis: BTreeMap<String, Spanned<AxisToml>>,
    #[serde(default)]
    series: Vec<SeriesToml>,
    #[serde(default)]
    plot: Vec<PlotSpec>,
}

/// "STAGE.PARAM" -> its values.
type AxisToml = BTreeMap<String, Spanned<Vec<toml::Value>>>;

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Header {
    pipeline: String,
    #[serde(default)]
    description: String,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SeriesToml {
    name: Spanned<String>,
    /// Another pipeline than the sweep's, relative to this file.
    pipeline: Option<String>,
    #[serde(default)]
    axes: Vec<Spanned<String>>,
    #[serde(default)]
    only: Vec<String>,
    /// Fixed parameters of this series only (after the file's `[set]`).
    #[serde(default)]
    set: BTreeMap<String, toml::Value>,
}

/// A sweep file has a top-level `[sweep]` table; a pipeline file has `[pipeline]`.
pub fn is_sweep_file(path: &Path) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|text| text.parse::<toml::Table>().ok())
        .is_some_and(|table| table.contains_key("sweep"))
}

pub fn load(path: &Path) -> Result<SweepFile, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        ConfigError::plain(
            format!("cannot read sweep file {}: {e}", path.display()),
            "check the path, e.g. `pipeline report pipelines/sweep.toml`",
        )
    })?;
    let source = SourceText::file(path.display().to_string(), text.clone());
    let file: FileToml = toml::from_str(&text).map_err(|e| config::syntax_error(&source, &e))?;
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let axes = file
        .axis
        .iter()
        .map(|(name, params)| Ok((name.clone(), axis(&source, name, params)?)))
        .collect::<Result<BTreeMap<String, Axis>, ConfigError>>()?;
    let global = overrides(&source, &file.set, "[set]")?;
    let mut series = vec![];
    for s in &file.series {
        if series.iter().any(|other: &SeriesSpec| &other.name == s.name.get_ref()) {
            return Err(ConfigError::at(&source, s.name.span(), "a second series of this name", "here")
                .help("give every [[series]] its own `name`"));
        }
        let mut chosen = vec![];
        for wanted in &s.axes {
            let axis = axes.get(wanted.get_ref()).ok_or_else(|| {
                ConfigError::at(&source, wanted.span(), format!("no axis `{}`", wanted.get_ref()), "used here").help(
                    crate::diagnostics::suggestion("axes", wanted.get_ref(), axes.keys().map(String::as_str).collect()),
                )
            })?;
            chosen.push(axis.clone());
        }
        let mut fixed = global.clone();
        fixed.extend(overrides(&source, &s.set, &format!("series `{}`", s.name.get_ref()))?);
        series.push(SeriesSpec {
            name: s.name.get_ref().clone(),
            pipeline: dir.join(s.pipeline.as_deref().unwrap_or(&file.sweep.pipeline)),
            fixed,
            axes: chosen,
            only: s.only.clone(),
        });
    }
    if series.is_empty() {
        return Err(ConfigError::plain(
            format!("the sweep file {} has no [[series]]", path.display()),
            "add `[[series]]` with a `name` and the `axes` it sweeps",
        ));
    }
    Ok(SweepFile { path: path.to_path_buf(), description: file.sweep.description, series, plots: file.plot })
}

fn axis(source: &SourceText, name: &str, params: &Spanned<AxisToml>) -> Result<Axis, ConfigError> {
    let mut parsed = vec![];
    let mut count: Option<usize> = None;
    for (key, values) in params.get_ref() {
        let (stage, param) = stage_param(source, params.span(), key, &format!("[axis.{name}]"))?;
        if values.get_ref().is_empty() || count.is_some_and(|n| n != values.get_ref().len()) {
            return Err(ConfigError::at(
                source,
                values.span(),
                "the parameters of one axis need as many values",
                "here",
            )
            .help(format!("give every parameter of [axis.{name}] the same (non-zero) number of values")));
        }
        count = Some(values.get_ref().len());
        parsed.push(((stage, param), values.get_ref().iter().map(value_text).collect::<Vec<_>>()));
    }
    let count = count.ok_or_else(|| {
        ConfigError::at(source, params.span(), format!("[axis.{name}] sets no parameter"), "here")
            .help("write e.g. `\"resample.bins\" = [16, 32, 64]`")
    })?;
    let values = (0..count).map(|i| parsed.iter().map(|(_, v)| v[i].clone()).collect()).collect();
    Ok(Axis { name: name.to_string(), params: parsed.into_iter().map(|(p, _)| p).collect(), values })
}

fn overrides(
    source: &SourceText,
    set: &BTreeMap<String, toml::Value>,
    place: &str,
) -> Result<Vec<Override>, ConfigError> {
    set.iter()
        .map(|(key, value)| {
            let (stage, param) = stage_param(source, 0..0, key, place)?;
            Ok(Override { stage, param, value: value_text(value) })
        })
        .collect()
}

fn stage_param(
    source: &SourceText,
    span: std::ops::Range<usize>,
    key: &str,
    place: &str,
) -> Result<(String, String), ConfigError> {
    match key.split_once('.') {
        Some((stage, param)) if !stage.is_empty() && !param.is_empty() => Ok((stage.into(), param.into())),
        _ => Err(ConfigError::at(source, span, format!("`{key}` in {place} is not \"STAGE.PARAM\""), "here")
            .help("quote the key and name the stage, e.g. `\"resample.bins\" = 32`")),
    }
}

/// A TOML value as the text `--set` takes.
fn value_text(value: &toml::Value) -> String {
    match value {
        toml::Value::String(s) => toml::Value::String(s.clone()).to_string(),
        other => other.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axis_values_become_the_toml_texts_that_set_takes() {
        let text = r#"
[sweep]
pipeline = "p.toml"
[axis.scene]
"render.spheres" = [[{ centre = [0.0, 1.5, 0.0], material = "measured" }], []]
"render.label" = ["a \"quoted\" name", "b"]
[[series]]
name = "s"
axes = ["scene"]
"#;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("sweep.toml");
        std::fs::write(&path, text).unwrap();
        let file = load(&path).unwrap();
        let axis = &file.series[0].axes[0];
        let value_of = |param: &str| {
            let j = axis.params.iter().position(|p| p.1 == param).unwrap();
            format!("v = {}", axis.values[0][j]).parse::<toml::Table>().unwrap()["v"].clone()
        };
        assert_eq!(value_of("spheres")[0]["centre"][1].as_float(), Some(1.5));
        assert_eq!(value_of("spheres")[0]["material"].as_str(), Some("measured"));
        assert_eq!(value_of("label").as_str(), Some("a \"quoted\" name"));
        assert_eq!(axis.label(0), "a \"quoted\" name");
        assert_eq!(file.series[0].pipeline, dir.path().join("p.toml"));
    }
}
