//! The reconstruction's propagated noise in the BRRDF's measured θ_d bins: what a second slice in
//! a bin averages down, and what a slice in a new bin brings with it.
//!
//! A slice fills one θ_d bin of the table. The bin's value at a (θ_h, φ_d) cell is the mean of
//! the pixels that land there, reconstructed by Eq. 8 from the selected pairs (f = offset + G·m,
//! G = B·P⁺ as `reconstruct` builds it with its default truncated SVD), so its variance is
//! (G∘G)·σ² of the measured means. Relative to the bin's squared level, cosine-weighted as the
//! BRRDF's truth metrics weigh it, this is the slice's relative noise variance ρ. A bin holding n
//! slices averages them: Σρ / n². The dense angles measure every pair, so their bins hold the
//! measured pairs' own noise (`direct`).

use super::{Coverage, Density, Slice, CELLS, PHI_D_CELLS, THETA_H_CELLS};
use crate::acquisition::spectra::Pair;
use crate::steering::pca::saturate_slope;
use crate::steering::reconstruct::inputs::Basis;
use crate::steering::reconstruct::{LinearReconstruction, Regularization};
use faer::Mat;
use stage_api::StageError;

/// One slice's relative noise variance in a BRRDF bin it alone fills.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SliceNoise {
    /// The measured pairs' own noise (what a dense angle, measuring every pair, holds).
    pub direct: f64,
    /// Every pair of the basis as Eq. 8 reconstructs it from the measured pairs.
    pub reconstructed: f64,
    /// The slice is a dense angle's (its bin holds `direct`).
    pub dense: bool,
}

impl SliceNoise {
    fn held(&self) -> f64 {
        if self.dense {
            self.direct
        } else {
            self.reconstructed
        }
    }
}

/// Eq. 8 from the selected pairs to every pair of the basis.
pub struct Propagation {
    basis: Basis,
    /// n × m, row-major.
    gain: Vec<f64>,
    offset: Vec<f64>,
    measured: usize,
}

impl Propagation {
    pub(crate) fn new(basis: Basis, pairs: &[Pair]) -> Result<Propagation, StageError> {
        let rows: Vec<usize> = pairs
            .iter()
            .map(|p| {
                basis.index_of(p.excitation, p.emission).ok_or_else(|| StageError::Input {
                    port: "basis".into(),
                    message: format!(
                        "the basis has no row for pair {} of `pairs`: connect the basis the pairs were selected from",
                        p.label()
                    ),
                })
            })
            .collect::<Result<_, _>>()?;
        let p = Mat::<f64>::from_fn(rows.len(), basis.k, |j, l| basis.row(rows[j])[l]);
        let p_mean: Vec<f64> = rows.iter().map(|&r| basis.mean[r]).collect();
        // `reconstruct`'s defaults: the noise a plan predicts is that of the default solve.
        let linear =
            LinearReconstruction::new(&basis.matrix, &basis.mean, &p, &p_mean, Regularization::TruncatedSvd, 1e-3)?;
        let n = basis.pairs.len();
        let gain = (0..n * rows.len()).map(|i| linear.gain[(i / rows.len(), i % rows.len())]).collect();
        Ok(Propagation { basis, gain, offset: linear.offset, measured: rows.len() })
    }

    /// The slice's relative noise variance in one bin of a table with `bins` bins a side (a
    /// comparison cell holds (bins/16)·(bins/8) of the table's (θ_h, φ_d) bins, so a bin averages
    /// that many times fewer pixels).
    pub fn noise(&self, slice: &Slice, bins: usize, dense: bool) -> SliceNoise {
        let m = self.measured;
        let (mut direct, mut direct_level, mut recon, mut recon_level) = (0.0, 0.0, 0.0, 0.0);
        let mut y = vec![0.0; m];
        let mut slope2_var = vec![0.0; m];
        for cell in 0..CELLS {
            let at = |j: usize| j * CELLS + cell;
            if !(0..m).all(|j| slice.usable(at(j))) {
                continue;
            }
            let w = slice.weight[cell];
            for j in 0..m {
                let (mean, var) = (slice.mean[at(j)], slice.variance[at(j)]);
                direct += w * var;
                direct_level += w * mean * mean;
                y[j] = self.basis.forward(mean);
                let slope = if self.basis.saturated { saturate_slope(mean) } else { 1.0 };
                slope2_var[j] = slope * slope * var;
            }
            for (r, gains) in self.gain.chunks(m).enumerate() {
                let yr = self.offset[r] + gains.iter().zip(&y).map(|(g, y)| g * y).sum::<f64>();
                let x = self.basis.inverse(yr);
                let slope = self.basis.inverse_slope(yr);
                let var: f64 = gains.iter().zip(&slope2_var).map(|(g, v)| g * g * v).sum();
                recon += w * slope * slope * var;
                recon_level += w * x * x;
            }
        }
        let per_bin = (bins as f64 / THETA_H_CELLS as f64) * (bins as f64 / PHI_D_CELLS as f64);
        let ratio = |e: f64, l: f64| if l > 0.0 && e.is_finite() { per_bin * e / l } else { 0.0 };
        SliceNoise { direct: ratio(direct, direct_level), reconstructed: ratio(recon, recon_level), dense }
    }
}

/// The noise the measured θ_d bins hold, and what each new slice would add.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct BinNoise {
    /// Per bin: the summed ρ of its slices, how many, and the largest.
    held: Vec<(f64, usize, f64)>,
    /// Each angle measured or chosen with its reconstructed ρ: a new slice is predicted to bring
    /// the nearest one's.
    known: Vec<(f64, f64)>,
}

impl BinNoise {
    pub fn new(slices: &[Slice], noise: &[SliceNoise], coverage: &Coverage) -> BinNoise {
        let mut held = vec![(0.0, 0, 0.0f64); coverage.bins];
        for (slice, n) in slices.iter().zip(noise) {
            let b = coverage.bin_of(slice.angle_deg);
            held[b].0 += n.held();
            held[b].1 += 1;
            held[b].2 = held[b].2.max(n.held());
        }
        let known = slices.iter().zip(noise).map(|(s, n)| (s.angle_deg, n.reconstructed)).collect();
        BinNoise { held, known }
    }

    /// A slice measured at `angle_deg`, predicted to bring the nearest measured angle's ρ.
    pub fn add(&mut self, angle_deg: f64, coverage: &Coverage) {
        let rho = self
            .known
            .iter()
            .min_by(|a, b| (a.0 - angle_deg).abs().total_cmp(&(b.0 - angle_deg).abs()))
            .map_or(0.0, |k| k.1);
        self.add_with(angle_deg, rho, coverage);
    }

    /// A slice measured at `angle_deg` that brings `rho`.
    pub fn add_with(&mut self, angle_deg: f64, rho: f64, coverage: &Coverage) {
        let b = coverage.bin_of(angle_deg);
        self.held[b].0 += rho;
        self.held[b].1 += 1;
        self.held[b].2 = self.held[b].2.max(rho);
        self.known.push((angle_deg, rho));
    }

    /// Σ over the bins of ∫ density × the bin's noise over the stretch of turntable angles
    /// whose slices land in it. A measured bin holds Σρ / n² of its n slices. An empty one is
    /// taken as noisy as the noisiest slice of the measured bins either side: a linear fill
    /// would average its neighbours' noise down to (ρ_A + ρ_B)/3, but the truth says a filled
    /// bin errs more than a measured one (0.83 against 0.5 % with 24 grid angles), and so
    /// measuring a bin never raises the prediction.
    pub fn contribution(&self, density: &Density) -> f64 {
        let measured: Vec<(usize, f64, f64)> = self
            .held
            .iter()
            .enumerate()
            .filter(|(_, (_, n, _))| *n > 0)
            .map(|(b, &(sum, n, worst))| (b, sum / (n * n) as f64, worst))
            .collect();
        if measured.is_empty() {
            return 0.0;
        }
        (0..self.held.len())
            .map(|b| {
                let below = measured.iter().rev().find(|(m, _, _)| *m <= b);
                let above = measured.iter().find(|(m, _, _)| *m >= b);
                let rho = match (below, above) {
                    (Some(&(m, rho, _)), _) if m == b => rho,
                    (Some(&(_, _, a)), Some(&(_, _, c))) => a.max(c),
                    (Some(&(_, _, worst)), None) | (None, Some(&(_, _, worst))) => worst,
                    (None, None) => 0.0,
                };
                match density.coverage.span_of(b) {
                    Some((_, [lo, hi])) if hi > lo => density.mean_over(lo, hi) * (hi - lo) * rho,
                    _ => 0.0,
                }
            })
            .sum()
    }
}
