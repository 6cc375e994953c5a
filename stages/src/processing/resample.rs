//! `resample`: bins calibrated samples of every wavelength pair into an n×n×n angular grid with
//! variance-weighted averaging, and fills the bins no sample reached by diffusion.

use crate::accuracy::ClassErrors;
use crate::acquisition::materials::Vec3;
use crate::acquisition::spectra::{self, Excitation, Pair};
use crate::processing::binning::{self, Parameterization};
use crate::processing::{brrdf_figures, diffusion, highlight};
use crate::schema::brrdf::{BinnedBrrdf, HighlightLobe, ResampleInfo};
use crate::schema::calibration::CalibrationInfo;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use stage_api::{
    ArrayView, Artifact, Context, Inputs, JobResources, Outputs, ParamError, Params, Port, StageError, StageKind,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ResampleParams {
    /// Bins per angular dimension (32; 64 for strongly specular materials).
    pub bins: usize,
    pub parameterization: Parameterization,
    /// Relative residual at which the diffusion solve stops.
    pub tolerance: f64,
    pub max_iterations: usize,
    /// The diffusion solve's preconditioner: `"multigrid"` (iterations nearly independent of
    /// `bins`) or `"jacobi"` (the diagonal; iterations grow with `bins`).
    pub preconditioner: diffusion::Preconditioner,
    /// Bins at which the truth is evaluated for the error metrics.
    pub truth_bins: usize,
    /// Also write `merl.binary`: the wavelength-preserving part in linear sRGB, MERL layout
    /// (35 MB; for BRDF viewers).
    pub merl: bool,
    /// How the highlight of the wavelength-preserving pairs is represented: `"lobe"` fits a
    /// microfacet coat lobe (with the normal distribution the data measure) and bins only the
    /// residual, `"none"` bins everything, `"auto"` keeps bins alone, a GGX lobe or the measured
    /// one, whichever predicts held-out highlight samples best.
    pub highlight: HighlightMode,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HighlightMode {
    #[default]
    Auto,
    Lobe,
    None,
}

impl Default for ResampleParams {
    fn default() -> Self {
        ResampleParams {
            bins: 32,
            parameterization: Parameterization::Rusinkiewicz,
            tolerance: 1e-6,
            max_iterations: 20_000,
            preconditioner: diffusion::Preconditioner::Multigrid,
            truth_bins: 1500,
            merl: false,
            highlight: HighlightMode::Auto,
        }
    }
}

impl Params for ResampleParams {
    fn validate(&self) -> Result<(), ParamError> {
        if !(2..=128).contains(&self.bins) {
            return Err(ParamError::new("bins", "must be between 2 and 128"));
        }
        if !(self.tolerance > 0.0 && self.tolerance < 1.0) {
            return Err(ParamError::new("tolerance", "must be in (0, 1)"));
        }
        Ok(())
    }
}

impl ResampleParams {
    fn solver(&self) -> diffusion::Solver {
        diffusion::Solver {
            tolerance: self.tolerance,
            max_iterations: self.max_iterations,
            preconditioner: self.preconditioner,
        }
    }
}

pub struct Resample;

impl StageKind for Resample {
    const KIND: &'static str = "resample";
    const VERSION: u32 = 3;
    const DESCRIPTION: &'static str =
        "Bins calibrated samples into an n³ grid per wavelength pair and fills empty bins by diffusion; the coat's highlight can be a fitted microfacet lobe beside the grid.";
    type Params = ResampleParams;

    fn inputs() -> Vec<Port> {
        vec![
            Port::new("samples", "samples", "calibrated samples (from calibrate)"),
            Port::new(
                "reference",
                "brrdf",
                "another capture's BRRDF (e.g. a dense one) to compare with at the bin centres: the \
                 `*_vs_reference` errors, as the truth errors are defined",
            )
            .optional(),
        ]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(
            "brrdf",
            "brrdf",
            "brrdf.npy (float32, 170 × n × n × n, sr⁻¹; the residual of resample.json's `highlight` lobe where it has one), mask.npy (uint8: 1 measured), resample.json, slice_*.png/.svg and reradiation_matrix.png/.svg (labelled pictures)",
        )]
    }
    fn job_resources(params: &ResampleParams) -> JobResources {
        let grid_bytes = 170 * params.bins.pow(3) * 24;
        JobResources {
            cpus: 4,
            memory_mb: (grid_bytes / 1_000_000) as u64 + 256,
            memory_per_input_mb: 0.3,
            time_limit_minutes: 60,
        }
    }

    fn run(params: &ResampleParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        let samples = inputs.get("samples")?;
        let info: CalibrationInfo = samples.json("calibration.json")?;
        let pixels = info.setup.width * info.setup.height;
        let settings = info.settings.len();
        let angles = info.angles_deg.len();
        let per_setting = [Some(settings), Some(info.setup.height), Some(info.setup.width)];
        let per_angle = [Some(angles), Some(info.setup.height), Some(info.setup.width), Some(3)];
        let value = samples.array_shaped::<f32>("value.npy", &per_setting)?;
        let variance = samples.array_shaped::<f32>("variance.npy", &per_setting)?;
        let valid = samples.array_shaped::<u8>("valid.npy", &per_setting)?;
        let wi = samples.array_shaped::<f32>("wi.npy", &per_angle)?;
        let wo = samples.array_shaped::<f32>("wo.npy", &per_angle)?;
        if info.angle_index.len() != settings || info.angle_index.iter().any(|&a| a >= angles) {
            return Err(StageError::Input {
                port: "samples".into(),
                message: "calibration.json: `angle_index` does not match `settings` and `angles_deg`".into(),
            });
        }
        let pairs = spectra::all_pairs();
        let cells = params.bins.pow(3);
        let mut settings_of_pair = vec![vec![]; pairs.len()];
        for (s, setting) in info.settings.iter().enumerate() {
            let Excitation::Band(li) = setting.excitation else { continue };
            if let Some(pair) =
                pairs.iter().position(|p| p.excitation == Excitation::Band(li) && p.emission == setting.emission_nm)
            {
                settings_of_pair[pair].push(s);
            }
        }
        let fit_highlight = params.highlight != HighlightMode::None
            && pairs.iter().zip(&settings_of_pair).any(|(p, s)| p.is_diagonal() && !s.is_empty());
        // The bin of every pixel at every angle, once: it is the same for all the angle's pairs;
        // and, for the lobe fit, the pixels near the highlight. Angle by angle, giving back each
        // angle's direction pages once done.
        let mut bin_of: Vec<u32> = Vec::with_capacity(angles * pixels);
        let mut sites_of_angle: Vec<Vec<(u32, highlight::Site)>> = vec![vec![]; angles];
        let mut theta_d_reached = 0.0f64;
        for (a, sites) in sites_of_angle.iter_mut().enumerate() {
            bin_of.par_extend((a * pixels..(a + 1) * pixels).into_par_iter().map(|k| {
                let coordinates = params.parameterization.coordinates(direction(&wi, k), direction(&wo, k));
                binning::bin_of(coordinates, params.bins).map_or(u32::MAX, |b| b as u32)
            }));
            theta_d_reached = theta_d_reached.max(max_theta_d(&wi, &wo, a * pixels..(a + 1) * pixels));
            if fit_highlight {
                *sites = (0..pixels)
                    .into_par_iter()
                    .filter_map(|p| {
                        let k = a * pixels + p;
                        highlight::site(direction(&wi, k), direction(&wo, k)).map(|s| (p as u32, s))
                    })
                    .collect();
            }
            wi.release_rows(a..a + 1);
            wo.release_rows(a..a + 1);
        }
        let views = SampleViews { info: &info, value: &value, variance: &variance, valid: &valid, wi: &wi, wo: &wo };
        let lobe = if fit_highlight {
            fit_lobe(&views, &pairs, &settings_of_pair, &sites_of_angle, &bin_of, params)
        } else {
            LobeChoice::default()
        };
        if params.highlight == HighlightMode::Lobe && lobe.lobe.is_none() {
            return Err(StageError::Input {
                port: "samples".into(),
                message: format!(
                    "`highlight = \"lobe\"` needs samples of the wavelength-preserving pairs within {}° of the \
                     half-vector peak, and these samples have none; use `highlight = \"auto\"` or `\"none\"`",
                    highlight::FIT_REGION_DEG
                ),
            });
        }
        drop(sites_of_angle);
        // The lobe's shape at every pixel, to subtract it before binning (f32, as the samples
        // are: 4 bytes per pixel and angle, 32 MB for 31 angles at 512²).
        let lobe_shape: Vec<f32> = match &lobe.lobe {
            Some(fitted) => {
                let shape = (0..angles * pixels)
                    .into_par_iter()
                    .map(|k| fitted.shape(direction(&wi, k), direction(&wo, k)) as f32)
                    .collect();
                wi.release_rows(0..angles);
                wo.release_rows(0..angles);
                shape
            }
            None => vec![],
        };
        let lobe_scale: Vec<f64> = match &lobe.lobe {
            Some(fitted) => fitted.scale.clone(),
            None => vec![0.0; pairs.len()],
        };
        // Per pair: Σ v/σ², Σ 1/σ² per bin. Pairs own disjoint cells, so they are summed in
        // parallel, each in setting order (the result does not depend on the thread count).
        let mut sums = crate::fresh_memory::written(pairs.len() * cells, (0.0f64, 0.0f64));
        let add_setting = |grid: &mut [(f64, f64)], s: usize, scale: f64| {
            let a = info.angle_index[s];
            let (values, variances, valids) = (value.rows(s..s + 1), variance.rows(s..s + 1), valid.rows(s..s + 1));
            for p in 0..pixels {
                let bin = bin_of[a * pixels + p];
                if valids[p] == 0 || bin == u32::MAX {
                    continue;
                }
                let (v, var) = (values[p] as f64, variances[p] as f64);
                if !(v.is_finite() && var.is_finite()) {
                    continue;
                }
                let weight = sample_weight(v, var);
                let v = if scale != 0.0 { v - scale * lobe_shape[a * pixels + p] as f64 } else { v };
                let cell = &mut grid[bin as usize];
                cell.0 += weight * v;
                cell.1 += weight;
            }
        };
        // Block by block of settings: every pair adds its settings in the block, then the
        // block's pages of the mapped input go at once. Giving back each setting's pages as
        // its pair finished with it took 15,810 `madvise` calls on the main job, each a TLB
        // shootdown on the other core (without them `brrdf` took 2.01–2.08 s, with them
        // 2.19–2.27, 3 rounds); by blocks of 32 MiB it takes 72.
        let row_bytes = pixels * (2 * std::mem::size_of::<f32>() + 1);
        let block = (RELEASE_BLOCK_BYTES / row_bytes.max(1)).max(1);
        let mut next = vec![0usize; pairs.len()];
        for start in (0..settings).step_by(block) {
            let end = (start + block).min(settings);
            let pair_sums = sums.par_chunks_mut(cells).zip(&settings_of_pair).zip(&lobe_scale).zip(&mut next);
            pair_sums.for_each(|(((grid, list), &scale), at)| {
                while let Some(&s) = list.get(*at).filter(|&&s| s < end) {
                    add_setting(grid, s, scale);
                    *at += 1;
                }
            });
            value.release_rows(start..end);
            variance.release_rows(start..end);
            valid.release_rows(start..end);
        }
        let mask: Vec<u8> = sums.iter().map(|&(_, w)| u8::from(w > 0.0)).collect();
        let mut tensor: Vec<f64> = sums.iter().map(|&(s, w)| if w > 0.0 { s / w } else { 0.0 }).collect();
        let reports = fill_holes(&mut tensor, &mask, cells, params);
        ctx.progress(1, 2);
        let iterations = reports.iter().map(|r| r.iterations).max().unwrap_or(0);
        let residual = reports.iter().map(|r| r.relative_residual).fold(0.0, f64::max);
        let tensor: Vec<f32> = tensor.iter().map(|&v| v as f32).collect();
        let measured = mask.iter().filter(|&&m| m == 1).count();
        let empty_pairs = mask.chunks(cells).filter(|c| c.iter().all(|&m| m == 0)).count();
        let mut outputs = Outputs::default()
            .metric("filled_fraction", 1.0 - measured as f64 / mask.len() as f64)
            .metric("solver_iterations", iterations as f64)
            .metric("solver_residual", residual)
            .metric("pairs_without_data", empty_pairs as f64)
            .metric("highlight_lobe", f64::from(u8::from(lobe.lobe.is_some())))
            .metric("theta_d_reached_deg", theta_d_reached.to_degrees());
        for (name, value) in [
            ("highlight_holdout_rel_rmse_binned", lobe.holdout_binned),
            ("highlight_holdout_rel_rmse_lobe", lobe.holdout_lobe),
            ("highlight_holdout_rel_rmse_measured_distribution", lobe.holdout_measured_distribution),
            (
                "highlight_measured_distribution",
                lobe.lobe.as_ref().map(|l| f64::from(u8::from(!l.distribution.is_empty()))),
            ),
            ("highlight_lobe_explained", lobe.explained),
            ("highlight_alpha", lobe.lobe.as_ref().map(|l| l.alpha)),
            ("highlight_ior", lobe.lobe.as_ref().map(|l| l.ior)),
        ] {
            if let Some(value) = value {
                outputs = outputs.metric(name, value);
            }
        }
        if fit_highlight {
            outputs = outputs.metric("highlight_fit_evaluations", lobe.fit_evaluations as f64);
        }
        let material = match crate::accuracy::truth_material(info.material.as_deref()) {
            Ok(material) => material,
            Err(warning) => {
                outputs = outputs.warning(warning);
                None
            }
        };
        let reach = Reach { theta_d: theta_d_reached, lobe: lobe.lobe.as_ref() };
        // A highlight part with no bins in it (nothing past the reach) is left out, not NaN.
        let kept = |(name, v): &(&str, f64)| !(name.starts_with("rel_rmse_highlight_") && v.is_nan());
        if let Some(material) = &material {
            let index: Vec<(usize, usize)> = pairs.iter().map(brrdf_figures::band_indices).collect();
            let truth = |_: usize, wi: Vec3, wo: Vec3| {
                let matrix = material.band_matrix(wi, wo);
                index.iter().map(|&(o, i)| matrix[o][i]).collect()
            };
            for (name, v) in truth_errors(&tensor, &mask, &truth, params, &reach, &pairs).into_iter().filter(kept) {
                outputs = outputs.metric(name, v);
            }
        }
        if let Some(reference) = inputs.optional("reference") {
            let reference = BinnedBrrdf::read(reference)?;
            check_reference(&reference.info, params, &pairs)?;
            let cells = params.bins.pow(3);
            let lobe = reference.info.highlight.as_ref();
            let values = |bin: usize, wi: Vec3, wo: Vec3| {
                let at = |k: usize| reference.tensor[k * cells + bin] as f64 + lobe.map_or(0.0, |l| l.value(k, wi, wo));
                (0..pairs.len()).map(at).collect()
            };
            for (name, v) in truth_errors(&tensor, &mask, &values, params, &reach, &pairs).into_iter().filter(kept) {
                outputs = outputs.metric(&format!("{name}_vs_reference"), v);
            }
        }
        let view = brrdf_figures::View {
            tensor: &tensor,
            bins: params.bins,
            parameterization: params.parameterization,
            pairs: &pairs,
            truth: material.as_ref(),
            lobe: lobe.lobe.as_ref(),
            material_name: match info.material.as_deref() {
                Some(name) if name.starts_with('{') || name.contains(':') => "material from a file",
                Some(name) => name,
                None => "recorded sample",
            },
        };
        let mut figures = vec![];
        for k in view.slice_pairs() {
            let pair = &pairs[k];
            figures.push((format!("slice_{}_{}", pair.excitation.wavelength(), pair.emission), view.slice(k)));
        }
        figures.push(("reradiation_matrix".into(), view.reradiation_matrix()));
        let n = params.bins;
        let meta = ResampleInfo {
            units: "per-band reradiation matrix entries R[o][i], sr⁻¹".into(),
            layout: format!(
                "brrdf[pair, a, b, c]: pair as in `pairs`; (a, b, c) the bins of {:?} coordinates",
                params.parameterization
            ),
            parameterization: params.parameterization,
            bins: n,
            pairs: pairs.clone(),
            material: info.material.clone(),
            solver_iterations_max: iterations,
            solver_residual_max: residual,
            highlight: lobe.lobe,
        };
        let shape = vec![pairs.len(), n, n, n];
        let binned = BinnedBrrdf { info: meta, tensor };
        let mut artifact = Artifact::new("brrdf")
            .with_data("mask.npy", write_array(ctx, &shape, &mask)?)
            .with_json("resample.json", &binned.info);
        for (name, figure) in figures {
            let figure = figure.map_err(|e| StageError::Failed(format!("figure {name}: {e}")))?;
            artifact = artifact
                .with_file(&format!("{name}.png"), figure.png)
                .with_file(&format!("{name}.svg"), figure.svg.into_bytes());
        }
        if params.merl {
            artifact = artifact.with_file("merl.binary", binned.merl());
        }
        let artifact = artifact.with_data("brrdf.npy", write_array(ctx, &shape, &binned.tensor)?);
        Ok(outputs.with("brrdf", artifact))
    }
}

/// The calibrated samples' arrays, as mapped views.
struct SampleViews<'a> {
    info: &'a CalibrationInfo,
    value: &'a ArrayView<'a, f32>,
    variance: &'a ArrayView<'a, f32>,
    valid: &'a ArrayView<'a, u8>,
    wi: &'a ArrayView<'a, f32>,
    wo: &'a ArrayView<'a, f32>,
}

/// Inverse-variance weight of a sample. A floor on σ² keeps a nearly noise-free sample from
/// taking a bin alone.
fn sample_weight(v: f64, var: f64) -> f64 {
    1.0 / var.max(1e-12).max((1e-4 * v).powi(2))
}

fn direction(data: &[f32], k: usize) -> Vec3 {
    [data[k * 3] as f64, data[k * 3 + 1] as f64, data[k * 3 + 2] as f64]
}

/// The largest θ_d (radians) among the lit and seen pixels `range`: the part of the domain the
/// turntable reached. Past it, nothing was measured.
fn max_theta_d(wi: &[f32], wo: &[f32], range: std::ops::Range<usize>) -> f64 {
    range
        .into_par_iter()
        .map(|k| {
            let (i, o) = (direction(wi, k), direction(wo, k));
            if i[2] <= 0.0 || o[2] <= 0.0 {
                return 0.0;
            }
            Parameterization::Rusinkiewicz.coordinates(i, o)[1] * std::f64::consts::FRAC_PI_2
        })
        .reduce(|| 0.0, f64::max)
}

/// The highlight half-angle inside which the representations are compared and errors reported.
const HIGHLIGHT_DEG: f64 = 10.0;

/// How much of the mapped samples (values, variances, validity) the binning holds before it
/// gives the pages back.
const RELEASE_BLOCK_BYTES: usize = 32 << 20;

/// What the lobe fit found and chose.
#[derive(Debug, Default)]
struct LobeChoice {
    /// The lobe kept, with its scale per pair (all 170; zero off the diagonal).
    lobe: Option<HighlightLobe>,
    /// Held-out highlight samples' relative RMSE with the bins alone, with a GGX lobe + bins
    /// and with a lobe of the measured distribution + bins.
    holdout_binned: Option<f64>,
    holdout_lobe: Option<f64>,
    holdout_measured_distribution: Option<f64>,
    fit_evaluations: usize,
    /// Share of the highlight samples' base-only residual the lobe explains (1 − objective ratio).
    explained: Option<f64>,
}

/// Fits the highlight lobe to the diagonal pairs' samples near the half-vector peak, as GGX and
/// with the distribution the data measure. With `highlight = "auto"` both are fitted first on
/// half of the pixels (a checkerboard); on the other half's highlight samples, bin average, GGX
/// lobe + bin average and measured lobe + bin average predict them, and the best is kept and
/// fitted again on all pixels. `"lobe"` keeps the measured distribution.
fn fit_lobe(
    views: &SampleViews,
    pairs: &[Pair],
    settings_of_pair: &[Vec<usize>],
    sites_of_angle: &[Vec<(u32, highlight::Site)>],
    bin_of: &[u32],
    params: &ResampleParams,
) -> LobeChoice {
    let diagonal: Vec<usize> = (0..pairs.len()).filter(|&k| pairs[k].is_diagonal()).collect();
    let width = views.info.setup.width;
    let held_out = |pixel: u32| (pixel as usize % width + pixel as usize / width) % 2 == 1;
    let mut choice = LobeChoice::default();
    // The GGX fit on the pixels `keep` accepts and, if asked, the measured-distribution fit
    // from it.
    let train = |keep: &dyn Fn(u32) -> bool, with_measured: bool| {
        let (sites, samples) = lobe_samples(views, &diagonal, settings_of_pair, sites_of_angle, keep);
        highlight::fit(&sites, &samples, diagonal.len()).map(|ggx| {
            let measured =
                with_measured.then(|| highlight::with_measured_distribution(&sites, &samples, diagonal.len(), &ggx));
            (ggx, measured)
        })
    };
    let mut measured_distribution = true;
    if params.highlight == HighlightMode::Auto {
        let Some((ggx, Some(measured))) = train(&|p| !held_out(p), true) else { return choice };
        let errors = |trial: &highlight::LobeFit| {
            holdout_errors(views, &diagonal, settings_of_pair, sites_of_angle, bin_of, trial, &held_out)
        };
        let ((binned, with_ggx), (_, with_measured)) = rayon::join(|| errors(&ggx), || errors(&measured));
        choice.holdout_binned = binned;
        choice.holdout_lobe = with_ggx;
        choice.holdout_measured_distribution = with_measured;
        choice.fit_evaluations += measured.evaluations;
        let (Some(b), Some(g), Some(m)) = (binned, with_ggx, with_measured) else { return choice };
        if b <= g.min(m) {
            return choice;
        }
        measured_distribution = m < g;
    }
    // On all pixels only the lobe that was chosen is fitted.
    let Some((ggx, measured)) = train(&|_| true, measured_distribution) else { return choice };
    let fitted = measured.unwrap_or(ggx);
    choice.fit_evaluations += fitted.evaluations;
    choice.explained =
        (fitted.objective_without_lobe > 0.0).then(|| 1.0 - fitted.objective / fitted.objective_without_lobe);
    choice.lobe = Some(fitted.lobe(&diagonal, pairs.len()));
    choice
}

/// The fit's sites (pixels near the peak at every angle) and, per diagonal setting, its valid
/// samples there from the pixels `keep` accepts.
fn lobe_samples(
    views: &SampleViews,
    diagonal: &[usize],
    settings_of_pair: &[Vec<usize>],
    sites_of_angle: &[Vec<(u32, highlight::Site)>],
    keep: &dyn Fn(u32) -> bool,
) -> (Vec<highlight::Site>, Vec<highlight::SettingSamples>) {
    let mut first_site = vec![0usize; sites_of_angle.len()];
    let mut sites = vec![];
    for (a, angle_sites) in sites_of_angle.iter().enumerate() {
        first_site[a] = sites.len();
        sites.extend(angle_sites.iter().map(|&(_, s)| s));
    }
    let mut settings = vec![];
    for (j, &k) in diagonal.iter().enumerate() {
        for &s in &settings_of_pair[k] {
            let a = views.info.angle_index[s];
            let (values, variances, valids) =
                (views.value.rows(s..s + 1), views.variance.rows(s..s + 1), views.valid.rows(s..s + 1));
            let samples = sites_of_angle[a]
                .iter()
                .enumerate()
                .filter(|(_, &(pixel, _))| keep(pixel) && valids[pixel as usize] != 0)
                .filter_map(|(n, &(pixel, _))| {
                    let (v, var) = (values[pixel as usize] as f64, variances[pixel as usize] as f64);
                    (v.is_finite() && var.is_finite()).then(|| ((first_site[a] + n) as u32, v, sample_weight(v, var)))
                })
                .collect();
            settings.push(highlight::SettingSamples { pair: j, samples });
        }
    }
    (sites, settings)
}

/// Relative RMSE over the held-out highlight samples (θ_h < 10°) of the diagonal pairs, predicted
/// by their bin's average of the training pixels, without and with the trial lobe (bins without
/// training samples are left out of both).
fn holdout_errors(
    views: &SampleViews,
    diagonal: &[usize],
    settings_of_pair: &[Vec<usize>],
    sites_of_angle: &[Vec<(u32, highlight::Site)>],
    bin_of: &[u32],
    trial: &highlight::LobeFit,
    held_out: &dyn Fn(u32) -> bool,
) -> (Option<f64>, Option<f64>) {
    let pixels = views.info.setup.width * views.info.setup.height;
    let shape = trial.lobe(&[], 0);
    let highlight = HIGHLIGHT_DEG.to_radians();
    // (diagonal pair, bin) → Σwv, Σw(v − lobe), Σw over the training pixels.
    let mut bins: std::collections::HashMap<(usize, u32), [f64; 3]> = Default::default();
    let mut tests = vec![];
    for (j, &k) in diagonal.iter().enumerate() {
        for &s in &settings_of_pair[k] {
            let a = views.info.angle_index[s];
            let (values, valids) = (views.value.rows(s..s + 1), views.valid.rows(s..s + 1));
            for &(pixel, site) in &sites_of_angle[a] {
                let p = pixel as usize;
                let bin = bin_of[a * pixels + p];
                if held_out(pixel) && site.theta_h < highlight && valids[p] != 0 && bin != u32::MAX {
                    let v = values[p] as f64;
                    if v.is_finite() {
                        bins.insert((j, bin), [0.0; 3]);
                        tests.push((j, bin, v, trial.scale[j] * shape.shape(site.wi, site.wo)));
                    }
                }
            }
        }
    }
    for (j, &k) in diagonal.iter().enumerate() {
        for &s in &settings_of_pair[k] {
            let a = views.info.angle_index[s];
            let (values, variances, valids) =
                (views.value.rows(s..s + 1), views.variance.rows(s..s + 1), views.valid.rows(s..s + 1));
            for p in (0..pixels).filter(|&p| !held_out(p as u32) && valids[p] != 0) {
                let Some(cell) = bins.get_mut(&(j, bin_of[a * pixels + p])) else { continue };
                let (v, var) = (values[p] as f64, variances[p] as f64);
                if !(v.is_finite() && var.is_finite()) {
                    continue;
                }
                let w = sample_weight(v, var);
                let lobe = trial.scale[j]
                    * shape.shape(direction(views.wi, a * pixels + p), direction(views.wo, a * pixels + p));
                cell[0] += w * v;
                cell[1] += w * (v - lobe);
                cell[2] += w;
            }
        }
    }
    let mut sums = [0.0f64; 3];
    for (j, bin, v, lobe) in tests {
        let cell = bins[&(j, bin)];
        if cell[2] <= 0.0 {
            continue;
        }
        sums[0] += (cell[0] / cell[2] - v).powi(2);
        sums[1] += (lobe + cell[1] / cell[2] - v).powi(2);
        sums[2] += v * v;
    }
    if sums[2] <= 0.0 {
        return (None, None);
    }
    (Some((sums[0] / sums[2]).sqrt()), Some((sums[1] / sums[2]).sqrt()))
}

/// Up to 8 pairs filled side by side: their indices and their grids.
type PairBlock<'a> = (&'a [usize], Vec<&'a mut [f64]>);

/// Fills every pair's unmeasured bins. Pairs measured in the same bins share a mask (all of
/// them, once reconstructed), so they are solved together, `LANES` at a time, each exactly as
/// alone; the blocks run in parallel and the result does not depend on the thread count.
fn fill_holes(tensor: &mut [f64], mask: &[u8], cells: usize, params: &ResampleParams) -> Vec<diffusion::SolveReport> {
    let mut pairs_of_mask: Vec<(&[u8], Vec<usize>)> = vec![];
    let mut group_of: std::collections::HashMap<&[u8], usize> = Default::default();
    for (pair, known) in mask.chunks(cells).enumerate() {
        let group = *group_of.entry(known).or_insert_with(|| {
            pairs_of_mask.push((known, vec![]));
            pairs_of_mask.len() - 1
        });
        pairs_of_mask[group].1.push(pair);
    }
    let mut grids: Vec<Option<&mut [f64]>> = tensor.chunks_mut(cells).map(Some).collect();
    // Per mask, its blocks of up to 8 pairs; the mask's system and hierarchy are built once
    // for all its blocks (one each while that mask's blocks are solved, on any thread).
    let groups: Vec<(&[u8], Vec<PairBlock>)> = pairs_of_mask
        .iter()
        .map(|(known, pairs)| {
            let blocks = pairs
                .chunks(diffusion::LANES)
                .map(|block| (block, block.iter().map(|&p| grids[p].take().expect("each pair in one block")).collect()))
                .collect();
            (*known, blocks)
        })
        .collect();
    let solved: Vec<(&[usize], Vec<diffusion::SolveReport>)> = groups
        .into_par_iter()
        .flat_map(|(known, blocks)| {
            let known: Vec<bool> = known.iter().map(|&m| m == 1).collect();
            let fill = diffusion::Fill::new(&known, params.bins, params.solver());
            blocks
                .into_par_iter()
                .map(|(block, mut block_grids)| (block, fill.solve_block(&mut block_grids)))
                .collect::<Vec<_>>()
        })
        .collect();
    let mut reports = vec![diffusion::SolveReport::NOTHING_TO_SOLVE; mask.len() / cells];
    for (block, block_reports) in solved {
        for (&pair, report) in block.iter().zip(block_reports) {
            reports[pair] = report;
        }
    }
    reports
}

/// What the truth comparison needs beyond the grid: the θ_d the turntable reached (radians) and
/// the lobe the grid is a residual of.
struct Reach<'a> {
    theta_d: f64,
    lobe: Option<&'a HighlightLobe>,
}

/// A reference BRRDF must be binned as this one is, over the same pairs.
fn check_reference(reference: &ResampleInfo, params: &ResampleParams, pairs: &[Pair]) -> Result<(), StageError> {
    let differs = if reference.bins != params.bins || reference.parameterization != params.parameterization {
        Some(format!(
            "it has {}³ {:?} bins where this stage has {}³ {:?}",
            reference.bins, reference.parameterization, params.bins, params.parameterization
        ))
    } else if reference.pairs != pairs {
        Some(format!("it holds {} pairs, this stage {}, or in another order", reference.pairs.len(), pairs.len()))
    } else {
        None
    };
    match differs {
        Some(why) => Err(StageError::Input {
            port: "reference".into(),
            message: format!("{why}: resample the reference with the same `bins` and `parameterization`"),
        }),
        None => Ok(()),
    }
}

/// Errors of the table (plus the lobe) at bin centres against `truth` (per bin index and
/// directions, the value of every pair: the true per-band matrix, or a reference BRRDF), for
/// measured and for filled bins, inside the highlight (θ_h < 10°) and outside it, weighted by
/// (cosθ_i cosθ_o)²; the highlight also split at the largest θ_d the turntable reached (past it
/// nothing was measured).
fn truth_errors(
    tensor: &[f32],
    mask: &[u8],
    truth: &(dyn Fn(usize, Vec3, Vec3) -> Vec<f64> + Sync),
    params: &ResampleParams,
    reach: &Reach,
    pairs: &[Pair],
) -> Vec<(&'static str, f64)> {
    let cells = params.bins.pow(3);
    let stride = (cells / params.truth_bins.max(1)).max(1);
    let chosen: Vec<usize> = (0..cells).step_by(stride).collect();
    // Pairs that were never measured are reported by `pairs_without_data`, not as error.
    let measured_pairs: Vec<bool> = mask.chunks(cells).map(|c| c.contains(&1)).collect();
    let pair_count = measured_pairs.len();
    let rows: Vec<([f64; 12], Vec<ClassErrors>)> = chosen
        .par_iter()
        .map(|&bin| {
            let (wi, wo) = params.parameterization.directions(binning::bin_centre(bin, params.bins));
            let mut acc = [0.0; 12];
            // Per pair off the highlight, weighted.
            let mut by_pair = vec![ClassErrors::default(); pair_count];
            if wi[2] <= 0.0 || wo[2] <= 0.0 {
                return (acc, by_pair);
            }
            let [root_theta_h, theta_d, _] = Parameterization::Rusinkiewicz.coordinates(wi, wo);
            let highlight = root_theta_h * root_theta_h * 90.0 < HIGHLIGHT_DEG;
            let reached = theta_d * std::f64::consts::FRAC_PI_2 <= reach.theta_d;
            let truth = truth(bin, wi, wo);
            // Cosine-weighted, as light reaches the camera: grazing bins, where f grows without
            // bound but contributes nothing, do not swamp the error.
            let weight = (wi[2] * wo[2]).powi(2);
            for (k, &t) in truth.iter().enumerate().filter(|(k, _)| measured_pairs[*k]) {
                let lobe = reach.lobe.map_or(0.0, |l| l.value(k, wi, wo));
                let estimate = tensor[k * cells + bin] as f64 + lobe;
                let error = weight * (estimate - t).powi(2);
                let slot = if mask[k * cells + bin] == 1 { 0 } else { 2 } + if highlight { 4 } else { 0 };
                acc[slot] += error;
                acc[slot + 1] += weight * t * t;
                if highlight {
                    let part = if reached { 8 } else { 10 };
                    acc[part] += error;
                    acc[part + 1] += weight * t * t;
                } else {
                    by_pair[k].add(error, weight * t * t);
                }
            }
            (acc, by_pair)
        })
        .collect();
    let mut total = [0.0; 12];
    let mut pair_totals = vec![ClassErrors::default(); pair_count];
    for (row, by_pair) in rows {
        for k in 0..12 {
            total[k] += row[k];
        }
        for (sum, part) in pair_totals.iter_mut().zip(&by_pair) {
            sum.merge(part);
        }
    }
    let ratio = |e: f64, t: f64| if t > 0.0 { (e / t).sqrt() } else { f64::NAN };
    let everything: (f64, f64) = (total[..8].iter().step_by(2).sum(), total[..8].iter().skip(1).step_by(2).sum());
    let mut metrics = vec![
        ("rel_rmse", ratio(everything.0, everything.1)),
        ("rel_rmse_measured", ratio(total[0] + total[4], total[1] + total[5])),
        ("rel_rmse_filled", ratio(total[2] + total[6], total[3] + total[7])),
        ("rel_rmse_highlight", ratio(total[4] + total[6], total[5] + total[7])),
        ("rel_rmse_nonhighlight", ratio(total[0] + total[2], total[1] + total[3])),
        ("rel_rmse_highlight_reached", ratio(total[8], total[9])),
        ("rel_rmse_highlight_unreached", ratio(total[10], total[11])),
    ];
    metrics.extend(pair_metrics(&pair_totals, pairs));
    metrics
}

/// Off the highlight, pair by pair, each against its own (cosine-weighted) level: the median and
/// the worst pair, and which. Pooled, the error is the bright reflection's; a fluorescent pair a
/// thousand times dimmer counts a millionth as much.
fn pair_metrics(totals: &[ClassErrors], pairs: &[Pair]) -> Vec<(&'static str, f64)> {
    let Some(by_pair) = crate::accuracy::by_class(totals) else { return vec![] };
    let worst = &pairs[by_pair.worst_index];
    vec![
        ("rel_rmse_nonhighlight_pair_median", by_pair.median),
        ("rel_rmse_nonhighlight_pair_max", by_pair.worst),
        ("nonhighlight_pair_max_excitation_nm", worst.excitation.wavelength()),
        ("nonhighlight_pair_max_emission_nm", worst.emission),
        ("nonhighlight_pairs_scored", by_pair.scored as f64),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::geometry::Setup;
    use crate::acquisition::materials;
    use crate::schema::calibration::CalibrationInfo;
    use crate::schema::merge::Setting;
    use rand::{Rng, SeedableRng};
    use stage_api::npy::Array;

    fn hemisphere(rng: &mut impl Rng) -> Vec3 {
        let (u, v): (f64, f64) = (rng.random(), rng.random());
        let s = (1.0 - u * u).sqrt();
        [s * (2.0 * std::f64::consts::PI * v).cos(), s * (2.0 * std::f64::consts::PI * v).sin(), u]
    }

    /// Samples of a material's diagonal pairs at random direction pairs, as `calibrate` writes them.
    fn samples(material: &str, count: usize, bands: &[f64]) -> Artifact {
        let m = materials::by_name(material).unwrap();
        samples_of(Some(material), &|wi, wo, nm| m.band_matrix_entry_reflective(wi, wo, nm), count, bands)
    }

    /// The same for any reflection `f(ω_i, ω_o, band)` (no library truth when `material` is None).
    fn samples_of(
        material: Option<&str>,
        f: &(dyn Fn(Vec3, Vec3, f64) -> f64 + Sync),
        count: usize,
        bands: &[f64],
    ) -> Artifact {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let directions: Vec<(Vec3, Vec3)> = (0..count).map(|_| (hemisphere(&mut rng), hemisphere(&mut rng))).collect();
        let settings: Vec<Setting> = bands
            .iter()
            .map(|&nm| Setting { angle_deg: 0.0, excitation: Excitation::Band(nm), emission_nm: nm })
            .collect();
        let value: Vec<f32> = settings
            .iter()
            .flat_map(|s| directions.iter().map(move |&(wi, wo)| f(wi, wo, s.emission_nm) as f32))
            .collect();
        let flat = |pick: fn(&(Vec3, Vec3)) -> Vec3| -> Vec<f32> {
            directions.iter().flat_map(|d| pick(d).map(|c| c as f32)).collect()
        };
        let info = CalibrationInfo {
            units: String::new(),
            settings: settings.clone(),
            angle_index: vec![0; settings.len()],
            angles_deg: vec![0.0],
            setup: Setup::new(count, 1),
            material: material.map(Into::into),
            scale: vec![],
            crosstalk_ratio: vec![],
            leak_coefficient: vec![],
            leak_without_diagonal: vec![],
            rectified: vec![],
            passband_response: vec![],
            acquisition_hours: None,
        };
        let n = value.len();
        Artifact::new("samples")
            .with_npy("value.npy", &Array::new(vec![settings.len(), 1, count], value))
            .with_npy("variance.npy", &Array::new(vec![settings.len(), 1, count], vec![1e-6f32; n]))
            .with_npy("valid.npy", &Array::new(vec![settings.len(), 1, count], vec![1u8; n]))
            .with_npy("wi.npy", &Array::new(vec![1, 1, count, 3], flat(|d| d.0)))
            .with_npy("wo.npy", &Array::new(vec![1, 1, count, 3], flat(|d| d.1)))
            .with_json("calibration.json", &info)
    }

    fn run(artifact: Artifact, params: ResampleParams) -> Outputs {
        let mut inputs = Inputs::default();
        inputs.artifacts.insert("samples".into(), artifact);
        Resample::run(&params, &inputs, &stage_api::TestContext).unwrap()
    }

    #[test]
    fn a_lambertian_material_bins_and_fills_exactly() {
        let outputs =
            run(samples("spectralon", 20_000, &[560.0, 640.0]), ResampleParams { bins: 16, ..Default::default() });
        assert!(outputs.metrics["rel_rmse_measured"] < 1e-5, "{:?}", outputs.metrics);
        assert!(outputs.metrics["rel_rmse_filled"] < 1e-5, "{:?}", outputs.metrics);
        assert_eq!(outputs.metrics["pairs_without_data"], 168.0);
        let brrdf = BinnedBrrdf::read(&outputs.artifacts["brrdf"]).unwrap();
        let pair = brrdf
            .info
            .pairs
            .iter()
            .position(|p| p.emission == 640.0 && p.excitation == Excitation::Band(640.0))
            .unwrap();
        // No highlight to fit: the held-out comparison keeps the bins alone.
        assert_eq!(outputs.metrics["highlight_lobe"], 0.0, "{:?}", outputs.metrics);
        assert!(brrdf.info.highlight.is_none());
        let rho = materials::by_name("spectralon").unwrap().base.diffuse.at(640.0);
        let looked_up = brrdf.lookup(pair, [0.3, 0.1, 0.95], [-0.5, 0.2, 0.84]);
        assert!((looked_up / (rho / std::f64::consts::PI) - 1.0).abs() < 0.01, "{looked_up}");
    }

    #[test]
    fn a_reference_brrdf_is_compared_as_the_truth_is() {
        let params = ResampleParams { bins: 16, ..Default::default() };
        let with = |reference: Option<Artifact>, params: &ResampleParams| {
            let mut inputs = Inputs::default();
            inputs.artifacts.insert("samples".into(), samples("glossy_blue", 50_000, &[460.0, 560.0]));
            if let Some(reference) = reference {
                inputs.artifacts.insert("reference".into(), reference);
            }
            Resample::run(params, &inputs, &stage_api::TestContext)
        };
        let own = with(None, &params).unwrap();
        let table = BinnedBrrdf::read(&own.artifacts["brrdf"]).unwrap();
        // The truth written as a table of its values at the bin centres (no lobe): compared
        // against it, the table scores what the truth metrics score.
        let material = materials::by_name("glossy_blue").unwrap();
        let cells = 16usize.pow(3);
        let mut tensor = vec![0f32; table.info.pairs.len() * cells];
        for bin in 0..cells {
            let (wi, wo) = params.parameterization.directions(binning::bin_centre(bin, 16));
            if wi[2] <= 0.0 || wo[2] <= 0.0 {
                continue;
            }
            let m = material.band_matrix(wi, wo);
            for (k, pair) in table.info.pairs.iter().enumerate() {
                let (o, i) = brrdf_figures::band_indices(pair);
                tensor[k * cells + bin] = m[o][i] as f32;
            }
        }
        let truth_table = Artifact::new("brrdf")
            .with_json("resample.json", &ResampleInfo { highlight: None, ..table.info.clone() })
            .with_npy("brrdf.npy", &Array::new(vec![table.info.pairs.len(), 16, 16, 16], tensor));
        let compared = with(Some(truth_table), &params).unwrap();
        for name in ["rel_rmse", "rel_rmse_nonhighlight", "rel_rmse_measured", "rel_rmse_filled", "rel_rmse_highlight"]
        {
            let (truth, reference) = (compared.metrics[name], compared.metrics[&format!("{name}_vs_reference")]);
            // The table holds the truth in f32: 1e-7 relative at each bin.
            assert!((reference / truth - 1.0).abs() < 1e-4, "{name}: {reference} against the truth's {truth}");
        }
        // Against itself, lobe and all: nothing.
        let itself = with(Some(own.artifacts["brrdf"].clone()), &params).unwrap();
        assert_eq!(itself.metrics["rel_rmse_vs_reference"], 0.0, "{:?}", itself.metrics);
        // A reference binned otherwise is refused, saying what to change.
        let other = with(None, &ResampleParams { bins: 8, ..Default::default() }).unwrap();
        let error = with(Some(other.artifacts["brrdf"].clone()), &params).unwrap_err().to_string();
        assert!(error.contains("reference") && error.contains("bins"), "{error}");
    }

    /// A pair a hundred times dimmer and 10 % off hides in the pooled error, not pair by pair;
    /// a pair under the signal floor is not scored.
    #[test]
    fn pair_by_pair_a_dim_pair_off_by_ten_percent_is_the_worst() {
        let pairs = crate::acquisition::spectra::all_pairs()[..4].to_vec();
        let pair = |level: f64, relative_error: f64| ClassErrors {
            squared_error: (level * relative_error).powi(2),
            squared_truth: level * level,
            count: 1,
        };
        let totals = [pair(1.0, 0.005), pair(0.9, 0.004), pair(0.01, 0.1), pair(1e-4, 3.0)];
        let metrics: std::collections::BTreeMap<&str, f64> = pair_metrics(&totals, &pairs).into_iter().collect();
        assert!((metrics["rel_rmse_nonhighlight_pair_max"] - 0.1).abs() < 1e-12, "{metrics:?}");
        assert_eq!(metrics["nonhighlight_pair_max_excitation_nm"], pairs[2].excitation.wavelength());
        assert_eq!(metrics["nonhighlight_pair_max_emission_nm"], pairs[2].emission);
        assert!((metrics["rel_rmse_nonhighlight_pair_median"] - 0.005).abs() < 1e-12, "{metrics:?}");
        assert_eq!(metrics["nonhighlight_pairs_scored"], 3.0);
        let pooled = (totals[..3].iter().map(|t| t.squared_error).sum::<f64>()
            / totals[..3].iter().map(|t| t.squared_truth).sum::<f64>())
        .sqrt();
        assert!(pooled < 0.005, "pooled {pooled}");
        assert!(pair_metrics(&[ClassErrors::default(); 4], &pairs).is_empty());
    }

    #[test]
    fn a_glossy_highlight_is_resolved_by_the_fitted_lobe_and_not_by_bins() {
        let truth = materials::by_name("glossy_blue").unwrap().coat.unwrap();
        let params = |highlight| ResampleParams { bins: 32, highlight, ..Default::default() };
        let binned = run(samples("glossy_blue", 200_000, &[460.0, 560.0]), params(HighlightMode::None));
        let fitted = run(samples("glossy_blue", 200_000, &[460.0, 560.0]), params(HighlightMode::Auto));
        let (b, f) = (&binned.metrics, &fitted.metrics);
        // Measured: lobe + bins 3.2 % off at θ_h < 10°, α 1.2 % and the index 0.017 off (one
        // setting spans every θ_d here, so the local base fits the body less well than at one
        // turntable angle).
        assert!(b["rel_rmse_highlight"] > 0.3, "{b:?}");
        assert!(f["rel_rmse_highlight"] < 0.05, "{f:?}");
        assert_eq!(f["highlight_lobe"], 1.0);
        assert!((f["highlight_alpha"] / truth.alpha - 1.0).abs() < 0.025, "{f:?}");
        assert!((f["highlight_ior"] - truth.ior).abs() < 0.03, "{f:?}");
        assert!(f["highlight_holdout_rel_rmse_lobe"] < 0.5 * f["highlight_holdout_rel_rmse_binned"], "{f:?}");
        // Off the highlight, no worse than the bins alone.
        assert!(f["rel_rmse_nonhighlight"] <= b["rel_rmse_nonhighlight"] * 1.05, "{f:?} vs {b:?}");
        // The lobe travels with the grid: lookups add it, and the file records it.
        let brrdf = BinnedBrrdf::read(&fitted.artifacts["brrdf"]).unwrap();
        let lobe = brrdf.info.highlight.as_ref().unwrap();
        let pair = brrdf.info.pairs.iter().position(|p| p.emission == 460.0 && p.is_diagonal()).unwrap();
        // Measured: 0.977 (460 nm) and 0.984 (560 nm).
        assert!((lobe.scale[pair] - 1.0).abs() < 0.04, "{lobe:?}");
        let (wi, wo) = ([0.2, 0.0, 0.98f64.sqrt()], [-0.2, 0.0, 0.98f64.sqrt()]);
        let expected = materials::by_name("glossy_blue").unwrap().band_matrix_entry_reflective(wi, wo, 460.0);
        // At the very peak, where random directions rarely land: measured 3.3 % low with the
        // measured distribution (which the hold-out test prefers over GGX here), under 2 % with GGX.
        assert!(
            (brrdf.lookup(pair, wi, wo) / expected - 1.0).abs() < 0.045,
            "{} vs {expected}: {f:?}",
            brrdf.lookup(pair, wi, wo)
        );
    }

    /// A coat whose lobe is not GGX (Beckmann, with its much lighter tail) over a Lambertian body:
    /// the fitted GGX lobe is the wrong shape, and the grid must absorb the difference.
    #[test]
    fn a_non_ggx_highlight_is_still_resolved_where_measured() {
        let (alpha, ior, body) = (0.04f64, 1.5, 0.2 / std::f64::consts::PI);
        let truth = move |wi: Vec3, wo: Vec3| -> f64 {
            let h = materials::normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
            let (c, ci, co) = (h[2], wi[2], wo[2]);
            let tan2 = (1.0 - c * c) / (c * c);
            let d = (-tan2 / (alpha * alpha)).exp() / (std::f64::consts::PI * alpha * alpha * c.powi(4));
            let g = |x: f64| 2.0 * x / (x + (alpha * alpha + (1.0 - alpha * alpha) * x * x).sqrt());
            d * g(ci) * g(co) * materials::fresnel_dielectric(materials::dot(wi, h), ior) / (4.0 * ci * co) + body
        };
        let data = || samples_of(None, &|wi, wo, _| truth(wi, wo), 400_000, &[560.0]);
        let params = |highlight| ResampleParams { bins: 32, highlight, ..Default::default() };
        let error = |outputs: &Outputs| {
            // Independent truth at random highlight directions (θ_h < 10°, both above 5°).
            let brrdf = BinnedBrrdf::read(&outputs.artifacts["brrdf"]).unwrap();
            let pair = brrdf.info.pairs.iter().position(|p| p.emission == 560.0 && p.is_diagonal()).unwrap();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
            let (mut e, mut t) = (0.0, 0.0);
            let mut n = 0;
            while n < 4000 {
                let c = [rng.random::<f64>() * (10.0f64 / 90.0).sqrt(), rng.random::<f64>() * 0.8, rng.random::<f64>()];
                let (wi, wo) = Parameterization::Rusinkiewicz.directions(c);
                if wi[2] < 0.09 || wo[2] < 0.09 {
                    continue;
                }
                let (estimate, exact) = (brrdf.lookup(pair, wi, wo), truth(wi, wo));
                e += (estimate - exact).powi(2);
                t += exact * exact;
                n += 1;
            }
            (e / t).sqrt()
        };
        let binned = run(data(), params(HighlightMode::None));
        let fitted = run(data(), params(HighlightMode::Auto));
        let (b, f) = (error(&binned), error(&fitted));

        assert_eq!(fitted.metrics["highlight_lobe"], 1.0, "{:?}", fitted.metrics);
        // Measured: bins alone 105 % off; the GGX lobe + bins 102 % (the wrong shape, and an
        // index pushed to the range's edge to make up for it); with the measured distribution
        // 13.7 %, the index 1.56 (truth 1.5). Random directions rarely land within 0.5° of the
        // peak, where this check samples densely: the rig's pixels do better (main job 0.15 %).
        assert!(f < 0.3 * b, "lobe {f} vs bins {b}");
        assert!(f < 0.18, "lobe {f} vs bins {b}: {:?}", fitted.metrics);
        assert!((fitted.metrics["highlight_ior"] - ior).abs() < 0.12, "{:?}", fitted.metrics);
    }

    #[test]
    fn a_lobe_asked_for_without_samples_near_the_peak_is_an_error_naming_the_choices() {
        let mut inputs = Inputs::default();
        // No wavelength-preserving pair at all: nothing to fit a highlight to.
        let artifact = samples("spectralon", 2_000, &[]);
        inputs.artifacts.insert("samples".into(), artifact);
        let params = ResampleParams { bins: 8, highlight: HighlightMode::Lobe, ..Default::default() };
        let error = Resample::run(&params, &inputs, &stage_api::TestContext).unwrap_err().to_string();
        assert!(error.contains("highlight = \"lobe\"") && error.contains("\"auto\""), "{error}");
        let params = ResampleParams { bins: 8, ..Default::default() };
        let outputs = Resample::run(&params, &inputs, &stage_api::TestContext).unwrap();
        assert_eq!(outputs.metrics["highlight_lobe"], 0.0);
    }

    #[test]
    fn a_glossy_material_is_accurate_away_from_the_highlight_when_densely_sampled() {
        let outputs = run(samples("glossy_blue", 200_000, &[460.0]), ResampleParams { bins: 32, ..Default::default() });
        assert!(outputs.metrics["rel_rmse_nonhighlight"] < 0.05, "{:?}", outputs.metrics);
        assert!(outputs.metrics["filled_fraction"] < 0.9995, "{:?}", outputs.metrics);
    }
}

#[cfg(test)]
mod merl_tests {
    use super::*;

    /// Reads a MERL file the way the reference reader does, written here from the format's
    /// description rather than with this crate's encoder.
    fn read_merl(bytes: &[u8]) -> ([i32; 3], Vec<f64>) {
        let dims = [0, 1, 2].map(|k| i32::from_le_bytes(bytes[4 * k..4 * k + 4].try_into().unwrap()));
        let values = bytes[12..].chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect();
        (dims, values)
    }

    #[test]
    fn a_constant_white_brrdf_reads_back_as_white_at_every_visible_bin() {
        let pairs = spectra::all_pairs();
        let n = 8;
        let mut tensor = vec![0.0f32; pairs.len() * n * n * n];
        for (k, p) in pairs.iter().enumerate() {
            if p.excitation == Excitation::Band(p.emission) {
                tensor[k * n * n * n..(k + 1) * n * n * n].fill((0.99 / std::f64::consts::PI) as f32);
            }
        }
        let info = ResampleInfo {
            units: String::new(),
            layout: String::new(),
            parameterization: Parameterization::Rusinkiewicz,
            bins: n,
            pairs,
            material: None,
            solver_iterations_max: 0,
            solver_residual_max: 0.0,
            highlight: None,
        };
        let bytes = BinnedBrrdf { info, tensor }.merl();
        let (dims, values) = read_merl(&bytes);
        assert_eq!(dims, [90, 90, 180]);
        assert_eq!(values.len(), 3 * 1_458_000);
        let count = 1_458_000;
        // θ_h bin 20, θ_d bin 30, φ_d bin 45: both directions above the surface.
        let index = 45 + 180 * 30 + 180 * 90 * 20;
        let expected = 0.99 / std::f64::consts::PI;
        for (c, scale) in [1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0].iter().enumerate() {
            let read = values[c * count + index] * scale;
            assert!((read / expected - 1.0).abs() < 1e-5, "channel {c}: {read} vs {expected}");
        }
    }
}

/// An output array written straight to the store (no encoded copy in memory).
fn write_array<T: stage_api::Element>(
    ctx: &dyn Context,
    shape: &[usize],
    data: &[T],
) -> Result<stage_api::FileData, StageError> {
    let mut writer = stage_api::NpyWriter::create(ctx, shape)?;
    writer.write(data)?;
    writer.finish()
}
