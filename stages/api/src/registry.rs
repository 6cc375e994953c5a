//! Type erasure of stage kinds, so the engine can hold every kind in one table.

use crate::{
    ArtifactSchema, CodeFingerprints, ContentFile, Context, Inputs, JobResources, Outputs, ParamError, Params, Port,
    Role, StageError, StageKind,
};
use std::any::Any;
use std::collections::BTreeMap;
use std::marker::PhantomData;
use std::path::Path;
use std::sync::Arc;

/// Parameters after deserialization, opaque to the engine.
pub struct ParsedParams(Box<dyn Any + Send + Sync>);

/// A stage kind seen through its object-safe face.
pub trait DynKind: Send + Sync {
    fn kind(&self) -> &'static str;
    fn version(&self) -> u32;
    fn description(&self) -> &'static str;
    fn inputs(&self) -> Vec<Port>;
    fn outputs(&self) -> Vec<Port>;
    fn input_ports(&self, params: &ParsedParams) -> Vec<Port>;
    fn output_ports(&self, params: &ParsedParams) -> Vec<Port>;
    fn open_inputs(&self) -> bool;
    /// The defaults, as JSON: also the list of parameter names.
    fn default_params(&self) -> serde_json::Value;
    fn parse_params(&self, value: toml::de::ValueDeserializer<'_>) -> Result<ParsedParams, toml::de::Error>;
    fn validate(&self, params: &ParsedParams) -> Result<(), ParamError>;
    /// Parameters with defaults applied, as JSON (the engine canonicalizes it for the key).
    fn params_json(&self, params: &ParsedParams) -> serde_json::Value;
    /// Fingerprint of the code and embedded data the kind's output depends on (build time).
    fn code_fingerprint(&self) -> &'static str;
    fn role(&self, params: &ParsedParams) -> Role;
    fn content_files(&self, params: &ParsedParams, pipeline_dir: &Path)
        -> Result<Option<Vec<ContentFile>>, ParamError>;
    fn exclusive_resources(&self, params: &ParsedParams) -> Vec<String>;
    fn job_resources(&self, params: &ParsedParams) -> JobResources;
    fn run(&self, params: &ParsedParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError>;
    /// See [`crate::StageKind::preview`].
    fn preview(&self, params: &ParsedParams, inputs: &Inputs) -> Option<String>;
}

struct Adapter<K> {
    code: &'static str,
    kind: PhantomData<fn() -> K>,
}

impl<K: StageKind> Adapter<K> {
    fn typed(params: &ParsedParams) -> &K::Params {
        params.0.downcast_ref().expect("params were parsed by the same kind")
    }
}

impl<K: StageKind> DynKind for Adapter<K> {
    fn kind(&self) -> &'static str {
        K::KIND
    }
    fn version(&self) -> u32 {
        K::VERSION
    }
    fn description(&self) -> &'static str {
        K::DESCRIPTION
    }
    fn inputs(&self) -> Vec<Port> {
        K::inputs()
    }
    fn outputs(&self) -> Vec<Port> {
        K::outputs()
    }
    fn input_ports(&self, params: &ParsedParams) -> Vec<Port> {
        K::input_ports(Self::typed(params))
    }
    fn output_ports(&self, params: &ParsedParams) -> Vec<Port> {
        K::output_ports(Self::typed(params))
    }
    fn open_inputs(&self) -> bool {
        K::OPEN_INPUTS
    }
    fn default_params(&self) -> serde_json::Value {
        serde_json::to_value(K::Params::default()).expect("default params serialize")
    }
    fn parse_params(&self, value: toml::de::ValueDeserializer<'_>) -> Result<ParsedParams, toml::de::Error> {
        let params: K::Params = serde::Deserialize::deserialize(value)?;
        Ok(ParsedParams(Box::new(params)))
    }
    fn validate(&self, params: &ParsedParams) -> Result<(), ParamError> {
        Self::typed(params).validate()
    }
    fn params_json(&self, params: &ParsedParams) -> serde_json::Value {
        serde_json::to_value(Self::typed(params)).expect("params serialize")
    }
    fn preview(&self, params: &ParsedParams, inputs: &Inputs) -> Option<String> {
        K::preview(Self::typed(params), inputs)
    }
    fn code_fingerprint(&self) -> &'static str {
        self.code
    }
    fn role(&self, params: &ParsedParams) -> Role {
        K::role(Self::typed(params))
    }
    fn content_files(
        &self,
        params: &ParsedParams,
        pipeline_dir: &Path,
    ) -> Result<Option<Vec<ContentFile>>, ParamError> {
        K::content_files(Self::typed(params), pipeline_dir)
    }
    fn exclusive_resources(&self, params: &ParsedParams) -> Vec<String> {
        K::exclusive_resources(Self::typed(params))
    }
    fn job_resources(&self, params: &ParsedParams) -> JobResources {
        K::job_resources(Self::typed(params))
    }
    fn run(&self, params: &ParsedParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        K::run(Self::typed(params), inputs, ctx)
    }
}

/// Every stage kind a `pipeline` binary knows, by name, each with its code fingerprint.
#[derive(Default, Clone)]
pub struct Registry {
    kinds: BTreeMap<&'static str, Arc<dyn DynKind>>,
    code: Vec<&'static CodeFingerprints>,
    schemas: BTreeMap<&'static str, ArtifactSchema>,
}

impl Registry {
    pub fn new() -> Registry {
        Registry::default()
    }

    /// Makes the code fingerprints of one crate's modules known (the table its build script
    /// generates). A kind can only be added once the table of its crate is known.
    pub fn code_fingerprints(&mut self, table: &'static CodeFingerprints) -> &mut Registry {
        self.code.push(table);
        self
    }

    /// Registers a kind; a second kind with the same name, or a kind from a crate whose code
    /// fingerprints are unknown, is a programming error (every binary and test builds its
    /// registry at start, so neither can go unnoticed).
    pub fn add<K: StageKind>(&mut self) -> &mut Registry {
        let type_name = std::any::type_name::<K>();
        let code = self.code.iter().find_map(|t| t.of_type(type_name)).unwrap_or_else(|| {
            panic!(
                "stage kind `{}` ({type_name}) has no code fingerprint: its crate needs a build script that calls \
                 `code_fingerprint::Build`, and the registry its table (`Registry::code_fingerprints`)",
                K::KIND
            )
        });
        let previous = self.kinds.insert(K::KIND, Arc::new(Adapter::<K> { code, kind: PhantomData }));
        assert!(previous.is_none(), "stage kind `{}` registered twice", K::KIND);
        self
    }

    pub fn get(&self, kind: &str) -> Option<&Arc<dyn DynKind>> {
        self.kinds.get(kind)
    }

    pub fn names(&self) -> impl Iterator<Item = &'static str> + '_ {
        self.kinds.keys().copied()
    }

    /// Makes an artifact type's contract known: every output of that type is checked against it
    /// before it is stored. A second schema for one type is a programming error.
    pub fn artifact_schema(&mut self, schema: ArtifactSchema) -> &mut Registry {
        let previous = self.schemas.insert(schema.artifact_type, schema);
        assert!(previous.is_none(), "artifact type `{}` has two schemas", schema.artifact_type);
        self
    }

    pub fn schema(&self, artifact_type: &str) -> Option<&ArtifactSchema> {
        self.schemas.get(artifact_type)
    }

    pub fn schemas(&self) -> impl Iterator<Item = &ArtifactSchema> + '_ {
        self.schemas.values()
    }
}

impl<T: Params> From<T> for ParsedParams {
    fn from(value: T) -> Self {
        ParsedParams(Box::new(value))
    }
}
