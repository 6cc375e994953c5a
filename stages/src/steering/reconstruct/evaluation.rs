//! How close the reconstruction is: errors against a truth (the material's model, or a dense
//! reference capture at the sparse angles), by region (specular or not) and by kind of pair
//! (diagonal, fluorescence, far fluorescence), accumulated one angle at a time.

use super::inputs::{Basis, Samples};
use super::solver::ReconstructedAngle;
use super::ReconstructParams;
use crate::acquisition::spectra::{self, Excitation, Pair};
use rayon::prelude::*;
use serde::Serialize;
use stage_api::Outputs;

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
pub(super) struct AngleErrors {
    angle_deg: f64,
    specular: Errors,
    nonspecular: Errors,
    psnr_specular_db: f64,
    psnr_nonspecular_db: f64,
    rel_rmse: f64,
}

pub(super) struct Comparison {
    pub per_angle: Vec<AngleErrors>,
    evaluation: Option<AngleErrors>,
    all: (Errors, Errors),
    diagonal: Errors,
    fluorescence: Errors,
    /// Stokes shifts above 40 nm, away from where the filters' passbands overlap the diagonal.
    fluorescence_far: Errors,
}

impl Comparison {
    pub fn metrics(&self, mut outputs: Outputs, suffix: &str) -> Outputs {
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

pub(super) type TruthAt<'a> = dyn Fn(usize, usize, [f64; 3], [f64; 3]) -> Vec<f64> + Sync + 'a;

/// Compares the reconstruction with `truth_at(angle, pixel, ωi, ωo)` (every basis pair) on up to
/// `truth_pixels` pixels per region and angle, the specular region being the pixels whose half
/// vector lies within the cone around the normal. Angles are added one at a time, as they are
/// reconstructed.
pub(super) struct Comparer<'t> {
    truth_at: &'t TruthAt<'t>,
    cone: f64,
    truth_pixels: usize,
    evaluation_angle: f64,
    per_angle: Vec<AngleErrors>,
    diagonal: Errors,
    fluorescence: Errors,
    fluorescence_far: Errors,
    specular_all: Errors,
    nonspecular_all: Errors,
}

impl<'t> Comparer<'t> {
    pub fn new(params: &ReconstructParams, evaluation_angle: f64, truth_at: &'t TruthAt<'t>) -> Comparer<'t> {
        Comparer {
            truth_at,
            cone: params.specular_cone_deg.to_radians().cos(),
            truth_pixels: params.truth_pixels,
            evaluation_angle,
            per_angle: vec![],
            diagonal: Errors::default(),
            fluorescence: Errors::default(),
            fluorescence_far: Errors::default(),
            specular_all: Errors::default(),
            nonspecular_all: Errors::default(),
        }
    }

    /// Adds sparse angle `a`.
    pub fn add(&mut self, basis: &Basis, sparse: &Samples, a: usize, reconstructed: &ReconstructedAngle) {
        let pixels = sparse.pixels;
        let valid = |p: usize| reconstructed.valid[p] == 1;
        let half_cosine = |p: usize| {
            let (wi, wo) = (sparse.wi(a, p), sparse.wo(a, p));
            let h = [wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]];
            h[2] / (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt()
        };
        let lit: Vec<usize> = (0..pixels).filter(|&p| valid(p)).collect();
        let (specular, nonspecular): (Vec<usize>, Vec<usize>) = lit.iter().partition(|&&p| half_cosine(p) > self.cone);
        let mut regions = [Errors::default(), Errors::default()];
        for (region, members) in [specular, nonspecular].iter().enumerate() {
            let stride = (members.len() / self.truth_pixels).max(1);
            let chosen: Vec<usize> = members.iter().copied().step_by(stride).collect();
            let truth_at = self.truth_at;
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
                        self.diagonal.add(estimate, truth[c]);
                    } else {
                        self.fluorescence.add(estimate, truth[c]);
                        if pair.emission - pair.excitation.wavelength() > 2.0 * spectra::BAND_WIDTH {
                            self.fluorescence_far.add(estimate, truth[c]);
                        }
                    }
                }
            }
        }
        self.specular_all.merge(&regions[0]);
        self.nonspecular_all.merge(&regions[1]);
        let mut both = regions[0];
        both.merge(&regions[1]);
        self.per_angle.push(AngleErrors {
            angle_deg: reconstructed.summary.angle_deg,
            specular: regions[0],
            nonspecular: regions[1],
            psnr_specular_db: regions[0].psnr_db(),
            psnr_nonspecular_db: regions[1].psnr_db(),
            rel_rmse: both.rel_rmse(),
        });
    }

    pub fn finish(self) -> Comparison {
        let evaluation = self.per_angle.iter().find(|e| e.angle_deg == self.evaluation_angle).cloned();
        Comparison {
            per_angle: self.per_angle,
            evaluation,
            all: (self.specular_all, self.nonspecular_all),
            diagonal: self.diagonal,
            fluorescence: self.fluorescence,
            fluorescence_far: self.fluorescence_far,
        }
    }
}

/// The interior sparse angle farthest from every dense angle; the middle sparse angle when none
/// lies between dense ones.
pub(super) fn intermediate_angle(dense: &[f64], sparse: &[f64]) -> f64 {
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

pub(super) fn entry(matrix: &[Vec<f64>], pair: &Pair) -> f64 {
    let o = spectra::emission_bands().iter().position(|&x| x == pair.emission);
    let i = spectra::excitation_bands().iter().position(|&x| x == pair.excitation.wavelength());
    match (o, i, pair.excitation) {
        (Some(o), Some(i), Excitation::Band(_)) => matrix[o][i],
        _ => f64::NAN,
    }
}
