//! Image files the stages write: OpenEXR and false-colour heat maps.

pub mod exr_file;
pub mod heatmap;
