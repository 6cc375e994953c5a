//! Materials from files: a copy of a built-in material's file measures and renders exactly as
//! the built-in; a renamed copy measures the same frames and keeps its truth metrics downstream;
//! an impossible material is a configuration error naming the file, wavelength and value.

mod common;
use common::{events, stderr, Workspace};

fn pipeline_text(material: &str, with_file: bool) -> String {
    let (capture_material, sphere, inputs) =
        if with_file { ("input", "input", ", material = \"sample\"") } else { (material, material, "") };
    let file_stage = if with_file { "[stage.sample]\nkind = \"file\"\npath = \"paint\"\n\n" } else { "" };
    format!(
        r#"{file_stage}[stage.dense]
kind = "capture"
material = "{capture_material}"
angles_deg = [30.0, 100.0]
pairs = [[440.0, 440.0], [520.0, 520.0], [600.0, 600.0], [440.0, 580.0], [520.0, 600.0]]
width = 24
height = 24
{capture_inputs}
[stage.merged]
kind = "hdr_merge"
inputs = {{ capture = "dense" }}

[stage.spectralon]
kind = "capture"
material = "spectralon"
angles_deg = [30.0, 100.0]
pairs = [[440.0, 440.0], [520.0, 520.0], [600.0, 600.0]]
width = 24
height = 24

[stage.spectralon_merged]
kind = "hdr_merge"
inputs = {{ capture = "spectralon" }}

[stage.calibrated]
kind = "calibrate"
inputs = {{ radiance = "merged", reference = "spectralon_merged" }}

[stage.render]
kind = "render"
width = 32
height = 24
samples = 2
compare = []
spheres = [{{ centre = [0.0, 0.0, 0.0], material = "{sphere}" }}]
{render_inputs}
"#,
        capture_inputs = if with_file { "inputs = { material = \"sample\" }\n" } else { "" },
        render_inputs =
            if with_file { format!("inputs = {{ {} }}\n", inputs.trim_start_matches(", ")) } else { String::new() },
    )
}

fn run(ws: &Workspace, file: &str) -> std::collections::BTreeMap<String, serde_json::Value> {
    let out = common::pipeline(ws, &["run", file, "--json"]);
    assert!(out.status.success(), "{}", stderr(&out));
    events(&String::from_utf8_lossy(&out.stdout))
}

fn shipped(name: &str) -> String {
    std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("stages/data/materials/{name}.toml")),
    )
    .unwrap()
}

#[test]
fn a_material_file_feeds_capture_and_render_exactly_as_the_builtin_it_copies() {
    let ws = Workspace::new();
    ws.write("builtin.toml", &pipeline_text("fluorescent_pink", false));
    ws.write("from_file.toml", &pipeline_text("fluorescent_pink", true));
    ws.write("paint/pink.toml", &shipped("fluorescent_pink"));
    let builtin = run(&ws, "builtin.toml");
    let from_file = run(&ws, "from_file.toml");
    for stage in ["dense", "merged", "calibrated", "render"] {
        assert_eq!(builtin[stage]["outputs"], from_file[stage]["outputs"], "{stage}: identical outputs");
    }

    // Under its own name the same values measure the same frames and keep truth downstream.
    ws.write(
        "paint/pink.toml",
        &shipped("fluorescent_pink").replace("name = \"fluorescent_pink\"", "name = \"my_pink\""),
    );
    let renamed = run(&ws, "from_file.toml");
    let metric = |run: &std::collections::BTreeMap<String, serde_json::Value>, stage: &str, name: &str| {
        run[stage]["metrics"][name].as_f64().unwrap_or_else(|| panic!("{stage}.{name} in {}", run[stage]))
    };
    for (stage, name) in [("merged", "rel_rmse"), ("calibrated", "rel_rmse_diagonal"), ("render", "samples_per_second")]
    {
        let _ = metric(&renamed, stage, name);
    }
    assert_eq!(
        metric(&renamed, "calibrated", "rel_rmse_diagonal"),
        metric(&builtin, "calibrated", "rel_rmse_diagonal")
    );
    assert_ne!(renamed["dense"]["outputs"], builtin["dense"]["outputs"], "the dataset names its material");
    let export = |file: &str, dir: &str| {
        let out = common::pipeline(&ws, &["export", file, "merged", dir]);
        assert!(out.status.success(), "{}", stderr(&out));
        std::fs::read(ws.path().join(dir).join("radiance.npy")).unwrap()
    };
    assert_eq!(export("from_file.toml", "a"), export("builtin.toml", "b"), "the same frames, merged alike");
}

#[test]
fn a_material_file_with_csv_spectra_is_measured() {
    let ws = Workspace::new();
    ws.write("from_file.toml", &pipeline_text("", true));
    ws.write(
        "paint/paint.toml",
        "name = \"csv_paint\"\ndescription = \"tabulated\"\ncoat = { ior = 1.5, alpha = 0.05 }\n[base]\nreflectance = { csv = \"reflectance.csv\" }\n\
         [base.fluorophore]\nabsorption = { gaussian = { peak_nm = 450.0, fwhm_nm = 60.0, scale = 0.6 } }\nemission = { csv = \"emission.csv\" }\nquantum_yield = 0.7\n",
    );
    ws.write("paint/reflectance.csv", "nm,reflectance\n340,0.05\n500,0.05\n540,0.8\n800,0.8\n");
    ws.write("paint/emission.csv", "nm,emission\n480,0\n540,1\n640,0\n");
    let run = run(&ws, "from_file.toml");
    let calibrated = &run["calibrated"]["metrics"];
    // Truth comes from the file's own definition (carried in the records): the calibration is
    // judged against it like any library material (measured 0.4–0.6 % at this size).
    assert!(calibrated["rel_rmse_diagonal"].as_f64().unwrap() < 0.02, "{calibrated}");
    // Editing a CSV the material names re-keys the capture.
    ws.write("paint/emission.csv", "nm,emission\n480,0\n560,1\n640,0\n");
    let again = events(&String::from_utf8_lossy(&common::pipeline(&ws, &["run", "from_file.toml", "--json"]).stdout));
    assert_eq!(again["dense"]["status"], "ran");
}

#[test]
fn an_impossible_material_file_is_refused_with_the_wavelength_and_value() {
    let ws = Workspace::new();
    ws.write("from_file.toml", &pipeline_text("", true));
    ws.write(
        "paint/bad.toml",
        "name = \"bad\"\n[base]\nreflectance = { constant = 0.8 }\n[base.fluorophore]\n\
         absorption = { gaussian = { peak_nm = 450.0, fwhm_nm = 60.0, scale = 0.5 } }\nemission = { gaussian = { peak_nm = 520.0, fwhm_nm = 40.0 } }\nquantum_yield = 0.7\n",
    );
    let out = common::pipeline(&ws, &["run", "from_file.toml"]);
    let text = stderr(&out);
    assert!(!out.status.success());
    assert!(
        text.contains("bad.toml: base: reflectance 0.800 + absorption 0.500 = 1.300 at 450 nm exceeds 1"),
        "{text}"
    );

    ws.write(
        "builtin.toml",
        &pipeline_text("fluorescent_pink", false).replace(
            "width = 24\nheight = 24\n\n[stage.merged]",
            "width = 24\nheight = 24\ninputs = { material = \"sample\" }\n\n[stage.merged]",
        ),
    );
    let builtin_with_input = format!(
        "[stage.sample]\nkind = \"file\"\npath = \"paint\"\n\n{}",
        std::fs::read_to_string(ws.path().join("builtin.toml")).unwrap()
    );
    ws.write("builtin.toml", &builtin_with_input);
    let out = common::pipeline(&ws, &["run", "builtin.toml"]);
    let text = stderr(&out);
    assert!(!out.status.success() && text.contains("set material = \"input\""), "an unused input is an error: {text}");
}
