//! The highlight as an analytic lobe: a GGX microfacet coat reflection fitted to the samples of
//! the wavelength-preserving pairs near the half-vector peak, so that the grid only has to hold
//! what is smooth (the body reflection and the fluorescence) and the highlight is not smeared
//! across bins (see `schema::brrdf::HighlightLobe` for the model).
//!
//! The fit is separable. For a given (α, ior) the lobe's shape L(ω_i, ω_o) is known; each
//! wavelength pair has one weight s (the coat's reflectance relative to a clear dielectric) and
//! each (pair, turntable angle) setting a local base c₀ + c₁θ_h² + c₂θ_h²cos2φ_d (the body
//! reflection near the peak: even in cos φ_d by reciprocity, so without a linear term). The base
//! is eliminated setting by setting (a 3×3 Schur complement), s pair by pair in closed form, and
//! the remaining two nonlinear parameters are searched on a grid and refined by golden sections.
//!
//! A coat need not be GGX: `with_measured_distribution` then replaces GGX's D by a table the
//! data determine (linear in its nodes), alternating with the scales and the index. Which of
//! the two (or neither) represents a material is decided by `resample` on held-out pixels.

use crate::acquisition::materials::{dot, fresnel_dielectric, normalize, Coat, Vec3};
use crate::schema::brrdf::{HighlightLobe, DISTRIBUTION_MAX_DEG};
use rayon::prelude::*;

/// Where the lobe is fitted: half-vector angles below this, in degrees.
pub const FIT_REGION_DEG: f64 = 15.0;

/// Search ranges: GGX α from a mirror-like coat to a rough one, and dielectric indices.
const ALPHA_RANGE: (f64, f64) = (0.002, 0.6);
const IOR_RANGE: (f64, f64) = (1.2, 2.2);

/// One pixel of one turntable angle near the highlight.
#[derive(Debug, Clone, Copy)]
pub struct Site {
    pub wi: Vec3,
    pub wo: Vec3,
    pub theta_h: f64,
    pub cos_2phi_d: f64,
    /// cosθ_h and ω_i·h, for the lobe's shape without recomputing h.
    cos_h: f64,
    cos_d: f64,
}

impl Site {
    /// The lobe's shape from its two factors: D·G₁·G₁ (α) and Fresnel (index).
    fn shape(&self, microfacet: f64, fresnel: f64) -> f64 {
        microfacet * fresnel / (4.0 * self.wi[2] * self.wo[2])
    }
}

/// The two factors of the lobe's shape at every site, each recomputed only when its parameter
/// changes: the search varies α and the index one at a time.
struct ShapeFactors {
    alpha: f64,
    microfacet: Vec<f64>,
    ior: f64,
    fresnel: Vec<f64>,
}

impl ShapeFactors {
    fn new() -> ShapeFactors {
        ShapeFactors { alpha: f64::NAN, microfacet: vec![], ior: f64::NAN, fresnel: vec![] }
    }

    fn shape(&mut self, sites: &[Site], coat: Coat) -> Vec<f64> {
        if coat.alpha.to_bits() != self.alpha.to_bits() {
            self.microfacet = sites.par_iter().map(|s| coat.microfacet(s.cos_h, s.wi[2], s.wo[2])).collect();
            self.alpha = coat.alpha;
        }
        if coat.ior.to_bits() != self.ior.to_bits() {
            self.fresnel = sites.par_iter().map(|s| fresnel_dielectric(s.cos_d, coat.ior)).collect();
            self.ior = coat.ior;
        }
        // In parallel too: run once per evaluation over every site, this product alone was a
        // twelfth of `resample`'s time with the other core idle.
        let factors = self.microfacet.par_iter().zip(&self.fresnel);
        sites.par_iter().zip(factors).map(|(s, (&m, &f))| s.shape(m, f)).collect()
    }
}

/// What one setting (a pair at an angle) measured at its angle's sites.
#[derive(Debug, Clone, Default)]
pub struct SettingSamples {
    /// Index of the pair among those fitted.
    pub pair: usize,
    /// (site, value, weight = 1/σ²).
    pub samples: Vec<(u32, f64, f64)>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct LobeFit {
    pub alpha: f64,
    pub ior: f64,
    /// Per fitted pair.
    pub scale: Vec<f64>,
    /// The measured normal distribution at the nodes of `HighlightLobe::distribution` (empty:
    /// GGX fitted best).
    pub distribution: Vec<f64>,
    /// Weighted residual sum of squares at the optimum, and with no lobe at all.
    pub objective: f64,
    pub objective_without_lobe: f64,
    pub evaluations: usize,
}

impl LobeFit {
    /// The lobe with its scales placed at `pairs` of `count` (zero elsewhere).
    pub fn lobe(&self, pairs: &[usize], count: usize) -> HighlightLobe {
        let mut scale = vec![0.0; count];
        for (&k, &s) in pairs.iter().zip(&self.scale) {
            scale[k] = s;
        }
        HighlightLobe { alpha: self.alpha, ior: self.ior, scale, distribution: self.distribution.clone() }
    }
}

/// Per setting: the lobe's normal-equation terms once the local base is eliminated.
#[derive(Debug, Clone, Copy, Default)]
struct Reduced {
    ll: f64,
    lv: f64,
    vv: f64,
}

/// Fits the lobe; None when there are no samples or nothing to fit (every weight zero).
pub fn fit(sites: &[Site], settings: &[SettingSamples], pairs: usize) -> Option<LobeFit> {
    if settings.iter().all(|s| s.samples.is_empty()) {
        return None;
    }
    let prepared = prepare(sites, settings);
    let terms = base_terms_of(sites);
    let mut factors = ShapeFactors::new();
    let mut evaluations = 0;
    let mut objective = |log_alpha: f64, ior: f64| {
        evaluations += 1;
        let coat = Coat { ior, alpha: log_alpha.exp() };
        let shape = factors.shape(sites, coat);
        evaluate(&terms, settings, &prepared, pairs, &shape).0
    };
    let (lo, hi) = (ALPHA_RANGE.0.ln(), ALPHA_RANGE.1.ln());
    // A coarse grid first: the objective has one basin in α for a single lobe, but its floor is
    // narrow for a sharp coat, so golden sections alone could miss it. Index-major, so that each
    // index's Fresnel factors are computed once.
    let mut best = (f64::INFINITY, lo, 1.5);
    for ior in [1.3, 1.5, 1.8] {
        for a in 0..=24 {
            let log_alpha = lo + (hi - lo) * a as f64 / 24.0;
            let value = objective(log_alpha, ior);
            if value < best.0 {
                best = (value, log_alpha, ior);
            }
        }
    }
    let (mut log_alpha, mut ior) = (best.1, best.2);
    let step = (hi - lo) / 24.0;
    for _ in 0..3 {
        log_alpha = golden_section(|x| objective(x, ior), (log_alpha - step).max(lo), (log_alpha + step).min(hi), 1e-4);
        ior = golden_section(|n| objective(log_alpha, n), IOR_RANGE.0, IOR_RANGE.1, 1e-4);
    }
    let coat = Coat { ior, alpha: log_alpha.exp() };
    let shape = factors.shape(sites, coat);
    let (value, scale) = evaluate(&terms, settings, &prepared, pairs, &shape);
    let objective_without_lobe = prepared.iter().map(|p| p.vv).sum();
    let fit = LobeFit {
        alpha: coat.alpha,
        ior: coat.ior,
        scale,
        distribution: vec![],
        objective: value,
        objective_without_lobe,
        evaluations: evaluations + 1,
    };
    Some(fit)
}

/// The fit with GGX's D replaced by the distribution the data measure (see
/// `refine_distribution`); the fit itself if that does not lower the objective.
pub fn with_measured_distribution(sites: &[Site], settings: &[SettingSamples], pairs: usize, fit: &LobeFit) -> LobeFit {
    let prepared = prepare(sites, settings);
    let mut refined = fit.clone();
    refine_distribution(sites, settings, &prepared, pairs, &mut refined);
    refined
}

/// Nodes of the tabulated distribution.
pub const DISTRIBUTION_NODES: usize = 33;

/// Replaces GGX's D by the distribution the data measure (Dupuy & Jakob's idea: the material's
/// own microfacet distribution), keeping α's shadowing: D is linear between nodes, so for fixed
/// scales and index it is a linear least-squares problem (the local bases eliminated per setting
/// as for the scales); for a fixed D the scales are closed-form and the index a golden section
/// (GGX's misfit can push the index to the edge of its range, which the measured D undoes).
/// Three alternations; nodes few samples constrain stay near GGX's values (a weak pull towards
/// them, which also keeps the system regular). Kept only if it lowers the objective.
fn refine_distribution(
    sites: &[Site],
    settings: &[SettingSamples],
    prepared: &[Prepared],
    pairs: usize,
    fit: &mut LobeFit,
) {
    let nodes = DISTRIBUTION_NODES;
    let coat = Coat { ior: fit.ior, alpha: fit.alpha };
    let max = DISTRIBUTION_MAX_DEG.to_radians();
    // Per site: the node below, the weight of the one above, and G₁G₁/(4 cosθ_i cosθ_o).
    let terms = base_terms_of(sites);
    let hats: Vec<(usize, f64, f64)> = sites
        .par_iter()
        .map(|s| {
            let x = (s.theta_h.min(max) / max).sqrt() * (nodes - 1) as f64;
            let k = (x as usize).min(nodes - 2);
            (k, x - k as f64, coat.shadowing(s.wi[2], s.wo[2]) / (4.0 * s.wi[2] * s.wo[2]))
        })
        .collect();
    let prior: Vec<f64> =
        (0..nodes).map(|k| coat.ggx_d((max * (k as f64 / (nodes - 1) as f64).powi(2)).cos())).collect();
    let shape_of = |table: &[f64], ior: f64| -> Vec<f64> {
        sites
            .par_iter()
            .zip(&hats)
            .map(|(s, &(k, t, rest))| {
                ((1.0 - t) * table[k] + t * table[k + 1]) * rest * fresnel_dielectric(s.cos_d, ior)
            })
            .collect()
    };
    let mut best = (fit.objective, fit.scale.clone(), vec![], fit.ior);
    let (mut scale, mut ior) = (fit.scale.clone(), fit.ior);
    for _ in 0..3 {
        let fresnel: Vec<f64> = sites.par_iter().map(|s| fresnel_dielectric(s.cos_d, ior)).collect();
        let regressors: Vec<(usize, f64, f64)> =
            hats.iter().zip(&fresnel).map(|(&(k, t, rest), f)| (k, t, rest * f)).collect();
        let Some(table) = solve_distribution(sites, settings, prepared, &regressors, &scale, &prior) else { break };
        ior = golden_section(
            |n| {
                fit.evaluations += 1;
                evaluate(&terms, settings, prepared, pairs, &shape_of(&table, n)).0
            },
            IOR_RANGE.0,
            IOR_RANGE.1,
            1e-3,
        );
        let (objective, new_scale) = evaluate(&terms, settings, prepared, pairs, &shape_of(&table, ior));
        if !(objective < best.0) {
            break;
        }
        scale = new_scale.clone();
        best = (objective, new_scale, table, ior);
    }
    if !best.2.is_empty() {
        (fit.objective, fit.scale, fit.distribution, fit.ior) = best;
    }
}

/// The distribution's nodes for fixed per-pair scales (None if the system cannot be solved).
fn solve_distribution(
    sites: &[Site],
    settings: &[SettingSamples],
    prepared: &[Prepared],
    hats: &[(usize, f64, f64)],
    scale: &[f64],
    prior: &[f64],
) -> Option<Vec<f64>> {
    let nodes = prior.len();
    let per_setting: Vec<(Vec<f64>, Vec<f64>)> = settings
        .par_iter()
        .zip(prepared)
        .map(|(setting, prepared)| {
            let s = scale[setting.pair];
            // ΨᵀWΨ, ΨᵀWX, ΨᵀWv for Ψ the hat regressors times the scale, X the local base.
            let mut psi_psi = vec![0.0; nodes * nodes];
            let mut psi_x = vec![[0.0f64; 3]; nodes];
            let mut psi_v = vec![0.0; nodes];
            for &(site, v, w) in &setting.samples {
                let (k, t, rest) = hats[site as usize];
                let x = base_terms(&sites[site as usize]);
                let entries = [(k, (1.0 - t) * rest * s), (k + 1, t * rest * s)];
                for &(a, pa) in &entries {
                    psi_v[a] += w * pa * v;
                    for c in 0..3 {
                        psi_x[a][c] += w * pa * x[c];
                    }
                    for &(b, pb) in &entries {
                        psi_psi[a * nodes + b] += w * pa * pb;
                    }
                }
            }
            // Eliminate the base: A = ΨᵀWΨ − ΨᵀWX B⁻¹ XᵀWΨ, r = ΨᵀWv − ΨᵀWX B⁻¹ XᵀWv.
            let solved: Vec<[f64; 3]> = psi_x.iter().map(|row| solve3(prepared.base, *row)).collect();
            for a in 0..nodes {
                psi_v[a] -= dot3(psi_x[a], prepared.solve_rhs);
                for b in 0..nodes {
                    psi_psi[a * nodes + b] -= dot3(psi_x[a], solved[b]);
                }
            }
            (psi_psi, psi_v)
        })
        .collect();
    let mut a = vec![0.0; nodes * nodes];
    let mut r = vec![0.0; nodes];
    for (psi_psi, psi_v) in &per_setting {
        a.iter_mut().zip(psi_psi).for_each(|(x, y)| *x += y);
        r.iter_mut().zip(psi_v).for_each(|(x, y)| *x += y);
    }
    // The pull towards GGX: 10⁻⁸ of a node's average information, enough to keep nodes no
    // sample reaches at GGX's values. (Stronger pulls, 10⁻⁵ to 10⁻³, did not bring a sparsely
    // sampled peak closer and spoilt a non-GGX lobe: 14 % → 22–57 % off.)
    let mean_information = (0..nodes).map(|k| a[k * nodes + k]).sum::<f64>() / nodes as f64;
    if !(mean_information > 0.0) {
        return None;
    }
    let pull = 1e-8 * mean_information;
    for k in 0..nodes {
        a[k * nodes + k] += pull;
        r[k] += pull * prior[k];
    }
    let table = solve_dense(a, r, nodes);
    table.iter().all(|v| v.is_finite()).then_some(table)
}

/// x with A x = b (A n×n, row-major) by Gaussian elimination with partial pivoting; a zero
/// pivot leaves its unknown at 0. Hand-written for the same reason as `solve3`.
fn solve_dense(mut a: Vec<f64>, mut b: Vec<f64>, n: usize) -> Vec<f64> {
    for col in 0..n {
        let pivot = (col..n).max_by(|&x, &y| a[x * n + col].abs().total_cmp(&a[y * n + col].abs())).unwrap();
        if pivot != col {
            for c in 0..n {
                a.swap(col * n + c, pivot * n + c);
            }
            b.swap(col, pivot);
        }
        let p = a[col * n + col];
        if p.abs() < f64::MIN_POSITIVE {
            continue;
        }
        for r in col + 1..n {
            let f = a[r * n + col] / p;
            if f == 0.0 {
                continue;
            }
            for c in col..n {
                a[r * n + c] -= f * a[col * n + c];
            }
            b[r] -= f * b[col];
        }
    }
    let mut x = vec![0.0; n];
    for r in (0..n).rev() {
        let p = a[r * n + r];
        if p.abs() < f64::MIN_POSITIVE {
            continue;
        }
        let sum: f64 = (r + 1..n).map(|c| a[r * n + c] * x[c]).sum();
        x[r] = (b[r] - sum) / p;
    }
    x
}

/// The weighted residual sum of squares of the best weights and bases for one lobe shape, and
/// those weights per pair.
fn evaluate(
    terms: &[[f64; 3]],
    settings: &[SettingSamples],
    prepared: &[Prepared],
    pairs: usize,
    shape: &[f64],
) -> (f64, Vec<f64>) {
    let reduced = reduce(terms, settings, prepared, shape);
    let mut per_pair = vec![Reduced::default(); pairs];
    for (setting, r) in settings.iter().zip(&reduced) {
        let p = &mut per_pair[setting.pair];
        p.ll += r.ll;
        p.lv += r.lv;
        p.vv += r.vv;
    }
    let mut total = 0.0;
    let scale = per_pair
        .iter()
        .map(|p| {
            let s = if p.ll > 0.0 { p.lv / p.ll } else { 0.0 };
            total += p.vv - s * p.lv;
            s
        })
        .collect();
    (total, scale)
}

/// What of a setting's normal equations does not depend on the lobe's shape: the local base's
/// 3×3 matrix, its right-hand side and solution, and the data's energy once the base is fitted.
#[derive(Debug, Clone, Copy)]
struct Prepared {
    base: [[f64; 3]; 3],
    solve_rhs: [f64; 3],
    vv: f64,
}

/// The local base's regressors at a site: 1, θ_h², θ_h² cos 2φ_d.
fn base_terms(site: &Site) -> [f64; 3] {
    let t2 = site.theta_h * site.theta_h;
    [1.0, t2, t2 * site.cos_2phi_d]
}

/// Every site's base regressors, for the loops run once per evaluation: gathered from this
/// table (24 bytes a site) rather than from the sites (80 bytes), they cost less.
fn base_terms_of(sites: &[Site]) -> Vec<[f64; 3]> {
    sites.par_iter().map(base_terms).collect()
}

fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Every setting's base part, once per fit.
fn prepare(sites: &[Site], settings: &[SettingSamples]) -> Vec<Prepared> {
    settings
        .par_iter()
        .map(|setting| {
            let (mut base, mut rhs, mut vv) = ([[0.0f64; 3]; 3], [0.0f64; 3], 0.0);
            for &(site, v, w) in &setting.samples {
                let x = base_terms(&sites[site as usize]);
                for a in 0..3 {
                    rhs[a] += w * x[a] * v;
                    for b in 0..3 {
                        base[a][b] += w * x[a] * x[b];
                    }
                }
                vv += w * v * v;
            }
            let solve_rhs = solve3(base, rhs);
            Prepared { base, solve_rhs, vv: (vv - dot3(rhs, solve_rhs)).max(0.0) }
        })
        .collect()
}

/// Every setting's normal-equation terms for the lobe after its local base is eliminated (the
/// Schur complement of the base in the normal equations of [L, base] against v).
fn reduce(terms: &[[f64; 3]], settings: &[SettingSamples], prepared: &[Prepared], shape: &[f64]) -> Vec<Reduced> {
    settings
        .par_iter()
        .zip(prepared)
        .map(|(setting, prepared)| {
            let (mut ll, mut lv, mut cross) = (0.0, 0.0, [0.0f64; 3]);
            for &(site, v, w) in &setting.samples {
                let (l, x) = (shape[site as usize], terms[site as usize]);
                ll += w * l * l;
                lv += w * l * v;
                for a in 0..3 {
                    cross[a] += w * l * x[a];
                }
            }
            Reduced {
                ll: (ll - dot3(cross, solve3(prepared.base, cross))).max(0.0),
                lv: lv - dot3(cross, prepared.solve_rhs),
                vv: prepared.vv,
            }
        })
        .collect()
}

/// x with A x = b for a symmetric positive semi-definite 3×3 A, by Gaussian elimination with
/// partial pivoting on A + εI (a setting whose few samples share one θ_h leaves A singular; the
/// ridge makes its base the minimum-norm one instead of NaN). Hand-written: three unknowns do
/// not warrant a matrix library's set-up.
fn solve3(a: [[f64; 3]; 3], b: [f64; 3]) -> [f64; 3] {
    let ridge = 1e-12 * (a[0][0] + a[1][1] + a[2][2]).max(f64::MIN_POSITIVE);
    let mut m = [[0.0; 4]; 3];
    for r in 0..3 {
        for c in 0..3 {
            m[r][c] = a[r][c] + if r == c { ridge } else { 0.0 };
        }
        m[r][3] = b[r];
    }
    for col in 0..3 {
        let pivot = (col..3).max_by(|&x, &y| m[x][col].abs().total_cmp(&m[y][col].abs())).unwrap();
        m.swap(col, pivot);
        if m[col][col].abs() < f64::MIN_POSITIVE {
            continue;
        }
        let (upper, lower) = m.split_at_mut(col + 1);
        let pivot_row = &upper[col];
        for row in lower {
            let f = row[col] / pivot_row[col];
            for (x, &p) in row[col..].iter_mut().zip(&pivot_row[col..]) {
                *x -= f * p;
            }
        }
    }
    let mut x = [0.0; 3];
    for r in (0..3).rev() {
        if m[r][r].abs() < f64::MIN_POSITIVE {
            continue;
        }
        let sum: f64 = (r + 1..3).map(|c| m[r][c] * x[c]).sum();
        x[r] = (m[r][3] - sum) / m[r][r];
    }
    x
}

/// The minimum of a unimodal function on [a, b], to a bracket of `tolerance`.
fn golden_section(mut f: impl FnMut(f64) -> f64, mut a: f64, mut b: f64, tolerance: f64) -> f64 {
    let ratio = (5f64.sqrt() - 1.0) / 2.0;
    let mut c = b - ratio * (b - a);
    let mut d = a + ratio * (b - a);
    let (mut fc, mut fd) = (f(c), f(d));
    while b - a > tolerance {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - ratio * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + ratio * (b - a);
            fd = f(d);
        }
    }
    (a + b) / 2.0
}

/// The site of a direction pair if its half vector is within the fit region.
pub fn site(wi: Vec3, wo: Vec3) -> Option<Site> {
    if wi[2] <= 0.0 || wo[2] <= 0.0 {
        return None;
    }
    let [theta_h, _, phi_d] = super::binning::Parameterization::Rusinkiewicz.coordinates(wi, wo);
    let theta_h = theta_h * theta_h * std::f64::consts::FRAC_PI_2;
    if theta_h >= FIT_REGION_DEG.to_radians() {
        return None;
    }
    let h = normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
    Some(Site {
        wi,
        wo,
        theta_h,
        cos_2phi_d: (2.0 * std::f64::consts::PI * phi_d).cos(),
        cos_h: h[2],
        cos_d: dot(wi, h),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::geometry::Setup;
    use rand::{Rng, SeedableRng};

    /// Sites and samples of a coated material seen by the rig at several turntable angles:
    /// scale · lobe + a smooth body term, with relative noise `noise`.
    fn rig_samples(coat: Coat, scales: &[f64], noise: f64) -> (Vec<Site>, Vec<SettingSamples>) {
        let setup = Setup::new(96, 96);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let mut sites = vec![];
        let mut settings = vec![];
        for angle in [10.0, 40.0, 70.0, 100.0, 130.0] {
            let first = sites.len();
            for sample in setup.pixels(angle).into_iter().flatten() {
                if let Some(s) = site(sample.wi, sample.wo) {
                    sites.push(s);
                }
            }
            for (pair, &scale) in scales.iter().enumerate() {
                let body = 0.05 + 0.02 * pair as f64;
                let samples = (first..sites.len())
                    .map(|k| {
                        let s = &sites[k];
                        // A reciprocal body term, as every physical reflection is.
                        let truth = scale * coat.specular(s.wi, s.wo) + body * (s.wi[2] * s.wo[2]).sqrt();
                        let sigma = noise * truth;
                        let v = truth + sigma * (rng.random::<f64>() - 0.5) * 12f64.sqrt();
                        (k as u32, v, if sigma > 0.0 { 1.0 / (sigma * sigma) } else { 1.0 })
                    })
                    .collect();
                settings.push(SettingSamples { pair, samples });
            }
        }
        (sites, settings)
    }

    #[test]
    fn a_known_ggx_lobe_is_recovered() {
        let truth = Coat { ior: 1.5, alpha: 0.03 };
        let scales = [1.0, 0.8, 1.1];
        let (sites, settings) = rig_samples(truth, &scales, 0.0);
        let fit = fit(&sites, &settings, scales.len()).unwrap();
        assert!((fit.alpha / truth.alpha - 1.0).abs() < 0.02, "{fit:?}");
        assert!((fit.ior - truth.ior).abs() < 0.05, "{fit:?}");
        for (s, t) in fit.scale.iter().zip(scales) {
            assert!((s / t - 1.0).abs() < 0.03, "{fit:?}");
        }
        assert!(fit.objective < 1e-3 * fit.objective_without_lobe, "{fit:?}");
    }

    #[test]
    fn a_noisy_rough_lobe_is_recovered_within_its_noise() {
        let truth = Coat { ior: 1.6, alpha: 0.15 };
        let (sites, settings) = rig_samples(truth, &[1.0], 0.01);
        let fit = fit(&sites, &settings, 1).unwrap();
        assert!((fit.alpha / truth.alpha - 1.0).abs() < 0.1, "{fit:?}");
        assert!((fit.scale[0] - 1.0).abs() < 0.15, "{fit:?}");
    }

    #[test]
    fn a_matte_material_gets_a_lobe_that_explains_nothing() {
        let (sites, settings) = rig_samples(Coat { ior: 1.5, alpha: 0.03 }, &[0.0, 0.0], 0.005);
        let fit = fit(&sites, &settings, 2).unwrap();
        // The lobe can only fit noise and the base's misfit: it leaves almost all the residual
        // of a base alone (measured: 95 %), and what it adds at its peak is a few per cent of
        // the body (measured: 6 %; a real coat's peak is 10–100× the body).
        assert!(fit.objective > 0.9 * fit.objective_without_lobe, "{fit:?}");
        let peak = fit.lobe(&[], 0).shape([0.0, 0.0, 1.0], [0.0, 0.0, 1.0]);
        for s in &fit.scale {
            assert!((s * peak).abs() < 0.1 * 0.05, "{fit:?}: peak {}", s * peak);
        }
    }

    #[test]
    fn nothing_to_fit_is_none_and_degenerate_settings_stay_finite() {
        assert!(fit(&[], &[], 1).is_none());
        let site = site([0.1, 0.0, 0.995], [-0.1, 0.0, 0.995]).unwrap();
        // One sample: the base's normal matrix is singular.
        let settings = vec![SettingSamples { pair: 0, samples: vec![(0, 2.0, 1.0)] }];
        let fit = fit(&[site], &settings, 1).unwrap();
        assert!(fit.alpha.is_finite() && fit.ior.is_finite() && fit.scale[0].is_finite(), "{fit:?}");
    }

    #[test]
    fn solve3_solves_and_survives_singular_systems() {
        let x = solve3([[4.0, 1.0, 0.0], [1.0, 3.0, 1.0], [0.0, 1.0, 2.0]], [1.0, 2.0, 3.0]);
        let residual = [4.0 * x[0] + x[1] - 1.0, x[0] + 3.0 * x[1] + x[2] - 2.0, x[1] + 2.0 * x[2] - 3.0];
        // The ridge (10⁻¹² of the trace) shifts the solution by about that much.
        assert!(residual.iter().all(|r| r.abs() < 1e-10), "{x:?}");
        let y = solve3([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [1.0, 1.0, 1.0]], [3.0, 3.0, 3.0]);
        assert!(y.iter().all(|v| v.is_finite()), "{y:?}");
    }
}
