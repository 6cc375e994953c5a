//! `calibration.json`: the record beside calibrated samples (value.npy, variance.npy, valid.npy:
//! settings × H × W in sr⁻¹; wi.npy, wo.npy: angles × H × W × 3), written by `calibrate` and
//! `reconstruct`, read by `pca`, `reconstruct` and `resample`.

use crate::acquisition::geometry::Setup;
use crate::schema::merge::Setting;
use serde::{Deserialize, Serialize};

/// What `calibration.json` records.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationInfo {
    pub units: String,
    pub settings: Vec<Setting>,
    /// Index into `angles_deg` of each setting.
    pub angle_index: Vec<usize>,
    pub angles_deg: Vec<f64>,
    pub setup: Setup,
    pub material: Option<String>,
    /// Per setting: the scale a (signal per unit R per unit cosθ_i) and the crosstalk ratio used.
    pub scale: Vec<f64>,
    pub crosstalk_ratio: Vec<f64>,
    /// Per setting: c such that the value is R[o][i] + c·R[i][i], the crosstalk leak left in
    /// where the diagonal pair was not measured at that angle (0 where none is left).
    #[serde(default)]
    pub leak_coefficient: Vec<f64>,
    /// Per setting: it leaks reflection through crosstalk and its excitation band has no
    /// diagonal pair in the grid (380 nm), so the leak is removed only where the first emission
    /// band's diagonal pair stands in (measured at the same angle) and stays in elsewhere.
    #[serde(default)]
    pub leak_without_diagonal: Vec<bool>,
    /// Hours the capture took, when the dataset says.
    #[serde(default)]
    pub acquisition_hours: Option<f64>,
    /// Per setting: its value is the bandpass-rectified R of its own pair (every pair was
    /// measured at its angle; see `processing/bandpass.rs`).
    #[serde(default)]
    pub rectified: Vec<bool>,
    /// Per setting not rectified: what its value is of the rectified R, as terms (index of a pair
    /// in `spectra::all_pairs` order, weight): value = Σ weight·R[pair] — the passband-weighted
    /// reflection and whatever leak was left in or removed pair by pair. Empty where the
    /// value is R of the setting's own pair (rectified, LED settings, or no rectifier). When it
    /// is given it supersedes `leak_coefficient`.
    #[serde(default)]
    pub passband_response: Vec<Vec<(usize, f64)>>,
}
