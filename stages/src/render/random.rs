//! Each pixel's random numbers: SplitMix64 (Steele, Lea & Flood, "Fast splittable pseudorandom
//! number generators", OOPSLA 2014), whose state advances by a fixed odd constant and whose
//! every output is a mix of its state alone. That makes four consecutive outputs four
//! independent computations, drawn on the tracer's four lanes at once. Its outputs pass
//! BigCrush. Each pixel's stream starts from its own state, hashed from the render's seed and
//! the pixel's index, so an image does not depend on the thread count or on the order in which
//! pixels are rendered.

use super::vector::{Lanes, LANES};

/// SplitMix64's increment: the odd integer nearest 2⁶⁴/φ.
const GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// SplitMix64's output function (a variant of MurmurHash3's finaliser).
#[inline(always)]
fn mix(z: u64) -> u64 {
    let z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    let z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A uniform number in [0, 1) from the top 52 bits (they fill a mantissa: exact, and the same
/// on vector lanes).
#[inline(always)]
fn unit(bits: u64) -> f64 {
    f64::from_bits(0x3FF0_0000_0000_0000 | (bits >> 12)) - 1.0
}

pub struct PixelStream {
    state: u64,
}

impl PixelStream {
    pub fn new(seed: u64, pixel: u64) -> PixelStream {
        PixelStream { state: mix(mix(seed ^ GAMMA).wrapping_add(pixel.wrapping_mul(GAMMA))) }
    }

    /// The stream's next four numbers, one per lane (the generator's order: lane 0 first).
    #[inline(always)]
    pub fn next_lanes(&mut self) -> Lanes {
        let base = self.state;
        self.state = base.wrapping_add((LANES as u64).wrapping_mul(GAMMA));
        let mut out = [0.0; LANES];
        for (l, value) in out.iter_mut().enumerate() {
            *value = unit(mix(base.wrapping_add((l as u64 + 1).wrapping_mul(GAMMA))));
        }
        out
    }

    /// `rows` × four numbers into `out`.
    #[inline(always)]
    pub fn fill(&mut self, rows: usize, out: &mut Vec<Lanes>) {
        out.clear();
        for _ in 0..rows {
            let row = self.next_lanes();
            out.push(row);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// SplitMix64's published first outputs for state 0 (the reference implementation by
    /// Vigna, prng.di.unimi.it), through the lanes.
    #[test]
    fn the_stream_is_splitmix64() {
        let mut stream = PixelStream { state: 0 };
        let lanes = stream.next_lanes();
        let expected: [u64; 2] = [0xE220_A839_7B1D_CDAF, 0x6E78_9E6A_A1B9_65F4];
        for (value, bits) in lanes.iter().zip(expected) {
            assert_eq!(*value, unit(bits));
        }
    }

    /// Means, variances and neighbour correlations of a pixel's numbers, and two pixels'
    /// streams against each other, at the precision 400,000 numbers allow (4 standard errors).
    #[test]
    fn numbers_are_uniform_and_uncorrelated_within_and_across_pixels() {
        let n = 100_000;
        let draw = |pixel: u64| -> Vec<f64> {
            let mut stream = PixelStream::new(7, pixel);
            (0..n).flat_map(|_| stream.next_lanes()).collect()
        };
        let (a, b) = (draw(0), draw(1));
        let count = a.len() as f64;
        let mean = a.iter().sum::<f64>() / count;
        let variance = a.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / count;
        let correlation = |x: &[f64], y: &[f64]| {
            x.iter().zip(y).map(|(p, q)| (p - 0.5) * (q - 0.5)).sum::<f64>() / (x.len() as f64 / 12.0)
        };
        let tolerance = 4.0 / count.sqrt();
        assert!((mean - 0.5).abs() < tolerance * (1.0f64 / 12.0).sqrt(), "mean {mean}");
        assert!((variance * 12.0 - 1.0).abs() < 4.0 * tolerance, "variance {variance}");
        assert!(correlation(&a[1..], &a[..a.len() - 1]).abs() < tolerance, "neighbours");
        assert!(correlation(&a, &b).abs() < tolerance, "pixels 0 and 1");
        assert!(a.iter().all(|x| (0.0..1.0).contains(x)));
    }
}
