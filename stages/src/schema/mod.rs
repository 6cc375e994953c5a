//! The contracts between stages: the records that travel beside the arrays of each artifact
//! type, and the dataset format a capture writes and a replay reads. Producers and consumers both
//! import them from here; neither owns them.

pub mod angles;
pub mod basis;
pub mod brrdf;
pub mod calibration;
pub mod contracts;
pub mod dataset;
pub mod merge;
