//! Eq. 8 per sparse angle: the affine map from the measured pairs to every pair (a stabilised
//! pseudo-inverse of the basis rows measured), and Gauss–Newton where the saturated basis meets
//! a crosstalk leak.

use super::inputs::{Basis, Samples};
use super::weighted::{self, Weighting};
use super::{ReconstructParams, Regularization};
use crate::steering::pca::{desaturate, saturate, saturate_slope};
use crate::streaming_stores;
use faer::Mat;
use rayon::prelude::*;
use stage_api::StageError;

/// Pixels solved together (their per-pixel results are held until scattered into the angle).
const PIXEL_BLOCK: usize = 4096;

/// One measured pair at a sparse angle, as the reconstruction sees it.
pub(super) struct Measurement {
    pub setting: usize,
    pub row: usize,
    /// What the value is of the basis's pairs: value = Σ weight·R[basis row]. `[(row, 1)]` for a
    /// value that is its own pair's R; otherwise the passband response calibration recorded
    /// (or, without one, R_row + c·R_diagonal for a leak left in beyond the basis's).
    pub terms: Vec<(usize, f64)>,
}

impl Measurement {
    fn is_plain(&self) -> bool {
        self.terms.len() == 1 && self.terms[0] == (self.row, 1.0)
    }
}

/// The solver of one sparse angle: G = B·P⁺ and offset = mean − G·mean_P, in the basis's space.
pub(super) struct AngleModel {
    pub measurements: Vec<Measurement>,
    pub gain: Mat<f64>,
    pub offset: Vec<f64>,
    /// P⁺ (k × m), the start of the Gauss–Newton iterations.
    pub pinv: Mat<f64>,
    /// P as each measurement sees the basis (m × k, leaks and passbands included) and its mean:
    /// what the weighted solve (`weighted.rs`) fits per pixel.
    pub effective: Mat<f64>,
    pub effective_mean: Vec<f64>,
    pub nonlinear: bool,
    pub cond: f64,
    pub truncated: usize,
    pub unused_settings: usize,
}

impl AngleModel {
    pub fn new(
        basis: &Basis,
        sparse: &Samples,
        angle: usize,
        params: &ReconstructParams,
        basis_rectified: bool,
    ) -> Result<AngleModel, StageError> {
        let pairs = crate::acquisition::spectra::all_pairs();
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
            // The passband response is in rectified units: it applies when the basis is too.
            let response = sparse
                .info
                .passband_response
                .get(s)
                .filter(|r| !r.is_empty() && basis_rectified && params.model_crosstalk);
            let response_terms: Option<Vec<(usize, f64)>> = response.and_then(|r| {
                r.iter()
                    .map(|&(pair, w)| {
                        let p = pairs.get(pair)?;
                        basis.index_of(p.excitation, p.emission).map(|row| (row, w))
                    })
                    .collect()
            });
            let terms = match (response_terms, diagonal) {
                (Some(terms), _) => terms,
                (None, Some(d)) if leak != 0.0 => vec![(row, 1.0), (d, leak)],
                _ => vec![(row, 1.0)],
            };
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
            measurements.push(Measurement { setting: s, row, terms });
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
            measurements[j].terms.iter().map(|&(t, w)| w * basis.row(t)[l]).sum()
        });
        let effective_mean: Vec<f64> =
            measurements.iter().map(|m| m.terms.iter().map(|&(t, w)| w * basis.mean[t]).sum()).collect();
        let nonlinear = basis.saturated && measurements.iter().any(|m| !m.is_plain());
        // The leak-free start of the nonlinear case uses P itself; the linear case is exact with
        // the leak rows.
        let start = if nonlinear {
            Mat::<f64>::from_fn(measurements.len(), basis.k, |j, l| basis.row(measurements[j].row)[l])
        } else {
            effective.clone()
        };
        let start_mean: Vec<f64> =
            if nonlinear { measurements.iter().map(|m| basis.mean[m.row]).collect() } else { effective_mean.clone() };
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
            effective,
            effective_mean,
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
pub(super) struct ReconstructedAngle {
    pub summary: AngleSummary,
    pub arrays: AngleArrays,
}

pub(super) fn reconstruct_angle(
    basis: &Basis,
    sparse: &Samples,
    angle: usize,
    angle_deg: f64,
    model: &AngleModel,
    weighting: Option<&Weighting>,
    recycled: Option<AngleArrays>,
) -> ReconstructedAngle {
    let mut arrays = AngleArrays::invalid(basis.pairs.len() * sparse.pixels, recycled);
    let (iterations, invalid_inputs) = if let Some(weighting) = weighting {
        (0, weighted::solve(basis, sparse, angle, model, weighting, &mut arrays))
    } else if !model.nonlinear && !basis.saturated {
        (0, solve_linear_by_pair(sparse, angle, model, &mut arrays))
    } else {
        solve_by_pixel(basis, sparse, angle, model, &mut arrays)
    };
    let summary = AngleSummary {
        angle_deg,
        measured: model.measurements.len(),
        cond: model.cond,
        truncated: model.truncated,
        iterations,
        invalid_inputs,
        unused_settings: model.unused_settings,
    };
    ReconstructedAngle { summary, arrays }
}

/// One angle's output, pairs × pixels (pair-major), filled with "invalid" (0, ∞, 0) until solved.
pub(super) struct AngleArrays {
    pub value: Vec<f32>,
    pub variance: Vec<f32>,
    pub valid: Vec<u8>,
}

impl AngleArrays {
    /// `len` invalid entries, in the arrays of an angle already written when given: refilling
    /// pages the process has is far cheaper than fresh ones (401 MB per angle at 512², each
    /// fresh page zeroed by the kernel first).
    pub fn invalid(len: usize, recycled: Option<AngleArrays>) -> AngleArrays {
        match recycled {
            Some(mut arrays) if arrays.value.len() == len => {
                arrays.value.fill(0.0);
                arrays.variance.fill(f32::INFINITY);
                arrays.valid.fill(0);
                arrays
            }
            _ => AngleArrays { value: vec![0f32; len], variance: vec![f32::INFINITY; len], valid: vec![0u8; len] },
        }
    }
}

/// Every pixel by `solve_pixel` (the saturated case, with Gauss–Newton where leaks meet the
/// saturated basis). Returns the most Gauss–Newton iterations and the invalid inputs.
fn solve_by_pixel(
    basis: &Basis,
    sparse: &Samples,
    angle: usize,
    model: &AngleModel,
    arrays: &mut AngleArrays,
) -> (usize, usize) {
    let n = basis.pairs.len();
    let pixels = sparse.pixels;
    let (mut iterations, mut invalid_inputs) = (0, 0);
    // Pixels are solved in blocks so that only one block's per-pixel results exist at a time
    // (all of them at once were more memory than the angle's output).
    for start in (0..pixels).step_by(PIXEL_BLOCK) {
        let end = (start + PIXEL_BLOCK).min(pixels);
        let solved: Vec<Option<PixelResult>> = (start..end)
            .into_par_iter()
            .map(|p| {
                let has_geometry = sparse.wi(angle, p)[2].is_finite();
                has_geometry.then(|| solve_pixel(basis, sparse, model, p)).flatten()
            })
            .collect();
        for (p, result) in (start..end).zip(solved) {
            match result {
                Some(r) if r.values.iter().all(|v| v.is_finite()) => {
                    for c in 0..n {
                        arrays.value[c * pixels + p] = r.values[c] as f32;
                        arrays.variance[c * pixels + p] = r.variances[c] as f32;
                        arrays.valid[c * pixels + p] = 1;
                    }
                    iterations = iterations.max(r.iterations);
                }
                Some(_) => invalid_inputs += 1,
                None => {
                    let measured_somewhere =
                        model.measurements.iter().any(|m| sparse.valid[m.setting * pixels + p] == 1);
                    invalid_inputs += usize::from(measured_somewhere && sparse.wi(angle, p)[2].is_finite());
                }
            }
        }
    }
    (iterations, invalid_inputs)
}

/// The linear, unsaturated case of Eq. 8 (the default), by [`eq8_over_pixels`]: bit-identical
/// to `solve_pixel`. Returns the pixels with some measured pair valid but not all (or a result
/// that is not finite).
fn solve_linear_by_pair(sparse: &Samples, angle: usize, model: &AngleModel, arrays: &mut AngleArrays) -> usize {
    let AngleArrays { value, variance, valid } = arrays;
    let pixels = sparse.pixels;
    let m = model.measurements.len();
    let has_geometry: Vec<bool> = (0..pixels).map(|p| sparse.wi(angle, p)[2].is_finite()).collect();
    let mut usable = has_geometry.clone();
    let mut measured_somewhere = vec![false; pixels];
    let (mut measured, mut variances) = (vec![vec![0.0f64; pixels]; m], vec![vec![0.0f64; pixels]; m]);
    for (j, x) in model.measurements.iter().enumerate() {
        let row = x.setting * pixels..(x.setting + 1) * pixels;
        let (v, var, ok) = (&sparse.value[row.clone()], &sparse.variance[row.clone()], &sparse.valid[row]);
        for p in 0..pixels {
            let (v, var) = (v[p] as f64, var[p] as f64);
            measured_somewhere[p] |= ok[p] == 1;
            usable[p] &= ok[p] == 1 && v.is_finite() && var.is_finite();
            measured[j][p] = v;
            variances[j][p] = var;
        }
    }
    let input = PixelMeasurements { value: &measured, variance: &variances, usable: &usable };
    let rows = PairRows { value: &mut value[..], variance: &mut variance[..], valid: &mut valid[..] };
    let not_finite = eq8_over_pixels(&model.gain, &model.offset, &input, rows);
    // A pixel with any pair not finite is invalid in every pair, as in `solve_pixel`.
    let mut dropped = not_finite;
    dropped.sort_unstable();
    dropped.dedup();
    for &p in &dropped {
        for c in 0..model.offset.len() {
            let at = c * pixels + p;
            (value[at], variance[at], valid[at]) = (0.0, f32::INFINITY, 0);
        }
    }
    let unusable = (0..pixels).filter(|&p| !usable[p] && measured_somewhere[p] && has_geometry[p]).count();
    dropped.len() + unusable
}

/// Measurements at many pixels: row j of `value` and `variance` is measurement j at every pixel;
/// `usable` marks the pixels where every measurement is valid and finite.
pub struct PixelMeasurements<'a> {
    pub value: &'a [Vec<f64>],
    pub variance: &'a [Vec<f64>],
    pub usable: &'a [bool],
}

/// Output rows, pairs × pixels; unusable pixels are written as invalid (0, ∞, 0).
pub struct PairRows<'a> {
    pub value: &'a mut [f32],
    pub variance: &'a mut [f32],
    pub valid: &'a mut [u8],
}

/// Pixels a worker solves together: its measurements (m × 2 × 8 KiB) stay in cache while it
/// runs through every pair, so each input is read from memory once, not once per pair.
const PIXEL_CHUNK: usize = 1024;

/// One pair's value, variance and validity over one chunk of pixels, borrowed from the output.
type PairPieces<'a> = (&'a mut [f32], &'a mut [f32], &'a mut [u8]);

/// Eq. 8 of the linear case over many pixels: value = offset + G·m and variance = (G∘G)·σ².
/// Parallel over chunks of pixels; within a chunk, pair by pair, with the inner loop over pixels
/// (no reduction to reorder, so it vectorises), in the order `solve_pixel` uses: the results are
/// bit-identical to it and to any thread count. Returns the usable pixels whose value is not
/// finite in some pair, in order (with repeats).
pub fn eq8_over_pixels(gain: &Mat<f64>, offset: &[f64], input: &PixelMeasurements, out: PairRows) -> Vec<usize> {
    let (pairs, m, pixels) = (offset.len(), gain.ncols(), input.usable.len());
    if pixels == 0 {
        return vec![];
    }
    let gains: Vec<Vec<f64>> = (0..pairs).map(|c| (0..m).map(|j| gain[(c, j)]).collect()).collect();
    let mut chunks: Vec<Vec<PairPieces>> =
        (0..pixels.div_ceil(PIXEL_CHUNK)).map(|_| Vec::with_capacity(pairs)).collect();
    let rows = out.value.chunks_mut(pixels).zip(out.variance.chunks_mut(pixels)).zip(out.valid.chunks_mut(pixels));
    for ((values, variances), valid) in rows {
        let pieces =
            values.chunks_mut(PIXEL_CHUNK).zip(variances.chunks_mut(PIXEL_CHUNK)).zip(valid.chunks_mut(PIXEL_CHUNK));
        for (chunk, ((v, s), ok)) in chunks.iter_mut().zip(pieces) {
            chunk.push((v, s, ok));
        }
    }
    chunks
        .into_par_iter()
        .enumerate()
        .flat_map_iter(|(b, rows)| {
            let start = b * PIXEL_CHUNK;
            let len = PIXEL_CHUNK.min(pixels - start);
            let values: Vec<&[f64]> = input.value.iter().map(|row| &row[start..start + len]).collect();
            let variances: Vec<&[f64]> = input.variance.iter().map(|row| &row[start..start + len]).collect();
            let usable = &input.usable[start..start + len];
            let chunk = Chunk { values: &values, variances: &variances, usable, all_usable: !usable.contains(&false) };
            let mut not_finite = vec![];
            for (c, (value, variance, valid)) in rows.into_iter().enumerate() {
                solve_pair_chunk(&chunk, &gains[c], offset[c], PairChunk { value, variance, valid }, &mut not_finite);
            }
            streaming_stores::fence();
            not_finite.into_iter().map(move |i| start + i)
        })
        .collect()
}

/// One chunk of pixels' measurements.
struct Chunk<'a> {
    values: &'a [&'a [f64]],
    variances: &'a [&'a [f64]],
    usable: &'a [bool],
    all_usable: bool,
}

/// One pair's outputs over a chunk.
struct PairChunk<'a> {
    value: &'a mut [f32],
    variance: &'a mut [f32],
    valid: &'a mut [u8],
}

/// y += G·m and s2 += (G∘G)·σ² with the number of measurements a constant, so that the sum over
/// measurements stays in registers and the loop over pixels vectorises (same order of operations
/// as `accumulate_any`).
#[inline(always)]
fn accumulate_fixed<const M: usize>(chunk: &Chunk, gain: &[f64; M], y: &mut [f64], s2: &mut [f64]) {
    let len = y.len();
    let s2 = &mut s2[..len];
    let values: [&[f64]; M] = std::array::from_fn(|j| &chunk.values[j][..len]);
    let variances: [&[f64]; M] = std::array::from_fn(|j| &chunk.variances[j][..len]);
    // (1·g·1)² in `solve_pixel`: the same bits as g·g.
    let gain_squared: [f64; M] = std::array::from_fn(|j| gain[j] * gain[j]);
    for i in 0..len {
        let (mut sum, mut sum2) = (y[i], s2[i]);
        for j in 0..M {
            sum += gain[j] * values[j][i];
            sum2 += gain_squared[j] * variances[j][i];
        }
        (y[i], s2[i]) = (sum, sum2);
    }
}

#[inline(always)]
fn accumulate_any(chunk: &Chunk, gain: &[f64], y: &mut [f64], s2: &mut [f64]) {
    let len = y.len();
    for (j, &g) in gain.iter().enumerate() {
        let g2 = g * g;
        let (t, var) = (&chunk.values[j][..len], &chunk.variances[j][..len]);
        for i in 0..len {
            y[i] += g * t[i];
            s2[i] += g2 * var[i];
        }
    }
}

/// One pair over one chunk: every pixel is computed (loops over pixels with nothing to reorder,
/// which vectorise), then the unusable ones are set back to invalid. Appends the usable pixels
/// whose value is not finite (chunk offsets).
fn solve_pair_chunk(chunk: &Chunk, gain: &[f64], offset: f64, out: PairChunk, not_finite: &mut Vec<usize>) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx512f") {
        // SAFETY: this CPU has AVX-512F (checked just above).
        return unsafe { solve_pair_chunk_avx512(chunk, gain, offset, out, not_finite) };
    }
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: this CPU has AVX2 (checked just above).
        return unsafe { solve_pair_chunk_avx2(chunk, gain, offset, out, not_finite) };
    }
    solve_pair_chunk_portable(chunk, gain, offset, out, not_finite)
}

/// The same code for AVX-512's eight f64 lanes (multiplies and adds apart, as for AVX2: the
/// same bits on every machine).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn solve_pair_chunk_avx512(
    chunk: &Chunk,
    gain: &[f64],
    offset: f64,
    out: PairChunk,
    not_finite: &mut Vec<usize>,
) {
    solve_pair_chunk_portable(chunk, gain, offset, out, not_finite)
}

/// The same code compiled for AVX2's four f64 lanes. No FMA: a fused multiply–add rounds once,
/// which would change the results' last bits between machines.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn solve_pair_chunk_avx2(chunk: &Chunk, gain: &[f64], offset: f64, out: PairChunk, not_finite: &mut Vec<usize>) {
    solve_pair_chunk_portable(chunk, gain, offset, out, not_finite)
}

#[inline(always)]
fn solve_pair_chunk_portable(chunk: &Chunk, gain: &[f64], offset: f64, out: PairChunk, not_finite: &mut Vec<usize>) {
    let len = chunk.usable.len();
    let (value, variance, valid) = (&mut out.value[..len], &mut out.variance[..len], &mut out.valid[..len]);
    // Sums start at −0.0, as `Iterator::sum` does (x + −0.0 is x for every x, zeros too).
    let (mut y, mut s2) = ([-0.0f64; PIXEL_CHUNK], [-0.0f64; PIXEL_CHUNK]);
    let (y, s2) = (&mut y[..len], &mut s2[..len]);
    macro_rules! fixed {
        ($($m:literal)*) => {
            match gain.len() {
                $($m => accumulate_fixed::<$m>(chunk, gain.try_into().unwrap(), y, s2),)*
                _ => accumulate_any(chunk, gain, y, s2),
            }
        };
    }
    fixed!(1 2 3 4 5 6 7 8);
    // Assembled here, then streamed out: the rows are hundreds of megabytes, far past the cache.
    let (mut v32, mut s32, mut ok) = ([0f32; PIXEL_CHUNK], [0f32; PIXEL_CHUNK], [1u8; PIXEL_CHUNK]);
    let (v32, s32, ok) = (&mut v32[..len], &mut s32[..len], &mut ok[..len]);
    for i in 0..len {
        y[i] += offset;
        v32[i] = y[i] as f32;
        s32[i] = s2[i] as f32;
    }
    let finite = y.iter().fold(true, |all, v| all & v.is_finite());
    if !(finite && chunk.all_usable) {
        for i in 0..len {
            if !chunk.usable[i] {
                (v32[i], s32[i], ok[i]) = (0.0, f32::INFINITY, 0);
            } else if !y[i].is_finite() {
                not_finite.push(i);
            }
        }
    }
    streaming_stores::copy_f32(v32, value);
    streaming_stores::copy_f32(s32, variance);
    streaming_stores::copy_u8(ok, valid);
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
/// F_j = Σ_t c_t·desat(μ_t + B_t·w) over the measurement's terms, from the leak-free solution. Returns the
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
            let (mut f, mut df) = (0.0, vec![0.0; k]);
            for &(t, c) in &x.terms {
                let y = basis.mean[t] + dot(basis.row(t), &w);
                f += c * desaturate(y);
                for (l, dl) in df.iter_mut().enumerate() {
                    *dl += c * basis.inverse_slope(y) * basis.row(t)[l];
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

/// What is kept of a reconstructed angle once its arrays are written.
#[derive(Clone)]
pub(super) struct AngleSummary {
    pub angle_deg: f64,
    pub measured: usize,
    pub cond: f64,
    pub truncated: usize,
    pub iterations: usize,
    /// Pixels with some measured pair valid but not all (or a result that is not finite).
    pub invalid_inputs: usize,
    pub unused_settings: usize,
}
