//! The project's side of the peer harness (`benches/peers/run`): writes the shared inputs as
//! files the peers read (`.npy`), then times one piece of work on them and prints one JSON line.
//! The harness alternates these runs with the peers' and prints the medians side by side.
//!
//!   cargo bench --bench peers -- prepare DIR      inputs for every task
//!   cargo bench --bench peers -- TASK DIR         merge | pca | eq8 | render (one timed run)

use faer::Mat;
use fluoro_stages::acquisition::geometry::Setup;
use fluoro_stages::acquisition::materials;
use fluoro_stages::acquisition::sensor::SensorModel;
use fluoro_stages::acquisition::spectra::Excitation;
use fluoro_stages::acquisition::virtual_rig::Simulator;
use fluoro_stages::linalg::principal_axes::{gram_axes, principal_axes, InMemory};
use fluoro_stages::processing::hdr_merge::{merge_series, DarkModel, Exposure, MergeParams};
use fluoro_stages::render::representation::Reduction;
use fluoro_stages::render::{Job, Progress, RenderParams};
use fluoro_stages::steering::reconstruct::{eq8_over_pixels, PairRows, PixelMeasurements};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use stage_api::npy::{self, Array};
use stage_api::{Inputs, TestContext};
use std::path::{Path, PathBuf};
use std::time::Instant;

const MERGE_SIZE: usize = 512;
const EXPOSURES_S: [f64; 7] = [0.001, 0.004, 0.016, 0.064, 0.256, 1.024, 4.096];
const PCA_ROWS: usize = 262_144;
const PAIRS: usize = 170;
/// The measured pairs of the Eq. 8 task (columns of the PCA matrix) and the components kept.
const EQ8_PAIRS: [usize; 5] = [12, 47, 88, 121, 160];
const EQ8_COMPONENTS: usize = 4;
/// The render task: Mitsuba's scene file in `benches/peers/harness.py` describes the same one.
const RENDER_SCENE: &str = r#"
width = 256
height = 256
samples = 64
compare = []
spheres = [{ centre = [0.0, 0.0, 0.0], radius = 1.0, material = "grey:0.5" }]
camera = { position = [0.0, 0.0, 3.6], look_at = [0.0, 0.0, 0.0], fov_deg = 36.0 }
ground = { enabled = false }
lights = [{ type = "environment", map = "uniform", spectrum = "equal_energy", intensity = 1.0 }]
"#;

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| a != "--bench").collect();
    let (Some(task), Some(dir)) = (args.first(), args.get(1)) else {
        eprintln!("usage: cargo bench --bench peers -- prepare|merge|pca|eq8|render DIR (benches/peers/run drives it)");
        std::process::exit(2);
    };
    let dir = PathBuf::from(dir);
    match task.as_str() {
        "prepare" => prepare(&dir),
        "merge" => merge(&dir),
        "pca" => pca(&dir),
        "eq8" => eq8(&dir),
        "render" => render(&dir),
        other => {
            eprintln!("unknown task `{other}`: prepare, merge, pca, eq8 or render");
            std::process::exit(2);
        }
    }
}

fn write<T: npy::Element>(path: PathBuf, shape: Vec<usize>, data: Vec<T>) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(&path, npy::encode(&Array::new(shape, data))).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
}

fn read<T: npy::Element>(path: PathBuf) -> Array<T> {
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e} (run `prepare` first)", path.display()));
    npy::decode(&bytes).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

fn prepare(dir: &Path) {
    prepare_merge(dir);
    prepare_pca(dir);
    eprintln!("inputs written to {}", dir.display());
}

/// Three settings of a fluorescent sphere (reflection, fluorescence, dim UV fluorescence),
/// 7 exposures each with a dark frame, and the true rates (e⁻/s).
fn prepare_merge(dir: &Path) {
    let sensor = SensorModel::default();
    let sim = Simulator::new(
        materials::by_name("fluorescent_yellow").unwrap(),
        Setup::new(MERGE_SIZE, MERGE_SIZE),
        sensor,
        3,
    );
    let settings =
        [(Excitation::Band(540.0), 540.0), (Excitation::Band(440.0), 540.0), (Excitation::Band(380.0), 460.0)];
    let (mut light, mut dark, mut truth) = (vec![], vec![], vec![]);
    for (s, &(excitation, emission)) in settings.iter().enumerate() {
        let rates = sim.rates(60.0, Some(excitation), emission);
        let zeros = vec![0.0f32; rates.len()];
        for (k, &t) in EXPOSURES_S.iter().enumerate() {
            light.extend(sensor.expose(&rates, MERGE_SIZE, t, 1, (s * 100 + k) as u64));
            dark.extend(sensor.expose(&zeros, MERGE_SIZE, t, 1, (s * 100 + 50 + k) as u64));
        }
        truth.extend(rates);
    }
    let frames = vec![settings.len(), EXPOSURES_S.len(), MERGE_SIZE, MERGE_SIZE];
    write(dir.join("merge/light.npy"), frames.clone(), light);
    write(dir.join("merge/dark.npy"), frames, dark);
    write(dir.join("merge/times.npy"), vec![EXPOSURES_S.len()], EXPOSURES_S.to_vec());
    write(dir.join("merge/truth.npy"), vec![settings.len(), MERGE_SIZE, MERGE_SIZE], truth);
}

/// A paper-scale sample matrix (64³ bins × 170 pairs), centred: eight factors whose first has a
/// heavy-tailed weight (a highlight), plus noise of 10⁻³.
fn prepare_pca(dir: &Path) {
    let mut rng = ChaCha8Rng::seed_from_u64(19);
    let factors: Vec<f64> = (0..8 * PAIRS).map(|_| rng.random::<f64>() - 0.5).collect();
    let mut rows = vec![0.0f64; PCA_ROWS * PAIRS];
    for row in rows.chunks_mut(PAIRS) {
        for (t, factor) in factors.chunks(PAIRS).enumerate() {
            let heavy = (4.0 * rng.random::<f64>()).exp() / 10.0;
            let weight =
                0.05 * 0.4f64.powi(t as i32) * if t == 0 { heavy } else { rng.sample::<f64, _>(StandardNormal) };
            row.iter_mut().zip(factor).for_each(|(x, f)| *x += weight * f);
        }
        row.iter_mut().for_each(|x| *x += 1e-3 * rng.sample::<f64, _>(StandardNormal));
    }
    let mut mean = vec![0.0f64; PAIRS];
    rows.chunks(PAIRS).for_each(|row| mean.iter_mut().zip(row).for_each(|(m, x)| *m += x / PCA_ROWS as f64));
    rows.chunks_mut(PAIRS).for_each(|row| row.iter_mut().zip(&mean).for_each(|(x, m)| *x -= m));
    write(dir.join("pca/matrix.npy"), vec![PCA_ROWS, PAIRS], rows);
}

/// The median time of five runs (the first also starts the thread pool), and the last result.
fn median_of_5<T>(mut work: impl FnMut() -> T) -> (f64, T) {
    let mut times = vec![];
    let mut result = None;
    for _ in 0..5 {
        let start = Instant::now();
        result = Some(work());
        times.push(start.elapsed().as_secs_f64());
    }
    times.sort_by(f64::total_cmp);
    (times[2], result.unwrap())
}

fn report(task: &str, seconds: f64, fields: serde_json::Value) {
    let mut line = serde_json::json!({ "task": task, "seconds": seconds });
    line.as_object_mut().unwrap().extend(fields.as_object().unwrap().clone());
    println!("{line}");
}

/// The `hdr_merge` stage's noise-optimal merge of each setting's series (dark frame subtracted).
fn merge(dir: &Path) {
    let (light, dark) = (read::<u16>(dir.join("merge/light.npy")), read::<u16>(dir.join("merge/dark.npy")));
    let truth = read::<f32>(dir.join("merge/truth.npy"));
    let (settings, exposures, pixels) = (light.shape[0], light.shape[1], light.shape[2] * light.shape[3]);
    let sensor = SensorModel::default();
    let params = MergeParams { dark: DarkModel::Frame, ..Default::default() };
    let frame = |s: usize, k: usize| (s * exposures + k) * pixels..(s * exposures + k + 1) * pixels;
    let merge_all = || -> Vec<_> {
        (0..settings)
            .map(|s| {
                let series: Vec<Exposure> = (0..exposures)
                    .map(|k| Exposure {
                        exposure_s: EXPOSURES_S[k],
                        light: &light.data[frame(s, k)],
                        dark: Some(&dark.data[frame(s, k)]),
                    })
                    .collect();
                merge_series(&series, None, &sensor, &params, pixels).expect("merge")
            })
            .collect()
    };
    let (seconds, merged) = median_of_5(merge_all);
    let (mut error2, mut truth2) = (0.0f64, 0.0f64);
    for (s, m) in merged.iter().enumerate() {
        for p in 0..pixels {
            let t = truth.data[s * pixels + p] as f64;
            if t > 0.0 && m.valid[p] == 1 {
                error2 += (m.radiance[p] as f64 - t).powi(2);
                truth2 += t * t;
            }
        }
    }
    let samples = (settings * exposures * pixels) as f64;
    report(
        "merge",
        seconds,
        serde_json::json!({ "samples": samples, "rel_rmse": (error2 / truth2).sqrt(), "of_runs": 5 }),
    );
}

fn pca_matrix(dir: &Path) -> Mat<f64> {
    let matrix = read::<f64>(dir.join("pca/matrix.npy"));
    let columns = matrix.shape[1];
    Mat::from_fn(matrix.shape[0], columns, |r, c| matrix.data[r * columns + c])
}

/// The `pca` stage's Gram route (AᵀA in f64, fixed block order, then the 170×170 eigenproblem),
/// and the route the stage's accuracy bound chooses on this matrix.
fn pca(dir: &Path) {
    let matrix = pca_matrix(dir);
    let held = InMemory(&matrix);
    let start = Instant::now();
    let gram = gram_axes(&held).expect("Gram route");
    let seconds = start.elapsed().as_secs_f64();
    let start = Instant::now();
    let chosen = principal_axes(&held).expect("principal axes");
    let chosen_seconds = start.elapsed().as_secs_f64();
    write(dir.join("pca/project_sigma.npy"), vec![PAIRS], gram.singular_values.clone());
    report(
        "pca",
        seconds,
        serde_json::json!({ "stage_route": chosen.route.name(), "stage_route_seconds": chosen_seconds }),
    );
}

/// Eq. 8 as the `reconstruct` stage applies it: the gain B·P⁺ (precomputed once per angle) on
/// 5 measured pairs at every pixel, writing the value and variance of all 170 pairs (f32).
fn eq8(dir: &Path) {
    let gain_file = dir.join("eq8/gain.npy");
    if !gain_file.exists() {
        prepare_eq8(dir);
    }
    let gain = read::<f64>(gain_file);
    let offset = read::<f64>(dir.join("eq8/offset.npy")).data;
    let measured = read::<f64>(dir.join("eq8/measured.npy"));
    let variance = read::<f64>(dir.join("eq8/variance.npy"));
    let (pixels, m) = (measured.shape[1], measured.shape[0]);
    let gain = Mat::from_fn(PAIRS, m, |c, j| gain.data[c * m + j]);
    let value_rows: Vec<Vec<f64>> = measured.data.chunks(pixels).map(<[f64]>::to_vec).collect();
    let variance_rows: Vec<Vec<f64>> = variance.data.chunks(pixels).map(<[f64]>::to_vec).collect();
    let usable = vec![true; pixels];
    let input = PixelMeasurements { value: &value_rows, variance: &variance_rows, usable: &usable };
    let (mut values, mut variances, mut valid) =
        (vec![0f32; PAIRS * pixels], vec![0f32; PAIRS * pixels], vec![0u8; PAIRS * pixels]);
    let (seconds, ()) = median_of_5(|| {
        let rows = PairRows { value: &mut values, variance: &mut variances, valid: &mut valid };
        assert!(eq8_over_pixels(&gain, &offset, &input, rows).is_empty());
    });
    write(dir.join("eq8/project_values.npy"), vec![PAIRS, pixels], values);
    report("eq8", seconds, serde_json::json!({ "pixels": pixels, "of_runs": 5 }));
}

/// Eq. 8's inputs from the PCA matrix: its first components as the basis, five of its columns
/// as the measurements (with a per-pixel variance), and the gain through the stage's own solver.
fn prepare_eq8(dir: &Path) {
    let matrix = pca_matrix(dir);
    let axes = gram_axes(&InMemory(&matrix)).expect("Gram route");
    let basis = Mat::from_fn(PAIRS, EQ8_COMPONENTS, |r, c| axes.axes[(r, c)]);
    let measured_rows = Mat::from_fn(EQ8_PAIRS.len(), EQ8_COMPONENTS, |j, c| basis[(EQ8_PAIRS[j], c)]);
    let zeros = vec![0.0; PAIRS];
    let linear = fluoro_stages::steering::reconstruct::LinearReconstruction::new(
        &basis,
        &zeros,
        &measured_rows,
        &zeros[..EQ8_PAIRS.len()],
        fluoro_stages::steering::reconstruct::Regularization::TruncatedSvd,
        1e-3,
    )
    .expect("P⁺");
    let m = EQ8_PAIRS.len();
    let gain: Vec<f64> = (0..PAIRS * m).map(|i| linear.gain[(i / m, i % m)]).collect();
    let rows = matrix.nrows();
    let measured: Vec<f64> =
        EQ8_PAIRS.iter().flat_map(|&c| (0..rows).map(move |r| (r, c))).map(|(r, c)| matrix[(r, c)]).collect();
    let variance = vec![1e-6; m * rows];
    write(dir.join("eq8/gain.npy"), vec![PAIRS, m], gain);
    write(dir.join("eq8/offset.npy"), vec![PAIRS], linear.offset.clone());
    write(dir.join("eq8/measured.npy"), vec![m, rows], measured);
    write(dir.join("eq8/variance.npy"), vec![m, rows], variance);
}

/// The render stage's integrator on Mitsuba's scene: a diffuse grey sphere under a uniform
/// environment, 256², 64 samples per pixel; twice (seeds 1, 2) for the noise.
fn render(dir: &Path) {
    let mut params: RenderParams = toml::from_str(RENDER_SCENE).expect("render scene");
    let inputs = Inputs::default();
    let mut luminance = vec![];
    let mut seconds = 0.0;
    for seed in [1, 2] {
        params.seed = seed;
        let job = Job::new(&params, &inputs).expect("render job");
        let start = Instant::now();
        let image = job
            .render(job.uniform_assignment(Reduction::Bispectral), &TestContext, &Progress::new(u64::MAX))
            .expect("render")
            .image;
        if seed == 1 {
            seconds = start.elapsed().as_secs_f64();
        }
        luminance.extend(fluoro_stages::render::luminance(&image));
    }
    write(dir.join("render/project_luminance.npy"), vec![2, params.height, params.width], luminance);
    let samples = (params.width * params.height * params.samples) as f64;
    report("render", seconds, serde_json::json!({ "samples": samples }));
}
