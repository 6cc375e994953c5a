//! Correctness of the renderer against independent answers: the white furnace, a Lambertian
//! sphere's closed form, reciprocity through the renderer, energy and photon conservation, a
//! binned material against its analytic original, a 4-D quadrature of one pixel, thread-count
//! independence, and the paper's comparisons.

use super::colour::{EMISSION_BANDS, EXCITATION_BANDS};
use super::integrator::{self, Settings};
use super::representation::{Lobe, MeasuredBrrdf, Reduction, Representation};
use super::scene::{LightParams, SphereParams};
use super::vector::{self, Vec3};
use super::*;
use crate::processing::binning::Parameterization;
use stage_api::{Inputs, TestContext};
use std::f64::consts::PI;

fn sphere(centre: [f64; 3], material: &str) -> SphereParams {
    SphereParams { centre, radius: 1.0, material: material.into() }
}

fn point(position: [f64; 3], spectrum: &str, intensity: f64) -> LightParams {
    LightParams::Point { position, spectrum: spectrum.into(), intensity }
}

fn uniform_sky(spectrum: &str, intensity: f64) -> LightParams {
    LightParams::Environment {
        map: "uniform".into(),
        spectrum: spectrum.into(),
        intensity,
        rotation_deg: 0.0,
        sun_elevation_deg: 4.0,
    }
}

fn params(spheres: Vec<SphereParams>, lights: Vec<LightParams>) -> RenderParams {
    let mut p =
        RenderParams { width: 48, height: 36, samples: 8, spheres, lights, compare: vec![], ..RenderParams::default() };
    p.ground.enabled = false;
    p
}

fn inputs_with_brrdf(material: &str, bins: usize) -> Inputs {
    let mut inputs = Inputs::default();
    inputs.artifacts.insert("brrdf".into(), noise_free_brrdf(&materials::by_name(material).unwrap(), bins));
    inputs
}

#[test]
fn white_furnace_renders_the_light_radiance() {
    for material in ["grey:1", "measured"] {
        let mut p = params(vec![sphere([0.0, 0.0, 0.0], material)], vec![uniform_sky("equal_energy", 1.0)]);
        p.samples = 1024;
        let inputs = inputs_with_brrdf("spectralon", 8);
        let job = Job::new(&p, &inputs).unwrap();
        // `spectralon` is 99 % white; the grey sphere is 100 %.
        let albedo = if material == "measured" { 0.99 } else { 1.0 };
        let r = job.render(job.uniform_assignment(Reduction::Bispectral), &TestContext, &Progress::new(1)).unwrap();
        let mut worst_z: f64 = 0.0;
        let mut sum = [0.0; EMISSION_BANDS];
        let mut variance_sum = [0.0; EMISSION_BANDS];
        let mut count = 0;
        let (w, h) = (p.width, p.height);
        // Pixels whose neighbours all see the sphere: the silhouette mixes in the sky.
        let inside = |k: usize| {
            let (x, y) = (k % w, k / w);
            x > 0
                && y > 0
                && x + 1 < w
                && y + 1 < h
                && [k, k - 1, k + 1, k - w, k + w].iter().all(|&j| r.image.surface[j] == 0)
        };
        for (k, (l, v)) in r.image.radiance.iter().zip(&r.image.variance).enumerate() {
            if !inside(k) {
                continue;
            }
            count += 1;
            for o in 0..EMISSION_BANDS {
                sum[o] += l[o];
                variance_sum[o] += v[o];
                if v[o] > 0.0 {
                    worst_z = worst_z.max((l[o] - albedo).abs() / v[o].sqrt());
                }
            }
        }
        for o in 0..EMISSION_BANDS {
            let mean = sum[o] / count as f64;
            // The mean over the pixels has its standard error from the pixels' own variances:
            // measured 0.034 % for the grey sphere and 0.10 % for the measured one.
            let standard_error = variance_sum[o].sqrt() / count as f64;
            assert!(standard_error < 1.5e-3, "{material} band {o}: standard error {standard_error}");
            assert!(
                (mean - albedo).abs() < 4.0 * standard_error,
                "{material} band {o}: {mean}, {:.1} standard errors from {albedo}",
                (mean - albedo).abs() / standard_error
            );
        }
        assert!(worst_z < 6.0, "{material}: a pixel is {worst_z} standard errors from the furnace value");
    }
}

/// Ray–sphere by the test's own algebra (unit sphere at the origin).
fn hit_unit_sphere(origin: Vec3, d: Vec3) -> Option<Vec3> {
    let b = vector::dot(origin, d);
    let c = vector::dot(origin, origin) - 1.0;
    let disc = b * b - c;
    (disc >= 0.0).then(|| vector::add(origin, vector::scale(d, -b - disc.sqrt())))
}

#[test]
fn lambertian_sphere_under_a_point_light_matches_its_closed_form() {
    let light = [3.0, 4.0, 2.0];
    let p = params(vec![sphere([0.0, 0.0, 0.0], "grey:0.5")], vec![point(light, "equal_energy", 7.0)]);
    let job = Job::new(&p, &Inputs::default()).unwrap();
    let rep = job.representation(0, Reduction::Bispectral).unwrap();
    let eye = p.camera.position;
    let (mut checked, mut lit) = (0, 0);
    for (x, y) in [(24.0, 18.0), (30.0, 12.0), (18.0, 22.0), (27.5, 25.0), (20.0, 10.0)] {
        let d = job.scene.camera.direction(x, y);
        let Some(hit) = hit_unit_sphere(eye, d) else { continue };
        let to_light = vector::sub(light, hit);
        let distance2 = vector::dot(to_light, to_light);
        let cos = vector::dot(hit, vector::normalize(to_light)).max(0.0);
        let expected = 0.5 / PI * 7.0 * cos / distance2;
        lit += usize::from(expected > 0.0);
        let got = integrator::radiance_along(&job.scene, &[&rep], eye, d, 5);
        for o in 0..EMISSION_BANDS {
            // 1e-6: the shading point is lifted 1e-7 off the surface against self-shadowing.
            assert!((got[o] - expected).abs() <= 1e-6 * expected, "({x}, {y}) band {o}: {} vs {expected}", got[o]);
        }
        checked += 1;
    }
    assert!(checked >= 4 && lit >= 3, "{checked} pixels on the sphere, {lit} lit");
}

#[test]
fn swapping_camera_and_light_gives_the_same_reflection() {
    // L(B ← x) d_A² / cosθ_A = f(A → B) I = L(A ← x) d_B² / cosθ_B for a point light of
    // intensity I, when f is reciprocal (the non-fluorescent part).
    let (a, b) = ([2.0, 1.5, 3.0], [-1.0, 0.5, 3.5]);
    for material in ["glossy_blue", "measured"] {
        let p = params(vec![sphere([0.0, 0.0, 0.0], material)], vec![point(a, "equal_energy", 1.0)]);
        let inputs = inputs_with_brrdf("glossy_blue", 24);
        let job = Job::new(&p, &inputs).unwrap();
        let rep = job.representation(0, Reduction::Bispectral).unwrap();
        let x = vector::normalize([0.4, 0.5, 0.9]);
        let look = |from: Vec3, light: Vec3| {
            let mut scene = job.scene.clone();
            scene.lights = vec![scene::Light::Point { position: light, intensity: [1.0; EXCITATION_BANDS] }];
            let d = vector::normalize(vector::sub(x, from));
            let l = integrator::radiance_along(&scene, &[&rep], from, d, 5);
            let to_light = vector::sub(light, x);
            let scale = vector::dot(to_light, to_light) / vector::dot(x, vector::normalize(to_light));
            l.map(|v| v * scale)
        };
        let (forward, backward) = (look(b, a), look(a, b));
        for o in 0..EMISSION_BANDS {
            let tolerance = 1e-9 + 1e-6 * forward[o].abs();
            assert!(forward[o] > 0.0 && (forward[o] - backward[o]).abs() < tolerance, "{material} {o}");
        }
    }
}

/// ∫ R[o][i](ω_i, ω_o) cosθ_o dω_o by a midpoint rule over the hemisphere.
fn hemispherical_albedo(rep: &Representation, wi: Vec3) -> [[f64; EXCITATION_BANDS]; EMISSION_BANDS] {
    let (nt, np) = (90, 180);
    let mut total = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
    for t in 0..nt {
        let theta = (t as f64 + 0.5) / nt as f64 * PI / 2.0;
        for f in 0..np {
            let phi = (f as f64 + 0.5) / np as f64 * 2.0 * PI;
            let wo = [theta.sin() * phi.cos(), theta.sin() * phi.sin(), theta.cos()];
            let weight = theta.cos() * theta.sin() * (PI / 2.0 / nt as f64) * (2.0 * PI / np as f64);
            let m = rep.area_average_matrix(wi, wo);
            for o in 0..EMISSION_BANDS {
                for i in 0..EXCITATION_BANDS {
                    total[o][i] += weight * m[o][i];
                }
            }
        }
    }
    total
}

#[test]
fn fluorescence_never_creates_energy_or_photons() {
    let all = [true; EXCITATION_BANDS];
    let emission = crate::acquisition::spectra::emission_bands();
    let excitation = crate::acquisition::spectra::excitation_bands();
    let mut reps: Vec<(String, Representation)> = materials::LIBRARY
        .iter()
        .map(|name| {
            let m = materials::by_name(name).unwrap();
            (name.to_string(), Representation::analytic(&m, Reduction::Bispectral, &all).unwrap())
        })
        .collect();
    let binned = MeasuredBrrdf::from_material(
        &materials::by_name("fluorescent_yellow").unwrap(),
        16,
        Parameterization::Rusinkiewicz,
    );
    let lobe = Lobe { glossy_fraction: 0.5, alpha: 0.05 };
    reps.push((
        "binned fluorescent_yellow".into(),
        Representation::measured(&binned, Reduction::Bispectral, &all, lobe),
    ));
    for (name, rep) in &reps {
        for theta in [0.0f64, 40.0, 70.0] {
            let wi = [theta.to_radians().sin(), 0.0, theta.to_radians().cos()];
            let albedo = hemispherical_albedo(rep, wi);
            for i in 0..EXCITATION_BANDS {
                let reflected = if i == 0 { 0.0 } else { albedo[i - 1][i] };
                let energy: f64 = (0..EMISSION_BANDS).map(|o| albedo[o][i]).sum();
                // Photons: energy at λ_o carries λ_o/λ_i as many photons per joule as at λ_i.
                let emitted_photons: f64 = (0..EMISSION_BANDS)
                    .filter(|&o| o + 1 != i)
                    .map(|o| albedo[o][i] * emission[o] / excitation[i])
                    .sum();
                assert!(energy <= 1.0 + 1e-3, "{name} θ_i {theta} band {i}: energy albedo {energy}");
                assert!(
                    emitted_photons <= (1.0 - reflected) + 1e-3,
                    "{name} θ_i {theta} band {i}: {emitted_photons} photons emitted, {} absorbed",
                    1.0 - reflected
                );
            }
        }
    }
}

#[test]
fn a_binned_material_renders_close_to_its_analytic_original() {
    let mut p = params(
        vec![sphere([0.0, 0.0, 0.0], "measured")],
        vec![point([4.0, 5.0, 5.0], "daylight_5600k", 40.0), uniform_sky("daylight_5600k", 0.15)],
    );
    p.width = 96;
    p.height = 72;
    p.samples = 16;
    // Stated bounds at 32³: ΔE2000 mean < 0.2 matte, < 0.4 glossy (the GGX α = 0.03 highlight is
    // narrower than a bin); p95 < 1 (measured 0.12 / 0.31 and 0.24 / 0.67).
    for (material, bound_mean) in [("dull_red", 0.2), ("fluorescent_yellow", 0.4)] {
        let inputs = inputs_with_brrdf(material, 32);
        let job = Job::new(&p, &inputs).unwrap();
        let outputs = job.run(&TestContext).unwrap();
        let mean = outputs.metrics["delta_e_mean_vs_analytic"];
        let p95 = outputs.metrics["delta_e_p95_vs_analytic"];
        assert!(mean < bound_mean && p95 < 1.0, "{material}: ΔE2000 mean {mean} (bound {bound_mean}), p95 {p95}");
        assert!(mean > 0.0, "{material}: the binned and analytic renders cannot be identical");
    }
}

/// Gauss–Legendre nodes and weights on [0, 1].
fn gauss_legendre(n: usize) -> Vec<(f64, f64)> {
    // Newton iteration on P_n from Chebyshev guesses.
    (0..n)
        .map(|k| {
            let mut x = (PI * (k as f64 + 0.75) / (n as f64 + 0.5)).cos();
            let mut derivative = 0.0;
            for _ in 0..100 {
                let (mut p0, mut p1) = (1.0, x);
                for j in 2..=n {
                    let p2 = ((2 * j - 1) as f64 * x * p1 - (j - 1) as f64 * p0) / j as f64;
                    p0 = p1;
                    p1 = p2;
                }
                derivative = n as f64 * (x * p1 - p0) / (x * x - 1.0);
                let step = p1 / derivative;
                x -= step;
                if step.abs() < 1e-15 {
                    break;
                }
            }
            let w = 2.0 / ((1.0 - x * x) * derivative * derivative);
            ((x + 1.0) / 2.0, w / 2.0)
        })
        .collect()
}

#[test]
fn one_pixel_matches_an_independent_quadrature_within_its_standard_error() {
    let corner = [-1.0, 3.0, 1.0];
    let (edge_u, edge_v) = ([0.0, 0.0, -1.5], [2.0, 0.0, 0.0]); // faces −y, towards the sphere
    let area = LightParams::Area { corner, edge_u, edge_v, spectrum: "daylight_5600k".into(), radiance: 2.0 };
    let mut p = params(vec![sphere([0.0, 0.0, 0.0], "dull_red")], vec![area]);
    p.samples = 4096;
    let job = Job::new(&p, &Inputs::default()).unwrap();
    let rep = job.representation(0, Reduction::Bispectral).unwrap();
    let scene::Light::Area { radiance, .. } = job.scene.lights[0].clone() else { unreachable!() };
    let settings = Settings { width: p.width, height: p.height, samples: p.samples, seed: 3 };
    let (x, y) = (26, 14);
    let (estimate, variance, surface) = integrator::pixel(&job.scene, &[&rep], &settings, x, y);
    assert_eq!(surface, 0);
    // Quadrature: 4 × 4 nodes over the pixel, 16 × 16 over the light, all by the test's own
    // geometry and the material's band matrix.
    let material = materials::by_name("dull_red").unwrap();
    let pixel_nodes = gauss_legendre(4);
    let light_nodes = gauss_legendre(16);
    let normal = vector::normalize(vector::cross(edge_u, edge_v));
    let light_area = vector::length(vector::cross(edge_u, edge_v));
    let mut quadrature = [0.0; EMISSION_BANDS];
    for &(px, wx) in &pixel_nodes {
        for &(py, wy) in &pixel_nodes {
            let d = job.scene.camera.direction(x as f64 + px, y as f64 + py);
            let hit = hit_unit_sphere(p.camera.position, d).expect("the pixel lies inside the sphere");
            let frame = vector::Frame::around(hit);
            let wo = frame.to_local(vector::scale(d, -1.0));
            for &(s, ws) in &light_nodes {
                for &(t, wt) in &light_nodes {
                    let q = vector::add(corner, vector::add(vector::scale(edge_u, s), vector::scale(edge_v, t)));
                    let to = vector::sub(q, hit);
                    let d2 = vector::dot(to, to);
                    let w = vector::normalize(to);
                    let (cos_surface, cos_light) = (vector::dot(w, hit), -vector::dot(w, normal));
                    if cos_surface <= 0.0 || cos_light <= 0.0 {
                        continue;
                    }
                    let m = material.band_matrix(frame.to_local(w), wo);
                    let geometry = cos_surface * cos_light / d2 * light_area * wx * wy * ws * wt;
                    for o in 0..EMISSION_BANDS {
                        let sum: f64 = (0..EXCITATION_BANDS).map(|i| m[o][i] * radiance[i]).sum();
                        quadrature[o] += sum * geometry;
                    }
                }
            }
        }
    }
    for o in 0..EMISSION_BANDS {
        let se = variance[o].sqrt();
        assert!(se > 0.0 && se < 0.05 * estimate[o], "band {o}: standard error {se} of {}", estimate[o]);
        let z = (estimate[o] - quadrature[o]).abs() / se;
        assert!(
            z < 4.0,
            "band {o}: renderer {} ± {se}, quadrature {}: {z:.1} standard errors",
            estimate[o],
            quadrature[o]
        );
    }
}

#[test]
fn images_do_not_depend_on_the_thread_count() {
    let mut p = params(
        vec![sphere([0.0, 0.0, 0.0], "measured"), sphere([2.2, 0.0, 0.0], "speckled")],
        vec![point([4.0, 5.0, 5.0], "daylight_5600k", 40.0), uniform_sky("blue", 0.3)],
    );
    p.ground.enabled = true;
    let inputs = inputs_with_brrdf("fluorescent_yellow", 8);
    let job = Job::new(&p, &inputs).unwrap();
    let render = |threads: usize| {
        rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap().install(|| {
            job.render(job.uniform_assignment(Reduction::Bispectral), &TestContext, &Progress::new(1)).unwrap().image
        })
    };
    let (one, two) = (render(1), render(2));
    assert!(one.radiance.iter().flatten().any(|&v| v > 0.0));
    assert_eq!(one.radiance, two.radiance);
    assert_eq!(one.variance, two.variance);
}

/// Measured and speckled spheres (two analytic layers), the ground, a point light, an area light
/// the lobe samples can hit and a sky: every path a sample can be shaded by.
fn scene_of_every_shading_path() -> RenderParams {
    let area = LightParams::Area {
        corner: [-1.0, 4.0, 1.0],
        edge_u: [2.0, 0.0, 0.0],
        edge_v: [0.0, 0.0, -2.0],
        spectrum: "daylight_5600k".into(),
        radiance: 3.0,
    };
    let mut p = params(
        vec![sphere([0.0, 0.0, 0.0], "measured"), sphere([2.2, 0.0, 0.0], "speckled")],
        vec![point([4.0, 5.0, 5.0], "uv", 40.0), area, uniform_sky("blue", 0.3)],
    );
    p.ground.enabled = true;
    p
}

#[test]
fn a_fused_render_gives_each_assignment_the_image_of_its_own_render() {
    // The ground is the same in every assignment; the analytic original replaces the measured
    // sphere in one assignment (its own angular group).
    let p = scene_of_every_shading_path();
    let inputs = inputs_with_brrdf("fluorescent_yellow", 8);
    let job = Job::new(&p, &inputs).unwrap();
    let mut assignments: Vec<Vec<Representation>> =
        [Reduction::Bispectral, Reduction::Rgb, Reduction::Pca(2), Reduction::Spectral]
            .map(|r| job.uniform_assignment(r))
            .into();
    assignments.push(job.analytic_truth().expect("the binned BRRDF names its material"));
    let alone: Vec<Image> =
        assignments.iter().map(|a| job.render(a.clone(), &TestContext, &Progress::new(1)).unwrap().image).collect();
    let fused = job.render_all(assignments, &TestContext, &Progress::new(1)).unwrap();
    assert_eq!(fused.passes, 1, "the analytic original is sampled like the measured sphere");
    for (k, (one, fused)) in alone.iter().zip(&fused.renders).enumerate() {
        assert!(one.radiance.iter().flatten().any(|&v| v > 0.0));
        assert_eq!(one.radiance, fused.image.radiance, "assignment {k}");
        assert_eq!(one.variance, fused.image.variance, "assignment {k}");
        assert_eq!(one.surface, fused.image.surface, "assignment {k}");
    }
    // The assignments differ (else the comparison above proves nothing).
    assert_ne!(alone[0].radiance, alone[1].radiance);
    assert_ne!(alone[0].radiance, alone[4].radiance);
}

#[test]
fn shading_on_vector_lanes_gives_the_portable_codes_bits() {
    // Every shading path, with the CPU's AVX2 lanes and then without them.
    let p = scene_of_every_shading_path();
    let inputs = inputs_with_brrdf("fluorescent_yellow", 8);
    let job = Job::new(&p, &inputs).unwrap();
    let render = || {
        let assignments =
            vec![job.uniform_assignment(Reduction::Bispectral), job.uniform_assignment(Reduction::Pca(2))];
        job.render_all(assignments, &TestContext, &Progress::new(1)).unwrap().renders
    };
    let vector = render();
    integrator::PORTABLE_ONLY.store(true, std::sync::atomic::Ordering::Relaxed);
    let portable = render();
    integrator::PORTABLE_ONLY.store(false, std::sync::atomic::Ordering::Relaxed);
    #[cfg(target_arch = "x86_64")]
    if !std::arch::is_x86_feature_detected!("avx2") {
        eprintln!("this CPU has no AVX2: both renders took the portable code");
    }
    for (v, p) in vector.iter().zip(&portable) {
        assert!(v.image.radiance.iter().flatten().any(|&x| x > 0.0));
        let bits = |image: &Image| -> Vec<u64> {
            image.radiance.iter().chain(&image.variance).flatten().map(|x| x.to_bits()).collect()
        };
        assert_eq!(bits(&v.image), bits(&p.image));
    }
}

#[test]
fn assignments_sampled_differently_are_rendered_in_passes_of_their_own() {
    let p = params(vec![sphere([0.0, 0.0, 0.0], "measured")], vec![uniform_sky("daylight_5600k", 1.0)]);
    let inputs = inputs_with_brrdf("fluorescent_yellow", 8);
    let job = Job::new(&p, &inputs).unwrap();
    let reference = job.uniform_assignment(Reduction::Bispectral);
    let mut resampled = reference.clone();
    resampled[0].lobe = Lobe { glossy_fraction: 0.0, alpha: 1.0 };
    let alone = job.render(resampled.clone(), &TestContext, &Progress::new(1)).unwrap().image;
    let fused = job.render_all(vec![reference, resampled], &TestContext, &Progress::new(1)).unwrap();
    assert_eq!(fused.passes, 2);
    assert_eq!(fused.renders[1].image.radiance, alone.radiance);
}

fn comparison_per_sphere(outputs: &stage_api::Outputs) -> serde_json::Value {
    outputs.artifacts["render"].json::<serde_json::Value>("render.json").unwrap()
}

#[test]
fn reduced_models_fail_where_the_paper_shows_it() {
    // Yellow (excited from the UV to the blue), green (excited in the blue), white paper (an
    // optical brightener, excited in the UV) and a non-fluorescent blue.
    let spheres = vec![
        sphere([-3.3, 0.0, 0.0], "fluorescent_yellow"),
        sphere([-1.1, 0.0, 0.0], "fluorescent_green"),
        sphere([1.1, 0.0, 0.0], "white_paper"),
        sphere([3.3, 0.0, 0.0], "glossy_blue"),
    ];
    let per_sphere = |light: &str| {
        let mut p = params(spheres.clone(), vec![point([0.0, 5.0, 6.0], light, 40.0), uniform_sky(light, 0.1)]);
        p.width = 144;
        p.height = 40;
        p.camera = scene::CameraParams { position: [0.0, 0.5, 9.0], look_at: [0.0, 0.0, 0.0], fov_deg: 18.0 };
        p.compare = vec!["spectral".into(), "rgbxrgb".into(), "rgb".into()];
        let job = Job::new(&p, &Inputs::default()).unwrap();
        let summary = comparison_per_sphere(&job.run(&TestContext).unwrap());
        let mut table = BTreeMap::new();
        for c in summary["comparisons"].as_array().unwrap() {
            let means: Vec<f64> = c["per_sphere"].as_array().unwrap().iter().map(|s| s[0].as_f64().unwrap()).collect();
            table.insert(c["representation"].as_str().unwrap().to_string(), means);
        }
        table
    };
    let daylight = per_sphere("daylight_5600k");
    // A non-fluorescent material is exactly spectral; RGB×RGB misses the fluorescent yellow.
    assert!(daylight["spectral"][3] < 1e-9, "{:?}", daylight["spectral"]);
    assert!(daylight["rgbxrgb"][0] > 2.0, "{:?}", daylight["rgbxrgb"]);
    // Under UV or blue light the spectral model loses the fluorescence of every sphere the light
    // excites (a clearly visible difference) and stays exact for the non-fluorescent one.
    for (light, excited) in [("uv", vec![0, 2]), ("blue", vec![0, 1])] {
        let table = per_sphere(light);
        for k in excited {
            assert!(table["spectral"][k] > 10.0 && table["rgb"][k] > 10.0, "{light} {k}: {table:?}");
        }
        assert!(table["spectral"][3] < 1e-9, "{light}: {:?}", table["spectral"]);
    }
}

#[test]
fn the_budget_picks_cheap_models_where_they_suffice_and_keeps_them_within_it() {
    let mut p = params(
        vec![sphere([-1.2, 0.0, 0.0], "measured"), sphere([1.2, 0.0, 0.0], "glossy_blue")],
        vec![point([0.0, 5.0, 6.0], "blue", 40.0)],
    );
    p.budget_delta_e = Some(1.0);
    let inputs = inputs_with_brrdf("fluorescent_yellow", 16);
    let job = Job::new(&p, &inputs).unwrap();
    let outputs = job.run(&TestContext).unwrap();
    let summary = comparison_per_sphere(&outputs);
    let rows = summary["budget"].as_array().unwrap();
    let chosen: Vec<&serde_json::Value> = rows.iter().filter(|r| r["chosen"].as_bool().unwrap()).collect();
    assert_eq!(chosen.len(), 2);
    for row in &chosen {
        assert!(row["delta_e_p95"].as_f64().unwrap() <= 1.0);
        // Every cheaper representation of that sphere misses the budget.
        let cheaper_passing = rows.iter().any(|r| {
            r["sphere"] == row["sphere"]
                && r["cost"].as_f64() < row["cost"].as_f64()
                && r["meets_budget"].as_bool().unwrap()
        });
        assert!(!cheaper_passing, "{row}");
    }
    // The fluorescent sphere under blue light cannot be spectral or RGB; the glossy blue can be
    // spectral (exact for it).
    assert!(!["spectral", "rgb"].contains(&chosen[0]["representation"].as_str().unwrap()), "{}", chosen[0]);
    let blue = rows.iter().find(|r| r["sphere"] == 1 && r["representation"] == "spectral").unwrap();
    assert_eq!(blue["delta_e_p95"].as_f64().unwrap(), 0.0);
    assert!(outputs.metrics["budget_delta_e_p95_max"] <= 1.0);
    assert!(outputs.metrics["budget_cost_ratio"] < 0.6, "{}", outputs.metrics["budget_cost_ratio"]);
}

/// Maps contracted with a fixed light once per render give what contracting them at every
/// lookup gives: to f32 rounding of the table for grids (bispectral, PCA, RGB), exactly for
/// analytic materials; a slot without a fixed spectrum falls back to the full contraction.
#[test]
fn maps_lit_by_a_fixed_light_reflect_as_the_full_contraction() {
    let all = [true; EXCITATION_BANDS];
    let binned = MeasuredBrrdf::from_material(
        &materials::by_name("fluorescent_yellow").unwrap(),
        16,
        Parameterization::Rusinkiewicz,
    );
    let lobe = Lobe { glossy_fraction: 0.5, alpha: 0.05 };
    let daylight = light_spectra::named("daylight_5600k").unwrap();
    let uv = light_spectra::named("uv").unwrap();
    let yellow = materials::by_name("fluorescent_yellow").unwrap();
    let cases = [Reduction::Bispectral, Reduction::Pca(3), Reduction::Rgb]
        .map(|r| (r, Representation::measured(&binned, r, &all, lobe)))
        .into_iter()
        .chain(
            [Reduction::Bispectral, Reduction::Rgb].map(|r| (r, Representation::analytic(&yellow, r, &all).unwrap())),
        );
    for (index, (reduction, plain)) in cases.enumerate() {
        // Analytic maps contracted ahead give the same sums: the same bits.
        let analytic = index >= 3;
        let lit = plain.clone().lit_by(&[Some(daylight), None, Some(uv)]);
        for (slot, light) in [(0, daylight), (1, daylight), (2, uv)] {
            for (theta_i, theta_o, phi) in [(10.0f64, 20.0f64, 30.0f64), (45.0, 45.0, 180.0), (70.0, 5.0, 90.0)] {
                let wi = [theta_i.to_radians().sin(), 0.0, theta_i.to_radians().cos()];
                let (t, p) = (theta_o.to_radians(), phi.to_radians());
                let wo = [t.sin() * p.cos(), t.sin() * p.sin(), t.cos()];
                let (mut expected, mut got) = ([0.0; EMISSION_BANDS], [0.0; EMISSION_BANDS]);
                plain.reflect([0.0; 3], wi, wo, &light, 0.7, &mut expected);
                lit.reflect_from(
                    &representation::Incoming { slot, wi, light: &light, weight: 0.7 },
                    [0.0; 3],
                    wo,
                    &mut got,
                );
                let scale = expected.iter().fold(0.0f64, |m, v| m.max(v.abs()));
                assert!(scale > 0.0, "{reduction:?}: nothing reflected at {theta_i}/{theta_o}/{phi}");
                for o in 0..EMISSION_BANDS {
                    let tolerance = if slot == 1 || analytic { 0.0 } else { 1e-6 * scale };
                    assert!(
                        (got[o] - expected[o]).abs() <= tolerance,
                        "{reduction:?} slot {slot} band {o}: {} against {}",
                        got[o],
                        expected[o]
                    );
                }
            }
        }
    }
}

#[test]
fn the_brightest_pixels_noise_is_their_own_not_the_median_of_all() {
    // 100 object pixels: 98 dim ones with 1 % relative error, 2 bright ones with 20 %.
    let (mut radiance, mut variance) = (vec![], vec![]);
    for p in 0..100 {
        let (value, relative) = if p < 2 { (100.0, 0.2) } else { (1.0, 0.01) };
        radiance.push([value; EMISSION_BANDS]);
        variance.push([(value * relative) * (value * relative); EMISSION_BANDS]);
    }
    let image = integrator::Image { width: 100, height: 1, radiance, variance, surface: vec![0; 100] };
    let mask = vec![true; 100];
    assert!((relative_noise(&image, &mask) - 0.01).abs() < 1e-6);
    let brightest = relative_noise_of(&image, &mask, 0.02);
    // Luminance is f32: 10⁻⁶ of rounding.
    assert!((brightest - 0.2).abs() < 1e-6, "{brightest}");
    // An empty object has no noise figure, not a panic.
    assert!(relative_noise_of(&image, &[false; 100], 0.02).is_nan());
}

/// The estimator's own variance, from its formula alone: a grey diffuse sphere of albedo ρ under
/// a uniform sky sees, per sample, a sky sample uniform over the sphere of directions (cosθ
/// uniform on [−1, 1], nothing below the horizon) and a cosine-lobe sample (cosθ = √u), each
/// weighted by the power heuristic against the other's density (1/4π and cosθ/π). The
/// per-sample relative variance the renderer reports must be that, and well below the balance
/// heuristic's (0.120 against 0.064).
#[test]
fn power_heuristic_sets_the_noise_of_a_diffuse_sphere_under_a_uniform_sky() {
    let rho = 0.5;
    let sky = |c: f64| rho * 4.0 * c / (1.0 + 16.0 * c * c);
    let lobe = |c: f64| rho * 16.0 * c * c / (1.0 + 16.0 * c * c);
    let nodes = gauss_legendre(64);
    let moment = |k: i32| -> (f64, f64) {
        let sky_moment: f64 = nodes.iter().map(|&(c, w)| 0.5 * w * sky(c).powi(k)).sum();
        let lobe_moment: f64 = nodes.iter().map(|&(c, w)| w * 2.0 * c * lobe(c).powi(k)).sum();
        (sky_moment, lobe_moment)
    };
    let ((sky_mean, lobe_mean), (sky_square, lobe_square)) = (moment(1), moment(2));
    assert!((sky_mean + lobe_mean - rho).abs() < 1e-12, "the estimator is unbiased: {}", sky_mean + lobe_mean);
    let expected = (sky_square - sky_mean * sky_mean + lobe_square - lobe_mean * lobe_mean) / (rho * rho);

    let mut p = params(vec![sphere([0.0, 0.0, 0.0], "grey:0.5")], vec![uniform_sky("equal_energy", 1.0)]);
    (p.width, p.height, p.samples) = (48, 48, 64);
    p.camera.position = [0.0, 0.0, 3.6];
    p.camera.fov_deg = 36.0;
    let job = Job::new(&p, &Inputs::default()).unwrap();
    let rep = job.representation(0, Reduction::Bispectral).unwrap();
    let settings = Settings { width: p.width, height: p.height, samples: p.samples, seed: 11 };
    // Pixels well inside the sphere's outline, where the radiance is ρ·L at every point.
    let limb = (1.0f64 / 3.6).asin();
    let (mut sum, mut count) = (0.0, 0);
    for y in 0..p.height {
        for x in 0..p.width {
            let d = job.scene.camera.direction(x as f64 + 0.5, y as f64 + 0.5);
            if (-d[2]).acos() > 0.8 * limb {
                continue;
            }
            let (mean, variance, _) = integrator::pixel(&job.scene, &[&rep], &settings, x, y);
            for o in 0..EMISSION_BANDS {
                sum += variance[o] * p.samples as f64 / (mean[o] * mean[o]);
                count += 1;
            }
        }
    }
    let measured = sum / count as f64;
    // About 560 pixels of 64 samples, the 17 bands sharing their samples: the mean of the
    // per-pixel variance estimates is within about 1 % (measured 0.6 % low; 3 % allowed).
    assert!(count > 17 * 400, "{count} band pixels");
    assert!(
        (measured / expected - 1.0).abs() < 0.03,
        "per-sample relative variance {measured}, the formula's {expected}"
    );
}
