//! Copies into outputs far larger than the cache with non-temporal stores: an ordinary store
//! first reads the line it writes into the cache (a read for ownership), so writing a 400 MB
//! result moves 800 MB. On x86-64 the aligned middle of each copy goes out as streaming stores;
//! elsewhere, and for the unaligned ends, it is a plain copy. The bits written are the same.
//!
//! Streaming stores are weakly ordered: a writer calls [`fence`] once it is done, before any
//! other thread may read what it wrote.

/// `dst.copy_from_slice(src)`, streamed.
pub fn copy_f32(src: &[f32], dst: &mut [f32]) {
    assert_eq!(src.len(), dst.len(), "streaming copy of unequal lengths");
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_loadu_ps, _mm_stream_ps};
        const LANES: usize = 4;
        let head = dst.as_ptr().align_offset(16).min(dst.len());
        let body = (dst.len() - head) / LANES * LANES;
        dst[..head].copy_from_slice(&src[..head]);
        for k in (head..head + body).step_by(LANES) {
            // SAFETY: k + LANES ≤ head + body ≤ len for both slices (equal lengths), and
            // dst + k is 16-byte aligned (head aligns it; LANES f32 are 16 bytes). SSE is part
            // of x86-64.
            unsafe { _mm_stream_ps(dst.as_mut_ptr().add(k), _mm_loadu_ps(src.as_ptr().add(k))) };
        }
        dst[head + body..].copy_from_slice(&src[head + body..]);
    }
    #[cfg(not(target_arch = "x86_64"))]
    dst.copy_from_slice(src);
}

/// `dst.copy_from_slice(src)` for bytes, streamed.
pub fn copy_u8(src: &[u8], dst: &mut [u8]) {
    assert_eq!(src.len(), dst.len(), "streaming copy of unequal lengths");
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{__m128i, _mm_loadu_si128, _mm_stream_si128};
        const LANES: usize = 16;
        let head = dst.as_ptr().align_offset(16).min(dst.len());
        let body = (dst.len() - head) / LANES * LANES;
        dst[..head].copy_from_slice(&src[..head]);
        for k in (head..head + body).step_by(LANES) {
            // SAFETY: as in `copy_f32`: in bounds, and dst + k is 16-byte aligned. Unaligned loads
            // of 16 bytes from `src` are allowed.
            unsafe {
                let v = _mm_loadu_si128(src.as_ptr().add(k) as *const __m128i);
                _mm_stream_si128(dst.as_mut_ptr().add(k) as *mut __m128i, v);
            }
        }
        dst[head + body..].copy_from_slice(&src[head + body..]);
    }
    #[cfg(not(target_arch = "x86_64"))]
    dst.copy_from_slice(src);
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
