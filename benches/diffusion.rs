//! The resample stage's hole fill: 8 grids of 32³ bins sharing one mask (97 % of the bins
//! unmeasured, as on the main job), filled one at a time (`diffusion::fill`) and side by side
//! (`diffusion::fill_shared`, one conjugate-gradient loop carrying the grids as SIMD lanes).
//! Both give the same bits; the ratio is what sharing the system saves. Medians of alternating
//! rounds, one thread.
//!
//! `cargo bench --bench diffusion`

use fluoro_stages::processing::diffusion;
use std::time::Instant;

fn main() {
    let n: usize = 32;
    let known: Vec<bool> = (0..n * n * n)
        .map(|i| {
            let (a, b, c) = (i / (n * n), (i / n) % n, i % n);
            (a < 2 && (b + c) % 3 == 0) || (i.wrapping_mul(2_654_435_761)) % 1000 < 10
        })
        .collect();
    let grids = || -> Vec<Vec<f64>> {
        (0..diffusion::LANES)
            .map(|g| {
                (0..n * n * n)
                    .map(|i| if known[i] { ((i * (g + 3)) % 17) as f64 * 0.1 + g as f64 } else { 0.0 })
                    .collect()
            })
            .collect()
    };
    let (tolerance, max_iterations) = (1e-6, 2000);
    let (mut alone, mut shared) = (vec![], vec![]);
    let mut iterations = 0;
    for _ in 0..7 {
        let mut one_by_one = grids();
        let start = Instant::now();
        for grid in &mut one_by_one {
            iterations = iterations.max(diffusion::fill(grid, &known, n, tolerance, max_iterations).iterations);
        }
        alone.push(start.elapsed().as_secs_f64());
        let mut together = grids();
        let mut slices: Vec<&mut [f64]> = together.iter_mut().map(|g| g.as_mut_slice()).collect();
        let start = Instant::now();
        diffusion::fill_shared(&mut slices, &known, n, tolerance, max_iterations);
        shared.push(start.elapsed().as_secs_f64());
        assert!(one_by_one
            .iter()
            .zip(&together)
            .all(|(a, b)| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits())));
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (alone, shared) = (median(&mut alone), median(&mut shared));
    let unknown = known.iter().filter(|&&k| !k).count();
    println!(
        "| fill, {} grids of {n}³, {unknown} unknown bins, ≤ {iterations} CG iterations | median (ms) |",
        diffusion::LANES
    );
    println!("|---|---:|");
    println!("| one grid at a time | {:.1} |", alone * 1e3);
    println!("| side by side (`fill_shared`) | {:.1} |", shared * 1e3);
    println!("\nsharing: {:.2}× faster, the same bits", alone / shared);
}
