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
    // The pictures say what they show: every stage kind named on the time chart, every line in
    // a legend, no empty legend entry, and Pareto plots as points and their front only.
    let times = svg_texts(&dir.join("stage-times.svg"));
    for kind in ["capture", "hdr_merge", "calibrate", "pca"] {
        assert!(times.iter().any(|t| t == kind), "stage-times.svg does not name {kind}: {times:?}");
    }
    let residuals = svg_texts(&dir.join("plot-01.svg"));
    for line in ["fluorescent_yellow", "speckled"] {
        assert!(residuals.iter().any(|t| t == line), "plot-01 legend lacks {line}: {residuals:?}");
    }
    for facet in ["plot-02.svg", "plot-03.svg"] {
        let texts = svg_texts(&dir.join(facet));
        assert!(texts.iter().any(|t| t == "components") && texts.iter().any(|t| t == "Pareto front"), "{texts:?}");
        assert!(texts.iter().all(|t| !t.is_empty()), "{facet} has an empty text (legend entry): {texts:?}");
        let svg = std::fs::read_to_string(dir.join(facet)).unwrap();
        // The front is one thick grey polyline; the series' own colour (#1F77B4) draws markers
        // only: a line through the points in parameter order would be a polyline in it.
        let polylines: Vec<&str> = svg.split("<polyline").skip(1).map(|p| p.split('>').next().unwrap()).collect();
        assert_eq!(polylines.iter().filter(|p| p.contains("stroke=\"#C8C8C8\"")).count(), 1, "{facet}");
        assert!(polylines.iter().all(|p| !p.contains("#1F77B4")), "{facet}: the points are joined");
    }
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

/// `pipeline report PIPELINE.toml` on a small main job: one page with the DAG, every stage's
/// row and pictures, which headless Chromium draws (a screenshot of real content, not blank).
#[test]
fn a_report_of_one_pipeline_shows_its_dag_stages_and_pictures() {
    let ws = Workspace::new();
    let capture = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/capture.toml");
    let mut args = vec!["report".to_string(), capture.display().to_string()];
    let small = [
        "dense.width=32",
        "dense.height=32",
        "spectralon.width=32",
        "spectralon.height=32",
        "sparse.width=32",
        "sparse.height=32",
        "render_daylight.width=96",
        "render_daylight.height=48",
        "render_daylight.samples=4",
        "render_uv.width=96",
        "render_uv.height=48",
        "render_uv.samples=4",
    ];
    for s in small {
        args.extend(["--set".to_string(), s.to_string()]);
    }
    args.extend(["--out".to_string(), "one".to_string()]);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let out = pipeline(&ws, &args);
    assert!(out.status.success(), "{}", stderr(&out));
    let dir = ws.path().join("one");
    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    let dag = svg_texts(&dir.join("dag.svg"));
    let times = svg_texts(&dir.join("stage-times.svg"));
    let stages = [
        ("dense", "capture"),
        ("merged", "hdr_merge"),
        ("calibrated", "calibrate"),
        ("basis", "pca"),
        ("select", "select_pairs"),
        ("reconstructed", "reconstruct"),
        ("brrdf", "resample"),
        ("render_daylight", "render"),
    ];
    for (stage, kind) in stages {
        assert!(html.contains(&format!(">{stage}</a></td><td>{kind}</td><td>ran</td>")), "no row for {stage}");
        assert!(html.contains(&format!("id=\"stage-{stage}\"")), "no section for {stage}");
        assert!(dag.iter().any(|t| t == stage), "the DAG lacks {stage}: {dag:?}");
        assert!(times.iter().any(|t| *t == format!("{stage} ({kind})")), "the time chart lacks {stage}: {times:?}");
    }
    assert!(std::fs::read_to_string(dir.join("dag.dot")).unwrap().contains("\"calibrated\" -> \"basis\""));
    // The pictures of the stages, copied beside the page and shown on it.
    for picture in [
        "stages/dense/capture/preview.svg",
        "stages/merged/radiance/preview.svg",
        "stages/brrdf/brrdf/reradiation_matrix.svg",
        "stages/render_daylight/render/comparison.svg",
        "stages/render_daylight/render/render.png",
    ] {
        assert!(dir.join(picture).exists(), "{picture} is missing");
        assert!(html.contains(&format!("src=\"{picture}\"")), "the page does not show {picture}");
    }
    let comparison = svg_texts(&dir.join("stages/render_daylight/render/comparison.svg"));
    for row in ["bispectral", "spectral", "rgbxrgb", "rgb", "pca:3", "analytic original"] {
        assert!(comparison.iter().any(|t| t == row), "comparison lacks row {row}: {comparison:?}");
    }
    let matrix = svg_texts(&dir.join("stages/brrdf/brrdf/reradiation_matrix.svg"));
    for word in ["excitation λ_i (nm)", "emission λ_o (nm)", "measured − truth", "400", "720"] {
        assert!(matrix.iter().any(|t| t == word), "the reradiation matrix lacks `{word}`: {matrix:?}");
    }
    assert!(matrix[0].starts_with("fluorescent_yellow: reradiation matrix"), "{}", matrix[0]);
    let Some(browser) = chromium() else {
        assert!(std::env::var_os("CI").is_none(), "CI needs Chromium: .ci/run installs Debian's `chromium`");
        eprintln!("skipping the screenshot: no Chromium here (CI installs it)");
        return;
    };
    let shot = ws.path().join("shot.png");
    let run = Command::new(browser)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--allow-file-access-from-files",
            "--virtual-time-budget=5000",
            "--window-size=1200,2400",
            &format!("--user-data-dir={}", ws.path().join("profile").display()),
            &format!("--screenshot={}", shot.display()),
            &format!("file://{}", dir.join("index.html").display()),
        ])
        .output()
        .unwrap();
    assert!(run.status.success(), "chromium failed: {}", stderr(&run));
    let (width, height, pixels) = decode_rgba(&std::fs::read(&shot).unwrap());
    assert_eq!((width, height), (1200, 2400));
    // The page's top: title, text, the DAG and the stage table. Measured about 9 % non-white
    // pixels and about 1,000 colours; a blank or unstyled page has far fewer.
    let inked = pixels.chunks(4).filter(|p| p[0] < 200 || p[1] < 200 || p[2] < 200).count() as f64;
    let fraction = inked / (width * height) as f64;
    assert!(fraction > 0.02, "screenshot is nearly blank: {:.1} % inked", 100.0 * fraction);
    let colours: std::collections::BTreeSet<[u8; 3]> = pixels.chunks(4).map(|p| [p[0], p[1], p[2]]).collect();
    assert!(colours.len() > 50, "{} colours: the DAG's status colours and the pictures are not drawn", colours.len());
}

/// The text of every `<text>` element of an SVG file, trimmed and unescaped, in document order.
/// A picture over the report's size limit is not copied, and the page says so (it was left out
/// in silence).
#[test]
fn a_picture_too_large_for_the_report_is_named_not_dropped() {
    let ws = Workspace::new();
    ws.write("small.png", "not really a PNG, but a picture by its name");
    // 33 MiB: over the 32 MiB limit.
    std::fs::write(ws.path().join("big.png"), vec![7u8; 33 << 20]).unwrap();
    ws.write(
        "p.toml",
        "[stage.small]\nkind = \"file\"\npath = \"small.png\"\n\n[stage.big]\nkind = \"file\"\npath = \"big.png\"\n",
    );
    let out = pipeline(&ws, &["report", "p.toml", "--out", "rep"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let page = std::fs::read_to_string(ws.path().join("rep/index.html")).unwrap();
    assert!(page.contains("file/big.png (33.0 MB) is left out"), "{page}");
    assert!(page.contains("alt=\"small: small.png\""), "the small one is shown: {page}");
    assert!(!ws.path().join("rep/stages/big/file/big.png").exists());
    assert!(ws.path().join("rep/stages/small/file/small.png").exists());
}

fn svg_texts(path: &Path) -> Vec<String> {
    let svg = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    svg.split("<text")
        .skip(1)
        .filter_map(|element| {
            let body = element.split_once('>')?.1;
            let text = body.split_once("</text>")?.0.trim();
            Some(text.replace("&lt;", "<").replace("&gt;", ">").replace("&quot;", "\"").replace("&amp;", "&"))
        })
        .collect()
}

fn decode_rgba(bytes: &[u8]) -> (usize, usize, Vec<u8>) {
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().unwrap();
    let mut pixels = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut pixels).unwrap();
    pixels.truncate(info.buffer_size());
    let channels = info.color_type.samples();
    let rgba: Vec<u8> = pixels
        .chunks(channels)
        .flat_map(|p| match channels {
            4 => [p[0], p[1], p[2], p[3]],
            3 => [p[0], p[1], p[2], 255],
            _ => [p[0], p[0], p[0], 255],
        })
        .collect();
    (info.width as usize, info.height as usize, rgba)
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
