//! Model only what a scene needs: for each sphere, the cheapest representation whose ΔE2000
//! against the bispectral render (95th percentile over the sphere's pixels) stays within a
//! budget. Cost is a deterministic model of the work per shading evaluation
//! (`Representation::cost`), so the choice — and the stage's output — does not depend on timing;
//! measured render times are reported beside it.

use super::colour::EXCITATION_BANDS;
use super::representation::Reduction;
use super::{masked_stats, metric_tag, Job, Progress, Rendered};
use serde::Serialize;
use stage_api::{Context, Outputs, StageError};
use std::collections::BTreeMap;
use std::time::Instant;

/// Principal-component counts tried for measured materials.
pub const PCA_COMPONENTS: std::ops::RangeInclusive<usize> = 1..=8;

/// Representations tried, cheapest kinds first.
pub fn candidates(job: &Job) -> Vec<Reduction> {
    let mut list = vec![Reduction::Rgb, Reduction::RgbXRgb, Reduction::Spectral];
    if job.has_measured() {
        list.extend(PCA_COMPONENTS.map(Reduction::Pca));
    }
    // With every excitation band lit, `restricted` is the bispectral representation itself.
    if job.excited_bands() < EXCITATION_BANDS {
        list.push(Reduction::Restricted);
    }
    list
}

#[derive(Debug, Clone, Serialize)]
pub struct Row {
    pub sphere: usize,
    pub representation: String,
    pub coefficients: usize,
    pub cost: f64,
    pub delta_e_mean: f64,
    pub delta_e_p95: f64,
    pub meets_budget: bool,
    pub chosen: bool,
}

pub struct Report {
    pub table: Vec<Row>,
    pub chosen_render: Rendered,
    pub reference_seconds: f64,
    pub candidate_seconds: Vec<(Reduction, f64)>,
    /// Wall seconds of the chosen assignment's render (for the stage's samples per second).
    pub chosen_wall_seconds: f64,
    pub final_p95: Vec<f64>,
    pub cost_ratio: f64,
}

impl Report {
    pub fn metrics(&self, mut outputs: Outputs) -> Outputs {
        for (reduction, seconds) in &self.candidate_seconds {
            outputs = outputs.metric(&format!("seconds_{}", metric_tag(*reduction)), *seconds);
        }
        let worst = self.final_p95.iter().copied().fold(0.0, f64::max);
        outputs
            .metric("budget_seconds", self.chosen_render.seconds)
            .metric("budget_speedup", self.reference_seconds / self.chosen_render.seconds.max(1e-9))
            .metric("budget_cost_ratio", self.cost_ratio)
            .metric("budget_delta_e_p95_max", worst)
    }
}

/// Chooses per sphere the cheapest candidate within the budget; `rendered` holds a render of
/// every candidate.
pub fn choose(
    job: &Job,
    budget: f64,
    reference: &Rendered,
    rendered: &BTreeMap<Reduction, Rendered>,
    ctx: &dyn Context,
    progress: &Progress,
) -> Result<Report, StageError> {
    let exposure = super::output::exposure(&reference.image);
    let surface = &reference.image.surface;
    let sphere_mask = |k: usize| -> Vec<bool> { surface.iter().map(|&s| s == k as i32).collect() };
    let mut table = vec![];
    let mut candidate_seconds = vec![];
    for reduction in candidates(job) {
        let r = rendered.get(&reduction).ok_or_else(|| {
            StageError::Failed(format!("budget: the candidate {} was not rendered", reduction.name()))
        })?;
        candidate_seconds.push((reduction, r.seconds));
        let map = super::output::delta_e_map(&r.image, &reference.image, exposure);
        // A sphere the reduction does not apply to was rendered bispectral: no row.
        for (k, described) in r.described.iter().enumerate().filter(|(_, d)| d.reduction == reduction) {
            let (mean, p95) = masked_stats(&map, &sphere_mask(k));
            table.push(row(k, described, mean, p95, budget));
        }
    }
    for (k, bispectral) in reference.described.iter().enumerate() {
        table.push(row(k, bispectral, 0.0, 0.0, budget));
    }
    let mut chosen = vec![];
    for k in 0..job.sphere_count() {
        let best = table
            .iter()
            .enumerate()
            .filter(|(_, r)| r.sphere == k && r.meets_budget)
            .min_by(|a, b| a.1.cost.total_cmp(&b.1.cost))
            .map(|(i, _)| i)
            .expect("the bispectral row meets any budget");
        table[best].chosen = true;
        let reduction = Reduction::parse(&table[best].representation).expect("names round-trip");
        chosen.push(job.representation(k, reduction).expect("it was built before"));
    }
    let cost_ratio =
        chosen.iter().map(|r| r.cost()).sum::<f64>() / reference.described.iter().map(|r| r.cost).sum::<f64>();
    let start = Instant::now();
    let chosen_render = job.render(chosen, ctx, progress)?;
    let chosen_wall_seconds = start.elapsed().as_secs_f64();
    let map = super::output::delta_e_map(&chosen_render.image, &reference.image, exposure);
    let final_p95 = (0..job.sphere_count()).map(|k| masked_stats(&map, &sphere_mask(k)).1).collect();
    Ok(Report {
        table,
        chosen_render,
        chosen_wall_seconds,
        reference_seconds: reference.seconds,
        candidate_seconds,
        final_p95,
        cost_ratio,
    })
}

fn row(sphere: usize, described: &super::Described, mean: f64, p95: f64, budget: f64) -> Row {
    Row {
        sphere,
        representation: described.name.clone(),
        coefficients: described.coefficients,
        cost: described.cost,
        delta_e_mean: mean,
        delta_e_p95: p95,
        // A sphere hidden from the camera has no pixels (NaN): any representation serves.
        meets_budget: p95.is_nan() || p95 <= budget,
        chosen: false,
    }
}
