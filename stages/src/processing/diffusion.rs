//! Hole filling by diffusion: the discrete Laplace equation on an n³ grid, measured cells held
//! fixed (Dirichlet), zero flux through the grid's faces, solved for the unmeasured cells with
//! Jacobi-preconditioned conjugate gradients (the restricted graph Laplacian is symmetric
//! positive definite wherever unknown cells connect to a measured one).

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SolveReport {
    pub iterations: usize,
    /// ‖b − A x‖ / ‖b‖ at the end (0 when there was nothing to solve).
    pub relative_residual: f64,
}

/// Fills `values` (n³, row-major) where `known` is false. Unknown cells with no path to a
/// known one keep the mean of the known values (the Laplace equation does not determine them).
pub fn fill(values: &mut [f64], known: &[bool], n: usize, tolerance: f64, max_iterations: usize) -> SolveReport {
    let unknown: Vec<usize> = (0..values.len()).filter(|&i| !known[i]).collect();
    let known_count = values.len() - unknown.len();
    if unknown.is_empty() || known_count == 0 {
        return SolveReport { iterations: 0, relative_residual: 0.0 };
    }
    let mean = (0..values.len()).filter(|&i| known[i]).map(|i| values[i]).sum::<f64>() / known_count as f64;
    let mut slot = vec![usize::MAX; values.len()];
    for (k, &cell) in unknown.iter().enumerate() {
        slot[cell] = k;
    }
    // Per unknown: its degree, the unknown neighbours, and the sum of known neighbours (→ b).
    let mut degree = vec![0.0; unknown.len()];
    let mut neighbours: Vec<[u32; 6]> = vec![[u32::MAX; 6]; unknown.len()];
    let mut b = vec![0.0; unknown.len()];
    for (k, &cell) in unknown.iter().enumerate() {
        let mut m = 0;
        for neighbour in grid_neighbours(cell, n) {
            degree[k] += 1.0;
            if known[neighbour] {
                b[k] += values[neighbour];
            } else {
                neighbours[k][m] = slot[neighbour] as u32;
                m += 1;
            }
        }
    }
    let apply = |x: &[f64], out: &mut [f64]| {
        for k in 0..x.len() {
            let mut v = degree[k] * x[k];
            for &j in neighbours[k].iter().take_while(|&&j| j != u32::MAX) {
                v -= x[j as usize];
            }
            out[k] = v;
        }
    };
    let mut x = vec![mean; unknown.len()];
    let mut ax = vec![0.0; x.len()];
    apply(&x, &mut ax);
    let mut r: Vec<f64> = b.iter().zip(&ax).map(|(b, a)| b - a).collect();
    let b_norm = b.iter().map(|v| v * v).sum::<f64>().sqrt().max(1e-300);
    let mut z: Vec<f64> = r.iter().zip(&degree).map(|(r, d)| r / d).collect();
    let mut p = z.clone();
    let mut rz: f64 = r.iter().zip(&z).map(|(a, b)| a * b).sum();
    let mut iterations = 0;
    let mut residual = r.iter().map(|v| v * v).sum::<f64>().sqrt() / b_norm;
    let mut ap = vec![0.0; x.len()];
    while residual > tolerance && iterations < max_iterations && rz > 0.0 {
        apply(&p, &mut ap);
        let pap: f64 = p.iter().zip(&ap).map(|(a, b)| a * b).sum();
        if pap <= 0.0 {
            break;
        }
        let alpha = rz / pap;
        for k in 0..x.len() {
            x[k] += alpha * p[k];
            r[k] -= alpha * ap[k];
            z[k] = r[k] / degree[k];
        }
        let rz_next: f64 = r.iter().zip(&z).map(|(a, b)| a * b).sum();
        let beta = rz_next / rz;
        rz = rz_next;
        for k in 0..x.len() {
            p[k] = z[k] + beta * p[k];
        }
        iterations += 1;
        residual = r.iter().map(|v| v * v).sum::<f64>().sqrt() / b_norm;
    }
    for (k, &cell) in unknown.iter().enumerate() {
        values[cell] = x[k];
    }
    SolveReport { iterations, relative_residual: residual }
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
        let mut values: Vec<f64> = exact.iter().zip(&known).map(|(&e, &k)| if k { e } else { 0.0 }).collect();
        let report = fill(&mut values, &known, n, 1e-10, 10_000);
        assert!(report.relative_residual <= 1e-10, "{report:?}");
        assert!(report.iterations < 200, "CG, not thousands of sweeps: {report:?}");
        let worst = values.iter().zip(&exact).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(worst < 1e-6, "{worst}");
    }

    #[test]
    fn isolated_regions_and_empty_grids_are_handled() {
        let n = 4;
        let mut values = vec![0.0; n * n * n];
        let known = vec![false; n * n * n];
        assert_eq!(fill(&mut values, &known, n, 1e-8, 100).iterations, 0);
        let mut known = vec![false; n * n * n];
        known[0] = true;
        values[0] = 3.0;
        let report = fill(&mut values, &known, n, 1e-8, 1000);
        assert!(values.iter().all(|&v| (v - 3.0).abs() < 1e-6), "a single sample diffuses everywhere: {report:?}");
    }
}
