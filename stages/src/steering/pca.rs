//! `pca`: the principal components of bispectral samples (Hullin et al. 2010, Section 5): one row
//! per angular sample, one column per wavelength pair, mean subtracted, decomposed without
//! holding the matrix (`principal_axes`: the Gram matrix's eigenvectors, or a streamed QR and
//! the SVD of its R where the Gram route would lose accuracy). Saturated PCA (Section 5.1)
//! applies sat(x) = sign(x)(√(1 + 4|x|) − 1)/2, the inverse of X ↦ sign(X)(X² + |X|), before the
//! decomposition, so that the specular highlight no longer dominates the first components.

use crate::acquisition::spectra::{self, Excitation};
use crate::linalg::principal_axes::{principal_axes, Route, RowBlocks};
use crate::schema::basis::PcaInfo;
use crate::schema::calibration::CalibrationInfo;
use serde::{Deserialize, Serialize};
use stage_api::npy::Array;
use stage_api::{Artifact, Context, Inputs, JobResources, Outputs, ParamError, Params, Port, StageError, StageKind};

/// sat(x): slope 1 at zero, O(√x) for large values.
pub fn saturate(x: f64) -> f64 {
    x.signum() * ((1.0 + 4.0 * x.abs()).sqrt() - 1.0) / 2.0
}

/// The inverse of `saturate`: X ↦ sign(X)(X² + |X|).
pub fn desaturate(y: f64) -> f64 {
    y.signum() * (y * y + y.abs())
}

/// What PCA decomposes: sat(x) for saturated PCA, x itself otherwise.
fn forward(saturated: bool, x: f64) -> f64 {
    if saturated {
        saturate(x)
    } else {
        x
    }
}

/// d saturate(x)/dx.
pub fn saturate_slope(x: f64) -> f64 {
    1.0 / (1.0 + 4.0 * x.abs()).sqrt()
}

/// d desaturate(y)/dy.
pub fn desaturate_slope(y: f64) -> f64 {
    2.0 * y.abs() + 1.0
}

/// A number of components; `"auto"`: the fewest whose residual energy is down to the noise the
/// samples' variance predicts (more would fit noise); or `"energy"`: the fewest that bring the
/// residual energy fraction under `residual_target`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Components {
    Count(usize),
    Named(String),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PcaParams {
    pub components: Components,
    /// The residual energy fraction of `components = "energy"` (default 10⁻³); only with it.
    pub residual_target: Option<f64>,
    pub saturated: bool,
}

/// The residual energy fraction `components = "energy"` aims under unless told otherwise.
const DEFAULT_RESIDUAL_TARGET: f64 = 1e-3;

/// `"auto"` stops at the first k whose residual energy is at most this multiple of the noise
/// energy: the merge's variance estimate is good to a few per cent (variance_to_crlb 0.95–1.06),
/// and each component past the signal removes only ~1/170 of the noise, so a rule at exactly 1×
/// would add a handful of noise components for a 5 % underestimate.
const NOISE_MARGIN: f64 = 1.1;

impl Default for PcaParams {
    fn default() -> Self {
        // Standard PCA projects the main job's samples with less error than saturated PCA
        // (0.65 % against 0.82 %, README); revisit when reconstruction from few pairs lands.
        PcaParams { components: Components::Named("auto".into()), residual_target: None, saturated: false }
    }
}

impl Params for PcaParams {
    fn validate(&self) -> Result<(), ParamError> {
        match &self.components {
            Components::Named(n) if n != "auto" && n != "energy" => {
                return Err(ParamError::new(
                    "components",
                    "a number of components, \"auto\" (down to the noise) or \"energy\" (residual_target)",
                ))
            }
            Components::Count(0) => return Err(ParamError::new("components", "at least 1")),
            Components::Count(k) if *k > 170 => {
                return Err(ParamError::new("components", "at most 170 (the number of pairs)"))
            }
            _ => {}
        }
        match self.residual_target {
            Some(_) if self.components != Components::Named("energy".into()) => {
                return Err(ParamError::new(
                    "residual_target",
                    "applies only with components = \"energy\": remove it, or set components = \"energy\"",
                ))
            }
            Some(t) if !(t > 0.0 && t < 1.0) => {
                return Err(ParamError::new("residual_target", "a fraction of the energy in (0, 1), e.g. 0.001"))
            }
            _ => {}
        }
        Ok(())
    }
}

pub struct Pca;

impl StageKind for Pca {
    const KIND: &'static str = "pca";
    const VERSION: u32 = 4;
    const DESCRIPTION: &'static str =
        "Principal components of bispectral samples over wavelength pairs (standard or saturated).";
    type Params = PcaParams;

    fn inputs() -> Vec<Port> {
        vec![Port::new("samples", "samples", "calibrated samples measured with every pair (the dense angles)")]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(
            "basis",
            "basis",
            "mean.npy (pairs), basis.npy (pairs × k), singular_values.npy, residual_energy.npy (after k = 0..pairs), pca.json",
        )]
    }
    fn job_resources(_: &PcaParams) -> JobResources {
        JobResources { cpus: 2, memory_mb: 256, memory_per_input_mb: 1.0, time_limit_minutes: 30 }
    }

    fn run(params: &PcaParams, inputs: &Inputs, _ctx: &dyn Context) -> Result<Outputs, StageError> {
        let samples = inputs.get("samples")?;
        let info: CalibrationInfo = samples.json("calibration.json")?;
        let value = samples.array::<f32>("value.npy")?;
        let variance = samples.array::<f32>("variance.npy")?;
        let valid = samples.array::<u8>("valid.npy")?;
        let rows = SampleRows::select(&info, &value, &variance, &valid)?;
        let pairs = spectra::all_pairs();
        let transform = |x: f64| forward(params.saturated, x);
        let columns = pairs.len();
        let mean: Vec<f64> = (0..columns)
            .map(|c| (0..rows.len()).map(|r| transform(rows.value(r, c))).sum::<f64>() / rows.len() as f64)
            .collect();
        let centred = CentredRows { rows: &rows, mean: &mean, saturated: params.saturated, scale: None };
        let axes = principal_axes(&centred).map_err(|e| StageError::Failed(format!("PCA: {e}")))?;
        let (singular, vectors, route) = (axes.singular_values, axes.axes, axes.route);
        let residual = residual_energies(&singular);
        let (noise, signal_rms) = rows.noise_and_level(params.saturated);
        let total_energy: f64 = singular.iter().map(|s| s * s).sum();
        let noise_fraction =
            if total_energy > 0.0 { noise.iter().sum::<f64>() * rows.len() as f64 / total_energy } else { 0.0 };
        let above_noise = components_above_noise(&rows, &mean, &noise, params.saturated, &residual)?;
        let chosen = match &params.components {
            Components::Count(k) => (*k).min(columns),
            Components::Named(rule) if rule == "energy" => {
                components_for(&residual, params.residual_target.unwrap_or(DEFAULT_RESIDUAL_TARGET))
            }
            Components::Named(_) => above_noise,
        };
        let basis: Vec<f64> = (0..columns * chosen).map(|i| vectors[(i / chosen, i % chosen)]).collect();
        let projection_error = projection_error(&rows, &mean, &basis, chosen, params.saturated);
        let row_count = rows.len();
        let artifact = Artifact::new("basis")
            .with_npy("mean.npy", &Array::new(vec![columns], mean.clone()))
            .with_npy("basis.npy", &Array::new(vec![columns, chosen], basis))
            .with_npy("singular_values.npy", &Array::new(vec![columns], singular))
            .with_npy("residual_energy.npy", &Array::new(vec![columns + 1], residual.clone()))
            .with_json(
                "pca.json",
                &PcaInfo {
                    pairs,
                    saturated: params.saturated,
                    components: chosen,
                    rows: row_count,
                    material: info.material.clone(),
                    leak_coefficient: leak_per_pair(&info),
                    decomposition: route.name().into(),
                    noise_variance: noise,
                    signal_rms,
                    leak_without_diagonal: leak_without_diagonal_per_pair(&info),
                },
            );
        Ok(Outputs::default()
            .with("basis", artifact)
            .metric("components", chosen as f64)
            .metric("components_1pct", components_for(&residual, 0.01) as f64)
            .metric("components_01pct", components_for(&residual, 0.001) as f64)
            .metric("components_noise_energy", components_for_noise(&residual, noise_fraction) as f64)
            .metric("components_above_noise", above_noise as f64)
            .metric("noise_energy", noise_fraction)
            .metric("residual_energy", residual[chosen])
            .metric("rows", row_count as f64)
            .metric("gram_route", if route == Route::Gram { 1.0 } else { 0.0 })
            .metric("rel_rmse_projection", projection_error))
    }
}

/// The sample matrix, by reference into the samples: rows are every (angle, pixel) valid in
/// every measured 170-grid pair at that angle; columns the pairs, in `spectra::all_pairs` order.
/// Every pair must be measured.
struct SampleRows<'a> {
    value: &'a [f32],
    variance: &'a [f32],
    pixels: usize,
    /// Per angle, the setting of each pair.
    settings: Vec<Vec<usize>>,
    /// (angle, pixel) of each row.
    rows: Vec<(u32, u32)>,
}

impl<'a> SampleRows<'a> {
    fn select(
        info: &CalibrationInfo,
        value: &'a [f32],
        variance: &'a [f32],
        valid: &[u8],
    ) -> Result<SampleRows<'a>, StageError> {
        let pixels = info.setup.width * info.setup.height;
        let all = spectra::all_pairs();
        let mut columns: Vec<Vec<Option<usize>>> = vec![vec![None; all.len()]; info.angles_deg.len()];
        for (s, setting) in info.settings.iter().enumerate() {
            let Excitation::Band(_) = setting.excitation else { continue };
            if let Some(p) =
                all.iter().position(|p| p.excitation == setting.excitation && p.emission == setting.emission_nm)
            {
                columns[info.angle_index[s]][p] = Some(s);
            }
        }
        if value.len() != info.settings.len() * pixels || valid.len() != value.len() || variance.len() != value.len() {
            return Err(StageError::Input {
                port: "samples".into(),
                message: "value.npy / variance.npy / valid.npy do not match calibration.json".into(),
            });
        }
        let mut settings = vec![];
        let mut rows = vec![];
        for (angle, columns) in columns.iter().enumerate() {
            if let Some(missing) = columns.iter().position(Option::is_none) {
                return Err(StageError::Input {
                    port: "samples".into(),
                    message: format!(
                        "angle {}° lacks the pair {:?}: PCA needs every pair at its angles (capture them with pairs = \"all\")",
                        info.angles_deg[angle], all[missing]
                    ),
                });
            }
            let columns: Vec<usize> = columns.iter().map(|s| s.unwrap()).collect();
            for p in 0..pixels {
                let usable = columns.iter().all(|&s| {
                    let i = s * pixels + p;
                    valid[i] == 1 && value[i].is_finite() && variance[i].is_finite()
                });
                if usable {
                    rows.push((angle as u32, p as u32));
                }
            }
            settings.push(columns);
        }
        if rows.len() < 2 {
            return Err(StageError::Input {
                port: "samples".into(),
                message: format!("only {} valid samples: PCA needs at least 2", rows.len()),
            });
        }
        Ok(SampleRows { value, variance, pixels, settings, rows })
    }

    /// Per pair, in the space PCA decomposes: the mean noise variance of one sample (for
    /// saturated PCA the variance times sat′(x)²) and the samples' RMS (the pair's level).
    fn noise_and_level(&self, saturated: bool) -> (Vec<f64>, Vec<f64>) {
        let columns = self.settings.first().map_or(0, Vec::len);
        (0..columns)
            .map(|c| {
                let (mut noise, mut square) = (0.0, 0.0);
                for &(angle, p) in &self.rows {
                    let i = self.settings[angle as usize][c] * self.pixels + p as usize;
                    let x = self.value[i] as f64;
                    let slope = if saturated { saturate_slope(x) } else { 1.0 };
                    noise += self.variance[i] as f64 * slope * slope;
                    square += forward(saturated, x).powi(2);
                }
                (noise / self.len() as f64, (square / self.len() as f64).sqrt())
            })
            .unzip()
    }

    fn len(&self) -> usize {
        self.rows.len()
    }

    fn value(&self, row: usize, column: usize) -> f64 {
        let (angle, p) = self.rows[row];
        self.value[self.settings[angle as usize][column] * self.pixels + p as usize] as f64
    }
}

/// The sample matrix transformed (saturated PCA) and centred, read block by block: the
/// decomposition holds one block per thread, never the matrix.
struct CentredRows<'a> {
    rows: &'a SampleRows<'a>,
    mean: &'a [f64],
    saturated: bool,
    /// Per column, a factor applied after centring (1/σ to whiten the noise), or none.
    scale: Option<&'a [f64]>,
}

impl RowBlocks for CentredRows<'_> {
    fn rows(&self) -> usize {
        self.rows.len()
    }
    fn columns(&self) -> usize {
        self.mean.len()
    }
    fn fill(&self, start: usize, mut block: faer::MatMut<'_, f64>) {
        // Column by column: consecutive rows are consecutive pixels of one setting's image.
        for c in 0..self.mean.len() {
            for i in 0..block.nrows() {
                let x = self.rows.value(start + i, c);
                block[(i, c)] = (forward(self.saturated, x) - self.mean[c]) * self.scale.map_or(1.0, |s| s[c]);
            }
        }
    }
}

/// The mean leak coefficient of each pair over the angles it was measured at (a property of the
/// filters, the same at every angle).
fn leak_per_pair(info: &CalibrationInfo) -> Vec<f64> {
    spectra::all_pairs()
        .iter()
        .map(|pair| {
            let leaks: Vec<f64> = info
                .settings
                .iter()
                .zip(&info.leak_coefficient)
                .filter(|(s, _)| s.excitation == pair.excitation && s.emission_nm == pair.emission)
                .map(|(_, &c)| c)
                .collect();
            if leaks.is_empty() {
                0.0
            } else {
                leaks.iter().sum::<f64>() / leaks.len() as f64
            }
        })
        .collect()
}

/// Per pair: whether it leaks without a diagonal pair of its own (at any angle).
fn leak_without_diagonal_per_pair(info: &CalibrationInfo) -> Vec<bool> {
    spectra::all_pairs()
        .iter()
        .map(|pair| {
            info.settings
                .iter()
                .zip(&info.leak_without_diagonal)
                .any(|(s, &flagged)| flagged && s.excitation == pair.excitation && s.emission_nm == pair.emission)
        })
        .collect()
}

/// residual[k] = Σ_{j ≥ k} σ_j² / Σ σ_j²: the energy the first k components leave.
pub fn residual_energies(singular: &[f64]) -> Vec<f64> {
    let total: f64 = singular.iter().map(|s| s * s).sum();
    let mut residual = vec![0.0; singular.len() + 1];
    let mut tail = 0.0;
    for k in (0..singular.len()).rev() {
        tail += singular[k] * singular[k];
        residual[k] = if total > 0.0 { tail / total } else { 0.0 };
    }
    residual
}

/// The fewest components whose residual energy is below `target`.
pub fn components_for(residual: &[f64], target: f64) -> usize {
    residual.iter().position(|&r| r < target).unwrap_or(residual.len() - 1).max(1)
}

/// The fewest components whose residual energy fraction is at most [`NOISE_MARGIN`] times the
/// noise's (`noise_fraction`, the samples' variance over their energy): the components past it
/// fit noise. Noise-free samples stop where the residual reaches rounding (10⁻¹²).
pub fn components_for_noise(residual: &[f64], noise_fraction: f64) -> usize {
    let floor = (NOISE_MARGIN * noise_fraction).max(1e-12);
    residual.iter().position(|&r| r <= floor).unwrap_or(residual.len() - 1).max(1)
}

/// How far above the largest eigenvalue of pure noise a component must stand to count.
const EIGENVALUE_MARGIN: f64 = 10.0;

/// The components that stand out of the noise: the eigenvalues of the sample covariance with
/// every pair whitened by its own noise (the merge's variance), against the largest eigenvalue
/// white noise of unit variance reaches for this many rows and columns, (1 + √(p/n))²
/// (Marchenko–Pastur), with [`EIGENVALUE_MARGIN`]. Whitening matters: a component is signal when
/// it rises above the noise in its own direction, and the noise of a dim pair is far smaller
/// than a bright one's, so a residual-energy rule (signal energy against all the noise energy)
/// stops a component short on fluorescence that is small in energy and well above its noise.
fn components_above_noise(
    rows: &SampleRows,
    mean: &[f64],
    noise: &[f64],
    saturated: bool,
    residual: &[f64],
) -> Result<usize, StageError> {
    let largest = noise.iter().copied().fold(0.0, f64::max);
    if largest <= 0.0 {
        // Noise-free samples: down to rounding.
        return Ok(components_for_noise(residual, 0.0));
    }
    let scale: Vec<f64> = noise.iter().map(|&v| 1.0 / v.max(1e-12 * largest).sqrt()).collect();
    whitened_components(&CentredRows { rows, mean, saturated, scale: Some(&scale) })
}

/// The eigenvalues of a centred, noise-whitened matrix above [`EIGENVALUE_MARGIN`] times the
/// Marchenko–Pastur edge (at least one component).
fn whitened_components(whitened: &impl RowBlocks) -> Result<usize, StageError> {
    let axes = principal_axes(whitened).map_err(|e| StageError::Failed(format!("PCA (whitened): {e}")))?;
    let (n, p) = (whitened.rows() as f64, whitened.columns() as f64);
    let edge = (1.0 + (p / n).sqrt()).powi(2);
    let count = axes.singular_values.iter().take_while(|&&s| s * s / n > EIGENVALUE_MARGIN * edge).count();
    Ok(count.max(1))
}

/// Relative RMSE of the rows projected onto the basis and mapped back to the original units.
fn projection_error(rows: &SampleRows, mean: &[f64], basis: &[f64], k: usize, saturated: bool) -> f64 {
    let (mut error, mut total) = (0.0, 0.0);
    let columns = mean.len();
    for r in 0..rows.len() {
        let row: Vec<f64> = (0..columns).map(|c| rows.value(r, c)).collect();
        let centred: Vec<f64> = (0..columns).map(|c| forward(saturated, row[c]) - mean[c]).collect();
        let weights: Vec<f64> = (0..k).map(|j| (0..columns).map(|c| basis[c * k + j] * centred[c]).sum()).collect();
        for c in 0..columns {
            let y = mean[c] + (0..k).map(|j| basis[c * k + j] * weights[j]).sum::<f64>();
            let x = if saturated { desaturate(y) } else { y };
            error += (x - row[c]).powi(2);
            total += row[c] * row[c];
        }
    }
    if total > 0.0 {
        (error / total).sqrt()
    } else {
        0.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn saturation_is_inverted_exactly() {
        for x in [-50.0, -1.0, -1e-6, 0.0, 1e-6, 0.3, 2.0, 1e4] {
            assert!((desaturate(saturate(x)) - x).abs() <= 1e-9 * x.abs().max(1.0), "{x}");
        }
        // Slope 1 at zero, √ growth for large values.
        assert!((saturate(1e-8) / 1e-8 - 1.0).abs() < 1e-6);
        assert!((saturate(1e6) / 1e3 - 1.0).abs() < 1e-3);
        // The slopes against central differences.
        for x in [-3.0, -0.2, 0.4, 5.0] {
            let h = 1e-6;
            let numeric = (saturate(x + h) - saturate(x - h)) / (2.0 * h);
            assert!((saturate_slope(x) - numeric).abs() < 1e-6, "{x}");
            let numeric = (desaturate(x + h) - desaturate(x - h)) / (2.0 * h);
            assert!((desaturate_slope(x) - numeric).abs() < 1e-5, "{x}");
        }
    }

    #[test]
    fn residual_energy_counts_components_against_a_known_spectrum() {
        let residual = residual_energies(&[10.0, 3.0, 1.0, 0.1]);
        let total = 100.0 + 9.0 + 1.0 + 0.01;
        assert!((residual[1] - 10.01 / total).abs() < 1e-12);
        assert_eq!(components_for(&residual, 0.01), 2);
        assert_eq!(components_for(&residual, 1e-3), 3);
        assert_eq!(residual[4], 0.0);
    }

    #[test]
    fn svd_recovers_a_rank_two_matrix() {
        // Rows a·u + b·v for random a, b: two components hold all the energy (independent check
        // of faer through the residual, not through its own factors).
        let (u, v): (Vec<f64>, Vec<f64>) =
            ((0..6).map(|i| (i as f64).sin()).collect(), (0..6).map(|i| (i as f64 * 0.7).cos()).collect());
        let m = faer::Mat::<f64>::from_fn(50, 6, |r, c| (r as f64 * 0.37).sin() * u[c] + (r as f64 * 1.3).cos() * v[c]);
        let svd = m.thin_svd().unwrap();
        let s: Vec<f64> = (0..6).map(|k| svd.S().column_vector()[k]).collect();
        let residual = residual_energies(&s);
        assert!(residual[2] < 1e-20, "{residual:?}");
        assert!(residual[1] > 1e-3);
    }

    #[test]
    fn a_component_small_in_energy_but_far_above_its_own_noise_counts() {
        // 40 pairs with noise σ from 1 (bright) down to 10⁻³ (dim); one strong component on the
        // bright pairs and one 10σ component on the 20 dimmest only (below all the noise energy).
        use rand::SeedableRng;
        use rand_distr::Distribution;
        let (rows, columns) = (4000, 40);
        let sigma: Vec<f64> = (0..columns).map(|c| 10f64.powf(-3.0 * c as f64 / (columns - 1) as f64)).collect();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let normal = rand_distr::Normal::new(0.0, 1.0).unwrap();
        let mut data = faer::Mat::<f64>::zeros(rows, columns);
        for r in 0..rows {
            let (strong, weak): (f64, f64) = (normal.sample(&mut rng), normal.sample(&mut rng));
            for c in 0..columns {
                let signal = if c < 20 { 100.0 * strong } else { 10.0 * sigma[c] * weak };
                data[(r, c)] = (signal + sigma[c] * normal.sample(&mut rng)) / sigma[c];
            }
        }
        let whitened = Held(&data);
        assert_eq!(whitened_components(&whitened).unwrap(), 2);
        // The residual-energy rule on the same matrix (unwhitened) stops at 1.
        let raw = faer::Mat::<f64>::from_fn(rows, columns, |r, c| data[(r, c)] * sigma[c]);
        let singular: Vec<f64> = raw.thin_svd().unwrap().S().column_vector().iter().copied().collect();
        let total: f64 = singular.iter().map(|s| s * s).sum();
        let noise = rows as f64 * sigma.iter().map(|s| s * s).sum::<f64>() / total;
        assert_eq!(components_for_noise(&residual_energies(&singular), noise), 1);
        // Pure noise: one component (the rule never returns none).
        let noise_only = faer::Mat::<f64>::from_fn(rows, columns, |_, _| normal.sample(&mut rng));
        assert_eq!(whitened_components(&Held(&noise_only)).unwrap(), 1);
    }

    /// A held matrix as row blocks.
    struct Held<'a>(&'a faer::Mat<f64>);

    impl RowBlocks for Held<'_> {
        fn rows(&self) -> usize {
            self.0.nrows()
        }
        fn columns(&self) -> usize {
            self.0.ncols()
        }
        fn fill(&self, start: usize, mut block: faer::MatMut<'_, f64>) {
            for c in 0..self.0.ncols() {
                for i in 0..block.nrows() {
                    block[(i, c)] = self.0[(start + i, c)];
                }
            }
        }
    }

    /// Noise of known σ on a matrix of known rank: the noise rule finds the rank, where an
    /// energy target fits the noise (the matte samples' 34 components). The singular values come
    /// from faer's SVD of the held matrix, not from `principal_axes`.
    #[test]
    fn the_noise_rule_stops_at_the_signal_and_the_energy_rule_does_not() {
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let (rows, columns, sigma) = (2000, 170, 0.02);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let normal = Normal::new(0.0, sigma).unwrap();
        let noise: Vec<f64> = (0..rows * columns).map(|_| normal.sample(&mut rng)).collect();
        for rank in [0usize, 1, 3] {
            // Rank-`rank` signal well above the noise: amplitude 1, 0.5, 0.25 per component.
            let m = faer::Mat::<f64>::from_fn(rows, columns, |r, c| {
                let signal: f64 = (0..rank)
                    .map(|j| {
                        0.5f64.powi(j as i32)
                            * ((r * (j + 3)) as f64 * 0.011).sin()
                            * ((c * (j + 1)) as f64 * 0.07).cos()
                    })
                    .sum();
                signal + noise[r * columns + c]
            });
            let mean: Vec<f64> =
                (0..columns).map(|c| (0..rows).map(|r| m[(r, c)]).sum::<f64>() / rows as f64).collect();
            let centred = faer::Mat::<f64>::from_fn(rows, columns, |r, c| m[(r, c)] - mean[c]);
            let svd = centred.thin_svd().unwrap();
            let singular: Vec<f64> = (0..columns).map(|k| svd.S().column_vector()[k]).collect();
            let residual = residual_energies(&singular);
            let total: f64 = singular.iter().map(|s| s * s).sum();
            let noise_fraction = (rows * columns) as f64 * sigma * sigma / total;
            assert_eq!(components_for_noise(&residual, noise_fraction), rank.max(1), "rank {rank}");
            if rank == 0 {
                assert!(components_for(&residual, 1e-3) > 100, "the energy rule fits the noise");
            }
        }
        // A variance estimate 5 % low still stops at the rank (the margin).
        let residual = [1.0, 0.3, 0.2 * 0.95, 0.19 * 0.95, 0.0];
        assert_eq!(components_for_noise(&residual, 0.2 * 0.95 / 1.05), 2);
    }
}
