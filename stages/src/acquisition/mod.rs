//! Acquisition: the instrument (virtual or replayed) and what it measures — devices, the virtual gonioreflectometer, sensor, geometry, spectral bands, materials, the capture and replay stages and the dataset format they write and read.

pub mod bfc;
pub mod capture;
pub mod characterization;
pub mod devices;
pub mod geometry;
pub mod import_reradiation;
pub mod instrument;
pub mod material_spec;
pub mod materials;
pub mod merl;
pub mod metering;
pub mod replay;
pub mod sensor;
pub mod spectra;
pub mod virtual_rig;
