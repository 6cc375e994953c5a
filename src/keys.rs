//! Stage keys. A key is blake3 over the canonical JSON of
//! `{"code": F, "content": C, "device": D, "inputs": [[PORT, HASH], …], "kind": K, "params": P, "version": V}`
//! where `code` (the kind's build-time code fingerprint) appears for pure stages and simulated
//! sources but never for hardware captures, `device` only for source stages, and `content` only
//! for stages that read files outside the store (`file`, a replayed dataset). Canonical
//! JSON: object keys sorted bytewise, no whitespace, numbers as serde_json prints them (integers
//! exactly, floats in shortest round-trip form), so key order, comments, `1.0` versus `1.00` and
//! spelling out a default never change a key, and -0.0 is written as 0.0.

use serde_json::Value;

/// What determines a stage's output.
pub struct KeyInputs<'a> {
    pub kind: &'a str,
    pub version: u32,
    pub params: &'a Value,
    /// (port, content hash) in the kind's port order.
    pub inputs: &'a [(String, String)],
    pub device: Option<&'a str>,
    pub content: Option<&'a str>,
    /// The code fingerprint; `None` for a hardware capture (a pinned fact).
    pub code: Option<&'a str>,
}

pub fn stage_key(k: &KeyInputs) -> String {
    let mut object = serde_json::Map::new();
    object.insert("kind".into(), Value::from(k.kind));
    object.insert("version".into(), Value::from(k.version));
    object.insert("params".into(), k.params.clone());
    let inputs = k.inputs.iter().map(|(p, h)| Value::from(vec![p.clone(), h.clone()])).collect();
    object.insert("inputs".into(), Value::Array(inputs));
    if let Some(device) = k.device {
        object.insert("device".into(), Value::from(device));
    }
    if let Some(content) = k.content {
        object.insert("content".into(), Value::from(content));
    }
    if let Some(code) = k.code {
        object.insert("code".into(), Value::from(code));
    }
    blake3::hash(canonical_json(&Value::Object(object)).as_bytes()).to_hex().to_string()
}

/// JSON with object keys sorted at every level, no insignificant whitespace, and -0.0 written
/// as 0.0.
pub fn canonical_json(value: &Value) -> String {
    let mut out = String::new();
    write_canonical(value, &mut out);
    out
}

fn write_canonical(value: &Value, out: &mut String) {
    match value {
        Value::Object(map) => {
            let mut keys: Vec<&String> = map.keys().collect();
            keys.sort();
            out.push('{');
            for (i, key) in keys.into_iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                out.push_str(&Value::from(key.as_str()).to_string());
                out.push(':');
                write_canonical(&map[key], out);
            }
            out.push('}');
        }
        Value::Array(items) => {
            out.push('[');
            for (i, item) in items.iter().enumerate() {
                if i > 0 {
                    out.push(',');
                }
                write_canonical(item, out);
            }
            out.push(']');
        }
        // -0.0 equals 0.0 as a parameter value; only the sign bit differs.
        Value::Number(n) if n.as_f64() == Some(0.0) && n.is_f64() => out.push_str("0.0"),
        scalar => out.push_str(&scalar.to_string()),
    }
}

/// A short id for a pipeline file's run record: its canonical absolute path, hashed.
pub fn run_id(path: &std::path::Path, suffix: &str) -> String {
    let absolute = std::fs::canonicalize(path).unwrap_or_else(|_| path.to_path_buf());
    let text = format!("{}{suffix}", absolute.display());
    blake3::hash(text.as_bytes()).to_hex()[..32].to_string()
}
