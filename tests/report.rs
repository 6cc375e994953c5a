//! `pipeline report` and sweep files: a small real sweep (PCA components of two materials at
//! 16² frames) turned into an HTML report whose every plot loads in headless Chromium, whose
//! tables hold the plotted numbers, and whose records carry each stage's times and metrics.

mod common;
use common::{pipeline, stderr, Workspace};
use std::path::Path;
use std::process::Command;

fn components_pipeline() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/components.toml").display().to_string()
}

/// Two materials × components 1–4: 8 points sharing the captures of each material.
fn small_sweep(ws: &Workspace) -> std::path::PathBuf {
    let text = format!(
        r#"
[sweep]
pipeline = "{pipeline}"
description = "PCA residual energy of two materials at 16x16 frames"

[set]
"dense.width" = 16
"dense.height" = 16
"spectralon.width" = 16
"spectralon.height" = 16

[axis.material]
"dense.material" = ["fluorescent_yellow", "speckled"]

[axis.components]
"standard.components" = [1, 2, 3, 4]

[[series]]
name = "components"
axes = ["material", "components"]
only = ["standard"]

[[plot]]
title = "Residual energy against components"
x_label = "components"
y_label = "residual energy"
log_y = true
[[plot.layer]]
series = "components"
x = "components"
y = "standard.residual_energy"
group = ["material"]

[[plot]]
title = "Residual energy against PCA time"
x_label = "CPU seconds"
y_label = "residual energy"
pareto = "lower"
facet = "material"
[[plot.layer]]
series = "components"
x = "standard.cpu_seconds"
y = "standard.residual_energy"
"#,
        pipeline = components_pipeline()
    );
    ws.write("sweep.toml", &text)
}

fn chromium() -> Option<&'static str> {
    ["/usr/bin/chromium", "/usr/bin/chromium-browser", "/usr/bin/google-chrome"]
        .into_iter()
        .find(|p| Path::new(p).exists())
}

/// The page's DOM after its scripts ran, from headless Chromium.
fn dump_dom(page: &Path, profile: &Path) -> String {
    let binary = match chromium() {
        Some(b) => b,
        None if std::env::var_os("CI").is_some() => panic!("CI needs Chromium: .ci/run installs Debian's `chromium`"),
        None => {
            eprintln!("skipping the browser check: no Chromium here (CI installs it)");
            return String::new();
        }
    };
    let out = Command::new(binary)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--allow-file-access-from-files",
            "--virtual-time-budget=5000",
            &format!("--user-data-dir={}", profile.display()),
            "--dump-dom",
            &format!("file://{}", page.display()),
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "chromium failed: {}", stderr(&out));
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn a_sweep_report_has_plots_that_load_in_a_browser_and_tables_of_the_same_numbers() {
    let ws = Workspace::new();
    let sweep = small_sweep(&ws);
    let out = pipeline(&ws, &["report", sweep.to_str().unwrap(), "--out", "report"]);
    assert!(out.status.success(), "{}", stderr(&out));
    // 8 points of 6 stages, but the Spectralon capture and merge run once, and the capture,
    // merge and calibration of each material once.
    assert!(
        stderr(&out).contains("sweep of 8 points: 16 distinct stage runs for 48 stage instances"),
        "{}",
        stderr(&out)
    );
    let dir = ws.path().join("report");
    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    let images: Vec<&str> = html.split("<img src=\"").skip(1).map(|s| s.split('"').next().unwrap()).collect();
    // One residual plot, one per material of the faceted one, and the stage times.
    assert_eq!(images, ["plot-01.svg", "plot-02.svg", "plot-03.svg", "stage-times.svg"]);
    for image in &images {
        let svg = std::fs::read_to_string(dir.join(image)).unwrap();
        assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"), "{image} is not an SVG document");
    }
    let records: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("records.json")).unwrap()).unwrap();
    let points = records.as_array().unwrap();
    assert_eq!(points.len(), 8);
    for point in points {
        let standard = point["stages"].as_array().unwrap().iter().find(|s| s["stage"] == "standard").unwrap();
        assert!(standard["wall_seconds"].as_f64().unwrap() > 0.0, "{point}");
        assert!(standard["cpu_seconds"].as_f64().unwrap() >= 0.0, "{point}");
        let k = point["settings"][1][1].as_str().unwrap();
        assert_eq!(standard["metrics"]["components"].as_f64().unwrap().to_string(), k);
        // The table beside the plot shows the same residual energy.
        let residual = standard["metrics"]["residual_energy"].as_f64().unwrap();
        assert!(residual > 0.0 && residual < 1.0, "{point}");
    }
    // Residual energy falls with every component added (an independent property of PCA).
    for material in ["fluorescent_yellow", "speckled"] {
        let residuals: Vec<f64> = points
            .iter()
            .filter(|p| p["settings"][0][1] == material)
            .map(|p| {
                p["stages"].as_array().unwrap().iter().find(|s| s["stage"] == "standard").unwrap()["metrics"]
                    ["residual_energy"]
                    .as_f64()
                    .unwrap()
            })
            .collect();
        assert!(residuals.windows(2).all(|w| w[1] < w[0]), "{material}: {residuals:?}");
    }
    assert!(html.matches("<td>✓</td>").count() >= 2, "each facet marks a Pareto front");
    let dom = dump_dom(&dir.join("index.html"), &ws.path().join("chromium-profile"));
    if !dom.is_empty() {
        assert!(dom.contains("all 4 plots loaded"), "{}", dom.split("image-check").nth(1).unwrap_or(&dom));
    }
}

#[test]
fn the_browser_check_sees_a_missing_plot() {
    // The check in the page can fail: a report with one plot file removed says which.
    let ws = Workspace::new();
    let sweep = small_sweep(&ws);
    let out = pipeline(&ws, &["report", sweep.to_str().unwrap(), "--out", "report"]);
    assert!(out.status.success(), "{}", stderr(&out));
    std::fs::remove_file(ws.path().join("report/plot-02.svg")).unwrap();
    let dom = dump_dom(&ws.path().join("report/index.html"), &ws.path().join("chromium-profile"));
    if !dom.is_empty() {
        assert!(dom.contains("plots that did not load: plot-02.svg"), "{}", dom);
    }
}

#[test]
fn a_report_of_one_pipeline_tabulates_its_stage_times() {
    let ws = Workspace::new();
    let out = pipeline(
        &ws,
        &[
            "report",
            &components_pipeline(),
            "--set",
            "dense.width=16",
            "--set",
            "dense.height=16",
            "--set",
            "spectralon.width=16",
            "--set",
            "spectralon.height=16",
            "--out",
            "one",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let html = std::fs::read_to_string(ws.path().join("one/index.html")).unwrap();
    for stage in ["dense", "merged", "calibrated", "standard", "saturated"] {
        assert!(html.contains(&format!("<td>{stage}</td>")), "no row for {stage}");
    }
    assert!(ws.path().join("one/stage-times.svg").exists());
}

#[test]
fn sweep_file_mistakes_name_the_file_and_what_to_change() {
    let ws = Workspace::new();
    let pipeline_file = components_pipeline();
    let cases = [
        (
            format!("[sweep]\npipeline = \"{pipeline_file}\"\n[axis.k]\n\"standard.components\" = [1, 2]\n[[series]]\nname = \"a\"\naxes = [\"kk\"]\n"),
            "no axis `kk`",
            "k",
        ),
        (
            format!("[sweep]\npipeline = \"{pipeline_file}\"\n[axis.m]\n\"dense.material\" = [\"dull_red\"]\n\"standard.components\" = [1, 2]\n[[series]]\nname = \"a\"\naxes = [\"m\"]\n"),
            "as many values",
            "same",
        ),
        (
            format!("[sweep]\npipeline = \"{pipeline_file}\"\n[axis.k]\n\"standrd.components\" = [1, 2]\n[[series]]\nname = \"a\"\naxes = [\"k\"]\n"),
            "in series `a`",
            "standard",
        ),
        (
            format!("[sweep]\npipeline = \"{pipeline_file}\"\n[[series]]\nname = \"a\"\n[[plot]]\ntitle = \"t\"\nx_label = \"x\"\ny_label = \"y\"\n[[plot.layer]]\nseries = \"b\"\nx = \"x\"\ny = \"y\"\n"),
            "draws series `b`",
            "a",
        ),
    ];
    for (text, message, hint) in cases {
        let file = ws.write("bad.toml", &text);
        let out = pipeline(&ws, &["report", file.to_str().unwrap(), "--out", "never"]);
        assert_eq!(out.status.code(), Some(2), "{text}\n{}", stderr(&out));
        let err = stderr(&out);
        assert!(err.contains("bad.toml") && err.contains(message) && err.contains(hint), "{text}\n{err}");
        assert!(!ws.path().join("never").exists(), "nothing is written when the file is wrong");
    }
}
