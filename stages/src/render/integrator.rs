//! Bispectral direct lighting (paper Eq. 1 with one bounce): at each camera hit,
//! L_o(λ_o) = Σ_i ∫ R[o][i](ω_i, ω_o) E_i(ω_i) cosθ_i dω_i, estimated per camera sample with one
//! light sample per light and one material-lobe sample, combined by the balance heuristic
//! (point lights by light sampling alone). Light carried at λ_i leaves at λ_o through R, so the
//! estimate is a 17-band vector from an 18-band light spectrum.
//!
//! Each pixel has its own random stream (ChaCha8 seeded from the seed and the pixel index), so
//! the image does not depend on the thread count. Interreflection between surfaces is not
//! traced: a convex object lit by its lights needs none (the white furnace holds exactly); the
//! ground does not light the spheres.

use super::colour::EMISSION_BANDS;
use super::light_spectra::LightBands;
use super::representation::{Radiance, Representation};
use super::sampling;
use super::scene::{Hit, Light, Scene};
use super::vector::{self, Frame, Vec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// A rendered image: mean band radiance per pixel, the variance of that mean (the square of the
/// standard error), and what the pixel centre sees.
#[derive(Debug, Clone)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub radiance: Vec<Radiance>,
    pub variance: Vec<Radiance>,
    /// Surface index hit by the pixel-centre ray (spheres, then ground), or -1.
    pub surface: Vec<i32>,
}

pub struct Settings {
    pub width: usize,
    pub height: usize,
    pub samples: usize,
    pub seed: u64,
}

/// Renders every pixel. `materials[k]` shades surface k. `row_done` is called once per row;
/// returning false stops the render (cancellation), giving None.
pub fn render(
    scene: &Scene,
    materials: &[&Representation],
    settings: &Settings,
    row_done: &(dyn Fn() -> bool + Sync),
) -> Option<Image> {
    let rows: Vec<Option<Vec<(Radiance, Radiance, i32)>>> = (0..settings.height)
        .into_par_iter()
        .map(|y| {
            let row = (0..settings.width).map(|x| pixel(scene, materials, settings, x, y)).collect();
            row_done().then_some(row)
        })
        .collect();
    let mut image = Image {
        width: settings.width,
        height: settings.height,
        radiance: Vec::with_capacity(settings.width * settings.height),
        variance: Vec::with_capacity(settings.width * settings.height),
        surface: Vec::with_capacity(settings.width * settings.height),
    };
    for row in rows {
        for (mean, variance, surface) in row? {
            image.radiance.push(mean);
            image.variance.push(variance);
            image.surface.push(surface);
        }
    }
    Some(image)
}

fn pixel_stream(seed: u64, index: u64) -> ChaCha8Rng {
    // SplitMix64 of (seed, pixel) → an independent ChaCha stream per pixel.
    let mut z = seed ^ index.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    ChaCha8Rng::seed_from_u64(z ^ (z >> 31))
}

/// Mean, variance of the mean, and the centre's surface for one pixel.
pub fn pixel(
    scene: &Scene,
    materials: &[&Representation],
    settings: &Settings,
    x: usize,
    y: usize,
) -> (Radiance, Radiance, i32) {
    let mut rng = pixel_stream(settings.seed, (y * settings.width + x) as u64);
    let mut sum = [0.0; EMISSION_BANDS];
    let mut squares = [0.0; EMISSION_BANDS];
    for _ in 0..settings.samples {
        let d = scene.camera.direction(x as f64 + rng.random::<f64>(), y as f64 + rng.random::<f64>());
        let l = radiance_along(scene, materials, scene.camera.position, d, &mut rng);
        for o in 0..EMISSION_BANDS {
            sum[o] += l[o];
            squares[o] += l[o] * l[o];
        }
    }
    let n = settings.samples as f64;
    let mean: Radiance = std::array::from_fn(|o| sum[o] / n);
    let variance: Radiance =
        std::array::from_fn(
            |o| if n > 1.0 { ((squares[o] / n - mean[o] * mean[o]) / (n - 1.0)).max(0.0) } else { 0.0 },
        );
    let centre = scene.camera.direction(x as f64 + 0.5, y as f64 + 0.5);
    let surface = match scene.intersect(scene.camera.position, centre) {
        Some(Hit::Surface { index, .. }) => index as i32,
        _ => -1,
    };
    (mean, variance, surface)
}

/// What the camera sees of a light spectrum (its emission bands).
fn seen(bands: &LightBands) -> Radiance {
    std::array::from_fn(|o| bands[o + 1])
}

/// One sample of the radiance arriving at `origin` from direction `d`.
pub fn radiance_along(
    scene: &Scene,
    materials: &[&Representation],
    origin: Vec3,
    d: Vec3,
    rng: &mut ChaCha8Rng,
) -> Radiance {
    match scene.intersect(origin, d) {
        None => scene.environment.as_ref().map_or([0.0; EMISSION_BANDS], |env| seen(env.radiance(d))),
        Some(Hit::Emitter { index, .. }) => match &scene.lights[index] {
            Light::Area { radiance, .. } => seen(radiance),
            Light::Point { .. } => unreachable!("point lights are not hit"),
        },
        Some(Hit::Surface { index, t }) => {
            let (p, n) = scene.surface_point(index, origin, d, t);
            shade(scene, materials[index], p, n, vector::scale(d, -1.0), rng)
        }
    }
}

/// Direct lighting at a surface point seen from direction `to_viewer`.
fn shade(
    scene: &Scene,
    material: &Representation,
    p: Vec3,
    n: Vec3,
    to_viewer: Vec3,
    rng: &mut ChaCha8Rng,
) -> Radiance {
    let mut out = [0.0; EMISSION_BANDS];
    let frame = Frame::around(n);
    let wo = frame.to_local(to_viewer);
    if wo[2] <= 0.0 {
        return out;
    }
    let origin = vector::add(p, vector::scale(n, 1e-7 * (1.0 + vector::length(p))));
    let lobe = material.lobe;
    let environment_slot = scene.lights.len();
    for (slot, light) in scene.lights.iter().enumerate() {
        match light {
            Light::Point { position, intensity } => {
                let to = vector::sub(*position, origin);
                let distance = vector::length(to);
                let w = vector::scale(to, 1.0 / distance);
                let wi = frame.to_local(w);
                if wi[2] > 0.0 && scene.unoccluded(origin, w, distance) {
                    material.reflect_from(slot, n, wi, wo, intensity, wi[2] / (distance * distance), &mut out);
                }
            }
            Light::Area { quad, radiance } => {
                let y = quad.point(rng.random(), rng.random());
                let to = vector::sub(y, origin);
                let distance = vector::length(to);
                let w = vector::scale(to, 1.0 / distance);
                let cos_light = -vector::dot(w, quad.normal);
                let wi = frame.to_local(w);
                if cos_light > 0.0 && wi[2] > 0.0 && scene.unoccluded(origin, w, distance) {
                    let light_pdf = distance * distance / (quad.area * cos_light);
                    let weight = light_pdf / (light_pdf + sampling::pdf(lobe, wo, wi));
                    material.reflect_from(slot, n, wi, wo, radiance, weight * wi[2] / light_pdf, &mut out);
                }
            }
        }
    }
    if let Some(env) = &scene.environment {
        if let Some((w, env_pdf)) = env.sample([rng.random(), rng.random(), rng.random()]) {
            let wi = frame.to_local(w);
            if wi[2] > 0.0 && scene.intersect(origin, w).is_none() {
                let weight = env_pdf / (env_pdf + sampling::pdf(lobe, wo, wi));
                material.reflect_from(environment_slot, n, wi, wo, env.radiance(w), weight * wi[2] / env_pdf, &mut out);
            }
        }
    }
    // The material-lobe sample: it may hit an area light or the environment.
    if let Some((wi, lobe_pdf)) = sampling::sample(lobe, wo, [rng.random(), rng.random(), rng.random()]) {
        let w = frame.to_world(wi);
        match scene.intersect(origin, w) {
            Some(Hit::Emitter { index, t }) => {
                if let Light::Area { quad, radiance } = &scene.lights[index] {
                    let cos_light = -vector::dot(w, quad.normal);
                    let light_pdf = t * t / (quad.area * cos_light);
                    let weight = lobe_pdf / (lobe_pdf + light_pdf);
                    material.reflect_from(index, n, wi, wo, radiance, weight * wi[2] / lobe_pdf, &mut out);
                }
            }
            None => {
                if let Some(env) = &scene.environment {
                    let weight = lobe_pdf / (lobe_pdf + env.pdf(w));
                    material.reflect_from(
                        environment_slot,
                        n,
                        wi,
                        wo,
                        env.radiance(w),
                        weight * wi[2] / lobe_pdf,
                        &mut out,
                    );
                }
            }
            Some(Hit::Surface { .. }) => {}
        }
    }
    out
}
