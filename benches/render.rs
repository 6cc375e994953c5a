//! Rendering speed: camera samples per second on one thread and on all cores, and the time to a
//! given noise level at 512×512, for a measured (binned 32³) and an analytic fluorescent
//! material, and per representation of the measured one. Medians of repeated runs.
//!
//!   cargo bench --bench render               (--quick: samples per second only)

use fluoro_stages::acquisition::materials;
use fluoro_stages::render::representation::Reduction;
use fluoro_stages::render::{noise_free_brrdf, relative_noise, Job, Progress, RenderParams};
use stage_api::{Inputs, TestContext};
use std::time::Instant;

fn scene(material: &str, size: usize, samples: usize) -> RenderParams {
    let mut params: RenderParams = toml::from_str(&format!(
        "width = {size}\nheight = {size}\nsamples = {samples}\ncompare = []\n\
         spheres = [{{ centre = [0.0, 0.0, 0.0], material = \"{material}\" }}]\n\
         camera = {{ position = [0.0, 0.6, 3.6], look_at = [0.0, 0.0, 0.0], fov_deg = 36.0 }}"
    ))
    .expect("bench scene parses");
    params.ground.enabled = true;
    params
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Seconds and relative noise of one render.
fn render(job: &Job, reduction: Reduction, threads: usize) -> (f64, f64) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let start = Instant::now();
        let r = job.render(job.uniform_assignment(reduction), &TestContext, &Progress::new(u64::MAX)).unwrap();
        let seconds = start.elapsed().as_secs_f64();
        (seconds, relative_noise(&r.image, &job.sphere_mask(&r.image)))
    })
}

fn main() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let mut inputs = Inputs::default();
    let yellow = materials::by_name("fluorescent_yellow").unwrap();
    inputs.artifacts.insert("brrdf".into(), noise_free_brrdf(&yellow, 32));
    println!("512×512, one sphere on a ground plane, point light + uniform sky (daylight 5600 K)");
    println!("\nsamples per second (4 samples per pixel, median of 3):");
    println!(
        "{:<34} {:>12} {:>12} {:>8}",
        "material / representation",
        "1 thread",
        format!("{cores} threads"),
        "ratio"
    );
    let cases: Vec<(&str, &str, Reduction)> = vec![
        ("analytic fluorescent_yellow", "fluorescent_yellow", Reduction::Bispectral),
        ("measured 32³, bispectral", "measured", Reduction::Bispectral),
        ("measured 32³, pca:3", "measured", Reduction::Pca(3)),
        ("measured 32³, spectral", "measured", Reduction::Spectral),
        ("measured 32³, rgb", "measured", Reduction::Rgb),
    ];
    let mut baseline = None;
    for (label, material, reduction) in &cases {
        let params = scene(material, 512, 4);
        let job = Job::new(&params, &inputs).unwrap();
        let samples = (512 * 512 * 4) as f64;
        let rate = |threads| samples / median((0..3).map(|_| render(&job, *reduction, threads).0).collect());
        let (one, all) = (rate(1), rate(cores));
        let base = *baseline.get_or_insert(all);
        println!("{label:<34} {one:>12.0} {all:>12.0} {:>7.2}x   ({:.2}x the analytic rate)", all / one, all / base);
    }
    fused_against_separate(&inputs, cores);
    if std::env::args().any(|a| a == "--quick") {
        return;
    }
    println!("\ntime to a median relative standard error of 2 % of luminance over the sphere:");
    println!("{:<34} {:>8} {:>10} {:>10}", "material", "samples", "seconds", "noise");
    for (label, material) in [("analytic fluorescent_yellow", "fluorescent_yellow"), ("measured 32³", "measured")] {
        let pilot = scene(material, 512, 8);
        let (_, noise) = render(&Job::new(&pilot, &inputs).unwrap(), Reduction::Bispectral, cores);
        let samples = ((8.0 * (noise / 0.02).powi(2)).ceil() as usize).max(8);
        println!("{label:<34} pilot: 8 samples per pixel give {:.2} %", noise * 100.0);
        let params = scene(material, 512, samples);
        let (seconds, achieved) = render(&Job::new(&params, &inputs).unwrap(), Reduction::Bispectral, cores);
        println!("{label:<34} {samples:>8} {seconds:>10.2} {:>9.2}%", achieved * 100.0);
    }
}

/// The paper's comparison (bispectral, PCA 1–3, spectral, RGB×RGB, RGB of the measured sphere):
/// separate renders against one fused pass (`Job::render_all`), the same images (checked).
fn fused_against_separate(inputs: &Inputs, cores: usize) {
    let reductions = [
        Reduction::Bispectral,
        Reduction::Pca(1),
        Reduction::Pca(2),
        Reduction::Pca(3),
        Reduction::Spectral,
        Reduction::RgbXRgb,
        Reduction::Rgb,
    ];
    let params = scene("measured", 256, 8);
    let job = Job::new(&params, inputs).unwrap();
    let assignments = || -> Vec<_> { reductions.iter().map(|&r| job.uniform_assignment(r)).collect() };
    let separate = || {
        let start = Instant::now();
        let images: Vec<_> = assignments()
            .into_iter()
            .map(|a| job.render(a, &TestContext, &Progress::new(u64::MAX)).unwrap().image.radiance)
            .collect();
        (start.elapsed().as_secs_f64(), images)
    };
    let fused = || {
        let start = Instant::now();
        let all = job.render_all(assignments(), &TestContext, &Progress::new(u64::MAX)).unwrap();
        (start.elapsed().as_secs_f64(), all.renders.into_iter().map(|r| r.image.radiance).collect::<Vec<_>>())
    };
    let (mut one, mut both) = (vec![], vec![]);
    for _ in 0..3 {
        let (a, images_a) = separate();
        let (b, images_b) = fused();
        assert!(images_a == images_b, "a fused render must give the separate renders' images");
        one.push(a);
        both.push(b);
    }
    let (one, both) = (median(one), median(both));
    println!(
        "\n{} representations of the measured sphere, 256², 8 samples per pixel, {cores} threads (median of 3, \
         alternated):\n  separate renders {one:.2} s, one fused pass {both:.2} s: {:.2}x, images identical",
        reductions.len(),
        one / both
    );
}
