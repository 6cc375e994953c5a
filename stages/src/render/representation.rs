//! Material representations: what the renderer evaluates at a shading point.
//!
//! Every representation is a sum of angular coefficients times spectral maps,
//! R(ω_i, ω_o) = Σ_c a_c(ω_i, ω_o) M_c, with M_c a sparse 17×18 matrix (emission × excitation
//! bands). The angular coefficients come from the analytic model (coat highlight, diffuse and
//! emission factors: three per layer) or from the binned BRRDF (trilinear lookups). The paper's
//! reduced models are linear maps on R, so a reduced representation has the same form with
//! fewer coefficients:
//!
//! * `spectral`: reradiation folded onto the diagonal under an equal-energy illuminant,
//!   R'[o][o] = Σ_i R[o][i] (fluorescence becomes extra reflectance at its emission band);
//! * `rgbxrgb`: a 3×3 matrix over blue 380–480, green 500–580, red 600–720 nm band groups,
//!   M[a][b] = (1/|a|) Σ_{o∈a} Σ_{i∈b} R[o][i], applied to the group means of the light;
//! * `rgb`: that matrix folded onto its diagonal, rgb_a = Σ_b M[a][b];
//! * `restricted`: R with the excitation bands no light of the scene reaches removed (exact);
//! * `pca:<k>`: the binned BRRDF projected on its first k principal components over pairs
//!   (mean + k coefficient grids), the paper's basis used for rendering;
//! * `bispectral`: R itself.

use super::colour::{EMISSION_BANDS, EXCITATION_BANDS};
use super::light_spectra::{colour_group, LightBands};
use crate::acquisition::materials::{Material, Vec3};
use crate::acquisition::spectra::{self, Excitation};
use crate::linalg::principal_axes::{principal_axes, RowBlocks};
use crate::processing::binning::{self, Parameterization};
use crate::schema::brrdf::{BinnedBrrdf, HighlightLobe};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::sync::{Arc, OnceLock};

pub type Radiance = [f64; EMISSION_BANDS];
pub type Matrix = [[f64; EXCITATION_BANDS]; EMISSION_BANDS];

/// The kinds of representation, by their names in a pipeline file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Reduction {
    Bispectral,
    Restricted,
    Spectral,
    RgbXRgb,
    Rgb,
    Pca(usize),
}

pub const NAMES: &str = "bispectral, restricted, spectral, rgbxrgb, rgb, pca:<k>";

impl Reduction {
    pub fn parse(name: &str) -> Result<Reduction, String> {
        Ok(match name {
            "bispectral" => Reduction::Bispectral,
            "restricted" => Reduction::Restricted,
            "spectral" => Reduction::Spectral,
            "rgbxrgb" => Reduction::RgbXRgb,
            "rgb" => Reduction::Rgb,
            _ => match name.strip_prefix("pca:").and_then(|k| k.parse::<usize>().ok()) {
                Some(k) if (1..=spectra::all_pairs().len()).contains(&k) => Reduction::Pca(k),
                _ => return Err(format!("unknown representation `{name}`; use one of {NAMES} (k from 1 to 170)")),
            },
        })
    }

    pub fn name(&self) -> String {
        match self {
            Reduction::Bispectral => "bispectral".into(),
            Reduction::Restricted => "restricted".into(),
            Reduction::Spectral => "spectral".into(),
            Reduction::RgbXRgb => "rgbxrgb".into(),
            Reduction::Rgb => "rgb".into(),
            Reduction::Pca(k) => format!("pca:{k}"),
        }
    }
}

/// Index of an emission band's own wavelength among the excitation bands (they start 20 nm
/// lower, at 380 nm).
pub const fn diagonal(o: usize) -> usize {
    o + 1
}

/// Applies a (linear) reduction to a reradiation matrix. `excited` marks the excitation bands
/// the scene's lights reach. PCA is not a per-matrix map and leaves R unchanged here.
pub fn reduce(reduction: Reduction, r: &Matrix, excited: &[bool; EXCITATION_BANDS]) -> Matrix {
    let mut out = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
    let emission = spectra::emission_bands();
    let excitation = spectra::excitation_bands();
    let emission_group = |o: usize| colour_group(emission[o]);
    let excitation_group = |i: usize| colour_group(excitation[i]);
    let group_size = |g: usize, emitted: bool| {
        if emitted {
            (0..EMISSION_BANDS).filter(|&o| emission_group(o) == g).count()
        } else {
            (0..EXCITATION_BANDS).filter(|&i| excitation_group(i) == g).count()
        }
    };
    let rgb_matrix = || {
        let mut m = [[0.0; 3]; 3];
        for (o, row) in r.iter().enumerate() {
            for (i, v) in row.iter().enumerate() {
                m[emission_group(o)][excitation_group(i)] += v / group_size(emission_group(o), true) as f64;
            }
        }
        m
    };
    match reduction {
        Reduction::Bispectral | Reduction::Pca(_) => return *r,
        Reduction::Restricted => {
            for o in 0..EMISSION_BANDS {
                for i in 0..EXCITATION_BANDS {
                    out[o][i] = if excited[i] { r[o][i] } else { 0.0 };
                }
            }
        }
        Reduction::Spectral => {
            for o in 0..EMISSION_BANDS {
                out[o][diagonal(o)] = r[o].iter().sum();
            }
        }
        Reduction::RgbXRgb => {
            let m = rgb_matrix();
            for o in 0..EMISSION_BANDS {
                for i in 0..EXCITATION_BANDS {
                    let b = excitation_group(i);
                    out[o][i] = m[emission_group(o)][b] / group_size(b, false) as f64;
                }
            }
        }
        Reduction::Rgb => {
            let m = rgb_matrix();
            for o in 0..EMISSION_BANDS {
                let a = emission_group(o);
                let albedo: f64 = m[a].iter().sum();
                for i in (0..EXCITATION_BANDS).filter(|&i| excitation_group(i) == a) {
                    out[o][i] = albedo / group_size(a, false) as f64;
                }
            }
        }
    }
    out
}

/// A sparse spectral map M_c.
#[derive(Debug, Clone, PartialEq)]
pub struct SpectralMap {
    entries: Vec<(u8, u8, f64)>,
}

impl SpectralMap {
    pub fn from_dense(m: &Matrix) -> SpectralMap {
        let mut entries = vec![];
        for (o, row) in m.iter().enumerate() {
            for (i, &v) in row.iter().enumerate() {
                if v != 0.0 {
                    entries.push((o as u8, i as u8, v));
                }
            }
        }
        SpectralMap { entries }
    }

    pub fn is_zero(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn nonzeros(&self) -> usize {
        self.entries.len()
    }

    /// out += a · M · E. Entries are sorted by output band: each band's dot product is summed
    /// in a register and stored once (a store per entry would chain through memory).
    #[inline]
    fn apply(&self, a: f64, light: &LightBands, out: &mut Radiance) {
        let Some(&(first, _, _)) = self.entries.first() else { return };
        let (mut band, mut sum) = (first, 0.0);
        for &(o, i, v) in &self.entries {
            if o != band {
                out[band as usize] += a * sum;
                (band, sum) = (o, 0.0);
            }
            sum += v * light[i as usize];
        }
        out[band as usize] += a * sum;
    }

    fn add_to(&self, a: f64, matrix: &mut Matrix) {
        for &(o, i, v) in &self.entries {
            matrix[o as usize][i as usize] += a * v;
        }
    }
}

/// The mean over cells and the principal directions over pairs (unit vectors of length 170).
type PrincipalDirections = (Vec<f64>, Vec<Vec<f64>>);

/// A binned BRRDF laid out for rendering: the 170 pair values of each bin side by side.
#[derive(Debug, Clone)]
pub struct MeasuredBrrdf {
    pub parameterization: Parameterization,
    pub bins: usize,
    /// [cell][pair], pairs in `spectra::all_pairs` order.
    pub values: Arc<Vec<f32>>,
    pub material: Option<String>,
    /// The fitted highlight lobe the grid is a residual of (see `schema::brrdf`).
    pub highlight: Option<HighlightLobe>,
    /// Mean and principal directions over pairs, computed once on first use.
    principal: Arc<OnceLock<PrincipalDirections>>,
    /// Every cell's coefficients on the first principal components, when a caller asked for
    /// them up front (`prepare_components`): each `pca:k` takes its first k from here.
    projections: Arc<OnceLock<Projections>>,
}

/// [cell][component] coefficients on the first `components` principal directions.
#[derive(Debug)]
struct Projections {
    components: usize,
    values: Vec<f32>,
}

impl MeasuredBrrdf {
    pub fn from_binned(binned: &BinnedBrrdf) -> Result<MeasuredBrrdf, String> {
        let pairs = spectra::all_pairs();
        if binned.info.pairs != pairs {
            return Err(format!(
                "the binned BRRDF has {} pairs in another order; the renderer needs the 170 pairs of the \
                 measurement grid",
                binned.info.pairs.len()
            ));
        }
        let cells = binned.info.bins.pow(3);
        if binned.tensor.len() != cells * pairs.len() {
            return Err(format!(
                "brrdf.npy holds {} values; expected 170 × {}³",
                binned.tensor.len(),
                binned.info.bins
            ));
        }
        if let Some(k) = binned.tensor.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "brrdf.npy value {k} (pair {}, bin {}) is {}; the renderer needs finite values",
                k / cells,
                k % cells,
                binned.tensor[k]
            ));
        }
        let mut values = vec![0.0f32; binned.tensor.len()];
        for p in 0..pairs.len() {
            for cell in 0..cells {
                values[cell * pairs.len() + p] = binned.tensor[p * cells + cell];
            }
        }
        Ok(MeasuredBrrdf {
            parameterization: binned.info.parameterization,
            bins: binned.info.bins,
            values: Arc::new(values),
            material: binned.info.material.clone(),
            highlight: binned.info.highlight.clone(),
            principal: Arc::default(),
            projections: Arc::default(),
        })
    }

    /// The binned form of an analytic material: its area-averaged band matrix at every bin
    /// centre (what a noise-free, complete measurement would give). Bin centres below the horizon
    /// take the value at 0.5° elevation, as `resample`'s diffusion fill extends measured bins.
    pub fn from_material(material: &Material, bins: usize, parameterization: Parameterization) -> MeasuredBrrdf {
        let pairs = pair_positions();
        let analytic = Representation::analytic(material, Reduction::Bispectral, &[true; EXCITATION_BANDS])
            .expect("bispectral applies to every analytic material");
        let values: Vec<f32> = (0..bins.pow(3))
            .into_par_iter()
            .flat_map_iter(|cell| {
                let (wi, wo) = parameterization.directions(binning::bin_centre(cell, bins));
                let m = analytic.area_average_matrix(above_horizon(wi), above_horizon(wo));
                pairs.iter().map(move |&(o, i)| m[o][i] as f32).collect::<Vec<_>>()
            })
            .collect();
        MeasuredBrrdf {
            parameterization,
            bins,
            values: Arc::new(values),
            material: Some(material.name.clone()),
            highlight: None,
            principal: Arc::default(),
            projections: Arc::default(),
        }
    }

    /// Projects every cell on the first `components` principal directions once, so that the
    /// `pca:k` representations made after (up to that k) share the work instead of each
    /// projecting the grid again. Call it before fanning out: it blocks while it computes.
    pub fn prepare_components(&self, components: usize) {
        if components == 0 {
            return;
        }
        self.projections.get_or_init(|| {
            let (mean, directions) = self.principal.get_or_init(|| principal_directions(self));
            let basis = &directions[..components.min(directions.len())];
            Projections { components: basis.len(), values: project_cells(self, mean, basis) }
        });
    }
}

/// A direction lifted to at least 0.5° above the surface.
fn above_horizon(w: Vec3) -> Vec3 {
    let min_z = 0.5f64.to_radians().sin();
    if w[2] >= min_z {
        return w;
    }
    let horizontal = (w[0] * w[0] + w[1] * w[1]).sqrt().max(1e-12);
    let scale = (1.0 - min_z * min_z).sqrt() / horizontal;
    [w[0] * scale, w[1] * scale, min_z]
}

/// (emission index, excitation index) of each of the 170 pairs.
pub fn pair_positions() -> Vec<(usize, usize)> {
    let emission = spectra::emission_bands();
    let excitation = spectra::excitation_bands();
    spectra::all_pairs()
        .iter()
        .map(|p| {
            let Excitation::Band(li) = p.excitation else { unreachable!("the pair grid has band excitations") };
            (emission.iter().position(|&e| e == p.emission).unwrap(), excitation.iter().position(|&e| e == li).unwrap())
        })
        .collect()
}

fn unit_matrix(o: usize, i: usize) -> Matrix {
    let mut m = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
    m[o][i] = 1.0;
    m
}

#[derive(Debug, Clone)]
enum Angular {
    /// Three coefficients per layer: coat highlight, diffuse, emission factors.
    Analytic(Arc<Material>),
    /// `coefficients` trilinear grids, interleaved per cell, and with a fitted highlight lobe one
    /// more coefficient, the lobe's shape (its map is the last of `maps[0]`).
    Grid {
        parameterization: Parameterization,
        bins: usize,
        coefficients: usize,
        values: Arc<Vec<f32>>,
        lobe: Option<Arc<HighlightLobe>>,
    },
}

/// Maps contracted with one fixed light spectrum.
#[derive(Debug, Clone)]
enum Lit {
    /// Per grid cell the emission bands it reflects: a lookup blends 18 values per corner
    /// instead of every coefficient (170 for the bispectral grid); and the highlight lobe's map
    /// applied to the light, if there is a lobe.
    Grid(Arc<Vec<f32>>, Option<Radiance>),
    /// Per layer and coefficient, M_c·E: 18 values instead of the map's entries (up to 17 × 18).
    /// The same sums as `SpectralMap::apply`, so the result is bit-identical.
    Analytic(Vec<Vec<Radiance>>),
}

/// Light arriving at a surface point from one direction: the light's slot (which picks its
/// contracted maps), the local direction ω_i, the light's bands, and the estimator's weight
/// (cosθ_i over the sampling density, times the power heuristic's share).
#[derive(Debug, Clone, Copy)]
pub struct Incoming<'a> {
    pub slot: usize,
    pub wi: Vec3,
    pub light: &'a LightBands,
    pub weight: f64,
}

/// A lookup's direction-dependent part (`Representation::angular_weights`).
#[derive(Debug, Clone, Copy)]
pub enum AngularWeights {
    /// A direction below the horizon: nothing is reflected.
    Below,
    Grid {
        corners: [(usize, f64); 8],
        lobe: Option<f64>,
    },
    Analytic {
        layer: usize,
        terms: [f64; 3],
    },
}

/// How the renderer importance-samples the material: a mixture of a cosine lobe and, with
/// probability `glossy_fraction`, a GGX lobe of roughness `alpha` around the normal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lobe {
    pub glossy_fraction: f64,
    pub alpha: f64,
}

#[derive(Debug, Clone)]
pub struct Representation {
    pub reduction: Reduction,
    angular: Angular,
    /// maps[layer][coefficient].
    maps: Vec<Vec<SpectralMap>>,
    /// `maps[0]` as one table (grids only).
    contraction: Contraction,
    /// By light slot (see `Scene::fixed_light_spectra`), the maps already contracted with that
    /// light's spectrum.
    lit: Vec<Option<Lit>>,
    pub lobe: Lobe,
}

impl Representation {
    pub fn analytic(
        material: &Material,
        reduction: Reduction,
        excited: &[bool; EXCITATION_BANDS],
    ) -> Result<Representation, String> {
        Representation::analytic_shared(&Arc::new(material.clone()), reduction, excited)
    }

    /// `analytic` of a shared material: representations of one `Arc` share their angular
    /// terms in a fused render (`same_angular`).
    pub fn analytic_shared(
        material: &Arc<Material>,
        reduction: Reduction,
        excited: &[bool; EXCITATION_BANDS],
    ) -> Result<Representation, String> {
        if let Reduction::Pca(_) = reduction {
            return Err(format!(
                "`{}` needs a measured (binned) material; `{}` is analytic",
                reduction.name(),
                material.name
            ));
        }
        let mut layers = vec![&material.base];
        if let Some(s) = &material.speckles {
            layers.push(&s.layer);
        }
        let emission = spectra::emission_bands();
        let excitation = spectra::excitation_bands();
        let maps = layers
            .iter()
            .map(|layer| {
                let mut highlight = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
                let mut diffuse = highlight;
                let mut fluorescence = highlight;
                for (o, &lo) in emission.iter().enumerate() {
                    highlight[o][diagonal(o)] = 1.0;
                    diffuse[o][diagonal(o)] = layer.band_reflectance(lo);
                    for (i, &li) in excitation.iter().enumerate().filter(|(_, &li)| li <= lo) {
                        fluorescence[o][i] = layer.band_kernel(lo, li);
                    }
                }
                [highlight, diffuse, fluorescence]
                    .iter()
                    .map(|m| SpectralMap::from_dense(&reduce(reduction, m, excited)))
                    .collect()
            })
            .collect();
        let lobe = match material.coat {
            Some(coat) => Lobe { glossy_fraction: 0.5, alpha: coat.alpha.max(0.005) },
            None => Lobe { glossy_fraction: 0.0, alpha: 1.0 },
        };
        let angular = Angular::Analytic(Arc::clone(material));
        Ok(Representation { reduction, angular, maps, contraction: Contraction::default(), lit: vec![], lobe })
    }

    pub fn measured(
        brrdf: &MeasuredBrrdf,
        reduction: Reduction,
        excited: &[bool; EXCITATION_BANDS],
        lobe: Lobe,
    ) -> Representation {
        let pairs = pair_positions();
        let cells = brrdf.bins.pow(3);
        let (maps, values) = match reduction {
            Reduction::Pca(k) => principal_components(brrdf, k),
            _ => {
                // Pairs whose reduced maps are identical share one summed grid.
                let mut groups: BTreeMap<Vec<u64>, (SpectralMap, Vec<usize>)> = BTreeMap::new();
                for (p, &(o, i)) in pairs.iter().enumerate() {
                    let reduced = reduce(reduction, &unit_matrix(o, i), excited);
                    let map = SpectralMap::from_dense(&reduced);
                    if map.is_zero() {
                        continue;
                    }
                    let key = reduced.iter().flatten().map(|v| v.to_bits()).collect();
                    groups.entry(key).or_insert_with(|| (map, vec![])).1.push(p);
                }
                let groups: Vec<(SpectralMap, Vec<usize>)> = groups.into_values().collect();
                let mut values = vec![0.0f32; cells * groups.len()];
                // Cells are independent: in parallel, each written by one thread.
                let rows = brrdf.values.par_chunks(pairs.len());
                values.par_chunks_mut(groups.len().max(1)).zip(rows).for_each(|(out, row)| {
                    for (v, (_, members)) in out.iter_mut().zip(&groups) {
                        *v = members.iter().map(|&p| row[p] as f64).sum::<f64>() as f32;
                    }
                });
                (groups.into_iter().map(|(m, _)| m).collect(), values)
            }
        };
        let coefficients = maps.len();
        let mut maps = maps;
        if let Some(highlight) = &brrdf.highlight {
            let mut m = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
            for (p, &(o, i)) in pairs.iter().enumerate() {
                m[o][i] += highlight.scale.get(p).copied().unwrap_or(0.0);
            }
            maps.push(SpectralMap::from_dense(&reduce(reduction, &m, excited)));
        }
        Representation {
            reduction,
            angular: Angular::Grid {
                parameterization: brrdf.parameterization,
                bins: brrdf.bins,
                coefficients,
                values: Arc::new(values),
                lobe: brrdf.highlight.clone().map(Arc::new),
            },
            contraction: Contraction::new(&maps),
            maps: vec![maps],
            lit: vec![],
            lobe,
        }
    }

    pub fn name(&self) -> String {
        self.reduction.name()
    }

    /// Angular coefficients evaluated per shading evaluation.
    pub fn coefficients(&self) -> usize {
        self.maps[0].len()
    }

    /// A deterministic cost model (operations per evaluation): 8 gathers per grid coefficient
    /// or ~40 for the analytic angular terms, plus one multiply–add per map entry.
    pub fn cost(&self) -> f64 {
        let angular = match &self.angular {
            Angular::Analytic(_) => 40.0,
            Angular::Grid { coefficients, .. } => 8.0 * *coefficients as f64,
        };
        angular + self.maps[0].iter().map(|m| m.nonzeros() as f64).sum::<f64>()
    }

    /// Calls `visit(layer, coefficient, a_c)` for every nonzero coefficient at a direction pair.
    #[inline]
    fn coefficients_at(&self, surface_point: Vec3, wi: Vec3, wo: Vec3, mut visit: impl FnMut(usize, usize, f64)) {
        if wi[2] <= 0.0 || wo[2] <= 0.0 {
            return;
        }
        match &self.angular {
            Angular::Analytic(_) => {
                let AngularWeights::Analytic { layer, terms } = self.angular_weights(surface_point, wi, wo) else {
                    return;
                };
                for (c, a) in terms.into_iter().enumerate() {
                    if a != 0.0 {
                        visit(layer, c, a);
                    }
                }
            }
            Angular::Grid { parameterization, bins, coefficients, values, lobe } => {
                let mut a = [0.0f64; 172];
                let a = grid_coefficients(*parameterization, *bins, &values[..], wi, wo, &mut a[..*coefficients]);
                for (c, &value) in a.iter().enumerate() {
                    if value != 0.0 {
                        visit(0, c, value);
                    }
                }
                if let Some(lobe) = lobe {
                    visit(0, *coefficients, lobe.shape(wi, wo));
                }
            }
        }
    }

    /// The representation with its maps contracted, once per render, with every light whose
    /// spectrum is fixed (`spectra` by light slot; None where the light has no single spectrum).
    pub fn lit_by(mut self, spectra: &[Option<LightBands>]) -> Representation {
        let contract = |light: &LightBands| match &self.angular {
            Angular::Grid { coefficients, values, lobe, .. } => {
                // Each band's sum over the light depends on the coefficient alone: taken once,
                // then weighted per cell as `Contraction::apply` weights it (the same result).
                let runs = BandRuns::of(&self.contraction.band_sums(light), *coefficients);
                let mut table = vec![0.0f32; values.len() / coefficients * EMISSION_BANDS];
                table.par_chunks_mut(EMISSION_BANDS).zip(values.par_chunks(*coefficients)).for_each(|(cell, row)| {
                    let mut out = [0.0; EMISSION_BANDS];
                    runs.add(row, &mut out);
                    cell.iter_mut().zip(out).for_each(|(t, v)| *t = v as f32);
                });
                let lobe = lobe.as_ref().map(|_| {
                    let mut out = [0.0; EMISSION_BANDS];
                    self.maps[0][*coefficients].apply(1.0, light, &mut out);
                    out
                });
                Lit::Grid(Arc::new(table), lobe)
            }
            Angular::Analytic(_) => {
                let contract_map = |map: &SpectralMap| {
                    let mut out = [0.0; EMISSION_BANDS];
                    map.apply(1.0, light, &mut out);
                    out
                };
                Lit::Analytic(self.maps.iter().map(|layer| layer.iter().map(contract_map).collect()).collect())
            }
        };
        self.lit = spectra.iter().map(|s| s.as_ref().map(contract)).collect();
        self
    }

    /// `reflect` for light arriving as `incoming`: from the maps contracted with its light where
    /// there are some.
    #[inline]
    pub fn reflect_from(&self, incoming: &Incoming, surface_point: Vec3, wo: Vec3, out: &mut Radiance) {
        if matches!(self.lit.get(incoming.slot), Some(Some(_))) {
            let angular = self.angular_weights(surface_point, incoming.wi, wo);
            self.reflect_weighted(&angular, incoming, surface_point, wo, out);
        } else {
            self.reflect(surface_point, incoming.wi, wo, incoming.light, incoming.weight, out);
        }
    }

    /// Whether two representations look up the same angular weights at every direction pair
    /// (the same grid geometry and highlight lobe, or the same analytic material): one
    /// `angular_weights` then serves both.
    pub fn same_angular(&self, other: &Representation) -> bool {
        match (&self.angular, &other.angular) {
            (Angular::Analytic(a), Angular::Analytic(b)) => Arc::ptr_eq(a, b),
            (
                Angular::Grid { parameterization: pa, bins: ba, lobe: la, .. },
                Angular::Grid { parameterization: pb, bins: bb, lobe: lb, .. },
            ) => pa == pb && ba == bb && la == lb,
            _ => false,
        }
    }

    /// What a lookup at a direction pair computes before it touches the maps: the grid's
    /// corners and the highlight lobe's shape, or the analytic layer and angular terms.
    #[inline]
    pub fn angular_weights(&self, surface_point: Vec3, wi: Vec3, wo: Vec3) -> AngularWeights {
        if wi[2] <= 0.0 || wo[2] <= 0.0 {
            return AngularWeights::Below;
        }
        match &self.angular {
            Angular::Grid { parameterization, bins, lobe, .. } => AngularWeights::Grid {
                corners: binning::trilinear_corners(*bins, parameterization.coordinates(wi, wo)),
                lobe: lobe.as_ref().map(|lobe| lobe.shape(wi, wo)),
            },
            Angular::Analytic(material) => {
                let layer = material.layer_at(surface_point);
                let terms = material.angular_terms(layer, wi, wo);
                AngularWeights::Analytic {
                    layer: usize::from(!std::ptr::eq(layer, &material.base)),
                    terms: [terms.specular, terms.diffuse, terms.emission],
                }
            }
        }
    }

    /// `reflect_from` with the angular weights already looked up (by this representation or
    /// one with `same_angular`).
    #[inline(always)]
    pub fn reflect_weighted(
        &self,
        angular: &AngularWeights,
        incoming: &Incoming,
        surface_point: Vec3,
        wo: Vec3,
        out: &mut Radiance,
    ) {
        let &Incoming { slot, wi, light, weight } = incoming;
        match (angular, self.lit.get(slot)) {
            (AngularWeights::Below, _) => {}
            (AngularWeights::Grid { corners, lobe }, Some(Some(Lit::Grid(table, lit_lobe)))) => {
                if let (Some(shape), Some(lit)) = (lobe, lit_lobe) {
                    let scale = weight * shape;
                    for (o, &v) in out.iter_mut().zip(lit) {
                        *o += scale * v;
                    }
                }
                // Accumulated in a copy the compiler can keep in registers, then stored once.
                let mut sum = *out;
                for &(cell, w) in corners {
                    if w == 0.0 {
                        continue;
                    }
                    let row: &[f32; EMISSION_BANDS] =
                        table[cell * EMISSION_BANDS..(cell + 1) * EMISSION_BANDS].try_into().expect("17 bands");
                    add_scaled_row(&mut sum, weight * w, row);
                }
                *out = sum;
            }
            (AngularWeights::Analytic { layer, terms }, Some(Some(Lit::Analytic(contracted)))) => {
                for (c, &a) in terms.iter().enumerate() {
                    if a != 0.0 {
                        let scale = weight * a;
                        for (o, &k) in out.iter_mut().zip(&contracted[*layer][c]) {
                            *o += scale * k;
                        }
                    }
                }
            }
            _ => self.reflect(surface_point, wi, wo, light, weight, out),
        }
    }

    /// Asks the CPU to fetch the table rows `reflect_weighted` will read for `incoming`, so
    /// that a sample's scattered rows load while the sample before it is shaded (most of a
    /// grid representation's shading time is waiting for them).
    #[inline(always)]
    pub fn prefetch_weighted(&self, angular: &AngularWeights, incoming: &Incoming) {
        let (AngularWeights::Grid { corners, .. }, Some(Some(Lit::Grid(table, _)))) =
            (angular, self.lit.get(incoming.slot))
        else {
            return;
        };
        for &(cell, w) in corners {
            if w != 0.0 {
                // A row is 68 bytes: its first and its last value cover both lines it can span.
                let row = table.as_ptr().wrapping_add(cell * EMISSION_BANDS);
                prefetch(row);
                prefetch(row.wrapping_add(EMISSION_BANDS - 1));
            }
        }
    }

    /// out += weight · R(ω_i, ω_o) · E.
    #[inline]
    pub fn reflect(
        &self,
        surface_point: Vec3,
        wi: Vec3,
        wo: Vec3,
        light: &LightBands,
        weight: f64,
        out: &mut Radiance,
    ) {
        match &self.angular {
            Angular::Grid { parameterization, bins, coefficients, values, lobe } => {
                if wi[2] <= 0.0 || wo[2] <= 0.0 {
                    return;
                }
                let mut a = [0.0f64; 172];
                grid_coefficients(*parameterization, *bins, &values[..], wi, wo, &mut a[..*coefficients]);
                let used = match lobe {
                    Some(lobe) => {
                        a[*coefficients] = lobe.shape(wi, wo);
                        *coefficients + 1
                    }
                    None => *coefficients,
                };
                self.contraction.apply(&a[..used], weight, light, out);
            }
            Angular::Analytic(_) => self.coefficients_at(surface_point, wi, wo, |layer, c, a| {
                self.maps[layer][c].apply(weight * a, light, out)
            }),
        }
    }

    /// R(ω_i, ω_o) averaged over the surface's layers by area (an analytic speckled material's
    /// base and speckles; otherwise the same as `matrix`).
    pub fn area_average_matrix(&self, wi: Vec3, wo: Vec3) -> Matrix {
        let Angular::Analytic(material) = &self.angular else { return self.matrix([0.0, 0.0, 1.0], wi, wo) };
        let mut m = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
        if wi[2] <= 0.0 || wo[2] <= 0.0 {
            return m;
        }
        for (index, (layer, share)) in material.layers().into_iter().enumerate() {
            let terms = material.angular_terms(layer, wi, wo);
            for (c, a) in [terms.specular, terms.diffuse, terms.emission].into_iter().enumerate() {
                self.maps[index][c].add_to(share * a, &mut m);
            }
        }
        m
    }

    /// The full reradiation matrix R(ω_i, ω_o) of this representation, sr⁻¹.
    pub fn matrix(&self, surface_point: Vec3, wi: Vec3, wo: Vec3) -> Matrix {
        let mut m = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
        self.coefficients_at(surface_point, wi, wo, |layer, c, a| self.maps[layer][c].add_to(a, &mut m));
        m
    }
}

/// out += scale · row, band by band (all but the last band as one vector loop of 16, then the
/// last).
#[inline(always)]
fn add_scaled_row(out: &mut Radiance, scale: f64, row: &[f32; EMISSION_BANDS]) {
    const HEAD: usize = EMISSION_BANDS - 1;
    let (head, last) = out.split_at_mut(HEAD);
    for (o, &v) in head.iter_mut().zip(&row[..HEAD]) {
        *o += scale * v as f64;
    }
    last[0] += scale * row[HEAD] as f64;
}

/// A hint to load the cache line holding `address`; it never faults, whatever the address.
#[inline(always)]
fn prefetch(address: *const f32) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: a prefetch reads nothing the program sees and cannot fault (SSE is baseline on
    // x86-64).
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(address.cast());
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = address;
}

/// A grid's coefficients at a direction pair: the trilinear blend of its 8 corner cells.
#[inline]
fn grid_coefficients<'a>(
    parameterization: Parameterization,
    bins: usize,
    values: &[f32],
    wi: Vec3,
    wo: Vec3,
    a: &'a mut [f64],
) -> &'a [f64] {
    let coefficients = a.len();
    for (cell, weight) in binning::trilinear_corners(bins, parameterization.coordinates(wi, wo)) {
        if weight == 0.0 {
            continue;
        }
        let row = &values[cell * coefficients..(cell + 1) * coefficients];
        for (acc, &v) in a.iter_mut().zip(row) {
            *acc += weight * v as f64;
        }
    }
    a
}

/// A grid's contraction with one light, per coefficient: the sums of its output bands, in runs
/// of consecutive bands. A principal component or an RGB map reaches all 17 emission bands from
/// each coefficient, so a cell's contraction becomes a few loops over contiguous bands instead
/// of an indexed update per band (the UV render's contractions: 10 % → 6 % of its samples in
/// `perf`). Per output band the additions come in `Contraction::apply`'s order, so the sums
/// are its bits (unit test `band_runs_give_the_contractions_bits`).
struct BandRuns {
    /// (coefficient, first output band, bands, start in `sums`).
    runs: Vec<(usize, usize, usize, usize)>,
    sums: Vec<f64>,
}

impl BandRuns {
    /// From `Contraction::band_sums` (ordered by coefficient), the coefficients a cell has.
    fn of(band_sums: &[(u16, u8, f64)], coefficients: usize) -> BandRuns {
        let mut table = BandRuns { runs: vec![], sums: vec![] };
        for &(c, o, sum) in band_sums.iter().filter(|(c, ..)| (*c as usize) < coefficients) {
            let (c, o) = (c as usize, o as usize);
            match table.runs.last_mut() {
                Some(run) if run.0 == c && run.1 + run.2 == o => run.2 += 1,
                _ => table.runs.push((c, o, 1, table.sums.len())),
            }
            table.sums.push(sum);
        }
        table
    }

    /// out += Σ_c row_c · sums_c (coefficients that are exactly 0 skipped, as `apply` skips them).
    #[inline]
    fn add(&self, row: &[f32], out: &mut Radiance) {
        for &(c, first, bands, start) in &self.runs {
            let coefficient = row[c] as f64;
            if coefficient == 0.0 {
                continue;
            }
            let sums = &self.sums[start..start + bands];
            for (value, sum) in out[first..first + bands].iter_mut().zip(sums) {
                *value += coefficient * sum;
            }
        }
    }
}

/// Every map of a grid in one table, so that its coefficients (170 for the bispectral grid)
/// contract with a light in one loop rather than one call each: per coefficient and output band
/// a run of (input band, value) entries. The operations are `SpectralMap::apply`'s, in its order.
#[derive(Debug, Clone, Default)]
struct Contraction {
    /// (coefficient, output band, entries start, entries end).
    bands: Vec<(u16, u8, u32, u32)>,
    entries: Vec<(u8, f64)>,
}

impl Contraction {
    fn new(maps: &[SpectralMap]) -> Contraction {
        let mut table = Contraction::default();
        for (c, map) in maps.iter().enumerate() {
            for &(o, i, v) in &map.entries {
                let at = table.entries.len() as u32;
                match table.bands.last_mut() {
                    Some(band) if band.0 == c as u16 && band.1 == o => band.3 = at + 1,
                    _ => table.bands.push((c as u16, o, at, at + 1)),
                }
                table.entries.push((i, v));
            }
        }
        table
    }

    /// Per (coefficient, output band), in `apply`'s order, Σ_i M_c[o][i] · E_i.
    fn band_sums(&self, light: &LightBands) -> Vec<(u16, u8, f64)> {
        self.bands
            .iter()
            .map(|&(c, o, start, end)| {
                let mut sum = 0.0;
                for &(i, v) in &self.entries[start as usize..end as usize] {
                    sum += v * light[i as usize];
                }
                (c, o, sum)
            })
            .collect()
    }

    /// out += weight · Σ_c a_c · M_c · E (coefficients that are exactly 0 skipped, as
    /// `coefficients_at` skips them); the maps past `a`'s length (a highlight lobe's, when only
    /// the grid's coefficients are given) are left out.
    #[inline]
    fn apply(&self, a: &[f64], weight: f64, light: &LightBands, out: &mut Radiance) {
        for &(c, o, start, end) in &self.bands {
            let Some(&coefficient) = a.get(c as usize) else { break };
            if coefficient == 0.0 {
                continue;
            }
            let mut sum = 0.0;
            for &(i, v) in &self.entries[start as usize..end as usize] {
                sum += v * light[i as usize];
            }
            out[o as usize] += weight * coefficient * sum;
        }
    }
}

/// Mean and every principal direction over pairs of the binned values (the mean-subtracted
/// cells × pairs matrix, decomposed by `principal_axes` block by block: the matrix and an SVD's
/// workspace, 1.1 GB of address space at 32³, are never allocated); empty directions if the
/// decomposition fails.
fn principal_directions(brrdf: &MeasuredBrrdf) -> PrincipalDirections {
    let n = spectra::all_pairs().len();
    let cells = brrdf.bins.pow(3);
    let row = |cell: usize| &brrdf.values[cell * n..(cell + 1) * n];
    let mean: Vec<f64> = (0..n).map(|p| (0..cells).map(|c| row(c)[p] as f64).sum::<f64>() / cells as f64).collect();
    let centred = CentredCells { values: &brrdf.values, mean: &mean };
    let directions = match principal_axes(&centred) {
        Ok(axes) => (0..n.min(cells)).map(|j| (0..n).map(|p| axes.axes[(p, j)]).collect()).collect(),
        Err(_) => vec![],
    };
    (mean, directions)
}

/// The binned values as a cells × pairs matrix, mean subtracted, read block by block.
struct CentredCells<'a> {
    values: &'a [f32],
    mean: &'a [f64],
}

impl RowBlocks for CentredCells<'_> {
    fn rows(&self) -> usize {
        self.values.len() / self.mean.len()
    }
    fn columns(&self) -> usize {
        self.mean.len()
    }
    fn fill(&self, start: usize, mut block: faer::MatMut<'_, f64>) {
        // The cells are rows of pairs and the block is column-major: a tile of rows at a time,
        // column by column, so that both sides stay in cache (row by row, each write strode a
        // column's length and the fill took 6 % of the UV render).
        const TILE: usize = 64;
        let n = self.mean.len();
        for first in (0..block.nrows()).step_by(TILE) {
            let rows = first..(first + TILE).min(block.nrows());
            for (p, &mean) in self.mean.iter().enumerate() {
                for i in rows.clone() {
                    block[(i, p)] = self.values[(start + i) * n + p] as f64 - mean;
                }
            }
        }
    }
}

/// Mean + k principal components: a constant grid with the mean's map, and k coefficient grids.
fn principal_components(brrdf: &MeasuredBrrdf, k: usize) -> (Vec<SpectralMap>, Vec<f32>) {
    let pairs = pair_positions();
    let cells = brrdf.bins.pow(3);
    let (mean, directions) = brrdf.principal.get_or_init(|| principal_directions(brrdf));
    let basis = &directions[..k.min(directions.len())];
    let to_map = |weights: &[f64]| {
        let mut m = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
        for (p, &(o, i)) in pairs.iter().enumerate() {
            m[o][i] = weights[p];
        }
        SpectralMap::from_dense(&m)
    };
    let mut maps = vec![to_map(mean)];
    maps.extend(basis.iter().map(|b| to_map(b)));
    let width = maps.len();
    let mut values = vec![0.0f32; cells * width];
    let owned;
    let (stride, coefficients) = match brrdf.projections.get() {
        Some(p) if p.components >= basis.len() => (p.components, &p.values[..]),
        _ => {
            owned = project_cells(brrdf, mean, basis);
            (basis.len(), &owned[..])
        }
    };
    // Cells are independent: in parallel, each written by one thread.
    values.par_chunks_mut(width).enumerate().for_each(|(cell, out)| {
        out[0] = 1.0;
        out[1..].copy_from_slice(&coefficients[cell * stride..cell * stride + width - 1]);
    });
    (maps, values)
}

/// [cell][j]: each cell's mean-subtracted values on each direction of `basis`.
fn project_cells(brrdf: &MeasuredBrrdf, mean: &[f64], basis: &[Vec<f64>]) -> Vec<f32> {
    let n = mean.len();
    let cells = brrdf.bins.pow(3);
    let mut values = vec![0.0f32; cells * basis.len()];
    if basis.is_empty() {
        return values;
    }
    // Cells are independent: in parallel, each written by one thread.
    values.par_chunks_mut(basis.len()).enumerate().for_each(|(cell, out)| {
        let row = &brrdf.values[cell * n..(cell + 1) * n];
        for (v, b) in out.iter_mut().zip(basis) {
            *v = (0..n).map(|p| (row[p] as f64 - mean[p]) * b[p]).sum::<f64>() as f32;
        }
    });
    values
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::materials;

    fn direction(theta_deg: f64, phi_deg: f64) -> Vec3 {
        let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
        [t.sin() * p.cos(), t.sin() * p.sin(), t.cos()]
    }

    const ALL: [bool; EXCITATION_BANDS] = [true; EXCITATION_BANDS];

    #[test]
    fn band_runs_give_the_contractions_bits() {
        // Maps of every shape a grid has: dense (a principal component), one band (a bispectral
        // pair), bands with gaps and repeats, an empty one, and one past the cell's coefficients
        // (a highlight lobe's), which must be left out.
        let mut dense = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
        let mut gappy = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
        for o in 0..EMISSION_BANDS {
            for i in 0..EXCITATION_BANDS {
                dense[o][i] = ((o * 7 + i * 3) % 11) as f64 / 7.0 - 0.6;
                if o % 3 != 1 && i <= o + 1 {
                    gappy[o][i] = 0.1 + (o * i) as f64 / 97.0;
                }
            }
        }
        let maps =
            [dense, unit_matrix(4, 2), gappy, [[0.0; EXCITATION_BANDS]; EMISSION_BANDS], unit_matrix(16, 17), dense]
                .map(|m| SpectralMap::from_dense(&m));
        let contraction = Contraction::new(&maps);
        let light: LightBands = std::array::from_fn(|i| 0.3 + (i as f64 * 0.77).sin().abs());
        let runs = BandRuns::of(&contraction.band_sums(&light), 5);
        for row in [[0.7f32, -1.3, 2.5e-3, 4.0, 0.0], [0.0, 1.0, 0.0, 0.0, 3.3e7], [1.1, 0.2, -0.9, 0.0, -2.2]] {
            let (mut expected, mut got) = ([0.0; EMISSION_BANDS], [0.0; EMISSION_BANDS]);
            let a: Vec<f64> = row.iter().map(|&v| v as f64).collect();
            contraction.apply(&a, 1.0, &light, &mut expected);
            runs.add(&row, &mut got);
            assert_eq!(got.map(f64::to_bits), expected.map(f64::to_bits), "{row:?}");
            assert!(expected.iter().any(|&v| v != 0.0));
        }
    }

    #[test]
    fn analytic_factorisation_equals_the_band_matrix() {
        for name in ["fluorescent_yellow", "speckled", "white_paper", "measured_textile_yellow"] {
            let material = materials::by_name(name).unwrap();
            let rep = Representation::analytic(&material, Reduction::Bispectral, &ALL).unwrap();
            for (wi, wo, point) in [
                (direction(30.0, 0.0), direction(20.0, 180.0), [0.0, 0.0, 1.0]),
                (direction(60.0, 40.0), direction(5.0, 10.0), [0.3, 0.5, 0.812]),
            ] {
                for (expected, got) in [
                    (material.band_matrix_at(point, wi, wo), rep.matrix(point, wi, wo)),
                    (material.band_matrix(wi, wo), rep.area_average_matrix(wi, wo)),
                ] {
                    for o in 0..EMISSION_BANDS {
                        for i in 0..EXCITATION_BANDS {
                            let tolerance = 1e-9 * (1.0 + expected[o][i].abs());
                            assert!((got[o][i] - expected[o][i]).abs() < tolerance, "{name} [{o}][{i}]");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn reductions_keep_what_they_promise() {
        let m =
            materials::by_name("fluorescent_yellow").unwrap().band_matrix(direction(20.0, 0.0), direction(30.0, 180.0));
        let r: Matrix = std::array::from_fn(|o| std::array::from_fn(|i| m[o][i]));
        // Under an equal-energy light every reduction gives the same output per colour group,
        // and the spectral one the same output per band.
        let flat = [1.0; EXCITATION_BANDS];
        let out = |m: &Matrix, e: &[f64; EXCITATION_BANDS]| -> Radiance {
            std::array::from_fn(|o| (0..EXCITATION_BANDS).map(|i| m[o][i] * e[i]).sum())
        };
        let exact = out(&r, &flat);
        let spectral = out(&reduce(Reduction::Spectral, &r, &ALL), &flat);
        for o in 0..EMISSION_BANDS {
            assert!((spectral[o] - exact[o]).abs() < 1e-12);
        }
        let group_mean = |l: &Radiance, g: usize| {
            let members: Vec<usize> =
                (0..EMISSION_BANDS).filter(|&o| colour_group(spectra::emission_bands()[o]) == g).collect();
            members.iter().map(|&o| l[o]).sum::<f64>() / members.len() as f64
        };
        for reduction in [Reduction::RgbXRgb, Reduction::Rgb] {
            let reduced = out(&reduce(reduction, &r, &ALL), &flat);
            for g in 0..3 {
                assert!((group_mean(&reduced, g) - group_mean(&exact, g)).abs() < 1e-12, "{reduction:?} {g}");
            }
        }
        // Under blue light only, the spectral model loses the fluorescence entirely; RGB×RGB keeps
        // the blue → green transfer.
        let blue: [f64; EXCITATION_BANDS] = std::array::from_fn(|i| f64::from(u8::from((3..5).contains(&i))));
        let green = |l: &Radiance| group_mean(l, 1);
        assert!(green(&out(&r, &blue)) > 0.01);
        assert_eq!(green(&out(&reduce(Reduction::Spectral, &r, &ALL), &blue)), 0.0);
        assert!(green(&out(&reduce(Reduction::RgbXRgb, &r, &ALL), &blue)) > 0.005);
        // Restricting to the excited bands is exact for that light.
        let excited: [bool; EXCITATION_BANDS] = std::array::from_fn(|i| blue[i] > 0.0);
        assert_eq!(out(&reduce(Reduction::Restricted, &r, &excited), &blue), out(&r, &blue));
    }

    #[test]
    fn a_fitted_highlight_lobe_adds_the_same_through_every_evaluation_path() {
        let material = materials::by_name("fluorescent_yellow").unwrap();
        let mut brrdf = MeasuredBrrdf::from_material(&material, 8, Parameterization::Rusinkiewicz);
        let coat = crate::acquisition::materials::Coat { ior: 1.5, alpha: 0.03 };
        let pairs = pair_positions();
        let scale: Vec<f64> =
            pairs.iter().map(|&(o, i)| if i == diagonal(o) { 0.9 + 0.01 * o as f64 } else { 0.0 }).collect();
        let without =
            Representation::measured(&brrdf, Reduction::Bispectral, &ALL, Lobe { glossy_fraction: 0.5, alpha: 0.03 });
        brrdf.highlight =
            Some(HighlightLobe { alpha: coat.alpha, ior: coat.ior, scale: scale.clone(), distribution: vec![] });
        let with =
            Representation::measured(&brrdf, Reduction::Bispectral, &ALL, Lobe { glossy_fraction: 0.5, alpha: 0.03 });
        // Near the peak, where the lobe (measured 4.7 sr⁻¹) is ~10× the body.
        let (wi, wo) = (direction(30.0, 0.0), direction(30.5, 180.0));
        let (a, b) = (without.matrix([0.0; 3], wi, wo), with.matrix([0.0; 3], wi, wo));
        let lobe = coat.specular(wi, wo);
        assert!(lobe > 1.0, "{lobe}");
        for (p, &(o, i)) in pairs.iter().enumerate() {
            assert!((b[o][i] - a[o][i] - scale[p] * lobe).abs() < 1e-9 * lobe, "[{o}][{i}]");
        }
        // The lit table and the general path agree, with and without the lobe.
        let light: LightBands = std::array::from_fn(|i| 1.0 + 0.1 * i as f64);
        let lit = with.clone().lit_by(&[Some(light)]);
        let (mut general, mut contracted) = ([0.0; EMISSION_BANDS], [0.0; EMISSION_BANDS]);
        with.reflect([0.0; 3], wi, wo, &light, 0.7, &mut general);
        lit.reflect_from(&Incoming { slot: 0, wi, light: &light, weight: 0.7 }, [0.0; 3], wo, &mut contracted);
        for o in 0..EMISSION_BANDS {
            let expected: f64 = (0..EXCITATION_BANDS).map(|i| 0.7 * b[o][i] * light[i]).sum();
            assert!((general[o] - expected).abs() < 1e-9 * expected.abs().max(1.0), "{o}");
            assert!(
                (contracted[o] - expected).abs() < 1e-5 * expected.abs().max(1.0),
                "{o}: {} vs {expected}",
                contracted[o]
            );
        }
    }

    fn grid_values(rep: &Representation) -> Vec<f32> {
        match &rep.angular {
            Angular::Grid { values, .. } => values.as_ref().clone(),
            Angular::Analytic(_) => panic!("a measured representation has a grid"),
        }
    }

    #[test]
    fn prepared_projections_give_the_same_pca_grids_as_projecting_each_alone() {
        let material = materials::by_name("fluorescent_yellow").unwrap();
        let lobe = Lobe { glossy_fraction: 0.5, alpha: 0.05 };
        let alone = MeasuredBrrdf::from_material(&material, 6, Parameterization::Rusinkiewicz);
        // A clone shares the caches: this one has its own.
        let prepared = MeasuredBrrdf { projections: Arc::default(), principal: Arc::default(), ..alone.clone() };
        prepared.prepare_components(5);
        assert_eq!(prepared.projections.get().map(|p| p.components), Some(5));
        assert!(alone.projections.get().is_none());
        // k = 7 is more than was prepared: it projects on its own.
        for k in [1, 3, 5, 7] {
            let a = grid_values(&Representation::measured(&alone, Reduction::Pca(k), &ALL, lobe));
            let b = grid_values(&Representation::measured(&prepared, Reduction::Pca(k), &ALL, lobe));
            assert_eq!(a.len(), 6usize.pow(3) * (k + 1));
            assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "pca:{k}");
            assert!(a.iter().skip(1).step_by(k + 1).any(|&v| v != 0.0), "pca:{k} has a coefficient grid");
        }
    }

    #[test]
    fn grid_reductions_collapse_to_few_coefficients_and_agree_with_the_matrix_form() {
        let material = materials::by_name("fluorescent_yellow").unwrap();
        let brrdf = MeasuredBrrdf::from_material(&material, 8, Parameterization::Rusinkiewicz);
        let lobe = Lobe { glossy_fraction: 0.5, alpha: 0.05 };
        let full = Representation::measured(&brrdf, Reduction::Bispectral, &ALL, lobe);
        let (wi, wo) = (direction(35.0, 0.0), direction(25.0, 160.0));
        let exact = full.matrix([0.0; 3], wi, wo);
        let mut excited = ALL;
        excited[..4].fill(false);
        for (reduction, count) in [
            (Reduction::Spectral, 17),
            (Reduction::RgbXRgb, 6),
            (Reduction::Rgb, 3),
            (Reduction::Restricted, 170 - 17 * 2 - 16 - 15),
            (Reduction::Bispectral, 170),
        ] {
            let rep = Representation::measured(&brrdf, reduction, &excited, lobe);
            // RGB×RGB: only the 6 blocks on or below the diagonal of the colour groups exist.
            assert_eq!(rep.coefficients(), count, "{reduction:?}");
            let expected = reduce(reduction, &exact, &excited);
            let got = rep.matrix([0.0; 3], wi, wo);
            for o in 0..EMISSION_BANDS {
                for i in 0..EXCITATION_BANDS {
                    assert!((got[o][i] - expected[o][i]).abs() < 1e-5 * (1.0 + expected[o][i].abs()));
                }
            }
        }
        // PCA with every component reproduces the grid; with few it approximates it.
        let rel_error = |k: usize| {
            let rep = Representation::measured(&brrdf, Reduction::Pca(k), &ALL, lobe);
            let got = rep.matrix([0.0; 3], wi, wo);
            let (mut e, mut t) = (0.0, 0.0);
            for o in 0..EMISSION_BANDS {
                for i in 0..EXCITATION_BANDS {
                    e += (got[o][i] - exact[o][i]).powi(2);
                    t += exact[o][i].powi(2);
                }
            }
            (e / t).sqrt()
        };
        assert!(rel_error(170) < 1e-5, "{}", rel_error(170));
        assert!(rel_error(3) < 0.05 && rel_error(1) > rel_error(3), "{} {}", rel_error(1), rel_error(3));
    }

    #[test]
    fn names_parse_and_bad_ones_list_the_choices() {
        assert_eq!(Reduction::parse("pca:4").unwrap(), Reduction::Pca(4));
        assert_eq!(Reduction::parse("rgbxrgb").unwrap().name(), "rgbxrgb");
        for bad in ["RGB", "pca:0", "pca:171", "pca"] {
            assert!(Reduction::parse(bad).unwrap_err().contains("bispectral, restricted"), "{bad}");
        }
        let analytic = materials::by_name("glossy_blue").unwrap();
        assert!(Representation::analytic(&analytic, Reduction::Pca(3), &ALL).unwrap_err().contains("measured"));
    }
}
