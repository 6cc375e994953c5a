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
    /// Seconds spent rendering candidates that were not rendered before (for the stage's
    /// samples per second).
    pub fresh_seconds: f64,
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
    let mut fresh_seconds = 0.0;
    for reduction in candidates(job) {
        // A candidate the stage did not render for its comparisons is rendered here, measured
        // and dropped (an image per candidate, 9 MB each at 256 × 128, is not kept).
        let fresh;
        let r = match rendered.get(&reduction) {
            Some(r) => r,
            None => {
                fresh = job.render(job.uniform_assignment(reduction), ctx, progress)?.image_only();
                fresh_seconds += fresh.seconds;
                &fresh
            }
        };
        candidate_seconds.push((reduction, r.seconds));
        let map = super::output::delta_e_map(&r.image, &reference.image, exposure);
        for k in 0..job.sphere_count() {
            let Some(representation) = job.representation(k, reduction) else { continue };
            let (mean, p95) = masked_stats(&map, &sphere_mask(k));
            table.push(row(k, &representation, mean, p95, budget));
        }
    }
    for k in 0..job.sphere_count() {
        let bispectral = job.representation(k, Reduction::Bispectral).expect("bispectral always applies");
        table.push(row(k, &bispectral, 0.0, 0.0, budget));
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
        chosen.iter().map(|r| r.cost()).sum::<f64>() / reference.representations.iter().map(|r| r.cost()).sum::<f64>();
    let chosen_render = job.render(chosen, ctx, progress)?;
    let map = super::output::delta_e_map(&chosen_render.image, &reference.image, exposure);
    let final_p95 = (0..job.sphere_count()).map(|k| masked_stats(&map, &sphere_mask(k)).1).collect();
    Ok(Report {
        table,
        chosen_render,
        reference_seconds: reference.seconds,
        candidate_seconds,
        fresh_seconds,
        final_p95,
        cost_ratio,
    })
}

fn row(sphere: usize, representation: &super::Representation, mean: f64, p95: f64, budget: f64) -> Row {
    Row {
        sphere,
        representation: representation.name(),
        coefficients: representation.coefficients(),
        cost: representation.cost(),
        delta_e_mean: mean,
        delta_e_p95: p95,
        // A sphere hidden from the camera has no pixels (NaN): any representation serves.
        meets_budget: p95.is_nan() || p95 <= budget,
        chosen: false,
    }
}
