//! Buffers whose first touch is a write.
//!
//! `vec![0.0; n]` asks the allocator for zeroed memory, which for a large buffer is fresh pages
//! the kernel has not yet mapped. Code that then adds into them (`+=`) reads each page before
//! writing it: the read maps the kernel's shared zero page, and the write that follows is a
//! copy-on-write fault that must flush that page from every CPU running the process (an
//! interprocessor interrupt, dear under a hypervisor). `perf` of the main job's `brrdf` stage put
//! 8 % of its samples in those faults (`do_wp_page`, `kvm_flush_tlb_multi`). Writing the zeros
//! first, each thread its own part, takes one ordinary fault per page instead.

use rayon::prelude::*;

/// `n` copies of `zero`, written (not requested as zeroed memory) in parallel.
pub fn written<T: Copy + Send + Sync>(n: usize, zero: T) -> Vec<T> {
    (0..n).into_par_iter().map(|_| zero).collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn written_holds_the_value_everywhere() {
        let v = super::written(100_003, (0.0f64, -1.5f64));
        assert_eq!(v.len(), 100_003);
        assert!(v.iter().all(|&x| x == (0.0, -1.5)));
        assert!(super::written::<f32>(0, 1.0).is_empty());
    }
}
