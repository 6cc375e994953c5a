//! `select_pairs`: which m wavelength pairs (rows of the PCA basis B) to measure at the sparse
//! angles, so that P, the selected rows, is as well conditioned as possible (Hullin et al. 2010,
//! Section 5.2). Three methods:
//! * `greedy_cond` — the paper's rule: start with the pair holding the largest entry of B, then
//!   repeatedly add the pair that brings cond(P) closest to 1;
//! * `qdeim` — pivoted QR of Bᵀ (Drmač & Gugercin 2016), which bounds ‖P⁺‖; past k pairs it
//!   continues greedily on σ_min;
//! * `max_sigma_min` — repeatedly add the pair that maximises σ_min(P).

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
}

impl Default for SelectParams {
    fn default() -> Self {
        SelectParams { pairs: 5, method: Method::GreedyCond, unavailable: vec![] }
    }
}

impl Params for SelectParams {
    fn validate(&self) -> Result<(), ParamError> {
        if !(1..=170).contains(&self.pairs) {
            return Err(ParamError::new("pairs", "between 1 and 170"));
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
}

pub struct SelectPairs;

impl StageKind for SelectPairs {
    const KIND: &'static str = "select_pairs";
    const VERSION: u32 = 2;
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
        let row = |r: usize| &basis.data[r * k..(r + 1) * k];
        let candidates: Vec<usize> = (0..rows)
            .filter(|&r| {
                !params
                    .unavailable
                    .iter()
                    .any(|&[e, o]| info.pairs[r].excitation == Excitation::Band(e) && info.pairs[r].emission == o)
            })
            .collect();
        if candidates.len() < params.pairs {
            return Err(StageError::Input {
                port: "basis".into(),
                message: format!(
                    "only {} measurable pairs, {} asked for: lower `pairs` or shorten `unavailable`",
                    candidates.len(),
                    params.pairs
                ),
            });
        }
        let chosen = match params.method {
            Method::GreedyCond => {
                greedy(&candidates, params.pairs, row, first_by_largest_entry(&candidates, row), |s| -condition(s))
            }
            Method::MaxSigmaMin => greedy(&candidates, params.pairs, row, vec![], |s| sigma_range(s).1),
            Method::Qdeim => qdeim(&candidates, params.pairs, row, k),
        };
        let steps: Vec<Step> = (1..=chosen.len())
            .map(|n| {
                let selected: Vec<&[f64]> = chosen[..n].iter().map(|&r| row(r)).collect();
                let (max, min) = sigma_range(&selected);
                Step { pair: info.pairs[chosen[n - 1]], cond: max / min, pinv_norm: 1.0 / min }
            })
            .collect();
        let last = steps.last().expect("at least one pair");
        let (cond, pinv) = (last.cond, last.pinv_norm);
        let list = PairList { pairs: chosen.iter().map(|&r| info.pairs[r]).collect() };
        let artifact = Artifact::new("pairs").with_json("pairs.json", &list).with_json(
            "selection.json",
            &serde_json::json!({"method": params.method, "components": k, "steps": steps}),
        );
        Ok(Outputs::default()
            .with("pairs", artifact)
            .metric("cond_p", cond)
            .metric("pinv_norm", pinv)
            .metric("components", k as f64))
    }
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

fn first_by_largest_entry<'a>(candidates: &[usize], row: impl Fn(usize) -> &'a [f64]) -> Vec<usize> {
    let best = candidates
        .iter()
        .copied()
        .max_by(|&a, &b| {
            let largest = |r: usize| row(r).iter().fold(0.0f64, |m, v| m.max(v.abs()));
            largest(a).total_cmp(&largest(b)).then(b.cmp(&a))
        })
        .expect("candidates are not empty");
    vec![best]
}

/// Adds, one at a time, the candidate with the highest score until `m` are chosen; ties go to
/// the earlier pair, so the result is deterministic.
fn greedy<'a>(
    candidates: &[usize],
    m: usize,
    row: impl Fn(usize) -> &'a [f64],
    mut chosen: Vec<usize>,
    score: impl Fn(&[&[f64]]) -> f64,
) -> Vec<usize> {
    while chosen.len() < m {
        let mut best: Option<(f64, usize)> = None;
        for &c in candidates.iter().filter(|c| !chosen.contains(c)) {
            let mut rows: Vec<&[f64]> = chosen.iter().map(|&r| row(r)).collect();
            rows.push(row(c));
            let value = score(&rows);
            let value = if value.is_nan() { f64::NEG_INFINITY } else { value };
            if best.is_none_or(|(b, _)| value > b) {
                best = Some((value, c));
            }
        }
        chosen.push(best.expect("enough candidates").1);
    }
    chosen
}

/// Pivoted QR (modified Gram–Schmidt with column pivoting) on Bᵀ: the first min(m, k) pivots;
/// beyond k the residuals vanish, so the rest is chosen by the σ_min rule.
fn qdeim<'a>(candidates: &[usize], m: usize, row: impl Fn(usize) -> &'a [f64] + Copy, k: usize) -> Vec<usize> {
    let mut residual: Vec<Vec<f64>> = candidates.iter().map(|&c| row(c).to_vec()).collect();
    let mut chosen = vec![];
    for _ in 0..m.min(k) {
        let (best, norm) = residual
            .iter()
            .enumerate()
            .filter(|(i, _)| !chosen.contains(&candidates[*i]))
            .map(|(i, v)| (i, v.iter().map(|x| x * x).sum::<f64>().sqrt()))
            .fold((usize::MAX, -1.0), |acc, (i, n)| if n > acc.1 { (i, n) } else { acc });
        if norm <= 1e-14 {
            break;
        }
        chosen.push(candidates[best]);
        let q: Vec<f64> = residual[best].iter().map(|x| x / norm).collect();
        for v in residual.iter_mut() {
            let projection: f64 = v.iter().zip(&q).map(|(a, b)| a * b).sum();
            for (x, qx) in v.iter_mut().zip(&q) {
                *x -= projection * qx;
            }
        }
    }
    greedy(candidates, m, row, chosen, |s| sigma_range(s).1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn basis() -> Vec<Vec<f64>> {
        // Six "pairs", two components: row 3 duplicates row 0, row 4 nearly so.
        vec![vec![1.0, 0.0], vec![0.6, 0.8], vec![0.0, 0.3], vec![1.0, 0.0], vec![1.0, 1e-13], vec![0.5, -0.5]]
    }

    #[test]
    fn every_method_avoids_duplicates_and_near_duplicates() {
        let b = basis();
        let row = |r: usize| b[r].as_slice();
        let candidates: Vec<usize> = (0..6).collect();
        for chosen in [
            greedy(&candidates, 2, row, first_by_largest_entry(&candidates, row), |s| -condition(s)),
            greedy(&candidates, 2, row, vec![], |s| sigma_range(s).1),
            qdeim(&candidates, 2, row, 2),
        ] {
            let rows: Vec<&[f64]> = chosen.iter().map(|&r| row(r)).collect();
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
    }

    #[test]
    fn more_pairs_than_components_and_fewer() {
        let b = basis();
        let row = |r: usize| b[r].as_slice();
        let candidates: Vec<usize> = (0..6).collect();
        assert_eq!(qdeim(&candidates, 4, row, 2).len(), 4);
        let one = qdeim(&candidates, 1, row, 2);
        assert_eq!(one.len(), 1);
        assert!(one[0] == 0 || one[0] == 1 || one[0] == 3, "the largest row first: {one:?}");
    }
}
