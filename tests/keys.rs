//! Property tests of key canonicalization: how a parameter is written (key order, comments,
//! float spelling, spelled-out defaults, integer for a float) never changes the key; a different
//! value always does.

#[path = "testkit/kinds.rs"]
#[allow(dead_code)]
mod kinds;

use pipeline::config;
use pipeline::executor::{node_key, Dag};
use proptest::prelude::*;
use std::sync::Arc;

include!(concat!(env!("OUT_DIR"), "/testkit_code_fingerprints.rs"));

fn registry() -> stage_api::Registry {
    let mut r = stage_api::Registry::new();
    r.code_fingerprints(&TESTKIT_CODE_FINGERPRINTS).add::<kinds::Number>();
    pipeline::engine_registry(r)
}

fn key_of(text: &str) -> String {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.toml");
    std::fs::write(&path, text).unwrap();
    let pipeline = Arc::new(config::load(&path, &[], &registry()).unwrap());
    let dag = Dag::from_pipeline(pipeline);
    let cache = pipeline_cache::FileCache::load(dir.path().join("cache.json"));
    node_key(&dag.nodes[0], &[], &cache).unwrap().key
}

/// Ways to write the same f64 in TOML.
fn spellings(value: f64) -> Vec<String> {
    let shortest = format!("{value:?}");
    let mut out = vec![shortest.clone(), format!("{value:e}")];
    if shortest.contains('.') && !shortest.contains('e') {
        out.push(format!("{shortest}00"));
    }
    if value.fract() == 0.0 && value.abs() < 1e15 {
        out.push(format!("{}", value as i64));
    }
    out
}

struct Written {
    value: String,
    delay: Option<u64>,
    tag: Option<String>,
    comments: bool,
    reversed: bool,
}

fn render(w: &Written) -> String {
    let mut lines = vec![format!("value = {}", w.value)];
    if let Some(d) = w.delay {
        lines.push(format!("delay_ms = {d}"));
    }
    if let Some(t) = &w.tag {
        lines.push(format!("tag = \"{t}\""));
    }
    if w.reversed {
        lines.reverse();
    }
    let body: Vec<String> =
        lines.into_iter().map(|l| if w.comments { format!("# a comment\n{l}   # trailing") } else { l }).collect();
    format!("[pipeline]\nname = \"k\"\n\n[stage.n]\nkind = \"number\"\n{}\n", body.join("\n"))
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn spelling_never_changes_the_key(
        value in prop_oneof![any::<f64>().prop_filter("finite", |v| v.is_finite()), (-1000i64..1000).prop_map(|i| i as f64)],
        delay in 0u64..1000,
        tag in "[a-z]{0,8}",
        choice in 0usize..4,
        comments: bool,
        reversed: bool,
        spell_defaults: bool,
    ) {
        let canonical = key_of(&render(&Written { value: format!("{value:?}"), delay: Some(delay), tag: Some(tag.clone()), comments: false, reversed: false }));
        let options = spellings(value);
        let spelled = &options[choice % options.len()];
        let variant = Written {
            value: spelled.clone(),
            delay: if delay == 0 && !spell_defaults { None } else { Some(delay) },
            tag: if tag.is_empty() && !spell_defaults { None } else { Some(tag.clone()) },
            comments,
            reversed,
        };
        prop_assert_eq!(key_of(&render(&variant)), canonical, "variant:\n{}", render(&variant));
    }

    #[test]
    fn a_different_value_gives_a_different_key(a in -1e6f64..1e6, b in -1e6f64..1e6) {
        prop_assume!(a != b);
        let key = |v: f64| key_of(&render(&Written { value: format!("{v:?}"), delay: None, tag: None, comments: false, reversed: false }));
        prop_assert_ne!(key(a), key(b));
    }
}

#[test]
fn negative_zero_is_zero() {
    let key = |v: &str| key_of(&format!("[stage.n]\nkind = \"number\"\nvalue = {v}\n"));
    assert_eq!(key("0.0"), key("-0.0"));
    assert_eq!(key("0.0"), key("0"));
}

/// The same kinds built from other code: what a rebuilt binary sees.
static CHANGED_CODE: stage_api::CodeFingerprints =
    stage_api::CodeFingerprints::new(env!("CARGO_CRATE_NAME"), &[("kinds", "0123456789abcdef-other-code")]);

#[test]
fn new_code_rekeys_and_plan_names_it() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.toml");
    std::fs::write(&path, "[stage.n]\nkind = \"number\"\nvalue = 2.0\n").unwrap();
    let store_dir = dir.path().join("store");
    let args = ["pipeline", "run", path.to_str().unwrap(), "--store", store_dir.to_str().unwrap()];
    let mut domain = stage_api::Registry::new();
    domain.code_fingerprints(&TESTKIT_CODE_FINGERPRINTS).add::<kinds::Number>();
    let code = pipeline::cli::main_with(domain, args.iter().map(std::ffi::OsString::from));
    assert_eq!(code, std::process::ExitCode::SUCCESS);

    let mut changed = stage_api::Registry::new();
    changed.code_fingerprints(&CHANGED_CODE).add::<kinds::Number>();
    let changed = pipeline::engine_registry(changed);
    let store = pipeline_cache::Store::open(&store_dir).unwrap();
    let evaluate = |registry: &stage_api::Registry| {
        let pipeline = Arc::new(config::load(&path, &[], registry).unwrap());
        let last = pipeline::invocation::last_run(&store, &pipeline).ok().flatten();
        let dag = Dag::from_pipeline(pipeline);
        pipeline::plan::evaluate(&store, &dag, last.as_ref(), &Default::default()).remove(0)
    };
    assert_eq!(evaluate(&registry()).verdict, pipeline::plan::Verdict::Cached);
    let after = evaluate(&changed);
    assert_eq!(after.verdict, pipeline::plan::Verdict::WillRun);
    assert_eq!(after.reasons, [pipeline::plan::Reason::CodeChanged { kind: "number".into() }]);
    assert_eq!(pipeline::plan::reasons_text(&after.reasons), "code of `number` changed (its module or one it uses)");
}
