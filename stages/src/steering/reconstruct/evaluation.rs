//! How close the reconstruction is: errors against a truth (the material's model, or a dense
//! reference capture at the sparse angles), by region (specular or not) and by kind of pair
//! (diagonal, fluorescence next to the diagonal and far from it), accumulated one angle at a time.
//!
//! A pair or class carries signal when its truth reaches [`SIGNAL_FLOOR`] of the reflection's
//! (the brightest pair off the highlight, for PSNR); below, its relative figures are not given.
//!
//! PSNR is per pair, as the field defines it for an image: each pair's own peak over its own MSE,
//! summarised by the median and the minimum over pairs. A PSNR pooled over all pairs takes the
//! brightest reflection's peak and hides dim fluorescent pairs under it; it is kept only as
//! `…_pooled_db`, to compare with records made before.

use super::inputs::{Basis, Samples};
use super::solver::ReconstructedAngle;
use super::ReconstructParams;
use crate::accuracy::{median_of_sorted as median, ClassErrors, SIGNAL_FLOOR};
use crate::acquisition::spectra::{self, Excitation, Pair};
use rayon::prelude::*;
use serde::Serialize;
use stage_api::Outputs;

/// Error sums of one region.
#[derive(Debug, Clone, Copy, Default, Serialize)]
struct Errors {
    squared_error: f64,
    squared_truth: f64,
    /// The estimates' propagated variances: the part of the squared error the measurement
    /// noise alone accounts for.
    variance: f64,
    count: usize,
    peak: f64,
}

impl Errors {
    fn add(&mut self, estimate: f64, truth: f64, variance: f64) {
        self.squared_error += (estimate - truth).powi(2);
        self.squared_truth += truth * truth;
        self.variance += variance;
        self.count += 1;
        self.peak = self.peak.max(truth.abs());
    }
    fn merge(&mut self, other: &Errors) {
        self.squared_error += other.squared_error;
        self.squared_truth += other.squared_truth;
        self.variance += other.variance;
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
    /// The PSNR the measurement noise alone would leave: the peak over the mean propagated
    /// variance (what an unbiased reconstruction from these measurements scores on average).
    fn noise_ceiling_db(&self) -> f64 {
        if self.count == 0 {
            return f64::NAN;
        }
        10.0 * (self.peak * self.peak / (self.variance / self.count as f64)).log10()
    }
    /// Relative error of a fluorescence class, not reported where its RMS truth is below the
    /// signal floor of the reflection's (`reference`).
    fn rel_rmse_against(&self, reference: &Errors) -> f64 {
        let reference_rms =
            if reference.count > 0 { (reference.squared_truth / reference.count as f64).sqrt() } else { 0.0 };
        crate::accuracy::relative_rmse(self.squared_error, self.squared_truth, self.count, reference_rms)
    }
    fn rel_rmse(&self) -> f64 {
        if self.squared_truth > 0.0 {
            (self.squared_error / self.squared_truth).sqrt()
        } else {
            f64::NAN
        }
    }
}

/// Error sums of one region, pair by pair (in basis order).
#[derive(Debug, Clone)]
struct RegionErrors(Vec<Errors>);

impl RegionErrors {
    fn new(pairs: usize) -> RegionErrors {
        RegionErrors(vec![Errors::default(); pairs])
    }
    fn merge(&mut self, other: &RegionErrors) {
        for (a, b) in self.0.iter_mut().zip(&other.0) {
            a.merge(b);
        }
    }
    fn pooled(&self) -> Errors {
        self.0.iter().fold(Errors::default(), |mut all, e| {
            all.merge(e);
            all
        })
    }
    fn brightest_peak(&self) -> f64 {
        self.0.iter().map(|e| e.peak).fold(0.0, f64::max)
    }

    /// Each pair's relative RMSE against its own level (see [`crate::accuracy::by_class`]): the
    /// median, the worst and which. Pooled, the bright reflection sets `rel_rmse`; here a
    /// fluorescent pair counts as much.
    fn rel_rmse_by_pair(&self, pairs: &[Pair]) -> PairRelative {
        let classes: Vec<ClassErrors> = self
            .0
            .iter()
            .map(|e| ClassErrors { squared_error: e.squared_error, squared_truth: e.squared_truth, count: e.count })
            .collect();
        match crate::accuracy::by_class(&classes) {
            Some(by_pair) => {
                PairRelative { median: by_pair.median, worst: Some((by_pair.worst, pairs[by_pair.worst_index])) }
            }
            None => PairRelative { median: f64::NAN, worst: None },
        }
    }

    /// Per-pair PSNR over the pairs that carry signal: a peak here of at least [`SIGNAL_FLOOR`]
    /// times `reference` (the brightest pair off the highlight, so both regions score the same
    /// kind of pair). A pair whose truth is (nearly) zero has no peak to speak of; its PSNR would
    /// be minus hundreds of dB for an error of 10⁻⁸. It is counted, not scored; its error stays
    /// in `rel_rmse` and the pooled PSNR. `by_pair` lists every pair.
    fn psnr(&self, pairs: &[Pair], reference: f64, by_pair: bool) -> PairPsnr {
        let floor = SIGNAL_FLOOR * if reference > 0.0 { reference } else { self.brightest_peak() };
        let carries_signal = |e: &Errors| e.count > 0 && e.peak > 0.0 && e.peak >= floor;
        let mut scored: Vec<(f64, &Pair)> =
            self.0.iter().zip(pairs).filter(|(e, _)| carries_signal(e)).map(|(e, pair)| (e.psnr_db(), pair)).collect();
        let without_signal = pairs.len() - scored.len();
        scored.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut ceilings: Vec<f64> =
            self.0.iter().filter(|e| carries_signal(e)).map(Errors::noise_ceiling_db).collect();
        ceilings.sort_by(f64::total_cmp);
        PairPsnr {
            median_db: median(&scored.iter().map(|s| s.0).collect::<Vec<_>>()),
            noise_ceiling_median_db: median(&ceilings),
            min_db: scored.first().map_or(f64::NAN, |s| s.0),
            min_pair: scored.first().map(|s| s.1.label()),
            pairs_scored: scored.len(),
            pairs_without_signal: without_signal,
            pooled_db: self.pooled().psnr_db(),
            by_pair: if by_pair {
                self.0
                    .iter()
                    .zip(pairs)
                    .map(|(e, pair)| PairScore {
                        pair: pair.label(),
                        peak: e.peak,
                        psnr_db: e.psnr_db(),
                        scored: carries_signal(e),
                    })
                    .collect()
            } else {
                vec![]
            },
        }
    }
}

#[derive(Debug, Clone, Serialize)]
struct PairScore {
    pair: String,
    peak: f64,
    psnr_db: f64,
    /// Counted in the median and minimum (carries signal).
    scored: bool,
}

/// PSNR of one region, pair by pair: median and minimum over the pairs with signal.
#[derive(Debug, Clone, Serialize)]
struct PairPsnr {
    median_db: f64,
    /// Median over the same pairs of the PSNR their propagated noise alone would leave.
    noise_ceiling_median_db: f64,
    min_db: f64,
    /// The pair with the lowest PSNR.
    min_pair: Option<String>,
    pairs_scored: usize,
    pairs_without_signal: usize,
    /// Over all pairs at once, with the brightest pair's peak: flatters dim pairs.
    pooled_db: f64,
    #[serde(skip_serializing_if = "Vec::is_empty")]
    by_pair: Vec<PairScore>,
}

/// Relative RMSE pair by pair: the median over the pairs carrying signal, and the worst.
#[derive(Debug, Clone, Copy, Default)]
struct PairRelative {
    median: f64,
    worst: Option<(f64, Pair)>,
}

#[derive(Debug, Clone, Serialize)]
pub(super) struct AngleErrors {
    angle_deg: f64,
    specular: Errors,
    nonspecular: Errors,
    psnr_specular: PairPsnr,
    psnr_nonspecular: PairPsnr,
    rel_rmse: f64,
}

pub(super) struct Comparison {
    pub per_angle: Vec<AngleErrors>,
    evaluation: Option<AngleErrors>,
    /// Over every sparse angle, pair by pair: specular and non-specular.
    all: (PairPsnr, PairPsnr),
    /// Off the highlight over every sparse angle, pair by pair.
    nonspecular_by_pair: PairRelative,
    all_pooled: Errors,
    diagonal: Errors,
    fluorescence: Errors,
    /// Stokes shifts up to 40 nm, where the filters' passbands overlap the diagonal.
    fluorescence_near: Errors,
    /// Stokes shifts above 40 nm, away from where the filters' passbands overlap the diagonal.
    fluorescence_far: Errors,
}

impl Comparison {
    pub fn metrics(&self, mut outputs: Outputs, suffix: &str) -> Outputs {
        let name = |base: &str| format!("{base}{suffix}");
        let psnr = |outputs: Outputs, region: &str, at: &str, p: &PairPsnr| {
            outputs
                .metric(&name(&format!("psnr_{region}_median_db{at}")), p.median_db)
                .metric(&name(&format!("psnr_{region}_min_db{at}")), p.min_db)
        };
        if let Some(e) = &self.evaluation {
            outputs = psnr(outputs, "specular", "", &e.psnr_specular);
            outputs = psnr(outputs, "nonspecular", "", &e.psnr_nonspecular);
            if suffix.is_empty() {
                // How much of the PSNR's shortfall is the measurements' noise (the same against a
                // dense reference, so given once).
                outputs = outputs
                    .metric("psnr_specular_noise_ceiling_db", e.psnr_specular.noise_ceiling_median_db)
                    .metric("psnr_nonspecular_noise_ceiling_db", e.psnr_nonspecular.noise_ceiling_median_db);
            }
            outputs = outputs
                .metric(&name("psnr_specular_pooled_db"), e.psnr_specular.pooled_db)
                .metric(&name("psnr_nonspecular_pooled_db"), e.psnr_nonspecular.pooled_db);
        }
        outputs = psnr(outputs, "specular", "_all_angles", &self.all.0);
        outputs = psnr(outputs, "nonspecular", "_all_angles", &self.all.1);
        if let Some((worst, pair)) = &self.nonspecular_by_pair.worst {
            outputs = outputs
                .metric(&name("rel_rmse_nonspecular_pair_median"), self.nonspecular_by_pair.median)
                .metric(&name("rel_rmse_nonspecular_pair_max"), *worst)
                .metric(&name("nonspecular_pair_max_excitation_nm"), pair.excitation.wavelength())
                .metric(&name("nonspecular_pair_max_emission_nm"), pair.emission);
        }
        outputs
            .metric(&name("rel_rmse"), self.all_pooled.rel_rmse())
            .metric(&name("rel_rmse_diagonal"), self.diagonal.rel_rmse())
            .metric(&name("rel_rmse_fluorescence"), self.fluorescence.rel_rmse_against(&self.diagonal))
            .metric(&name("rel_rmse_fluorescence_near"), self.fluorescence_near.rel_rmse_against(&self.diagonal))
            .metric(&name("rel_rmse_fluorescence_far"), self.fluorescence_far.rel_rmse_against(&self.diagonal))
    }

    /// Per-pair PSNR over every sparse angle, for `reconstruct.json`.
    pub fn psnr_summary(&self) -> serde_json::Value {
        serde_json::json!({ "specular": self.all.0, "nonspecular": self.all.1 })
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
    pairs: Vec<Pair>,
    diagonal: Errors,
    fluorescence: Errors,
    fluorescence_near: Errors,
    fluorescence_far: Errors,
    specular_all: Option<RegionErrors>,
    nonspecular_all: Option<RegionErrors>,
}

impl<'t> Comparer<'t> {
    pub fn new(params: &ReconstructParams, evaluation_angle: f64, truth_at: &'t TruthAt<'t>) -> Comparer<'t> {
        Comparer {
            truth_at,
            cone: params.specular_cone_deg.to_radians().cos(),
            truth_pixels: params.truth_pixels,
            evaluation_angle,
            per_angle: vec![],
            pairs: vec![],
            diagonal: Errors::default(),
            fluorescence: Errors::default(),
            fluorescence_near: Errors::default(),
            fluorescence_far: Errors::default(),
            specular_all: None,
            nonspecular_all: None,
        }
    }

    /// Adds sparse angle `a`.
    pub fn add(&mut self, basis: &Basis, sparse: &Samples, a: usize, reconstructed: &ReconstructedAngle) {
        let pixels = sparse.pixels;
        let valid = |p: usize| reconstructed.arrays.valid[p] == 1;
        let half_cosine = |p: usize| {
            let (wi, wo) = (sparse.wi(a, p), sparse.wo(a, p));
            let h = [wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]];
            h[2] / (h[0] * h[0] + h[1] * h[1] + h[2] * h[2]).sqrt()
        };
        let lit: Vec<usize> = (0..pixels).filter(|&p| valid(p)).collect();
        let (specular, nonspecular): (Vec<usize>, Vec<usize>) = lit.iter().partition(|&&p| half_cosine(p) > self.cone);
        let mut regions = [RegionErrors::new(basis.pairs.len()), RegionErrors::new(basis.pairs.len())];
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
                    let estimate = reconstructed.arrays.value[c * pixels + p] as f64;
                    let variance = reconstructed.arrays.variance[c * pixels + p] as f64;
                    regions[region].0[c].add(estimate, truth[c], variance);
                    if pair.emission == pair.excitation.wavelength() {
                        self.diagonal.add(estimate, truth[c], variance);
                    } else {
                        self.fluorescence.add(estimate, truth[c], variance);
                        if pair.is_far_fluorescence() {
                            self.fluorescence_far.add(estimate, truth[c], variance);
                        } else {
                            self.fluorescence_near.add(estimate, truth[c], variance);
                        }
                    }
                }
            }
        }
        let (specular, nonspecular) = (regions[0].pooled(), regions[1].pooled());
        let mut both = specular;
        both.merge(&nonspecular);
        self.per_angle.push(AngleErrors {
            angle_deg: reconstructed.summary.angle_deg,
            specular,
            nonspecular,
            psnr_specular: regions[0].psnr(&basis.pairs, regions[1].brightest_peak(), false),
            psnr_nonspecular: regions[1].psnr(&basis.pairs, regions[1].brightest_peak(), false),
            rel_rmse: both.rel_rmse(),
        });
        self.pairs.clone_from(&basis.pairs);
        let [specular, nonspecular] = regions;
        for (all, region) in [(&mut self.specular_all, specular), (&mut self.nonspecular_all, nonspecular)] {
            match all {
                Some(all) => all.merge(&region),
                None => *all = Some(region),
            }
        }
    }

    pub fn finish(self) -> Comparison {
        let evaluation = self.per_angle.iter().find(|e| e.angle_deg == self.evaluation_angle).cloned();
        let empty = RegionErrors::new(self.pairs.len());
        let specular = self.specular_all.unwrap_or_else(|| empty.clone());
        let nonspecular = self.nonspecular_all.unwrap_or(empty);
        let mut all_pooled = specular.pooled();
        all_pooled.merge(&nonspecular.pooled());
        Comparison {
            per_angle: self.per_angle,
            evaluation,
            all: (
                specular.psnr(&self.pairs, nonspecular.brightest_peak(), true),
                nonspecular.psnr(&self.pairs, nonspecular.brightest_peak(), true),
            ),
            nonspecular_by_pair: nonspecular.rel_rmse_by_pair(&self.pairs),
            all_pooled,
            diagonal: self.diagonal,
            fluorescence: self.fluorescence,
            fluorescence_near: self.fluorescence_near,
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

#[cfg(test)]
mod tests {
    use super::*;

    fn band(excitation: f64, emission: f64) -> Pair {
        Pair { excitation: Excitation::Band(excitation), emission }
    }

    /// Three pairs: a bright reflection with error 10⁻³ of its peak (60 dB), a dim fluorescent
    /// pair with the same absolute error (peak 0.01: 20 dB) and a pair whose truth is 10⁻²⁰.
    /// The pooled PSNR takes the bright peak (60 dB: the dim pair hidden); per pair, the median
    /// of the two scored pairs is 40 dB and the minimum 20 dB at the dim pair. Their noise
    /// ceilings (peak over propagated σ) are 60 and 40 dB.
    #[test]
    fn per_pair_psnr_shows_the_dim_pair_the_pooled_one_hides() {
        let pairs = [band(500.0, 500.0), band(450.0, 540.0), band(600.0, 780.0)];
        let mut region = RegionErrors::new(3);
        for (truth, error) in [(1.0, 1e-3), (-1.0, -1e-3), (0.5, 1e-3)] {
            region.0[0].add(truth + error, truth, 1e-6);
        }
        for (truth, error) in [(0.01, 1e-3), (0.0, -1e-3), (0.005, 1e-3)] {
            region.0[1].add(truth + error, truth, 1e-8);
        }
        for error in [1e-3, -1e-3, 1e-3] {
            region.0[2].add(1e-20 + error, 1e-20, 1e-6);
        }
        let psnr = region.psnr(&pairs, 1.0, true);
        assert!((psnr.min_db - 20.0).abs() < 1e-9 && (psnr.median_db - 40.0).abs() < 1e-9, "{psnr:?}");
        assert_eq!(psnr.min_pair.as_deref(), Some("450→540 nm"));
        assert_eq!((psnr.pairs_scored, psnr.pairs_without_signal), (2, 1));
        assert!((psnr.pooled_db - 60.0).abs() < 1e-9, "pooled over 9 samples of error 10⁻³: {psnr:?}");
        // The noise alone: σ = 10⁻³ on the bright pair (60 dB), 10⁻⁴ on the dim one (40 dB).
        assert!((psnr.noise_ceiling_median_db - 50.0).abs() < 1e-9, "{psnr:?}");
        assert!(
            psnr.by_pair[2].psnr_db < -300.0 && !psnr.by_pair[2].scored,
            "the signal-less pair is listed, not scored"
        );
        // A region with no sample: no PSNR, not a perfect one.
        let empty = RegionErrors::new(3).psnr(&pairs, 0.0, false);
        assert!(empty.median_db.is_nan() && empty.min_db.is_nan() && empty.min_pair.is_none());
        // Relative RMSE pair by pair: 10⁻³ over an RMS truth of √(2.25/3) on the bright pair,
        // over √(1.25·10⁻⁴/3) on the dim one (15.5 %, the worst); the signal-less pair not scored.
        let relative = region.rel_rmse_by_pair(&pairs);
        let (worst, pair) = relative.worst.unwrap();
        assert_eq!(pair, pairs[1]);
        assert!((worst - (3e-6 / 1.25e-4f64).sqrt()).abs() < 1e-12, "{relative:?}");
        let bright = (3e-6 / 2.25f64).sqrt();
        assert!((relative.median - 0.5 * (bright + worst)).abs() < 1e-12, "{relative:?}");
        assert!(RegionErrors::new(3).rel_rmse_by_pair(&pairs).worst.is_none());
    }
}
