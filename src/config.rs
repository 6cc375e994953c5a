//! Pipeline files: TOML with a `[pipeline]` table and one `[stage.NAME]` table per stage.
//! Loading resolves kinds, parameters (with defaults, `--set` overrides and range checks) and
//! inputs, and checks the graph; every mistake becomes a [`ConfigError`] with a source span.

use crate::diagnostics::{suggestion, ConfigError, OverrideLine, SourceText};
use rayon::prelude::*;
use stage_api::{ArtifactSchema, ContentFile, DynKind, JobResources, ParsedParams, Port, Registry, Role};
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use toml::de::{DeTable, DeValue};
use toml::Spanned;

/// Keys of a stage table that are not parameters.
const RESERVED_STAGE_KEYS: [&str; 3] = ["kind", "inputs", "slurm"];
/// Where `--set` overrides are appended to the text, so their errors get spans too.
const OVERRIDE_TABLE: &str = "__set__";

/// `--set STAGE.PARAM=VALUE`, VALUE a TOML value.
#[derive(Debug, Clone, PartialEq)]
pub struct Override {
    pub stage: String,
    pub param: String,
    pub value: String,
}

impl Override {
    pub fn parse(arg: &str) -> Result<Override, ConfigError> {
        let bad = || {
            ConfigError::plain(
                format!("`--set {arg}` is not of the form STAGE.PARAM=VALUE"),
                "write e.g. `--set resample.bins=64` or `--set capture.material=\"dull_red\"`",
            )
        };
        let (target, value) = arg.split_once('=').ok_or_else(bad)?;
        let (stage, param) = target.trim().split_once('.').ok_or_else(bad)?;
        if stage.is_empty() || param.is_empty() {
            return Err(bad());
        }
        Ok(Override { stage: stage.into(), param: param.into(), value: value.trim().into() })
    }
}

/// A stage's `slurm = { cpus = …, memory_mb = …, time_limit_minutes = … }`: what it asks for
/// explicitly (the rest comes from the kind).
#[derive(Debug, Clone, Default, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlurmRequest {
    pub cpus: Option<u32>,
    pub memory_mb: Option<u64>,
    pub time_limit_minutes: Option<u64>,
}

/// An input connection: this stage's `port` reads `from`'s output `from_port`.
#[derive(Debug, Clone)]
pub struct Edge {
    pub port: String,
    pub from: usize,
    pub from_port: String,
}

#[derive(Clone)]
pub struct Stage {
    pub name: String,
    pub kind: Arc<dyn DynKind>,
    pub params: Arc<ParsedParams>,
    /// Parameters with defaults applied.
    pub params_json: serde_json::Value,
    /// Connected inputs, in the kind's port order.
    pub inputs: Vec<Edge>,
    /// The input ports for these parameters (for an open-input kind: one per named input).
    pub input_ports: Vec<Port>,
    /// The output ports for these parameters, each with its type's schema where one is known.
    pub output_ports: Vec<(Port, Option<ArtifactSchema>)>,
    pub role: Role,
    pub resources: Vec<String>,
    /// What a batch job of this stage asks the cluster for: the kind's defaults, overridden by
    /// the stage's `slurm = { cpus = …, memory_mb = …, time_limit_minutes = … }`.
    pub job: JobResources,
    /// What the stage's `slurm` table asked for explicitly: never clamped to the partition.
    pub slurm: SlurmRequest,
    /// Files outside the store whose content enters the key (`file`, a replayed dataset),
    /// listed and checked when the pipeline is loaded.
    pub content_files: Option<Arc<Vec<ContentFile>>>,
    pub span: Range<usize>,
}

pub struct Pipeline {
    pub path: PathBuf,
    pub dir: PathBuf,
    pub name: String,
    /// Store location from the `[pipeline]` table, relative to the file's directory.
    pub store: Option<PathBuf>,
    /// blake3 of the file's bytes (provenance).
    pub file_hash: String,
    pub source: SourceText,
    pub stages: Vec<Stage>,
    /// Stage indices in dependency order.
    pub order: Vec<usize>,
    /// The `--set` overrides it was loaded with (a batch job reloads it with the same).
    pub overrides: Vec<Override>,
}

impl Pipeline {
    pub fn stage_index(&self, name: &str) -> Option<usize> {
        self.stages.iter().position(|s| s.name == name)
    }

    /// The pipeline cut down to `targets` and every stage they depend on (all of it when
    /// `targets` is empty), for `--only`. Unknown names are reported by the caller.
    pub fn restricted_to(self, targets: &[String]) -> Pipeline {
        if targets.is_empty() {
            return self;
        }
        let mut keep = vec![false; self.stages.len()];
        let mut pending: Vec<usize> = targets.iter().filter_map(|t| self.stage_index(t)).collect();
        while let Some(s) = pending.pop() {
            if !std::mem::replace(&mut keep[s], true) {
                pending.extend(self.stages[s].inputs.iter().map(|e| e.from));
            }
        }
        let mut new_index = vec![usize::MAX; self.stages.len()];
        let mut stages = vec![];
        for (s, stage) in self.stages.iter().enumerate().filter(|(s, _)| keep[*s]) {
            new_index[s] = stages.len();
            stages.push(stage.clone());
        }
        for stage in &mut stages {
            for edge in &mut stage.inputs {
                edge.from = new_index[edge.from];
            }
        }
        let order = self.order.iter().filter(|&&s| keep[s]).map(|&s| new_index[s]).collect();
        Pipeline { stages, order, ..self }
    }
}

pub fn load(path: &Path, overrides: &[Override], registry: &Registry) -> Result<Pipeline, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        ConfigError::plain(
            format!("cannot read pipeline file {}: {e}", path.display()),
            "check the path; pipelines live in `pipelines/`, e.g. `pipeline run pipelines/capture.toml`",
        )
    })?;
    let file_hash = pipeline_cache::hash_bytes(text.as_bytes());
    let name = path.display().to_string();
    let source = if overrides.is_empty() {
        SourceText::file(name, text)
    } else {
        // The file alone first, so that its own syntax errors point into it, not into the
        // combined text.
        let file_source = SourceText::file(name, text);
        DeTable::parse(&file_source.text).map_err(|e| syntax_error(&file_source, &e))?;
        let (combined, lines) = with_overrides(&file_source.text, overrides);
        SourceText { name: file_source.name, text: Arc::new(combined), overrides: Arc::new(lines) }
    };
    let root = DeTable::parse(&source.text).map_err(|e| syntax_error(&source, &e))?;
    let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
    let dir = if dir.as_os_str().is_empty() { PathBuf::from(".") } else { dir };
    // Absolute, so that file-cache entries and provenance do not depend on the working directory.
    let dir = std::fs::canonicalize(&dir).unwrap_or(dir);
    let mut loader =
        Loader { source: &source, registry, overrides: BTreeMap::new(), dir: &dir, param_names: Default::default() };
    let root = root.get_ref();
    loader.check_top_level(root)?;
    let (name, store) = loader.pipeline_table(root, path)?;
    loader.collect_overrides(root)?;
    let stages = loader.stages(root)?;
    let nodes: Vec<crate::graph::StageNode> = stages
        .iter()
        .map(|s| crate::graph::StageNode {
            name: &s.name,
            span: s.span.clone(),
            inputs: s.inputs.iter().map(|e| e.from).collect(),
        })
        .collect();
    let order = crate::graph::check_acyclic(&source, &nodes)?;
    Ok(Pipeline {
        path: path.to_path_buf(),
        dir,
        name,
        store,
        file_hash,
        source,
        stages,
        order,
        overrides: overrides.to_vec(),
    })
}

/// The file's text with the overrides appended as a table, and where each override stands.
fn with_overrides(text: &str, overrides: &[Override]) -> (String, Vec<OverrideLine>) {
    let mut combined = format!("{text}\n\n# --set on the command line\n[{OVERRIDE_TABLE}]\n");
    let mut lines = vec![];
    for o in overrides {
        let target = format!("{}.{}", o.stage, o.param);
        let key_start = combined.len();
        combined.push_str(&format!("{:?}", target));
        let key = key_start..combined.len();
        combined.push_str(" = ");
        let value_start = combined.len();
        combined.push_str(&o.value);
        lines.push(OverrideLine { key, value_start, line_end: combined.len(), target, value: o.value.clone() });
        combined.push('\n');
    }
    (combined, lines)
}

/// A port or output name that becomes a directory and an environment-variable name.
pub(crate) fn is_plain_name(name: &str) -> bool {
    !name.is_empty() && name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
}

/// `--set stage.table.field=…` names a field of a table parameter: say how to set it.
fn nested_hint(stage: &str, key: &str, known: &[&str]) -> Option<String> {
    let (table, field) = key.split_once('.')?;
    known.contains(&table).then(|| {
        format!(
            "`{table}` is a table: set it whole, e.g. `--set '{stage}.{table}={{ {field} = … }}'` (fields not given take their defaults)"
        )
    })
}

/// serde speaks Rust; users read TOML.
fn plain_types(message: &str) -> String {
    let mut out = message.to_string();
    for (rust, toml) in [
        ("expected f64", "expected a number"),
        ("expected f32", "expected a number"),
        ("expected u64", "expected a whole number ≥ 0"),
        ("expected u32", "expected a whole number ≥ 0"),
        ("expected usize", "expected a whole number ≥ 0"),
        ("expected i64", "expected a whole number"),
        ("expected a boolean", "expected true or false"),
    ] {
        out = out.replace(rust, toml);
    }
    out
}

pub(crate) fn syntax_error(source: &SourceText, e: &toml::de::Error) -> ConfigError {
    let span = e.span().unwrap_or(0..0);
    let message = e.message().trim().to_string();
    if message.contains("duplicate") {
        let name = source.text.get(span.clone()).unwrap_or("").trim().to_string();
        return ConfigError::at(source, span, format!("`{name}` is defined twice"), "defined again here")
            .help("every stage (and every key) needs its own name: rename or remove one of the two");
    }
    ConfigError::at(source, span, format!("invalid TOML: {message}"), "here")
        .help("fix the TOML syntax at the marked place (strings need quotes, tables are `[stage.NAME]`)")
}

type Table<'i> = DeTable<'i>;

struct Loader<'a> {
    source: &'a SourceText,
    registry: &'a Registry,
    /// "STAGE.PARAM" -> (value span, value)
    overrides: BTreeMap<String, (Range<usize>, Spanned<DeValue<'a>>)>,
    /// The pipeline file's directory (absolute), against which stages resolve their paths.
    dir: &'a Path,
    /// Each kind's parameter names, from its defaults (made once per kind, not once per stage).
    param_names: std::sync::Mutex<std::collections::HashMap<&'static str, Arc<Vec<String>>>>,
}

fn entries<'t, 'i>(table: &'t Table<'i>) -> Vec<(&'t Spanned<toml::de::DeString<'i>>, &'t Spanned<DeValue<'i>>)> {
    let mut v: Vec<_> = table.iter().collect();
    v.sort_by_key(|(k, _)| k.span().start);
    v
}

impl<'a> Loader<'a> {
    fn err(&self, span: Range<usize>, message: impl Into<String>, label: impl Into<String>) -> ConfigError {
        ConfigError::at(self.source, span, message, label)
    }

    fn check_top_level(&self, root: &Table) -> Result<(), ConfigError> {
        for (key, _) in entries(root) {
            if !["pipeline", "stage", OVERRIDE_TABLE].contains(&key.get_ref().as_ref()) {
                return Err(self
                    .err(
                        key.span(),
                        format!("unknown top-level table `{}`", key.get_ref()),
                        "not part of a pipeline file",
                    )
                    .help(if key.get_ref().as_ref() == "sweep" {
                        format!(
                            "this is a sweep file: run it with `pipeline sweep {0}` or `pipeline report {0}`",
                            self.source.name
                        )
                    } else {
                        suggestion("tables", key.get_ref(), vec!["pipeline", "stage"])
                    }));
            }
        }
        if root.get("stage").is_none() {
            return Err(self
                .err(0..0, "the pipeline has no stages", "expected `[stage.NAME]` tables")
                .help("add a stage, e.g.\n[stage.capture]\nkind = \"capture\""));
        }
        Ok(())
    }

    fn pipeline_table(&self, root: &Table, path: &Path) -> Result<(String, Option<PathBuf>), ConfigError> {
        let default_name = path.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        let Some(table) = root.get("pipeline") else { return Ok((default_name, None)) };
        let table = self.as_table(table, "`[pipeline]` must be a table")?;
        let mut name = default_name;
        let mut store = None;
        for (key, value) in entries(table) {
            match key.get_ref().as_ref() {
                "name" => name = self.as_str(value, "`name`")?.to_string(),
                "store" => store = Some(PathBuf::from(self.as_str(value, "`store`")?)),
                "description" => {
                    self.as_str(value, "`description`")?;
                }
                other => {
                    return Err(self
                        .err(key.span(), format!("unknown key `{other}` in `[pipeline]`"), "unknown key")
                        .help(suggestion("keys", other, vec!["name", "store", "description"])))
                }
            }
        }
        Ok((name, store))
    }

    fn collect_overrides(&mut self, root: &'a Table<'a>) -> Result<(), ConfigError> {
        let Some(table) = root.get(OVERRIDE_TABLE) else { return Ok(()) };
        let table = self.as_table(table, "internal override table")?;
        for (key, value) in entries(table) {
            self.overrides.insert(key.get_ref().to_string(), (key.span(), value.clone()));
        }
        Ok(())
    }

    fn as_table<'t, 'i>(&self, value: &'t Spanned<DeValue<'i>>, what: &str) -> Result<&'t Table<'i>, ConfigError> {
        value.get_ref().as_table().ok_or_else(|| {
            self.err(value.span(), what.to_string(), format!("this is a {}", value.get_ref().type_str()))
        })
    }

    fn as_str<'t>(&self, value: &'t Spanned<DeValue>, what: &str) -> Result<&'t str, ConfigError> {
        value.get_ref().as_str().ok_or_else(|| {
            self.err(
                value.span(),
                format!("{what} must be a string"),
                format!("this is a {}", value.get_ref().type_str()),
            )
            .help("put the value in double quotes")
        })
    }

    fn stages(&self, root: &Table<'a>) -> Result<Vec<Stage>, ConfigError> {
        let table = self.as_table(&root["stage"], "`stage` must hold `[stage.NAME]` tables")?;
        let declared: Vec<(&Spanned<toml::de::DeString>, &Spanned<DeValue>)> = entries(table);
        self.check_override_targets(&declared)?;
        // Stages are read side by side (each lists the files it reads: a stat each); the error
        // reported is still the first in the file's order.
        let read: Vec<Result<_, ConfigError>> = declared
            .par_iter()
            .map(|(name, value)| {
                self.check_stage_name(name)?;
                let body = self.as_table(value, &format!("stage `{}` must be a table", name.get_ref()))?;
                self.stage(name, body)
            })
            .collect();
        let mut stages = Vec::with_capacity(read.len());
        let mut pending_inputs = Vec::with_capacity(read.len());
        for result in read {
            let (stage, inputs) = result?;
            stages.push(stage);
            pending_inputs.push(inputs);
        }
        let by_name: std::collections::HashMap<String, usize> =
            stages.iter().enumerate().map(|(i, s)| (s.name.clone(), i)).collect();
        for (index, inputs) in pending_inputs.into_iter().enumerate() {
            let edges = self.resolve_inputs(&stages, &by_name, index, inputs)?;
            stages[index].inputs = edges;
        }
        Ok(stages)
    }

    /// Inputs name stages as `STAGE` or `STAGE.PORT`, and `--set` as `STAGE.PARAM`: a name with a
    /// dot (or none at all) could never be referred to.
    fn check_stage_name(&self, name: &Spanned<toml::de::DeString>) -> Result<(), ConfigError> {
        let text = name.get_ref().as_ref();
        let bad = text.is_empty() || text.contains('.') || text.chars().any(|c| c.is_whitespace() || c.is_control());
        if !bad {
            return Ok(());
        }
        let suggestion: String =
            text.chars().map(|c| if c == '.' || c.is_whitespace() || c.is_control() { '_' } else { c }).collect();
        Err(self.err(name.span(), format!("stage name `{text}` cannot be used"), "this name").help(format!(
            "stage names are referred to as `STAGE` or `STAGE.PORT` (and `--set STAGE.PARAM=…`), so they cannot \
                 be empty or hold dots, spaces or control characters: rename it, e.g. `{}`",
            if suggestion.is_empty() { "capture".to_string() } else { suggestion }
        )))
    }

    fn check_override_targets(
        &self,
        declared: &[(&Spanned<toml::de::DeString>, &Spanned<DeValue>)],
    ) -> Result<(), ConfigError> {
        let names: Vec<&str> = declared.iter().map(|(k, _)| k.get_ref().as_ref()).collect();
        for (target, (span, _)) in &self.overrides {
            let stage = target.split_once('.').map_or(target.as_str(), |(s, _)| s);
            if !names.contains(&stage) {
                return Err(self
                    .err(
                        span.clone(),
                        format!("`--set {target}=…` names no stage of this pipeline"),
                        "no stage by this name",
                    )
                    .help(suggestion("stages", stage, names.clone())));
            }
        }
        Ok(())
    }

    fn stage<'t>(
        &self,
        name: &Spanned<toml::de::DeString>,
        body: &'t Table<'a>,
    ) -> Result<(Stage, Option<&'t Spanned<DeValue<'a>>>), ConfigError> {
        let stage_name = name.get_ref().to_string();
        let kind_value = body.get("kind").ok_or_else(|| {
            self.err(name.span(), format!("stage `{stage_name}` has no `kind`"), "this stage")
                .help(format!("add e.g. `kind = \"file\"`; known kinds: {}", self.known_kinds()))
        })?;
        let kind_name = self.as_str(kind_value, "`kind`")?;
        let kind = self.registry.get(kind_name).cloned().ok_or_else(|| {
            self.err(
                kind_value.span(),
                format!("unknown stage kind `{kind_name}` in stage `{stage_name}`"),
                "unknown kind",
            )
            .help(suggestion("kinds", kind_name, self.registry.names().collect()))
        })?;
        let mut params = Table::new();
        let mut table_span = name.span();
        for (key, value) in entries(body) {
            table_span.end = table_span.end.max(value.span().end);
            if !RESERVED_STAGE_KEYS.contains(&key.get_ref().as_ref()) {
                params.insert(key.clone(), value.clone());
            }
        }
        let mut slurm_request = body.get("slurm").cloned();
        for (target, (span, value)) in &self.overrides {
            match target.strip_prefix(&format!("{stage_name}.")) {
                Some("slurm") => slurm_request = Some(value.clone()),
                Some(param) => {
                    let key = Spanned::new(span.clone(), toml::de::DeString::from(param.to_string()));
                    params.insert(key, value.clone());
                }
                None => {}
            }
        }
        let (parsed, content_files) = self.parse_params(&stage_name, kind.as_ref(), params, table_span)?;
        let params_json = kind.params_json(&parsed);
        let role = kind.role(&parsed);
        let resources = kind.exclusive_resources(&parsed);
        let (job, slurm) = match &slurm_request {
            Some(value) => self.job_resources(&stage_name, value, kind.job_resources(&parsed))?,
            None => (kind.job_resources(&parsed), SlurmRequest::default()),
        };
        let input_ports = if kind.open_inputs() {
            self.open_input_ports(&stage_name, body.get("inputs"))?
        } else {
            kind.input_ports(&parsed)
        };
        let output_ports = kind
            .output_ports(&parsed)
            .into_iter()
            .map(|port| {
                let schema = self.registry.schema(&port.artifact_type).copied();
                (port, schema)
            })
            .collect();
        let stage = Stage {
            name: stage_name,
            kind,
            params: Arc::new(parsed),
            params_json,
            inputs: vec![],
            input_ports,
            output_ports,
            role,
            resources,
            job,
            slurm,
            content_files: content_files.map(Arc::new),
            span: name.span(),
        };
        Ok((stage, body.get("inputs")))
    }

    /// A kind that takes any inputs gets one required port of type `any` per name in `inputs`.
    fn open_input_ports(&self, stage: &str, inputs: Option<&Spanned<DeValue<'a>>>) -> Result<Vec<Port>, ConfigError> {
        let Some(inputs) = inputs else { return Ok(vec![]) };
        let table = self.as_table(inputs, "`inputs` must be a table: `inputs = { PORT = \"STAGE\" }`")?;
        let mut ports = vec![];
        for (port, _) in entries(table) {
            let name = port.get_ref().to_string();
            if !is_plain_name(&name) {
                return Err(self
                    .err(port.span(), format!("input name `{name}` of stage `{stage}` cannot be used"), "this name")
                    .help("input names become directory and variable names: use letters, digits, `_` and `-`"));
            }
            ports.push(Port::named(name, stage_api::ANY_ARTIFACT.to_string(), "an input the pipeline names"));
        }
        Ok(ports)
    }

    /// `slurm = { cpus = 4, memory_mb = 8000, time_limit_minutes = 120 }` over the kind's defaults.
    fn job_resources(
        &self,
        stage: &str,
        value: &Spanned<DeValue<'a>>,
        defaults: JobResources,
    ) -> Result<(JobResources, SlurmRequest), ConfigError> {
        let request: SlurmRequest = serde::Deserialize::deserialize(toml::de::ValueDeserializer::from(value.clone()))
            .map_err(|e| {
            self.err(
                e.span().unwrap_or(value.span()),
                format!("bad `slurm` table for stage `{stage}`: {}", plain_types(e.message().trim())),
                "here",
            )
            .help("write e.g. `slurm = { cpus = 4, memory_mb = 8000, time_limit_minutes = 120 }` (all optional)")
        })?;
        let job = JobResources {
            cpus: request.cpus.unwrap_or(defaults.cpus),
            memory_mb: request.memory_mb.unwrap_or(defaults.memory_mb),
            // An explicit memory request is the whole request.
            memory_per_input_mb: if request.memory_mb.is_some() { 0.0 } else { defaults.memory_per_input_mb },
            time_limit_minutes: request.time_limit_minutes.unwrap_or(defaults.time_limit_minutes),
        };
        if job.cpus == 0 || job.memory_mb == 0 || job.time_limit_minutes == 0 {
            return Err(self
                .err(
                    value.span(),
                    format!("the `slurm` request of stage `{stage}` asks for zero CPUs, memory or time"),
                    "here",
                )
                .help("cpus, memory_mb and time_limit_minutes must be at least 1"));
        }
        Ok((job, request))
    }

    fn known_kinds(&self) -> String {
        self.registry.names().map(|n| format!("`{n}`")).collect::<Vec<_>>().join(", ")
    }

    fn param_names(&self, kind: &dyn DynKind) -> Arc<Vec<String>> {
        let mut names = self.param_names.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        let entry = names.entry(kind.kind()).or_insert_with(|| {
            let defaults = kind.default_params();
            Arc::new(defaults.as_object().map(|o| o.keys().cloned().collect()).unwrap_or_default())
        });
        entry.clone()
    }

    fn parse_params(
        &self,
        stage: &str,
        kind: &dyn DynKind,
        params: Table<'a>,
        table_span: Range<usize>,
    ) -> Result<(ParsedParams, Option<Vec<ContentFile>>), ConfigError> {
        let names = self.param_names(kind);
        let known: Vec<&str> = names.iter().map(String::as_str).collect();
        for key in params.keys() {
            if !known.contains(&key.get_ref().as_ref()) {
                return Err(self
                    .err(
                        key.span(),
                        format!("unknown parameter `{}` for stage `{stage}` (kind `{}`)", key.get_ref(), kind.kind()),
                        "unknown parameter",
                    )
                    .help(
                        nested_hint(stage, key.get_ref(), &known)
                            .unwrap_or_else(|| suggestion("parameters", key.get_ref(), known.clone())),
                    ));
            }
        }
        let value_spans: BTreeMap<String, Range<usize>> =
            params.iter().map(|(k, v)| (k.get_ref().to_string(), v.span())).collect();
        let deserializer = toml::de::ValueDeserializer::from(Spanned::new(table_span.clone(), DeValue::Table(params)));
        let parsed = kind.parse_params(deserializer).map_err(|e| {
            let span = e.span().unwrap_or(table_span.clone());
            let message = plain_types(e.message().trim());
            self.err(span, format!("bad parameter for stage `{stage}` (kind `{}`): {message}", kind.kind()), "here")
                .help(format!("`pipeline kinds {}` lists its parameters, their types and defaults", kind.kind()))
        })?;
        kind.validate(&parsed).map_err(|e| {
            let span = value_spans.get(&e.param).cloned().unwrap_or(table_span.clone());
            self.err(span, format!("parameter `{}` of stage `{stage}` is out of range", e.param), e.message.clone())
                .help(format!("change `{}`: {}", e.param, e.message))
        })?;
        let content_files = kind.content_files(&parsed, self.dir).map_err(|e| {
            let span = value_spans.get(&e.param).cloned().unwrap_or(table_span);
            self.err(span, format!("stage `{stage}` cannot read its `{}`", e.param), "here").help(e.message.clone())
        })?;
        Ok((parsed, content_files))
    }

    fn resolve_inputs(
        &self,
        stages: &[Stage],
        by_name: &std::collections::HashMap<String, usize>,
        index: usize,
        inputs: Option<&Spanned<DeValue>>,
    ) -> Result<Vec<Edge>, ConfigError> {
        let stage = &stages[index];
        let ports = &stage.input_ports;
        let mut connected: BTreeMap<String, (Edge, Range<usize>)> = BTreeMap::new();
        if let Some(inputs) = inputs {
            let table = self.as_table(inputs, "`inputs` must be a table: `inputs = { PORT = \"STAGE\" }`")?;
            for (port, reference) in entries(table) {
                let port_name = port.get_ref().to_string();
                let Some(spec) = ports.iter().find(|p| p.name == port_name) else {
                    return Err(self
                        .err(
                            port.span(),
                            format!("stage `{}` (kind `{}`) has no input `{port_name}`", stage.name, stage.kind.kind()),
                            "no such input",
                        )
                        .help(suggestion("inputs", &port_name, ports.iter().map(|p| p.name.as_ref()).collect())));
                };
                let text = self.as_str(reference, "an input")?;
                let edge = self.resolve_reference(stages, by_name, index, spec, text, reference.span())?;
                connected.insert(port_name, (edge, reference.span()));
            }
        }
        let mut edges = vec![];
        for port in ports {
            match connected.remove(port.name.as_ref()) {
                Some((edge, _)) => edges.push(edge),
                None if port.optional => {}
                None => {
                    return Err(self
                        .err(
                            stage.span.clone(),
                            format!("stage `{}` needs its input `{}` connected", stage.name, port.name),
                            "this stage",
                        )
                        .help(format!(
                            "add `inputs = {{ {} = \"STAGE\" }}` naming a stage that makes `{}` ({})",
                            port.name, port.artifact_type, port.doc
                        )))
                }
            }
        }
        Ok(edges)
    }

    fn resolve_reference(
        &self,
        stages: &[Stage],
        by_name: &std::collections::HashMap<String, usize>,
        index: usize,
        port: &Port,
        reference: &str,
        span: Range<usize>,
    ) -> Result<Edge, ConfigError> {
        let (from_name, from_port) = match reference.split_once('.') {
            Some((s, p)) => (s, Some(p)),
            None => (reference, None),
        };
        let Some(&from) = by_name.get(from_name) else {
            let names: Vec<&str> = stages.iter().map(|s| s.name.as_str()).collect();
            return Err(self
                .err(
                    span,
                    format!("input `{}` of stage `{}` names no stage `{from_name}`", port.name, stages[index].name),
                    "no such stage",
                )
                .help(suggestion("stages", from_name, names)));
        };
        let outputs: Vec<&Port> = stages[from].output_ports.iter().map(|(port, _)| port).collect();
        let output = match from_port {
            Some(p) => *outputs.iter().find(|o| o.name == p).ok_or_else(|| {
                self.err(span.clone(), format!("stage `{from_name}` has no output `{p}`"), "no such output")
                    .help(suggestion("outputs", p, outputs.iter().map(|o| o.name.as_ref()).collect()))
            })?,
            None if outputs.len() == 1 => outputs[0],
            None => {
                let choices: Vec<String> = outputs.iter().map(|o| format!("`{from_name}.{}`", o.name)).collect();
                return Err(self
                    .err(span, format!("stage `{from_name}` has several outputs; say which one"), "ambiguous")
                    .help(format!("write one of {}", choices.join(", "))));
            }
        };
        if output.artifact_type != port.artifact_type && port.artifact_type != stage_api::ANY_ARTIFACT {
            return Err(self
                .err(
                    span,
                    format!(
                        "input `{}` of stage `{}` takes `{}`, but `{from_name}.{}` makes `{}`",
                        port.name, stages[index].name, port.artifact_type, output.name, output.artifact_type
                    ),
                    "wrong artifact type",
                )
                .help(format!("connect a stage whose output is of type `{}`", port.artifact_type)));
        }
        Ok(Edge { port: port.name.to_string(), from, from_port: output.name.to_string() })
    }
}
