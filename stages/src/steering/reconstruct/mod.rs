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
//! the `samples` format of `calibrate`, so resampling and rendering take it like a dense one. It
//! is written one angle at a time (`assembly`), so memory grows with one angle's data, not with
//! the number of angles.
//!
//! Modules: `inputs` (the basis and the samples read in place), `solver` (Eq. 8 and
//! Gauss–Newton per angle), `evaluation` (errors against a truth), `accounting` (acquisition
//! hours), `assembly` (the streamed output).

mod accounting;
mod assembly;
mod evaluation;
pub(crate) mod inputs;
mod solver;
#[cfg(test)]
mod tests;
mod weighted;

pub use solver::{eq8_over_pixels, stabilized_pinv, LinearReconstruction, PairRows, PixelMeasurements, Pseudoinverse};

use accounting::AcquisitionHours;
use assembly::{write_beside, SamplesWriter};
use evaluation::{entry, intermediate_angle, Comparer};
use inputs::{check_compatible, Basis, Reference, Samples};
use serde::{Deserialize, Serialize};
use solver::{reconstruct_angle, AngleModel, ReconstructedAngle};
use stage_api::{Context, Inputs, JobResources, Outputs, ParamError, Params, Port, StageError, StageKind};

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
    /// Model what calibration recorded of each measured value: its passband response (where the
    /// basis is rectified) or the crosstalk leak left in where the diagonal was not measured.
    pub model_crosstalk: bool,
    /// Unset: Eq. 8 as the paper has it, every measured pair alike. Set to ε: each pixel's fit
    /// weighs its measurements by 1/(σ² + (ε·value)²), their merge variance plus a floor for what
    /// the basis does not model (`weighted.rs`); linear bases only.
    pub model_error: Option<f64>,
    /// Pixels whose half vector is within this angle of the normal form the specular region of
    /// the PSNR metrics.
    pub specular_cone_deg: f64,
    /// The sparse angle of the headline PSNR metrics; by default the interior sparse angle
    /// farthest from every dense angle (the paper's "intermediate angle").
    pub evaluation_angle_deg: Option<f64>,
    /// Pixels per region and angle at which the truth (or the reference) is compared.
    pub truth_pixels: usize,
    /// The dense capture the speed-up is quoted against measures every pair at this many angles
    /// (its hours: the dense angles' hours per angle times this). Unset: at the angles measured
    /// here, dense and sparse. Set it when the angles were chosen (`choose_angles`), so that
    /// fewer angles are not also a smaller baseline.
    pub speedup_against_angles: Option<usize>,
}

impl Default for ReconstructParams {
    fn default() -> Self {
        ReconstructParams {
            regularization: Regularization::TruncatedSvd,
            rcond: 1e-3,
            model_crosstalk: true,
            model_error: None,
            specular_cone_deg: 15.0,
            evaluation_angle_deg: None,
            truth_pixels: 300,
            speedup_against_angles: None,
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
        if self.model_error.is_some_and(|e| !(e.is_finite() && (0.0..1.0).contains(&e))) {
            return Err(ParamError::new("model_error", "a relative error in [0, 1), e.g. 0.01, or leave it out"));
        }
        if self.model_error.is_some() && self.regularization == Regularization::Tikhonov {
            return Err(ParamError::new(
                "model_error",
                "the weighted fit needs no damping (it requires P of full rank): use regularization = \"truncated_svd\" or leave model_error out",
            ));
        }
        if self.truth_pixels == 0 {
            return Err(ParamError::new("truth_pixels", "at least 1"));
        }
        if self.speedup_against_angles == Some(0) {
            return Err(ParamError::new("speedup_against_angles", "at least 1 angle, or leave it out"));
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
        // One angle's output (every pair) is held at a time, on top of the mapped inputs (two when
        // they are small: see WRITE_BESIDE_UP_TO_BYTES).
        JobResources { cpus: 2, memory_mb: 256, memory_per_input_mb: MEMORY_PER_INPUT_MB, time_limit_minutes: 30 }
    }

    fn run(params: &ReconstructParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        crate::linalg::deterministic();
        let basis = Basis::read(inputs.get("basis")?)?;
        if params.model_error.is_some() && basis.saturated {
            return Err(StageError::Input {
                port: "basis".into(),
                message: "model_error weighs the linear Eq. 8, and this basis is saturated (pca saturated = true): \
                          leave model_error out, or use an unsaturated basis"
                    .into(),
            });
        }
        let weighting = params.model_error.map(|model_error| weighted::Weighting { model_error });
        let dense = Samples::read(inputs.get("dense")?, "dense")?;
        let sparse = Samples::read(inputs.get("sparse")?, "sparse")?;
        check_compatible(&dense, &sparse)?;
        let reference = match inputs.optional("reference") {
            Some(artifact) => Some(Reference::new(Samples::read(artifact, "reference")?, &basis, &sparse)?),
            None => None,
        };
        let evaluation_angle = params
            .evaluation_angle_deg
            .unwrap_or_else(|| intermediate_angle(&dense.info.angles_deg, &sparse.info.angles_deg));
        let (material, unknown_truth) = match crate::accuracy::truth_material(sparse.info.material.as_deref()) {
            Ok(material) => (material, None),
            Err(warning) => (None, Some(warning)),
        };
        let truth_at = |angle: usize, p: usize, wi: [f64; 3], wo: [f64; 3]| -> Vec<f64> {
            let m = material.as_ref().expect("truth is compared only with a known material");
            // The truth of a pixel is the layer at its surface point (speckles included).
            let setup = &sparse.info.setup;
            let Some(geometry) = setup.pixel(p % setup.width, p / setup.width, sparse.info.angles_deg[angle]) else {
                return vec![f64::NAN; basis.pairs.len()];
            };
            let matrix = m.band_matrix_at(geometry.normal, wi, wo);
            basis.pairs.iter().map(|pair| entry(&matrix, pair)).collect()
        };
        let reference_at = |angle: usize, p: usize, _: [f64; 3], _: [f64; 3]| -> Vec<f64> {
            reference.as_ref().expect("compared only with a reference").values(angle, p)
        };
        let mut truth = material.is_some().then(|| Comparer::new(params, evaluation_angle, &truth_at));
        let mut versus_reference = reference.is_some().then(|| Comparer::new(params, evaluation_angle, &reference_at));
        let output = SamplesWriter::create(ctx, &basis, &dense, &sparse)?;
        // The basis was computed from the dense samples: rectified there, it is in rectified units.
        let basis_rectified = dense.info.rectified.iter().any(|&r| r);
        let append = |output: &mut SamplesWriter, (a, reconstructed): (usize, ReconstructedAngle)| {
            output.append(a, &reconstructed).map(|()| (a, reconstructed))
        };
        let angle_bytes = basis.pairs.len() * sparse.pixels * (4 + 4 + 1);
        let (angles, output) = write_beside(output, angle_bytes <= WRITE_BESIDE_UP_TO_BYTES, append, |handover| {
            let mut angles = vec![];
            for (a, &angle) in sparse.info.angles_deg.iter().enumerate() {
                if ctx.cancelled() {
                    return Err(StageError::Cancelled);
                }
                let model = AngleModel::new(&basis, &sparse, a, params, basis_rectified)?;
                if weighting.is_some() && model.truncated > 0 {
                    return Err(StageError::Input {
                        port: "sparse".into(),
                        message: format!(
                            "model_error weighs a full-rank P, and at {angle}° P needed {} of its {} directions \
                             truncated (fewer well-conditioned pairs than components): measure more pairs, or leave \
                             model_error out",
                            model.truncated, basis.k
                        ),
                    });
                }
                let recycled = handover.recycled().map(|(_, written)| written.arrays);
                let reconstructed = reconstruct_angle(&basis, &sparse, a, angle, &model, weighting.as_ref(), recycled);
                for comparer in truth.iter_mut().chain(versus_reference.iter_mut()) {
                    comparer.add(&basis, &sparse, a, &reconstructed);
                }
                sparse.release_angle(a);
                if let Some(reference) = &reference {
                    reference.release_angle(a);
                }
                angles.push(reconstructed.summary.clone());
                handover.send((a, reconstructed))?;
                ctx.progress(a as u64 + 1, sparse.info.angles_deg.len() as u64);
            }
            Ok(angles)
        })?;
        let truth = truth.map(Comparer::finish);
        let versus_reference = versus_reference.map(Comparer::finish);
        let hours = AcquisitionHours::of(&dense, &sparse, reference.as_ref(), params.speedup_against_angles);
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
        if let Some(warning) = unknown_truth {
            outputs = outputs.warning(warning);
        }
        let fewest = angles.iter().map(|a| a.measured).min().unwrap_or(0);
        if fewest < basis.k {
            outputs = outputs.warning(format!(
                "an angle has {fewest} measured pairs for a basis of {} components: the reconstruction there is \
                 the minimum-norm fit of what was measured, not the basis's answer; measure at least {} pairs \
                 (select_pairs `pairs`) or set the basis's `components` to at most {fewest}",
                basis.k, basis.k
            ));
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
            "truth_psnr_all_angles": truth.as_ref().map(|t| t.psnr_summary()),
            // A dense capture of the same rig carries the same calibration errors: agreement with
            // it is not accuracy.
            "vs_dense": versus_reference.as_ref().map(|r| &r.per_angle),
            "vs_dense_psnr_all_angles": versus_reference.as_ref().map(|r| r.psnr_summary()),
        });
        let artifact = output.finish(ctx)?.with_json("reconstruct.json", &report);
        Ok(outputs.with("samples", artifact))
    }
}

/// An angle's output up to this size is written on a thread of its own while the next angle is
/// reconstructed; larger ones are written in line. Measured, cold: the 128² main job's
/// reconstruction (25 MB per angle) took 1.04–1.26 s instead of 0.99–2.78 s (median 1.07
/// against 1.72); at 512² (401 MB per angle) the kernel's reclaim of page cache set the pace
/// either way (21–23 s against 19–25 s) and the second angle held cost 400 MB of peak memory; at
/// 256² (100 MB) 8 rounds were inconclusive (median 3.5 against 4.4 s, faster in 5, 100 MB more).
const WRITE_BESIDE_UP_TO_BYTES: usize = 64 << 20;

/// Peak memory per MB of input (README "Running on a Slurm cluster"): one angle's output and
/// the pages of the mapped inputs being read.
const MEMORY_PER_INPUT_MB: f64 = 1.0;
