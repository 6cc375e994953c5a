//! The render pipelines run as the README says: the paper's comparison figure, renders at the end
//! of the main job, environment maps from EXR files, and clear errors for bad ones.

mod common;
use std::path::Path;
use std::process::Command;

fn pipeline(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_pipeline")).args(args).env_remove("PIPELINE_STORE").output().unwrap()
}

fn run_json(file: &Path, store: &Path, extra: &[&str]) -> std::collections::BTreeMap<String, serde_json::Value> {
    let mut args = vec!["run", file.to_str().unwrap(), "--json", "--store", store.to_str().unwrap()];
    args.extend_from_slice(extra);
    let out = pipeline(&args);
    assert!(out.status.success(), "{}", common::stderr(&out));
    common::events(&String::from_utf8_lossy(&out.stdout))
}

#[test]
fn the_comparison_figure_shows_where_reduced_models_fail() {
    let ws = common::Workspace::new();
    let file = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/compare.toml");
    let store = ws.path().join("store");
    // Smaller than the README's figure, to keep the suite short.
    let mut extra = vec![];
    let small: Vec<String> = ["daylight", "uv", "blue", "sunset"]
        .iter()
        .flat_map(|s| [format!("{s}.width=240"), format!("{s}.height=56"), format!("{s}.samples=16")])
        .collect();
    for s in &small {
        extra.extend(["--set", s.as_str()]);
    }
    let events = run_json(&file, &store, &extra);
    let metric = |stage: &str, name: &str| events[stage]["metrics"][name].as_f64().unwrap();
    // Daylight is close to the equal-energy illuminant the spectral model folds under.
    assert!(metric("daylight", "delta_e_mean_spectral") < 2.0, "{}", events["daylight"]);
    assert!(metric("daylight", "delta_e_mean_rgbxrgb") > metric("daylight", "delta_e_mean_spectral"));
    for light in ["uv", "blue"] {
        assert!(metric(light, "delta_e_mean_spectral") > 10.0, "{}", events[light]);
        assert!(metric(light, "delta_e_mean_rgb") > 10.0, "{}", events[light]);
        assert!(metric(light, "delta_e_p95_rgbxrgb") > metric(light, "delta_e_mean_rgbxrgb"));
        assert!(metric(light, "samples_per_second") > 1e4);
    }
    assert!(metric("sunset", "budget_delta_e_p95_max") <= 1.0, "{}", events["sunset"]);
    assert!(metric("sunset", "budget_cost_ratio") < 1.0, "{}", events["sunset"]);

    let out = ws.path().join("uv");
    let mut args =
        vec!["export", file.to_str().unwrap(), "uv", out.to_str().unwrap(), "--store", store.to_str().unwrap()];
    args.extend_from_slice(&extra);
    let export = pipeline(&args);
    assert!(export.status.success(), "{}", common::stderr(&export));
    for png in ["render.png", "comparison.png", "spectral.png", "rgbxrgb.png", "rgb.png"] {
        let bytes = std::fs::read(out.join(png)).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{png}");
    }
    // The comparison figure says what it shows: a title naming the light, each representation's
    // row with its ΔE, and the colour bar's scale.
    let svg = std::fs::read_to_string(out.join("comparison.svg")).unwrap();
    assert!(svg.contains(">Render comparison under uv</text>"), "{}", &svg[..svg.len().min(2000)]);
    for row in ["bispectral", "spectral", "rgbxrgb", "rgb"] {
        assert!(svg.contains(&format!(">{row}</text>")), "no row label `{row}`");
    }
    let mean_rgb = metric("uv", "delta_e_mean_rgb");
    assert!(svg.contains(&format!("ΔE2000 mean {mean_rgb:.2}, p95")), "the rgb row quotes its ΔE {mean_rgb:.2}");
    for tick in ["0", "2", "4", "6", "8", "10"] {
        assert!(svg.contains(&format!(">{tick}</text>")), "no colour-bar tick {tick}");
    }
    assert!(svg.contains("ΔE2000 per pixel"), "the colour bar is labelled");
    let exr = std::fs::read(out.join("spectral.exr")).unwrap();
    let text = String::from_utf8_lossy(&exr);
    assert!(text.contains("S0.400,000000nm") && text.contains("S0.720,000000nm"));
    assert!(text.contains("spectralLayoutVersion") && text.contains("emissiveUnits"));
    let reradiation = std::fs::read(out.join("reradiation.exr")).unwrap();
    let text = String::from_utf8_lossy(&reradiation);
    assert!(text.contains("T.500,000000nm") && text.contains("T.400,000000nm.520,000000nm"));
    let check = "import numpy as np, sys, json\n\
        d = sys.argv[1]\n\
        b = np.load(d + '/bands.npy'); s = np.load(d + '/stderr.npy'); k = np.load(d + '/surface.npy')\n\
        assert b.shape == (56, 240, 17) and b.dtype == np.float32, b.shape\n\
        assert s.shape == b.shape and (s >= 0).all() and k.shape == (56, 240)\n\
        assert set(np.unique(k)) <= {-1, 0, 1, 2, 3, 4, 5}, np.unique(k)\n\
        assert b[k >= 0].max() > 0\n\
        r = json.load(open(d + '/render.json'))\n\
        assert r['sheet_rows'] == ['bispectral', 'spectral', 'rgbxrgb', 'rgb']\n\
        print('numpy ok')";
    common::check_with_numpy(check, &out);
}

/// A latitude–longitude EXR: the sky above the horizon `top`, the ground `bottom`.
fn write_environment(path: &Path, channels: &[(&str, f32, f32)]) {
    use exr::prelude::*;
    let (width, height) = (16, 8);
    let list: Vec<AnyChannel<FlatSamples>> = channels
        .iter()
        .map(|&(name, top, bottom)| {
            let values = (0..width * height).map(|p| if p / width < height / 2 { top } else { bottom }).collect();
            AnyChannel::new(name, FlatSamples::F32(values))
        })
        .collect();
    let layer = Layer::new(
        (width, height),
        LayerAttributes::default(),
        Encoding::FAST_LOSSLESS,
        AnyChannels::sort(list.into()),
    );
    Image::from_layer(layer).write().to_file(path).unwrap();
}

#[test]
fn environment_maps_come_from_exr_files_and_bad_ones_are_named() {
    let ws = common::Workspace::new();
    write_environment(&ws.path().join("sky.exr"), &[("R", 0.2, 0.05), ("G", 0.4, 0.05), ("B", 1.0, 0.05)]);
    write_environment(&ws.path().join("grey.exr"), &[("Y", 1.0, 1.0)]);
    let text = |map: &str| {
        format!(
            "[pipeline]\nname = \"env\"\n\n[stage.sky]\nkind = \"file\"\npath = \"{map}\"\n\n\
             [stage.picture]\nkind = \"render\"\ninputs = {{ environment = \"sky\" }}\nwidth = 40\nheight = 30\n\
             samples = 8\nspheres = [{{ centre = [0.0, 0.0, 0.0], material = \"white_paper\" }}]\n\
             lights = [{{ type = \"environment\", map = \"input\", intensity = 2.0 }}]\ncompare = [\"spectral\"]\n"
        )
    };
    let good = ws.write("good.toml", &text("sky.exr"));
    let events = run_json(&good, &ws.path().join("store"), &[]);
    let metrics = &events["picture"]["metrics"];
    // Blue sky light excites the white paper's brightener only a little (it absorbs in the UV):
    // the spectral fold is close.
    assert!(metrics["delta_e_mean_spectral"].as_f64().unwrap() < 5.0, "{metrics}");
    assert!(metrics["exposure"].as_f64().unwrap().is_finite());

    let bad = ws.write("bad.toml", &text("grey.exr"));
    let out = pipeline(&["run", bad.to_str().unwrap(), "--store", ws.path().join("store").to_str().unwrap()]);
    assert!(!out.status.success());
    let message = common::stderr(&out);
    assert!(message.contains("picture") && message.contains("grey.exr") && message.contains("`R`"), "{message}");

    let listing = pipeline(&["kinds", "render"]);
    let listing = String::from_utf8_lossy(&listing.stdout);
    assert!(listing.contains("budget_delta_e") && listing.contains("environment"), "{listing}");
}
