//! The domain stages of bispectral BRRDF acquisition, processing and rendering. Each stage kind
//! is one module; `registry` lists them, one line each.

pub mod bfc;
pub mod binning;
pub mod calibrate;
pub mod capture;
pub mod dataset;
pub mod devices;
pub mod diffusion;
pub mod exr_file;
pub mod geometry;
pub mod hdr_merge;
pub mod heatmap;
pub mod import_reradiation;
pub mod linalg;
pub mod materials;
pub mod merl;
pub mod pca;
pub mod reconstruct;
pub mod render;
pub mod replay;
pub mod resample;
pub mod select_pairs;
pub mod sensor;
pub mod spectra;
pub mod virtual_rig;

use stage_api::Registry;

include!(concat!(env!("OUT_DIR"), "/code_fingerprints.rs"));

/// Every domain stage kind. To add one: write its module, then add its line here.
pub fn registry() -> Registry {
    linalg::deterministic();
    let mut registry = Registry::new();
    registry.code_fingerprints(&CODE_FINGERPRINTS);
    registry.add::<calibrate::Calibrate>();
    registry.add::<capture::Capture>();
    registry.add::<hdr_merge::HdrMerge>();
    registry.add::<import_reradiation::ImportReradiation>();
    registry.add::<pca::Pca>();
    registry.add::<reconstruct::Reconstruct>();
    registry.add::<render::Render>();
    registry.add::<resample::Resample>();
    registry.add::<select_pairs::SelectPairs>();
    registry
}
