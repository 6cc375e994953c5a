//! `choose_angles`: which turntable angles to capture next (beyond Hullin et al. 2010, who fix a
//! grid). Each angle α measures one slice θ_d ≈ α/2 of the isotropic BRRDF, and resampling fills
//! the slices between measured ones by diffusion, which across θ_d is linear interpolation. So
//! the error an unmeasured angle leaves is the interpolation error of the measured slices, and it
//! can be estimated from the data itself:
//!
//! * **Curvature from what was measured.** Every measured slice with a measured neighbour on both
//!   sides is predicted from them by linear interpolation (leave one out). The squared
//!   discrepancy summed over the (θ_h, φ_d) cells the three share, minus what their propagated
//!   variances alone would give, relative to the cells' summed squared level (relative RMSE as
//!   the BRRDF's truth metrics define it), is the squared interpolation bias e² there; since
//!   linear interpolation misses by ½·d₁·d₂·f″, κ = e / (½ d₁ d₂) estimates |f″| relative to the
//!   signal. A gap between measured angles takes the larger κ of its two ends.
//! * **Predicted error.** Over a gap of width h, linear interpolation leaves a mean squared
//!   relative error κ²h⁴/120; beyond the outermost measured angle the fill holds the last slice,
//!   which leaves s²L³/3 over a stretch L at relative slope s (from the two outermost slices).
//!   The predicted relative RMSE is the root of their sum over the range's width.
//! * **Choice.** Repeatedly split the gap contributing most (at its midpoint on the turntable's
//!   step; a range end for an extrapolated stretch), which divides that gap's contribution by 16
//!   under the curvature estimated so far, so the predicted error falls with every angle
//!   chosen; stop at `per_round` angles, when the prediction meets `target_rel_rmse`, or when
//!   every gap is narrower than twice `min_gap_deg`.
//! * **Bins, not a continuum.** The BRRDF table holds θ_d in `theta_d_bins` bins (resample's
//!   `bins`) and interpolates only across bins no slice fell in. So a gap whose bins all hold a
//!   measured slice contributes nothing, and a gap is split only at a step in a bin neither end
//!   holds (the one nearest its midpoint): halving a gap inside one bin refines nothing the table
//!   stores.
//! * **Where a slice lands.** With the camera and lamp at a finite distance a pixel's θ_d is not
//!   α/2 (on the main rig 0.7° above it at α = 0, 1° at 150°). From the rig's geometry
//!   (`Coverage`) each candidate has the bin its slice mostly falls in, the part that falls there
//!   and where in the bin it lies; a split takes a step whose slice lies whole (90 %) in one bin,
//!   within 0.3 of a bin of its centre, if one qualifies. A slice astride two bins gives each
//!   fewer pixels, off its centre, where the table compares it.
//! * **Weighed as the truth metrics weigh.** Errors are weighed by (cos θ_i cos θ_o)², as the
//!   BRRDF's truth metrics weigh them (as light reaches the camera), and a stretch of angles by
//!   the rig's coverage there times the measured slices' weighted energy per covered cell. Wide
//!   angles reach fewer cells and grazing ones: at 150° a slice weighs a few hundred times less
//!   than at 20°.
//! * **The measured bins' own noise** (with the optional `basis` input, `noise.rs`). Each slice's
//!   reconstructed noise in one bin of the table, (G∘G)·σ² of Eq. 8 relative to the level, adds
//!   Σρ/n² per bin holding n slices. Once no gap can take an angle, a second slice goes into the
//!   bin where it lowers the prediction most, and the plan stops when none does.
//! * **Before the data can say.** With fewer than three slices, or none with neighbours on both
//!   sides, nothing estimates the curvature: angles are then chosen farthest from every measured
//!   one (range ends first: at a range end, the step in its bin that reaches most cells whole, so
//!   2.5° rather than 0°, whose slice is one strip of φ_d), and `angles.json` says so.
//!
//! Only the pairs that every angle measures (`pairs`, e.g. from `select_pairs`) are compared, and
//! cells within `highlight_deg` (20°) of the specular direction are left out: resample's fitted
//! highlight lobe represents them, not the interpolation. A sequence of rounds (choose → capture
//! → merge → calibrate → choose …, joined by `concat_samples`) is an ordinary DAG: every step is
//! cached, and a rerun re-acquires nothing.

mod noise;
mod pairs;

pub use noise::{Propagation, SliceNoise};
pub use pairs::PairNoise;

use crate::acquisition::capture::PairList;
use crate::acquisition::geometry::Setup;
use crate::acquisition::spectra::Pair;
use crate::processing::binning::Parameterization;
use crate::schema::angles::{AnglePlan, AngleStep};
use crate::schema::calibration::CalibrationInfo;
use crate::steering::reconstruct::inputs::Basis;
use noise::BinNoise;
use serde::{Deserialize, Serialize};
use stage_api::{Artifact, Context, Inputs, Outputs, ParamError, Params, Port, StageError, StageKind};

/// θ_h (warped as resample warps it) × φ_d cells per pair in which slices are compared.
const THETA_H_CELLS: usize = 16;
const PHI_D_CELLS: usize = 8;
const CELLS: usize = THETA_H_CELLS * PHI_D_CELLS;
// A pixel's cell is kept in a byte, u8::MAX meaning none.
const _: () = assert!(CELLS < u8::MAX as usize);
/// Pixels a cell needs in a slice to be compared.
const MIN_PIXELS: u32 = 4;
/// Cells three slices must share for a curvature estimate.
const MIN_SHARED_CELLS: usize = 8;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ChooseAnglesParams {
    /// The turntable angles that may be chosen: [lowest, highest], degrees.
    pub range_deg: [f64; 2],
    /// The turntable's step: chosen angles are multiples of it.
    pub step_deg: f64,
    /// No angle closer than this to one already measured (one θ_d bin of a 32³ table is 5.6° of α).
    pub min_gap_deg: f64,
    /// At most this many angles this round.
    pub per_round: usize,
    /// Stop when the predicted relative RMSE of the interpolation across angles is at most this.
    pub target_rel_rmse: f64,
    /// Cells whose half vector is within this of the normal are left out: resample's fitted lobe
    /// represents the highlight, and its tail, not the interpolation, would set the error there
    /// (a clear coat's GGX lobe of α = 0.03 still outshines the diffuse term at θ_h = 15°).
    pub highlight_deg: f64,
    /// The θ_d bins of the BRRDF table the angles feed (resample's `bins`; 0: none). A slice
    /// θ_d = α/2 lands in one bin of 180°/bins of α, and the table interpolates only across
    /// bins that hold no slice: so a gap whose bins are all measured leaves no interpolation
    /// error, and an angle is chosen only in a bin no measured angle holds.
    pub theta_d_bins: usize,
    /// Pairs per chosen angle, on average over the round (0: every angle measures every pair of
    /// `pairs`). With a basis, each chosen angle then measures a leading part of `pairs`
    /// (select_pairs' order, e.g. `pairs = 8` there), at least `min_pairs`, the round's
    /// `pairs_per_angle` × angles spent where each pair lowers the predicted noise most.
    pub pairs_per_angle: usize,
    /// The fewest pairs a chosen angle measures with `pairs_per_angle` (0: the basis's k, so
    /// that Eq. 8 stays determined). The angles are compared on these leading pairs.
    pub min_pairs: usize,
}

impl Default for ChooseAnglesParams {
    fn default() -> Self {
        ChooseAnglesParams {
            range_deg: [0.0, 150.0],
            step_deg: 2.5,
            min_gap_deg: 5.0,
            per_round: 4,
            target_rel_rmse: 0.005,
            highlight_deg: 20.0,
            theta_d_bins: 32,
            pairs_per_angle: 0,
            min_pairs: 0,
        }
    }
}

impl Params for ChooseAnglesParams {
    fn validate(&self) -> Result<(), ParamError> {
        let [lo, hi] = self.range_deg;
        if !(lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo < hi && hi <= 180.0) {
            return Err(ParamError::new("range_deg", "give [lowest, highest] with 0 ≤ lowest < highest ≤ 180"));
        }
        if !(self.step_deg.is_finite() && self.step_deg > 0.0 && self.step_deg <= hi - lo) {
            return Err(ParamError::new("step_deg", "a positive step no wider than the range"));
        }
        if !(self.min_gap_deg.is_finite() && self.min_gap_deg >= self.step_deg) {
            return Err(ParamError::new("min_gap_deg", "at least one turntable step (`step_deg`)"));
        }
        if !(1..=180).contains(&self.per_round) {
            return Err(ParamError::new("per_round", "between 1 and 180 angles"));
        }
        if !(self.target_rel_rmse.is_finite() && self.target_rel_rmse > 0.0) {
            return Err(ParamError::new("target_rel_rmse", "a positive relative error, e.g. 0.005"));
        }
        if !(self.highlight_deg.is_finite() && (0.0..45.0).contains(&self.highlight_deg)) {
            return Err(ParamError::new("highlight_deg", "between 0 and 45 degrees"));
        }
        if self.theta_d_bins == 1 || self.theta_d_bins > 1024 {
            // One bin would hold every angle: nothing could ever be chosen.
            return Err(ParamError::new("theta_d_bins", "resample's `bins` (2 to 1024), or 0 for no bins"));
        }
        if self.pairs_per_angle == 0 && self.min_pairs > 0 {
            return Err(ParamError::new(
                "min_pairs",
                "applies only with `pairs_per_angle` (pairs chosen per angle): set it, or remove `min_pairs`",
            ));
        }
        if self.pairs_per_angle > 0 && self.min_pairs > self.pairs_per_angle {
            return Err(ParamError::new("min_pairs", "at most `pairs_per_angle`, the round's mean"));
        }
        if self.pairs_per_angle > 0 && self.theta_d_bins == 0 {
            return Err(ParamError::new(
                "pairs_per_angle",
                "pairs are spent by the noise of the table's θ_d bins, and `theta_d_bins = 0` has none",
            ));
        }
        Ok(())
    }
}

/// One measured angle's slice: per pair × cell, the mean value, the variance of that mean, and
/// the pixels it averages; per cell, the weight the BRRDF's truth metrics give it.
#[derive(Debug, Clone, PartialEq)]
pub struct Slice {
    pub angle_deg: f64,
    pub mean: Vec<f64>,
    pub variance: Vec<f64>,
    pub pixels: Vec<u32>,
    /// Per cell (not per pair): the mean (cos θ_i cos θ_o)² of its pixels. The BRRDF's errors
    /// are weighed so, as light reaches the camera; grazing cells, where wide angles put most
    /// of their pixels, count for little.
    pub weight: Vec<f64>,
    /// How many of the leading pairs (of those the slice holds) this angle measured.
    pub pairs_measured: usize,
}

impl Slice {
    /// The slice of its first `pairs` pairs only.
    fn leading(&self, pairs: usize) -> Slice {
        let n = pairs * CELLS;
        Slice {
            angle_deg: self.angle_deg,
            mean: self.mean[..n].to_vec(),
            variance: self.variance[..n].to_vec(),
            pixels: self.pixels[..n].to_vec(),
            weight: self.weight.clone(),
            pairs_measured: self.pairs_measured.min(pairs),
        }
    }

    fn usable(&self, c: usize) -> bool {
        self.pixels[c] >= MIN_PIXELS && self.mean[c].is_finite() && self.variance[c].is_finite()
    }

    /// Σ weight·mean² over the usable cells: how much this slice's θ_d weighs in the BRRDF's error.
    fn energy(&self) -> f64 {
        (0..self.mean.len())
            .filter(|&c| self.usable(c))
            .map(|c| self.weight[c % CELLS] * self.mean[c] * self.mean[c])
            .sum()
    }
}

/// The squared difference d = Σ weight·y over the cells all `slices` share, less the noise
/// variance the weights give, relative to the cells' mean squared level — relative RMSE² as the
/// BRRDF's truth metrics define it (bright cells weigh more, and each cell by its
/// (cos θ_i cos θ_o)²): (bias², shared cells).
fn relative_bias_squared(slices: &[&Slice], weights: &[f64]) -> (f64, usize) {
    let (mut excess, mut level, mut cells) = (0.0, 0.0, 0);
    let count = slices.len() as f64;
    for c in 0..slices[0].mean.len() {
        if !slices.iter().all(|s| s.usable(c)) {
            continue;
        }
        let cell_weight = slices.iter().map(|s| s.weight[c % CELLS]).sum::<f64>() / count;
        let d: f64 = slices.iter().zip(weights).map(|(s, w)| w * s.mean[c]).sum();
        let noise: f64 = slices.iter().zip(weights).map(|(s, w)| w * w * s.variance[c]).sum();
        excess += cell_weight * (d * d - noise);
        level += cell_weight * slices.iter().map(|s| s.mean[c] * s.mean[c]).sum::<f64>() / count;
        cells += 1;
    }
    if cells == 0 || level <= 0.0 {
        (0.0, 0)
    } else {
        ((excess / level).max(0.0), cells)
    }
}

/// κ at each slice with a neighbour on both sides (relative curvature per degree²), else None.
fn curvatures(slices: &[Slice]) -> Vec<Option<f64>> {
    (0..slices.len())
        .map(|j| {
            if j == 0 || j + 1 == slices.len() {
                return None;
            }
            let (a, b, c) = (&slices[j - 1], &slices[j], &slices[j + 1]);
            let (d1, d2) = (b.angle_deg - a.angle_deg, c.angle_deg - b.angle_deg);
            // b − (d2·a + d1·c)/(d1 + d2): the leave-one-out residual of linear interpolation.
            let weights = [-d2 / (d1 + d2), 1.0, -d1 / (d1 + d2)];
            let (bias2, shared) = relative_bias_squared(&[a, b, c], &weights);
            (shared >= MIN_SHARED_CELLS).then(|| bias2.sqrt() / (0.5 * d1 * d2))
        })
        .collect()
}

/// Relative slope per degree between two slices, noise removed.
fn slope(a: &Slice, b: &Slice) -> Option<f64> {
    let (bias2, shared) = relative_bias_squared(&[a, b], &[-1.0, 1.0]);
    (shared >= MIN_SHARED_CELLS).then(|| bias2.sqrt() / (b.angle_deg - a.angle_deg))
}

/// A stretch of the range and what it contributes to the predicted squared error (× width).
#[derive(Debug, Clone, Copy, PartialEq)]
struct Gap {
    from: f64,
    to: f64,
    kind: GapKind,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum GapKind {
    /// Between two measured angles, with the relative curvature of its ends.
    Between { curvature: f64 },
    /// From a range end to the outermost measured angle, held by the fill: relative slope, and
    /// the curvature an interpolated gap there would take once the end is measured.
    Beyond { slope: f64, curvature: f64, end_is_low: bool },
}

/// The θ_d bin (of `bins` over 0–90°) of a slice at θ_d = α/2 (the nominal bin; `Coverage`
/// knows where the rig's slices land).
fn theta_d_bin(angle_deg: f64, bins: usize) -> usize {
    ((angle_deg * bins as f64 / 180.0).floor().max(0.0) as usize).min(bins.saturating_sub(1))
}

impl Gap {
    fn width(&self) -> f64 {
        self.to - self.from
    }

    /// True when the table interpolates nowhere across this gap: with θ_d bins, every bin it
    /// spans holds a measured slice (a gap between measured angles in the same or adjacent
    /// bins; a stretch beyond the outermost angle within that angle's bin).
    fn covered(&self, coverage: &Coverage) -> bool {
        if coverage.bins == 0 {
            return false;
        }
        let (from, to) = (coverage.bin_of(self.from), coverage.bin_of(self.to));
        match self.kind {
            GapKind::Between { .. } => to <= from + 1,
            GapKind::Beyond { .. } => to == from,
        }
    }

    fn contribution(&self) -> f64 {
        let h = self.width();
        match self.kind {
            GapKind::Between { curvature } => curvature * curvature * h.powi(5) / 120.0,
            GapKind::Beyond { slope, .. } => slope * slope * h.powi(3) / 3.0,
        }
    }
}

/// Per candidate angle (on the turntable's step from the range's low end): the share of the
/// (θ_h, φ_d) cells it reaches, as a gap's error weighs in the BRRDF's error by the cells it
/// spans; and the θ_d bin its slice lands in.
#[derive(Debug, Clone, PartialEq)]
pub struct Coverage {
    pub low_deg: f64,
    pub step_deg: f64,
    pub share: Vec<f64>,
    /// `theta_d_bins` (0: none).
    pub bins: usize,
    /// The θ_d bin holding most of each candidate's slice. With the camera and lamp at a finite
    /// distance a pixel's θ_d is not α/2: on the main rig it is 0.7° above at α = 0 and 1° above
    /// at 150°, where that is a third of a bin, so the slice at 95° lands in the bin of 97.5°
    /// and the one at 150° past the last bin α/2 would give.
    pub home: Vec<usize>,
    /// The part of each candidate's slice (weighted as `home`) inside its home bin. A slice
    /// astride two bins gives each fewer pixels, away from its centre.
    pub purity: Vec<f64>,
    /// Where in its home bin each candidate's slice lies: the weighted mean θ_d of its pixels
    /// there less the bin's centre, in bins. The table compares a bin at its centre, so a slice
    /// off it carries the slope across the bin.
    pub offset: Vec<f64>,
}

impl Coverage {
    /// Every angle reaches every cell, and its slice lies at θ_d = α/2 (for models without
    /// geometry).
    pub fn uniform(params: &ChooseAnglesParams) -> Coverage {
        let n = ((params.range_deg[1] - params.range_deg[0]) / params.step_deg).floor() as usize + 1;
        let candidates = Coverage {
            low_deg: params.range_deg[0],
            step_deg: params.step_deg,
            share: vec![1.0; n],
            bins: 0,
            home: vec![],
            purity: vec![],
            offset: vec![],
        };
        candidates.for_bins(params.theta_d_bins)
    }

    /// From the rig's geometry: the cells outside the highlight that at least `MIN_PIXELS` of
    /// the sphere's pixels (sampled on a grid of at most 64 a side) reach at each candidate, and
    /// the θ_d bin that holds the largest (cos θ_i cos θ_o)²-weighted part of those pixels.
    pub fn of_rig(setup: &Setup, params: &ChooseAnglesParams) -> Coverage {
        let mut coverage = Coverage::uniform(params);
        let stride = (setup.width.max(setup.height) / 64).max(1);
        let highlight = (params.highlight_deg / 90.0).sqrt();
        let scale = (stride * stride) as u32;
        let bins = params.theta_d_bins;
        let candidates = coverage.share.iter_mut().zip(coverage.home.iter_mut()).zip(coverage.purity.iter_mut());
        for (i, (((share, home), purity), offset)) in candidates.zip(coverage.offset.iter_mut()).enumerate() {
            let angle = params.range_deg[0] + i as f64 * params.step_deg;
            let mut pixels = vec![0u32; CELLS];
            let mut in_bin = vec![0.0f64; bins];
            let mut theta_d_sum = vec![0.0f64; bins];
            for v in (0..setup.height).step_by(stride) {
                for u in (0..setup.width).step_by(stride) {
                    let Some(sample) = setup.pixel(u, v, angle) else { continue };
                    if sample.wi[2] <= 0.0 || sample.wo[2] <= 0.0 {
                        continue;
                    }
                    let c = Parameterization::Rusinkiewicz.coordinates(sample.wi, sample.wo);
                    if let Some(cell) = cell_of(c, highlight) {
                        pixels[cell] += scale;
                        if bins > 0 {
                            let b = ((c[1] * bins as f64) as usize).min(bins - 1);
                            let w = (sample.wi[2] * sample.wo[2]).powi(2);
                            in_bin[b] += w;
                            theta_d_sum[b] += w * (c[1] * bins as f64 - (b as f64 + 0.5));
                        }
                    }
                }
            }
            if let Some((b, w)) = in_bin.iter().enumerate().filter(|(_, w)| **w > 0.0).max_by(|x, y| x.1.total_cmp(y.1))
            {
                *home = b;
                *purity = w / in_bin.iter().sum::<f64>();
                *offset = theta_d_sum[b] / w;
            }
            // The cells wholly or partly outside the highlight.
            let first_row = (highlight * THETA_H_CELLS as f64).floor() as usize;
            let all = (THETA_H_CELLS - first_row) * PHI_D_CELLS;
            let reached = pixels.iter().filter(|&&n| n >= MIN_PIXELS).count();
            *share = reached as f64 / all as f64;
        }
        // At α = 0, θ_d = 0 and φ_d is undefined: the slice falls on one strip of φ_d, and the
        // table takes it for no more (measured: it filled 5 % of its bin's weight, 2.5° fills all).
        coverage
    }

    /// This coverage for a table of `bins` θ_d bins: itself if it was computed for them, else
    /// with the slices placed at θ_d = α/2.
    fn for_bins(&self, bins: usize) -> Coverage {
        if bins == self.bins && self.home.len() == self.share.len() {
            return self.clone();
        }
        let n = self.share.len();
        let home = (0..n).map(|i| theta_d_bin(self.candidate(i), bins)).collect();
        Coverage { bins, home, purity: vec![1.0; n], offset: vec![0.0; n], ..self.clone() }
    }

    /// Candidate `i`'s turntable angle.
    fn candidate(&self, i: usize) -> f64 {
        self.low_deg + i as f64 * self.step_deg
    }

    /// The candidate nearest `angle_deg`.
    fn index(&self, angle_deg: f64) -> usize {
        let i = ((angle_deg - self.low_deg) / self.step_deg).round().max(0.0) as usize;
        i.min(self.share.len() - 1)
    }

    /// The share at the candidate nearest `angle_deg`.
    fn at(&self, angle_deg: f64) -> f64 {
        self.share[self.index(angle_deg)]
    }

    fn purity_at(&self, angle_deg: f64) -> f64 {
        self.purity[self.index(angle_deg)]
    }

    fn offset_at(&self, angle_deg: f64) -> f64 {
        self.offset[self.index(angle_deg)]
    }

    /// The θ_d bin a slice at `angle_deg` lands in: the nearest candidate's, or α/2's outside
    /// the candidates.
    fn bin_of(&self, angle_deg: f64) -> usize {
        let last = self.candidate(self.share.len() - 1);
        if angle_deg < self.low_deg - 0.5 * self.step_deg || angle_deg > last + 0.5 * self.step_deg {
            return theta_d_bin(angle_deg, self.bins);
        }
        self.home[self.index(angle_deg)]
    }

    /// Instead of `angle`: of the candidates whose slices land in its bin and lie `min_gap_deg`
    /// from every angle `taken`, the one reaching most cells whole (share × purity), the nearest
    /// `angle` among equals — at a range end, 2.5° rather than 0°, whose slice is one strip.
    fn best_in_bin(&self, angle: f64, taken: &[f64], params: &ChooseAnglesParams) -> f64 {
        if self.bins == 0 {
            return angle;
        }
        let bin = self.bin_of(angle);
        (0..self.share.len())
            .filter(|&i| self.home[i] == bin)
            .map(|i| (i, self.candidate(i)))
            .filter(|&(_, a)| taken.iter().all(|t| (t - a).abs() >= params.min_gap_deg - 1e-9))
            .map(|(i, a)| (a, self.share[i] * self.purity[i]))
            .max_by(|x, y| x.1.total_cmp(&y.1).then((y.0 - angle).abs().total_cmp(&(x.0 - angle).abs())))
            .map_or(angle, |(a, _)| a)
    }

    /// The candidate angles whose slices land in bin `b`, and the stretch of the turntable they
    /// stand for ([first − step/2, last + step/2] within the candidates' range); None if none.
    fn span_of(&self, b: usize) -> Option<(Vec<f64>, [f64; 2])> {
        let angles: Vec<f64> =
            (0..self.share.len()).filter(|&i| self.home[i] == b).map(|i| self.candidate(i)).collect();
        let (first, last) = (*angles.first()?, *angles.last()?);
        let top = self.candidate(self.share.len() - 1);
        let span = [(first - 0.5 * self.step_deg).max(self.low_deg), (last + 0.5 * self.step_deg).min(top)];
        Some((angles, span))
    }

    /// The candidates strictly inside (from, to), and its ends.
    fn points(&self, from: f64, to: f64) -> impl Iterator<Item = f64> + '_ {
        let inner = (0..self.share.len()).map(|i| self.candidate(i)).filter(move |a| *a > from && *a < to);
        inner.chain([from, to])
    }
}

/// How much each turntable angle weighs in the BRRDF's error: the rig's coverage there times the
/// measured slices' energy per covered cell (Σ (cos θ_i cos θ_o)²·value², piecewise linear
/// between measured angles, held beyond the outermost). Wide angles reach fewer cells, and the
/// cells they reach are grazing: at 150° a slice weighs a few hundred times less than at 20°.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Density {
    coverage: Coverage,
    /// (angle, energy per covered share), sorted by angle; empty: 1 everywhere.
    per_share: Vec<(f64, f64)>,
}

impl Density {
    fn new(slices: &[Slice], coverage: &Coverage) -> Density {
        let per_share: Vec<(f64, f64)> = slices
            .iter()
            .map(|s| (s.angle_deg, s.energy() / coverage.at(s.angle_deg).max(1e-3)))
            .filter(|(_, e)| e.is_finite())
            .collect();
        let usable = per_share.iter().any(|(_, e)| *e > 0.0);
        Density { coverage: coverage.clone(), per_share: if usable { per_share } else { vec![] } }
    }

    fn at(&self, angle_deg: f64) -> f64 {
        let e = &self.per_share;
        let per_share = match e.iter().position(|(a, _)| *a >= angle_deg) {
            _ if e.is_empty() => 1.0,
            Some(0) => e[0].1,
            None => e[e.len() - 1].1,
            Some(i) => {
                let ((a0, e0), (a1, e1)) = (e[i - 1], e[i]);
                e0 + (e1 - e0) * (angle_deg - a0) / (a1 - a0)
            }
        };
        self.coverage.at(angle_deg) * per_share
    }

    /// The mean over [from, to] (the candidates in it, and its ends).
    fn mean_over(&self, from: f64, to: f64) -> f64 {
        let (sum, n) = self.coverage.points(from, to).fold((0.0, 0), |(s, n), a| (s + self.at(a), n + 1));
        sum / n as f64
    }
}

/// The cell of unit-cube Rusinkiewicz coordinates, None within the highlight.
fn cell_of(c: [f64; 3], highlight: f64) -> Option<usize> {
    if c[0] < highlight || !c.iter().all(|x| x.is_finite()) {
        return None;
    }
    let theta_h = (c[0] * THETA_H_CELLS as f64).min(THETA_H_CELLS as f64 - 1.0) as usize;
    Some(theta_h * PHI_D_CELLS + (c[2] * PHI_D_CELLS as f64).min(PHI_D_CELLS as f64 - 1.0) as usize)
}

/// The model of the interpolation error, once the data can estimate it, and of the measured
/// bins' noise when a basis says how the reconstruction propagates it.
#[derive(Debug, Clone, PartialEq)]
struct ErrorModel {
    gaps: Vec<Gap>,
    range: [f64; 2],
    /// Also where slices land (`density.coverage`, for `theta_d_bins`).
    density: Density,
    noise: Option<BinNoise>,
    /// Every angle measured or chosen so far.
    angles: Vec<f64>,
}

impl ErrorModel {
    fn estimate(slices: &[Slice], range: [f64; 2], density: &Density) -> Option<ErrorModel> {
        let kappa = curvatures(slices);
        let known: Vec<(usize, f64)> = kappa.iter().enumerate().filter_map(|(j, k)| k.map(|k| (j, k))).collect();
        if known.is_empty() {
            return None;
        }
        // A slice without its own estimate takes the nearest slice's that has one.
        let at = |j: usize| known.iter().min_by_key(|(i, _)| i.abs_diff(j)).map(|&(_, k)| k).unwrap_or(0.0);
        let n = slices.len();
        let mut gaps = vec![];
        let (first, last) = (slices[0].angle_deg, slices[n - 1].angle_deg);
        if first > range[0] {
            let slope = slope(&slices[0], &slices[1])?;
            gaps.push(Gap {
                from: range[0],
                to: first,
                kind: GapKind::Beyond { slope, curvature: at(0), end_is_low: true },
            });
        }
        for j in 0..n - 1 {
            let curvature = at(j).max(at(j + 1));
            gaps.push(Gap {
                from: slices[j].angle_deg,
                to: slices[j + 1].angle_deg,
                kind: GapKind::Between { curvature },
            });
        }
        if last < range[1] {
            let slope = slope(&slices[n - 2], &slices[n - 1])?;
            let kind = GapKind::Beyond { slope, curvature: at(n - 1), end_is_low: false };
            gaps.push(Gap { from: last, to: range[1], kind });
        }
        let angles = slices.iter().map(|s| s.angle_deg).collect();
        Some(ErrorModel { gaps, range, density: density.clone(), noise: None, angles })
    }

    /// A gap's share of the squared error: its contribution per cell times the cells it spans
    /// (none when its bins are all measured).
    fn weighted(&self, gap: &Gap) -> f64 {
        if gap.covered(&self.density.coverage) {
            return 0.0;
        }
        gap.contribution() * self.density.mean_over(gap.from, gap.to)
    }

    fn predicted_rel_rmse(&self) -> f64 {
        let noise = self.noise.as_ref().map_or(0.0, |n| n.contribution(&self.density));
        let total: f64 = self.gaps.iter().map(|g| self.weighted(g)).sum::<f64>() + noise;
        let cells: f64 = self.gaps.iter().map(|g| g.width() * self.density.mean_over(g.from, g.to)).sum();
        if cells > 0.0 {
            (total / cells).sqrt()
        } else {
            0.0
        }
    }

    /// Measures one more angle in the gap contributing most that can take one: the angle, and
    /// the gap it splits. None when no gap can.
    fn split_worst(&mut self, params: &ChooseAnglesParams) -> Option<(f64, [f64; 2])> {
        let mut order: Vec<usize> = (0..self.gaps.len()).collect();
        order.sort_by(|&a, &b| self.weighted(&self.gaps[b]).total_cmp(&self.weighted(&self.gaps[a])));
        for g in order {
            let gap = self.gaps[g];
            if self.weighted(&gap) <= 0.0 {
                return None;
            }
            match gap.kind {
                GapKind::Between { curvature } => {
                    let Some(middle) = split_point(&gap, params, &self.density.coverage) else { continue };
                    let halves = [
                        Gap { from: gap.from, to: middle, kind: GapKind::Between { curvature } },
                        Gap { from: middle, to: gap.to, kind: GapKind::Between { curvature } },
                    ];
                    self.gaps.splice(g..g + 1, halves);
                    self.measured(middle);
                    return Some((middle, [gap.from, gap.to]));
                }
                GapKind::Beyond { slope, curvature, end_is_low } => {
                    if gap.width() < params.min_gap_deg {
                        continue;
                    }
                    let (end, inner) = if end_is_low { (gap.from, gap.to) } else { (gap.to, gap.from) };
                    let end = self.density.coverage.best_in_bin(end, &[inner], params);
                    // Once its end is measured the stretch is interpolated, which can only gain:
                    // the curvature is capped where κ²h⁵/120 would exceed holding the slice's s²h³/3.
                    let (from, to) = if end_is_low { (end, gap.to) } else { (gap.from, end) };
                    let curvature = curvature.min(40f64.sqrt() * slope / (to - from));
                    let between = Gap { from, to, kind: GapKind::Between { curvature } };
                    // What is left beyond the chosen angle lies in its bin: held, not interpolated.
                    let rest = if end_is_low { Gap { to: end, ..gap } } else { Gap { from: end, ..gap } };
                    let parts = match (rest.width() > 0.0, end_is_low) {
                        (false, _) => vec![between],
                        (true, true) => vec![rest, between],
                        (true, false) => vec![between, rest],
                    };
                    self.gaps.splice(g..g + 1, parts);
                    self.measured(end);
                    return Some((end, [gap.from, gap.to]));
                }
            }
        }
        None
    }

    /// Records a newly chosen angle (its bin takes one more slice's noise).
    fn measured(&mut self, angle: f64) {
        if let Some(noise) = self.noise.as_mut() {
            noise.add(angle, &self.density.coverage);
        }
        self.angles.push(angle);
    }

    /// A repeat: `angle` falls in a bin that holds a slice, inside a gap the table does not
    /// interpolate across; that gap splits in two, and the bin's noise takes one more slice.
    /// Returns the gap it fell in.
    fn insert_repeat(&mut self, angle: f64) -> [f64; 2] {
        let [lo, hi] = self.range;
        let angle = angle.clamp(lo, hi);
        let g = self.gaps.iter().position(|g| g.from <= angle && angle <= g.to).unwrap_or(0);
        let gap = self.gaps[g];
        if let GapKind::Between { .. } = gap.kind {
            if gap.from < angle && angle < gap.to {
                self.gaps.splice(g..g + 1, [Gap { to: angle, ..gap }, Gap { from: angle, ..gap }]);
            }
        }
        self.measured(angle);
        [gap.from, gap.to]
    }

    fn far_enough(&self, angle: f64, params: &ChooseAnglesParams) -> bool {
        let [lo, hi] = self.range;
        (lo - 1e-9..=hi + 1e-9).contains(&angle)
            && self.angles.iter().all(|a| (a - angle).abs() >= params.min_gap_deg - 1e-9)
    }

    /// Once no gap can take an angle (every reachable bin holds a slice, as far as `min_gap_deg`
    /// and the bins allow), the noise modelled: in each measured bin the step that brings the mean
    /// of its slices nearest the bin's centre (by `Coverage::offset`), and of those the one that
    /// lowers the predicted noise most. None when none does.
    fn best_repeat(&self, params: &ChooseAnglesParams) -> Option<f64> {
        self.noise.as_ref()?;
        let coverage = &self.density.coverage;
        let mut candidates: Vec<f64> = vec![];
        for b in 0..coverage.bins {
            let Some((steps, _)) = coverage.span_of(b) else { continue };
            let held: Vec<f64> = self.angles.iter().copied().filter(|&a| coverage.bin_of(a) == b).collect();
            if held.is_empty() {
                continue;
            }
            // The step that brings the mean of the bin's slices nearest its centre.
            let held_offset: f64 = held.iter().map(|&h| coverage.offset_at(h)).sum();
            let balancing = steps
                .into_iter()
                .filter(|&a| self.far_enough(a, params))
                .map(|a| (a, ((held_offset + coverage.offset_at(a)) / (held.len() + 1) as f64).abs()))
                .min_by(|x, y| x.1.total_cmp(&y.1).then(x.0.total_cmp(&y.0)));
            candidates.extend(balancing.map(|(a, _)| a));
        }
        let now = self.predicted_rel_rmse();
        candidates
            .into_iter()
            .map(|a| {
                let mut next = self.clone();
                next.insert_repeat(a);
                (a, next.predicted_rel_rmse())
            })
            .filter(|(_, after)| *after < now * (1.0 - 1e-9))
            .min_by(|x, y| x.1.total_cmp(&y.1).then(x.0.total_cmp(&y.0)))
            .map(|(a, _)| a)
    }
}

/// Where to measure inside a gap between two measured angles: the turntable step nearest its
/// midpoint (the lower among equals) that is `min_gap_deg` from both ends and, with θ_d bins,
/// in a bin neither end holds. None if no step qualifies.
fn split_point(gap: &Gap, params: &ChooseAnglesParams, coverage: &Coverage) -> Option<f64> {
    let bins = params.theta_d_bins;
    let middle = 0.5 * (gap.from + gap.to);
    let ends = [coverage.bin_of(gap.from), coverage.bin_of(gap.to)];
    let steps = ((gap.to - gap.from) / params.step_deg).ceil() as i64;
    let first = snap(gap.from, params);
    (0..=steps)
        .map(|i| first + i as f64 * params.step_deg)
        .filter(|&a| a - gap.from >= params.min_gap_deg - 1e-9 && gap.to - a >= params.min_gap_deg - 1e-9)
        .filter(|&a| bins == 0 || !ends.contains(&coverage.bin_of(a)))
        // Whole slices first (at least 90 % in one bin) near their bin's centre (within 0.3 of a
        // bin), then the nearest the midpoint.
        .map(|a| (a, (coverage.purity_at(a) < 0.9, coverage.offset_at(a).abs() > 0.3)))
        .min_by(|x, y| {
            x.1.cmp(&y.1).then((x.0 - middle).abs().total_cmp(&(y.0 - middle).abs())).then(x.0.total_cmp(&y.0))
        })
        .map(|(a, _)| a)
}

fn snap(angle: f64, params: &ChooseAnglesParams) -> f64 {
    let steps = ((angle - params.range_deg[0]) / params.step_deg).round();
    (params.range_deg[0] + steps * params.step_deg).clamp(params.range_deg[0], params.range_deg[1])
}

/// Before the data can estimate the error: the candidate farthest from every measured angle
/// (lowest first among equals), if it is at least `min_gap_deg` away from all of them.
fn farthest_from(measured: &[f64], params: &ChooseAnglesParams) -> Option<(f64, [f64; 2])> {
    let [lo, hi] = params.range_deg;
    let candidates = ((hi - lo) / params.step_deg).floor() as usize;
    let distance = |a: f64| measured.iter().map(|m| (a - m).abs()).fold(f64::INFINITY, f64::min);
    let (best, far) = (0..=candidates)
        .map(|i| lo + i as f64 * params.step_deg)
        .map(|a| (a, distance(a)))
        .fold((f64::NAN, -1.0), |best, (a, d)| if d > best.1 { (a, d) } else { best });
    if far < params.min_gap_deg {
        return None;
    }
    let below = measured.iter().copied().filter(|m| *m < best).fold(lo, f64::max);
    let above = measured.iter().copied().filter(|m| *m > best).fold(hi, f64::min);
    Some((best, [below, above]))
}

/// The plan for this round from the measured slices (sorted by angle, distinct), with each
/// slice's noise when a basis gives it (`theta_d_bins` > 0).
pub fn plan(
    slices: &[Slice],
    coverage: &Coverage,
    noise: Option<&[SliceNoise]>,
    params: &ChooseAnglesParams,
) -> AnglePlan {
    plan_with_pairs(slices, coverage, noise, None, params)
}

/// `plan`, and with `pair_noise` (`pairs_per_angle`) the pairs each chosen angle measures.
pub fn plan_with_pairs(
    slices: &[Slice],
    coverage: &Coverage,
    noise: Option<&[SliceNoise]>,
    pair_noise: Option<(&PairNoise, &[Pair])>,
    params: &ChooseAnglesParams,
) -> AnglePlan {
    let measured: Vec<f64> = slices.iter().map(|s| s.angle_deg).collect();
    let coverage = &coverage.for_bins(params.theta_d_bins);
    let density = Density::new(slices, coverage);
    let mut model = ErrorModel::estimate(slices, params.range_deg, &density).map(|mut m| {
        m.noise = noise.filter(|_| params.theta_d_bins > 0).map(|n| BinNoise::new(slices, n, coverage));
        m
    });
    let before = model.as_ref().map(ErrorModel::predicted_rel_rmse);
    let mut steps: Vec<AngleStep> = vec![];
    let why = loop {
        if let Some(predicted) = model.as_ref().map(ErrorModel::predicted_rel_rmse) {
            if predicted <= params.target_rel_rmse {
                break format!("predicted relative RMSE {predicted:.4} meets the target {}", params.target_rel_rmse);
            }
        }
        if steps.len() == params.per_round {
            break format!("{} angles chosen this round (`per_round`)", params.per_round);
        }
        let (chosen, reason) = match model.as_mut() {
            Some(model) => match model.split_worst(params) {
                Some(split) => (Some(split), "largest_predicted_error"),
                None => match model.best_repeat(params) {
                    Some(angle) => (Some((angle, model.insert_repeat(angle))), "repeat_in_measured_bin"),
                    None => (None, "largest_predicted_error"),
                },
            },
            None => {
                let so_far: Vec<f64> = measured.iter().copied().chain(steps.iter().map(|s| s.angle_deg)).collect();
                let farthest = farthest_from(&so_far, params)
                    .map(|(angle, gap)| (density.coverage.best_in_bin(angle, &so_far, params), gap));
                (farthest, "farthest_from_measured")
            }
        };
        let Some((angle, gap)) = chosen else {
            // With the noise modelled, repeats are what is left once no gap can take an angle.
            if model.as_ref().is_some_and(|m| m.noise.is_some()) {
                break format!(
                    "no angle `min_gap_deg` ({}°) from the measured ones lowers the predicted error further",
                    params.min_gap_deg
                );
            }
            break match params.theta_d_bins {
                0 => format!("every gap is narrower than twice `min_gap_deg` ({}°)", params.min_gap_deg),
                bins => format!(
                    "no gap can take an angle: each is narrower than twice `min_gap_deg` ({}°) or has no \
                     θ_d bin (of {bins}, `theta_d_bins`) left unmeasured",
                    params.min_gap_deg
                ),
            };
        };
        let predicted_rel_rmse_after = model.as_ref().map(ErrorModel::predicted_rel_rmse);
        steps.push(AngleStep {
            angle_deg: angle,
            gap_deg: gap,
            reason: reason.into(),
            predicted_rel_rmse_after,
            pairs: vec![],
        });
    };
    let after = steps.last().and_then(|s| s.predicted_rel_rmse_after).or(before);
    let met = after.is_some_and(|e| e <= params.target_rel_rmse);
    let predicted_rel_rmse_with_pairs = match (pair_noise, noise) {
        (Some((pair_noise, pairs)), Some(noise)) if !steps.is_empty() => {
            spend_pairs(&mut steps, slices, noise, pair_noise, pairs, &density, model.as_ref())
        }
        _ => None,
    };
    let exhausted = steps.len() < params.per_round && !met;
    AnglePlan {
        angles_deg: steps.iter().map(|s| s.angle_deg).collect(),
        measured_deg: measured,
        range_deg: params.range_deg,
        predicted_rel_rmse_before: before,
        target_rel_rmse: params.target_rel_rmse,
        predicted_rel_rmse_with_pairs,
        steps,
        stopped: met || exhausted,
        why,
    }
}

/// Gives each chosen step its pairs (`pairs::allocate`) and returns the predicted relative RMSE
/// once they are measured so (None while the interpolation cannot be estimated).
fn spend_pairs(
    steps: &mut [AngleStep],
    slices: &[Slice],
    noise: &[SliceNoise],
    pair_noise: &PairNoise,
    pairs: &[Pair],
    density: &Density,
    model: Option<&ErrorModel>,
) -> Option<f64> {
    let coverage = &density.coverage;
    let chosen: Vec<f64> = steps.iter().map(|s| s.angle_deg).collect();
    // A bin's share of the squared error, as `BinNoise::contribution` weighs it.
    let weight = |b: usize| match coverage.span_of(b) {
        Some((_, [lo, hi])) if hi > lo => density.mean_over(lo, hi) * (hi - lo),
        _ => 0.0,
    };
    let measured_in = |b: usize| slices.iter().filter(|s| coverage.bin_of(s.angle_deg) == b).count();
    let allocation = pairs::allocate(&chosen, pair_noise, coverage, weight, measured_in);
    for (step, &(j, _)) in steps.iter_mut().zip(&allocation) {
        step.pairs = pairs[..j].to_vec();
    }
    let mut model = model?.clone();
    let mut bins = BinNoise::new(slices, noise, coverage);
    for (&angle, &(_, rho)) in chosen.iter().zip(&allocation) {
        bins.add_with(angle, rho, coverage);
    }
    model.noise = Some(bins);
    Some(model.predicted_rel_rmse())
}

/// The slices of the given pairs in one calibrated samples artifact, one per angle, and the rig's
/// setup.
fn slices_of(
    artifact: &Artifact,
    port: &str,
    pairs: &[Pair],
    required: usize,
    highlight_deg: f64,
) -> Result<(Vec<Slice>, Setup), StageError> {
    let info: CalibrationInfo = artifact.json("calibration.json")?;
    let (h, w) = (info.setup.height, info.setup.width);
    let shape = [Some(info.settings.len()), Some(h), Some(w)];
    let value = artifact.array_shaped::<f32>("value.npy", &shape)?;
    let variance = artifact.array_shaped::<f32>("variance.npy", &shape)?;
    let valid = artifact.array_shaped::<u8>("valid.npy", &shape)?;
    let directions = [Some(info.angles_deg.len()), Some(h), Some(w), Some(3)];
    let wi = artifact.array_shaped::<f32>("wi.npy", &directions)?;
    let wo = artifact.array_shaped::<f32>("wo.npy", &directions)?;
    let highlight = (highlight_deg / 90.0).sqrt();
    let mut slices: Vec<Slice> = info
        .angles_deg
        .iter()
        .map(|&angle_deg| Slice {
            angle_deg,
            mean: vec![0.0; pairs.len() * CELLS],
            variance: vec![0.0; pairs.len() * CELLS],
            pixels: vec![0; pairs.len() * CELLS],
            weight: vec![0.0; CELLS],
            pairs_measured: 0,
        })
        .collect();
    let mut measured = vec![vec![false; pairs.len()]; info.angles_deg.len()];
    // Each pixel's cell at the angle of the settings at hand (NO_CELL: none), computed once per
    // angle: settings come angle by angle, and every pair at an angle shares its directions.
    const NO_CELL: u8 = u8::MAX;
    let mut cells: (Option<usize>, Vec<u8>) = (None, vec![]);
    for (s, setting) in info.settings.iter().enumerate() {
        let Some(p) =
            pairs.iter().position(|p| p.excitation == setting.excitation && p.emission == setting.emission_nm)
        else {
            continue;
        };
        let a = info.angle_index[s];
        measured[a][p] = true;
        if cells.0 != Some(a) {
            let (wi, wo) = (wi.rows(a..a + 1), wo.rows(a..a + 1));
            let direction = |d: &[f32], px: usize| [d[3 * px] as f64, d[3 * px + 1] as f64, d[3 * px + 2] as f64];
            let cell = |px| {
                let c = Parameterization::Rusinkiewicz.coordinates(direction(wi, px), direction(wo, px));
                cell_of(c, highlight).map_or(NO_CELL, |cell| cell as u8)
            };
            cells = (Some(a), (0..h * w).map(cell).collect());
            // The cells' mean (cos θ_i cos θ_o)² over every pixel the sphere puts there.
            let mut counts = [0u32; CELLS];
            for px in (0..h * w).filter(|&px| cells.1[px] != NO_CELL) {
                let cell = cells.1[px] as usize;
                slices[a].weight[cell] += (wi[3 * px + 2] as f64 * wo[3 * px + 2] as f64).powi(2);
                counts[cell] += 1;
            }
            for (weight, n) in slices[a].weight.iter_mut().zip(counts) {
                *weight /= n.max(1) as f64;
            }
        }
        let (v, var, ok) = (value.rows(s..s + 1), variance.rows(s..s + 1), valid.rows(s..s + 1));
        let slice = &mut slices[a];
        for px in 0..h * w {
            if ok[px] == 0 || cells.1[px] == NO_CELL {
                continue;
            }
            let i = p * CELLS + cells.1[px] as usize;
            slice.mean[i] += v[px] as f64;
            slice.variance[i] += var[px] as f64;
            slice.pixels[i] += 1;
        }
        value.release_rows(s..s + 1);
        variance.release_rows(s..s + 1);
        valid.release_rows(s..s + 1);
    }
    let missing = |m: &Vec<bool>| m[..required].iter().position(|x| !x);
    if let Some((a, p)) = measured.iter().enumerate().find_map(|(a, m)| missing(m).map(|p| (a, p))) {
        return Err(StageError::Input {
            port: port.into(),
            message: format!(
                "angle {}° has no setting of pair {}, which every angle must measure to be compared: \
                 connect the samples of the pairs in `pairs`",
                info.angles_deg[a],
                pairs[p].label()
            ),
        });
    }
    for (slice, measured) in slices.iter_mut().zip(&measured) {
        slice.pairs_measured = measured.iter().position(|x| !x).unwrap_or(pairs.len());
        for i in 0..slice.mean.len() {
            let n = slice.pixels[i] as f64;
            if n > 0.0 {
                slice.mean[i] /= n;
                slice.variance[i] /= n * n;
            }
        }
    }
    Ok((slices, info.setup))
}

/// How many leading pairs of `pairs` every angle measures: all of them, or with
/// `pairs_per_angle` `min_pairs` (0: the basis's k). Errors name what to change.
fn leading_pairs_compared(
    params: &ChooseAnglesParams,
    basis: Option<&Basis>,
    pairs: usize,
) -> Result<usize, StageError> {
    if params.pairs_per_angle == 0 {
        return Ok(pairs);
    }
    let Some(basis) = basis else {
        return Err(StageError::Input {
            port: "basis".into(),
            message: "`pairs_per_angle` spends pairs by the reconstruction's noise, which the basis gives: \
                      connect `basis`, or remove `pairs_per_angle`"
                .into(),
        });
    };
    let pairs_error = |message: String| Err(StageError::Input { port: "pairs".into(), message });
    if pairs <= params.pairs_per_angle {
        return pairs_error(format!(
            "`pairs` holds {pairs} pairs, no more than `pairs_per_angle` = {}: there is nothing to choose; \
             select more (select_pairs' `pairs`), or remove `pairs_per_angle`",
            params.pairs_per_angle
        ));
    }
    let min = if params.min_pairs == 0 { basis.k.max(1) } else { params.min_pairs };
    if min > params.pairs_per_angle {
        return Err(StageError::Input {
            port: "basis".into(),
            message: format!(
                "every angle needs at least {min} pairs (the basis's k = {}, or `min_pairs`), more than \
                 `pairs_per_angle` = {}: raise `pairs_per_angle` or lower `min_pairs`",
                basis.k, params.pairs_per_angle
            ),
        });
    }
    Ok(min)
}

/// Each slice's noise with `pairs_per_angle`: a dense slice holds its measured pairs' own noise
/// and brings, for a new angle near it, ρ at the round's mean pairs; a measured slice holds ρ at
/// the pairs it measured. And every slice's ρ_j for j = `min_pairs` … its measured pairs.
fn noise_by_pairs(
    slices: &[Slice],
    dense_angles: &[f64],
    basis: &Basis,
    pairs: &[Pair],
    min_pairs: usize,
    params: &ChooseAnglesParams,
) -> Result<(Vec<SliceNoise>, PairNoise), StageError> {
    let propagations: Vec<Propagation> =
        (min_pairs..=pairs.len()).map(|j| Propagation::new(basis.clone(), &pairs[..j])).collect::<Result<_, _>>()?;
    let bins = params.theta_d_bins;
    let mut noise = vec![];
    let mut by_count = vec![];
    for slice in slices {
        let dense = dense_angles.contains(&slice.angle_deg);
        let by_pairs: Vec<SliceNoise> =
            propagations[..=slice.pairs_measured - min_pairs].iter().map(|p| p.noise(slice, bins, dense)).collect();
        let rho: Vec<f64> = by_pairs.iter().map(|n| n.reconstructed).collect();
        let held = if dense { params.pairs_per_angle } else { slice.pairs_measured };
        // The measured pairs' own noise is that of all the slice measured.
        let direct = by_pairs.last().map_or(0.0, |n| n.direct);
        noise.push(SliceNoise { direct, reconstructed: rho[held - min_pairs], dense });
        by_count.push((slice.angle_deg, rho));
    }
    let pair_noise = PairNoise { min: min_pairs, max: pairs.len(), per_angle: params.pairs_per_angle, by_count };
    Ok((noise, pair_noise))
}

pub struct ChooseAngles;

impl StageKind for ChooseAngles {
    const KIND: &'static str = "choose_angles";
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str =
        "Chooses the turntable angles to capture next where the measured slices predict the largest error of the BRRDF's θ_d bins (interpolation, and with a basis the reconstruction's noise).";
    type Params = ChooseAnglesParams;

    fn inputs() -> Vec<Port> {
        vec![
            Port::new("dense", "samples", "calibrated samples of the dense angles (every pair)"),
            Port::new(
                "pairs",
                "pairs",
                "the pairs every angle measures (from select_pairs); with `pairs_per_angle`, the ranked pairs \
                 of which each chosen angle measures a leading part",
            ),
            Port::new("measured", "samples", "calibrated samples of the angles measured since (earlier rounds)")
                .optional(),
            Port::new(
                "basis",
                "basis",
                "the PCA basis `reconstruct` uses: the prediction then holds the reconstruction's noise in the \
                 measured bins, which a second slice in a bin averages down",
            )
            .optional(),
        ]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new("angles", "angles", "angles.json: the angles to capture next, why, and the predicted error")]
    }

    fn run(params: &ChooseAnglesParams, inputs: &Inputs, _ctx: &dyn Context) -> Result<Outputs, StageError> {
        let pairs: PairList = inputs.get("pairs")?.json("pairs.json")?;
        let pairs = pairs.pairs;
        let basis = match inputs.optional("basis") {
            Some(_) if params.theta_d_bins == 0 => {
                return Err(StageError::Input {
                    port: "basis".into(),
                    message: "the basis sets the noise of the table's θ_d bins, and `theta_d_bins = 0` has none: \
                              set `theta_d_bins` to resample's `bins`, or leave `basis` out"
                        .into(),
                })
            }
            Some(basis) => Some(Basis::read(basis)?),
            None => None,
        };
        let min_pairs = leading_pairs_compared(params, basis.as_ref(), pairs.len())?;
        let (mut slices, setup) = slices_of(inputs.get("dense")?, "dense", &pairs, pairs.len(), params.highlight_deg)?;
        let dense_angles: Vec<f64> = slices.iter().map(|s| s.angle_deg).collect();
        if let Some(measured) = inputs.optional("measured") {
            slices.extend(slices_of(measured, "measured", &pairs, min_pairs, params.highlight_deg)?.0);
        }
        slices.sort_by(|a, b| a.angle_deg.total_cmp(&b.angle_deg));
        if let Some(twice) = slices.windows(2).find(|w| w[0].angle_deg == w[1].angle_deg) {
            return Err(StageError::Input {
                port: "measured".into(),
                message: format!("angle {}° is measured twice: connect each angle's samples once", twice[0].angle_deg),
            });
        }
        let (noise, pair_noise) = match basis {
            None => (None, None),
            Some(basis) if params.pairs_per_angle == 0 => {
                let propagation = Propagation::new(basis, &pairs)?;
                let noise = slices
                    .iter()
                    .map(|s| propagation.noise(s, params.theta_d_bins, dense_angles.contains(&s.angle_deg)))
                    .collect();
                (Some(noise), None)
            }
            Some(basis) => {
                let (noise, pair_noise) = noise_by_pairs(&slices, &dense_angles, &basis, &pairs, min_pairs, params)?;
                (Some(noise), Some(pair_noise))
            }
        };
        // The angles are compared on the pairs every one of them measures.
        if min_pairs < pairs.len() {
            slices = slices.iter().map(|s| s.leading(min_pairs)).collect();
        }
        let coverage = Coverage::of_rig(&setup, params);
        let plan =
            plan_with_pairs(&slices, &coverage, noise.as_deref(), pair_noise.as_ref().map(|p| (p, &pairs[..])), params);
        let mut outputs = Outputs::default()
            .with("angles", Artifact::new("angles").with_json("angles.json", &plan))
            .metric("angles_chosen", plan.angles_deg.len() as f64)
            .metric("angles_measured", plan.measured_deg.len() as f64)
            .metric("stopped", if plan.stopped { 1.0 } else { 0.0 })
            .metric(
                "repeats_chosen",
                plan.steps.iter().filter(|s| s.reason == "repeat_in_measured_bin").count() as f64,
            );
        if pair_noise.is_some() {
            let measures: usize = plan.steps.iter().map(|s| s.pairs.len()).sum();
            outputs = outputs.metric("pair_angles_chosen", measures as f64);
            if let Some(e) = plan.predicted_rel_rmse_with_pairs {
                outputs = outputs.metric("predicted_rel_rmse_with_pairs", e);
            }
        }
        if let Some(noise) = &noise {
            // The median sparse slice's reconstructed noise (relative RMS in one bin).
            let mut rho: Vec<f64> = noise.iter().map(|n| n.reconstructed).collect();
            rho.sort_by(f64::total_cmp);
            outputs = outputs.metric("bin_noise_rel_rms", rho[rho.len() / 2].sqrt());
        }
        if let Some(before) = plan.predicted_rel_rmse_before {
            outputs = outputs.metric("predicted_rel_rmse_before", before);
        }
        if let Some(after) = plan.steps.last().and_then(|s| s.predicted_rel_rmse_after) {
            outputs = outputs.metric("predicted_rel_rmse_after", after);
        }
        Ok(outputs)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Slices of a profile f(α, cell) sampled without noise at the given angles.
    fn slices(angles: &[f64], f: impl Fn(f64, usize) -> f64) -> Vec<Slice> {
        angles
            .iter()
            .map(|&a| Slice {
                angle_deg: a,
                mean: (0..CELLS).map(|c| f(a, c)).collect(),
                variance: vec![0.0; CELLS],
                pixels: vec![100; CELLS],
                weight: vec![1.0; CELLS],
                pairs_measured: 1,
            })
            .collect()
    }

    fn params() -> ChooseAnglesParams {
        ChooseAnglesParams { per_round: 40, target_rel_rmse: 1e-9, ..Default::default() }
    }

    #[test]
    fn the_curvature_of_a_parabola_is_recovered_from_three_slices() {
        // f = 1 + q·(α − 60)²: relative to f(60) = 1 the curvature is exactly 2q.
        let q = 1e-5;
        let s = slices(&[50.0, 60.0, 75.0], |a, _| 1.0 + q * (a - 60.0).powi(2));
        let kappa = curvatures(&s)[1].unwrap();
        // The level is the RMS of the three slices, not f(60).
        let level = ((1.0f64 + (1.0 + 100.0 * q).powi(2) + (1.0 + 225.0 * q).powi(2)) / 3.0).sqrt();
        assert!((kappa - 2.0 * q / level).abs() < 1e-12 * q, "κ = {kappa}, expected {}", 2.0 * q / level);
    }

    #[test]
    fn noise_alone_is_not_taken_for_curvature() {
        // A flat profile under Gaussian noise of the variance each cell states, over 20 pairs'
        // cells. Without the noise subtracted, κ would be √1.5·σ/(½·20·20) (the variance of
        // b − (a + c)/2); with it, what is left is the sampling scatter of 2,560 squared
        // residuals, a few per cent of that variance.
        use rand::SeedableRng;
        use rand_distr::{Distribution, Normal};
        let sigma = 0.01;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let noise = Normal::new(0.0, sigma).unwrap();
        let cells = 20 * CELLS;
        let s: Vec<Slice> = [40.0, 60.0, 80.0]
            .iter()
            .map(|&a| Slice {
                angle_deg: a,
                mean: (0..cells).map(|_| 1.0 + noise.sample(&mut rng)).collect(),
                variance: vec![sigma * sigma; cells],
                pixels: vec![100; cells],
                weight: vec![1.0; CELLS],
                pairs_measured: 20,
            })
            .collect();
        let kappa = curvatures(&s)[1].unwrap();
        let uncorrected = 1.5f64.sqrt() * sigma / 200.0;
        // Measured 0.0 here (the scatter fell below the expected variance, clamped at 0); a
        // 2σ scatter would leave √(0.056)·uncorrected = 0.24 of it.
        assert!(kappa < 0.3 * uncorrected, "κ = {kappa}, {:.2} of the uncorrected {uncorrected}", kappa / uncorrected);
    }

    #[test]
    fn predicted_error_falls_with_every_angle_chosen() {
        // A profile curving hard at large angles (a Fresnel-like rise) and gently elsewhere.
        let f = |a: f64, c: usize| 1.0 + 0.1 * (c % 7) as f64 + 0.3 * (a / 150.0).powi(6);
        let s = slices(&[20.0, 40.0, 70.0, 110.0, 130.0], f);
        let plan = plan(&s, &Coverage::uniform(&params()), None, &params());
        let errors: Vec<f64> = plan.steps.iter().map(|s| s.predicted_rel_rmse_after.unwrap()).collect();
        assert!(errors.len() >= 5, "only {} angles chosen", errors.len());
        let before = plan.predicted_rel_rmse_before.unwrap();
        assert!(errors[0] < before);
        for w in errors.windows(2) {
            assert!(w[1] <= w[0], "predicted error rose: {errors:?}");
        }
        // The steep end is refined first: the range end the fill would hold flat from 130°, then
        // the widest gap where f bends (70–110°), never the flat low angles.
        assert_eq!(plan.angles_deg[0], 150.0, "{:?}", plan.angles_deg);
        let first: Vec<f64> = plan.angles_deg.iter().take(3).copied().collect();
        assert!(first.iter().all(|a| *a > 70.0), "first angles {first:?} are not where f bends most");
    }

    #[test]
    fn the_plan_stops_at_the_target_and_says_so() {
        let f = |a: f64, _| 1.0 + 0.3 * (a / 150.0).powi(4);
        let s = slices(&[0.0, 40.0, 80.0, 120.0, 150.0], f);
        let before = plan(&s, &Coverage::uniform(&params()), None, &params()).predicted_rel_rmse_before.unwrap();
        // A target above the present prediction: nothing to measure.
        let done = plan(
            &s,
            &Coverage::uniform(&params()),
            None,
            &ChooseAnglesParams { target_rel_rmse: 1.01 * before, ..params() },
        );
        assert!(done.angles_deg.is_empty() && done.stopped, "{done:?}");
        assert!(done.why.contains("meets the target"), "{}", done.why);
        // A target a quarter of it: some angles, and the last prediction meets it.
        let target = 0.25 * before;
        let some =
            plan(&s, &Coverage::uniform(&params()), None, &ChooseAnglesParams { target_rel_rmse: target, ..params() });
        let last = some.steps.last().unwrap().predicted_rel_rmse_after.unwrap();
        assert!(last <= target && some.stopped, "{some:?}");
        let previous = some.steps.iter().rev().nth(1).map_or(before, |s| s.predicted_rel_rmse_after.unwrap());
        assert!(previous > target, "the plan went on past the target");
    }

    #[test]
    fn without_enough_slices_the_angles_spread_out_from_what_was_measured() {
        let s = slices(&[70.0], |_, _| 1.0);
        let plan = plan(&s, &Coverage::uniform(&params()), None, &ChooseAnglesParams { per_round: 3, ..params() });
        // 150° is 80° from 70°, 0° is 70°; then 110° (40° from both) beats 35°.
        assert_eq!(plan.angles_deg, vec![150.0, 0.0, 110.0]);
        assert!(plan
            .steps
            .iter()
            .all(|s| s.reason == "farthest_from_measured" && s.predicted_rel_rmse_after.is_none()));
        assert_eq!(plan.predicted_rel_rmse_before, None);
        assert!(!plan.stopped);
    }

    #[test]
    fn the_rig_reaches_fewer_cells_the_wider_light_and_camera_are_apart() {
        // Near α = 0 the half vector sweeps the whole visible sphere; at 150° the limb stops it
        // at θ_h ≤ 90° − θ_d = 15° (a little more: the camera is 600 mm away, not at infinity).
        // Measured on 64², cells beyond the default 20° highlight: 1.00 at 2.5°, 0.14 at 150°.
        let coverage = Coverage::of_rig(&Setup::new(64, 64), &params());
        let (low, high) = (coverage.share[1], *coverage.share.last().unwrap());
        assert!(low > 0.85 && high < 0.2 && high > 0.1, "share at 2.5°: {low}, at 150°: {high}");
        // At α = 0 the slice is one strip of φ_d (θ_d = 0 leaves φ_d undefined).
        assert!(coverage.share[0] < 0.5 * coverage.share[1], "share at 0°: {}", coverage.share[0]);
        let rest = &coverage.share[1..];
        assert!(rest.windows(2).filter(|w| w[1] > w[0] + 0.05).count() == 0, "{:?}", coverage.share);
    }

    #[test]
    fn the_rig_s_slices_land_where_its_geometry_puts_them_not_at_half_the_angle() {
        // Measured independently from a 128² capture's own wi/wo arrays (numpy, the 60 angles of
        // a 2.5° grid): the weighted mean θ_d is 0.68° at α = 0, 48.16° at 95° (bin 17, where
        // α/2 gives 16), 75.98° at 150° (bin 27, 73 % of it); 22.5° lies 56/44 across bins 4
        // and 3, 25° wholly in bin 4, 45° 70/30 in bins 8 and 7.
        let coverage = Coverage::of_rig(&Setup::new(64, 64), &params());
        let at = |a: f64| coverage.index(a);
        for (angle, bin) in [(2.5, 0), (25.0, 4), (47.5, 8), (95.0, 17), (122.5, 22), (145.0, 26), (150.0, 27)] {
            assert_eq!(coverage.home[at(angle)], bin, "{angle}°: {:?}", coverage.home);
        }
        for (angle, low, high) in [(22.5, 0.45, 0.7), (25.0, 0.95, 1.0), (45.0, 0.6, 0.8), (150.0, 0.6, 0.85)] {
            let purity = coverage.purity[at(angle)];
            assert!(purity >= low && purity <= high, "{angle}°: purity {purity}");
        }
        // 95° lies in the low part of bin 17 (48.16° against its centre 49.2°: −0.37 of a bin).
        let offset = coverage.offset[at(95.0)];
        assert!((-0.55..-0.2).contains(&offset), "offset at 95°: {offset}");
    }

    #[test]
    fn angles_fill_empty_theta_d_bins_and_stop_when_every_reachable_bin_holds_one() {
        // Curving hard at high angles: without bins the splits would crowd there.
        let f = |a: f64, c: usize| 1.0 + 0.1 * (c % 5) as f64 + 0.5 * (a / 150.0).powi(8);
        let measured = [0.0, 40.0, 80.0, 120.0, 150.0];
        let params = ChooseAnglesParams { min_gap_deg: 2.5, ..params() };
        let plan = plan(&slices(&measured, f), &Coverage::uniform(&params), None, &params);
        let mut all: Vec<f64> = measured.iter().copied().chain(plan.angles_deg.iter().copied()).collect();
        all.sort_by(f64::total_cmp);
        let bins: Vec<usize> = all.iter().map(|&a| theta_d_bin(a, 32)).collect();
        // One angle per bin, and every bin from 0° to 150° (bins 0–26 of 5.625° of α) holds one.
        assert!(bins.windows(2).all(|w| w[1] > w[0]), "two angles share a bin: {all:?} → {bins:?}");
        assert_eq!(bins, (0..=26).collect::<Vec<_>>(), "{all:?}");
        // Nothing is left to interpolate, so the prediction is 0 and meets any target.
        assert_eq!(plan.steps.last().unwrap().predicted_rel_rmse_after, Some(0.0));
        assert!(plan.stopped && plan.why.contains("meets the target"), "{}", plan.why);
        // The curved half is filled first.
        assert!(plan.angles_deg.iter().take(3).all(|a| *a > 80.0), "{:?}", plan.angles_deg);
        // Without bins the same plan keeps splitting below a bin's width.
        let unbinned = super::plan(
            &slices(&measured, f),
            &Coverage::uniform(&params),
            None,
            &ChooseAnglesParams { theta_d_bins: 0, ..params.clone() },
        );
        let mut crowded: Vec<usize> =
            measured.iter().chain(&unbinned.angles_deg).map(|&a| theta_d_bin(a, 32)).collect();
        crowded.sort_unstable();
        assert!(crowded.windows(2).any(|w| w[0] == w[1]), "{:?}", unbinned.angles_deg);
    }

    #[test]
    fn eq8_noise_is_propagated_as_the_basis_combines_the_measurements() {
        // A one-component basis in which every pair is the same (B = [1, 1, 1]ᵀ, mean 0), two of
        // its pairs measured with the same level 1 and variance v: P⁺ = [½, ½], so every pair is
        // reconstructed as the mean of the two, with variance v/2. A comparison cell holds 8 of a
        // 32³ table's (θ_h, φ_d) bins, so a bin averages 8 times fewer pixels.
        use crate::acquisition::spectra::all_pairs;
        let pairs: Vec<Pair> = all_pairs().into_iter().take(3).collect();
        let basis = || Basis {
            pairs: pairs.clone(),
            mean: vec![0.0; 3],
            rows: vec![1.0; 3],
            matrix: faer::Mat::from_fn(3, 1, |_, _| 1.0),
            k: 1,
            saturated: false,
            leak: vec![0.0; 3],
        };
        let propagation = Propagation::new(basis(), &pairs[..2]).unwrap();
        let v = 3e-6;
        let slice = Slice {
            angle_deg: 40.0,
            mean: vec![1.0; 2 * CELLS],
            variance: vec![v; 2 * CELLS],
            pixels: vec![100; 2 * CELLS],
            weight: vec![0.5; CELLS],
            pairs_measured: 2,
        };
        let noise = propagation.noise(&slice, 32, false);
        assert!((noise.direct - 8.0 * v).abs() < 1e-12 * v, "{noise:?}");
        assert!((noise.reconstructed - 4.0 * v).abs() < 1e-12 * v, "{noise:?}");
        // A pair the basis does not hold is refused, naming it.
        let other = all_pairs()[5];
        let error = Propagation::new(basis(), &[other]).err().expect("an unknown pair");
        assert!(error.to_string().contains(&other.label()), "{error}");
    }

    #[test]
    fn once_every_bin_holds_a_slice_repeats_go_where_the_noise_weighs_most() {
        // One slice per θ_d bin (the step nearest each bin's centre), flat: nothing to
        // interpolate. Every bin's relative noise is q except bin 22's, 100 q. The prediction
        // is then √(Σ_b w_b ρ_b / 150) over the stretches w_b of turntable angle each bin stands
        // for (candidates on the 2.5° step, ±1.25°), and bin 22 (α in [123.75°, 129.375°):
        // candidates 125° and 127.5°) stands for w = 5°. A second slice there halves its term.
        let centres: Vec<f64> =
            (0..27).map(|b| ((b as f64 + 0.5) * 5.625 / 2.5).round() * 2.5).map(|a: f64| a.min(150.0)).collect();
        let params = ChooseAnglesParams { min_gap_deg: 2.5, per_round: 3, ..params() };
        let s = slices(&centres, |_, _| 1.0);
        let (q, loud) = (1e-6, 1e-4);
        let noise: Vec<SliceNoise> = centres
            .iter()
            .map(|&a| {
                let rho = if theta_d_bin(a, 32) == 22 { loud } else { q };
                SliceNoise { direct: rho, reconstructed: rho, dense: false }
            })
            .collect();
        let plan = plan(&s, &Coverage::uniform(&params), Some(&noise), &params);
        let before = plan.predicted_rel_rmse_before.unwrap();
        let expected = ((q * 145.0 + loud * 5.0) / 150.0).sqrt();
        assert!((before - expected).abs() < 1e-12, "before {before}, expected {expected}");
        assert!(plan.steps.iter().all(|s| s.reason == "repeat_in_measured_bin"), "{plan:?}");
        assert_eq!(theta_d_bin(plan.angles_deg[0], 32), 22, "{:?}", plan.angles_deg);
        let after = plan.steps[0].predicted_rel_rmse_after.unwrap();
        let expected = ((q * 145.0 + loud * 5.0 / 2.0) / 150.0).sqrt();
        assert!((after - expected).abs() < 1e-12, "after {after}, expected {expected}");
        let errors: Vec<f64> = plan.steps.iter().map(|s| s.predicted_rel_rmse_after.unwrap()).collect();
        assert!(errors.windows(2).all(|w| w[1] < w[0]), "{errors:?}");
        // Without the noise nothing is left to choose: every bin is measured.
        let quiet = super::plan(&s, &Coverage::uniform(&params), None, &params);
        assert!(quiet.angles_deg.is_empty(), "{quiet:?}");
    }

    #[test]
    fn with_the_noise_modelled_the_prediction_still_falls_with_every_angle() {
        // Curving hard at large angles, five slices of differing noise: splits fill the empty
        // bins first, then repeats average the noisiest down; no step may raise the prediction.
        let f = |a: f64, c: usize| 1.0 + 0.1 * (c % 7) as f64 + 0.3 * (a / 150.0).powi(6);
        let measured = [20.0, 40.0, 70.0, 110.0, 130.0];
        let params = ChooseAnglesParams { min_gap_deg: 2.5, per_round: 60, ..params() };
        let noise: Vec<SliceNoise> = [4e-6, 1e-6, 9e-6, 2e-6, 3e-5]
            .iter()
            .map(|&rho| SliceNoise { direct: rho, reconstructed: rho, dense: false })
            .collect();
        let plan = plan(&slices(&measured, f), &Coverage::uniform(&params), Some(&noise), &params);
        let errors: Vec<f64> = plan.steps.iter().map(|s| s.predicted_rel_rmse_after.unwrap()).collect();
        let before = plan.predicted_rel_rmse_before.unwrap();
        assert!(errors[0] <= before, "{before} → {errors:?}");
        assert!(errors.windows(2).all(|w| w[1] <= w[0]), "the prediction rose: {errors:?}");
        let reasons: Vec<&str> = plan.steps.iter().map(|s| s.reason.as_str()).collect();
        let first_repeat = reasons.iter().position(|r| *r == "repeat_in_measured_bin").expect("no repeat");
        assert!(first_repeat > 0 && reasons[..first_repeat].iter().all(|r| *r == "largest_predicted_error"));
        assert!(plan.stopped, "{}", plan.why);
    }

    #[test]
    fn the_range_ends_are_measured_where_their_slices_fill_a_bin() {
        // α = 0 gives one strip of φ_d; 2.5° lands in the same bin and reaches every cell.
        let params = ChooseAnglesParams { per_round: 2, ..params() };
        let coverage = Coverage::of_rig(&Setup::new(64, 64), &params);
        let plan = plan(&slices(&[70.0], |_, _| 1.0), &coverage, None, &params);
        assert_eq!(plan.angles_deg, vec![150.0, 2.5], "{plan:?}");
    }

    #[test]
    fn a_bin_count_that_could_choose_nothing_is_refused() {
        for bins in [1, 2000] {
            let error = ChooseAnglesParams { theta_d_bins: bins, ..params() }.validate().unwrap_err();
            assert_eq!(error.param, "theta_d_bins", "{bins}: {error:?}");
        }
        for bins in [0, 2, 32, 1024] {
            assert!(ChooseAnglesParams { theta_d_bins: bins, ..params() }.validate().is_ok(), "{bins}");
        }
    }

    #[test]
    fn no_angle_is_chosen_closer_than_the_minimum_gap() {
        let f = |a: f64, _| 1.0 + 0.5 * (a / 150.0).powi(3);
        let angles: Vec<f64> = (0..=15).map(|i| i as f64 * 10.0).collect();
        let plan = plan(
            &slices(&angles, f),
            &Coverage::uniform(&params()),
            None,
            &ChooseAnglesParams { min_gap_deg: 5.0, theta_d_bins: 0, ..params() },
        );
        let mut all = angles.clone();
        all.extend(&plan.angles_deg);
        all.sort_by(f64::total_cmp);
        assert!(all.windows(2).all(|w| w[1] - w[0] >= 5.0 - 1e-9), "{all:?}");
        assert!(plan.stopped && plan.why.contains("narrower"), "{}", plan.why);
    }
}
