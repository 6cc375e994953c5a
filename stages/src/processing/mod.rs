//! Processing: from raw frames to the bispectral BRRDF — HDR merging, radiometric calibration, binning and resampling (with the diffusion fill of unmeasured bins).

pub mod bandpass;
pub mod binning;
pub mod brrdf_figures;
pub mod calibrate;
pub mod concat_samples;
pub mod dark_fit;
pub mod diffusion;
pub mod hdr_merge;
pub mod highlight;
pub mod merge_estimator;
pub mod multigrid;
pub mod resample;
