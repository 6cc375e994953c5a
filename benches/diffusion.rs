//! The resample stage's hole fill: 8 grids sharing one mask (97 % of the bins unmeasured, as on
//! the main job) at 32³ and 64³, filled one at a time (`diffusion::fill`) and side by side
//! (`diffusion::fill_shared`, one conjugate-gradient loop carrying the grids as SIMD lanes),
//! with each preconditioner. Side by side gives the same bits as one at a time; the two
//! preconditioners agree to the tolerance. Medians of alternating rounds, one thread.
//!
//! `cargo bench --bench diffusion`

use fluoro_stages::processing::diffusion::{self, Preconditioner, Solver};
use std::time::Instant;

fn main() {
    println!(
        "| fill, {} grids sharing a mask | preconditioner | CG iterations | one at a time (ms) | side by side (ms) |",
        diffusion::LANES
    );
    println!("|---|---|---:|---:|---:|");
    let mut fills = vec![];
    for n in [32, 64] {
        let (known, grids) = problem(n);
        let mut results = vec![];
        for preconditioner in [Preconditioner::Jacobi, Preconditioner::Multigrid] {
            let solver = Solver { tolerance: 1e-6, max_iterations: 20_000, preconditioner };
            let (alone, shared, iterations, filled) = time(&known, &grids, n, solver);
            let unknown = known.iter().filter(|&&k| !k).count();
            println!(
                "| {n}³, {unknown} unknown bins | {preconditioner:?} | {iterations} | {:.1} | {:.1} |",
                alone * 1e3,
                shared * 1e3
            );
            results.push((shared, filled));
        }
        let worst = results[0].1.iter().zip(&results[1].1).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        fills.push((n, results[0].0 / results[1].0, worst));
    }
    for (n, ratio, worst) in fills {
        println!(
            "\n{n}³: multigrid {ratio:.2}× faster than Jacobi side by side; the fills differ by at most {worst:.1e}"
        );
    }
}

fn problem(n: usize) -> (Vec<bool>, Vec<Vec<f64>>) {
    let known: Vec<bool> = (0..n * n * n)
        .map(|i| {
            let (a, b, c) = (i / (n * n), (i / n) % n, i % n);
            (a < 2 && (b + c) % 3 == 0) || (i.wrapping_mul(2_654_435_761)) % 1000 < 10
        })
        .collect();
    let grids = (0..diffusion::LANES)
        .map(|g| {
            (0..n * n * n).map(|i| if known[i] { ((i * (g + 3)) % 17) as f64 * 0.1 + g as f64 } else { 0.0 }).collect()
        })
        .collect();
    (known, grids)
}

/// Medians of 5 alternated rounds: one at a time, side by side; the most iterations; the fill.
fn time(known: &[bool], grids: &[Vec<f64>], n: usize, solver: Solver) -> (f64, f64, usize, Vec<f64>) {
    let (mut alone, mut shared) = (vec![], vec![]);
    let mut iterations = 0;
    let mut filled = vec![];
    for _ in 0..5 {
        let mut one_by_one = grids.to_vec();
        let start = Instant::now();
        for grid in &mut one_by_one {
            iterations = iterations.max(diffusion::fill(grid, known, n, solver).iterations);
        }
        alone.push(start.elapsed().as_secs_f64());
        let mut together = grids.to_vec();
        let mut slices: Vec<&mut [f64]> = together.iter_mut().map(|g| g.as_mut_slice()).collect();
        let start = Instant::now();
        diffusion::fill_shared(&mut slices, known, n, solver);
        shared.push(start.elapsed().as_secs_f64());
        assert!(one_by_one
            .iter()
            .zip(&together)
            .all(|(a, b)| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())));
        filled = together.concat();
    }
    (median(&mut alone), median(&mut shared), iterations, filled)
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}
