//! Type erasure of stage kinds, so the engine can hold every kind in one table.

use crate::{Context, Inputs, JobResources, Outputs, ParamError, Params, Port, Role, StageError, StageKind};
use std::any::Any;
use std::collections::BTreeMap;
use std::marker::PhantomData;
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
    /// The defaults, as JSON: also the list of parameter names.
    fn default_params(&self) -> serde_json::Value;
    fn parse_params(&self, value: toml::de::ValueDeserializer<'_>) -> Result<ParsedParams, toml::de::Error>;
    fn validate(&self, params: &ParsedParams) -> Result<(), ParamError>;
    /// Parameters with defaults applied, as JSON (the engine canonicalizes it for the key).
    fn params_json(&self, params: &ParsedParams) -> serde_json::Value;
    fn role(&self, params: &ParsedParams) -> Role;
    fn exclusive_resources(&self, params: &ParsedParams) -> Vec<String>;
    fn job_resources(&self, params: &ParsedParams) -> JobResources;
    fn run(&self, params: &ParsedParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError>;
}

struct Adapter<K>(PhantomData<fn() -> K>);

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
    fn role(&self, params: &ParsedParams) -> Role {
        K::role(Self::typed(params))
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

/// Every stage kind a `pipeline` binary knows, by name.
#[derive(Default, Clone)]
pub struct Registry {
    kinds: BTreeMap<&'static str, Arc<dyn DynKind>>,
}

impl Registry {
    pub fn new() -> Registry {
        Registry::default()
    }

    /// Registers a kind; a second kind with the same name is a programming error.
    pub fn add<K: StageKind>(&mut self) -> &mut Registry {
        let previous = self.kinds.insert(K::KIND, Arc::new(Adapter::<K>(PhantomData)));
        assert!(previous.is_none(), "stage kind `{}` registered twice", K::KIND);
        self
    }

    pub fn get(&self, kind: &str) -> Option<&Arc<dyn DynKind>> {
        self.kinds.get(kind)
    }

    pub fn names(&self) -> impl Iterator<Item = &'static str> + '_ {
        self.kinds.keys().copied()
    }
}

impl<T: Params> From<T> for ParsedParams {
    fn from(value: T) -> Self {
        ParsedParams(Box::new(value))
    }
}
