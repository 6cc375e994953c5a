//! An aggregation multigrid V-cycle for the hole fill's restricted graph Laplacian, used as the
//! preconditioner of its conjugate gradients (`diffusion`). Jacobi-preconditioned CG needs
//! iterations in proportion to the grid's side (113 at 32³, 229 at 64³ on the main job's
//! masks), because a diagonal scaling barely touches smooth error; a coarse grid removes it.
//!
//! Levels: the unknown cells, then 2×2×2 blocks of the level below, down to at most
//! [`DENSE_LIMIT`] nodes, solved exactly by a Cholesky factor. Prolongation P is piecewise
//! constant (a block's value goes to each of its nodes) and restriction Pᵀ, so every coarse
//! operator is the Galerkin product PᵀAP, again a weighted graph Laplacian plus the Dirichlet
//! part that the measured cells contribute, symmetric positive definite wherever every node
//! connects to a measured cell. One forward Gauss–Seidel sweep before the coarse correction and
//! one backward sweep after make the cycle a symmetric positive definite operator, as CG needs.
//!
//! Every unknown cell is joined to a measured one when the grid has any (the grid's neighbour
//! graph is connected, so a region of unknown cells that is not the whole grid borders measured
//! cells), which makes each level's operator positive definite; a grid with no measured cell
//! has nothing to solve and gets no hierarchy.
//!
//! Every operation is lane by lane in a fixed order, so a grid solved beside others gets the
//! bits it gets alone.

/// Nodes at or below which a level is solved exactly: its two triangular solves per cycle cost
/// about 2 % of a sweep over a 32³ fine level (320 nodes, the first choice, made the 32³ bench
/// fill 8 % slower).
pub const DENSE_LIMIT: usize = 64;

/// The coarse correction is applied with this weight: a piecewise-constant prolongation
/// underestimates smooth error between block centres, and over-correcting compensates (as in
/// Vaněk's unsmoothed aggregation). Measured on the test's main-job-like masks at 32³ and 64³
/// (tolerance 10⁻¹⁰): 1.0 takes 17 and 20 iterations, 1.2–1.4 take 15 and 17, 1.8 16 and 20,
/// 2.0 18 and 23 (2026-12-25).
const OVER_CORRECTION: f64 = 1.3;

const NONE: u32 = u32::MAX;

/// One level: per node, its diagonal, its neighbours (`NONE`-terminated) with their weights
/// (none on the finest level, where every weight is 1: a third of the bytes to stream), and the
/// block it belongs to on the next level (none on the coarsest).
struct Level {
    diagonal: Vec<f64>,
    neighbours: Vec<[u32; 6]>,
    weights: Option<Vec<[f64; 6]>>,
    parent: Vec<u32>,
    coarse_count: usize,
}

impl Level {
    /// Node k's neighbours with their weights.
    fn weighted(&self, k: usize) -> impl Iterator<Item = (u32, f64)> + '_ {
        let weights = self.weights.as_ref().map_or([1.0; 6], |w| w[k]);
        self.neighbours[k].iter().take_while(|&&j| j != NONE).zip(weights).map(|(&j, w)| (j, w))
    }

    /// Σ_j w_kj z_j added to `v` in neighbour order (a weight of 1 adds z_j itself: the same bits).
    #[inline(always)]
    fn add_neighbours<const L: usize>(&self, k: usize, z: &[[f64; L]], v: &mut [f64; L]) {
        let neighbours = self.neighbours[k].iter().take_while(|&&j| j != NONE);
        match &self.weights {
            None => {
                for &j in neighbours {
                    for l in 0..L {
                        v[l] += z[j as usize][l];
                    }
                }
            }
            Some(weights) => {
                for (&j, &w) in neighbours.zip(&weights[k]) {
                    for l in 0..L {
                        v[l] += w * z[j as usize][l];
                    }
                }
            }
        }
    }
}

pub struct Hierarchy {
    levels: Vec<Level>,
    /// Lower-triangular Cholesky factor of the coarsest operator, row-major, n × n.
    factor: Vec<f64>,
}

impl Hierarchy {
    /// The hierarchy of the system whose unknown cell `k` is grid cell `cells[k]` (row-major on an
    /// n³ grid), with `degree[k]` in-grid neighbours, of which `neighbours[k]` are unknown; the
    /// grid must have a measured cell.
    pub fn new(cells: &[usize], degree: &[f64], neighbours: &[[u32; 6]], n: usize) -> Hierarchy {
        let mut coords: Vec<[usize; 3]> = cells.iter().map(|&c| [c / (n * n), (c / n) % n, c % n]).collect();
        let mut level = Level {
            diagonal: degree.to_vec(),
            neighbours: neighbours.to_vec(),
            weights: None,
            parent: vec![],
            coarse_count: 0,
        };
        let mut levels = vec![];
        let mut side = n;
        while level.diagonal.len() > DENSE_LIMIT && side > 1 {
            side = side.div_ceil(2);
            let (parent, coarse_coords) = blocks(&coords, side);
            level.parent = parent;
            level.coarse_count = coarse_coords.len();
            let coarse = galerkin(&level);
            levels.push(level);
            level = coarse;
            coords = coarse_coords;
        }
        let factor = cholesky(&level);
        levels.push(level);
        Hierarchy { levels, factor }
    }

    /// z = M r for up to L grids (lanes); `work` holds the levels' vectors between calls.
    pub fn apply<const L: usize>(&self, r: &[[f64; L]], z: &mut [[f64; L]], work: &mut Work<L>) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: this CPU has AVX2 (checked just above).
            return unsafe { self.apply_avx2(r, z, work) };
        }
        self.apply_portable(r, z, work)
    }

    /// AVX2's four f64 lanes, no FMA (as `diffusion`'s solves: the same bits on every machine).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn apply_avx2<const L: usize>(&self, r: &[[f64; L]], z: &mut [[f64; L]], work: &mut Work<L>) {
        self.apply_portable(r, z, work)
    }

    /// One V-cycle: down the levels (smooth, restrict the residual), the exact coarsest solve,
    /// and up (prolong the correction, smooth).
    #[inline(always)]
    fn apply_portable<const L: usize>(&self, r: &[[f64; L]], z: &mut [[f64; L]], work: &mut Work<L>) {
        if work.levels.is_empty() {
            work.levels = self.levels[1..]
                .iter()
                .map(|level| (vec![[0.0; L]; level.diagonal.len()], vec![[0.0; L]; level.diagonal.len()]))
                .collect();
        }
        let depth = self.levels.len() - 1;
        if depth == 0 {
            self.solve_dense(r, z);
            return;
        }
        for d in 0..depth {
            let (upper, lower) = work.levels.split_at_mut(d);
            let (fine_r, fine_z): (&[[f64; L]], &mut [[f64; L]]) = match upper.last_mut() {
                None => (r, &mut *z),
                Some((fr, fz)) => (fr.as_slice(), fz.as_mut_slice()),
            };
            let coarse_r = &mut lower[0].0;
            down(&self.levels[d], fine_r, fine_z, coarse_r);
        }
        {
            let (coarse_r, coarse_z) = work.levels.last_mut().expect("depth > 0");
            self.solve_dense(coarse_r, coarse_z);
        }
        for d in (0..depth).rev() {
            let (upper, lower) = work.levels.split_at_mut(d);
            let coarse_z = &lower[0].1;
            let (fine_r, fine_z): (&[[f64; L]], &mut [[f64; L]]) = match upper.last_mut() {
                None => (r, &mut *z),
                Some((fr, fz)) => (fr.as_slice(), fz.as_mut_slice()),
            };
            up(&self.levels[d], fine_r, fine_z, coarse_z);
        }
    }

    #[inline(always)]
    fn solve_dense<const L: usize>(&self, r: &[[f64; L]], z: &mut [[f64; L]]) {
        let n = self.levels.last().expect("a hierarchy has a level").diagonal.len();
        let f = &self.factor;
        // Forward then back substitution, L Lᵀ z = r.
        for i in 0..n {
            let mut v = r[i];
            for j in 0..i {
                for l in 0..L {
                    v[l] -= f[i * n + j] * z[j][l];
                }
            }
            for l in 0..L {
                z[i][l] = v[l] / f[i * n + i];
            }
        }
        for i in (0..n).rev() {
            let mut v = z[i];
            for j in i + 1..n {
                for l in 0..L {
                    v[l] -= f[j * n + i] * z[j][l];
                }
            }
            for l in 0..L {
                z[i][l] = v[l] / f[i * n + i];
            }
        }
    }
}

/// Down one level: z = one forward sweep from 0, and the residual r − A z summed into blocks.
#[inline(always)]
fn down<const L: usize>(level: &Level, r: &[[f64; L]], z: &mut [[f64; L]], coarse_r: &mut [[f64; L]]) {
    z.iter_mut().for_each(|v| *v = [0.0; L]);
    sweep(level, r, z, false);
    coarse_r.iter_mut().for_each(|v| *v = [0.0; L]);
    for k in 0..level.diagonal.len() {
        let mut q = r[k];
        for l in 0..L {
            q[l] -= level.diagonal[k] * z[k][l];
        }
        level.add_neighbours(k, z, &mut q);
        let target = &mut coarse_r[level.parent[k] as usize];
        for l in 0..L {
            target[l] += q[l];
        }
    }
}

/// Up one level: the blocks' correction, over-corrected, then one backward sweep.
#[inline(always)]
fn up<const L: usize>(level: &Level, r: &[[f64; L]], z: &mut [[f64; L]], coarse_z: &[[f64; L]]) {
    for k in 0..level.diagonal.len() {
        let correction = &coarse_z[level.parent[k] as usize];
        for l in 0..L {
            z[k][l] += OVER_CORRECTION * correction[l];
        }
    }
    sweep(level, r, z, true);
}

/// Gauss–Seidel on `A z = r`, forward or backward.
#[inline(always)]
fn sweep<const L: usize>(level: &Level, r: &[[f64; L]], z: &mut [[f64; L]], backward: bool) {
    let count = level.diagonal.len();
    if backward {
        for k in (0..count).rev() {
            relax(level, r, z, k);
        }
    } else {
        for k in 0..count {
            relax(level, r, z, k);
        }
    }
}

/// z_k = (r_k + Σ_j w_kj z_j) / a_kk.
#[inline(always)]
fn relax<const L: usize>(level: &Level, r: &[[f64; L]], z: &mut [[f64; L]], k: usize) {
    let mut v = r[k];
    level.add_neighbours(k, z, &mut v);
    for l in 0..L {
        z[k][l] = v[l] / level.diagonal[k];
    }
}

/// Each node's 2×2×2 block on a grid of side `side`, numbered in order of first appearance,
/// with the blocks' coordinates.
fn blocks(coords: &[[usize; 3]], side: usize) -> (Vec<u32>, Vec<[usize; 3]>) {
    let mut index = vec![NONE; side * side * side];
    let mut block_coords = vec![];
    let parent = coords
        .iter()
        .map(|&[a, b, c]| {
            let block = [a / 2, b / 2, c / 2];
            let slot = &mut index[(block[0] * side + block[1]) * side + block[2]];
            if *slot == NONE {
                block_coords.push(block);
                *slot = (block_coords.len() - 1) as u32;
            }
            *slot
        })
        .collect();
    (parent, block_coords)
}

/// PᵀAP for piecewise-constant P: a block's diagonal is its nodes' diagonals less the weights
/// of the edges inside it (each seen from both ends), and two blocks are joined by the sum of
/// the weights of the edges between them.
fn galerkin(fine: &Level) -> Level {
    let count = fine.coarse_count;
    let mut diagonal = vec![0.0; count];
    let mut neighbours = vec![[NONE; 6]; count];
    let mut weights = vec![[0.0; 6]; count];
    for k in 0..fine.diagonal.len() {
        let block = fine.parent[k];
        let b = block as usize;
        diagonal[b] += fine.diagonal[k];
        for (j, w) in fine.weighted(k) {
            let other = fine.parent[j as usize];
            if other == block {
                diagonal[b] -= w;
                continue;
            }
            let list = &mut neighbours[b];
            let slot = list.iter().position(|&o| o == other || o == NONE).expect("a block has six faces");
            list[slot] = other;
            weights[b][slot] += w;
        }
    }
    Level { diagonal, neighbours, weights: Some(weights), parent: vec![], coarse_count: 0 }
}

/// The Cholesky factor of the level's operator.
fn cholesky(level: &Level) -> Vec<f64> {
    let n = level.diagonal.len();
    let mut a = vec![0.0; n * n];
    for k in 0..n {
        a[k * n + k] = level.diagonal[k];
        for (j, w) in level.weighted(k) {
            a[k * n + j as usize] -= w;
        }
    }
    for j in 0..n {
        let mut d = a[j * n + j];
        for p in 0..j {
            d -= a[j * n + p] * a[j * n + p];
        }
        // Positive for an anchored system; a breakdown would be a bug in the coarsening, and a
        // tiny pivot keeps the cycle finite (CG then needs more iterations, and says so).
        let d = d.max(f64::MIN_POSITIVE).sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut v = a[i * n + j];
            for p in 0..j {
                v -= a[i * n + p] * a[j * n + p];
            }
            a[i * n + j] = v / d;
        }
    }
    a
}

type Vectors<const L: usize> = (Vec<[f64; L]>, Vec<[f64; L]>);

/// The coarse levels' vectors (right-hand side, solution), kept between cycles.
pub struct Work<const L: usize> {
    levels: Vec<Vectors<L>>,
}

impl<const L: usize> Default for Work<L> {
    fn default() -> Self {
        Work { levels: vec![] }
    }
}
