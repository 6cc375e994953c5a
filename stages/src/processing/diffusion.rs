//! Hole filling by diffusion: the discrete Laplace equation on an n³ grid, measured cells held
//! fixed (Dirichlet), zero flux through the grid's faces, solved for the unmeasured cells with
//! preconditioned conjugate gradients (the restricted graph Laplacian is symmetric positive
//! definite wherever unknown cells connect to a measured one): by default an aggregation
//! multigrid cycle (`multigrid`), whose iterations hardly grow with the grid; `jacobi` is the
//! diagonal scaling, whose iterations grow with the grid's side.

use super::multigrid::{Hierarchy, Work};
use serde::{Deserialize, Serialize};

/// How the conjugate gradients are preconditioned.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preconditioner {
    /// Divide by the diagonal (the degree).
    Jacobi,
    /// One V-cycle of aggregation multigrid (`multigrid`).
    #[default]
    Multigrid,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveReport {
    pub iterations: usize,
    /// ‖b − A x‖ / ‖b‖ at the end (0 when there was nothing to solve).
    pub relative_residual: f64,
}

impl SolveReport {
    /// No unknown cell, or no known one to diffuse from.
    pub const NOTHING_TO_SOLVE: SolveReport = SolveReport { iterations: 0, relative_residual: 0.0 };
}

/// Fills `values` (n³, row-major) where `known` is false. Unknown cells with no path to a
/// known one keep the mean of the known values (the Laplace equation does not determine them).
pub fn fill(values: &mut [f64], known: &[bool], n: usize, solver: Solver) -> SolveReport {
    fill_shared(&mut [values], known, n, solver)[0]
}

/// When a solve stops, and how it is preconditioned.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Solver {
    /// ‖b − A x‖ / ‖b‖ at which a grid's solve stops.
    pub tolerance: f64,
    pub max_iterations: usize,
    pub preconditioner: Preconditioner,
}

/// How many grids one solve carries side by side (two AVX2 registers of f64).
pub const LANES: usize = 8;

/// Fills several grids that share one mask `known`, as `fill` would one by one (the same
/// operations in the same order for each grid, so the same bits), with the system built once
/// and the grids carried as SIMD lanes through one conjugate-gradient loop: the neighbour
/// lists are read once for all of them. A grid stops where its own solve would have.
pub fn fill_shared(grids: &mut [&mut [f64]], known: &[bool], n: usize, solver: Solver) -> Vec<SolveReport> {
    let fill = Fill::new(known, n, solver);
    grids.chunks_mut(LANES).flat_map(|block| fill.solve_block(block)).collect()
}

/// One mask's system (and multigrid hierarchy), built once for every block of grids that
/// shares the mask; blocks may be solved on several threads at once.
pub struct Fill {
    system: System,
    hierarchy: Option<Hierarchy>,
    solver: Solver,
}

impl Fill {
    pub fn new(known: &[bool], n: usize, solver: Solver) -> Fill {
        let system = System::new(known, n);
        let solvable = !system.unknown.is_empty() && !system.known_cells.is_empty();
        let hierarchy = (solver.preconditioner == Preconditioner::Multigrid && solvable)
            .then(|| Hierarchy::new(&system.unknown, &system.degree, &system.neighbours, n));
        Fill { system, hierarchy, solver }
    }

    /// Fills up to [`LANES`] grids of this mask side by side.
    pub fn solve_block(&self, block: &mut [&mut [f64]]) -> Vec<SolveReport> {
        assert!(block.len() <= LANES, "a block carries at most {LANES} grids");
        let (system, tolerance, max_iterations) = (&self.system, self.solver.tolerance, self.solver.max_iterations);
        // As few lanes as the block needs: a lone grid is solved as a plain scalar loop.
        let preconditioning = self.hierarchy.as_ref().map_or(Preconditioning::Jacobi, Preconditioning::Multigrid);
        match block.len() {
            1 => system.solve::<1>(preconditioning, block, tolerance, max_iterations),
            2 => system.solve::<2>(preconditioning, block, tolerance, max_iterations),
            3 | 4 => system.solve::<4>(preconditioning, block, tolerance, max_iterations),
            _ => system.solve::<LANES>(preconditioning, block, tolerance, max_iterations),
        }
    }
}

/// The restricted graph Laplacian of one mask: per unknown cell, its degree and its unknown
/// neighbours.
struct System {
    unknown: Vec<usize>,
    degree: Vec<f64>,
    neighbours: Vec<[u32; 6]>,
    /// Per unknown cell, its known neighbours (they make the right-hand side).
    known_neighbours: Vec<[u32; 6]>,
    known_cells: Vec<usize>,
}

impl System {
    fn new(known: &[bool], n: usize) -> System {
        let unknown: Vec<usize> = (0..known.len()).filter(|&i| !known[i]).collect();
        let known_cells: Vec<usize> = (0..known.len()).filter(|&i| known[i]).collect();
        let mut slot = vec![usize::MAX; known.len()];
        for (k, &cell) in unknown.iter().enumerate() {
            slot[cell] = k;
        }
        let mut degree = vec![0.0; unknown.len()];
        let mut neighbours = vec![[u32::MAX; 6]; unknown.len()];
        let mut known_neighbours = vec![[u32::MAX; 6]; unknown.len()];
        for (k, &cell) in unknown.iter().enumerate() {
            let (mut m, mut q) = (0, 0);
            for neighbour in grid_neighbours(cell, n) {
                degree[k] += 1.0;
                if known[neighbour] {
                    known_neighbours[k][q] = neighbour as u32;
                    q += 1;
                } else {
                    neighbours[k][m] = slot[neighbour] as u32;
                    m += 1;
                }
            }
        }
        System { unknown, degree, neighbours, known_neighbours, known_cells }
    }

    /// `out = A x`, and per lane Σ_k x[k]·out[k] taken as it is made.
    #[inline(always)]
    fn apply_and_dot<const L: usize>(&self, x: &[[f64; L]], out: &mut [[f64; L]]) -> [f64; L] {
        let mut dot = [-0.0; L];
        for k in 0..x.len() {
            let mut v = [0.0; L];
            for l in 0..L {
                v[l] = self.degree[k] * x[k][l];
            }
            for &j in self.neighbours[k].iter().take_while(|&&j| j != u32::MAX) {
                let xj = &x[j as usize];
                for l in 0..L {
                    v[l] -= xj[l];
                }
            }
            for l in 0..L {
                dot[l] += x[k][l] * v[l];
            }
            out[k] = v;
        }
        dot
    }
}

/// What z = M⁻¹ r is in each CG iteration.
#[derive(Clone, Copy)]
enum Preconditioning<'h> {
    /// z = r / degree.
    Jacobi,
    /// One V-cycle.
    Multigrid(&'h Hierarchy),
}

impl System {
    /// Preconditioned CG for up to `L` grids at once; a lane stops when its own solve converges,
    /// runs out of iterations or breaks down.
    fn solve<const L: usize>(
        &self,
        preconditioning: Preconditioning,
        grids: &mut [&mut [f64]],
        tolerance: f64,
        max_iterations: usize,
    ) -> Vec<SolveReport> {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: this CPU has AVX2 (checked just above).
            return unsafe { self.solve_avx2::<L>(preconditioning, grids, tolerance, max_iterations) };
        }
        self.solve_portable::<L>(preconditioning, grids, tolerance, max_iterations)
    }

    /// The same code compiled for AVX2's four f64 lanes. No FMA: a fused multiply–add rounds
    /// once, which would change the results' last bits between machines.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn solve_avx2<const L: usize>(
        &self,
        preconditioning: Preconditioning,
        grids: &mut [&mut [f64]],
        tolerance: f64,
        max_iterations: usize,
    ) -> Vec<SolveReport> {
        self.solve_portable::<L>(preconditioning, grids, tolerance, max_iterations)
    }

    /// z = M⁻¹ r, for the first direction (the loop folds Jacobi's into its own passes).
    #[inline(always)]
    fn precondition<const L: usize>(
        &self,
        preconditioning: Preconditioning,
        r: &[[f64; L]],
        z: &mut [[f64; L]],
        work: &mut Work<L>,
    ) {
        match preconditioning {
            Preconditioning::Jacobi => {
                for ((zk, rk), d) in z.iter_mut().zip(r).zip(&self.degree) {
                    for l in 0..L {
                        zk[l] = rk[l] / d;
                    }
                }
            }
            Preconditioning::Multigrid(hierarchy) => hierarchy.apply(r, z, work),
        }
    }

    #[inline(always)]
    fn solve_portable<const L: usize>(
        &self,
        preconditioning: Preconditioning,
        grids: &mut [&mut [f64]],
        tolerance: f64,
        max_iterations: usize,
    ) -> Vec<SolveReport> {
        let lanes = grids.len();
        if self.unknown.is_empty() || self.known_cells.is_empty() {
            return vec![SolveReport::NOTHING_TO_SOLVE; lanes];
        }
        let count = self.unknown.len();
        let (mut x, b) = self.start::<L>(grids);
        let mut r = vec![[0.0; L]; count];
        self.apply_and_dot(&x, &mut r);
        for (rk, bk) in r.iter_mut().zip(&b) {
            for l in 0..L {
                rk[l] = bk[l] - rk[l];
            }
        }
        let mut work = Work::<L>::default();
        let mut p = vec![[0.0; L]; count];
        self.precondition(preconditioning, &r, &mut p, &mut work);
        // The multigrid's z lives beside p; Jacobi's is recomputed where it is needed.
        let mut z = match preconditioning {
            Preconditioning::Jacobi => vec![],
            Preconditioning::Multigrid(_) => p.clone(),
        };
        let mut b_norm = sum_lanes(&b, &b);
        for v in &mut b_norm {
            *v = v.sqrt().max(1e-300);
        }
        let mut rz = sum_lanes(&r, &p);
        let mut residual = sum_lanes(&r, &r);
        for l in 0..L {
            residual[l] = residual[l].sqrt() / b_norm[l];
        }
        let mut iterations = [0usize; L];
        // Every lane's report is written when the lane finishes.
        let mut reports = vec![SolveReport::NOTHING_TO_SOLVE; lanes];
        let mut active = [false; L];
        let still_going = |l: usize, residual: &[f64; L], iterations: &[usize; L], rz: &[f64; L]| {
            residual[l] > tolerance && iterations[l] < max_iterations && rz[l] > 0.0
        };
        // A lane that stops hands its x to its grid there and then; afterwards it is carried
        // along without a branch (its numbers no longer matter), so the loops stay vector loops.
        let unknown = &self.unknown;
        let mut finish = |l: usize, x: &[[f64; L]], iterations: usize, residual: f64| {
            for (k, &cell) in unknown.iter().enumerate() {
                grids[l][cell] = x[k][l];
            }
            reports[l] = SolveReport { iterations, relative_residual: residual };
        };
        for l in 0..lanes {
            active[l] = still_going(l, &residual, &iterations, &rz);
            if !active[l] {
                finish(l, &x, iterations[l], residual[l]);
            }
        }
        let mut ap = vec![[0.0; L]; count];
        while active.iter().any(|&a| a) {
            let pap = self.apply_and_dot(&p, &mut ap);
            for l in 0..L {
                if active[l] && pap[l] <= 0.0 {
                    active[l] = false;
                    finish(l, &x, iterations[l], residual[l]);
                }
            }
            let mut alpha = [0.0; L];
            for l in 0..L {
                alpha[l] = rz[l] / pap[l];
            }
            let (mut rz_next, mut squares) = ([-0.0; L], [-0.0; L]);
            match preconditioning {
                // One pass, z = r/d taken where it is needed and never stored (a pass fewer over
                // memory; the same division gives the same bits as a stored z).
                Preconditioning::Jacobi => {
                    for k in 0..count {
                        let d = self.degree[k];
                        for l in 0..L {
                            x[k][l] += alpha[l] * p[k][l];
                            r[k][l] -= alpha[l] * ap[k][l];
                            rz_next[l] += r[k][l] * (r[k][l] / d);
                            squares[l] += r[k][l] * r[k][l];
                        }
                    }
                }
                Preconditioning::Multigrid(hierarchy) => {
                    for k in 0..count {
                        for l in 0..L {
                            x[k][l] += alpha[l] * p[k][l];
                            r[k][l] -= alpha[l] * ap[k][l];
                            squares[l] += r[k][l] * r[k][l];
                        }
                    }
                    hierarchy.apply(&r, &mut z, &mut work);
                    rz_next = sum_lanes(&r, &z);
                }
            }
            let mut beta = [0.0; L];
            for l in 0..L {
                beta[l] = rz_next[l] / rz[l];
            }
            rz = rz_next;
            match preconditioning {
                Preconditioning::Jacobi => {
                    for k in 0..count {
                        let d = self.degree[k];
                        for l in 0..L {
                            p[k][l] = r[k][l] / d + beta[l] * p[k][l];
                        }
                    }
                }
                Preconditioning::Multigrid(_) => {
                    for k in 0..count {
                        for l in 0..L {
                            p[k][l] = z[k][l] + beta[l] * p[k][l];
                        }
                    }
                }
            }
            for l in 0..L {
                if active[l] {
                    iterations[l] += 1;
                    residual[l] = squares[l].sqrt() / b_norm[l];
                    if !still_going(l, &residual, &iterations, &rz) {
                        active[l] = false;
                        finish(l, &x, iterations[l], residual[l]);
                    }
                }
            }
        }
        reports
    }

    /// The starting point (every unknown cell at its grid's mean of the measured cells) and the
    /// right-hand side (per unknown cell, the sum of its measured neighbours), lane by lane.
    #[inline(always)]
    fn start<const L: usize>(&self, grids: &[&mut [f64]]) -> (Vec<[f64; L]>, Vec<[f64; L]>) {
        let mut mean = [0.0; L];
        for (l, grid) in grids.iter().enumerate() {
            mean[l] = self.known_cells.iter().map(|&i| grid[i]).sum::<f64>() / self.known_cells.len() as f64;
        }
        let mut b = vec![[0.0; L]; self.unknown.len()];
        for (bk, known) in b.iter_mut().zip(&self.known_neighbours) {
            for &cell in known.iter().take_while(|&&c| c != u32::MAX) {
                for (l, grid) in grids.iter().enumerate() {
                    bk[l] += grid[cell as usize];
                }
            }
        }
        (vec![mean; self.unknown.len()], b)
    }
}

/// Per lane, Σ_k a[k]·b[k], summed in k order from −0.0, as `Iterator::sum` over one grid is.
#[inline(always)]
fn sum_lanes<const L: usize>(a: &[[f64; L]], b: &[[f64; L]]) -> [f64; L] {
    let mut sum = [-0.0; L];
    for (a, b) in a.iter().zip(b) {
        for l in 0..L {
            sum[l] += a[l] * b[l];
        }
    }
    sum
}

fn grid_neighbours(cell: usize, n: usize) -> impl Iterator<Item = usize> {
    let (a, b, c) = (cell / (n * n), (cell / n) % n, cell % n);
    let steps: [(isize, isize, isize); 6] = [(-1, 0, 0), (1, 0, 0), (0, -1, 0), (0, 1, 0), (0, 0, -1), (0, 0, 1)];
    steps.into_iter().filter_map(move |(da, db, dc)| {
        let (x, y, z) = (a as isize + da, b as isize + db, c as isize + dc);
        let inside = |v: isize| (0..n as isize).contains(&v);
        (inside(x) && inside(y) && inside(z)).then(|| (x as usize * n + y as usize) * n + z as usize)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    const BOTH: [Preconditioner; 2] = [Preconditioner::Jacobi, Preconditioner::Multigrid];

    fn solver(tolerance: f64, max_iterations: usize, preconditioner: Preconditioner) -> Solver {
        Solver { tolerance, max_iterations, preconditioner }
    }

    #[test]
    fn recovers_a_harmonic_function_from_its_boundary_and_scattered_samples() {
        // u = x + 2y − z is harmonic (also for the discrete Laplacian on a grid) and has the
        // zero-flux property nowhere, so fix the faces of the cube and a few interior cells.
        let n = 16;
        let exact: Vec<f64> = (0..n * n * n)
            .map(|i| {
                let (a, b, c) = (i / (n * n), (i / n) % n, i % n);
                a as f64 + 2.0 * b as f64 - c as f64
            })
            .collect();
        let known: Vec<bool> = (0..n * n * n)
            .map(|i| {
                let (a, b, c) = (i / (n * n), (i / n) % n, i % n);
                a == 0 || b == 0 || c == 0 || a == n - 1 || b == n - 1 || c == n - 1 || i % 97 == 0
            })
            .collect();
        for preconditioner in BOTH {
            let mut values: Vec<f64> = exact.iter().zip(&known).map(|(&e, &k)| if k { e } else { 0.0 }).collect();
            let report = fill(&mut values, &known, n, solver(1e-10, 10_000, preconditioner));
            assert!(report.relative_residual <= 1e-10, "{preconditioner:?}: {report:?}");
            assert!(report.iterations < 200, "CG, not thousands of sweeps: {report:?}");
            let worst = values.iter().zip(&exact).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-6, "{preconditioner:?}: {worst}");
        }
    }

    #[test]
    fn grids_solved_together_get_the_bits_each_gets_alone() {
        // Eleven grids (a full block and a partial one) on one mask, converging after different
        // numbers of iterations: a constant one at once, a rough one late.
        let n = 12;
        let known: Vec<bool> = (0..n * n * n).map(|i| i % 7 == 0 || i % 11 == 3).collect();
        let grid = |g: usize| -> Vec<f64> {
            (0..n * n * n)
                .map(|i| match (known[i], g) {
                    (false, _) => 0.0,
                    (true, 0) => 2.5,
                    (true, _) => ((i * (g + 3)) % 17) as f64 * 0.1 + g as f64 + (i as f64 * 0.37 * g as f64).sin(),
                })
                .collect()
        };
        for preconditioner in BOTH {
            let solver = solver(1e-9, 400, preconditioner);
            let mut alone: Vec<Vec<f64>> = (0..11).map(grid).collect();
            let alone_reports: Vec<SolveReport> = alone.iter_mut().map(|v| fill(v, &known, n, solver)).collect();
            let mut together: Vec<Vec<f64>> = (0..11).map(grid).collect();
            let mut slices: Vec<&mut [f64]> = together.iter_mut().map(|v| v.as_mut_slice()).collect();
            let reports = fill_shared(&mut slices, &known, n, solver);
            assert_eq!(reports, alone_reports, "{preconditioner:?}");
            let iterations: std::collections::BTreeSet<usize> = reports.iter().map(|r| r.iterations).collect();
            assert!(iterations.len() >= 2, "{preconditioner:?}: lanes stop at different iterations: {iterations:?}");
            for (a, b) in alone.iter().zip(&together) {
                assert!(a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()), "{preconditioner:?}");
            }
        }
    }

    #[test]
    fn isolated_regions_and_empty_grids_are_handled() {
        for preconditioner in BOTH {
            let n = 4;
            let mut values = vec![0.0; n * n * n];
            let known = vec![false; n * n * n];
            assert_eq!(fill(&mut values, &known, n, solver(1e-8, 100, preconditioner)).iterations, 0);
            let mut known = vec![false; n * n * n];
            known[0] = true;
            values[0] = 3.0;
            let report = fill(&mut values, &known, n, solver(1e-8, 1000, preconditioner));
            assert!(values.iter().all(|&v| (v - 3.0).abs() < 1e-6), "a single sample diffuses everywhere: {report:?}");
        }
    }

    /// A mask like the main job's at side n: most bins unmeasured, the measured ones in sheets
    /// (one θ_d slice per turntable angle) and scattered, and a walled-in pocket of unknown bins.
    fn sheet_mask(n: usize) -> Vec<bool> {
        (0..n * n * n)
            .map(|i| {
                let (a, b, c) = (i / (n * n), (i / n) % n, i % n);
                let sheet = a < 2 && (b + c) % 3 == 0;
                let scattered = i.wrapping_mul(2_654_435_761) % 1000 < 10;
                let wall = a < 3 && b < 3 && c < 3 && (a == 2 || b == 2 || c == 2);
                (sheet || scattered || wall) && !(a < 2 && b < 2 && c < 2)
            })
            .collect()
    }

    #[test]
    fn multigrid_needs_few_iterations_where_jacobi_needs_many_and_both_agree() {
        for n in [32, 64] {
            let known = sheet_mask(n);
            let values: Vec<f64> = (0..n * n * n)
                .map(|i| if known[i] { 1.0 + ((i * 7) % 13) as f64 * 0.05 + (i as f64 * 0.01).sin() } else { 0.0 })
                .collect();
            let by = |preconditioner| {
                let mut v = values.clone();
                let report = fill(&mut v, &known, n, solver(1e-10, 20_000, preconditioner));
                assert!(report.relative_residual <= 1e-10, "{preconditioner:?} at {n}³: {report:?}");
                (v, report.iterations)
            };
            let (jacobi, jacobi_iterations) = by(Preconditioner::Jacobi);
            let (multigrid, multigrid_iterations) = by(Preconditioner::Multigrid);
            let worst = jacobi.iter().zip(&multigrid).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
            assert!(worst < 1e-7, "the two solutions differ by {worst} at {n}³");
            eprintln!("{n}³: Jacobi {jacobi_iterations} iterations, multigrid {multigrid_iterations}");
            // Measured 15 and 17 against 158 and 200 (2026-12-25); a few iterations of margin.
            assert!(multigrid_iterations <= 20, "{n}³: {multigrid_iterations} multigrid iterations");
            assert!(
                multigrid_iterations * 5 <= jacobi_iterations,
                "{n}³: {multigrid_iterations} against {jacobi_iterations}"
            );
        }
    }
}
