//! Golden tests of every configuration error: the exact text users see (file, line, column,
//! snippet, what to do), exit code 2, and no store created. `UPDATE_GOLDEN=1` rewrites the
//! expected files after a deliberate wording change; review the diff.

mod common;
use common::Workspace;

const BASE: &str = r#"[pipeline]
name = "golden"

[stage.one]
kind = "number"
value = 1.5

[stage.two]
kind = "round"
inputs = { x = "one" }

[stage.three]
kind = "add"
inputs = { a = "two.rounded" }
offset = 2
"#;

fn check(name: &str, pipeline: &str, extra_args: &[&str]) {
    let ws = Workspace::new();
    ws.write("golden.toml", pipeline);
    let mut args = vec!["run", "golden.toml"];
    args.extend_from_slice(extra_args);
    let out = ws.run(&args);
    assert_eq!(out.status.code(), Some(2), "{name}: expected a configuration error, got {}", common::stderr(&out));
    assert!(!ws.store().exists(), "{name}: a configuration error must not touch the store");
    let rendered = common::stderr(&out);
    let golden = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/golden").join(format!("{name}.txt"));
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        std::fs::write(&golden, &rendered).unwrap();
    }
    let expected = std::fs::read_to_string(&golden)
        .unwrap_or_else(|_| panic!("no golden file {}; run with UPDATE_GOLDEN=1", golden.display()));
    assert_eq!(rendered, expected, "{name}: error text changed");
}

fn edit(from: &str, to: &str) -> String {
    assert!(BASE.contains(from), "edit target `{from}` not in BASE");
    BASE.replacen(from, to, 1)
}

#[test]
fn toml_syntax() {
    check("toml_syntax", &edit("kind = \"round\"", "kind = \"round"), &[]);
}

#[test]
fn unknown_kind_suggests_closest() {
    check("unknown_kind", &edit("kind = \"round\"", "kind = \"rund\""), &[]);
}

#[test]
fn unknown_parameter_suggests_closest() {
    check("unknown_parameter", &edit("offset = 2", "ofset = 2"), &[]);
}

#[test]
fn wrong_type() {
    check("wrong_type", &edit("value = 1.5", "value = \"one and a half\""), &[]);
}

#[test]
fn out_of_range() {
    check("out_of_range", &edit("value = 1.5", "value = 1.5\ndelay_ms = 700000"), &[]);
}

#[test]
fn input_names_no_stage() {
    check("input_no_stage", &edit("{ x = \"one\" }", "{ x = \"onee\" }"), &[]);
}

#[test]
fn input_names_no_port() {
    check("input_no_port", &edit("{ x = \"one\" }", "{ y = \"one\" }"), &[]);
}

#[test]
fn upstream_has_no_such_output() {
    check("output_no_port", &edit("\"two.rounded\"", "\"two.round\""), &[]);
}

#[test]
fn ambiguous_output() {
    check("ambiguous_output", &edit("\"two.rounded\"", "\"two\""), &[]);
}

#[test]
fn artifact_type_mismatch() {
    check("type_mismatch", &edit("\"two.rounded\"", "\"two.parity\""), &[]);
}

#[test]
fn missing_required_input() {
    check("missing_input", &edit("inputs = { x = \"one\" }\n", ""), &[]);
}

#[test]
fn cycle_names_every_stage() {
    let cyclic = edit("inputs = { x = \"one\" }", "inputs = { x = \"three.sum\" }");
    check("cycle", &cyclic, &[]);
}

#[test]
fn duplicate_stage_name() {
    check("duplicate", &format!("{BASE}\n[stage.two]\nkind = \"number\"\n"), &[]);
}

#[test]
fn override_of_unknown_stage() {
    check("override_unknown_stage", BASE, &["--set", "thre.offset=3"]);
}

#[test]
fn override_with_bad_value() {
    check("override_bad_value", BASE, &["--set", "three.offset=\"three\""]);
}

#[test]
fn malformed_override() {
    check("override_malformed", BASE, &["--set", "three.offset"]);
}

#[test]
fn missing_file() {
    let ws = Workspace::new();
    let out = ws.run(&["run", "nowhere.toml"]);
    assert_eq!(out.status.code(), Some(2));
    assert!(common::stderr(&out).contains("cannot read pipeline file nowhere.toml"), "{}", common::stderr(&out));
}

#[test]
fn bad_slurm_request() {
    check("slurm_unknown_field", &BASE.replace("offset = 2", "offset = 2\nslurm = { cpu = 4 }"), &[]);
    check("slurm_zero", BASE, &["--set", "three.slurm={ cpus = 0 }"]);
}

#[test]
fn of_many_broken_stages_the_first_in_the_file_is_reported() {
    // Stages are read in parallel; the error must still be the first in the file's order,
    // whichever thread finishes first.
    let mut text = String::from("[pipeline]\nname = \"many\"\n");
    for i in 0..400 {
        text.push_str(&format!("\n[stage.s{i}]\nkind = \"number\"\nvalue = 1.0\n"));
        if i >= 137 {
            text.push_str(&format!("wrong_{i} = 1\n"));
        }
    }
    let ws = Workspace::new();
    ws.write("many.toml", &text);
    for _ in 0..5 {
        let out = ws.run(&["run", "many.toml"]);
        assert_eq!(out.status.code(), Some(2));
        let rendered = common::stderr(&out);
        assert!(rendered.contains("unknown parameter `wrong_137` for stage `s137`"), "{rendered}");
        assert!(!rendered.contains("wrong_138"), "{rendered}");
    }
}
