//! Copies into outputs far larger than the cache with non-temporal stores: an ordinary store
//! first reads the line it writes into the cache (a read for ownership), so writing a 400 MB
//! result moves 800 MB. On x86-64 the aligned middle of each copy goes out as streaming stores;
//! elsewhere, and for the unaligned ends, it is a plain copy. The bits written are the same.
//!
//! Streaming stores are weakly ordered: a writer calls [`fence`] once it is done, before any
//! other thread may read what it wrote.

/// `dst.copy_from_slice(src)`, streamed.
pub fn copy_f32(src: &[f32], dst: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        /// SAFETY (caller): 4 floats readable at `src`, writable at `dst`, `dst` 16-byte aligned.
        #[inline(always)]
        unsafe fn store(src: *const f32, dst: *mut f32) {
            use std::arch::x86_64::{_mm_loadu_ps, _mm_stream_ps};
            // SAFETY: as the caller promises; SSE is part of x86-64.
            unsafe { _mm_stream_ps(dst, _mm_loadu_ps(src)) }
        }
        streamed(src, dst, store);
    }
    #[cfg(not(target_arch = "x86_64"))]
    dst.copy_from_slice(src);
}

/// `dst.copy_from_slice(src)` for bytes, streamed.
pub fn copy_u8(src: &[u8], dst: &mut [u8]) {
    #[cfg(target_arch = "x86_64")]
    {
        /// SAFETY (caller): 16 bytes readable at `src`, writable at `dst`, `dst` 16-byte aligned.
        #[inline(always)]
        unsafe fn store(src: *const u8, dst: *mut u8) {
            use std::arch::x86_64::{__m128i, _mm_loadu_si128, _mm_stream_si128};
            // SAFETY: as the caller promises (unaligned loads are allowed); SSE2 is part of x86-64.
            unsafe { _mm_stream_si128(dst as *mut __m128i, _mm_loadu_si128(src as *const __m128i)) }
        }
        streamed(src, dst, store);
    }
    #[cfg(not(target_arch = "x86_64"))]
    dst.copy_from_slice(src);
}

/// Copies the unaligned ends plainly and the 16-byte-aligned middle with `store`, which writes
/// one 16-byte vector of `T`.
#[cfg(target_arch = "x86_64")]
#[inline(always)] // so that `store`, a constant at each call, is inlined into the loop
fn streamed<T: Copy>(src: &[T], dst: &mut [T], store: unsafe fn(*const T, *mut T)) {
    assert_eq!(src.len(), dst.len(), "streaming copy of unequal lengths");
    let lanes = 16 / std::mem::size_of::<T>();
    let head = dst.as_ptr().align_offset(16).min(dst.len());
    let body = (dst.len() - head) / lanes * lanes;
    dst[..head].copy_from_slice(&src[..head]);
    for k in (head..head + body).step_by(lanes) {
        // SAFETY: k + lanes ≤ head + body ≤ len of both slices (equal lengths), and dst + k is
        // 16-byte aligned (`head` aligns it, and `lanes` elements are 16 bytes).
        unsafe { store(src.as_ptr().add(k), dst.as_mut_ptr().add(k)) };
    }
    dst[head + body..].copy_from_slice(&src[head + body..]);
}

/// Orders this thread's streaming stores before everything it does after (x86-64 `sfence`).
pub fn fence() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `sfence` has no preconditions (SSE is part of x86-64).
    unsafe {
        std::arch::x86_64::_mm_sfence()
    };
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streamed_copies_equal_plain_copies_at_every_alignment_and_length() {
        let floats: Vec<f32> = (0..300).map(|i| (i as f32 * 0.37).sin() * 1e3).collect();
        let bytes: Vec<u8> = (0..300).map(|i| (i * 7 % 251) as u8).collect();
        for start in 0..8 {
            for len in [0, 1, 3, 4, 5, 15, 16, 17, 64, 100, 257] {
                let mut out = vec![f32::NAN; 300];
                copy_f32(&floats[..len], &mut out[start..start + len]);
                fence();
                assert!(out[start..start + len].iter().zip(&floats).all(|(a, b)| a.to_bits() == b.to_bits()));
                assert!(out[..start].iter().chain(&out[start + len..]).all(|v| v.is_nan()), "{start} {len}");
                let mut out = vec![0xAAu8; 300];
                copy_u8(&bytes[..len], &mut out[start..start + len]);
                fence();
                assert_eq!(&out[start..start + len], &bytes[..len]);
                assert!(out[..start].iter().chain(&out[start + len..]).all(|&b| b == 0xAA), "{start} {len}");
            }
        }
    }
}
