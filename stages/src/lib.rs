//! The domain stages of bispectral BRRDF acquisition, processing and rendering, grouped by the
//! method's phases: `acquisition` (the instrument and the capture), `processing` (merge,
//! calibrate, resample), `steering` (PCA, pair selection, reconstruction) and `render`. What flows
//! between stages — the JSON records beside the arrays — is defined in `schema`, which neither
//! producer nor consumer owns. Each stage kind is one module; `registry` lists them, one line each.

// Tests written `!(x > 0.0)` are meant to reject NaN with the values they name; clippy's
// suggested `partial_cmp` form says the same less plainly.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod accuracy;
pub mod acquisition;
pub mod fresh_memory;
pub mod images;
pub mod linalg;
pub mod processing;
pub mod render;
pub mod schema;
pub mod steering;
pub mod streaming_stores;

use stage_api::Registry;

include!(concat!(env!("OUT_DIR"), "/code_fingerprints.rs"));

/// Every domain stage kind. To add one: write its module, then add its line here.
pub fn registry() -> Registry {
    linalg::deterministic();
    let mut registry = Registry::new();
    registry.code_fingerprints(&CODE_FINGERPRINTS);
    for schema in schema::contracts::artifact_schemas() {
        registry.artifact_schema(schema);
    }
    registry.add::<processing::calibrate::Calibrate>();
    registry.add::<acquisition::capture::Capture>();
    registry.add::<steering::choose_angles::ChooseAngles>();
    registry.add::<processing::concat_samples::ConcatSamples>();
    registry.add::<processing::hdr_merge::HdrMerge>();
    registry.add::<acquisition::import_reradiation::ImportReradiation>();
    registry.add::<steering::pca::Pca>();
    registry.add::<steering::reconstruct::Reconstruct>();
    registry.add::<render::Render>();
    registry.add::<processing::resample::Resample>();
    registry.add::<steering::select_pairs::SelectPairs>();
    registry
}
