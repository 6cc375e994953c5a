//! Bandpass rectification: undoing what the filters' finite passbands do to the reflection and
//! to the fluorescence, where every pair was measured.
//!
//! The quantity calibration defines is the box-band matrix R[o][i] (20 nm bands, as
//! `materials::band_matrix`), but a measurement sees the reflectance r(λ) through the product of
//! the excitation passband E_i (lamp × filter) and the emission response R_o (filter × QE), with
//! tails and crosstalk into the neighbouring bands. Three things follow:
//!
//! - a diagonal pair (i, i) measures ∫E_i R_i r / ∫E_i R_i, a passband-weighted r, not the box
//!   average R_ii;
//! - an off-diagonal pair (i, o) measures its fluorescence R_io plus the reflection the two
//!   passbands' overlap lets through: c_io·∫E_i R_o r / ∫E_i R_o. The overlap sits between the
//!   two band centres, so where r bends (a pigment's absorption edge) neither diagonal alone says
//!   what leaks; subtracting c_io·R_ii (per-pair correction) leaves 6–23 % of the fluorescence
//!   next to the diagonal wrong, noise-free;
//! - a fluorescent pair measures the kernel φ(λ_o, λ_i) weighted by E_i on one axis and R_o on
//!   the other, not its box average over the band pair. The lamp is ten times weaker at 380 nm
//!   than at 550 nm, so E_i's centroid sits well inside the band's long half there, and a
//!   steep absorption edge turns that into an error of 20 % (380 → 540 nm, fluorescent yellow).
//!
//! Both are represented in smooth bases whose box averages are the unknowns:
//! - the reflectance r(λ) = Σ_j R_j·e_j(λ) ([`reflectance_basis`]);
//! - the kernel φ = S·[λ_o > λ_i] with S(λ_o, λ_i) = (1/w)·Σ X[o][i]·e_o(λ_o)·e′_i(λ_i), the tensor
//!   product of the emission basis and the same construction over the excitation centres
//!   ([`excitation_basis`]). S is smooth across the diagonal (a dye's absorption and emission
//!   spectra overlap); φ is cut there, and the cut runs through the diagonal band pairs, whose
//!   box holds S only above it.
//!
//! Every calibrated value is linear in the unknowns (F, 170 × 323: `forward_operator`), and so
//! is every rectified value (E: `estimate_operator`; an off-diagonal pair is its X, a diagonal
//! pair its R plus the fluorescence inside its own band pair). There are more unknowns than
//! pairs: S below the cut is seen only by the passbands' tails. Where all 170 pairs were
//! measured at an angle, each pixel's rectified values are E·u for the smoothest u (second and
//! mixed differences of X) that reproduces its measurements exactly, F·u = m̃: the
//! spectrophotometric bandpass correction of ASTM E2729 and Stearns & Stearns, in two
//! dimensions and solved together with the leak. That is one linear map, the same at every
//! pixel, so one sparse matrix serves all of them, and the variance is propagated through it.
//!
//! An earlier version deconvolved the reflection only, with the fluorescence as piecewise
//! constant band pairs: deconvolving that doubled the far error (2.1 % → 4.5 %, noise-free,
//! fluorescent yellow), because kernels change by several times from band to band and the tails
//! see the near edge of a neighbour, not its average. The smooth kernel takes it to 0.1 %.

use crate::acquisition::spectra::{self, Spectrum};
use faer::linalg::solvers::{DenseSolveCore, Solve};
use faer::Mat;
use rayon::prelude::*;

/// At a pixel where some inputs are invalid, an output is valid (and computed from these terms)
/// when no input of weight above this fraction of its row's largest is invalid; elsewhere the
/// full map applies. The smoothness prior couples every pair to every other with weights that
/// fall off geometrically, so this keeps two-thirds of the entries.
const SPARSE_TOLERANCE: f64 = 1e-6;

/// Pixels per block of the full map (170 × 1024 f64 inputs: 1.4 MB, cache-sized).
const PIXEL_BLOCK: usize = 1024;

/// The passband shapes: excitation E_i (lamp × filter, per excitation band) and emission
/// response R_o (filter × QE × λ, per emission band), on the 1 nm grid.
pub struct Passbands {
    pub excitation: Vec<Spectrum>,
    pub response: Vec<Spectrum>,
}

/// The rectifying map as sparse rows over the 170 pairs, and its forward counterpart (what an
/// unrectified value is of the rectified R).
pub struct Rectifier {
    rows: Vec<Vec<(usize, f64)>>,
    /// The map, dense, and its entries squared (for the variance).
    dense: Mat<f64>,
    squared: Mat<f64>,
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
    histopolating_basis(&spectra::emission_bands())
}

/// The same construction over the excitation band centres: the excitation axis of the
/// fluorescence basis.
pub fn excitation_basis() -> Vec<Spectrum> {
    histopolating_basis(&spectra::excitation_bands())
}

/// Functions e_j on the 1 nm grid whose 20 nm box averages over the bands around `centres` (equally
/// spaced by the band width) are δ_jk: the natural cubic spline histopolating unit data.
fn histopolating_basis(centres: &[f64]) -> Vec<Spectrum> {
    let n = centres.len();
    let point = point_spline_basis(centres);
    // Box averages of each point basis function over each band (midpoint rule, as `band_averages`).
    let box_average = Mat::<f64>::from_fn(n, n, |band, k| {
        (0..20).map(|q| point(k, centres[band] - 9.5 + q as f64)).sum::<f64>() / 20.0
    });
    let to_point = box_average.partial_piv_lu().inverse();
    (0..n).map(|j| Spectrum::from_fn(|nm| (0..n).map(|k| point(k, nm) * to_point[(k, j)]).sum())).collect()
}

/// The point-interpolating natural spline basis b_k (b_k(c_m) = δ_km) over equally spaced
/// `centres`, evaluated anywhere, continued beyond the end centres as the straight line the
/// natural spline ends in (its second derivative is zero there).
fn point_spline_basis(centres: &[f64]) -> impl Fn(usize, f64) -> f64 + '_ {
    let n = centres.len();
    let second_derivatives: Vec<Vec<f64>> = (0..n).map(|k| natural_spline_moments(n, k)).collect();
    move |k: usize, nm: f64| -> f64 {
        let t_all = (nm - centres[0]) / spectra::BAND_WIDTH;
        let y = |q: usize| if q == k { 1.0 } else { 0.0 };
        let h2 = spectra::BAND_WIDTH * spectra::BAND_WIDTH / 6.0;
        let moments = &second_derivatives[k];
        let last = (n - 1) as f64;
        if t_all < 0.0 {
            let slope = y(1) - y(0) - h2 * moments[1];
            y(0) + t_all * slope
        } else if t_all > last {
            let slope = y(n - 1) - y(n - 2) + h2 * moments[n - 2];
            y(n - 1) + (t_all - last) * slope
        } else {
            let m = (t_all.floor() as usize).min(n - 2);
            let t = t_all - m as f64;
            (1.0 - t) * y(m)
                + t * y(m + 1)
                + h2 * (((1.0 - t).powi(3) - (1.0 - t)) * moments[m] + (t.powi(3) - t) * moments[m + 1])
        }
    }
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

/// Number of reflectance unknowns (one box reflectance per emission band); the fluorescence
/// coefficients follow them (`fluorescence_unknown`).
fn reflectance_unknowns() -> usize {
    spectra::emission_bands().len()
}

/// The unknown holding the fluorescence coefficient X[o][i] (emission band o, excitation band i)
/// of the smooth kernel S(λ_o, λ_i) = (1/w)·Σ X[o][i]·e_o(λ_o)·e′_i(λ_i), whose box averages over
/// the band pairs are the X (the tensor product of two histopolating bases). The fluorescence
/// kernel is S where λ_o > λ_i and zero below: the cut runs through the diagonal band pairs, and
/// the X below it are S's smooth continuation, which only the passbands' tails see.
fn fluorescence_unknown(o: usize, i: usize) -> usize {
    reflectance_unknowns() + o * spectra::excitation_bands().len() + i
}

fn unknowns() -> usize {
    reflectance_unknowns() + spectra::emission_bands().len() * spectra::excitation_bands().len()
}

/// The model of what the 170 calibrated values measure, in the unknowns (reflectances, then
/// fluorescence coefficients): rows are pairs in `all_pairs` order.
///
/// - reflection: a pair sees Σ_j R_j·∫E_i R_o e_j / ∫E_i R_o (times c_s, the leak the Spectralon
///   measures, off the diagonal);
/// - fluorescence: off the diagonal, calibration divides by ∫E_i·∫R_o/w, so a pair sees
///   Σ X[j][k]·∫∫_{λ_o>λ_i} R_o e_j E_i e′_k / (∫E_i·∫R_o); on the diagonal, calibrated per unit
///   reflection, (1/w)·∫∫_{λ_o>λ_i} R_o e_j E_i e′_k / ∫E_i R_o.
pub fn forward_operator(passbands: &Passbands, leak: &[f64]) -> Mat<f64> {
    let pairs = pair_indices();
    let (excitation, emission) = (spectra::excitation_bands(), spectra::emission_bands());
    let (emission_basis, excitation_basis) = (reflectance_basis(), excitation_basis());
    // Rows are independent (each a few thousand integrals on the 1 nm grid): computed in
    // parallel, each in its own fixed order.
    let rows: Vec<Vec<f64>> = pairs
        .par_iter()
        .enumerate()
        .map(|(row, &(i, o))| {
            let mut f = vec![0.0; unknowns()];
            let (source, response) = (&passbands.excitation[i], &passbands.response[o]);
            let diagonal = excitation[i] == emission[o];
            let overlap = source.times(response);
            let scale = if diagonal { 1.0 } else { leak[row] };
            for (j, share) in basis_fractions(&overlap, &emission_basis).into_iter().enumerate() {
                f[j] += scale * share;
            }
            let normalisation = if diagonal {
                spectra::BAND_WIDTH * overlap.integral()
            } else {
                source.integral() * response.integral()
            };
            if normalisation > 0.0 {
                for (unknown, total) in below_cut_integrals(source, response, &emission_basis, &excitation_basis) {
                    f[unknown] += total / normalisation;
                }
            }
            f
        })
        .collect();
    Mat::<f64>::from_fn(pairs.len(), unknowns(), |r, c| rows[r][c])
}

/// ∫∫_{λ_o > λ_i} R_o(λ_o)·e_j(λ_o)·E_i(λ_i)·e′_k(λ_i) for every fluorescence unknown (j, k), on the
/// 1 nm grid with the cut as the simulator draws it (λ_i strictly below λ_o).
fn below_cut_integrals(
    source: &Spectrum,
    response: &Spectrum,
    emission_basis: &[Spectrum],
    excitation_basis: &[Spectrum],
) -> Vec<(usize, f64)> {
    let mut terms = Vec::with_capacity(emission_basis.len() * excitation_basis.len());
    for (k, e_k) in excitation_basis.iter().enumerate() {
        // C(λ_o) = Σ_{λ_i < λ_o} E_i(λ_i)·e′_k(λ_i): the excitation side below the cut.
        let mut below = 0.0;
        let cumulative: Vec<f64> = source
            .0
            .iter()
            .zip(&e_k.0)
            .map(|(e, b)| {
                let before = below;
                below += e * b;
                before
            })
            .collect();
        for (j, e_j) in emission_basis.iter().enumerate() {
            let total: f64 = (0..response.0.len()).map(|l| response.0[l] * e_j.0[l] * cumulative[l]).sum();
            terms.push((fluorescence_unknown(j, k), total));
        }
    }
    terms
}

/// What the rectified values are of the unknowns (rows: pairs): an off-diagonal pair is its own
/// fluorescence coefficient; a diagonal pair is its box reflectance plus the box average of the
/// fluorescence below the cut inside its own band pair (as `materials::band_matrix` defines it:
/// 20 × 20 midpoint nodes, λ_o > λ_i).
fn estimate_operator() -> Mat<f64> {
    let pairs = pair_indices();
    let (excitation, emission) = (spectra::excitation_bands(), spectra::emission_bands());
    let (emission_basis, excitation_basis) = (reflectance_basis(), excitation_basis());
    // A basis function at the midpoint nodes c − 9.5 + q of a band (the grid is at whole nm).
    let nodes = |basis: &Spectrum, centre: f64| -> Vec<f64> {
        (0..20)
            .map(|q| {
                let below = ((centre - 10.0 + q as f64 - spectra::GRID_START) / spectra::GRID_STEP) as usize;
                0.5 * (basis.0[below] + basis.0[below + 1])
            })
            .collect()
    };
    let mut e = Mat::<f64>::zeros(pairs.len(), unknowns());
    for (row, &(i, o)) in pairs.iter().enumerate() {
        if excitation[i] != emission[o] {
            e[(row, fluorescence_unknown(o, i))] = 1.0;
            continue;
        }
        e[(row, o)] = 1.0;
        let centre = emission[o];
        let emission_nodes: Vec<Vec<f64>> = emission_basis.iter().map(|b| nodes(b, centre)).collect();
        let excitation_nodes: Vec<Vec<f64>> = excitation_basis.iter().map(|b| nodes(b, centre)).collect();
        for (j, ej) in emission_nodes.iter().enumerate() {
            for (k, ek) in excitation_nodes.iter().enumerate() {
                let below_cut: f64 = (0..20).map(|qo| ej[qo] * ek[..qo].iter().sum::<f64>()).sum();
                e[(row, fluorescence_unknown(j, k))] += below_cut / 400.0;
            }
        }
    }
    e
}

/// The roughness of the fluorescence coefficients: second differences along each axis and the
/// mixed difference, as the Gram matrix DᵀD over all unknowns (the reflectances are left free).
fn smoothness_penalty() -> Mat<f64> {
    let (n_o, n_i) = (spectra::emission_bands().len(), spectra::excitation_bands().len());
    let mut stencils: Vec<Vec<(usize, f64)>> = vec![];
    for o in 0..n_o {
        for i in 0..n_i {
            let x = |a: usize, b: usize| fluorescence_unknown(a, b);
            if o + 2 < n_o {
                stencils.push(vec![(x(o, i), 1.0), (x(o + 1, i), -2.0), (x(o + 2, i), 1.0)]);
            }
            if i + 2 < n_i {
                stencils.push(vec![(x(o, i), 1.0), (x(o, i + 1), -2.0), (x(o, i + 2), 1.0)]);
            }
            if o + 1 < n_o && i + 1 < n_i {
                stencils.push(vec![(x(o, i), 1.0), (x(o + 1, i), -1.0), (x(o, i + 1), -1.0), (x(o + 1, i + 1), 1.0)]);
            }
        }
    }
    let mut m = Mat::<f64>::zeros(unknowns(), unknowns());
    for stencil in &stencils {
        for &(a, wa) in stencil {
            for &(b, wb) in stencil {
                m[(a, b)] += wa * wb;
            }
        }
    }
    m
}

/// The smoothest u (least uᵀMu) with A·u = rhs, as the linear map rhs ↦ u (unknowns × rows of
/// A): the upper right block of the inverse of the KKT matrix [[M, Aᵀ], [A, 0]], solved for.
fn smoothest_solution(m: &Mat<f64>, a: &Mat<f64>) -> Result<Mat<f64>, String> {
    let (n, r) = (m.nrows(), a.nrows());
    // A whisper of ridge keeps the KKT matrix regular where M is flat (the reflectances).
    let ridge = 1e-10 * (0..n).map(|d| m[(d, d)]).fold(1.0, f64::max);
    let kkt = Mat::<f64>::from_fn(n + r, n + r, |row, col| match (row < n, col < n) {
        (true, true) => m[(row, col)] + if row == col { ridge } else { 0.0 },
        (true, false) => a[(col - n, row)],
        (false, true) => a[(row - n, col)],
        (false, false) => 0.0,
    });
    let rhs = Mat::<f64>::from_fn(n + r, r, |row, c| if row == n + c { 1.0 } else { 0.0 });
    let solved = kkt.partial_piv_lu().solve(&rhs);
    let map = Mat::<f64>::from_fn(n, r, |u, c| solved[(u, c)]);
    if (0..n).any(|u| (0..r).any(|c| !map[(u, c)].is_finite())) {
        return Err("the bandpass model is singular".into());
    }
    Ok(map)
}

impl Rectifier {
    /// The rectifier of these passbands and leaks. At an angle where every pair was measured,
    /// the rectified values are E·u for the smoothest u that reproduces the measurements
    /// exactly (F·u = m̃): the data fix what the passbands see, the smoothness only what they do
    /// not (S below the cut). For angles with fewer pairs, `forward_row` gives what a calibrated
    /// value is of the rectified ones: F·u for the smoothest u with E·u = R.
    pub fn new(passbands: &Passbands, leak: &[f64]) -> Result<Rectifier, String> {
        let forward = forward_operator(passbands, leak);
        let estimate = estimate_operator();
        let smoothness = smoothness_penalty();
        let rectify = &estimate * smoothest_solution(&smoothness, &forward)?;
        let response = &forward * smoothest_solution(&smoothness, &estimate)?;
        let n = rectify.nrows();
        let mut rows = Vec::with_capacity(n);
        let mut noise_gain = 0.0f64;
        for r in 0..n {
            let largest = (0..n).map(|c| rectify[(r, c)].abs()).fold(0.0, f64::max);
            if !largest.is_finite() || largest == 0.0 {
                return Err(format!(
                    "the bandpass forward operator is singular at pair {}",
                    spectra::all_pairs()[r].label()
                ));
            }
            let row: Vec<(usize, f64)> =
                (0..n).map(|c| (c, rectify[(r, c)])).filter(|(_, w)| w.abs() >= SPARSE_TOLERANCE * largest).collect();
            noise_gain = noise_gain.max(row.iter().map(|(_, w)| w * w).sum::<f64>().sqrt());
            rows.push(row);
        }
        let squared = Mat::<f64>::from_fn(n, n, |r, c| rectify[(r, c)].powi(2));
        Ok(Rectifier { rows, dense: rectify, squared, forward: response, noise_gain })
    }

    /// Row `pair` of F as terms (unknown, weight): what that pair's unrectified value is of R.
    pub fn forward_row(&self, pair: usize) -> Vec<(usize, f64)> {
        (0..self.forward.ncols()).map(|c| (c, self.forward[(pair, c)])).filter(|(_, w)| w.abs() > 1e-9).collect()
    }

    /// Rectified value, variance and validity of each pair (outer index) at each pixel, from the
    /// unrectified ones. Where every input is valid, the full map applies (per block of pixels,
    /// each block summed in a fixed order, so the sums do not depend on the thread count); elsewhere a pixel's output is valid when every input of weight (`SPARSE_TOLERANCE`)
    /// is.
    pub fn apply(&self, value: &[&[f32]], variance: &[&[f32]], valid: &[&[u8]]) -> Vec<(Vec<f32>, Vec<f32>, Vec<u8>)> {
        let (n, pixels) = (self.rows.len(), value.first().map_or(0, |v| v.len()));
        let mut out: Vec<(Vec<f32>, Vec<f32>, Vec<u8>)> =
            (0..n).map(|_| (vec![0.0f32; pixels], vec![f32::INFINITY; pixels], vec![0u8; pixels])).collect();
        let blocks = pixels.div_ceil(PIXEL_BLOCK);
        let mut per_block: Vec<Vec<OutputSlices>> = (0..blocks).map(|_| Vec::with_capacity(n)).collect();
        for (v, var, ok) in out.iter_mut() {
            let slices = v.chunks_mut(PIXEL_BLOCK).zip(var.chunks_mut(PIXEL_BLOCK)).zip(ok.chunks_mut(PIXEL_BLOCK));
            for (b, ((v, var), ok)) in slices.enumerate() {
                per_block[b].push((v, var, ok));
            }
        }
        per_block.into_par_iter().enumerate().for_each(|(b, mut slices)| {
            let start = b * PIXEL_BLOCK;
            let len = slices.first().map_or(0, |s| s.0.len());
            let (complete, partial): (Vec<usize>, Vec<usize>) =
                (0..len).partition(|&q| (0..n).all(|s| valid[s][start + q] != 0));
            self.apply_complete(value, variance, start, &complete, &mut slices);
            for q in partial {
                self.apply_partial(value, variance, valid, start + q, q, &mut slices);
            }
        });
        out
    }

    /// The full map at the pixels of a block whose inputs are all valid (`local` indices).
    fn apply_complete(
        &self,
        value: &[&[f32]],
        variance: &[&[f32]],
        start: usize,
        local: &[usize],
        slices: &mut [OutputSlices],
    ) {
        if local.is_empty() {
            return;
        }
        let n = self.rows.len();
        // Pair-major f64 copies of the block's inputs, then one row of the map at a time as a sum
        // of scaled input rows: contiguous, vectorisable, in a fixed order. (With faer's matrix
        // product here, a debug build's calibration failed the heap limit `tests/memory.rs`
        // holds it to, on one 64 MiB allocation; this loop is as fast on the main job: the stage
        // takes 0.7–0.9 s.)
        let gather = |arrays: &[&[f32]]| -> Vec<f64> {
            (0..n).flat_map(|s| local.iter().map(move |&q| arrays[s][start + q] as f64)).collect()
        };
        let (values, variances) = (gather(value), gather(variance));
        let width = local.len();
        let mut sum = vec![0.0f64; width];
        let mut spread = vec![0.0f64; width];
        for (r, (v, var, ok)) in slices.iter_mut().enumerate() {
            sum.fill(0.0);
            spread.fill(0.0);
            for s in 0..n {
                let (w, w2) = (self.dense[(r, s)], self.squared[(r, s)]);
                let (input, input_variance) = (&values[s * width..][..width], &variances[s * width..][..width]);
                for q in 0..width {
                    sum[q] += w * input[q];
                    spread[q] += w2 * input_variance[q];
                }
            }
            for (q, &p) in local.iter().enumerate() {
                (v[p], var[p], ok[p]) = (sum[q] as f32, spread[q] as f32, 1);
            }
        }
    }

    /// The sparse rows at one pixel with some input invalid (`pixel` global, `q` in the block).
    fn apply_partial(
        &self,
        value: &[&[f32]],
        variance: &[&[f32]],
        valid: &[&[u8]],
        pixel: usize,
        q: usize,
        slices: &mut [OutputSlices],
    ) {
        for (row, (v, var, ok)) in self.rows.iter().zip(slices.iter_mut()) {
            if row.iter().any(|&(s, _)| valid[s][pixel] == 0) {
                continue;
            }
            let (mut m, mut spread) = (0.0f64, 0.0f64);
            for &(s, w) in row {
                m += w * value[s][pixel] as f64;
                spread += w * w * variance[s][pixel] as f64;
            }
            (v[q], var[q], ok[q]) = (m as f32, spread as f32, 1);
        }
    }
}

/// One block's output slices of one pair: value, variance, validity.
type OutputSlices<'a> = (&'a mut [f32], &'a mut [f32], &'a mut [u8]);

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

    /// The map keeps the noise near what went in: measured 1.21 for equal, independent input
    /// variances at these leaks (1.22 on the main job; 1.06 there with the reflection alone
    /// deconvolved).
    #[test]
    fn the_rectifying_map_gains_little_noise() {
        let leak = vec![0.1; 170];
        let rectifier = Rectifier::new(&nominal(), &leak).unwrap();
        assert!(rectifier.noise_gain > 1.0 && rectifier.noise_gain < 1.45, "gain {}", rectifier.noise_gain);
    }

    /// A pixel with every input valid takes the dense product; a pixel with one input missing
    /// takes the sparse rows, loses the outputs that lean on that input and keeps the rest, with
    /// the same values to the sparse rows' truncation (10⁻⁶ of a row's largest weight).
    #[test]
    fn a_missing_input_invalidates_only_what_leans_on_it() {
        let rectifier = Rectifier::new(&nominal(), &vec![0.01; 170]).unwrap();
        let pairs = spectra::all_pairs();
        let level = |s: usize| if pairs[s].is_diagonal() { 0.3 } else { 0.01 + 1e-4 * s as f64 };
        let values: Vec<Vec<f32>> = (0..170).map(|s| vec![level(s) as f32; 2]).collect();
        let variances: Vec<Vec<f32>> = (0..170).map(|s| vec![(1e-3 * level(s)).powi(2) as f32; 2]).collect();
        let missing = pairs.iter().position(|p| p.excitation.wavelength() == 380.0 && p.emission == 720.0).unwrap();
        let valid: Vec<Vec<u8>> = (0..170).map(|s| vec![1, u8::from(s != missing)]).collect();
        fn view<T>(a: &[Vec<T>]) -> Vec<&[T]> {
            a.iter().map(|v| v.as_slice()).collect()
        }
        let out = rectifier.apply(&view(&values), &view(&variances), &view(&valid));
        assert_eq!(out[missing].2, [1, 0], "its own output goes");
        let kept = out.iter().filter(|o| o.2[1] == 1).count();
        // Measured: 147 of 170 kept.
        assert!(kept > 130, "most outputs do not lean on a far fluorescent pair: {kept} kept");
        for (s, (value, variance, ok)) in out.iter().enumerate() {
            assert!(ok[0] == 1 && value[0].is_finite() && variance[0] > 0.0, "pair {s}");
            if ok[1] == 1 {
                let scale = 1e-5 * values.iter().map(|v| v[0].abs()).fold(0.0f32, f32::max);
                assert!((value[1] - value[0]).abs() < scale, "pair {s}: {} vs {}", value[1], value[0]);
            }
        }
    }
}
