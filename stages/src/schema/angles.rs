//! `angles.json`: the turntable angles a planning stage (`choose_angles`) hands to a capture,
//! with why each was chosen and the error it predicts, read by `capture` (input `angles`).

use crate::acquisition::spectra::Pair;
use serde::{Deserialize, Serialize};

/// What `angles.json` records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AnglePlan {
    /// The angles to capture next, degrees, in the order chosen (may be empty: the plan stopped).
    pub angles_deg: Vec<f64>,
    /// The angles already measured when the plan was made (dense and earlier rounds), sorted.
    pub measured_deg: Vec<f64>,
    /// The candidate range the plan covers, degrees.
    pub range_deg: [f64; 2],
    /// The predicted relative RMS error of interpolating across the turntable angle over the
    /// range, with the angles measured so far (null while the data cannot estimate it).
    pub predicted_rel_rmse_before: Option<f64>,
    /// The target the plan stops at.
    pub target_rel_rmse: f64,
    /// The predicted relative RMSE once every chosen angle is measured with its own pairs
    /// (`AngleStep::pairs`); left out when every angle measures every pair.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub predicted_rel_rmse_with_pairs: Option<f64>,
    /// One entry per angle chosen.
    pub steps: Vec<AngleStep>,
    /// The plan met its target, or nothing was left worth measuring: no further round is needed.
    pub stopped: bool,
    /// Why the plan ended where it did, in words.
    pub why: String,
}

/// One chosen angle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AngleStep {
    pub angle_deg: f64,
    /// The gap it splits, degrees (measured angles or range ends).
    pub gap_deg: [f64; 2],
    /// `"largest_predicted_error"` (the gap that contributes most to the predicted error) or
    /// `"farthest_from_measured"` (while the data cannot yet estimate the error).
    pub reason: String,
    /// The predicted relative RMSE once this angle (and those before it) is measured, assuming
    /// the curvature estimated so far; null while it cannot be estimated.
    pub predicted_rel_rmse_after: Option<f64>,
    /// The pairs to measure at this angle, a leading part of the `pairs` the plan was given
    /// (`pairs_per_angle`); empty: every one of them (and the field is left out).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub pairs: Vec<Pair>,
}

impl AnglePlan {
    /// The plan in one sentence: each angle with the gap it splits and why, the predicted error
    /// before and after, and why the plan ended there.
    pub fn summary(&self) -> String {
        if self.angles_deg.is_empty() {
            return format!("nothing: the plan chose no angles ({})", self.why);
        }
        let steps: Vec<String> = self
            .steps
            .iter()
            .map(|s| {
                let why = s.reason.replace('_', " ");
                let pairs = match s.pairs.len() {
                    0 => String::new(),
                    n => format!(", {n} pairs"),
                };
                format!("{}° ({why}, between {}° and {}°{pairs})", s.angle_deg, s.gap_deg[0], s.gap_deg[1])
            })
            .collect();
        let predicted =
            match (self.predicted_rel_rmse_before, self.steps.last().and_then(|s| s.predicted_rel_rmse_after)) {
                (Some(before), Some(after)) => format!("; predicted relative RMSE {before:.4} → {after:.4}"),
                _ => String::new(),
            };
        let with_pairs = match self.predicted_rel_rmse_with_pairs {
            Some(e) => format!(" ({e:.4} with each angle's pairs)"),
            None => String::new(),
        };
        format!("{}{predicted}{with_pairs}; {}", steps.join(", "), self.why)
    }
}
