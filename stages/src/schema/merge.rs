//! `merge.json`: what `hdr_merge` says about its merged arrays (radiance.npy, variance.npy,
//! valid.npy: settings × H × W), read by `calibrate`.

use crate::acquisition::sensor::SensorModel;
use crate::acquisition::spectra::Excitation;
use crate::schema::dataset;
use serde::{Deserialize, Serialize};

/// One measured setting: an exposure series of one pair at one angle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    pub angle_deg: f64,
    pub excitation: Excitation,
    pub emission_nm: f64,
}

/// What `merge.json` says about the merged arrays.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MergeInfo {
    pub units: String,
    pub settings: Vec<Setting>,
    pub setup: crate::acquisition::geometry::Setup,
    pub sensor: SensorModel,
    pub spectra: dataset::SpectralData,
    pub material: Option<String>,
    /// Hours the capture took (from its manifest), carried on for acquisition-time reports.
    #[serde(default)]
    pub acquisition_hours: Option<f64>,
}
