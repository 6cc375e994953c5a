//! `reconstruct`: the full bispectral sample at every sparse angle from the few pairs measured
//! there (Hullin et al. 2010, Eq. 8): f = B P⁺ (f_measured − mean_selected) + mean, where P holds
//! the basis rows of the measured pairs and P⁺ is a stabilised pseudo-inverse (truncated SVD or
//! Tikhonov). With a saturated basis the measurements are saturated first and the result
//! desaturated after.
//!
//! The measurements at sparse angles lack most diagonal pairs, so calibration cannot remove the
//! reflection that filter crosstalk leaks into an off-diagonal pair: it records the leak c instead
//! (value = R[o][i] + c·R[i][i]), and the reconstruction measures with rows B_oi + c·B_ii. In the
//! saturated space that model is nonlinear; a few Gauss–Newton steps from the leak-free solution
//! solve it.
//!
//! The output is the full sample set (dense angles as measured, sparse angles reconstructed) in
//! the `samples` format of `calibrate`, so resampling and rendering take it like a dense one.

use crate::acquisition::geometry::Setup;
use crate::acquisition::materials;
use crate::acquisition::spectra::{self, Excitation, Pair};
use crate::schema::basis::PcaInfo;
use crate::schema::calibration::CalibrationInfo;
use crate::schema::merge::Setting;
use crate::steering::pca::{desaturate, desaturate_slope, saturate, saturate_slope};
use faer::Mat;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use stage_api::npy::Array;
use stage_api::{Artifact, Context, Inputs, JobResources, Outputs, ParamError, Params, Port, StageError, StageKind};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Regularization {
    /// Singular values of P below rcond·σ_max are dropped.
    #[default]
    TruncatedSvd,
    /// Each 1/σ becomes σ/(σ² + λ²) with λ = rcond·σ_max.
    Tikhonov,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReconstructParams {
    pub regularization: Regularization,
    /// Threshold of the pseudo-inverse, relative to the largest singular value of P.
    pub rcond: f64,
    /// Model the crosstalk leak calibration recorded in pairs whose diagonal was not measured.
    pub model_crosstalk: bool,
    /// Pixels whose half vector is within this angle of the normal form the specular region of
    /// the PSNR metrics.
    pub specular_cone_deg: f64,
    /// The sparse angle of the headline PSNR metrics; by default the interior sparse angle
    /// farthest from every dense angle (the paper's "intermediate angle").
    pub evaluation_angle_deg: Option<f64>,
    /// Pixels per region and angle at which the truth (or the reference) is compared.
    pub truth_pixels: usize,
}

impl Default for ReconstructParams {
    fn default() -> Self {
        ReconstructParams {
            regularization: Regularization::TruncatedSvd,
            rcond: 1e-3,
            model_crosstalk: true,
            specular_cone_deg: 15.0,
            evaluation_angle_deg: None,
            truth_pixels: 300,
        }
    }
}

impl Params for ReconstructParams {
    fn validate(&self) -> Result<(), ParamError> {
        if !(self.rcond >= 0.0 && self.rcond < 1.0) {
            return Err(ParamError::new("rcond", "a threshold relative to σ_max in [0, 1), e.g. 1e-3"));
        }
        if !(self.specular_cone_deg > 0.0 && self.specular_cone_deg < 90.0) {
            return Err(ParamError::new("specular_cone_deg", "an angle in (0, 90) degrees"));
        }
        if self.truth_pixels == 0 {
            return Err(ParamError::new("truth_pixels", "at least 1"));
        }
        Ok(())
    }
}

pub struct Reconstruct;

impl StageKind for Reconstruct {
    const KIND: &'static str = "reconstruct";
    const VERSION: u32 = 3;
    const DESCRIPTION: &'static str =
        "Reconstructs every wavelength pair at sparse angles from a few measured ones and a PCA basis (paper Eq. 8).";
    type Params = ReconstructParams;

    fn inputs() -> Vec<Port> {
        vec![
            Port::new("basis", "basis", "the PCA basis (from pca)"),
            Port::new("dense", "samples", "calibrated samples of every pair at the dense angles"),
            Port::new("sparse", "samples", "calibrated samples of the selected pairs at the other angles"),
            Port::new("reference", "samples", "optional: a dense capture at the sparse angles, to compare against")
                .optional(),
        ]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(
            "samples",
            "samples",
            "every pair at every angle, as calibrate writes them, plus reconstruct.json (per-angle errors)",
        )]
    }
    fn job_resources(_: &ReconstructParams) -> JobResources {
        // The output (every pair at every sparse angle) is ~30× the sparse input.
        JobResources { cpus: 2, memory_mb: 256, memory_per_input_mb: 24.0, time_limit_minutes: 30 }
    }

    fn run(params: &ReconstructParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        crate::linalg::deterministic();
        let basis = Basis::read(inputs.get("basis")?)?;
        let dense = Samples::read(inputs.get("dense")?, "dense")?;
        let sparse = Samples::read(inputs.get("sparse")?, "sparse")?;
        check_compatible(&dense, &sparse)?;
        let mut angles = vec![];
        for (a, &angle) in sparse.info.angles_deg.iter().enumerate() {
            if ctx.cancelled() {
                return Err(StageError::Cancelled);
            }
            let model = AngleModel::new(&basis, &sparse, a, params)?;
            angles.push(reconstruct_angle(&basis, &sparse, a, angle, &model));
            ctx.progress(a as u64 + 1, sparse.info.angles_deg.len() as u64);
        }
        let evaluation_angle = params
            .evaluation_angle_deg
            .unwrap_or_else(|| intermediate_angle(&dense.info.angles_deg, &sparse.info.angles_deg));
        let material = sparse.info.material.as_deref().and_then(materials::by_name);
        // The truth of a pixel is the layer at its surface point (speckles included).
        let normals: Vec<Vec<Option<[f64; 3]>>> = sparse
            .info
            .angles_deg
            .iter()
            .map(|&a| sparse.info.setup.pixels(a).into_iter().map(|g| g.map(|g| g.normal)).collect())
            .collect();
        let truth = material.map(|m| {
            compare(&basis, &sparse, &angles, params, evaluation_angle, &|angle, p, wi, wo| {
                let Some(normal) = normals[angle][p] else { return vec![f64::NAN; basis.pairs.len()] };
                let matrix = m.band_matrix_at(normal, wi, wo);
                basis.pairs.iter().map(|pair| entry(&matrix, pair)).collect()
            })
        });
        let reference = match inputs.optional("reference") {
            Some(artifact) => Some(Reference::new(Samples::read(artifact, "reference")?, &basis, &sparse)?),
            None => None,
        };
        let versus_reference = reference
            .as_ref()
            .map(|r| compare(&basis, &sparse, &angles, params, evaluation_angle, &|angle, p, _, _| r.values(angle, p)));
        let hours = AcquisitionHours::of(&dense, &sparse, reference.as_ref());
        let mut outputs = Outputs::default()
            .metric("components", basis.k as f64)
            .metric("measured_pairs", angles.iter().map(|a| a.measured).max().unwrap_or(0) as f64)
            .metric("truncated_directions", angles.iter().map(|a| a.truncated).max().unwrap_or(0) as f64)
            .metric("cond_p", angles.iter().map(|a| a.cond).fold(0.0, f64::max))
            .metric("invalid_pixels", angles.iter().map(|a| a.invalid_inputs).sum::<usize>() as f64)
            .metric("unused_settings", angles.iter().map(|a| a.unused_settings).sum::<usize>() as f64)
            .metric("evaluation_angle_deg", evaluation_angle);
        if let Some(h) = &hours {
            outputs = outputs
                .metric("acquisition_hours_dense", h.dense)
                .metric("acquisition_hours_steered", h.steered)
                .metric("acquisition_speedup", h.dense / h.steered);
        }
        if let Some(t) = &truth {
            outputs = t.metrics(outputs, "");
        }
        if let Some(r) = &versus_reference {
            outputs = r.metrics(outputs, "_vs_dense");
        }
        let report = serde_json::json!({
            "evaluation_angle_deg": evaluation_angle,
            "acquisition_hours": hours,
            "angles": angles.iter().map(|a| serde_json::json!({
                "angle_deg": a.angle_deg, "measured_pairs": a.measured, "cond_p": a.cond,
                "truncated_directions": a.truncated, "gauss_newton_iterations": a.iterations,
            })).collect::<Vec<_>>(),
            "truth": truth.as_ref().map(|t| &t.per_angle),
            "vs_dense": versus_reference.as_ref().map(|r| &r.per_angle),
        });
        let artifact = assemble(&basis, &dense, &sparse, angles).with_json("reconstruct.json", &report);
        Ok(outputs.with("samples", artifact))
    }
}

/// The PCA basis: mean and B (pairs × k), in the (possibly saturated) space of the decomposition.
struct Basis {
    pairs: Vec<Pair>,
    mean: Vec<f64>,
    rows: Vec<f64>,
    /// The same rows as a matrix (n × k), built once for the products B·P⁺.
    matrix: Mat<f64>,
    k: usize,
    saturated: bool,
    leak: Vec<f64>,
}

impl Basis {
    fn read(artifact: &Artifact) -> Result<Basis, StageError> {
        let info: PcaInfo = artifact.json("pca.json")?;
        let mean = artifact.npy::<f64>("mean.npy")?.data;
        let basis = artifact.npy::<f64>("basis.npy")?;
        let bad = |message: String| StageError::Input { port: "basis".into(), message };
        if basis.shape.len() != 2 || basis.shape[0] != info.pairs.len() || mean.len() != info.pairs.len() {
            return Err(bad(format!(
                "basis.npy {:?} and mean.npy ({}) do not match the {} pairs of pca.json",
                basis.shape,
                mean.len(),
                info.pairs.len()
            )));
        }
        if basis.data.iter().chain(&mean).any(|v| !v.is_finite()) {
            return Err(bad("the basis holds NaN or Inf: recompute the PCA from finite samples".into()));
        }
        let mut leak = info.leak_coefficient.clone();
        leak.resize(info.pairs.len(), 0.0);
        let k = basis.shape[1];
        let matrix = Mat::<f64>::from_fn(info.pairs.len(), k, |r, l| basis.data[r * k + l]);
        Ok(Basis { k, pairs: info.pairs, mean, rows: basis.data, matrix, saturated: info.saturated, leak })
    }

    fn row(&self, r: usize) -> &[f64] {
        &self.rows[r * self.k..(r + 1) * self.k]
    }

    fn index_of(&self, excitation: Excitation, emission: f64) -> Option<usize> {
        self.pairs.iter().position(|p| p.excitation == excitation && p.emission == emission)
    }

    /// The measurement transform: what the basis lives in.
    fn forward(&self, x: f64) -> f64 {
        if self.saturated {
            saturate(x)
        } else {
            x
        }
    }

    fn inverse(&self, y: f64) -> f64 {
        if self.saturated {
            desaturate(y)
        } else {
            y
        }
    }

    /// d inverse(y)/dy.
    fn inverse_slope(&self, y: f64) -> f64 {
        if self.saturated {
            desaturate_slope(y)
        } else {
            1.0
        }
    }
}

/// Calibrated samples read back.
struct Samples {
    info: CalibrationInfo,
    value: Vec<f32>,
    variance: Vec<f32>,
    valid: Vec<u8>,
    wi: Vec<f32>,
    wo: Vec<f32>,
    pixels: usize,
}

impl Samples {
    fn read(artifact: &Artifact, port: &str) -> Result<Samples, StageError> {
        let info: CalibrationInfo = artifact.json("calibration.json")?;
        let pixels = info.setup.width * info.setup.height;
        let value = artifact.npy::<f32>("value.npy")?.data;
        let variance = artifact.npy::<f32>("variance.npy")?.data;
        let valid = artifact.npy::<u8>("valid.npy")?.data;
        let wi = artifact.npy::<f32>("wi.npy")?.data;
        let wo = artifact.npy::<f32>("wo.npy")?.data;
        let settings = info.settings.len();
        let directions = info.angles_deg.len() * pixels * 3;
        if [value.len(), variance.len(), valid.len()].iter().any(|&n| n != settings * pixels)
            || wi.len() != directions
            || wo.len() != directions
        {
            return Err(StageError::Input {
                port: port.into(),
                message: "value/variance/valid/wi/wo.npy do not match calibration.json".into(),
            });
        }
        Ok(Samples { info, value, variance, valid, wi, wo, pixels })
    }

    fn direction(data: &[f32], angle: usize, pixels: usize, p: usize) -> [f64; 3] {
        let i = (angle * pixels + p) * 3;
        [data[i] as f64, data[i + 1] as f64, data[i + 2] as f64]
    }

    fn wi(&self, angle: usize, p: usize) -> [f64; 3] {
        Samples::direction(&self.wi, angle, self.pixels, p)
    }

    fn wo(&self, angle: usize, p: usize) -> [f64; 3] {
        Samples::direction(&self.wo, angle, self.pixels, p)
    }
}

fn check_compatible(dense: &Samples, sparse: &Samples) -> Result<(), StageError> {
    let bad = |message: String| StageError::Input { port: "sparse".into(), message };
    let (d, s) = (&dense.info.setup, &sparse.info.setup);
    if (d.width, d.height) != (s.width, s.height) {
        return Err(bad(format!(
            "frames are {}×{} but the dense capture's are {}×{}: capture both at the same size",
            s.width, s.height, d.width, d.height
        )));
    }
    if let Some(angle) = sparse.info.angles_deg.iter().find(|a| dense.info.angles_deg.contains(a)) {
        return Err(bad(format!(
            "angle {angle}° is both a dense and a sparse angle: leave it out of the sparse capture's `angles_deg`"
        )));
    }
    if let (Some(a), Some(b)) = (&dense.info.material, &sparse.info.material) {
        if a != b {
            return Err(bad(format!("the sparse capture is of {b} but the dense one (and the basis) of {a}")));
        }
    }
    Ok(())
}

/// One measured pair at a sparse angle, as the reconstruction sees it.
struct Measurement {
    setting: usize,
    row: usize,
    /// The leak beyond the basis's: value = R_row + leak·R_diagonal.
    leak: f64,
    diagonal: Option<usize>,
}

/// The solver of one sparse angle: G = B·P⁺ and offset = mean − G·mean_P, in the basis's space.
struct AngleModel {
    measurements: Vec<Measurement>,
    gain: Mat<f64>,
    offset: Vec<f64>,
    /// P⁺ (k × m), the start of the Gauss–Newton iterations.
    pinv: Mat<f64>,
    nonlinear: bool,
    cond: f64,
    truncated: usize,
    unused_settings: usize,
}

impl AngleModel {
    fn new(
        basis: &Basis,
        sparse: &Samples,
        angle: usize,
        params: &ReconstructParams,
    ) -> Result<AngleModel, StageError> {
        let angle_deg = sparse.info.angles_deg[angle];
        let (mut measurements, mut unused_settings) = (vec![], 0);
        for (s, setting) in sparse.info.settings.iter().enumerate() {
            if sparse.info.angle_index[s] != angle {
                continue;
            }
            let Some(row) = basis.index_of(setting.excitation, setting.emission_nm) else {
                unused_settings += 1;
                continue;
            };
            let diagonal = basis.index_of(setting.excitation, setting.excitation.wavelength());
            let recorded = sparse.info.leak_coefficient.get(s).copied().unwrap_or(0.0);
            let leak = if params.model_crosstalk && diagonal.is_some() { recorded - basis.leak[row] } else { 0.0 };
            let pixels = &sparse.valid[s * sparse.pixels..(s + 1) * sparse.pixels];
            if !pixels.contains(&1) {
                return Err(StageError::Input {
                    port: "sparse".into(),
                    message: format!(
                        "the pair {:?} → {} nm has no valid pixel at {angle_deg}° (no light reaches it?): \
                         list it in select_pairs' `unavailable` and select again",
                        setting.excitation, setting.emission_nm
                    ),
                });
            }
            measurements.push(Measurement { setting: s, row, leak, diagonal });
        }
        if measurements.is_empty() {
            return Err(StageError::Input {
                port: "sparse".into(),
                message: format!(
                    "angle {angle_deg}° has no pair of the basis: capture it with the pairs select_pairs chose"
                ),
            });
        }
        let effective = Mat::<f64>::from_fn(measurements.len(), basis.k, |j, l| {
            let m = &measurements[j];
            basis.row(m.row)[l] + m.diagonal.map_or(0.0, |d| m.leak * basis.row(d)[l])
        });
        let effective_mean: Vec<f64> = measurements
            .iter()
            .map(|m| basis.mean[m.row] + m.diagonal.map_or(0.0, |d| m.leak * basis.mean[d]))
            .collect();
        let nonlinear = basis.saturated && measurements.iter().any(|m| m.leak != 0.0);
        // The leak-free start of the nonlinear case uses P itself; the linear case is exact with
        // the leak rows.
        let start = if nonlinear {
            Mat::<f64>::from_fn(measurements.len(), basis.k, |j, l| basis.row(measurements[j].row)[l])
        } else {
            effective
        };
        let start_mean: Vec<f64> =
            if nonlinear { measurements.iter().map(|m| basis.mean[m.row]).collect() } else { effective_mean };
        let LinearReconstruction { gain, offset, inverse } = LinearReconstruction::new(
            &basis.matrix,
            &basis.mean,
            &start,
            &start_mean,
            params.regularization,
            params.rcond,
        )?;
        Ok(AngleModel {
            measurements,
            gain,
            offset,
            pinv: inverse.pinv,
            nonlinear,
            cond: inverse.cond,
            truncated: inverse.truncated,
            unused_settings,
        })
    }
}

/// Eq. 8 as one affine map from the m measurements to all n pairs: f = gain·m + offset with
/// gain = B·P⁺ and offset = mean − gain·mean_P.
pub struct LinearReconstruction {
    pub gain: Mat<f64>,
    pub offset: Vec<f64>,
    pub inverse: Pseudoinverse,
}

impl LinearReconstruction {
    /// `b`: the basis (n × k); `p`: what each measurement sees of it (m × k), `p_mean` its mean.
    pub fn new(
        b: &Mat<f64>,
        mean: &[f64],
        p: &Mat<f64>,
        p_mean: &[f64],
        regularization: Regularization,
        rcond: f64,
    ) -> Result<LinearReconstruction, StageError> {
        let inverse = stabilized_pinv(p, regularization, rcond)?;
        let gain = b * &inverse.pinv;
        let offset =
            (0..b.nrows()).map(|r| mean[r] - (0..p.nrows()).map(|j| gain[(r, j)] * p_mean[j]).sum::<f64>()).collect();
        Ok(LinearReconstruction { gain, offset, inverse })
    }

    pub fn apply(&self, measured: &[f64]) -> Vec<f64> {
        (0..self.offset.len())
            .map(|r| self.offset[r] + measured.iter().enumerate().map(|(j, m)| self.gain[(r, j)] * m).sum::<f64>())
            .collect()
    }
}

pub struct Pseudoinverse {
    pub pinv: Mat<f64>,
    pub cond: f64,
    pub truncated: usize,
}

/// P⁺ by the SVD with small singular values dropped (truncated) or damped (Tikhonov).
pub fn stabilized_pinv(p: &Mat<f64>, regularization: Regularization, rcond: f64) -> Result<Pseudoinverse, StageError> {
    let svd = p.thin_svd().map_err(|e| StageError::Failed(format!("the SVD of P did not converge: {e:?}")))?;
    let s: Vec<f64> = svd.S().column_vector().iter().copied().collect();
    let max = s.iter().copied().fold(0.0, f64::max);
    let min = s.iter().copied().fold(f64::INFINITY, f64::min);
    let threshold = rcond * max;
    let mut truncated = 0;
    let factors: Vec<f64> = s
        .iter()
        .map(|&sigma| match regularization {
            Regularization::TruncatedSvd if sigma <= threshold || sigma == 0.0 => {
                truncated += 1;
                0.0
            }
            Regularization::TruncatedSvd => 1.0 / sigma,
            Regularization::Tikhonov if sigma == 0.0 => {
                truncated += 1;
                0.0
            }
            Regularization::Tikhonov => sigma / (sigma * sigma + threshold * threshold),
        })
        .collect();
    let (u, v) = (svd.U(), svd.V());
    let pinv = Mat::<f64>::from_fn(p.ncols(), p.nrows(), |l, j| {
        (0..s.len()).map(|t| v[(l, t)] * factors[t] * u[(j, t)]).sum()
    });
    Ok(Pseudoinverse { pinv, cond: if min > 0.0 { max / min } else { f64::INFINITY }, truncated })
}

/// Every basis pair at every pixel of one sparse angle.
struct ReconstructedAngle {
    angle_deg: f64,
    /// pairs × pixels.
    value: Vec<f32>,
    variance: Vec<f32>,
    valid: Vec<u8>,
    measured: usize,
    cond: f64,
    truncated: usize,
    iterations: usize,
    /// Pixels with some measured pair valid but not all (or a result that is not finite).
    invalid_inputs: usize,
    unused_settings: usize,
}

fn reconstruct_angle(
    basis: &Basis,
    sparse: &Samples,
    angle: usize,
    angle_deg: f64,
    model: &AngleModel,
) -> ReconstructedAngle {
    let n = basis.pairs.len();
    let pixels = sparse.pixels;
    let solved: Vec<Option<PixelResult>> = (0..pixels)
        .into_par_iter()
        .map(|p| {
            let has_geometry = sparse.wi(angle, p)[2].is_finite();
            has_geometry.then(|| solve_pixel(basis, sparse, model, p)).flatten()
        })
        .collect();
    let (mut value, mut variance, mut valid) =
        (vec![0f32; n * pixels], vec![f32::INFINITY; n * pixels], vec![0u8; n * pixels]);
    let (mut iterations, mut invalid_inputs) = (0, 0);
    for (p, result) in solved.into_iter().enumerate() {
        match result {
            Some(r) if r.values.iter().all(|v| v.is_finite()) => {
                for c in 0..n {
                    value[c * pixels + p] = r.values[c] as f32;
                    variance[c * pixels + p] = r.variances[c] as f32;
                    valid[c * pixels + p] = 1;
                }
                iterations = iterations.max(r.iterations);
            }
            Some(_) => invalid_inputs += 1,
            None => {
                let measured_somewhere = model.measurements.iter().any(|m| sparse.valid[m.setting * pixels + p] == 1);
                invalid_inputs += usize::from(measured_somewhere && sparse.wi(angle, p)[2].is_finite());
            }
        }
    }
    ReconstructedAngle {
        angle_deg,
        value,
        variance,
        valid,
        measured: model.measurements.len(),
        cond: model.cond,
        truncated: model.truncated,
        iterations,
        invalid_inputs,
        unused_settings: model.unused_settings,
    }
}

struct PixelResult {
    values: Vec<f64>,
    variances: Vec<f64>,
    iterations: usize,
}

/// Eq. 8 at one pixel; `None` when a measured pair is invalid or not finite there.
fn solve_pixel(basis: &Basis, sparse: &Samples, model: &AngleModel, p: usize) -> Option<PixelResult> {
    let mut measured = Vec::with_capacity(model.measurements.len());
    for m in &model.measurements {
        let i = m.setting * sparse.pixels + p;
        let (v, var) = (sparse.value[i] as f64, sparse.variance[i] as f64);
        if sparse.valid[i] == 0 || !v.is_finite() || !var.is_finite() {
            return None;
        }
        measured.push((v, var));
    }
    let transformed: Vec<f64> = measured.iter().map(|&(v, _)| basis.forward(v)).collect();
    let n = basis.pairs.len();
    // d forward(m)/dm, for the variance.
    let forward_slope: Vec<f64> =
        measured.iter().map(|&(v, _)| if basis.saturated { saturate_slope(v) } else { 1.0 }).collect();
    let (latent, gain, iterations) =
        if model.nonlinear { gauss_newton(basis, model, &transformed) } else { (None, None, 0) };
    let mut values = vec![0.0; n];
    let mut variances = vec![0.0; n];
    for c in 0..n {
        let y = match &latent {
            Some(w) => basis.mean[c] + dot(basis.row(c), w),
            None => model.offset[c] + (0..transformed.len()).map(|j| model.gain[(c, j)] * transformed[j]).sum::<f64>(),
        };
        values[c] = basis.inverse(y);
        let slope = basis.inverse_slope(y);
        variances[c] = (0..measured.len())
            .map(|j| {
                let g = gain.as_ref().map_or(model.gain[(c, j)], |g| g[(c, j)]);
                (slope * g * forward_slope[j]).powi(2) * measured[j].1
            })
            .sum();
    }
    Some(PixelResult { values, variances, iterations })
}

/// The saturated basis with leaking pairs: minimise Σ_j (sat(m_j) − sat(F_j(w)))² with
/// F_j = desat(μ_j + B_j·w) + c_j·desat(μ_d + B_d·w), from the leak-free solution. Returns the
/// latent weights, the gain B·J⁺ at the solution (for the variance), and the iterations.
fn gauss_newton(basis: &Basis, model: &AngleModel, transformed: &[f64]) -> (Option<Vec<f64>>, Option<Mat<f64>>, usize) {
    let k = basis.k;
    let m = model.measurements.len();
    let start_mean: Vec<f64> = model.measurements.iter().map(|x| basis.mean[x.row]).collect();
    let mut w: Vec<f64> =
        (0..k).map(|l| (0..m).map(|j| model.pinv[(l, j)] * (transformed[j] - start_mean[j])).sum()).collect();
    let mut iterations = 0;
    let mut jacobian_pinv = model.pinv.clone();
    for _ in 0..30 {
        iterations += 1;
        let mut residual = vec![0.0; m];
        let mut jacobian = Mat::<f64>::zeros(m, k);
        for (j, x) in model.measurements.iter().enumerate() {
            let y = basis.mean[x.row] + dot(basis.row(x.row), &w);
            let (mut f, mut df): (f64, Vec<f64>) =
                (desaturate(y), basis.row(x.row).iter().map(|b| b * basis.inverse_slope(y)).collect());
            if let (Some(d), true) = (x.diagonal, x.leak != 0.0) {
                let yd = basis.mean[d] + dot(basis.row(d), &w);
                f += x.leak * desaturate(yd);
                for (l, dl) in df.iter_mut().enumerate() {
                    *dl += x.leak * basis.inverse_slope(yd) * basis.row(d)[l];
                }
            }
            residual[j] = transformed[j] - saturate(f);
            let slope = saturate_slope(f);
            for l in 0..k {
                jacobian[(j, l)] = slope * df[l];
            }
        }
        let Ok(inverse) = stabilized_pinv(&jacobian, Regularization::TruncatedSvd, 1e-10) else { break };
        let step: Vec<f64> = (0..k).map(|l| (0..m).map(|j| inverse.pinv[(l, j)] * residual[j]).sum()).collect();
        jacobian_pinv = inverse.pinv;
        for l in 0..k {
            w[l] += step[l];
        }
        if step.iter().map(|s| s * s).sum::<f64>().sqrt() <= 1e-12 * (1.0 + w.iter().map(|x| x * x).sum::<f64>().sqrt())
        {
            break;
        }
    }
    (Some(w), Some(&basis.matrix * &jacobian_pinv), iterations)
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The interior sparse angle farthest from every dense angle; the middle sparse angle when none
/// lies between dense ones.
fn intermediate_angle(dense: &[f64], sparse: &[f64]) -> f64 {
    let (lo, hi) = dense.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)));
    let distance = |a: f64| dense.iter().map(|d| (a - d).abs()).fold(f64::INFINITY, f64::min);
    let interior: Vec<f64> = sparse.iter().copied().filter(|&a| a > lo && a < hi).collect();
    if interior.is_empty() {
        let mut sorted = sparse.to_vec();
        sorted.sort_by(f64::total_cmp);
        return sorted[sorted.len() / 2];
    }
    interior
        .into_iter()
        .fold((f64::NAN, -1.0), |(best, d), a| if distance(a) > d { (a, distance(a)) } else { (best, d) })
        .0
}

fn entry(matrix: &[Vec<f64>], pair: &Pair) -> f64 {
    let o = spectra::emission_bands().iter().position(|&x| x == pair.emission);
    let i = spectra::excitation_bands().iter().position(|&x| x == pair.excitation.wavelength());
    match (o, i, pair.excitation) {
        (Some(o), Some(i), Excitation::Band(_)) => matrix[o][i],
        _ => f64::NAN,
    }
}

/// A dense capture at the sparse angles, indexed like the basis.
struct Reference {
    samples: Samples,
    /// Per sparse angle, per basis pair: the reference's setting.
    settings: Vec<Vec<Option<usize>>>,
}

impl Reference {
    fn new(samples: Samples, basis: &Basis, sparse: &Samples) -> Result<Reference, StageError> {
        let mut settings = vec![];
        for &a in &sparse.info.angles_deg {
            let Some(r) = samples.info.angles_deg.iter().position(|&x| x == a) else {
                return Err(StageError::Input {
                    port: "reference".into(),
                    message: format!("the reference lacks the sparse angle {a}°: capture it at every sparse angle"),
                });
            };
            settings.push(
                basis
                    .pairs
                    .iter()
                    .map(|pair| {
                        samples.info.settings.iter().enumerate().position(|(s, x)| {
                            samples.info.angle_index[s] == r
                                && x.excitation == pair.excitation
                                && x.emission_nm == pair.emission
                        })
                    })
                    .collect(),
            );
        }
        if samples.pixels != sparse.pixels {
            return Err(StageError::Input {
                port: "reference".into(),
                message: "the reference's frames differ in size from the sparse capture's".into(),
            });
        }
        Ok(Reference { samples, settings })
    }

    /// The reference's value of every basis pair at pixel p of sparse angle `angle` (NaN where
    /// it has none).
    fn values(&self, angle: usize, p: usize) -> Vec<f64> {
        self.settings[angle]
            .iter()
            .map(|s| match s {
                Some(s) if self.samples.valid[s * self.samples.pixels + p] == 1 => {
                    self.samples.value[s * self.samples.pixels + p] as f64
                }
                _ => f64::NAN,
            })
            .collect()
    }
}

/// Error sums of one region.
#[derive(Debug, Clone, Copy, Default, Serialize)]
struct Errors {
    squared_error: f64,
    squared_truth: f64,
    count: usize,
    peak: f64,
}

impl Errors {
    fn add(&mut self, estimate: f64, truth: f64) {
        self.squared_error += (estimate - truth).powi(2);
        self.squared_truth += truth * truth;
        self.count += 1;
        self.peak = self.peak.max(truth.abs());
    }
    fn merge(&mut self, other: &Errors) {
        self.squared_error += other.squared_error;
        self.squared_truth += other.squared_truth;
        self.count += other.count;
        self.peak = self.peak.max(other.peak);
    }
    /// 10·log10(peak² / MSE), the peak being the largest true value in the region.
    fn psnr_db(&self) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        10.0 * (self.peak * self.peak / (self.squared_error / self.count as f64)).log10()
    }
    fn rel_rmse(&self) -> f64 {
        if self.squared_truth > 0.0 {
            (self.squared_error / self.squared_truth).sqrt()
        } else {
            f64::NAN
        }
    }
}

#[derive(Debug, Clone, Serialize)]
struct AngleErrors {
    angle_deg: f64,
    specular: Errors,
    nonspecular: Errors,
    psnr_specular_db: f64,
    psnr_nonspecular_db: f64,
    rel_rmse: f64,
}

struct Comparison {
    per_angle: Vec<AngleErrors>,
    evaluation: Option<AngleErrors>,
    all: (Errors, Errors),
    diagonal: Errors,
    fluorescence: Errors,
    /// Stokes shifts above 40 nm, away from where the filters' passbands overlap the diagonal.
    fluorescence_far: Errors,
}

impl Comparison {
    fn metrics(&self, mut outputs: Outputs, suffix: &str) -> Outputs {
        let mut all = self.all.0;
        all.merge(&self.all.1);
        let name = |base: &str| format!("{base}{suffix}");
        if let Some(e) = &self.evaluation {
            outputs = outputs
                .metric(&name("psnr_specular_db"), e.psnr_specular_db)
                .metric(&name("psnr_nonspecular_db"), e.psnr_nonspecular_db);
        }
        outputs
            .metric(&name("psnr_specular_db_all_angles"), self.all.0.psnr_db())
            .metric(&name("psnr_nonspecular_db_all_angles"), self.all.1.psnr_db())
            .metric(&name("rel_rmse"), all.rel_rmse())
            .metric(&name("rel_rmse_diagonal"), self.diagonal.rel_rmse())
            .metric(&name("rel_rmse_fluorescence"), self.fluorescence.rel_rmse())
            .metric(&name("rel_rmse_fluorescence_far"), self.fluorescence_far.rel_rmse())
    }
}

type TruthAt<'a> = dyn Fn(usize, usize, [f64; 3], [f64; 3]) -> Vec<f64> + Sync + 'a;

/// Compares the reconstruction with `truth_at(angle, pixel, ωi, ωo)` (every basis pair) on up to
/// `truth_pixels` pixels per region and angle, the specular region being the pixels whose half
/// vector lies within the cone around the normal.
fn compare(
    basis: &Basis,
    sparse: &Samples,
    angles: &[ReconstructedAngle],
    params: &ReconstructParams,
    evaluation_angle: f64,
    truth_at: &TruthAt,
) -> Comparison {
    let cone = params.specular_cone_deg.to_radians().cos();
    let pixels = sparse.pixels;
    let mut per_angle = vec![];
    let (mut diagonal, mut fluorescence, mut fluorescence_far) =
        (Errors::default(), Errors::default(), Errors::default());
    let (mut specular_all, mut nonspecular_all) = (Errors::default(), Errors::default());
    for (a, reconstructed) in angles.iter().enumerate() {
        let valid = |p: usize| reconstructed.valid[p] == 1;
        let half_cosine = |p: usize| {
            let (wi, wo) = (sparse.wi(a, p), sparse.wo(a, p));
            let h = [wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]];
            h[2] / (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt()
        };
        let lit: Vec<usize> = (0..pixels).filter(|&p| valid(p)).collect();
        let (specular, nonspecular): (Vec<usize>, Vec<usize>) = lit.iter().partition(|&&p| half_cosine(p) > cone);
        let mut regions = [Errors::default(), Errors::default()];
        for (region, members) in [specular, nonspecular].iter().enumerate() {
            let stride = (members.len() / params.truth_pixels).max(1);
            let chosen: Vec<usize> = members.iter().copied().step_by(stride).collect();
            let truths: Vec<Vec<f64>> =
                chosen.par_iter().map(|&p| truth_at(a, p, sparse.wi(a, p), sparse.wo(a, p))).collect();
            for (&p, truth) in chosen.iter().zip(&truths) {
                for (c, pair) in basis.pairs.iter().enumerate() {
                    if !truth[c].is_finite() {
                        continue;
                    }
                    let estimate = reconstructed.value[c * pixels + p] as f64;
                    regions[region].add(estimate, truth[c]);
                    if pair.emission == pair.excitation.wavelength() {
                        diagonal.add(estimate, truth[c]);
                    } else {
                        fluorescence.add(estimate, truth[c]);
                        if pair.emission - pair.excitation.wavelength() > 2.0 * spectra::BAND_WIDTH {
                            fluorescence_far.add(estimate, truth[c]);
                        }
                    }
                }
            }
        }
        specular_all.merge(&regions[0]);
        nonspecular_all.merge(&regions[1]);
        let mut both = regions[0];
        both.merge(&regions[1]);
        per_angle.push(AngleErrors {
            angle_deg: reconstructed.angle_deg,
            specular: regions[0],
            nonspecular: regions[1],
            psnr_specular_db: regions[0].psnr_db(),
            psnr_nonspecular_db: regions[1].psnr_db(),
            rel_rmse: both.rel_rmse(),
        });
    }
    let evaluation = per_angle.iter().find(|e| e.angle_deg == evaluation_angle).cloned();
    Comparison { per_angle, evaluation, all: (specular_all, nonspecular_all), diagonal, fluorescence, fluorescence_far }
}

/// Acquisition time of the PCA-steered capture against capturing every pair at every angle.
#[derive(Debug, Clone, Serialize)]
struct AcquisitionHours {
    /// Measured by the reference when it covers every angle, else the dense capture's hours per
    /// angle times the number of angles.
    dense: f64,
    steered: f64,
    dense_estimated: bool,
}

impl AcquisitionHours {
    fn of(dense: &Samples, sparse: &Samples, reference: Option<&Reference>) -> Option<AcquisitionHours> {
        let (d, s) = (dense.info.acquisition_hours?, sparse.info.acquisition_hours?);
        let all_angles = dense.info.angles_deg.len() + sparse.info.angles_deg.len();
        let measured = reference
            .filter(|r| r.samples.info.angles_deg.len() == all_angles)
            .and_then(|r| r.samples.info.acquisition_hours);
        let estimate = d / dense.info.angles_deg.len() as f64 * all_angles as f64;
        Some(AcquisitionHours {
            dense: measured.unwrap_or(estimate),
            steered: d + s,
            dense_estimated: measured.is_none(),
        })
    }
}

/// Dense angles as measured, then every basis pair at each sparse angle.
/// Takes the angles by value and frees each once copied, and encodes one array at a time: at
/// paper scale (512² frames, 29 sparse angles) every copy held at once is gigabytes.
fn assemble(basis: &Basis, dense: &Samples, sparse: &Samples, angles: Vec<ReconstructedAngle>) -> Artifact {
    let pixels = dense.pixels;
    let dense_angles = dense.info.angles_deg.len();
    let mut settings = dense.info.settings.clone();
    let mut angle_index = dense.info.angle_index.clone();
    // Sized once: these arrays run to hundreds of megabytes, and growing them copies.
    let total = dense.value.len() + angles.len() * basis.pairs.len() * pixels;
    let with = |start: &[f32]| {
        let mut v = Vec::with_capacity(total);
        v.extend_from_slice(start);
        v
    };
    let (mut value, mut variance) = (with(&dense.value), with(&dense.variance));
    let mut valid = Vec::with_capacity(total);
    valid.extend_from_slice(&dense.valid);
    for (a, reconstructed) in angles.into_iter().enumerate() {
        for pair in &basis.pairs {
            settings.push(Setting {
                angle_deg: reconstructed.angle_deg,
                excitation: pair.excitation,
                emission_nm: pair.emission,
            });
            angle_index.push(dense_angles + a);
        }
        value.extend_from_slice(&reconstructed.value);
        variance.extend_from_slice(&reconstructed.variance);
        valid.extend_from_slice(&reconstructed.valid);
    }
    let added = settings.len() - dense.info.settings.len();
    let pad = |v: &[f64]| v.iter().copied().chain(std::iter::repeat_n(0.0, added)).collect::<Vec<f64>>();
    let mut angles_deg = dense.info.angles_deg.clone();
    angles_deg.extend(&sparse.info.angles_deg);
    let info = CalibrationInfo {
        units: dense.info.units.clone(),
        settings: settings.clone(),
        angle_index,
        angles_deg: angles_deg.clone(),
        setup: dense.info.setup,
        material: dense.info.material.clone().or(sparse.info.material.clone()),
        // Reconstructed settings have no calibration scale of their own: 0.
        scale: pad(&dense.info.scale),
        crosstalk_ratio: pad(&dense.info.crosstalk_ratio),
        leak_coefficient: pad(&dense.info.leak_coefficient),
        acquisition_hours: dense.info.acquisition_hours.zip(sparse.info.acquisition_hours).map(|(a, b)| a + b),
    };
    let Setup { width, height, .. } = dense.info.setup;
    let shape = vec![settings.len(), height, width];
    let directions = |d: &[f32], s: &[f32]| Array::new(vec![angles_deg.len(), height, width, 3], [d, s].concat());
    debug_assert_eq!(value.len(), settings.len() * pixels);
    let mut artifact = Artifact::new("samples");
    artifact = artifact.with_npy("value.npy", &Array::new(shape.clone(), value));
    artifact = artifact.with_npy("variance.npy", &Array::new(shape.clone(), variance));
    artifact = artifact.with_npy("valid.npy", &Array::new(shape, valid));
    artifact
        .with_npy("wi.npy", &directions(&dense.wi, &sparse.wi))
        .with_npy("wo.npy", &directions(&dense.wo, &sparse.wo))
        .with_json("calibration.json", &info)
}

#[cfg(test)]
mod tests {
    use super::*;
    use stage_api::TestContext;

    const PIXELS: usize = 8;

    /// A synthetic basis: orthonormal columns (the left singular vectors of a fixed matrix) and
    /// a positive mean, over the 170 pairs.
    struct Synthetic {
        pairs: Vec<Pair>,
        mean: Vec<f64>,
        b: Vec<f64>,
        k: usize,
        saturated: bool,
    }

    impl Synthetic {
        fn new(k: usize, saturated: bool) -> Synthetic {
            let pairs = spectra::all_pairs();
            let n = pairs.len();
            let m = Mat::<f64>::from_fn(n, k, |r, c| ((r * 7 + c * 13) as f64 * 0.618).sin() + 0.1 * c as f64);
            let u = m.thin_svd().unwrap().U().to_owned();
            let b = (0..n).flat_map(|r| (0..k).map(move |c| (r, c))).map(|(r, c)| u[(r, c)]).collect();
            let mean = (0..n).map(|r| 0.2 + 0.05 * (r % 7) as f64).collect();
            Synthetic { pairs, mean, b, k, saturated }
        }

        /// The true value of pair r at (angle a, pixel p): inverse(mean + B·w(a, p)).
        fn truth(&self, a: usize, p: usize, r: usize) -> f64 {
            let y = self.mean[r]
                + (0..self.k)
                    .map(|c| self.b[r * self.k + c] * 0.1 * ((a * 31 + p * 5 + c * 3) as f64).cos())
                    .sum::<f64>();
            if self.saturated {
                desaturate(y)
            } else {
                y
            }
        }

        fn artifact(&self) -> Artifact {
            let n = self.pairs.len();
            let info = PcaInfo {
                pairs: self.pairs.clone(),
                saturated: self.saturated,
                components: self.k,
                rows: 100,
                material: None,
                leak_coefficient: vec![0.0; n],
            };
            Artifact::new("basis")
                .with_npy("mean.npy", &Array::new(vec![n], self.mean.clone()))
                .with_npy("basis.npy", &Array::new(vec![n, self.k], self.b.clone()))
                .with_json("pca.json", &info)
        }

        fn row_of(&self, excitation: f64, emission: f64) -> Option<usize> {
            self.pairs.iter().position(|p| p.excitation == Excitation::Band(excitation) && p.emission == emission)
        }
    }

    /// Samples of the given pairs (basis rows) at the given angles; `leak[j]` adds c·R_ii.
    fn samples(basis: &Synthetic, angles: &[f64], first_angle: usize, rows: &[usize], leak: &[f64]) -> Artifact {
        let (mut settings, mut angle_index, mut leaks, mut value) = (vec![], vec![], vec![], vec![]);
        for (a, &angle) in angles.iter().enumerate() {
            for (j, &r) in rows.iter().enumerate() {
                let pair = basis.pairs[r];
                settings.push(Setting { angle_deg: angle, excitation: pair.excitation, emission_nm: pair.emission });
                angle_index.push(a);
                leaks.push(leak[j]);
                let diagonal = basis.row_of(pair.excitation.wavelength(), pair.excitation.wavelength());
                value.extend((0..PIXELS).map(|p| {
                    let t = |row| basis.truth(first_angle + a, p, row);
                    (t(r) + diagonal.map_or(0.0, |d| leak[j] * t(d))) as f32
                }));
            }
        }
        let n = settings.len();
        let directions: Vec<f32> = (0..angles.len() * PIXELS)
            .flat_map(|i| {
                let x = 0.1 * (i % PIXELS) as f32;
                [x, 0.0, (1.0 - x * x).sqrt()]
            })
            .collect();
        let info = CalibrationInfo {
            units: String::new(),
            settings,
            angle_index,
            angles_deg: angles.to_vec(),
            setup: Setup::new(PIXELS, 1),
            material: None,
            scale: vec![1.0; n],
            crosstalk_ratio: vec![0.0; n],
            leak_coefficient: leaks,
            acquisition_hours: Some(angles.len() as f64 * rows.len() as f64 * 0.01),
        };
        Artifact::new("samples")
            .with_npy("value.npy", &Array::new(vec![n, 1, PIXELS], value))
            .with_npy("variance.npy", &Array::new(vec![n, 1, PIXELS], vec![1e-8f32; n * PIXELS]))
            .with_npy("valid.npy", &Array::new(vec![n, 1, PIXELS], vec![1u8; n * PIXELS]))
            .with_npy("wi.npy", &Array::new(vec![angles.len(), 1, PIXELS, 3], directions.clone()))
            .with_npy("wo.npy", &Array::new(vec![angles.len(), 1, PIXELS, 3], directions))
            .with_json("calibration.json", &info)
    }

    fn run(basis: &Synthetic, sparse: Artifact, params: &ReconstructParams) -> Result<Outputs, StageError> {
        let all: Vec<usize> = (0..basis.pairs.len()).collect();
        let mut inputs = Inputs::default();
        inputs.artifacts.insert("basis".into(), basis.artifact());
        inputs.artifacts.insert("dense".into(), samples(basis, &[40.0], 0, &all, &vec![0.0; all.len()]));
        inputs.artifacts.insert("sparse".into(), sparse);
        Reconstruct::run(params, &inputs, &TestContext)
    }

    /// Largest relative error of the reconstructed sparse angles against the synthetic truth.
    fn worst_error(basis: &Synthetic, outputs: &Outputs, sparse_angles: usize) -> f64 {
        let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
        let n = basis.pairs.len();
        let mut worst: f64 = 0.0;
        for a in 0..sparse_angles {
            for r in 0..n {
                for p in 0..PIXELS {
                    let s = n + a * n + r;
                    assert_eq!(samples.valid[s * PIXELS + p], 1);
                    let truth = basis.truth(1 + a, p, r);
                    worst = worst.max((samples.value[s * PIXELS + p] as f64 - truth).abs() / truth.abs().max(1e-3));
                }
            }
        }
        worst
    }

    const MEASURED: [usize; 5] = [0, 30, 77, 120, 169];

    #[test]
    fn recovers_every_pair_of_a_sample_in_the_basis_span() {
        for saturated in [false, true] {
            let basis = Synthetic::new(3, saturated);
            let sparse = samples(&basis, &[60.0, 80.0], 1, &MEASURED, &[0.0; 5]);
            let outputs = run(&basis, sparse, &ReconstructParams::default()).unwrap();
            let error = worst_error(&basis, &outputs, 2);
            assert!(error < 1e-5, "saturated = {saturated}: {error}");
            assert_eq!(outputs.metrics["truncated_directions"], 0.0);
        }
    }

    #[test]
    fn crosstalk_leak_is_modelled_in_both_spaces_and_matters() {
        for saturated in [false, true] {
            let basis = Synthetic::new(3, saturated);
            // 400 → 420 nm leaks its diagonal 400 → 400 nm, which is not measured.
            let rows = [basis.row_of(400.0, 420.0).unwrap(), 30, 77, 120, 169];
            let leak = [0.3, 0.0, 0.0, 0.0, 0.0];
            let modelled = run(&basis, samples(&basis, &[60.0, 80.0], 1, &rows, &leak), &ReconstructParams::default());
            let error = worst_error(&basis, &modelled.unwrap(), 2);
            assert!(error < 1e-5, "saturated = {saturated}: {error}");
            let ignored = ReconstructParams { model_crosstalk: false, ..Default::default() };
            let naive = worst_error(
                &basis,
                &run(&basis, samples(&basis, &[60.0, 80.0], 1, &rows, &leak), &ignored).unwrap(),
                2,
            );
            assert!(naive > 100.0 * error.max(1e-9), "ignoring the leak costs accuracy: {naive} vs {error}");
        }
    }

    #[test]
    fn duplicate_measurements_and_more_pairs_than_components_are_consistent() {
        let basis = Synthetic::new(2, false);
        let rows = [0, 0, 30, 77, 120, 120, 169];
        let outputs =
            run(&basis, samples(&basis, &[60.0], 1, &rows, &[0.0; 7]), &ReconstructParams::default()).unwrap();
        assert!(worst_error(&basis, &outputs, 1) < 1e-5);
        assert_eq!(outputs.metrics["measured_pairs"], 7.0);
    }

    #[test]
    fn fewer_pairs_than_components_reproduce_the_measured_pairs() {
        // m < k: the minimum-norm solution; it cannot know the rest, but it must fit what it saw
        // and stay finite.
        let basis = Synthetic::new(5, false);
        let rows = [0, 77];
        let outputs =
            run(&basis, samples(&basis, &[60.0], 1, &rows, &[0.0; 2]), &ReconstructParams::default()).unwrap();
        let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
        let n = basis.pairs.len();
        for &r in &rows {
            for p in 0..PIXELS {
                let v = samples.value[(n + r) * PIXELS + p] as f64;
                assert!((v - basis.truth(1, p, r)).abs() < 1e-5, "pair {r}: {v}");
            }
        }
        assert!(samples.value.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_nearly_singular_p_is_truncated_not_amplified() {
        // Two measured rows nearly parallel: cond(P) ≈ 10¹³. Noise of 10⁻⁶ on the measurements
        // would come back multiplied by ~10¹³ without the truncation.
        let mut basis = Synthetic::new(2, false);
        for c in 0..2 {
            basis.b[77 * 2 + c] = basis.b[30 * 2 + c] * (1.0 + 1e-13 * c as f64);
        }
        let rows = [30, 77];
        let sparse = samples(&basis, &[60.0], 1, &rows, &[0.0; 2]);
        let outputs = run(&basis, sparse, &ReconstructParams::default()).unwrap();
        assert!(outputs.metrics["cond_p"] > 1e12, "{:?}", outputs.metrics);
        assert_eq!(outputs.metrics["truncated_directions"], 1.0);
        let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
        let largest = samples.value.iter().fold(0f32, |m, v| m.max(v.abs()));
        assert!(largest.is_finite() && largest < 10.0, "bounded: {largest}");
        let tikhonov = ReconstructParams { regularization: Regularization::Tikhonov, ..Default::default() };
        let outputs = run(&basis, samples_with_noise(&basis, &rows), &tikhonov).unwrap();
        let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
        assert!(samples.value.iter().all(|v| v.is_finite() && v.abs() < 10.0));
    }

    fn samples_with_noise(basis: &Synthetic, rows: &[usize]) -> Artifact {
        let clean = samples(basis, &[60.0], 1, rows, &vec![0.0; rows.len()]);
        let mut value = clean.npy::<f32>("value.npy").unwrap();
        for (i, v) in value.data.iter_mut().enumerate() {
            *v += 1e-6 * if i % 2 == 0 { 1.0 } else { -1.0 };
        }
        clean.with_npy("value.npy", &value)
    }

    #[test]
    fn a_nan_sample_invalidates_its_pixel_only() {
        let basis = Synthetic::new(3, false);
        let sparse = samples(&basis, &[60.0], 1, &MEASURED, &[0.0; 5]);
        let mut value = sparse.npy::<f32>("value.npy").unwrap();
        value.data[2 * PIXELS + 3] = f32::NAN;
        let outputs = run(&basis, sparse.with_npy("value.npy", &value), &ReconstructParams::default()).unwrap();
        assert_eq!(outputs.metrics["invalid_pixels"], 1.0);
        let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
        let n = basis.pairs.len();
        for p in 0..PIXELS {
            assert_eq!(samples.valid[(n + 10) * PIXELS + p], u8::from(p != 3), "pixel {p}");
        }
        assert!(samples.value.iter().all(|v| v.is_finite()));
    }

    #[test]
    fn a_pair_without_light_is_named() {
        let basis = Synthetic::new(3, false);
        let sparse = samples(&basis, &[60.0], 1, &MEASURED, &[0.0; 5]);
        let mut valid = sparse.npy::<u8>("valid.npy").unwrap();
        valid.data[PIXELS..2 * PIXELS].fill(0);
        let error = run(&basis, sparse.with_npy("valid.npy", &valid), &ReconstructParams::default()).unwrap_err();
        assert!(
            error.to_string().contains("no valid pixel at 60°") && error.to_string().contains("unavailable"),
            "{error}"
        );
    }

    #[test]
    fn mismatched_inputs_are_clear_errors() {
        let basis = Synthetic::new(3, false);
        let overlapping = run(&basis, samples(&basis, &[40.0], 1, &MEASURED, &[0.0; 5]), &ReconstructParams::default());
        assert!(overlapping.unwrap_err().to_string().contains("both a dense and a sparse angle"));
        let mut broken = basis.artifact();
        let mut b = broken.npy::<f64>("basis.npy").unwrap();
        b.data[5] = f64::NAN;
        broken = broken.with_npy("basis.npy", &b);
        let mut inputs = Inputs::default();
        inputs.artifacts.insert("basis".into(), broken);
        let error = Reconstruct::run(&ReconstructParams::default(), &inputs, &TestContext).unwrap_err();
        assert!(error.to_string().contains("NaN or Inf"), "{error}");
    }

    #[test]
    fn the_intermediate_angle_is_the_interior_one_farthest_from_the_dense_angles() {
        assert_eq!(intermediate_angle(&[40.0, 110.0], &[0.0, 30.0, 50.0, 75.0, 100.0, 150.0]), 75.0);
        assert_eq!(intermediate_angle(&[40.0], &[0.0, 10.0, 90.0]), 10.0);
    }
}
