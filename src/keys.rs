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
    // The canonical JSON of the object in the module comment, written field by field in its
    // sorted key order rather than built as a `Value` (no copy of the parameters; the no-op
    // check computes a key per stage). `keys_are_the_canonical_json_of_their_parts` pins it.
    let mut out = String::with_capacity(256 + 80 * k.inputs.len());
    let mut fields = 0;
    let mut field = |out: &mut String, name: &str| {
        out.push_str(if fields == 0 { "{\"" } else { ",\"" });
        out.push_str(name);
        out.push_str("\":");
        fields += 1;
    };
    if let Some(code) = k.code {
        field(&mut out, "code");
        push_json_string(&mut out, code);
    }
    if let Some(content) = k.content {
        field(&mut out, "content");
        push_json_string(&mut out, content);
    }
    if let Some(device) = k.device {
        field(&mut out, "device");
        push_json_string(&mut out, device);
    }
    field(&mut out, "inputs");
    out.push('[');
    for (i, (port, hash)) in k.inputs.iter().enumerate() {
        out.push_str(if i == 0 { "[" } else { ",[" });
        push_json_string(&mut out, port);
        out.push(',');
        push_json_string(&mut out, hash);
        out.push(']');
    }
    out.push(']');
    field(&mut out, "kind");
    push_json_string(&mut out, k.kind);
    field(&mut out, "params");
    write_canonical(k.params, &mut out);
    field(&mut out, "version");
    out.push_str(&k.version.to_string());
    out.push('}');
    blake3::hash(out.as_bytes()).to_hex().to_string()
}

fn push_json_string(out: &mut String, text: &str) {
    out.push_str(&serde_json::to_string(text).expect("a string serializes"));
}

/// The key as the module comment defines it, built as a JSON value (the reference
/// [`stage_key`] is tested against).
#[cfg(test)]
fn stage_key_by_value(k: &KeyInputs) -> String {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_the_canonical_json_of_their_parts() {
        let params = serde_json::json!({"b": [1, 2.5, -0.0, {"z": "q\"uote", "a": null}], "a": "ünï", "c": true});
        let inputs = [("in\\put".to_string(), "ab".repeat(32)), ("second".to_string(), "cd".repeat(32))];
        for device in [None, Some("rig-1")] {
            for content in [None, Some("ef")] {
                for code in [None, Some("0123")] {
                    for inputs in [&inputs[..0], &inputs[..]] {
                        let k = KeyInputs {
                            kind: "kind \u{1}",
                            version: 7,
                            params: &params,
                            inputs,
                            device,
                            content,
                            code,
                        };
                        assert_eq!(stage_key(&k), stage_key_by_value(&k));
                    }
                }
            }
        }
    }
}
