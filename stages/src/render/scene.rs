//! The scene a render stage describes: a pinhole camera, spheres, an optional ground square,
//! point and rectangular area lights with spectra, and at most one environment map. World space
//! is y up. Parameters are what a pipeline file writes; `Scene` is what the integrator uses.

use super::environment::Environment;
use super::light_spectra::{self, LightBands};
use super::vector::{self, lane, lanes, Lanes, Vec3, Vectors, LANES};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraParams {
    pub position: [f64; 3],
    pub look_at: [f64; 3],
    /// Vertical field of view.
    pub fov_deg: f64,
}

impl Default for CameraParams {
    fn default() -> Self {
        CameraParams { position: [0.0, 0.8, 4.6], look_at: [0.0, 0.0, 0.0], fov_deg: 32.0 }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SphereParams {
    pub centre: [f64; 3],
    #[serde(default = "one")]
    pub radius: f64,
    /// `measured` (the `brrdf` input), a library material name, or `grey:<albedo>`.
    pub material: String,
}

fn one() -> f64 {
    1.0
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GroundParams {
    pub enabled: bool,
    pub height: f64,
    /// Half the side of the ground square.
    pub half_size: f64,
    pub material: String,
}

impl Default for GroundParams {
    fn default() -> Self {
        GroundParams { enabled: true, height: -1.0, half_size: 6.0, material: "grey:0.4".into() }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case", deny_unknown_fields)]
pub enum LightParams {
    /// An isotropic point light; `intensity` is the radiant intensity at the spectrum's peak band
    /// (W sr⁻¹ nm⁻¹).
    Point {
        position: [f64; 3],
        #[serde(default = "daylight")]
        spectrum: String,
        #[serde(default = "one")]
        intensity: f64,
    },
    /// A one-sided rectangle `corner + s·edge_u + t·edge_v` emitting towards edge_u × edge_v;
    /// `radiance` at the spectrum's peak band (W m⁻² sr⁻¹ nm⁻¹).
    Area {
        corner: [f64; 3],
        edge_u: [f64; 3],
        edge_v: [f64; 3],
        #[serde(default = "daylight")]
        spectrum: String,
        #[serde(default = "one")]
        radiance: f64,
    },
    /// `map = "uniform"` (radiance `intensity` × `spectrum` from every direction), `"sunset"`
    /// (the built-in spectral sky) or `"input"` (the EXR connected to the `environment` input).
    Environment {
        #[serde(default = "uniform")]
        map: String,
        #[serde(default = "daylight")]
        spectrum: String,
        #[serde(default = "one")]
        intensity: f64,
        #[serde(default)]
        rotation_deg: f64,
        #[serde(default = "low_sun")]
        sun_elevation_deg: f64,
    },
}

impl LightParams {
    /// What a figure says about the light: its type, spectrum and strength.
    pub fn describe(&self) -> String {
        match self {
            LightParams::Point { spectrum, intensity, .. } => format!("point light, {spectrum} × {intensity}"),
            LightParams::Area { spectrum, radiance, .. } => format!("area light, {spectrum} × {radiance}"),
            LightParams::Environment { map, spectrum, intensity, .. } if map == "uniform" => {
                format!("uniform environment, {spectrum} × {intensity}")
            }
            LightParams::Environment { map, intensity, .. } => format!("{map} environment × {intensity}"),
        }
    }

    /// The spectrum's name, or the map's for an environment that brings its own.
    pub fn spectrum_name(&self) -> &str {
        match self {
            LightParams::Point { spectrum, .. } | LightParams::Area { spectrum, .. } => spectrum,
            LightParams::Environment { map, spectrum, .. } => {
                if map == "uniform" {
                    spectrum
                } else {
                    map
                }
            }
        }
    }
}

fn daylight() -> String {
    "daylight_5600k".into()
}
fn uniform() -> String {
    "uniform".into()
}
fn low_sun() -> f64 {
    4.0
}

pub fn default_lights() -> Vec<LightParams> {
    vec![
        LightParams::Point { position: [4.0, 5.0, 5.0], spectrum: daylight(), intensity: 40.0 },
        LightParams::Environment {
            map: uniform(),
            spectrum: daylight(),
            intensity: 0.15,
            rotation_deg: 0.0,
            sun_elevation_deg: low_sun(),
        },
    ]
}

pub fn default_objects() -> Vec<SphereParams> {
    vec![SphereParams { centre: [0.0, 0.0, 0.0], radius: 1.0, material: "measured".into() }]
}

#[derive(Debug, Clone)]
pub struct Camera {
    pub position: Vec3,
    forward: Vec3,
    right: Vec3,
    up: Vec3,
    tan_half: f64,
    width: usize,
    height: usize,
}

impl Camera {
    pub fn new(params: &CameraParams, width: usize, height: usize) -> Result<Camera, String> {
        let forward = vector::sub(params.look_at, params.position);
        if vector::length(forward) < 1e-9 {
            return Err("camera.position and camera.look_at are the same point; move one".into());
        }
        let forward = vector::normalize(forward);
        let side = vector::cross(forward, [0.0, 1.0, 0.0]);
        if vector::length(side) < 1e-6 {
            return Err("the camera looks straight up or down; tilt it (y is up)".into());
        }
        if !(params.fov_deg > 1.0 && params.fov_deg < 170.0) {
            return Err(format!("camera.fov_deg = {} must be between 1 and 170", params.fov_deg));
        }
        let right = vector::normalize(side);
        let up = vector::cross(right, forward);
        let tan_half = (params.fov_deg.to_radians() / 2.0).tan();
        Ok(Camera { position: params.position, forward, right, up, tan_half, width, height })
    }

    /// The ray direction through image position (x, y) in pixels (y down).
    pub fn direction(&self, x: f64, y: f64) -> Vec3 {
        let aspect = self.width as f64 / self.height as f64;
        let sx = (2.0 * x / self.width as f64 - 1.0) * self.tan_half * aspect;
        let sy = (1.0 - 2.0 * y / self.height as f64) * self.tan_half;
        vector::normalize(vector::add(
            self.forward,
            vector::add(vector::scale(self.right, sx), vector::scale(self.up, sy)),
        ))
    }
}

#[derive(Debug, Clone)]
pub struct Sphere {
    pub centre: Vec3,
    pub radius: f64,
}

/// A parallelogram `corner + s·u + t·v`, s, t ∈ [0, 1], facing u × v.
#[derive(Debug, Clone)]
pub struct Quad {
    pub corner: Vec3,
    pub u: Vec3,
    pub v: Vec3,
    pub normal: Vec3,
    pub area: f64,
}

impl Quad {
    pub fn new(corner: Vec3, u: Vec3, v: Vec3) -> Option<Quad> {
        let n = vector::cross(u, v);
        let area = vector::length(n);
        (area > 1e-12).then(|| Quad { corner, u, v, normal: vector::scale(n, 1.0 / area), area })
    }

    pub fn point(&self, s: f64, t: f64) -> Vec3 {
        vector::add(self.corner, vector::add(vector::scale(self.u, s), vector::scale(self.v, t)))
    }

    /// The distance along `d` to the rectangle (either side), or infinity.
    #[inline(always)]
    pub fn distance(&self, origin: Vec3, d: Vec3) -> f64 {
        let denom = vector::dot(d, self.normal);
        let t = vector::dot(vector::sub(self.corner, origin), self.normal) / denom;
        let rel = vector::sub(vector::add(origin, vector::scale(d, t)), self.corner);
        let (uu, uv, vv) = (vector::dot(self.u, self.u), vector::dot(self.u, self.v), vector::dot(self.v, self.v));
        let (ru, rv) = (vector::dot(rel, self.u), vector::dot(rel, self.v));
        let det = uu * vv - uv * uv;
        let s = (ru * vv - rv * uv) / det;
        let w = (rv * uu - ru * uv) / det;
        let inside = (0.0..=1.0).contains(&s) && (0.0..=1.0).contains(&w);
        // Computed whatever the ray, then selected: four lanes of it are vector instructions.
        if denom.abs() < 1e-12 || t <= 0.0 || !inside {
            f64::INFINITY
        } else {
            t
        }
    }
}

impl Sphere {
    /// The distance along `d` (a unit vector) to the sphere's nearer crossing ahead, or
    /// infinity. Selected, not branched on, as `Quad::distance`.
    #[inline(always)]
    pub fn distance(&self, origin: Vec3, d: Vec3) -> f64 {
        let oc = vector::sub(origin, self.centre);
        let b = vector::dot(oc, d);
        let c = vector::dot(oc, oc) - self.radius * self.radius;
        let disc = b * b - c;
        let root = disc.max(0.0).sqrt();
        let (near, far) = (-b - root, -b + root);
        let ahead = if near > 1e-9 {
            near
        } else if far > 1e-9 {
            far
        } else {
            f64::INFINITY
        };
        if disc < 0.0 {
            f64::INFINITY
        } else {
            ahead
        }
    }
}

#[derive(Debug, Clone)]
pub enum Light {
    Point { position: Vec3, intensity: LightBands },
    Area { quad: Quad, radiance: LightBands },
}

/// What a ray hits first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hit {
    /// Surface `index` (spheres first, then the ground) at distance t.
    Surface { index: usize, t: f64 },
    /// The front of area light `index`.
    Emitter { index: usize, t: f64 },
}

#[derive(Debug, Clone)]
pub struct Scene {
    pub camera: Camera,
    pub spheres: Vec<Sphere>,
    pub ground: Option<Quad>,
    pub lights: Vec<Light>,
    pub environment: Option<Environment>,
}

impl Scene {
    pub fn surfaces(&self) -> usize {
        self.spheres.len() + usize::from(self.ground.is_some())
    }

    /// The nearest surface or emitter a ray from `origin` along `d` reaches: `intersect_lanes`
    /// with the ray in every lane (one rule for the nearest hit; this is called once per pixel,
    /// not per sample).
    pub fn intersect(&self, origin: Vec3, d: Vec3) -> Option<Hit> {
        self.intersect_lanes(&vector::splat(origin), &vector::splat(d))[0]
    }

    /// `intersect` of four rays from `origins` along `d`: each object's distances are computed
    /// across the lanes at once, then the nearest kept lane by lane.
    #[inline(always)]
    pub fn intersect_lanes(&self, origins: &Vectors, d: &Vectors) -> [Option<Hit>; LANES] {
        let mut best = [None; LANES];
        let mut nearest = [f64::INFINITY; LANES];
        #[inline(always)]
        fn keep(
            t: Lanes,
            facing: [bool; LANES],
            nearest: &mut Lanes,
            best: &mut [Option<Hit>; LANES],
            hit: impl Fn(f64) -> Hit,
        ) {
            for l in 0..LANES {
                if t[l] < nearest[l] && facing[l] {
                    (nearest[l], best[l]) = (t[l], Some(hit(t[l])));
                }
            }
        }
        for (index, s) in self.spheres.iter().enumerate() {
            let t = lanes(|l| s.distance(lane(origins, l), lane(d, l)));
            keep(t, [true; LANES], &mut nearest, &mut best, |t| Hit::Surface { index, t });
        }
        if let Some(ground) = &self.ground {
            let t = lanes(|l| ground.distance(lane(origins, l), lane(d, l)));
            let index = self.spheres.len();
            keep(t, [true; LANES], &mut nearest, &mut best, |t| Hit::Surface { index, t });
        }
        for (index, light) in self.lights.iter().enumerate() {
            if let Light::Area { quad, .. } = light {
                let t = lanes(|l| quad.distance(lane(origins, l), lane(d, l)));
                let facing = vector::mask(|l| vector::dot(lane(d, l), quad.normal) < 0.0);
                keep(t, facing, &mut nearest, &mut best, |t| Hit::Emitter { index, t });
            }
        }
        best
    }

    /// Per lane, true when nothing blocks the segment from `origins` along `d` up to `distance`.
    #[inline(always)]
    pub fn unoccluded_lanes(&self, origins: &Vectors, d: &Vectors, distance: &Lanes) -> [bool; LANES] {
        let limit = lanes(|l| distance[l] * (1.0 - 1e-7) - 1e-7);
        let mut open = [true; LANES];
        let mut block = |t: Lanes| {
            for l in 0..LANES {
                open[l] &= t[l] >= limit[l];
            }
        };
        for s in &self.spheres {
            block(lanes(|l| s.distance(lane(origins, l), lane(d, l))));
        }
        if let Some(ground) = &self.ground {
            block(lanes(|l| ground.distance(lane(origins, l), lane(d, l))));
        }
        for light in &self.lights {
            if let Light::Area { quad, .. } = light {
                block(lanes(|l| quad.distance(lane(origins, l), lane(d, l))));
            }
        }
        open
    }

    /// Position and outward normal of surface `index` at a ray distance.
    pub fn surface_point(&self, index: usize, origin: Vec3, d: Vec3, t: f64) -> (Vec3, Vec3) {
        let p = vector::add(origin, vector::scale(d, t));
        match self.spheres.get(index) {
            Some(s) => (p, vector::scale(vector::sub(p, s.centre), 1.0 / s.radius)),
            None => (p, self.ground.as_ref().expect("surface index within range").normal),
        }
    }

    /// Band-wise peak of every light (point, area, environment): which excitation bands the
    /// scene lights at all.
    /// Each light's spectrum where it is one spectrum everywhere (point and area lights, a
    /// constant environment), by light slot: the lights in order, then the environment.
    pub fn fixed_light_spectra(&self) -> Vec<Option<LightBands>> {
        let lights = self.lights.iter().map(|light| match light {
            Light::Point { intensity, .. } => Some(*intensity),
            Light::Area { radiance, .. } => Some(*radiance),
        });
        lights.chain(std::iter::once(self.environment.as_ref().and_then(|e| e.constant().copied()))).collect()
    }

    pub fn light_peak(&self) -> LightBands {
        let mut peak = self.environment.as_ref().map_or([0.0; 18], Environment::peak_bands);
        for light in &self.lights {
            let bands = match light {
                Light::Point { intensity, .. } => intensity,
                Light::Area { radiance, .. } => radiance,
            };
            for (p, v) in peak.iter_mut().zip(bands) {
                *p = f64::max(*p, *v);
            }
        }
        peak
    }
}

/// The `environment` input as `build_lights` sees it.
#[derive(Debug, Clone, Copy)]
pub enum EnvironmentInput<'a> {
    /// Connected: the EXR's file name and bytes.
    File(&'a str, &'a [u8]),
    NotConnected,
    /// When a pipeline file is checked, before inputs exist: `map = "input"` is not loaded.
    Unknown,
}

/// Builds the lights of a scene.
pub fn build_lights(
    params: &[LightParams],
    environment_file: EnvironmentInput,
) -> Result<(Vec<Light>, Option<Environment>), String> {
    let mut lights = vec![];
    let mut environment = None;
    for (k, light) in params.iter().enumerate() {
        let context = |message: String| format!("lights[{k}]: {message}");
        match light {
            LightParams::Point { position, spectrum, intensity } => {
                let bands = light_spectra::named(spectrum).map_err(context)?;
                check_positive(*intensity, "intensity").map_err(context)?;
                lights.push(Light::Point { position: *position, intensity: bands.map(|b| b * intensity) });
            }
            LightParams::Area { corner, edge_u, edge_v, spectrum, radiance } => {
                let bands = light_spectra::named(spectrum).map_err(context)?;
                check_positive(*radiance, "radiance").map_err(context)?;
                let quad = Quad::new(*corner, *edge_u, *edge_v).ok_or_else(|| {
                    context("edge_u and edge_v are parallel or zero: the rectangle has no area".into())
                })?;
                lights.push(Light::Area { quad, radiance: bands.map(|b| b * radiance) });
            }
            LightParams::Environment { map, spectrum, intensity, rotation_deg, sun_elevation_deg } => {
                if environment.is_some() {
                    return Err(context("a second environment light; a scene has at most one".into()));
                }
                check_positive(*intensity, "intensity").map_err(context)?;
                let base = match map.as_str() {
                    "uniform" => Environment::uniform(light_spectra::named(spectrum).map_err(context)?),
                    "sunset" => {
                        if !(-2.0..=60.0).contains(sun_elevation_deg) {
                            return Err(context(format!(
                                "sun_elevation_deg = {sun_elevation_deg}: the sunset sky takes -2 to 60 degrees"
                            )));
                        }
                        Environment::sunset(*sun_elevation_deg, 0.0)
                    }
                    "input" => match environment_file {
                        EnvironmentInput::File(name, bytes) => Environment::from_exr(name, bytes).map_err(context)?,
                        EnvironmentInput::Unknown => Environment::uniform([1.0; 18]),
                        EnvironmentInput::NotConnected => {
                            return Err(context(
                                "map = \"input\" but the `environment` input is not connected; connect a `file` \
                                 stage holding a latitude–longitude EXR"
                                    .into(),
                            ))
                        }
                    },
                    other => {
                        return Err(context(format!("unknown map `{other}`; use \"uniform\", \"sunset\" or \"input\"")))
                    }
                };
                environment = Some(base.scaled(*intensity, *rotation_deg));
            }
        }
    }
    if lights.is_empty() && environment.is_none() {
        return Err("the scene has no lights; add e.g. `lights = [{ type = \"point\", position = [4, 5, 5] }]`".into());
    }
    Ok((lights, environment))
}

fn check_positive(value: f64, name: &str) -> Result<(), String> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(format!("{name} = {value} must be a positive number"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_hit_the_nearest_surface_and_shadows_are_blocked() {
        let scene = Scene {
            camera: Camera::new(&CameraParams::default(), 64, 48).unwrap(),
            spheres: vec![Sphere { centre: [0.0, 0.0, 0.0], radius: 1.0 }],
            ground: Quad::new([-5.0, -1.0, 5.0], [10.0, 0.0, 0.0], [0.0, 0.0, -10.0]),
            lights: vec![],
            environment: None,
        };
        assert_eq!(scene.ground.as_ref().unwrap().normal, [0.0, 1.0, 0.0]);
        let hit = scene.intersect([0.0, 0.0, 5.0], [0.0, 0.0, -1.0]).unwrap();
        assert_eq!(hit, Hit::Surface { index: 0, t: 4.0 });
        let hit = scene.intersect([3.0, 0.0, 0.0], vector::normalize([0.0, -1.0, 0.0])).unwrap();
        assert!(matches!(hit, Hit::Surface { index: 1, t } if (t - 1.0).abs() < 1e-12));
        // Below the sphere, the ground is in its shadow from straight above.
        let origins = vector::vectors(|l| [3.0 * l as f64, -0.999, 0.0]);
        let open = scene.unoccluded_lanes(&origins, &vector::splat([0.0, 1.0, 0.0]), &[10.0; vector::LANES]);
        assert_eq!(open, [false, true, true, true]);
        // Lane by lane, the same as one ray at a time.
        let hits = scene.intersect_lanes(&origins, &vector::splat([0.0, -1.0, 0.0]));
        for (l, hit) in hits.into_iter().enumerate() {
            assert_eq!(hit, scene.intersect(vector::lane(&origins, l), [0.0, -1.0, 0.0]), "lane {l}");
        }
        let centre = scene.camera.direction(32.0, 24.0);
        assert!(vector::dot(centre, vector::normalize([0.0, -0.8, -4.6])) > 0.999_999);
    }

    #[test]
    fn light_errors_name_the_light_and_the_fix() {
        let bad = [
            (
                LightParams::Point { position: [0.0; 3], spectrum: "sun".into(), intensity: 1.0 },
                "unknown light spectrum",
            ),
            (LightParams::Point { position: [0.0; 3], spectrum: daylight(), intensity: -1.0 }, "positive"),
            (
                LightParams::Area {
                    corner: [0.0; 3],
                    edge_u: [1.0, 0.0, 0.0],
                    edge_v: [2.0, 0.0, 0.0],
                    spectrum: daylight(),
                    radiance: 1.0,
                },
                "no area",
            ),
            (
                LightParams::Environment {
                    map: "input".into(),
                    spectrum: daylight(),
                    intensity: 1.0,
                    rotation_deg: 0.0,
                    sun_elevation_deg: 4.0,
                },
                "not connected",
            ),
        ];
        for (light, expected) in bad {
            let message = build_lights(&[light], EnvironmentInput::NotConnected).unwrap_err();
            assert!(message.starts_with("lights[0]") && message.contains(expected), "{message}");
        }
        assert!(build_lights(&[], EnvironmentInput::Unknown).unwrap_err().contains("no lights"));
    }
}
