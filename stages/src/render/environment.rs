//! Spectral environment maps: a latitude–longitude grid of band spectra (y up; θ from +y, φ from
//! +x towards +z), piecewise constant per texel, importance-sampled by band power × sinθ mixed
//! with uniform directions.
//! Sources: a uniform sky, the built-in sunset, or an EXR (RGB via the box-spectrum method, or
//! spectral with `S0.<λ>nm` channels).

use super::light_spectra::{self, LightBands};
use super::sampling;
use super::vector::{self, Vec3};
use crate::render::colour::EXCITATION_BANDS;
use std::f64::consts::PI;

/// Share of environment samples drawn uniformly over the sphere.
const DEFENSIVE_FRACTION: f64 = 0.5;

#[derive(Debug, Clone)]
pub struct Environment {
    width: usize,
    height: usize,
    texels: Vec<LightBands>,
    /// Cumulative texel weights, row-major (the last entry is the total).
    cdf: Vec<f64>,
    /// The radiance of a map that is the same in every direction: it is sampled uniformly over
    /// the sphere (its exact importance sampling) and looked up without trigonometry.
    constant: Option<LightBands>,
}

impl Environment {
    pub fn from_texels(width: usize, height: usize, texels: Vec<LightBands>) -> Environment {
        let mut cdf = Vec::with_capacity(texels.len());
        let mut total = 0.0;
        let cell = (2.0 * PI / width as f64) * (PI / height as f64);
        for (index, t) in texels.iter().enumerate() {
            let theta = PI * ((index / width) as f64 + 0.5) / height as f64;
            let power: f64 = t.iter().sum();
            total += power.max(0.0) * theta.sin() * cell;
            cdf.push(total);
        }
        let constant = texels.first().copied().filter(|first| texels.iter().all(|t| t == first));
        Environment { width, height, texels, cdf, constant }
    }

    /// Evaluates `radiance` at every texel centre.
    pub fn from_fn(width: usize, height: usize, radiance: impl Fn(Vec3) -> LightBands + Sync) -> Environment {
        let texels = (0..width * height)
            .map(|index| {
                let theta = PI * ((index / width) as f64 + 0.5) / height as f64;
                let phi = 2.0 * PI * ((index % width) as f64 + 0.5) / width as f64;
                radiance(direction(theta, phi))
            })
            .collect();
        Environment::from_texels(width, height, texels)
    }

    pub fn uniform(bands: LightBands) -> Environment {
        Environment::from_texels(8, 4, vec![bands; 32])
    }

    pub fn scaled(mut self, factor: f64, rotation_deg: f64) -> Environment {
        for t in &mut self.texels {
            *t = t.map(|b| b * factor);
        }
        let shift = ((rotation_deg / 360.0).rem_euclid(1.0) * self.width as f64).round() as usize % self.width;
        if shift != 0 {
            let mut rotated = self.texels.clone();
            for r in 0..self.height {
                for c in 0..self.width {
                    rotated[r * self.width + (c + shift) % self.width] = self.texels[r * self.width + c];
                }
            }
            self.texels = rotated;
        }
        Environment::from_texels(self.width, self.height, self.texels)
    }

    fn texel_of(&self, d: Vec3) -> usize {
        let (theta, phi) = angles(d);
        let row = ((theta / PI * self.height as f64) as usize).min(self.height - 1);
        let column = ((phi / (2.0 * PI) * self.width as f64) as usize).min(self.width - 1);
        row * self.width + column
    }

    pub fn radiance(&self, d: Vec3) -> &LightBands {
        if let Some(constant) = &self.constant {
            return constant;
        }
        &self.texels[self.texel_of(d)]
    }

    /// The radiance of a map that is the same in every direction.
    pub fn constant(&self) -> Option<&LightBands> {
        self.constant.as_ref()
    }

    pub fn total_weight(&self) -> f64 {
        *self.cdf.last().unwrap_or(&0.0)
    }

    /// Band-wise maximum over all texels (which excitation bands the map lights at all).
    pub fn peak_bands(&self) -> LightBands {
        let mut peak = [0.0; EXCITATION_BANDS];
        for t in &self.texels {
            for (p, v) in peak.iter_mut().zip(t) {
                *p = f64::max(*p, *v);
            }
        }
        peak
    }

    /// A direction and its density per steradian, or None for a black map. Half the samples
    /// follow band power × sinθ and half are uniform over the sphere (defensive sampling: a
    /// point the sun does not reach still gets sky samples); all of them for a constant map.
    pub fn sample(&self, u: [f64; 3]) -> Option<(Vec3, f64)> {
        let total = self.total_weight();
        if total <= 0.0 {
            return None;
        }
        let d = if u[2] < DEFENSIVE_FRACTION || self.constant.is_some() {
            sampling::uniform_sphere(u[0], u[1])
        } else {
            let target = u[0] * total;
            let index = self.cdf.partition_point(|&c| c <= target).min(self.texels.len() - 1);
            let below = if index == 0 { 0.0 } else { self.cdf[index - 1] };
            let within = ((target - below) / (self.cdf[index] - below)).clamp(0.0, 1.0);
            let (row, column) = (index / self.width, index % self.width);
            let theta = PI * (row as f64 + u[1]) / self.height as f64;
            let phi = 2.0 * PI * (column as f64 + within) / self.width as f64;
            direction(theta, phi)
        };
        let pdf = self.pdf(d);
        (pdf > 0.0).then_some((d, pdf))
    }

    pub fn pdf(&self, d: Vec3) -> f64 {
        let total = self.total_weight();
        if total <= 0.0 {
            return 0.0;
        }
        let uniform = 1.0 / (4.0 * PI);
        if self.constant.is_some() {
            return uniform;
        }
        let index = self.texel_of(d);
        let weight = self.cdf[index] - if index == 0 { 0.0 } else { self.cdf[index - 1] };
        let sin = angles(d).0.sin();
        let cell = (2.0 * PI / self.width as f64) * (PI / self.height as f64);
        let power = if sin > 1e-12 { weight / total / (cell * sin) } else { 0.0 };
        DEFENSIVE_FRACTION * uniform + (1.0 - DEFENSIVE_FRACTION) * power
    }

    /// The built-in spectral sunset: a sun `sun_elevation_deg` above the horizon, reddened by
    /// Rayleigh and aerosol extinction over the Kasten–Young air mass, in a single-scattering sky
    /// (Rayleigh and Henyey–Greenstein g = 0.7 phase functions), over a dark ground of albedo
    /// 0.15. The sun's disk is widened to 1.5° so a 512×256 map resolves it; its irradiance at
    /// normal incidence is the extraterrestrial D5600 spectrum times the transmittance. A
    /// plausible sky for pictures, not a validated sky model.
    pub fn sunset(sun_elevation_deg: f64, sun_azimuth_deg: f64) -> Environment {
        let extraterrestrial = light_spectra::named("daylight_5600k").expect("built-in spectrum");
        let bands = crate::render::colour::excitation_bands();
        let sun = direction((90.0 - sun_elevation_deg).to_radians(), sun_azimuth_deg.to_radians());
        let rayleigh: Vec<f64> = bands.iter().map(|&nm| rayleigh_depth(nm)).collect();
        let aerosol: Vec<f64> = bands.iter().map(|&nm| 0.1 * (nm / 500.0).powf(-1.3)).collect();
        let sun_mass = air_mass(sun_elevation_deg);
        let disk_radius = 1.5f64.to_radians();
        let disk_solid_angle = 2.0 * PI * (1.0 - disk_radius.cos());
        let transmitted: LightBands =
            std::array::from_fn(|i| extraterrestrial[i] * (-(rayleigh[i] + aerosol[i]) * sun_mass).exp());
        let sky = |d: Vec3| -> LightBands {
            let elevation = d[1].clamp(-1.0, 1.0).asin().to_degrees().max(0.5);
            let cos_gamma = vector::dot(d, sun);
            let phase_r = 3.0 / (16.0 * PI) * (1.0 + cos_gamma * cos_gamma);
            let g = 0.7;
            let phase_a = (1.0 - g * g) / (4.0 * PI * (1.0 + g * g - 2.0 * g * cos_gamma).powf(1.5));
            let view_mass = air_mass(elevation);
            std::array::from_fn(|i| {
                let tau = rayleigh[i] + aerosol[i];
                let scattered = (rayleigh[i] * phase_r + aerosol[i] * phase_a) / tau;
                extraterrestrial[i] * scattered * (1.0 - (-tau * view_mass).exp()) * (-tau * sun_mass * 0.5).exp()
            })
        };
        let horizon = sky(vector::normalize([sun[0], 0.02, sun[2]]));
        let sun_on_ground = sun_elevation_deg.to_radians().sin() * 0.15 / PI;
        Environment::from_fn(512, 256, |d| {
            if d[1] < 0.0 {
                return std::array::from_fn(|i| transmitted[i] * sun_on_ground + 0.3 * horizon[i]);
            }
            let mut bands = sky(d);
            if vector::dot(d, sun) > disk_radius.cos() {
                for i in 0..EXCITATION_BANDS {
                    bands[i] += transmitted[i] / disk_solid_angle;
                }
            }
            bands
        })
    }

    /// Reads a latitude–longitude EXR: spectral (`S0.<λ>nm` channels, Fichet et al. 2021) if it
    /// has them, else RGB (`R`, `G`, `B`, linear sRGB) expanded by the box-spectrum method.
    pub fn from_exr(file: &str, bytes: &[u8]) -> Result<Environment, String> {
        let image = crate::images::exr_file::decode(bytes).map_err(|e| format!("{file}: {e}"))?;
        let (width, height) = (image.width, image.height);
        if width < 2 || height < 1 {
            return Err(format!("{file}: {width}×{height} pixels is too small for an environment map"));
        }
        let channels = image.channels;
        for (name, data) in &channels {
            if let Some(p) = data.iter().position(|v| !v.is_finite() || *v < 0.0) {
                return Err(format!(
                    "{file}: channel `{name}` at pixel ({}, {}) is {}; environment maps hold radiance ≥ 0",
                    p % width,
                    p / width,
                    data[p]
                ));
            }
        }
        let spectral: Vec<(f64, &Vec<f32>)> =
            channels.iter().filter_map(|(name, data)| emissive_wavelength(name).map(|nm| (nm, data))).collect();
        let pixels = width * height;
        let texels: Vec<LightBands> = if spectral.len() >= 2 {
            let mut sorted = spectral;
            sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
            (0..pixels)
                .map(|p| resample_spectrum(&sorted.iter().map(|(nm, data)| (*nm, data[p] as f64)).collect::<Vec<_>>()))
                .collect()
        } else {
            let channel = |name: &str| {
                channels.iter().find(|(n, _)| n == name).map(|(_, d)| d).ok_or_else(|| {
                    format!(
                        "{file}: no `{name}` channel; an environment map needs R, G, B (linear sRGB) or \
                         spectral S0.<λ>nm channels"
                    )
                })
            };
            let (r, g, b) = (channel("R")?, channel("G")?, channel("B")?);
            (0..pixels)
                .map(|p| light_spectra::spectrum_from_linear_srgb([r[p] as f64, g[p] as f64, b[p] as f64]))
                .collect()
        };
        Ok(Environment::from_texels(width, height, texels))
    }
}

/// The wavelength of an emissive spectral channel name such as `S0.550,000000nm`.
pub fn emissive_wavelength(name: &str) -> Option<f64> {
    let rest = name.strip_prefix("S0.")?;
    let number = rest.strip_suffix("nm")?;
    number.replace(',', ".").parse().ok()
}

/// Band averages of a sampled spectrum (linear between samples, zero outside them).
fn resample_spectrum(samples: &[(f64, f64)]) -> LightBands {
    let at = |nm: f64| -> f64 {
        if nm < samples[0].0 || nm > samples[samples.len() - 1].0 {
            return 0.0;
        }
        let k = samples.partition_point(|s| s.0 <= nm).clamp(1, samples.len() - 1);
        let (a, b) = (samples[k - 1], samples[k]);
        if b.0 == a.0 {
            return a.1;
        }
        a.1 + (b.1 - a.1) * (nm - a.0) / (b.0 - a.0)
    };
    std::array::from_fn(|i| {
        let centre = 380.0 + 20.0 * i as f64;
        (0..=20).map(|k| if k == 0 || k == 20 { 0.5 } else { 1.0 } * at(centre - 10.0 + k as f64)).sum::<f64>() / 20.0
    })
}

fn rayleigh_depth(nm: f64) -> f64 {
    let um = nm / 1000.0;
    0.008_569 * um.powi(-4) * (1.0 + 0.0113 * um.powi(-2) + 0.000_13 * um.powi(-4))
}

/// Kasten & Young (1989) relative optical air mass at an elevation in degrees.
fn air_mass(elevation_deg: f64) -> f64 {
    let h = elevation_deg.max(0.0);
    1.0 / (h.to_radians().sin() + 0.505_72 * (h + 6.079_95).powf(-1.6364))
}

fn direction(theta: f64, phi: f64) -> Vec3 {
    [theta.sin() * phi.cos(), theta.cos(), theta.sin() * phi.sin()]
}

fn angles(d: Vec3) -> (f64, f64) {
    (d[1].clamp(-1.0, 1.0).acos(), d[2].atan2(d[0]).rem_euclid(2.0 * PI))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn sampling_density_integrates_to_one_and_matches_the_histogram() {
        let env = Environment::sunset(4.0, 30.0);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        // ∫ pdf dω = 1, by a midpoint rule four times finer than the texels in θ and φ.
        let (nt, np) = (256 * 4, 512 * 4);
        let mut integral = 0.0;
        for i in 0..nt {
            let theta = PI * (i as f64 + 0.5) / nt as f64;
            for j in 0..np {
                let phi = 2.0 * PI * (j as f64 + 0.5) / np as f64;
                integral += env.pdf(direction(theta, phi)) * theta.sin() * (PI / nt as f64) * (2.0 * PI / np as f64);
            }
        }
        assert!((integral - 1.0).abs() < 1e-3, "{integral}");
        // Sampled directions land where the power is: the sun's texels get their share.
        let sun = direction((86.0f64).to_radians(), 30f64.to_radians());
        let near_sun = (0..20_000)
            .filter(|_| {
                let (d, _) = env.sample([rng.random(), rng.random(), rng.random()]).unwrap();
                vector::dot(d, sun) > 3f64.to_radians().cos()
            })
            .count();
        assert!(near_sun > 1_000, "{near_sun}");
    }

    /// A constant map is sampled uniformly over the sphere: density 1/4π, directions whose
    /// moments are the sphere's (⟨d⟩ = 0, ⟨y²⟩ = 1/3), and one radiance everywhere; a map that
    /// differs in one texel is not taken for constant.
    #[test]
    fn a_constant_map_is_sampled_uniformly() {
        let bands = light_spectra::named("daylight_5600k").unwrap();
        let env = Environment::uniform(bands);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let n = 200_000;
        let (mut mean, mut y2) = ([0.0; 3], 0.0);
        for _ in 0..n {
            let (d, pdf) = env.sample([rng.random(), rng.random(), rng.random()]).unwrap();
            assert_eq!(pdf, 1.0 / (4.0 * PI));
            assert_eq!(env.radiance(d), &bands);
            (0..3).for_each(|k| mean[k] += d[k] / n as f64);
            y2 += d[1] * d[1] / n as f64;
        }
        // Standard errors: 1/√(3n) = 0.0013 for a mean, 0.00067 for ⟨y²⟩; 4σ margins.
        assert!(mean.iter().all(|m| m.abs() < 0.0052), "{mean:?}");
        assert!((y2 - 1.0 / 3.0).abs() < 0.0027, "{y2}");
        let mut texels = vec![bands; 32];
        texels[5][3] *= 2.0;
        let varied = Environment::from_texels(8, 4, texels);
        assert_ne!(varied.pdf([0.0, 1.0, 0.0]), 1.0 / (4.0 * PI));
    }

    #[test]
    fn the_sunset_sun_is_red_and_the_sky_above_is_blue() {
        let env = Environment::sunset(4.0, 0.0);
        let sun = *env.radiance(direction(86f64.to_radians(), 0.0));
        let zenith = *env.radiance([0.0, 1.0, 0.0]);
        assert!(sun[15] > 3.0 * sun[4], "sun 680/460 nm: {} / {}", sun[15], sun[4]);
        assert!(zenith[4] > zenith[15], "zenith 460/680 nm: {} / {}", zenith[4], zenith[15]);
    }

    #[test]
    fn spectral_and_rgb_exr_maps_load_and_bad_ones_are_named() {
        let write = |channels: Vec<(&str, f32)>| {
            let list = channels.into_iter().map(|(name, v)| (name.to_string(), vec![v; 8])).collect();
            crate::images::exr_file::encode(&crate::images::exr_file::image(4, 2, list, &[]))
        };
        let spectral = write(vec![("S0.500,000000nm", 2.0), ("S0.600,000000nm", 4.0)]);
        let env = Environment::from_exr("sky.exr", &spectral).unwrap();
        let bands = env.radiance([0.0, 1.0, 0.0]);
        assert!((bands[8] - 2.8).abs() < 1e-6, "{}", bands[8]); // 540 nm band: linear between 500 and 600
        assert_eq!(bands[0], 0.0);
        let rgb = write(vec![("R", 0.5), ("G", 0.5), ("B", 0.5)]);
        let grey = Environment::from_exr("grey.exr", &rgb).unwrap();
        let srgb = light_spectra::linear_srgb_of(grey.radiance([1.0, 0.0, 0.0]));
        assert!(srgb.iter().all(|c| (c - 0.5).abs() < 1e-6), "{srgb:?}");
        let message = Environment::from_exr("y.exr", &write(vec![("Y", 1.0)])).unwrap_err();
        assert!(message.contains("y.exr") && message.contains("`R`"), "{message}");
        let message = Environment::from_exr("bad.exr", &write(vec![("R", -1.0), ("G", 0.0), ("B", 0.0)]));
        assert!(message.unwrap_err().contains("pixel (0, 0)"));
        assert!(Environment::from_exr("junk.exr", b"not an exr").unwrap_err().contains("junk.exr"));
    }
}
