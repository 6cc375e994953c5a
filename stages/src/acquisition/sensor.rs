//! The monochrome camera's sensor: photon shot noise, dark current growing with exposure, read
//! noise, full-well and ADC saturation, a finite bit depth. Noise is drawn from a counter-based
//! seed per (frame, row), so a frame is identical whatever the thread count.

use rand::SeedableRng;
use rand_distr::{Distribution, Normal, Poisson};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SensorModel {
    /// ADC bit depth: raw values 0 ..= 2^bits − 1.
    pub bits: u32,
    /// Electrons per digital number.
    pub gain_e_per_dn: f64,
    /// Offset added to every pixel, DN (what a dark frame measures at zero exposure).
    pub bias_dn: f64,
    /// Read noise, electrons RMS.
    pub read_noise_e: f64,
    /// Dark current, electrons per second per pixel.
    pub dark_current_e_per_s: f64,
    /// Full-well capacity, electrons.
    pub full_well_e: f64,
}

impl Default for SensorModel {
    fn default() -> Self {
        // The gain puts the ADC's clip (16383 DN) just below full well, as camera makers do, so
        // a saturated pixel reads exactly 16383 instead of full well plus read noise.
        SensorModel {
            bits: 14,
            gain_e_per_dn: 2.75,
            bias_dn: 200.0,
            read_noise_e: 8.0,
            dark_current_e_per_s: 5.0,
            full_well_e: 45_000.0,
        }
    }
}

impl SensorModel {
    pub fn max_dn(&self) -> u16 {
        ((1u32 << self.bits) - 1) as u16
    }

    /// The largest signal (DN above bias) that is safely below saturation.
    pub fn usable_dn(&self) -> f64 {
        ((self.max_dn() as f64 - self.bias_dn).min(self.full_well_e / self.gain_e_per_dn)) * 0.9
    }

    /// The DN from which a sample counts as saturated: the clip level (full well or ADC) less
    /// `margin_sigma` read-noise sigmas.
    pub fn saturation_dn(&self, margin_sigma: f64) -> f64 {
        let clip = (self.bias_dn + self.full_well_e / self.gain_e_per_dn).min(self.max_dn() as f64);
        clip - margin_sigma * self.read_noise_e / self.gain_e_per_dn
    }

    /// Noise-free mean DN for a signal rate (electrons/s from light) and exposure.
    pub fn mean_dn(&self, rate_e_per_s: f64, exposure_s: f64) -> f64 {
        let electrons = ((rate_e_per_s + self.dark_current_e_per_s) * exposure_s).min(self.full_well_e);
        (self.bias_dn + electrons / self.gain_e_per_dn).min(self.max_dn() as f64)
    }

    /// A raw frame: rates (e⁻/s per pixel, row-major) exposed for `exposure_s`.
    pub fn expose(&self, rates: &[f32], width: usize, exposure_s: f64, seed: u64, frame: u64) -> Vec<u16> {
        let read = Normal::new(0.0, self.read_noise_e.max(0.0)).expect("read noise is finite");
        let max = self.max_dn() as f64;
        rates
            .par_chunks(width)
            .enumerate()
            .flat_map_iter(|(row, rates)| {
                let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(row_seed(seed, frame, row as u64));
                rates
                    .iter()
                    .map(|&rate| {
                        let mean = ((rate as f64).max(0.0) + self.dark_current_e_per_s) * exposure_s;
                        let electrons = if mean > 0.0 {
                            Poisson::new(mean).map(|p| p.sample(&mut rng)).unwrap_or(mean)
                        } else {
                            0.0
                        };
                        let electrons = electrons.min(self.full_well_e) + read.sample(&mut rng);
                        (self.bias_dn + electrons / self.gain_e_per_dn).round().clamp(0.0, max) as u16
                    })
                    .collect::<Vec<_>>()
            })
            .collect()
    }
}

fn row_seed(seed: u64, frame: u64, row: u64) -> u64 {
    let mut h = blake3::Hasher::new();
    h.update(&seed.to_le_bytes());
    h.update(&frame.to_le_bytes());
    h.update(&row.to_le_bytes());
    u64::from_le_bytes(h.finalize().as_bytes()[..8].try_into().unwrap())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_statistics_match_the_model() {
        let sensor = SensorModel::default();
        let rates = vec![10_000.0f32; 256 * 256];
        let frame = sensor.expose(&rates, 256, 1.0, 7, 0);
        let n = frame.len() as f64;
        let mean = frame.iter().map(|&v| v as f64).sum::<f64>() / n;
        let var = frame.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / (n - 1.0);
        let electrons = 10_000.0 + sensor.dark_current_e_per_s;
        let expected_mean = sensor.bias_dn + electrons / sensor.gain_e_per_dn;
        // Poisson + read noise, in DN², plus the quantization variance of 1/12 DN².
        let expected_var = (electrons + sensor.read_noise_e.powi(2)) / sensor.gain_e_per_dn.powi(2) + 1.0 / 12.0;
        assert!((mean - expected_mean).abs() < 0.1, "mean {mean} vs {expected_mean}");
        assert!((var / expected_var - 1.0).abs() < 0.02, "variance {var} vs {expected_var}");
    }

    #[test]
    fn saturates_at_full_well_and_is_deterministic_across_threads() {
        let sensor = SensorModel::default();
        let rates = vec![1e9f32; 64 * 8];
        let frame = sensor.expose(&rates, 64, 1.0, 1, 3);
        assert!(frame.iter().all(|&v| v == sensor.max_dn()), "{:?}", &frame[..4]);
        let rates: Vec<f32> = (0..64 * 64).map(|i| i as f32).collect();
        let single = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(|| sensor.expose(&rates, 64, 0.5, 9, 2));
        let many = rayon::ThreadPoolBuilder::new()
            .num_threads(4)
            .build()
            .unwrap()
            .install(|| sensor.expose(&rates, 64, 0.5, 9, 2));
        assert_eq!(single, many);
    }
}
