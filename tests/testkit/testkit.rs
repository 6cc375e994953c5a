//! `pipeline` with engine-test stage kinds instead of the domain stages. Every computation
//! appends a line `TAG` to the file named by `PIPELINE_TESTKIT_LOG`, so tests can see exactly
//! which stages ran.

mod kinds;

include!(concat!(env!("OUT_DIR"), "/testkit_code_fingerprints.rs"));

#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> std::process::ExitCode {
    let mut registry = stage_api::Registry::new();
    registry
        .code_fingerprints(&TESTKIT_CODE_FINGERPRINTS)
        .add::<kinds::Number>()
        .add::<kinds::Add>()
        .add::<kinds::Round>()
        .add::<kinds::Fail>()
        .add::<kinds::Probe>();
    pipeline::cli::main_with(registry, std::env::args_os())
}
