//! Bandpass rectification: undoing what the filters' finite passbands do to the reflection,
//! where every pair was measured.
//!
//! The quantity calibration defines is the box-band matrix R[o][i] (20 nm bands, as
//! `materials::band_matrix`), but a measurement sees the reflectance r(λ) through the product of
//! the excitation passband E_i (lamp × filter) and the emission response R_o (filter × QE), with
//! tails and crosstalk into the neighbouring bands. Two things follow:
//!
//! - a diagonal pair (i, i) measures ∫E_i R_i r / ∫E_i R_i, a passband-weighted r, not the box
//!   average R_ii;
//! - an off-diagonal pair (i, o) measures its fluorescence R_io plus the reflection the two
//!   passbands' overlap lets through: c_io·∫E_i R_o r / ∫E_i R_o. The overlap sits between the
//!   two band centres, so where r bends (a pigment's absorption edge) neither diagonal alone says
//!   what leaks; subtracting c_io·R_ii (per-pair correction) leaves 6–23 % of the fluorescence
//!   next to the diagonal wrong, noise-free.
//!
//! With r represented in a smooth basis whose box averages are the diagonal unknowns R_jj
//! ([`reflectance_basis`]), every calibrated value is linear in the unknowns: the forward operator
//! F (170 × 170) has the reflectance columns φ_s(j) = ∫E R e_j / ∫E R for every pair s (times
//! c_s, the leak the Spectralon measures, off the diagonal) and the identity for each
//! fluorescent pair's own unknown. Where all 170 pairs were measured at an angle, each pixel's
//! rectified values are F⁻¹·m̃, with the variance propagated through F⁻¹ (the spectrophotometric
//! bandpass correction of ASTM E2729 and Stearns & Stearns, applied to the reflection and solved
//! together with the leak). F is close to the identity and the same at every pixel, so one sparse
//! inverse serves all of them.
//!
//! The fluorescence itself is not deconvolved: with R piecewise constant over band pairs (the
//! textbook model), deconvolving the passbands doubled the error of fluorescence more than 40 nm
//! from the diagonal (2.1 % → 4.5 %, noise-free, fluorescent yellow), because kernels change by
//! several times from band to band and the tails see the near edge of a neighbour, not its
//! average. A smooth two-dimensional basis on the triangle λ_o ≥ λ_i would be the next step.

use crate::acquisition::spectra::{self, Spectrum};
use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::Mat;
use rayon::prelude::*;

/// Inverse entries below this fraction of their row's largest are dropped (their effect is far
/// below the merge noise: the relative error they leave is bounded by it times the row's count).
const SPARSE_TOLERANCE: f64 = 1e-6;

/// The passband shapes: excitation E_i (lamp × filter, per excitation band) and emission
/// response R_o (filter × QE × λ, per emission band), on the 1 nm grid.
pub struct Passbands {
    pub excitation: Vec<Spectrum>,
    pub response: Vec<Spectrum>,
}

/// F⁻¹ as sparse rows over the 170 pairs, and F itself (what an unrectified value is of R).
pub struct Rectifier {
    rows: Vec<Vec<(usize, f64)>>,
    forward: Mat<f64>,
    /// max over pairs of ‖F⁻¹ row‖₂: the noise gain for equal, independent input variances.
    pub noise_gain: f64,
}

/// The reflectance basis: functions e_j on the 1 nm grid such that r(λ) = Σ_j R_j·e_j(λ) is the
/// natural cubic spline through the emission band centres whose 20 nm box averages are the R_j
/// (histopolation), continued as a straight line beyond the first and last centre. Box averages are what R
/// means; a smooth interpolant is what a reflectance is: piecewise-linear hats put a kink at
/// every centre, which inside a diagonal's own passband misstates a curved edge by several
/// per cent.
pub fn reflectance_basis() -> Vec<Spectrum> {
    let centres = spectra::emission_bands();
    let n = centres.len();
    // Point-interpolating natural spline basis b_k (b_k(c_m) = δ_km), evaluated anywhere.
    let second_derivatives: Vec<Vec<f64>> = (0..n).map(|k| natural_spline_moments(n, k)).collect();
    let point_basis = |k: usize, nm: f64| -> f64 {
        let t_all = (nm - centres[0]) / spectra::BAND_WIDTH;
        let y = |q: usize| if q == k { 1.0 } else { 0.0 };
        let h2 = spectra::BAND_WIDTH * spectra::BAND_WIDTH / 6.0;
        let moments = &second_derivatives[k];
        let inside = |t_all: f64| {
            let m = (t_all.floor().max(0.0) as usize).min(n - 2);
            let t = t_all - m as f64;
            (1.0 - t) * y(m)
                + t * y(m + 1)
                + h2 * (((1.0 - t).powi(3) - (1.0 - t)) * moments[m] + (t.powi(3) - t) * moments[m + 1])
        };
        // Beyond the end centres, the straight line the natural spline ends in (its second
        // derivative is zero there): slope per unit t from the end interval.
        let last = (n - 1) as f64;
        if t_all < 0.0 {
            let slope = y(1) - y(0) - h2 * moments[1];
            y(0) + t_all * slope
        } else if t_all > last {
            let slope = y(n - 1) - y(n - 2) + h2 * moments[n - 2];
            y(n - 1) + (t_all - last) * slope
        } else {
            inside(t_all)
        }
    };
    // Box averages of each b_k over each band (midpoint rule, as `band_averages`).
    let box_average = Mat::<f64>::from_fn(n, n, |band, k| {
        (0..20).map(|q| point_basis(k, centres[band] - 9.5 + q as f64)).sum::<f64>() / 20.0
    });
    let to_point = box_average.partial_piv_lu().inverse();
    (0..n).map(|j| Spectrum::from_fn(|nm| (0..n).map(|k| point_basis(k, nm) * to_point[(k, j)]).sum())).collect()
}

/// Second derivatives at the knots of the natural cubic spline through unit data at knot `k`
/// (equal spacing): M_{m−1} + 4M_m + M_{m+1} = 6/h²·(y_{m−1} − 2y_m + y_{m+1}), M_0 = M_{n−1} = 0.
fn natural_spline_moments(n: usize, k: usize) -> Vec<f64> {
    let h2 = spectra::BAND_WIDTH * spectra::BAND_WIDTH;
    let y = |q: usize| if q == k { 1.0 } else { 0.0 };
    let inner = n - 2;
    let system = Mat::<f64>::from_fn(inner, inner, |a, b| match a.abs_diff(b) {
        0 => 4.0,
        1 => 1.0,
        _ => 0.0,
    });
    let rhs = Mat::<f64>::from_fn(inner, 1, |a, _| 6.0 / h2 * (y(a) - 2.0 * y(a + 1) + y(a + 2)));
    let solved = system.partial_piv_lu().solve(&rhs);
    let mut moments = vec![0.0; n];
    for a in 0..inner {
        moments[a + 1] = solved[(a, 0)];
    }
    moments
}

/// Fractions ∫ s·e_j / ∫ s of a spectrum over the reflectance basis.
fn basis_fractions(spectrum: &Spectrum, basis: &[Spectrum]) -> Vec<f64> {
    let total: f64 = spectrum.0.iter().sum();
    basis
        .iter()
        .map(|e| if total > 0.0 { spectrum.0.iter().zip(&e.0).map(|(a, b)| a * b).sum::<f64>() / total } else { 0.0 })
        .collect()
}

/// (excitation band index, emission band index) of each of the 170 pairs.
pub fn pair_indices() -> Vec<(usize, usize)> {
    let (excitation, emission) = (spectra::excitation_bands(), spectra::emission_bands());
    spectra::all_pairs()
        .iter()
        .map(|p| {
            let i = excitation.iter().position(|&x| x == p.excitation.wavelength()).expect("grid band");
            let o = emission.iter().position(|&x| x == p.emission).expect("grid band");
            (i, o)
        })
        .collect()
}

/// The forward operator F (170 × 170, pairs in `all_pairs` order, as rows: measurements, and
/// columns: unknowns). The unknown of a diagonal pair is the box-averaged reflectance of its
/// band. `leak[s]` is c_s of an off-diagonal pair (R per unit reflectance; unused on the
/// diagonal).
pub fn forward_operator(passbands: &Passbands, leak: &[f64]) -> Mat<f64> {
    let pairs = pair_indices();
    let (excitation, emission) = (spectra::excitation_bands(), spectra::emission_bands());
    // The unknown holding the reflectance at emission band centre j.
    let diagonal_unknown: Vec<usize> = (0..emission.len())
        .map(|j| pairs.iter().position(|&(i, o)| o == j && excitation[i] == emission[j]).expect("diagonal pair"))
        .collect();
    let is_diagonal = |(i, o): (usize, usize)| excitation[i] == emission[o];
    let basis = reflectance_basis();
    let mut f = Mat::<f64>::zeros(pairs.len(), pairs.len());
    for (row, &(i, o)) in pairs.iter().enumerate() {
        let overlap = passbands.excitation[i].times(&passbands.response[o]);
        let diagonal = is_diagonal((i, o));
        let scale = if diagonal { 1.0 } else { leak[row] };
        for (j, share) in basis_fractions(&overlap, &basis).into_iter().enumerate() {
            f[(row, diagonal_unknown[j])] += scale * share;
        }
        if !diagonal {
            f[(row, row)] += 1.0;
        }
    }
    f
}

impl Rectifier {
    pub fn new(passbands: &Passbands, leak: &[f64]) -> Result<Rectifier, String> {
        let f = forward_operator(passbands, leak);
        let inverse = f.partial_piv_lu().inverse();
        let n = f.nrows();
        let mut rows = Vec::with_capacity(n);
        let mut noise_gain = 0.0f64;
        for r in 0..n {
            let largest = (0..n).map(|c| inverse[(r, c)].abs()).fold(0.0, f64::max);
            if !largest.is_finite() || largest == 0.0 {
                return Err(format!(
                    "the bandpass forward operator is singular at pair {}",
                    spectra::all_pairs()[r].label()
                ));
            }
            let row: Vec<(usize, f64)> =
                (0..n).map(|c| (c, inverse[(r, c)])).filter(|(_, w)| w.abs() >= SPARSE_TOLERANCE * largest).collect();
            noise_gain = noise_gain.max(row.iter().map(|(_, w)| w * w).sum::<f64>().sqrt());
            rows.push(row);
        }
        Ok(Rectifier { rows, forward: f, noise_gain })
    }

    /// Row `pair` of F as terms (unknown, weight): what that pair's unrectified value is of R.
    pub fn forward_row(&self, pair: usize) -> Vec<(usize, f64)> {
        (0..self.forward.ncols()).map(|c| (c, self.forward[(pair, c)])).filter(|(_, w)| w.abs() > 1e-9).collect()
    }

    /// Rectified value, variance and validity of each pair (outer index) at each pixel, from the
    /// unrectified ones. A pixel is valid for a pair when every input it draws on is.
    pub fn apply(&self, value: &[&[f32]], variance: &[&[f32]], valid: &[&[u8]]) -> Vec<(Vec<f32>, Vec<f32>, Vec<u8>)> {
        let pixels = value.first().map_or(0, |v| v.len());
        self.rows
            .par_iter()
            .map(|row| {
                let mut out = (vec![0.0f32; pixels], vec![f32::INFINITY; pixels], vec![0u8; pixels]);
                for p in 0..pixels {
                    if row.iter().any(|&(s, _)| valid[s][p] == 0) {
                        continue;
                    }
                    let (mut m, mut v) = (0.0f64, 0.0f64);
                    for &(s, w) in row {
                        m += w * value[s][p] as f64;
                        v += w * w * variance[s][p] as f64;
                    }
                    (out.0[p], out.1[p], out.2[p]) = (m as f32, v as f32, 1);
                }
                out
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The nominal rig's passbands (the virtual instrument's filters, lamp and QE).
    fn nominal() -> Passbands {
        let qe = spectra::camera_quantum_efficiency();
        Passbands {
            excitation: spectra::excitation_bands()
                .iter()
                .map(|&nm| spectra::excitation_spectrum(spectra::Excitation::Band(nm)))
                .collect(),
            response: spectra::emission_bands()
                .iter()
                .map(|&nm| spectra::photon_response(&spectra::tunable_filter(nm), &qe))
                .collect(),
        }
    }

    /// A smooth reflectance edge (a logistic from 5 % to 60 % at 570 nm, 12 nm wide), seen
    /// through a narrow passband at 560 nm: the basis, fed the edge's box averages, predicts what
    /// the passband integrates to within 0.2 %.
    #[test]
    fn the_reflectance_basis_reproduces_a_curved_edge_through_a_passband() {
        let edge = |nm: f64| 0.05 + 0.55 / (1.0 + (-(nm - 570.0) / 12.0).exp());
        let boxes: Vec<f64> = spectra::emission_bands()
            .iter()
            .map(|&c| (0..20).map(|q| edge(c - 9.5 + q as f64)).sum::<f64>() / 20.0)
            .collect();
        let passband = Spectrum::from_fn(|nm| (-0.5 * ((nm - 560.0) / 4.5f64).powi(2)).exp());
        let direct = passband.0.iter().enumerate().map(|(k, v)| v * edge(spectra::grid_wavelength(k))).sum::<f64>()
            / passband.0.iter().sum::<f64>();
        let predicted: f64 =
            basis_fractions(&passband, &reflectance_basis()).iter().zip(&boxes).map(|(f, r)| f * r).sum();
        assert!((predicted / direct - 1.0).abs() < 2e-3, "{predicted} vs {direct}");
    }

    #[test]
    fn the_operator_is_near_the_identity_and_its_inverse_gains_little_noise() {
        let leak = vec![0.1; 170];
        let rectifier = Rectifier::new(&nominal(), &leak).unwrap();
        assert!(rectifier.noise_gain > 1.0 && rectifier.noise_gain < 2.0, "gain {}", rectifier.noise_gain);
    }
}
