//! Image files the stages write: OpenEXR, false-colour heat maps, and labelled figures (SVG and
//! the PNG drawn from it with the shipped font).

pub mod exr_file;
pub mod figure;
pub mod heatmap;
pub mod raster;
pub mod svg;
