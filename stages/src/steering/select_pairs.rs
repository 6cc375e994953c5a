//! `select_pairs`: which m wavelength pairs (rows of the PCA basis B) to measure at the sparse
//! angles, so that P, the selected rows, is as well conditioned as possible (Hullin et al. 2010,
//! Section 5.2). Three methods:
//! * `greedy_cond` — the paper's rule: start with the pair holding the largest entry of B, then
//!   repeatedly add the pair that brings cond(P) closest to 1;
//! * `qdeim` — pivoted QR of Bᵀ (Drmač & Gugercin 2016), which bounds ‖P⁺‖; past k pairs it
//!   continues greedily on σ_min;
//! * `max_sigma_min` — repeatedly add the pair that maximises σ_min(P).
//!
//! Each rule speaks only while P has fewer rows than the basis has components: with m ≥ k the
//! rows span the basis and cond(P) (for k = 1 it is 1 for any P) no longer says which pair
//! helps. So ties within a rule go to the pair with the better signal-to-noise ratio ‖B_r‖²/σ_r²
//! (σ_r² the pair's noise variance, which `pca` records from the calibrated samples), and past
//! k every method adds the pair that most lowers the expected relative noise of the
//! reconstruction, Σ_r B_r (PᵀWP)⁻¹ B_rᵀ / s_r² over every pair r, with W = diag(1/σ²) and s_r
//! the pair's RMS level (a weighted A-optimal design: each pair's error against its own level,
//! as per-pair PSNR judges it; levels under 10⁻³ of the brightest count at that floor, so that
//! pairs holding only noise do not steer the choice). A pair whose crosstalk leak
//! calibration cannot remove at a sparse angle (`leak_without_diagonal`: 380 → 400 nm, whose
//! band has no diagonal pair) is taken only when the others are not enough. `selection.json` says why each
//! pair was taken. `fluorescence_anchors` = a takes first the a far-fluorescence pairs with the
//! best signal-to-noise ratio of their own level: on a coated sample whose fluorescence is weak,
//! the paper's rule leans on two diagonal pairs, which a highlight makes decide every
//! fluorescent pair (README "Anchoring the fluorescence").

use crate::acquisition::capture::PairList;
use crate::acquisition::spectra::{Excitation, Pair};
use crate::schema::basis::PcaInfo;
use serde::{Deserialize, Serialize};
use stage_api::{Artifact, Context, Inputs, Outputs, ParamError, Params, Port, StageError, StageKind};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    #[default]
    GreedyCond,
    Qdeim,
    MaxSigmaMin,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SelectParams {
    /// m, the number of pairs to measure at each sparse angle.
    pub pairs: usize,
    pub method: Method,
    /// Pairs the setup cannot measure (e.g. an LED or a filter band that is missing): [λ_i, λ_o].
    pub unavailable: Vec<[f64; 2]>,
    /// Take first this many far-fluorescence pairs (emission more than two bands above the
    /// excitation: no reflection, no highlight, no crosstalk leak), those with the best
    /// signal-to-noise ratio of their own level, then continue by the method (`greedy_cond`
    /// and `max_sigma_min`; `qdeim` pivots on its own). README "Pair selection" says when it pays.
    pub fluorescence_anchors: usize,
}

impl Default for SelectParams {
    fn default() -> Self {
        SelectParams { pairs: 5, method: Method::GreedyCond, unavailable: vec![], fluorescence_anchors: 0 }
    }
}

impl Params for SelectParams {
    fn validate(&self) -> Result<(), ParamError> {
        if !(1..=170).contains(&self.pairs) {
            return Err(ParamError::new("pairs", "between 1 and 170"));
        }
        if self.fluorescence_anchors > self.pairs {
            return Err(ParamError::new("fluorescence_anchors", format!("at most `pairs` ({})", self.pairs)));
        }
        if self.fluorescence_anchors > 0 && self.method == Method::Qdeim {
            return Err(ParamError::new(
                "fluorescence_anchors",
                "qdeim chooses every pair by its pivots: use greedy_cond or max_sigma_min with anchors, or 0",
            ));
        }
        Ok(())
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Step {
    pub pair: Pair,
    /// cond(P) and ‖P⁺‖₂ = 1/σ_min(P) with the pairs chosen so far.
    pub cond: f64,
    pub pinv_norm: f64,
    /// ‖B_r‖²/σ_r² of this pair: what one measurement of it tells about the coefficients.
    pub snr: f64,
    /// Σ_r B_r (PᵀWP)⁻¹ B_rᵀ / s_r² with the pairs chosen so far (null while they do not
    /// determine the k coefficients).
    pub expected_relative_noise: f64,
    /// Why it was taken: the method's rule, a tie the rule left broken by signal-to-noise, or
    /// the least expected relative noise past k.
    pub reason: Reason,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    LargestEntry,
    FluorescenceAnchor,
    Method,
    TieBySignalToNoise,
    LeastRelativeNoise,
}

/// Scores within this relative distance are a tie.
const TIE: f64 = 1e-9;

pub struct SelectPairs;

impl StageKind for SelectPairs {
    const KIND: &'static str = "select_pairs";
    const VERSION: u32 = 3;
    const DESCRIPTION: &'static str = "Chooses the wavelength pairs to measure at sparse angles from a PCA basis.";
    type Params = SelectParams;

    fn inputs() -> Vec<Port> {
        vec![Port::new("basis", "basis", "the PCA basis (from pca)")]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(
            "pairs",
            "pairs",
            "pairs.json (the ordered pairs, the input of a sparse capture), selection.json (cond and ‖P⁺‖ per step)",
        )]
    }

    fn run(params: &SelectParams, inputs: &Inputs, _ctx: &dyn Context) -> Result<Outputs, StageError> {
        let artifact = inputs.get("basis")?;
        let info: PcaInfo = artifact.json("pca.json")?;
        let basis = artifact.npy::<f64>("basis.npy")?;
        let (rows, k) = (basis.shape[0], basis.shape[1]);
        if info.pairs.len() != rows {
            return Err(StageError::Input {
                port: "basis".into(),
                message: format!("pca.json lists {} pairs, basis.npy has {rows} rows", info.pairs.len()),
            });
        }
        let noise_known = info.noise_variance.len() == rows && info.noise_variance.iter().all(|v| *v > 0.0);
        let levels_known = info.signal_rms.len() == rows && info.signal_rms.iter().any(|v| *v > 0.0);
        let design = Design::new(
            &basis.data,
            k,
            if noise_known { info.noise_variance.clone() } else { vec![1.0; rows] },
            if levels_known { &info.signal_rms } else { &[] },
        );
        let measurable: Vec<usize> = (0..rows)
            .filter(|&r| {
                !params
                    .unavailable
                    .iter()
                    .any(|&[e, o]| info.pairs[r].excitation == Excitation::Band(e) && info.pairs[r].emission == o)
            })
            .collect();
        if measurable.len() < params.pairs {
            return Err(StageError::Input {
                port: "basis".into(),
                message: format!(
                    "only {} measurable pairs, {} asked for: lower `pairs` or shorten `unavailable`",
                    measurable.len(),
                    params.pairs
                ),
            });
        }
        let leaks = |r: usize| info.leak_without_diagonal.get(r).copied().unwrap_or(false);
        let clean: Vec<usize> = measurable.iter().copied().filter(|&r| !leaks(r)).collect();
        // Pairs with an uncorrectable leak only when the others are too few.
        let candidates = if clean.len() >= params.pairs { clean } else { measurable.clone() };
        let avoided: Vec<Pair> =
            measurable.iter().filter(|r| !candidates.contains(r)).map(|&r| info.pairs[r]).collect();
        let level_snr = |r: usize| info.signal_rms.get(r).map_or(0.0, |level| level * level / design.noise[r]);
        let mut clearest_far: Vec<usize> =
            candidates.iter().copied().filter(|&r| info.pairs[r].is_far_fluorescence()).collect();
        clearest_far.sort_by(|&a, &b| level_snr(b).total_cmp(&level_snr(a)).then(a.cmp(&b)));
        let anchors: Vec<(usize, Reason)> =
            clearest_far.iter().take(params.fluorescence_anchors).map(|&r| (r, Reason::FluorescenceAnchor)).collect();
        if anchors.len() < params.fluorescence_anchors {
            return Err(StageError::Input {
                port: "basis".into(),
                message: format!(
                    "fluorescence_anchors = {} but only {} far-fluorescence pairs can be measured: lower it",
                    params.fluorescence_anchors,
                    anchors.len()
                ),
            });
        }
        let chosen = match params.method {
            Method::GreedyCond => {
                let first = if anchors.is_empty() { first_by_largest_entry(&design, &candidates) } else { anchors };
                greedy(&design, &candidates, params.pairs, first, |s| -condition(s))
            }
            Method::MaxSigmaMin => greedy(&design, &candidates, params.pairs, anchors, |s| sigma_range(s).1),
            Method::Qdeim => qdeim(&design, &candidates, params.pairs),
        };
        let steps: Vec<Step> = chosen
            .iter()
            .enumerate()
            .map(|(n, &(r, reason))| {
                let selected: Vec<usize> = chosen[..=n].iter().map(|c| c.0).collect();
                let rows: Vec<&[f64]> = selected.iter().map(|&r| design.row(r)).collect();
                let (max, min) = sigma_range(&rows);
                Step {
                    pair: info.pairs[r],
                    cond: max / min,
                    pinv_norm: 1.0 / min,
                    snr: design.snr(r),
                    expected_relative_noise: design.relative_noise(&selected),
                    reason,
                }
            })
            .collect();
        let last = steps.last().expect("at least one pair");
        let (cond, pinv, relative_noise) = (last.cond, last.pinv_norm, last.expected_relative_noise);
        let list = PairList { pairs: steps.iter().map(|s| s.pair).collect() };
        let record = serde_json::json!({
            "method": params.method,
            "components": k,
            "noise": if noise_known { "the pairs' noise variance from pca.json" } else { "unknown (pca.json has none): uniform" },
            "levels": if levels_known { "the pairs' RMS from pca.json" } else { "unknown (pca.json has none): uniform" },
            "avoided_for_uncorrectable_leak": avoided,
            "steps": steps,
        });
        let artifact = Artifact::new("pairs").with_json("pairs.json", &list).with_json("selection.json", &record);
        Ok(Outputs::default()
            .with("pairs", artifact)
            .metric("cond_p", cond)
            .metric("pinv_norm", pinv)
            .metric("expected_relative_noise", relative_noise)
            .metric("uncorrectable_leak_pairs_chosen", chosen.iter().filter(|c| leaks(c.0)).count() as f64)
            .metric("components", k as f64))
    }
}

/// The basis rows, each pair's noise and the weight of its error: what a selection is judged on.
struct Design<'a> {
    basis: &'a [f64],
    k: usize,
    noise: Vec<f64>,
    /// Σ_r B_rᵀ B_r / s_r² (k × k): how the coefficients' errors reach the pairs, each
    /// against its level.
    output: faer::Mat<f64>,
}

impl<'a> Design<'a> {
    /// `levels` empty: every pair's error counts alike (then `output` = BᵀB = I).
    fn new(basis: &'a [f64], k: usize, noise: Vec<f64>, levels: &[f64]) -> Design<'a> {
        let rows = noise.len();
        let top = levels.iter().copied().fold(0.0, f64::max);
        let weight = |r: usize| match levels.get(r) {
            Some(&level) => 1.0 / level.max(crate::accuracy::SIGNAL_FLOOR * top).powi(2),
            None => 1.0,
        };
        let output = weighted_gram(k, (0..rows).map(|r| (&basis[r * k..(r + 1) * k], weight(r))));
        Design { basis, k, noise, output }
    }

    fn row(&self, r: usize) -> &[f64] {
        &self.basis[r * self.k..(r + 1) * self.k]
    }

    /// ‖B_r‖²/σ_r².
    fn snr(&self, r: usize) -> f64 {
        self.row(r).iter().map(|x| x * x).sum::<f64>() / self.noise[r]
    }

    /// Of these rows, the one with the best signal-to-noise ratio (the earlier on a tie).
    fn clearest(&self, rows: impl IntoIterator<Item = usize>) -> Option<usize> {
        rows.into_iter().max_by(|&a, &b| self.snr(a).total_cmp(&self.snr(b)).then(b.cmp(&a)))
    }

    /// trace((PᵀWP)⁻¹ · output): the reconstruction's noise variance summed over every pair,
    /// each relative to its level; ∞ when these pairs do not determine the coefficients.
    fn relative_noise(&self, selected: &[usize]) -> f64 {
        crate::linalg::deterministic();
        let k = self.k;
        let information = weighted_gram(k, selected.iter().map(|&r| (self.row(r), 1.0 / self.noise[r])));
        let Ok(eigen) = information.self_adjoint_eigen(faer::Side::Lower) else { return f64::INFINITY };
        let values: Vec<f64> = (0..k).map(|j| eigen.S()[j]).collect();
        let largest = values.iter().copied().fold(0.0, f64::max);
        if values.iter().any(|&e| e <= largest * 1e-14) {
            return f64::INFINITY;
        }
        // (PᵀWP)⁻¹ = Σ_j u_j u_jᵀ / e_j, so the trace is Σ_j u_jᵀ·output·u_j / e_j.
        let u = eigen.U();
        (0..k)
            .map(|j| {
                let quadratic: f64 = (0..k)
                    .flat_map(|a| (0..k).map(move |b| (a, b)))
                    .map(|(a, b)| u[(a, j)] * self.output[(a, b)] * u[(b, j)])
                    .sum();
                quadratic / values[j]
            })
            .sum()
    }
}

/// Σ w·rowᵀrow over the weighted rows (k × k).
fn weighted_gram<'r>(k: usize, rows: impl Iterator<Item = (&'r [f64], f64)>) -> faer::Mat<f64> {
    let mut gram = faer::Mat::<f64>::zeros(k, k);
    for (row, weight) in rows {
        for a in 0..k {
            for b in 0..k {
                gram[(a, b)] += weight * row[a] * row[b];
            }
        }
    }
    gram
}

/// (σ_max, σ_min) of the selected rows (σ_min over min(m, k) values; 0 if rank-deficient).
fn sigma_range(rows: &[&[f64]]) -> (f64, f64) {
    let k = rows[0].len();
    crate::linalg::deterministic();
    let m = faer::Mat::<f64>::from_fn(rows.len(), k, |i, j| rows[i][j]);
    let s = m.singular_values().unwrap_or_default();
    let max = s.iter().copied().fold(0.0, f64::max);
    let min = s.iter().copied().fold(f64::INFINITY, f64::min);
    (max, if min.is_finite() { min } else { 0.0 })
}

fn condition(rows: &[&[f64]]) -> f64 {
    let (max, min) = sigma_range(rows);
    if min > 0.0 {
        max / min
    } else {
        f64::INFINITY
    }
}

fn first_by_largest_entry(design: &Design, candidates: &[usize]) -> Vec<(usize, Reason)> {
    let largest = |r: usize| design.row(r).iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let top = candidates.iter().map(|&r| largest(r)).fold(0.0, f64::max);
    let best = design
        .clearest(candidates.iter().copied().filter(|&r| ties(largest(r), top)))
        .expect("candidates are not empty");
    vec![(best, Reason::LargestEntry)]
}

/// Adds, one at a time, the candidate with the highest score until `m` are chosen, or past k
/// the one with the least expected relative noise; ties go to the better signal-to-noise ratio, then
/// to the earlier pair, so the result is deterministic.
fn greedy(
    design: &Design,
    candidates: &[usize],
    m: usize,
    mut chosen: Vec<(usize, Reason)>,
    score: impl Fn(&[&[f64]]) -> f64,
) -> Vec<(usize, Reason)> {
    while chosen.len() < m {
        let past_k = chosen.len() >= design.k;
        let scored: Vec<(usize, f64)> = candidates
            .iter()
            .copied()
            .filter(|c| !chosen.iter().any(|x| x.0 == *c))
            .map(|c| {
                let value = if past_k {
                    let mut selected: Vec<usize> = chosen.iter().map(|x| x.0).collect();
                    selected.push(c);
                    -design.relative_noise(&selected)
                } else {
                    let mut rows: Vec<&[f64]> = chosen.iter().map(|x| design.row(x.0)).collect();
                    rows.push(design.row(c));
                    score(&rows)
                };
                (c, if value.is_nan() { f64::NEG_INFINITY } else { value })
            })
            .collect();
        let best = scored.iter().map(|s| s.1).fold(f64::NEG_INFINITY, f64::max);
        let tied: Vec<usize> = scored.iter().filter(|s| ties(s.1, best)).map(|s| s.0).collect();
        let pick = design.clearest(tied.iter().copied()).expect("enough candidates");
        let reason = match (past_k, tied.len() > 1) {
            (true, _) => Reason::LeastRelativeNoise,
            (false, true) => Reason::TieBySignalToNoise,
            (false, false) => Reason::Method,
        };
        chosen.push((pick, reason));
    }
    chosen
}

/// Equal within [`TIE`] (relative), or both −∞.
fn ties(value: f64, best: f64) -> bool {
    value == best || (value - best).abs() <= TIE * best.abs().max(value.abs())
}

/// Pivoted QR (modified Gram–Schmidt with column pivoting) on Bᵀ: the first min(m, k) pivots;
/// beyond k the residuals vanish, so the rest is chosen by the expected relative noise.
fn qdeim(design: &Design, candidates: &[usize], m: usize) -> Vec<(usize, Reason)> {
    let k = design.k;
    let mut residual: Vec<Vec<f64>> = candidates.iter().map(|&c| design.row(c).to_vec()).collect();
    let mut chosen = vec![];
    for _ in 0..m.min(k) {
        let norms: Vec<(usize, f64)> = residual
            .iter()
            .enumerate()
            .filter(|(i, _)| !chosen.iter().any(|c: &(usize, Reason)| c.0 == candidates[*i]))
            .map(|(i, v)| (i, v.iter().map(|x| x * x).sum::<f64>().sqrt()))
            .collect();
        let norm = norms.iter().map(|n| n.1).fold(0.0, f64::max);
        if norm <= 1e-14 {
            break;
        }
        let tied: Vec<usize> = norms.iter().filter(|n| ties(n.1, norm)).map(|n| n.0).collect();
        // Candidates are in row order, so the earlier row is the earlier candidate.
        let row = design.clearest(tied.iter().map(|&i| candidates[i])).expect("a largest residual");
        let best = candidates.iter().position(|&c| c == row).expect("a candidate");
        let reason = if tied.len() > 1 { Reason::TieBySignalToNoise } else { Reason::Method };
        chosen.push((candidates[best], reason));
        let norm = norms.iter().find(|n| n.0 == best).expect("listed").1;
        let q: Vec<f64> = residual[best].iter().map(|x| x / norm).collect();
        for v in residual.iter_mut() {
            let projection: f64 = v.iter().zip(&q).map(|(a, b)| a * b).sum();
            for (x, qx) in v.iter_mut().zip(&q) {
                *x -= projection * qx;
            }
        }
    }
    greedy(design, candidates, m, chosen, |s| sigma_range(s).1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::spectra;
    use stage_api::npy::Array;
    use stage_api::TestContext;

    /// Six "pairs", two components: row 3 duplicates row 0, row 4 nearly so.
    const SIX: [f64; 12] = [1.0, 0.0, 0.6, 0.8, 0.0, 0.3, 1.0, 0.0, 1.0, 1e-13, 0.5, -0.5];

    fn design<'a>(basis: &'a [f64], k: usize, noise: &[f64]) -> Design<'a> {
        Design::new(basis, k, noise.to_vec(), &[])
    }

    fn pairs_of(chosen: &[(usize, Reason)]) -> Vec<usize> {
        chosen.iter().map(|c| c.0).collect()
    }

    #[test]
    fn every_method_avoids_duplicates_and_near_duplicates() {
        let d = design(&SIX, 2, &[1.0; 6]);
        let candidates: Vec<usize> = (0..6).collect();
        for chosen in [
            greedy(&d, &candidates, 2, first_by_largest_entry(&d, &candidates), |s| -condition(s)),
            greedy(&d, &candidates, 2, vec![], |s| sigma_range(s).1),
            qdeim(&d, &candidates, 2),
        ] {
            let chosen = pairs_of(&chosen);
            let rows: Vec<&[f64]> = chosen.iter().map(|&r| d.row(r)).collect();
            assert!(condition(&rows) < 3.0, "{chosen:?}: cond {}", condition(&rows));
            assert!(!(chosen.contains(&0) && (chosen.contains(&3) || chosen.contains(&4))), "{chosen:?}");
        }
    }

    #[test]
    fn a_nearly_singular_selection_reports_its_condition() {
        let rows: Vec<&[f64]> = vec![&[1.0, 0.0], &[1.0, 1e-13]];
        assert!(condition(&rows) > 1e12);
        let (_, min) = sigma_range(&rows);
        assert!(1.0 / min > 1e12, "‖P⁺‖ shows it too");
        let d = design(&SIX, 2, &[1.0; 6]);
        assert!(d.relative_noise(&[0, 4]).is_infinite() && d.relative_noise(&[0]).is_infinite());
    }

    #[test]
    fn more_pairs_than_components_and_fewer() {
        let d = design(&SIX, 2, &[1.0; 6]);
        let candidates: Vec<usize> = (0..6).collect();
        assert_eq!(qdeim(&d, &candidates, 4).len(), 4);
        let one = pairs_of(&qdeim(&d, &candidates, 1));
        assert_eq!(one.len(), 1);
        assert!(one[0] == 0 || one[0] == 1 || one[0] == 3, "the largest row first: {one:?}");
    }

    /// With one component every P has cond 1: the rule says nothing, and list order used to
    /// decide. A-optimal design for k = 1 has a closed form: trace((PᵀWP)⁻¹) = 1/Σ b²/σ², so
    /// the pairs come in order of falling b²/σ².
    #[test]
    fn past_k_the_pairs_with_the_best_signal_to_noise_are_taken() {
        let basis = [1.0, 1.0, 0.5, 0.9, 0.2];
        let noise = [4.0, 1.0, 1.0, 1.0, 0.01];
        // b²/σ²: 0.25, 1, 0.25, 0.81, 4.
        let d = design(&basis, 1, &noise);
        let candidates: Vec<usize> = (0..5).collect();
        for method in [Method::GreedyCond, Method::MaxSigmaMin, Method::Qdeim] {
            let chosen = match method {
                Method::GreedyCond => {
                    greedy(&d, &candidates, 4, first_by_largest_entry(&d, &candidates), |s| -condition(s))
                }
                Method::MaxSigmaMin => greedy(&d, &candidates, 4, vec![], |s| sigma_range(s).1),
                Method::Qdeim => qdeim(&d, &candidates, 4),
            };
            let order = pairs_of(&chosen);
            // The first pair is each method's own (the largest entry: 1.0 in rows 0 and 1, the
            // quieter row 1 wins the tie); after it, signal-to-noise decides.
            assert_eq!(order[0], 1, "{method:?}: {order:?}");
            let rest: Vec<usize> = order[1..].to_vec();
            let mut expected: Vec<usize> = vec![4, 3, 0, 2];
            expected.retain(|r| order[0] != *r);
            assert_eq!(rest, expected[..3], "{method:?}");
            assert!(chosen[1..].iter().all(|c| c.1 == Reason::LeastRelativeNoise));
            // Σ_r b_r² (every pair alike) over the information of the four chosen.
            let noise = d.relative_noise(&order);
            let expected = (1.0 + 1.0 + 0.25 + 0.81 + 0.04) / (1.0 + 4.0 + 0.81 + 0.25);
            assert!((noise - expected).abs() < 1e-12, "{noise} vs {expected}");
        }
    }

    /// The relative noise against the explicit 2 × 2 inverse, with levels that differ.
    #[test]
    fn the_relative_noise_is_the_weighted_trace_of_the_inverse_information() {
        let (noise, levels) = ([1.0, 2.0, 0.5, 1.0, 3.0, 1.0], [1.0, 0.1, 2.0, 1.0, 0.5, 1e-9]);
        let d = Design::new(&SIX, 2, noise.to_vec(), &levels);
        let selected = [0, 1, 5];
        let (mut a, mut b, mut c) = (0.0, 0.0, 0.0);
        for &r in &selected {
            let row = &SIX[2 * r..2 * r + 2];
            (a, b, c) =
                (a + row[0] * row[0] / noise[r], b + row[0] * row[1] / noise[r], c + row[1] * row[1] / noise[r]);
        }
        let det = a * c - b * b;
        let inverse = [[c / det, -b / det], [-b / det, a / det]];
        let expected: f64 = (0..6)
            .map(|r| {
                let row = &SIX[2 * r..2 * r + 2];
                // Levels under 10⁻³ of the brightest (2.0) count at that floor.
                let level = f64::max(levels[r], 2e-3);
                let quadratic: f64 = (0..2)
                    .flat_map(|i| (0..2).map(move |j| (i, j)))
                    .map(|(i, j)| row[i] * inverse[i][j] * row[j])
                    .sum();
                quadratic / (level * level)
            })
            .sum();
        let got = d.relative_noise(&selected);
        assert!((got / expected - 1.0).abs() < 1e-10, "{got} vs {expected}");
    }

    fn basis_artifact(k: usize, leak_without_diagonal: Vec<bool>, noise_variance: Vec<f64>) -> Artifact {
        let pairs = spectra::all_pairs();
        let n = pairs.len();
        // Row r of a fixed, full-rank pattern; every row the same size, so only noise and the
        // leak flags tell the pairs apart past k.
        let rows: Vec<f64> =
            (0..n * k).map(|i| ((i / k) as f64 * 0.37 + (i % k) as f64 * 1.9).sin().signum()).collect();
        let info = PcaInfo {
            pairs,
            saturated: false,
            components: k,
            rows: 100,
            material: None,
            leak_coefficient: vec![0.0; n],
            decomposition: "gram".into(),
            noise_variance,
            signal_rms: vec![],
            leak_without_diagonal,
        };
        Artifact::new("basis")
            .with_npy("mean.npy", &Array::new(vec![n], vec![0.0; n]))
            .with_npy("basis.npy", &Array::new(vec![n, k], rows))
            .with_json("pca.json", &info)
    }

    fn select(basis: Artifact, params: &SelectParams) -> Result<(Vec<Pair>, serde_json::Value), StageError> {
        let mut inputs = Inputs::default();
        inputs.artifacts.insert("basis".into(), basis);
        let outputs = SelectPairs::run(params, &inputs, &TestContext)?;
        let pairs = &outputs.artifacts["pairs"];
        Ok((pairs.json::<PairList>("pairs.json")?.pairs, pairs.json("selection.json")?))
    }

    #[test]
    fn far_fluorescence_anchors_are_taken_first_by_their_own_signal_to_noise() {
        let pairs = spectra::all_pairs();
        let n = pairs.len();
        let far = |p: &Pair| p.emission - p.excitation.wavelength() > 2.0 * spectra::BAND_WIDTH;
        // Levels: the diagonal bright, fluorescence dim, two far pairs clearer than the rest.
        let mut artifact = basis_artifact(2, vec![false; n], vec![1.0; n]);
        let mut info: PcaInfo = artifact.json("pca.json").unwrap();
        info.signal_rms =
            pairs.iter().map(|p| if p.emission == p.excitation.wavelength() { 10.0 } else { 0.1 }).collect();
        let at = |excitation: f64, emission: f64| {
            pairs.iter().position(|p| p.excitation.wavelength() == excitation && p.emission == emission).unwrap()
        };
        let (clear, clearer) = (at(380.0, 600.0), at(600.0, 700.0));
        info.signal_rms[clear] = 0.5;
        info.signal_rms[clearer] = 0.8;
        artifact = artifact.with_json("pca.json", &info);
        let params = SelectParams { pairs: 5, fluorescence_anchors: 2, ..SelectParams::default() };
        let (chosen, record) = select(artifact.clone(), &params).unwrap();
        assert_eq!(&chosen[..2], &[pairs[clearer], pairs[clear]], "{chosen:?}");
        let reasons: Vec<&str> =
            record["steps"].as_array().unwrap().iter().map(|s| s["reason"].as_str().unwrap()).collect();
        assert_eq!(&reasons[..2], &["fluorescence_anchor", "fluorescence_anchor"]);
        assert!(!reasons[2..].contains(&"fluorescence_anchor") && !reasons.contains(&"largest_entry"), "{reasons:?}");
        // Without anchors the paper's rule starts from the largest entry.
        let (_, plain) = select(artifact.clone(), &SelectParams::default()).unwrap();
        assert_eq!(plain["steps"][0]["reason"], "largest_entry");
        // More anchors than far pairs left measurable is an error naming the parameter.
        let unavailable: Vec<[f64; 2]> =
            pairs.iter().filter(|p| far(p)).skip(1).map(|p| [p.excitation.wavelength(), p.emission]).collect();
        let params = SelectParams { pairs: 5, fluorescence_anchors: 2, unavailable, ..SelectParams::default() };
        let message = select(artifact, &params).unwrap_err().to_string();
        assert!(message.contains("fluorescence_anchors = 2 but only 1"), "{message}");
        for bad in [
            SelectParams { pairs: 3, fluorescence_anchors: 4, ..SelectParams::default() },
            SelectParams { method: Method::Qdeim, fluorescence_anchors: 1, ..SelectParams::default() },
        ] {
            assert_eq!(bad.validate().unwrap_err().param, "fluorescence_anchors");
        }
    }

    #[test]
    fn a_pair_with_an_uncorrectable_leak_is_taken_only_when_the_others_run_out() {
        let n = spectra::all_pairs().len();
        // Every pair equally good except that the first (380 → 400 nm) is the quietest.
        let mut noise = vec![1.0; n];
        noise[0] = 0.01;
        let mut leaks = vec![false; n];
        leaks[0] = true;
        let params = SelectParams { pairs: 3, ..SelectParams::default() };
        let (pairs, record) = select(basis_artifact(1, vec![false; n], noise.clone()), &params).unwrap();
        assert_eq!(pairs[0], spectra::all_pairs()[0], "without the flag, the quietest pair is first: {pairs:?}");
        let (pairs, record_leaky) = select(basis_artifact(1, leaks.clone(), noise.clone()), &params).unwrap();
        assert!(!pairs.contains(&spectra::all_pairs()[0]), "{pairs:?}");
        assert_eq!(record_leaky["avoided_for_uncorrectable_leak"].as_array().unwrap().len(), 1);
        assert_eq!(record["avoided_for_uncorrectable_leak"].as_array().unwrap().len(), 0);
        // All but two pairs unavailable: the leaky one is needed, and taken.
        let unavailable: Vec<[f64; 2]> =
            spectra::all_pairs()[2..].iter().map(|p| [p.excitation.wavelength(), p.emission]).collect();
        let params = SelectParams { pairs: 2, unavailable, ..SelectParams::default() };
        let (pairs, _) = select(basis_artifact(1, leaks, noise), &params).unwrap();
        assert!(pairs.contains(&spectra::all_pairs()[0]), "{pairs:?}");
    }

    #[test]
    fn a_basis_without_noise_says_so_and_still_selects() {
        let n = spectra::all_pairs().len();
        let (pairs, record) = select(basis_artifact(2, vec![], vec![]), &SelectParams::default()).unwrap();
        assert_eq!(pairs.len(), 5);
        assert!(record["noise"].as_str().unwrap().starts_with("unknown"), "{record}");
        let (_, record) = select(basis_artifact(2, vec![false; n], vec![2.0; n]), &SelectParams::default()).unwrap();
        assert!(!record["noise"].as_str().unwrap().starts_with("unknown"));
    }
}
