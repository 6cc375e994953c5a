//! Computes the code fingerprint of every module (see the `code-fingerprint` crate): the registry
//! gives each stage kind the fingerprint of its module, which enters every key it makes.
fn main() {
    code_fingerprint::Build::from_env().write("src/lib.rs", "code_fingerprints.rs", "CODE_FINGERPRINTS");
}
