//! Materials whose bispectral BRRDF is known in closed form: the ground truth every later stage
//! is judged against.
//!
//! Units. For directions ω_i, ω_o (unit vectors in the local frame, normal +z):
//! * reflective part f_r(ω_o, ω_i, λ) in sr⁻¹ — light keeps its wavelength (the diagonal);
//! * fluorescent part f_f(ω_o, ω_i, λ_o, λ_i) in sr⁻¹ nm⁻¹, zero unless λ_o > λ_i;
//!
//! so that L_o(λ_o) = ∫ f_r L_i(λ_o) cosθ_i dω_i + ∫∫ f_f L_i(λ_i) cosθ_i dλ_i dω_i.
//!
//! Model. An optional clear coat (dielectric, GGX microfacet highlight, exact Fresnel) over a
//! base layer. Light entering the coat is attenuated by (1 − F(θ_i))(1 − F(θ_o)). The base has
//! a diffuse reflectance ρ(λ) (Lambertian) and a fluorophore: absorption A(λ_i) ≤ 1 − ρ(λ_i),
//! quantum yield q ≤ 1, and a photon emission spectrum e(λ_o) (∫e = 1 nm⁻¹·nm), re-emitted with
//! the weak angular profile g(θ_o) = (1 + β cosθ_o)/(1 + 2β/3) (cosine-weighted mean 1):
//!
//! f_f = (1−F_i)(1−F_o) g(θ_o) · A(λ_i) q e(λ_o) (λ_i/λ_o) / π,  λ_o > λ_i
//!
//! (λ_i/λ_o converts photons to energy). A "speckled" material mixes a second layer on a
//! fraction of the surface. Measured materials take ρ and A·q·e from a Donaldson matrix.

use crate::acquisition::bfc;
use crate::acquisition::spectra::{self, Spectrum, GRID_LEN};
use std::sync::{Arc, OnceLock};

/// A direction in the local frame of the surface (normal = +z).
pub type Vec3 = [f64; 3];

pub fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

pub fn normalize(v: Vec3) -> Vec3 {
    let n = dot(v, v).sqrt();
    [v[0] / n, v[1] / n, v[2] / n]
}

/// A dielectric clear coat with a GGX microfacet surface.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coat {
    pub ior: f64,
    /// GGX α (the square of the perceptual roughness).
    pub alpha: f64,
}

/// Unpolarized Fresnel reflectance of a dielectric interface from air.
pub fn fresnel_dielectric(cos_incident: f64, ior: f64) -> f64 {
    let c = cos_incident.clamp(0.0, 1.0);
    let sin_t2 = (1.0 - c * c) / (ior * ior);
    if sin_t2 >= 1.0 {
        return 1.0;
    }
    let cos_t = (1.0 - sin_t2).sqrt();
    let rs = (c - ior * cos_t) / (c + ior * cos_t);
    let rp = (ior * c - cos_t) / (ior * c + cos_t);
    0.5 * (rs * rs + rp * rp)
}

impl Coat {
    /// The GGX normal distribution D at cosθ_h, sr⁻¹.
    pub fn ggx_d(&self, cos_h: f64) -> f64 {
        let a2 = self.alpha * self.alpha;
        let d = cos_h * cos_h * (a2 - 1.0) + 1.0;
        a2 / (std::f64::consts::PI * d * d)
    }

    fn smith_g1(&self, cos_v: f64) -> f64 {
        let a2 = self.alpha * self.alpha;
        2.0 * cos_v / (cos_v + (a2 + (1.0 - a2) * cos_v * cos_v).sqrt())
    }

    /// The coat's highlight, sr⁻¹ (spectrally flat: the coat's index is taken as constant).
    pub fn specular(&self, wi: Vec3, wo: Vec3) -> f64 {
        let (ci, co) = (wi[2], wo[2]);
        if ci <= 0.0 || co <= 0.0 {
            return 0.0;
        }
        let h = normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
        let f = fresnel_dielectric(dot(wi, h), self.ior);
        self.microfacet(h[2], ci, co) * f / (4.0 * ci * co)
    }

    /// G₁(ω_i)·G₁(ω_o): Smith's shadowing and masking for GGX, from cosθ_i and cosθ_o.
    pub fn shadowing(&self, cos_i: f64, cos_o: f64) -> f64 {
        self.smith_g1(cos_i) * self.smith_g1(cos_o)
    }

    /// D(h)·G₁(ω_i)·G₁(ω_o): the part of `specular` that depends on α (not on the index), from
    /// cosθ_h, cosθ_i and cosθ_o.
    pub fn microfacet(&self, cos_h: f64, cos_i: f64, cos_o: f64) -> f64 {
        self.ggx_d(cos_h) * self.smith_g1(cos_i) * self.smith_g1(cos_o)
    }

    /// (1 − F(θ_i))(1 − F(θ_o)): what passes the coat into the base and back out.
    pub fn transmission(&self, wi: Vec3, wo: Vec3) -> f64 {
        (1.0 - fresnel_dielectric(wi[2], self.ior)) * (1.0 - fresnel_dielectric(wo[2], self.ior))
    }
}

/// How a layer's diffuse reflection depends on direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DiffuseLobe {
    /// ρ/π.
    Lambert,
    /// ρ · 1.5 cosθ_i cosθ_o / π: reciprocal, albedo ρ·cosθ_i ≤ ρ; bright face-on, fading at
    /// grazing angles (the speckles' angle-dependent visibility).
    FaceOn,
}

/// A layer under the coat: diffuse reflectance and an optional fluorophore.
#[derive(Debug, Clone)]
pub struct Layer {
    pub diffuse: Spectrum,
    pub lobe: DiffuseLobe,
    /// φ(λ_o, λ_i) = A(λ_i) q e(λ_o) (λ_i/λ_o) / π on the 1 nm grid, row-major [o * GRID_LEN + i],
    /// in nm⁻¹ sr⁻¹ before the angular factors; None for a non-fluorescent layer.
    pub fluorescence: Option<Arc<Vec<f64>>>,
    /// β of the emission's angular profile g(θ_o).
    pub emission_anisotropy: f64,
    /// The band averages `band_matrix` needs, computed on first use (they do not depend on
    /// direction: without them every pixel's truth took 68,000 kernel lookups).
    pub band_averages: OnceLock<Arc<BandAverages>>,
}

/// A layer's spectra averaged over the measurement's 20 nm bands, 20 nodes a side.
#[derive(Debug)]
pub struct BandAverages {
    /// Per emission band: the mean diffuse reflectance over the band.
    pub diffuse: Vec<f64>,
    /// [o][i]: the kernel's mean over the band square, times the band width (nm⁻¹ sr⁻¹ · nm).
    pub fluorescence: Vec<Vec<f64>>,
}

impl Layer {
    pub fn diffuse_angular(&self, wi: Vec3, wo: Vec3) -> f64 {
        if wi[2] <= 0.0 || wo[2] <= 0.0 {
            return 0.0;
        }
        match self.lobe {
            DiffuseLobe::Lambert => std::f64::consts::FRAC_1_PI,
            DiffuseLobe::FaceOn => 1.5 * wi[2] * wo[2] * std::f64::consts::FRAC_1_PI,
        }
    }

    /// g(θ_o), 0 below the horizon.
    pub fn emission_angular(&self, wi: Vec3, wo: Vec3) -> f64 {
        if wi[2] <= 0.0 || wo[2] <= 0.0 || self.fluorescence.is_none() {
            return 0.0;
        }
        let b = self.emission_anisotropy;
        (1.0 + b * wo[2]) / (1.0 + 2.0 * b / 3.0)
    }

    /// φ(λ_o, λ_i), nm⁻¹ sr⁻¹, bilinear on the grid.
    pub fn kernel(&self, emission_nm: f64, excitation_nm: f64) -> f64 {
        let Some(phi) = &self.fluorescence else { return 0.0 };
        if emission_nm <= excitation_nm {
            return 0.0;
        }
        let (o, fo) = grid_position(emission_nm);
        let (i, fi) = grid_position(excitation_nm);
        let at = |o: usize, i: usize| phi[o * GRID_LEN + i];
        let value = at(o, i) * (1.0 - fo) * (1.0 - fi)
            + at(o + 1, i) * fo * (1.0 - fi)
            + at(o, i + 1) * (1.0 - fo) * fi
            + at(o + 1, i + 1) * fo * fi;
        value.max(0.0)
    }
}

impl Layer {
    /// (1/w)∫_band ρ dλ over the 20 nm box band around `centre_nm` (20-point midpoint rule, as
    /// [`Material::band_matrix`] uses).
    pub fn band_reflectance(&self, centre_nm: f64) -> f64 {
        band_nodes().iter().map(|d| self.diffuse.at(centre_nm + d)).sum::<f64>() / BAND_NODES as f64
    }

    /// (1/w)∫_o∫_i φ dλ_i dλ_o over the box bands around `emission_nm` and `excitation_nm`, sr⁻¹
    /// before the angular factor: the fluorescent part of R[o][i] is `emission_angular` × this.
    pub fn band_kernel(&self, emission_nm: f64, excitation_nm: f64) -> f64 {
        if self.fluorescence.is_none() {
            return 0.0;
        }
        let nodes = band_nodes();
        let mut sum = 0.0;
        for dout in &nodes {
            for din in &nodes {
                sum += self.kernel(emission_nm + dout, excitation_nm + din);
            }
        }
        sum / (BAND_NODES * BAND_NODES) as f64 * spectra::BAND_WIDTH
    }
}

const BAND_NODES: usize = 20;

fn band_nodes() -> Vec<f64> {
    let half = spectra::BAND_WIDTH / 2.0;
    (0..BAND_NODES).map(|k| -half + spectra::BAND_WIDTH * (k as f64 + 0.5) / BAND_NODES as f64).collect()
}

/// A grey Lambertian material of constant albedo (ground planes, white-furnace tests).
pub fn grey(albedo: f64) -> Material {
    Material {
        name: format!("grey_{albedo}"),
        description: "grey Lambertian".into(),
        coat: None,
        base: plain_layer(Spectrum::from_fn(|_| albedo), DiffuseLobe::Lambert),
        speckles: None,
    }
}

fn grid_position(nm: f64) -> (usize, f64) {
    let x = ((nm - spectra::GRID_START) / spectra::GRID_STEP).clamp(0.0, (GRID_LEN - 1) as f64);
    let i = (x.floor() as usize).min(GRID_LEN - 2);
    (i, x - i as f64)
}

/// A material of the library.
#[derive(Debug, Clone)]
pub struct Material {
    pub name: String,
    pub description: String,
    pub coat: Option<Coat>,
    pub base: Layer,
    /// A second layer on a fraction `coverage` of the surface, in cells of `cell_deg` degrees.
    pub speckles: Option<Speckles>,
}

#[derive(Debug, Clone)]
pub struct Speckles {
    pub layer: Layer,
    pub coverage: f64,
    pub cell_deg: f64,
}

/// The angular factors of one surface point for one pair of directions. The signal of any
/// wavelength setting is a sum of these times spectral integrals, which keeps simulation fast.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct AngularTerms {
    pub specular: f64,
    pub diffuse: f64,
    pub emission: f64,
}

impl Material {
    fn transmission(&self, wi: Vec3, wo: Vec3) -> f64 {
        self.coat.map_or(1.0, |c| c.transmission(wi, wo))
    }

    /// Which layer is at a surface point (unit vector in the sphere's own frame).
    pub fn layer_at(&self, surface_point: Vec3) -> &Layer {
        match &self.speckles {
            Some(s) if speckle_mask(surface_point, s.cell_deg, s.coverage) => &s.layer,
            _ => &self.base,
        }
    }

    pub fn angular_terms(&self, layer: &Layer, wi: Vec3, wo: Vec3) -> AngularTerms {
        if wi[2] <= 0.0 || wo[2] <= 0.0 {
            return AngularTerms::default();
        }
        let t = self.transmission(wi, wo);
        AngularTerms {
            specular: self.coat.map_or(0.0, |c| c.specular(wi, wo)),
            diffuse: t * layer.diffuse_angular(wi, wo),
            emission: t * layer.emission_angular(wi, wo),
        }
    }

    /// f_r of a layer, sr⁻¹.
    pub fn reflective(&self, layer: &Layer, wi: Vec3, wo: Vec3, nm: f64) -> f64 {
        let a = self.angular_terms(layer, wi, wo);
        a.specular + a.diffuse * layer.diffuse.at(nm)
    }

    /// f_f of a layer, sr⁻¹ nm⁻¹.
    pub fn fluorescent(&self, layer: &Layer, wi: Vec3, wo: Vec3, emission_nm: f64, excitation_nm: f64) -> f64 {
        self.angular_terms(layer, wi, wo).emission * layer.kernel(emission_nm, excitation_nm)
    }

    /// Every layer with its share of the surface (for area-averaged truth).
    pub fn layers(&self) -> Vec<(&Layer, f64)> {
        match &self.speckles {
            Some(s) => vec![(&self.base, 1.0 - s.coverage), (&s.layer, s.coverage)],
            None => vec![(&self.base, 1.0)],
        }
    }

    pub fn is_fluorescent(&self) -> bool {
        self.layers().iter().any(|(l, _)| l.fluorescence.is_some())
    }

    /// The diagonal entry R[i][i] from reflection alone (no in-band fluorescence): the box-band
    /// average of f_r over the area-averaged layers.
    pub fn band_matrix_entry_reflective(&self, wi: Vec3, wo: Vec3, band_nm: f64) -> f64 {
        let samples = 20;
        self.layers()
            .iter()
            .map(|(layer, share)| {
                // `reflective` with its angular terms hoisted out of the wavelength loop.
                let a = self.angular_terms(layer, wi, wo);
                let sum: f64 = (0..samples)
                    .map(|k| {
                        let nm = band_nm - 10.0 + 20.0 * (k as f64 + 0.5) / samples as f64;
                        a.specular + a.diffuse * layer.diffuse.at(nm)
                    })
                    .sum();
                share * sum / samples as f64
            })
            .sum()
    }

    /// The per-band reradiation matrix R[o][i] (sr⁻¹) of the area-averaged material for box
    /// bands of 20 nm around the band centres: radiance in band o per irradiance in band i,
    /// R = δ_oi (1/w)∫_band f_r dλ + (1/w)∫_o∫_i f_f dλ_i dλ_o. Rows: emission bands, columns:
    /// excitation bands; zero where λ_o < λ_i.
    pub fn band_matrix(&self, wi: Vec3, wo: Vec3) -> Vec<Vec<f64>> {
        self.band_matrix_of(&self.layers(), wi, wo)
    }

    /// The per-band reradiation matrix of the layer at one surface point (a speckle or the base):
    /// the truth of one pixel, where `band_matrix` is the truth of the area average.
    pub fn band_matrix_at(&self, surface_point: Vec3, wi: Vec3, wo: Vec3) -> Vec<Vec<f64>> {
        self.band_matrix_of(&[(self.layer_at(surface_point), 1.0)], wi, wo)
    }

    fn band_matrix_of(&self, layers: &[(&Layer, f64)], wi: Vec3, wo: Vec3) -> Vec<Vec<f64>> {
        let emission = spectra::emission_bands();
        let excitation = spectra::excitation_bands();
        let mut matrix = vec![vec![0.0; excitation.len()]; emission.len()];
        for &(layer, share) in layers {
            // The angular terms do not depend on wavelength, the band averages not on direction.
            let a = self.angular_terms(layer, wi, wo);
            let averages = layer.band_averages();
            for (o, &lo) in emission.iter().enumerate() {
                for (i, &li) in excitation.iter().enumerate() {
                    if lo < li {
                        continue;
                    }
                    let mut value = a.emission * averages.fluorescence[o][i];
                    if lo == li {
                        value += a.specular + a.diffuse * averages.diffuse[o];
                    }
                    matrix[o][i] += share * value;
                }
            }
        }
        matrix
    }
}

impl Layer {
    /// Band averages of the diffuse reflectance and the fluorescence kernel (midpoint rule, 20
    /// nodes per 20 nm band), computed once per layer.
    pub fn band_averages(&self) -> &BandAverages {
        self.band_averages.get_or_init(|| {
            let emission = spectra::emission_bands();
            let excitation = spectra::excitation_bands();
            let half = spectra::BAND_WIDTH / 2.0;
            let samples = 20;
            let nodes: Vec<f64> =
                (0..samples).map(|k| -half + spectra::BAND_WIDTH * (k as f64 + 0.5) / samples as f64).collect();
            let diffuse = emission
                .iter()
                .map(|&lo| nodes.iter().map(|d| self.diffuse.at(lo + d)).sum::<f64>() / samples as f64)
                .collect();
            let fluorescence = emission
                .iter()
                .map(|&lo| {
                    excitation
                        .iter()
                        .map(|&li| {
                            if lo < li || self.fluorescence.is_none() {
                                return 0.0;
                            }
                            let total: f64 = nodes
                                .iter()
                                .flat_map(|dout| nodes.iter().map(move |din| (dout, din)))
                                .map(|(dout, din)| self.kernel(lo + dout, li + din))
                                .sum();
                            // (1/w) ∫∫ over a w×w square with samples² points: mean × w² / w.
                            total / (samples * samples) as f64 * spectra::BAND_WIDTH
                        })
                        .collect()
                })
                .collect();
            Arc::new(BandAverages { diffuse, fluorescence })
        })
    }
}

/// Deterministic speckle pattern: cells on a latitude/longitude grid of the sphere, each a
/// speckle with probability `coverage` (hashed, so the pattern is the same on every machine).
pub fn speckle_mask(p: Vec3, cell_deg: f64, coverage: f64) -> bool {
    let latitude = p[1].clamp(-1.0, 1.0).asin().to_degrees();
    let longitude = p[0].atan2(p[2]).to_degrees();
    let cell = [(latitude / cell_deg).floor() as i64, (longitude / cell_deg).floor() as i64];
    let mut hasher = blake3::Hasher::new();
    hasher.update(b"speckle");
    hasher.update(&cell[0].to_le_bytes());
    hasher.update(&cell[1].to_le_bytes());
    let bytes = hasher.finalize();
    let u = u64::from_le_bytes(bytes.as_bytes()[..8].try_into().unwrap()) as f64 / u64::MAX as f64;
    u < coverage
}

/// An analytic fluorophore: absorption A(λ), photon emission spectrum (unit area), yield.
pub struct Fluorophore {
    pub absorption: Spectrum,
    pub emission: Spectrum,
    pub quantum_yield: f64,
}

impl Fluorophore {
    fn kernel(&self) -> Arc<Vec<f64>> {
        let mut phi = vec![0.0; GRID_LEN * GRID_LEN];
        for o in 0..GRID_LEN {
            let lo = spectra::grid_wavelength(o);
            for i in 0..o {
                let li = spectra::grid_wavelength(i);
                phi[o * GRID_LEN + i] = self.absorption.0[i]
                    * self.quantum_yield
                    * self.emission.0[o]
                    * (li / lo)
                    * std::f64::consts::FRAC_1_PI;
            }
        }
        Arc::new(phi)
    }

    /// Diffuse reflectance limited so that reflection plus absorption never exceeds 0.98.
    fn limit(&self, reflectance: Spectrum) -> Spectrum {
        Spectrum(reflectance.0.iter().zip(&self.absorption.0).map(|(r, a)| r.min(0.98 - a).max(0.0)).collect())
    }
}

/// A layer with a fluorophore; its diffuse reflectance is limited to 0.98 − A(λ) (the model's
/// rule: a paint loses at least 2 % of what it does not absorb).
pub fn fluorescent_layer(reflectance: Spectrum, f: Fluorophore, anisotropy: f64, lobe: DiffuseLobe) -> Layer {
    Layer {
        diffuse: f.limit(reflectance),
        lobe,
        fluorescence: Some(f.kernel()),
        emission_anisotropy: anisotropy,
        band_averages: OnceLock::new(),
    }
}

pub fn plain_layer(reflectance: Spectrum, lobe: DiffuseLobe) -> Layer {
    Layer { diffuse: reflectance, lobe, fluorescence: None, emission_anisotropy: 0.0, band_averages: OnceLock::new() }
}

/// The material library: names accepted by `capture`'s `material` parameter, each a file in
/// `stages/data/materials/` (see [`super::material_spec`]).
pub const LIBRARY: [&str; 17] = [
    "fluorescent_yellow",
    "large_stokes_red",
    "fluorescent_red",
    "fluorescent_green",
    "fluorescent_orange",
    "fluorescent_pink",
    "dull_red",
    "white_paper",
    "white_cloth",
    "speckled",
    "glossy_blue",
    "spectralon",
    "measured_textile_yellow",
    "measured_fluorescent_green",
    "measured_pigment_cerise",
    "measured_brightened_plastic_ciba12",
    "measured_brightened_plastic_ciplaw10",
];

/// A built-in material, or one a record names by its definition (see `material_spec::identity`).
pub fn by_name(name: &str) -> Option<Material> {
    super::material_spec::resolve(name)
}

/// ρ(λ) from the diagonal, φ = D(λ_o, λ_i)/(π Δλ_i) from the entries below it, both linearly
/// interpolated. Negative entries (noise) are clamped to zero and the anti-Stokes side is zero:
/// deliberate choices, matching `import_reradiation`'s defaults.
pub fn layer_from_donaldson(m: &bfc::DonaldsonMatrix) -> Layer {
    let step = m.excitation_nm[1] - m.excitation_nm[0];
    let diagonal: Vec<[f64; 2]> = m
        .emission_nm
        .iter()
        .enumerate()
        .filter_map(|(r, &lo)| {
            m.excitation_nm.iter().position(|&li| li == lo).map(|c| [lo, m.get(r, c).clamp(0.0, 1.0)])
        })
        .collect();
    let diffuse = Spectrum::from_fn(|nm| super::material_spec::interpolate(&diagonal, nm));
    let table = |lo: f64, li: f64| -> f64 {
        let (r, fr) = index(&m.emission_nm, lo);
        let (c, fc) = index(&m.excitation_nm, li);
        let at = |r: usize, c: usize| {
            let v = m.get(r, c);
            if m.emission_nm[r] > m.excitation_nm[c] {
                v.max(0.0)
            } else {
                0.0
            }
        };
        at(r, c) * (1.0 - fr) * (1.0 - fc)
            + at(r + 1, c) * fr * (1.0 - fc)
            + at(r, c + 1) * (1.0 - fr) * fc
            + at(r + 1, c + 1) * fr * fc
    };
    let mut phi = vec![0.0; GRID_LEN * GRID_LEN];
    for o in 0..GRID_LEN {
        let lo = spectra::grid_wavelength(o);
        for i in 0..o {
            let li = spectra::grid_wavelength(i);
            phi[o * GRID_LEN + i] = table(lo, li) / (std::f64::consts::PI * step);
        }
    }
    Layer {
        diffuse,
        lobe: DiffuseLobe::Lambert,
        fluorescence: Some(Arc::new(phi)),
        emission_anisotropy: 0.0,
        band_averages: OnceLock::new(),
    }
}

/// Lower index and fraction of x on an ascending grid, clamped to its range.
fn index(grid: &[f64], x: f64) -> (usize, f64) {
    let x = x.clamp(grid[0], grid[grid.len() - 1]);
    let step = grid[1] - grid[0];
    let i = (((x - grid[0]) / step).floor() as usize).min(grid.len() - 2);
    (i, (x - grid[i]) / step)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn direction(theta_deg: f64, phi_deg: f64) -> Vec3 {
        let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
        [t.sin() * p.cos(), t.sin() * p.sin(), t.cos()]
    }

    /// ∫ h(ω_o) cosθ_o dω_o by the midpoint rule in (cos θ, φ), fine enough for a GGX α ≥ 0.03
    /// highlight when the grid is dense near the mirror direction.
    fn hemisphere_integral(h: impl Fn(Vec3) -> f64) -> f64 {
        let (nt, np) = (400, 400);
        let mut total = 0.0;
        for a in 0..nt {
            let mu = (a as f64 + 0.5) / nt as f64; // cos θ_o
            let s = (1.0 - mu * mu).sqrt();
            for b in 0..np {
                let phi = 2.0 * PI * (b as f64 + 0.5) / np as f64;
                total += h([s * phi.cos(), s * phi.sin(), mu]) * mu;
            }
        }
        total * (1.0 / nt as f64) * (2.0 * PI / np as f64)
    }

    #[test]
    fn no_material_returns_more_energy_than_it_receives() {
        for name in LIBRARY {
            let m = by_name(name).unwrap();
            for theta_i in [0.0, 45.0, 75.0] {
                let wi = direction(theta_i, 0.0);
                for (layer, _) in m.layers() {
                    // Leave the coat's highlight to its own test; here: diffuse plus fluorescence.
                    for li in [380.0, 420.0, 460.0, 500.0, 560.0, 640.0] {
                        let reflected =
                            hemisphere_integral(|wo| m.angular_terms(layer, wi, wo).diffuse) * layer.diffuse.at(li);
                        let emission_angle = hemisphere_integral(|wo| m.angular_terms(layer, wi, wo).emission);
                        let emitted: f64 =
                            (0..GRID_LEN).map(|o| layer.kernel(spectra::grid_wavelength(o), li)).sum::<f64>()
                                * emission_angle;
                        let specular_albedo = m.coat.map_or(0.0, |c| hemisphere_integral(|wo| c.specular(wi, wo)));
                        let total = reflected + emitted + specular_albedo;
                        assert!(total <= 1.0 + 1e-3, "{name} at θ_i {theta_i}°, λ_i {li}: returns {total}");
                    }
                }
            }
        }
    }

    #[test]
    fn coat_highlight_conserves_energy() {
        let coat = Coat { ior: 1.5, alpha: 0.1 };
        for theta in [0.0, 30.0, 60.0] {
            let wi = direction(theta, 0.0);
            let albedo = hemisphere_integral(|wo| coat.specular(wi, wo));
            let fresnel = fresnel_dielectric(wi[2], 1.5);
            // GGX with Smith masking loses a little energy, never gains; close to F at low α.
            assert!(albedo <= fresnel * 1.02 && albedo >= fresnel * 0.85, "θ {theta}: {albedo} vs F {fresnel}");
        }
    }

    #[test]
    fn reflection_is_reciprocal() {
        for name in ["glossy_blue", "speckled", "fluorescent_yellow", "spectralon"] {
            let m = by_name(name).unwrap();
            for (layer, _) in m.layers() {
                for (a, b) in
                    [((10.0, 0.0), (50.0, 140.0)), ((70.0, 30.0), (20.0, 200.0)), ((35.0, 10.0), (36.0, 190.0))]
                {
                    let (wi, wo) = (direction(a.0, a.1), direction(b.0, b.1));
                    let forward = m.reflective(layer, wi, wo, 550.0);
                    let backward = m.reflective(layer, wo, wi, 550.0);
                    assert!(
                        (forward - backward).abs() <= 1e-12 * forward.abs().max(1.0),
                        "{name}: {forward} vs {backward}"
                    );
                }
            }
        }
    }

    #[test]
    fn energy_only_moves_to_longer_wavelengths() {
        let m = by_name("fluorescent_yellow").unwrap();
        let (wi, wo) = (direction(20.0, 0.0), direction(30.0, 180.0));
        assert_eq!(m.fluorescent(&m.base, wi, wo, 500.0, 520.0), 0.0);
        assert_eq!(m.fluorescent(&m.base, wi, wo, 500.0, 500.0), 0.0);
        assert!(m.fluorescent(&m.base, wi, wo, 540.0, 450.0) > 0.0);
        let bands = m.band_matrix(wi, wo);
        let (emission, excitation) = (spectra::emission_bands(), spectra::excitation_bands());
        for (o, lo) in emission.iter().enumerate() {
            for (i, li) in excitation.iter().enumerate() {
                if lo < li {
                    assert_eq!(bands[o][i], 0.0);
                }
            }
        }
        let fluorescent_yellow = bands[emission.iter().position(|&l| l == 540.0).unwrap()]
            [excitation.iter().position(|&l| l == 440.0).unwrap()];
        assert!(fluorescent_yellow > 1e-3, "yellow must reradiate blue into green: {fluorescent_yellow}");
    }

    #[test]
    fn band_matrix_matches_a_fine_quadrature_of_the_continuous_form() {
        let m = by_name("fluorescent_orange").unwrap();
        let (wi, wo) = (direction(25.0, 0.0), direction(40.0, 160.0));
        let bands = m.band_matrix(wi, wo);
        // Independent path: 0.1 nm rectangle rule over the same boxes.
        let fine = |lo: f64, li: f64| -> f64 {
            let (mut fl, n) = (0.0, 200);
            for a in 0..n {
                for b in 0..n {
                    let do_ = -10.0 + 20.0 * (a as f64 + 0.5) / n as f64;
                    let di = -10.0 + 20.0 * (b as f64 + 0.5) / n as f64;
                    fl += m.fluorescent(&m.base, wi, wo, lo + do_, li + di);
                }
            }
            fl * (20.0 / n as f64) * (20.0 / n as f64) / 20.0
        };
        let (emission, excitation) = (spectra::emission_bands(), spectra::excitation_bands());
        for (lo, li) in [(600.0, 480.0), (560.0, 500.0), (620.0, 440.0)] {
            let o = emission.iter().position(|&l| l == lo).unwrap();
            let i = excitation.iter().position(|&l| l == li).unwrap();
            let expected = fine(lo, li);
            assert!((bands[o][i] - expected).abs() <= 0.01 * expected, "({lo}, {li}): {} vs {expected}", bands[o][i]);
        }
    }

    #[test]
    fn measured_materials_follow_their_matrix() {
        let m = by_name("measured_textile_yellow").unwrap();
        // TEXTYELL's diagonal at 380 nm is 0.133453.
        assert!((m.base.diffuse.at(380.0) - 0.133453).abs() < 1e-9);
        assert!(m.base.kernel(540.0, 440.0) > 0.0);
        assert_eq!(m.base.kernel(440.0, 540.0), 0.0);
    }
}
