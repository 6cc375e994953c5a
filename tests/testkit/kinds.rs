//! Small stage kinds that exercise the engine: numbers flowing through arithmetic, a rounding
//! stage for early cutoff, a failing stage, and a source that reads "hardware" from a file.

use serde::{Deserialize, Serialize};
use stage_api::{Artifact, Context, Inputs, Outputs, ParamError, Params, Port, Role, StageError, StageKind};
use std::io::Write;

fn log_run(tag: &str) {
    if let Ok(path) = std::env::var("PIPELINE_TESTKIT_LOG") {
        let mut file = std::fs::OpenOptions::new().create(true).append(true).open(path).expect("log file");
        // One write per line: `writeln!` may split it, and stages running at once would
        // interleave their tags (O_APPEND makes a single small write atomic).
        file.write_all(format!("{tag}\n").as_bytes()).expect("log write");
    }
}

fn pause(delay_ms: u64, ctx: &dyn Context) -> Result<(), StageError> {
    let steps = delay_ms.div_ceil(10);
    for step in 0..steps {
        if ctx.cancelled() {
            return Err(StageError::Cancelled);
        }
        std::thread::sleep(std::time::Duration::from_millis(10));
        ctx.progress(step + 1, steps);
    }
    Ok(())
}

fn number(value: f64) -> Artifact {
    Artifact::new("number").with_json("value.json", &value)
}

fn read_number(inputs: &Inputs, port: &str) -> Result<f64, StageError> {
    Ok(inputs.get(port)?.json::<f64>("value.json")?)
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct NumberParams {
    pub value: f64,
    pub delay_ms: u64,
    pub tag: String,
    /// Bytes of padding in the output, to make large artifacts.
    pub padding_bytes: u64,
}

impl Params for NumberParams {
    fn validate(&self) -> Result<(), ParamError> {
        if !self.value.is_finite() {
            return Err(ParamError::new("value", "must be a finite number"));
        }
        if self.delay_ms > 600_000 {
            return Err(ParamError::new("delay_ms", "must be at most 600000 (10 minutes)"));
        }
        Ok(())
    }
}

pub struct Number;
impl StageKind for Number {
    const KIND: &'static str = "number";
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str = "Emits a constant number.";
    type Params = NumberParams;
    fn inputs() -> Vec<Port> {
        vec![]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new("value", "number", "the number")]
    }
    fn run(p: &NumberParams, _: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        pause(p.delay_ms, ctx)?;
        log_run(&p.tag);
        let artifact = number(p.value).with_file("padding.bin", vec![7u8; p.padding_bytes as usize]);
        Ok(Outputs::default().with("value", artifact).metric("value", p.value))
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct AddParams {
    pub offset: f64,
    pub delay_ms: u64,
    pub tag: String,
}
impl Params for AddParams {}

pub struct Add;
impl StageKind for Add {
    const KIND: &'static str = "add";
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str = "a + b + offset (b optional).";
    type Params = AddParams;
    fn inputs() -> Vec<Port> {
        vec![Port::new("a", "number", "first term"), Port::new("b", "number", "second term").optional()]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new("sum", "number", "the sum")]
    }
    fn run(p: &AddParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        pause(p.delay_ms, ctx)?;
        log_run(&p.tag);
        let b = if inputs.optional("b").is_some() { read_number(inputs, "b")? } else { 0.0 };
        let sum = read_number(inputs, "a")? + b + p.offset;
        Ok(Outputs::default().with("sum", number(sum)).metric("sum", sum))
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct RoundParams {
    pub tag: String,
}
impl Params for RoundParams {}

pub struct Round;
impl StageKind for Round {
    const KIND: &'static str = "round";
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str = "Rounds to the nearest integer (two outputs: value and parity).";
    type Params = RoundParams;
    fn inputs() -> Vec<Port> {
        vec![Port::new("x", "number", "the number to round")]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new("rounded", "number", "round(x)"), Port::new("parity", "label", "even or odd")]
    }
    fn run(p: &RoundParams, inputs: &Inputs, _: &dyn Context) -> Result<Outputs, StageError> {
        log_run(&p.tag);
        let rounded = read_number(inputs, "x")?.round();
        let parity = if rounded.rem_euclid(2.0) == 0.0 { "even" } else { "odd" };
        Ok(Outputs::default()
            .with("rounded", number(rounded))
            .with("parity", Artifact::new("label").with_file("label.txt", parity.as_bytes().to_vec())))
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct FailParams {
    pub message: String,
    pub tag: String,
}
impl Params for FailParams {}

pub struct Fail;
impl StageKind for Fail {
    const KIND: &'static str = "fail";
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str = "Always fails with `message`.";
    type Params = FailParams;
    fn inputs() -> Vec<Port> {
        vec![Port::new("x", "number", "ignored").optional()]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new("value", "number", "never produced")]
    }
    fn run(p: &FailParams, _: &Inputs, _: &dyn Context) -> Result<Outputs, StageError> {
        log_run(&p.tag);
        Err(StageError::Failed(p.message.clone()))
    }
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default)]
pub struct ProbeParams {
    /// The "hardware": a file whose number is read at capture time.
    pub sensor: String,
    pub delay_ms: u64,
    pub tag: String,
}
impl Params for ProbeParams {}

pub struct Probe;
impl StageKind for Probe {
    const KIND: &'static str = "probe";
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str = "A source: reads a number from a sensor file (stands in for hardware).";
    type Params = ProbeParams;
    fn inputs() -> Vec<Port> {
        vec![Port::new("trigger", "number", "optional upstream input").optional()]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new("value", "number", "the reading")]
    }
    fn role(_: &ProbeParams) -> Role {
        Role::Source { device: "testkit-probe-0".into(), simulated: false }
    }
    fn exclusive_resources(_: &ProbeParams) -> Vec<String> {
        vec!["turntable".into()]
    }
    fn run(p: &ProbeParams, _: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        pause(p.delay_ms, ctx)?;
        log_run(&p.tag);
        let path = ctx.pipeline_dir().join(&p.sensor);
        let text = std::fs::read_to_string(&path)
            .map_err(|e| StageError::Device { device: "probe".into(), message: format!("{}: {e}", path.display()) })?;
        let value: f64 = text
            .trim()
            .parse()
            .map_err(|_| StageError::Device { device: "probe".into(), message: "bad reading".into() })?;
        Ok(Outputs::default().with("value", number(value)).metric("value", value))
    }
}
