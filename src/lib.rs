//! The pipeline engine: loads TOML pipelines of content-hashed stages, plans and runs them
//! incrementally over the content-addressed store. It knows no domain: stage kinds come from a
//! [`stage_api::Registry`] the binary passes in.

pub mod check;
pub mod cli;
pub mod command;
mod commands;
pub mod config;
pub mod diagnostics;
pub mod executor;
pub mod exit;
pub mod file_source;
pub mod graph;
pub mod html_report;
pub mod invocation;
pub mod keys;
pub mod pages;
pub mod pipeline_report;
pub mod plan;
mod plots;
pub mod records;
pub mod report;
pub mod run_stamp;
pub mod slurm;
mod slurm_request;
pub mod store_output;
pub mod sweep;
pub mod sweep_file;
mod sweep_run;

include!(concat!(env!("OUT_DIR"), "/code_fingerprints.rs"));

/// The domain kinds plus the engine's built-in kinds: the `file` source and `command`.
pub fn engine_registry(mut domain: stage_api::Registry) -> stage_api::Registry {
    domain.code_fingerprints(&CODE_FINGERPRINTS).add::<file_source::FileSource>().add::<command::Command>();
    domain
}
