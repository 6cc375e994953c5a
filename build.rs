//! Code fingerprints (see the `code-fingerprint` crate) of the engine's modules, for its built-in
//! `file` kind, and of the engine-test binary's kinds.
fn main() {
    let build = code_fingerprint::Build::from_env();
    build.write("src/lib.rs", "code_fingerprints.rs", "CODE_FINGERPRINTS");
    build.write("tests/testkit/testkit.rs", "testkit_code_fingerprints.rs", "TESTKIT_CODE_FINGERPRINTS");
}
