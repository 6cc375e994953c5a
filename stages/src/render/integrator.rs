//! Bispectral direct lighting (paper Eq. 1 with one bounce): at each camera hit,
//! L_o(λ_o) = Σ_i ∫ R[o][i](ω_i, ω_o) E_i(ω_i) cosθ_i dω_i, estimated per camera sample with one
//! light sample per light and one material-lobe sample, combined by the power heuristic
//! (point lights by light sampling alone). Light carried at λ_i leaves at λ_o through R, so the
//! estimate is a 17-band vector from an 18-band light spectrum.
//!
//! Each pixel has its own random stream (`random`: SplitMix64 started from the seed and the
//! pixel index), so the image does not depend on the thread count. Interreflection between surfaces is not
//! traced: a convex object lit by its lights needs none (the white furnace holds exactly); the
//! ground does not light the spheres.
//!
//! A sample is traced first — the camera ray, the light and lobe samples, the shadow rays, the
//! power-heuristic weights — into a list of contributions, and shaded after. What is traced
//! depends on the materials only through each surface's sampling lobe, so one trace serves every
//! assignment of materials that shares the lobes: `render_fused` shades one traced pixel with
//! several assignments (the paper's comparison renders the same scene with up to a dozen
//! representations), each image identical to what a render of that assignment alone gives.

use super::colour::EMISSION_BANDS;
use super::light_spectra::LightBands;
use super::random::PixelStream;
use super::representation::{AngularWeights, Lobe, Radiance, Representation};
use super::scene::{Hit, Scene};
use super::trace::{self, Contribution, Sample};
use super::vector::{self, Lanes, Vec3, LANES};
use rayon::prelude::*;
use std::time::Instant;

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

/// Where the time of a fused render went, in CPU seconds summed over the worker threads.
#[derive(Debug, Clone, Default)]
pub struct FusedTiming {
    /// Tracing, shared by every assignment.
    pub tracing: f64,
    /// Shading, per assignment.
    pub shading: Vec<f64>,
}

/// Renders the scene once per assignment (`assignments[a][k]` shades surface k in image a) from
/// one trace. Every assignment must give each surface the same sampling lobe: the panic says so
/// (callers group assignments by their lobes). `row_done` is called once per row; returning
/// false stops the render (cancellation), giving None.
pub fn render_fused(
    scene: &Scene,
    assignments: &[&[&Representation]],
    settings: &Settings,
    row_done: &(dyn Fn() -> bool + Sync),
) -> Option<(Vec<Image>, FusedTiming)> {
    let lobes = shared_lobes(assignments);
    let classes = AngularClasses::of(assignments);
    let pixels = settings.width * settings.height;
    let blank = || Image {
        width: settings.width,
        height: settings.height,
        radiance: vec![[0.0; EMISSION_BANDS]; pixels],
        variance: vec![[0.0; EMISSION_BANDS]; pixels],
        surface: vec![-1; pixels],
    };
    let mut images: Vec<Image> = assignments.iter().map(|_| blank()).collect();
    // Each row is written in place by the thread that renders it: no row buffers to copy.
    let mut rows: Vec<RowOut> = (0..settings.height).map(|_| RowOut::default()).collect();
    let width = settings.width.max(1);
    for image in &mut images {
        let parts = image.radiance.chunks_mut(width).zip(image.variance.chunks_mut(width));
        for ((row, (radiance, variance)), surface) in rows.iter_mut().zip(parts).zip(image.surface.chunks_mut(width)) {
            row.estimates.push((radiance, variance));
            row.surface.push(surface);
        }
    }
    let timings: Vec<Option<RowTiming>> = rows
        .into_par_iter()
        .enumerate()
        .map(|(y, mut out)| {
            let timing = render_row(scene, assignments, &lobes, &classes, settings, y, &mut out);
            row_done().then_some(timing)
        })
        .collect();
    let mut timing = FusedTiming { tracing: 0.0, shading: vec![0.0; assignments.len()] };
    for row in timings {
        let row = row?;
        timing.tracing += row.tracing;
        for (total, seconds) in timing.shading.iter_mut().zip(row.shading) {
            *total += seconds;
        }
    }
    Some((images, timing))
}

/// Each surface's sampling lobe, which every assignment must share.
fn shared_lobes(assignments: &[&[&Representation]]) -> Vec<Lobe> {
    let first: Vec<Lobe> = assignments.first().map(|a| a.iter().map(|m| m.lobe).collect()).unwrap_or_default();
    for assignment in assignments {
        let lobes: Vec<Lobe> = assignment.iter().map(|m| m.lobe).collect();
        assert_eq!(lobes, first, "render_fused: every assignment must sample each surface with the same lobe");
    }
    first
}

/// Per surface, the assignments' representations grouped by `Representation::same_angular`:
/// each group's angular weights are looked up once per contribution.
struct AngularClasses {
    /// [surface]: one assignment per group, whose representation looks the weights up.
    representatives: Vec<Vec<usize>>,
    /// [assignment][surface]: the group of that assignment's representation.
    class_of: Vec<Vec<usize>>,
    /// Weights stored per contribution: the most groups any surface has.
    stride: usize,
    /// [surface]: the same representation in every assignment (the ground, usually): its
    /// samples are shaded once for all.
    invariant: Vec<bool>,
}

impl AngularClasses {
    fn of(assignments: &[&[&Representation]]) -> AngularClasses {
        let surfaces = assignments.first().map_or(0, |a| a.len());
        let mut representatives: Vec<Vec<usize>> = vec![vec![]; surfaces];
        let mut class_of = vec![vec![0; surfaces]; assignments.len()];
        for (a, materials) in assignments.iter().enumerate() {
            for (k, material) in materials.iter().enumerate() {
                let group = representatives[k].iter().position(|&r| assignments[r][k].same_angular(material));
                class_of[a][k] = group.unwrap_or_else(|| {
                    representatives[k].push(a);
                    representatives[k].len() - 1
                });
            }
        }
        let stride = representatives.iter().map(Vec::len).max().unwrap_or(0);
        let invariant =
            (0..surfaces).map(|k| assignments.iter().all(|a| std::ptr::eq(a[k], assignments[0][k]))).collect();
        AngularClasses { representatives, class_of, stride, invariant }
    }
}

/// One row of every assignment's image, borrowed from the images: per assignment, each pixel's
/// (mean, variance of the mean); and the surface each pixel centre sees (the same in every image).
#[derive(Default)]
struct RowOut<'i> {
    estimates: Vec<(&'i mut [Radiance], &'i mut [Radiance])>,
    surface: Vec<&'i mut [i32]>,
}

struct RowTiming {
    tracing: f64,
    shading: Vec<f64>,
}

fn render_row(
    scene: &Scene,
    assignments: &[&[&Representation]],
    lobes: &[Lobe],
    classes: &AngularClasses,
    settings: &Settings,
    y: usize,
    out: &mut RowOut,
) -> RowTiming {
    let mut timing = RowTiming { tracing: 0.0, shading: vec![0.0; assignments.len()] };
    let mut traced = TracedPixel::default();
    for x in 0..settings.width {
        let start = Instant::now();
        traced.trace(scene, lobes, settings, x, y);
        traced.look_up(assignments, classes);
        timing.tracing += start.elapsed().as_secs_f64();
        for (a, materials) in assignments.iter().enumerate() {
            let start = Instant::now();
            let (mean, variance) = traced.estimate(Assignment { materials, classes, a, samples: settings.samples });
            out.estimates[a].0[x] = mean;
            out.estimates[a].1[x] = variance;
            timing.shading[a] += start.elapsed().as_secs_f64();
        }
        for surface in &mut out.surface {
            surface[x] = traced.surface;
        }
    }
    timing
}

/// Set by a test to shade with the portable code on a machine with AVX2 (renders made meanwhile
/// must come out the same either way, which is what that test checks).
#[cfg(test)]
pub(crate) static PORTABLE_ONLY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

fn portable_only() -> bool {
    #[cfg(test)]
    return PORTABLE_ONLY.load(std::sync::atomic::Ordering::Relaxed);
    #[cfg(not(test))]
    false
}

/// Mean, variance of the mean, and the centre's surface for one pixel.
pub fn pixel(
    scene: &Scene,
    materials: &[&Representation],
    settings: &Settings,
    x: usize,
    y: usize,
) -> (Radiance, Radiance, i32) {
    let lobes: Vec<Lobe> = materials.iter().map(|m| m.lobe).collect();
    let classes = AngularClasses::of(&[materials]);
    let mut traced = TracedPixel::default();
    traced.trace(scene, &lobes, settings, x, y);
    traced.look_up(&[materials], &classes);
    let (mean, variance) =
        traced.estimate(Assignment { materials, classes: &classes, a: 0, samples: settings.samples });
    (mean, variance, traced.surface)
}

/// Every camera sample of one pixel, traced and not yet shaded.
#[derive(Default)]
struct TracedPixel<'s> {
    samples: Vec<Sample<'s>>,
    contributions: Vec<Contribution<'s>>,
    /// Scratch of the tracer: its uniform numbers and its lanes' arrivals.
    uniforms: Vec<Lanes>,
    arrivals: Vec<trace::Arrival<'s>>,
    /// [contribution × stride + group]: the angular weights of each group of the surface.
    weights: Vec<AngularWeights>,
    /// [sample]: the radiance of samples on an invariant surface, shaded once.
    shaded: Vec<Radiance>,
    surface: i32,
}

impl<'s> TracedPixel<'s> {
    /// Traces the pixel's camera samples, four at a time (see `trace`), on AVX2 where the CPU
    /// has it (the same code and the same bits, as `estimate`).
    fn trace(&mut self, scene: &'s Scene, lobes: &[Lobe], settings: &Settings, x: usize, y: usize) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && !portable_only() {
            // SAFETY: this CPU has AVX2 (checked just above).
            return unsafe { self.trace_avx2(scene, lobes, settings, x, y) };
        }
        self.trace_portable(scene, lobes, settings, x, y)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn trace_avx2(&mut self, scene: &'s Scene, lobes: &[Lobe], settings: &Settings, x: usize, y: usize) {
        self.trace_portable(scene, lobes, settings, x, y)
    }

    #[inline(always)]
    fn trace_portable(&mut self, scene: &'s Scene, lobes: &[Lobe], settings: &Settings, x: usize, y: usize) {
        self.samples.clear();
        self.contributions.clear();
        let mut stream = PixelStream::new(settings.seed, (y * settings.width + x) as u64);
        let rows = 2 + trace::draws_per_ray(scene);
        for first in (0..settings.samples).step_by(LANES) {
            stream.fill(rows, &mut self.uniforms);
            let (jitter, u) = self.uniforms.split_at(2);
            let d = vector::vectors(|l| scene.camera.direction(x as f64 + jitter[0][l], y as f64 + jitter[1][l]));
            let active = (settings.samples - first).min(LANES);
            let origin = scene.camera.position;
            trace::trace(
                scene,
                lobes,
                origin,
                &d,
                active,
                u,
                &mut self.arrivals,
                &mut self.samples,
                &mut self.contributions,
            );
        }
        let centre = scene.camera.direction(x as f64 + 0.5, y as f64 + 0.5);
        self.surface = match scene.intersect(scene.camera.position, centre) {
            Some(Hit::Surface { index, .. }) => index as i32,
            _ => -1,
        };
    }

    /// The angular weights of every contribution, once per group of representations.
    fn look_up(&mut self, assignments: &[&[&Representation]], classes: &AngularClasses) {
        self.weights.clear();
        // Written in place: a 17-band radiance pushed by value is a call to `memcpy`.
        self.shaded.clear();
        self.shaded.resize(self.samples.len(), [0.0; EMISSION_BANDS]);
        // Weights are indexed by contribution; where every surface is shaded here, none are read.
        let fill_weights = !classes.invariant.iter().all(|&invariant| invariant);
        for (sample, shaded) in self.samples.iter().zip(&mut self.shaded) {
            let Sample::Surface { index, n, wo, range } = sample else {
                continue;
            };
            if classes.invariant[*index] {
                let material = assignments[0][*index];
                for c in &self.contributions[range.clone()] {
                    material.reflect_from(c, *n, *wo, shaded);
                }
                // Its weights are not looked up again.
                if fill_weights {
                    self.weights.extend((0..range.len() * classes.stride).map(|_| AngularWeights::Below));
                }
                continue;
            }
            let groups = &classes.representatives[*index];
            for c in &self.contributions[range.clone()] {
                for j in 0..classes.stride {
                    self.weights.push(match groups.get(j) {
                        Some(&a) => assignments[a][*index].angular_weights(*n, c.wi, *wo),
                        None => AngularWeights::Below,
                    });
                }
            }
        }
    }

    /// The pixel's mean and the variance of that mean under an assignment. Shading is where a
    /// render with many representations spends its time: it runs compiled for AVX2 where the
    /// CPU has it (the same code and the same bits, see `estimate_portable`; AVX-512 measured
    /// no faster).
    fn estimate(&self, assignment: Assignment) -> (Radiance, Radiance) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && !portable_only() {
            // SAFETY: this CPU has AVX2 (checked just above).
            return unsafe { self.estimate_avx2(assignment) };
        }
        self.estimate_portable(assignment)
    }

    /// `estimate_portable` for AVX2's four f64 lanes. No FMA: a fused multiply–add rounds once,
    /// which would change the images' last bits between machines.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn estimate_avx2(&self, assignment: Assignment) -> (Radiance, Radiance) {
        self.estimate_portable(assignment)
    }

    /// Every loop here runs across the 17 emission bands, each band's sums in sample order, so
    /// wider lanes change the speed only.
    #[inline(always)]
    fn estimate_portable(&self, assignment: Assignment) -> (Radiance, Radiance) {
        let Assignment { materials, classes, a, samples } = assignment;
        let mut sum = [0.0; EMISSION_BANDS];
        let mut squares = [0.0; EMISSION_BANDS];
        let lookups = Lookups {
            contributions: &self.contributions,
            weights: &self.weights,
            class_of: &classes.class_of[a],
            stride: classes.stride,
        };
        let shaded_here =
            |sample: &Sample| matches!(sample, Sample::Surface { index, .. } if classes.invariant[*index]);
        for (s, (sample, shaded)) in self.samples.iter().zip(&self.shaded).enumerate() {
            if let Some(next) = self.samples.get(s + 1).filter(|next| !shaded_here(next)) {
                prefetch(next, &lookups, materials);
            }
            let fresh;
            let l = if shaded_here(sample) {
                shaded
            } else {
                fresh = shade(sample, &lookups, materials);
                &fresh
            };
            for o in 0..EMISSION_BANDS {
                sum[o] += l[o];
                squares[o] += l[o] * l[o];
            }
        }
        let n = samples as f64;
        let mean: Radiance = std::array::from_fn(|o| sum[o] / n);
        let variance: Radiance = std::array::from_fn(|o| {
            if n > 1.0 {
                ((squares[o] / n - mean[o] * mean[o]) / (n - 1.0)).max(0.0)
            } else {
                0.0
            }
        });
        (mean, variance)
    }
}

/// Assignment `a` of `classes`, whose materials are `materials`, as a pixel of `samples`
/// camera samples is shaded with it.
#[derive(Clone, Copy)]
struct Assignment<'a, 'r> {
    materials: &'a [&'r Representation],
    classes: &'a AngularClasses,
    a: usize,
    samples: usize,
}

/// What the camera sees of a light spectrum (its emission bands).
fn seen(bands: &LightBands) -> Radiance {
    std::array::from_fn(|o| bands[o + 1])
}

/// A traced pixel's contributions and their looked-up weights, as one assignment reads them.
struct Lookups<'a, 's> {
    contributions: &'a [Contribution<'s>],
    weights: &'a [AngularWeights],
    class_of: &'a [usize],
    stride: usize,
}

/// Fetches ahead what `shade` will read for `sample`.
#[inline(always)]
fn prefetch(sample: &Sample, lookups: &Lookups, materials: &[&Representation]) {
    if let Sample::Surface { index, range, .. } = sample {
        let material = materials[*index];
        let group = lookups.class_of[*index];
        for c in range.clone() {
            material.prefetch_weighted(&lookups.weights[c * lookups.stride + group], &lookups.contributions[c]);
        }
    }
}

/// One traced sample's radiance under an assignment of materials.
#[inline(always)]
fn shade(sample: &Sample, lookups: &Lookups, materials: &[&Representation]) -> Radiance {
    match sample {
        Sample::Seen(bands) => bands.map_or([0.0; EMISSION_BANDS], seen),
        Sample::Surface { index, n, wo, range } => {
            let material = materials[*index];
            let group = lookups.class_of[*index];
            let mut out = [0.0; EMISSION_BANDS];
            for c in range.clone() {
                let weights = &lookups.weights[c * lookups.stride + group];
                material.reflect_weighted(weights, &lookups.contributions[c], *n, *wo, &mut out);
            }
            out
        }
    }
}

/// One sample of the radiance arriving at `origin` from direction `d`.
pub fn radiance_along(scene: &Scene, materials: &[&Representation], origin: Vec3, d: Vec3, seed: u64) -> Radiance {
    let lobes: Vec<Lobe> = materials.iter().map(|m| m.lobe).collect();
    let (mut uniforms, mut arrivals, mut samples, mut contributions) = (vec![], vec![], vec![], vec![]);
    PixelStream::new(seed, 0).fill(trace::draws_per_ray(scene), &mut uniforms);
    trace::trace(
        scene,
        &lobes,
        origin,
        &vector::splat(d),
        1,
        &uniforms,
        &mut arrivals,
        &mut samples,
        &mut contributions,
    );
    let sample = samples.pop().expect("one traced sample");
    let Sample::Surface { index, n, wo, range } = &sample else {
        let lookups = Lookups { contributions: &[], weights: &[], class_of: &[], stride: 0 };
        return shade(&sample, &lookups, materials);
    };
    let weights: Vec<AngularWeights> =
        contributions[range.clone()].iter().map(|c| materials[*index].angular_weights(*n, c.wi, *wo)).collect();
    let class_of = vec![0; materials.len()];
    let lookups = Lookups { contributions: &contributions, weights: &weights, class_of: &class_of, stride: 1 };
    shade(&sample, &lookups, materials)
}
