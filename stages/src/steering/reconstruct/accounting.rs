//! Acquisition time: the steered capture's hours against measuring every pair at every angle.

use super::inputs::{Reference, Samples};
use serde::Serialize;

/// Acquisition time of the PCA-steered capture against capturing every pair at every angle.
#[derive(Debug, Clone, Serialize)]
pub(super) struct AcquisitionHours {
    /// Measured by the reference when it covers every angle, else the dense capture's hours per
    /// angle times the number of angles.
    pub dense: f64,
    pub steered: f64,
    pub dense_estimated: bool,
}

impl AcquisitionHours {
    /// `against_angles`: the angles of the dense capture to compare with (None: those measured).
    pub fn of(
        dense: &Samples,
        sparse: &Samples,
        reference: Option<&Reference>,
        against_angles: Option<usize>,
    ) -> Option<AcquisitionHours> {
        let (d, s) = (dense.info.acquisition_hours?, sparse.info.acquisition_hours?);
        let all_angles = against_angles.unwrap_or(dense.info.angles_deg.len() + sparse.info.angles_deg.len());
        let measured = reference
            .filter(|r| r.samples.info.angles_deg.len() == all_angles)
            .and_then(|r| r.samples.info.acquisition_hours);
        let estimate = d / dense.info.angles_deg.len() as f64 * all_angles as f64;
        Some(AcquisitionHours {
            dense: measured.unwrap_or(estimate),
            steered: d + s,
            dense_estimated: measured.is_none(),
        })
    }
}
