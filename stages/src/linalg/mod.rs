//! Linear algebra shared by the stages: principal axes of matrices too tall to hold
//! ([`principal_axes`]), and faer made independent of the thread count. By default faer splits its work by the size of
//! the rayon pool, so the last bits of an SVD (and everything downstream: the PCA basis, the
//! chosen pairs, the reconstruction) change with the number of threads — `tests/stability.rs`
//! found it. Every stage calls [`deterministic`] before it uses faer.

pub mod principal_axes;

/// Sets faer's global parallelism to sequential (a process-wide setting; idempotent and cheap).
pub fn deterministic() {
    faer::set_global_parallelism(faer::Par::Seq);
}
