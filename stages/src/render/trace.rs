//! Tracing: what each camera sample reaches — a light seen directly, or a surface point and the
//! light arriving there by each strategy of direct lighting (one sample per light, one of the
//! environment, one of the material lobe; each with its shadow ray and power-heuristic weight).
//!
//! Four samples are traced at once. Every step is a loop over `vector::LANES` lanes of the
//! scalar code, written with selects rather than branches, which the compiler turns into vector
//! instructions (AVX2's four f64 lanes where the CPU has them — `integrator` chooses — with no
//! FMA, so the bits are the same on every machine). What the lanes reached is then written out
//! sample by sample, in the form `integrator` shades.

use super::environment::Environment;
use super::light_spectra::LightBands;
use super::representation::{Incoming, Lobe};
use super::sampling;
use super::scene::{Hit, Light, Quad, Scene};
use super::vector::{self, lane, lanes, set_lane, splat, vectors, Frame, Lanes, Vec3, Vectors, LANES};

/// One light's share at a surface point, as `Representation::reflect_from` takes it.
pub type Contribution<'s> = Incoming<'s>;

/// What one camera sample reached.
pub enum Sample<'s> {
    /// A light seen directly (the environment or an area light), or nothing: `None`.
    Seen(Option<&'s LightBands>),
    /// Surface `index` with normal `n`, lit by `contributions[range]` of its pixel.
    Surface { index: usize, n: Vec3, wo: Vec3, range: std::ops::Range<usize> },
}

/// The uniform numbers one traced ray takes (after the camera's jitter), whether or not it needs
/// them, so that every sample takes the same share of its pixel's stream: two per area light,
/// three for the environment, three for the lobe.
pub fn draws_per_ray(scene: &Scene) -> usize {
    let area_lights = scene.lights.iter().filter(|light| matches!(light, Light::Area { .. })).count();
    2 * area_lights + if scene.environment.is_some() { 3 } else { 0 } + 3
}

/// The light arriving by one strategy in every lane. Where `ok` is false nothing arrives (the
/// sample fell below the surface, was shadowed, or the lane hit no surface).
pub struct Arrival<'s> {
    ok: [bool; LANES],
    slot: [usize; LANES],
    wi: Vectors,
    light: [&'s LightBands; LANES],
    weight: Lanes,
}

/// Stands in for the light of a lane where nothing arrives.
static DARK: LightBands = [0.0; super::colour::EXCITATION_BANDS];

/// The share of a sample drawn from the density `own` when `other`'s strategy could have drawn
/// it too: Veach's power heuristic (β = 2), as PBRT's and Mitsuba's direct lighting weigh it.
/// Against the balance heuristic it gives more weight to the strategy that matches the integrand
/// better: on a diffuse sphere under a uniform sky, a sample's relative standard deviation falls
/// from 0.347 to 0.253 (the test `power_heuristic_sets_the_noise_of_a_diffuse_sphere_under_a_uniform_sky`).
/// Written as a ratio of the densities so that neither squares overflow nor zeros divide.
#[inline(always)]
fn power_heuristic(own: f64, other: f64) -> f64 {
    let ratio = other / own;
    if own <= 0.0 {
        0.0
    } else {
        1.0 / (1.0 + ratio * ratio)
    }
}

/// Traces rays from `origin` along `d` (the first `active` lanes are samples; the others are
/// traced and dropped), each taking its row of `u` (`draws_per_ray` rows), and appends each
/// sample and its contributions. `arrivals` is scratch space.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
pub fn trace<'s>(
    scene: &'s Scene,
    lobes: &[Lobe],
    origin: Vec3,
    d: &Vectors,
    active: usize,
    u: &[Lanes],
    arrivals: &mut Vec<Arrival<'s>>,
    samples: &mut Vec<Sample<'s>>,
    contributions: &mut Vec<Contribution<'s>>,
) {
    let hits = scene.intersect_lanes(&splat(origin), d);
    let at = SurfacePoints::of(scene, lobes, origin, d, &hits);
    arrivals.clear();
    let mut rest = u;
    let mut take = |n: usize| {
        let (rows, tail) = rest.split_at(n);
        rest = tail;
        rows
    };
    for (slot, light) in scene.lights.iter().enumerate() {
        arrivals.push(match light {
            Light::Point { position, intensity } => point_arrival(scene, &at, slot, *position, intensity),
            Light::Area { quad, radiance } => area_arrival(scene, &at, slot, quad, radiance, take(2)),
        });
    }
    if let Some(environment) = &scene.environment {
        arrivals.push(environment_arrival(scene, environment, &at, take(3)));
    }
    arrivals.push(lobe_arrival(scene, &at, take(3)));
    for l in 0..active.min(LANES) {
        samples.push(match hits[l] {
            None => Sample::Seen(scene.environment.as_ref().map(|env| env.radiance(lane(d, l)))),
            Some(Hit::Emitter { index, .. }) => match &scene.lights[index] {
                Light::Area { radiance, .. } => Sample::Seen(Some(radiance)),
                Light::Point { .. } => unreachable!("point lights are not hit"),
            },
            Some(Hit::Surface { index, .. }) => {
                let start = contributions.len();
                for arrival in arrivals.iter().filter(|a| a.ok[l] && at.lit[l]) {
                    contributions.push(Incoming {
                        slot: arrival.slot[l],
                        wi: lane(&arrival.wi, l),
                        light: arrival.light[l],
                        weight: arrival.weight[l],
                    });
                }
                Sample::Surface { index, n: lane(&at.n, l), wo: lane(&at.wo, l), range: start..contributions.len() }
            }
        });
    }
}

/// Each lane's shading point: its normal and frame, ω_o, where its rays leave (just off the
/// surface), the material lobe there, and whether it is lit at all (a surface seen from above).
struct SurfacePoints {
    n: Vectors,
    tangent: Vectors,
    bitangent: Vectors,
    wo: Vectors,
    origins: Vectors,
    lobe: [Lobe; LANES],
    /// Whether any lane's lobe has a glossy part: if none has, the cosine lobe's own (cheaper,
    /// identical) sampling and density serve every lane.
    glossy: bool,
    lit: [bool; LANES],
}

impl SurfacePoints {
    #[inline(always)]
    fn of(scene: &Scene, lobes: &[Lobe], origin: Vec3, d: &Vectors, hits: &[Option<Hit>; LANES]) -> SurfacePoints {
        let mut t = [0.0; LANES];
        let mut centre = splat([0.0; 3]);
        let mut inverse_radius = [1.0; LANES];
        let mut on_ground = [false; LANES];
        let mut on_surface = [false; LANES];
        let mut lobe = [Lobe { glossy_fraction: 0.0, alpha: 1.0 }; LANES];
        for l in 0..LANES {
            if let Some(Hit::Surface { index, t: distance }) = hits[l] {
                (on_surface[l], t[l], lobe[l]) = (true, distance, lobes[index]);
                match scene.spheres.get(index) {
                    Some(sphere) => {
                        set_lane(&mut centre, l, sphere.centre);
                        inverse_radius[l] = 1.0 / sphere.radius;
                    }
                    None => on_ground[l] = true,
                }
            }
        }
        let ground_normal = scene.ground.as_ref().map_or([0.0, 1.0, 0.0], |g| g.normal);
        let p = vectors(|l| vector::add(origin, vector::scale(lane(d, l), t[l])));
        let n = vectors(|l| {
            let sphere_normal = vector::scale(vector::sub(lane(&p, l), lane(&centre, l)), inverse_radius[l]);
            if on_ground[l] {
                ground_normal
            } else {
                sphere_normal
            }
        });
        let (mut tangent, mut bitangent, mut wo) = (splat([0.0; 3]), splat([0.0; 3]), splat([0.0; 3]));
        for l in 0..LANES {
            let frame = Frame::around(lane(&n, l));
            set_lane(&mut tangent, l, frame.tangent);
            set_lane(&mut bitangent, l, frame.bitangent);
            set_lane(&mut wo, l, frame.to_local(vector::scale(lane(d, l), -1.0)));
        }
        let origins = vectors(|l| {
            let p = lane(&p, l);
            vector::add(p, vector::scale(lane(&n, l), 1e-7 * (1.0 + vector::length(p))))
        });
        let lit = vector::mask(|l| on_surface[l] && wo[2][l] > 0.0);
        let glossy = lobe.iter().any(|lobe| lobe.glossy_fraction > 0.0);
        SurfacePoints { n, tangent, bitangent, wo, origins, lobe, glossy, lit }
    }

    #[inline(always)]
    fn frame(&self, l: usize) -> Frame {
        Frame { tangent: lane(&self.tangent, l), bitangent: lane(&self.bitangent, l), normal: lane(&self.n, l) }
    }

    #[inline(always)]
    fn to_local(&self, w: &Vectors) -> Vectors {
        vectors(|l| self.frame(l).to_local(lane(w, l)))
    }

    /// The lobe's sampling density of each lane's ω_i.
    #[inline(always)]
    fn lobe_pdf(&self, wi: &Vectors) -> Lanes {
        if self.glossy {
            lanes(|l| sampling::pdf(self.lobe[l], lane(&self.wo, l), lane(wi, l)))
        } else {
            lanes(|l| sampling::cosine_pdf(lane(&self.wo, l), lane(wi, l)))
        }
    }

    /// Each lane's lobe sample for its uniform numbers.
    #[inline(always)]
    fn sample_lobe(&self, u: &[Lanes]) -> (Vectors, Lanes) {
        let (mut wi, mut density) = (splat([0.0; 3]), [0.0; LANES]);
        for l in 0..LANES {
            let (wo, u) = (lane(&self.wo, l), [u[0][l], u[1][l], u[2][l]]);
            let (direction, p) =
                if self.glossy { sampling::sample(self.lobe[l], wo, u) } else { sampling::sample_cosine(wo, u) };
            set_lane(&mut wi, l, direction);
            density[l] = p;
        }
        (wi, density)
    }
}

/// Unit directions and distances from each lane's surface point to `targets`.
#[inline(always)]
fn towards(at: &SurfacePoints, targets: &Vectors) -> (Vectors, Lanes) {
    let to = vectors(|l| vector::sub(lane(targets, l), lane(&at.origins, l)));
    let distance = lanes(|l| vector::length(lane(&to, l)));
    (vectors(|l| vector::scale(lane(&to, l), 1.0 / distance[l])), distance)
}

#[inline(always)]
fn point_arrival<'s>(
    scene: &Scene,
    at: &SurfacePoints,
    slot: usize,
    position: Vec3,
    intensity: &'s LightBands,
) -> Arrival<'s> {
    let (w, distance) = towards(at, &splat(position));
    let wi = at.to_local(&w);
    let open = scene.unoccluded_lanes(&at.origins, &w, &distance);
    Arrival {
        ok: vector::mask(|l| wi[2][l] > 0.0 && open[l]),
        slot: [slot; LANES],
        weight: lanes(|l| wi[2][l] / (distance[l] * distance[l])),
        wi,
        light: [intensity; LANES],
    }
}

#[inline(always)]
fn area_arrival<'s>(
    scene: &Scene,
    at: &SurfacePoints,
    slot: usize,
    quad: &Quad,
    radiance: &'s LightBands,
    u: &[Lanes],
) -> Arrival<'s> {
    let (w, distance) = towards(at, &vectors(|l| quad.point(u[0][l], u[1][l])));
    let wi = at.to_local(&w);
    let open = scene.unoccluded_lanes(&at.origins, &w, &distance);
    let cos_light = lanes(|l| -vector::dot(lane(&w, l), quad.normal));
    let lobe_pdf = at.lobe_pdf(&wi);
    let light_pdf = lanes(|l| distance[l] * distance[l] / (quad.area * cos_light[l]));
    Arrival {
        ok: vector::mask(|l| cos_light[l] > 0.0 && wi[2][l] > 0.0 && open[l]),
        slot: [slot; LANES],
        weight: lanes(|l| power_heuristic(light_pdf[l], lobe_pdf[l]) * wi[2][l] / light_pdf[l]),
        wi,
        light: [radiance; LANES],
    }
}

/// The environment's sample: uniform over the sphere for a constant map (on the lanes), by the
/// map's importance otherwise (lane by lane: a search in its table).
#[inline(always)]
fn environment_arrival<'s>(
    scene: &Scene,
    environment: &'s Environment,
    at: &SurfacePoints,
    u: &[Lanes],
) -> Arrival<'s> {
    let (w, env_pdf, light) = match environment.constant() {
        Some(bands) if environment.total_weight() > 0.0 => {
            let w = vectors(|l| sampling::uniform_sphere(u[0][l], u[1][l]));
            (w, [environment.pdf([0.0, 1.0, 0.0]); LANES], [bands; LANES])
        }
        _ => {
            let (mut w, mut pdf, mut light) = (splat([0.0, 1.0, 0.0]), [0.0; LANES], [&DARK; LANES]);
            for l in 0..LANES {
                if let Some((direction, density)) = environment.sample([u[0][l], u[1][l], u[2][l]]) {
                    (pdf[l], light[l]) = (density, environment.radiance(direction));
                    set_lane(&mut w, l, direction);
                }
            }
            (w, pdf, light)
        }
    };
    let wi = at.to_local(&w);
    let hits = scene.intersect_lanes(&at.origins, &w);
    let lobe_pdf = at.lobe_pdf(&wi);
    Arrival {
        ok: vector::mask(|l| env_pdf[l] > 0.0 && wi[2][l] > 0.0 && hits[l].is_none()),
        slot: [scene.lights.len(); LANES],
        weight: lanes(|l| power_heuristic(env_pdf[l], lobe_pdf[l]) * wi[2][l] / env_pdf[l]),
        wi,
        light,
    }
}

/// The material lobe's sample: it may reach an area light or the environment.
#[inline(always)]
fn lobe_arrival<'s>(scene: &'s Scene, at: &SurfacePoints, u: &[Lanes]) -> Arrival<'s> {
    let (wi, lobe_pdf) = at.sample_lobe(u);
    let w = vectors(|l| at.frame(l).to_world(lane(&wi, l)));
    let hits = scene.intersect_lanes(&at.origins, &w);
    let mut arrival = Arrival { ok: [false; LANES], slot: [0; LANES], wi, light: [&DARK; LANES], weight: [0.0; LANES] };
    for l in 0..LANES {
        let w = lane(&w, l);
        let (slot, light, other_pdf) = match (hits[l], &scene.environment) {
            (Some(Hit::Emitter { index, t }), _) => {
                let Light::Area { quad, radiance } = &scene.lights[index] else { continue };
                let cos_light = -vector::dot(w, quad.normal);
                (index, radiance, t * t / (quad.area * cos_light))
            }
            (None, Some(env)) => (scene.lights.len(), env.radiance(w), env.pdf(w)),
            _ => continue,
        };
        arrival.ok[l] = lobe_pdf[l] > 0.0;
        (arrival.slot[l], arrival.light[l]) = (slot, light);
        arrival.weight[l] = power_heuristic(lobe_pdf[l], other_pdf) * arrival.wi[2][l] / lobe_pdf[l];
    }
    arrival
}
