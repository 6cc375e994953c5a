//! The principal axes of a tall matrix that is never held whole: its rows arrive block by block
//! (from memory-mapped samples) and only column × column matrices are kept.
//!
//! Two routes, both streamed and both deterministic on any thread count (blocks have a fixed
//! size and their partial results are combined in block order, whatever thread computed them):
//!
//! - **Gram**: G = AᵀA accumulated in f64 (lower triangle only), then the symmetric
//!   eigendecomposition of G; σ_k = √λ_k. Fast (one rank-b update per block), but squaring the
//!   matrix squares its condition number: λ_k carries an absolute error of about
//!   `columns · ε · λ_max`, so σ_k is accurate to about `columns · ε · (σ_max/σ_k)² / 2`.
//! - **Streamed QR** (TSQR): R is folded block by block, R ← qr([R; R_block]).R, and the SVD of
//!   the final R (columns × columns) gives the same singular values and right vectors as an SVD
//!   of A, with an SVD's backward stability (absolute error ~ ε·σ_max).
//!
//! [`principal_axes`] takes the Gram route and falls back to the streamed QR when the Gram
//! route's error bound says a singular value above the noise floor `√ε·σ_max` would be off by
//! more than [`RELATIVE_TOLERANCE`].

use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::{Accum, Mat, MatMut, Par, Side};
use rayon::prelude::*;

/// Rows per block: large enough that each rank-b update runs near the machine's peak, small
/// enough that a block (b × 170 f64 = 2.8 MB) stays in cache-friendly territory.
pub const BLOCK_ROWS: usize = 2048;

/// Blocks computed concurrently before they are combined, in order. Fixed (not the thread
/// count), so that the result is the same on any machine.
const WAVE: usize = 8;

/// The relative accuracy promised for every singular value above `√ε·σ_max`.
pub const RELATIVE_TOLERANCE: f64 = 1e-10;

/// A tall matrix read block by block.
pub trait RowBlocks: Sync {
    fn rows(&self) -> usize;
    fn columns(&self) -> usize;
    /// Writes rows `start .. start + block.nrows()` into `block` (column-major).
    fn fill(&self, start: usize, block: MatMut<'_, f64>);
}

/// Which route produced the axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Route {
    Gram,
    StreamedQr,
}

impl Route {
    pub fn name(self) -> &'static str {
        match self {
            Route::Gram => "gram",
            Route::StreamedQr => "streamed_qr",
        }
    }
}

/// Singular values (descending) and right singular vectors (one per column of `axes`), each
/// vector signed so that its largest-magnitude entry is positive.
pub struct PrincipalAxes {
    pub singular_values: Vec<f64>,
    pub axes: Mat<f64>,
    pub route: Route,
}

#[derive(Debug, thiserror::Error)]
pub enum AxesError {
    #[error("the matrix has no rows")]
    Empty,
    #[error("the matrix holds a non-finite value (row block starting at {0})")]
    NonFinite(usize),
    #[error("{rows} rows cannot give {columns} axes by QR")]
    TooFewRows { rows: usize, columns: usize },
    #[error("the {0} decomposition did not converge")]
    NoConvergence(&'static str),
}

/// The Gram route, or the streamed QR where the Gram route would not meet [`RELATIVE_TOLERANCE`].
pub fn principal_axes(matrix: &impl RowBlocks) -> Result<PrincipalAxes, AxesError> {
    let gram = gram_axes(matrix)?;
    // With fewer rows than columns R has fewer rows than there are axes; the Gram matrix's
    // eigenvectors complete the basis (its null space), and the nonzero σ are few and exact
    // enough there.
    if matrix.rows() < matrix.columns() || gram_is_accurate(&gram.singular_values, matrix.columns()) {
        Ok(gram)
    } else {
        streamed_qr_axes(matrix)
    }
}

/// Whether every singular value above the noise floor √ε·σ_max is within the tolerance by the
/// Gram route's error bound, `columns · ε · (σ_max/σ_k)² / 2`.
pub fn gram_is_accurate(singular: &[f64], columns: usize) -> bool {
    let largest = singular.first().copied().unwrap_or(0.0);
    if largest <= 0.0 {
        return true;
    }
    let floor = f64::EPSILON.sqrt() * largest;
    singular.iter().filter(|&&s| s >= floor).all(|&s| {
        let bound = columns as f64 * f64::EPSILON * (largest / s).powi(2) / 2.0;
        bound <= RELATIVE_TOLERANCE
    })
}

/// AᵀA in f64, eigendecomposed.
pub fn gram_axes(matrix: &impl RowBlocks) -> Result<PrincipalAxes, AxesError> {
    crate::linalg::deterministic();
    let n = matrix.columns();
    let mut gram = Mat::<f64>::zeros(n, n);
    for_each_wave(
        matrix,
        |start, block| {
            let mut partial = Mat::<f64>::zeros(n, n);
            triangular::matmul(
                partial.as_mut(),
                BlockStructure::TriangularLower,
                Accum::Replace,
                block.transpose(),
                BlockStructure::Rectangular,
                block.as_ref(),
                BlockStructure::Rectangular,
                1.0,
                Par::Seq,
            );
            check_finite(start, partial)
        },
        |partial| {
            for j in 0..n {
                for i in j..n {
                    gram[(i, j)] += partial[(i, j)];
                }
            }
        },
    )?;
    let eigen = gram.self_adjoint_eigen(Side::Lower).map_err(|_| AxesError::NoConvergence("Gram eigen"))?;
    // Ascending eigenvalues; the axes are wanted largest first.
    let order: Vec<usize> = (0..n).rev().collect();
    let singular_values = order.iter().map(|&k| eigen.S()[k].max(0.0).sqrt()).collect();
    let axes = Mat::from_fn(n, n, |i, j| eigen.U()[(i, order[j])]);
    Ok(PrincipalAxes { singular_values, axes: signed(axes), route: Route::Gram })
}

/// R of A's QR folded block by block, then the SVD of R.
pub fn streamed_qr_axes(matrix: &impl RowBlocks) -> Result<PrincipalAxes, AxesError> {
    crate::linalg::deterministic();
    let n = matrix.columns();
    let mut r = Mat::<f64>::zeros(0, n);
    for_each_wave(
        matrix,
        |start, block| {
            let r_block = block.qr().thin_R().to_owned();
            check_finite(start, r_block)
        },
        |r_block| {
            let stacked = Mat::from_fn(r.nrows() + r_block.nrows(), n, |i, j| {
                if i < r.nrows() {
                    r[(i, j)]
                } else {
                    r_block[(i - r.nrows(), j)]
                }
            });
            r = stacked.qr().thin_R().to_owned();
        },
    )?;
    let svd = r.thin_svd().map_err(|_| AxesError::NoConvergence("SVD of R"))?;
    if r.nrows() < n {
        // Fewer rows than columns: R cannot give a full set of axes (`principal_axes` takes
        // the Gram route for such matrices).
        return Err(AxesError::TooFewRows { rows: r.nrows(), columns: n });
    }
    let singular_values: Vec<f64> = (0..n).map(|k| svd.S()[k]).collect();
    let axes = svd.V().to_owned();
    Ok(PrincipalAxes { singular_values, axes: signed(axes), route: Route::StreamedQr })
}

/// Fills blocks of `BLOCK_ROWS` rows, `WAVE` of them at a time in parallel, maps each to a
/// partial result, and hands the partials to `combine` in block order.
fn for_each_wave<T: Send>(
    matrix: &impl RowBlocks,
    map: impl Fn(usize, &Mat<f64>) -> Result<T, AxesError> + Sync,
    mut combine: impl FnMut(T),
) -> Result<(), AxesError> {
    let (rows, n) = (matrix.rows(), matrix.columns());
    if rows == 0 {
        return Err(AxesError::Empty);
    }
    let starts: Vec<usize> = (0..rows).step_by(BLOCK_ROWS).collect();
    for wave in starts.chunks(WAVE) {
        let partials: Vec<Result<T, AxesError>> = wave
            .par_iter()
            .map(|&start| {
                let height = BLOCK_ROWS.min(rows - start);
                let mut block = Mat::<f64>::zeros(height, n);
                matrix.fill(start, block.as_mut());
                map(start, &block)
            })
            .collect();
        for partial in partials {
            combine(partial?);
        }
    }
    Ok(())
}

fn check_finite(start: usize, m: Mat<f64>) -> Result<Mat<f64>, AxesError> {
    let finite = (0..m.ncols()).all(|j| (0..m.nrows()).all(|i| m[(i, j)].is_finite()));
    if finite {
        Ok(m)
    } else {
        Err(AxesError::NonFinite(start))
    }
}

/// Each column signed so that its largest-magnitude entry (the first, on ties) is positive:
/// both routes, and any thread count, give the same vectors.
fn signed(mut axes: Mat<f64>) -> Mat<f64> {
    for j in 0..axes.ncols() {
        let mut largest = 0;
        for i in 0..axes.nrows() {
            if axes[(i, j)].abs() > axes[(largest, j)].abs() {
                largest = i;
            }
        }
        if axes[(largest, j)] < 0.0 {
            for i in 0..axes.nrows() {
                axes[(i, j)] = -axes[(i, j)];
            }
        }
    }
    axes
}

/// A matrix held in memory, for tests and benchmarks.
pub struct InMemory<'a>(pub &'a Mat<f64>);

impl RowBlocks for InMemory<'_> {
    fn rows(&self) -> usize {
        self.0.nrows()
    }
    fn columns(&self) -> usize {
        self.0.ncols()
    }
    fn fill(&self, start: usize, mut block: MatMut<'_, f64>) {
        block.copy_from(self.0.subrows(start, block.nrows()));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// An orthonormal basis from the QR of a random matrix (independent of the code under test).
    fn orthonormal(rows: usize, columns: usize, rng: &mut ChaCha8Rng) -> Mat<f64> {
        let random = Mat::from_fn(rows, columns, |_, _| rng.random::<f64>() - 0.5);
        random.qr().compute_thin_Q()
    }

    /// A = U diag(σ) Vᵀ with the σ given: the truth is known without decomposing anything.
    fn with_singular_values(rows: usize, sigma: &[f64], seed: u64) -> (Mat<f64>, Mat<f64>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = sigma.len();
        let u = orthonormal(rows, n, &mut rng);
        let v = orthonormal(n, n, &mut rng);
        let scaled = Mat::from_fn(rows, n, |i, j| u[(i, j)] * sigma[j]);
        (&scaled * v.transpose(), v)
    }

    fn relative_errors(found: &[f64], truth: &[f64]) -> Vec<f64> {
        found.iter().zip(truth).map(|(f, t)| (f - t).abs() / t).collect()
    }

    /// The angle between found and true axis k, as 1 − |cos|.
    fn axis_misalignment(found: &Mat<f64>, truth: &Mat<f64>, k: usize) -> f64 {
        let dot: f64 = (0..found.nrows()).map(|i| found[(i, k)] * truth[(i, k)]).sum();
        1.0 - dot.abs()
    }

    #[test]
    fn the_gram_route_recovers_a_moderate_spectrum() {
        // σ from 1 to 1e-3: the Gram bound (170·ε·1e6/2 ≈ 2e-8) is above the tolerance, so
        // test the route directly on a narrower spectrum, 1 to 1e-2 (bound 2e-10 at 40 columns).
        let sigma: Vec<f64> = (0..40).map(|k| 10f64.powf(-2.0 * k as f64 / 39.0)).collect();
        let (a, v) = with_singular_values(5000, &sigma, 1);
        let gram = gram_axes(&InMemory(&a)).unwrap();
        assert!(gram_is_accurate(&gram.singular_values, 40));
        let worst = relative_errors(&gram.singular_values, &sigma).into_iter().fold(0.0, f64::max);
        // Measured 4e-14; the promise is 1e-10.
        assert!(worst < 1e-12, "worst relative σ error {worst:e}");
        for k in 0..40 {
            assert!(axis_misalignment(&gram.axes, &v, k) < 1e-12, "axis {k}");
        }
        let chosen = principal_axes(&InMemory(&a)).unwrap();
        assert_eq!(chosen.route, Route::Gram);
    }

    #[test]
    fn a_wide_spectrum_falls_back_to_the_streamed_qr_and_keeps_svd_accuracy() {
        // σ from 1 down to 1e-7 (above √ε ≈ 1.5e-8): the Gram route loses ~8 digits at the tail.
        let sigma: Vec<f64> = (0..30).map(|k| 10f64.powf(-7.0 * k as f64 / 29.0)).collect();
        let (a, _) = with_singular_values(9000, &sigma, 2);
        let gram = gram_axes(&InMemory(&a)).unwrap();
        assert!(!gram_is_accurate(&gram.singular_values, 30));
        let gram_tail = (gram.singular_values[29] - sigma[29]).abs() / sigma[29];
        assert!(gram_tail > 1e-6, "the Gram route should be visibly off at the tail: {gram_tail:e}");
        let axes = principal_axes(&InMemory(&a)).unwrap();
        assert_eq!(axes.route, Route::StreamedQr);
        for (k, error) in relative_errors(&axes.singular_values, &sigma).into_iter().enumerate() {
            // Measured: 1.6e-15 at σ = 1, 1.4e-11 at 1e-7 (Gram: 9e-5 there), about 1e-18/σ_k;
            // allowed 7× that.
            let allowed = 1e-17 / sigma[k] + 1e-14;
            assert!(error < allowed, "σ_{k}: {error:e} (allowed {allowed:e})");
        }
        // The same as faer's SVD of the whole matrix (an independent route) to 1e-10 above 1e-5·σ_max.
        let svd = a.thin_svd().unwrap();
        for (k, &truth) in sigma.iter().enumerate() {
            if truth >= 1e-5 {
                let d = (axes.singular_values[k] - svd.S()[k]).abs() / svd.S()[k];
                assert!(d < RELATIVE_TOLERANCE, "σ_{k} against faer's SVD: {d:e}");
            }
        }
    }

    #[test]
    fn fewer_rows_than_columns_take_the_gram_route_with_a_complete_basis() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let a = Mat::from_fn(5, 12, |_, _| rng.random::<f64>());
        let axes = principal_axes(&InMemory(&a)).unwrap();
        assert_eq!(axes.route, Route::Gram);
        let svd = a.thin_svd().unwrap();
        for k in 0..5 {
            assert!((axes.singular_values[k] - svd.S()[k]).abs() < 1e-12 * svd.S()[0]);
        }
        for k in 5..12 {
            assert!(axes.singular_values[k] < 1e-7 * svd.S()[0], "null σ_{k} = {:e}", axes.singular_values[k]);
        }
        let gram = axes.axes.transpose() * &axes.axes;
        for i in 0..12 {
            for j in 0..12 {
                let expected = if i == j { 1.0 } else { 0.0 };
                assert!((gram[(i, j)] - expected).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn non_finite_and_empty_matrices_are_errors() {
        let mut a = Mat::<f64>::from_fn(3000, 4, |i, j| (i * 7 + j) as f64);
        a[(2500, 1)] = f64::NAN;
        assert!(matches!(gram_axes(&InMemory(&a)), Err(AxesError::NonFinite(2048))));
        assert!(matches!(streamed_qr_axes(&InMemory(&a)), Err(AxesError::NonFinite(2048))));
        a[(2500, 1)] = f64::INFINITY;
        assert!(principal_axes(&InMemory(&a)).is_err());
        let empty = Mat::<f64>::zeros(0, 4);
        assert!(matches!(principal_axes(&InMemory(&empty)), Err(AxesError::Empty)));
    }

    #[test]
    fn results_do_not_depend_on_the_thread_count() {
        let sigma: Vec<f64> = (0..20).map(|k| 0.8f64.powi(k)).collect();
        let (a, _) = with_singular_values(40_000, &sigma, 4);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                let g = gram_axes(&InMemory(&a)).unwrap();
                let q = streamed_qr_axes(&InMemory(&a)).unwrap();
                (g.singular_values, g.axes, q.singular_values, q.axes)
            })
        };
        let (one, two) = (run(1), run(2));
        assert_eq!(one.0, two.0);
        assert_eq!(one.1, two.1);
        assert_eq!(one.2, two.2);
        assert_eq!(one.3, two.3);
    }
}
