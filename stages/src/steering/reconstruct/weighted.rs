//! Eq. 8 weighted per pixel (`model_error` set): each pixel's coefficients are the weighted
//! least-squares fit c = (PᵀWP)⁺ PᵀW (m − μ_P), with W = diag(1 / (σ_j² + (ε·m_j)²)): the
//! measurement's variance from the merge plus a floor, relative to its value, for what the basis
//! does not model. The plain Eq. 8 weighs every measured pair alike, so at a highlight the
//! diagonal pairs (a hundred times their neighbours) decide the coefficients, and a highlight the
//! basis mixes slightly wrongly with the diffuse part reaches every fluorescent pair; weighted, a
//! pair counts by its relative accuracy, and the highlight's pairs count as little as it deserves.
//!
//! P must have full rank at the angle (the plain solve truncated nothing there): weights span
//! many decades (a dim pair's 1/σ² against a highlight's), so a threshold relative to the
//! weighted matrix's largest eigenvalue would drop exactly the highlight's direction. PᵀWP is
//! inverted by its eigendecomposition, only numerically null directions (below 10⁻¹² of the
//! largest) dropped. The variance of each output is
//! Σ_j G_rj² σ_j² with G = B (PᵀWP)⁺ PᵀW, the estimator's own (the floor shapes the weights,
//! not the noise).

use super::inputs::{Basis, Samples};
use super::solver::{AngleArrays, AngleModel};
use faer::Mat;
use rayon::prelude::*;

/// How the weighted solve weighs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weighting {
    /// ε: the relative model error floor.
    pub model_error: f64,
}

/// Eigenvalues of PᵀWP below this share of the largest are numerically null.
const NULL_EIGENVALUE: f64 = 1e-12;

/// Pixels solved together.
const PIXEL_BLOCK: usize = 4096;

/// Solves every pixel of one angle into `arrays`; returns the pixels with some measured pair
/// valid but not all (or a result that is not finite), as the plain solve counts them.
pub(super) fn solve(
    basis: &Basis,
    sparse: &Samples,
    angle: usize,
    model: &AngleModel,
    weighting: &Weighting,
    arrays: &mut AngleArrays,
) -> usize {
    let n = basis.pairs.len();
    let pixels = sparse.pixels;
    let mut invalid = 0;
    for start in (0..pixels).step_by(PIXEL_BLOCK) {
        let end = (start + PIXEL_BLOCK).min(pixels);
        let solved: Vec<PixelOutcome> =
            (start..end).into_par_iter().map(|p| solve_pixel(basis, sparse, angle, model, weighting, p)).collect();
        for (p, outcome) in (start..end).zip(solved) {
            match outcome {
                PixelOutcome::Solved { values, variances } => {
                    for c in 0..n {
                        arrays.value[c * pixels + p] = values[c] as f32;
                        arrays.variance[c * pixels + p] = variances[c] as f32;
                        arrays.valid[c * pixels + p] = 1;
                    }
                }
                PixelOutcome::Invalid => invalid += 1,
                PixelOutcome::Outside => {}
            }
        }
    }
    invalid
}

enum PixelOutcome {
    Solved {
        values: Vec<f64>,
        variances: Vec<f64>,
    },
    /// Measured somewhere but not usable everywhere, or not finite.
    Invalid,
    /// Not on the sample, or measured nowhere.
    Outside,
}

fn solve_pixel(
    basis: &Basis,
    sparse: &Samples,
    angle: usize,
    model: &AngleModel,
    weighting: &Weighting,
    p: usize,
) -> PixelOutcome {
    let pixels = sparse.pixels;
    let mut measured_somewhere = false;
    let mut usable = sparse.wi(angle, p)[2].is_finite();
    let (mut values, mut variances) = (vec![], vec![]);
    for x in &model.measurements {
        let i = x.setting * pixels + p;
        let (ok, v, var) = (sparse.valid[i] == 1, sparse.value[i] as f64, sparse.variance[i] as f64);
        measured_somewhere |= ok;
        usable &= ok && v.is_finite() && var.is_finite();
        values.push(v);
        variances.push(var);
    }
    if !usable {
        let counted = measured_somewhere && sparse.wi(angle, p)[2].is_finite();
        return if counted { PixelOutcome::Invalid } else { PixelOutcome::Outside };
    }
    match fit(basis, model, weighting, &values, &variances) {
        Some((values, variances)) if values.iter().chain(&variances).all(|v| v.is_finite()) => {
            PixelOutcome::Solved { values, variances }
        }
        _ => PixelOutcome::Invalid,
    }
}

/// The weighted fit of one pixel's measurements: every pair's value and variance.
fn fit(
    basis: &Basis,
    model: &AngleModel,
    weighting: &Weighting,
    measured: &[f64],
    variances: &[f64],
) -> Option<(Vec<f64>, Vec<f64>)> {
    let (m, k) = (measured.len(), basis.k);
    let p = &model.effective;
    let weights: Vec<f64> = measured
        .iter()
        .zip(variances)
        .map(|(&v, &var)| 1.0 / (var + (weighting.model_error * v).powi(2)).max(f64::MIN_POSITIVE))
        .collect();
    let information = Mat::<f64>::from_fn(k, k, |a, b| (0..m).map(|j| weights[j] * p[(j, a)] * p[(j, b)]).sum());
    let eigen = information.self_adjoint_eigen(faer::Side::Lower).ok()?;
    let lambdas: Vec<f64> = (0..k).map(|l| eigen.S()[l]).collect();
    let largest = lambdas.iter().copied().fold(0.0, f64::max);
    if largest <= 0.0 {
        return None;
    }
    let factors: Vec<f64> =
        lambdas.iter().map(|&lambda| if lambda <= NULL_EIGENVALUE * largest { 0.0 } else { 1.0 / lambda }).collect();
    let u = eigen.U();
    // H = (PᵀWP)⁺ PᵀW (k × m).
    let inverse = Mat::<f64>::from_fn(k, k, |a, b| (0..k).map(|l| u[(a, l)] * factors[l] * u[(b, l)]).sum());
    let h = Mat::<f64>::from_fn(k, m, |a, j| (0..k).map(|b| inverse[(a, b)] * p[(j, b)]).sum::<f64>() * weights[j]);
    let residual: Vec<f64> = (0..m).map(|j| measured[j] - model.effective_mean[j]).collect();
    let coefficients: Vec<f64> = (0..k).map(|a| (0..m).map(|j| h[(a, j)] * residual[j]).sum()).collect();
    let n = basis.pairs.len();
    let mut values = vec![0.0; n];
    let mut out_variances = vec![0.0; n];
    for r in 0..n {
        let row = basis.row(r);
        values[r] = basis.mean[r] + (0..k).map(|a| row[a] * coefficients[a]).sum::<f64>();
        out_variances[r] = (0..m).map(|j| (0..k).map(|a| row[a] * h[(a, j)]).sum::<f64>().powi(2) * variances[j]).sum();
    }
    Some((values, out_variances))
}
