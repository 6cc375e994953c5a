//! A dark level fitted to every dark frame of an angle, instead of one dark frame per exposure.
//!
//! Subtracting one dark frame adds that frame's read noise to the light frame's: for a dim pixel,
//! whose noise is mostly read noise, the variance doubles (the merge's dimmest quartile measured
//! 1.9× the Cramér–Rao bound). The sensor is fitted instead, as astronomers build a master bias
//! and a scaled master dark: each pixel's dark level is `bias_p + slope · t`, with a per-pixel bias
//! (fixed pattern kept) averaged over all n dark frames of the angle, and one dark-current slope
//! shared by every pixel (the median of the pixels' own slopes). A pixel whose own slope departs
//! from the shared one by more than [`HOT_PIXEL_SIGMA`] standard errors is hot: it keeps its own
//! line. The added variance falls from one frame's to about 1/n of it, and the merge accounts for
//! it as what it is: one error common to every exposure of the pixel.

use crate::acquisition::sensor::SensorModel;

/// A pixel's own dark-current slope this many standard errors from the shared one marks it hot
/// (a false alarm once in two million pixels).
pub const HOT_PIXEL_SIGMA: f64 = 5.0;

#[derive(Debug, Clone)]
pub struct FittedDark {
    bias_dn: Vec<f64>,
    /// DN per second: the shared slope, or the pixel's own where it is hot.
    slope_dn_per_s: Vec<f64>,
    hot: Vec<bool>,
    /// Variance of a pixel's bias given the shared slope, DN² (the same for every pixel: the
    /// weights depend only on the exposure times).
    bias_variance: f64,
    /// Covariance of a hot pixel's own (bias, slope): [var b, cov, var s].
    line_covariance: [f64; 3],
    pub frames: usize,
    pub hot_pixels: usize,
}

impl FittedDark {
    /// Fits `frames` (exposure time, raw DN). With a single exposure time bias and dark current
    /// cannot be told apart: the slope is then the sensor's nominal dark current, no pixel can
    /// be found hot, and the level at that time is the frames' mean (exact where the lights were
    /// taken at that time, as such captures take them).
    pub fn fit(frames: &[(f64, &[u16])], sensor: &SensorModel) -> Result<FittedDark, String> {
        let Some(first) = frames.first() else { return Err("no dark frame to fit".into()) };
        let mut times: Vec<f64> = frames.iter().map(|f| f.0).collect();
        times.sort_by(f64::total_cmp);
        times.dedup();
        let pixels = first.1.len();
        if let Some(bad) = frames.iter().find(|f| f.1.len() != pixels) {
            return Err(format!("a dark frame of {} pixels among frames of {pixels}", bad.1.len()));
        }
        // Weights from the nominal sensor: read noise, quantisation and the dark current's shot
        // noise, in DN².
        let gain2 = sensor.gain_e_per_dn * sensor.gain_e_per_dn;
        let weight = |t: f64| {
            gain2
                / (sensor.read_noise_e * sensor.read_noise_e + gain2 / 12.0 + sensor.dark_current_e_per_s * t.max(0.0))
        };
        let (mut s0, mut s1, mut s2) = (0.0, 0.0, 0.0);
        for &(t, _) in frames {
            let w = weight(t);
            (s0, s1, s2) = (s0 + w, s1 + w * t, s2 + w * t * t);
        }
        let det = s0 * s2 - s1 * s1;
        let line_covariance = [s2 / det, -s1 / det, s0 / det];
        let mut y0 = vec![0.0f64; pixels];
        let mut y1 = vec![0.0f64; pixels];
        for &(t, frame) in frames {
            let w = weight(t);
            for (p, &dn) in frame.iter().enumerate() {
                y0[p] += w * dn as f64;
                y1[p] += w * t * dn as f64;
            }
        }
        let (own_slope, shared, hot): (Vec<f64>, f64, Vec<bool>) = if times.len() < 2 {
            let nominal = sensor.dark_current_e_per_s / sensor.gain_e_per_dn;
            (vec![nominal; pixels], nominal, vec![false; pixels])
        } else {
            let own: Vec<f64> = (0..pixels).map(|p| (s0 * y1[p] - s1 * y0[p]) / det).collect();
            let shared = median(&own);
            let limit = HOT_PIXEL_SIGMA * line_covariance[2].sqrt();
            let hot = own.iter().map(|s| (s - shared).abs() > limit).collect();
            (own, shared, hot)
        };
        let slope_dn_per_s: Vec<f64> =
            own_slope.iter().zip(&hot).map(|(&own, &is_hot)| if is_hot { own } else { shared }).collect();
        let bias_dn: Vec<f64> = (0..pixels).map(|p| (y0[p] - slope_dn_per_s[p] * s1) / s0).collect();
        let hot_pixels = hot.iter().filter(|&&h| h).count();
        Ok(FittedDark {
            bias_dn,
            slope_dn_per_s,
            hot,
            bias_variance: 1.0 / s0,
            line_covariance,
            frames: frames.len(),
            hot_pixels,
        })
    }

    pub fn pixels(&self) -> usize {
        self.bias_dn.len()
    }

    /// The dark level of pixel `p` at exposure `t`, DN.
    pub fn level(&self, p: usize, t: f64) -> f64 {
        self.bias_dn[p] + self.slope_dn_per_s[p] * t
    }

    /// Variance (DN²-weighted, in (DN/s)²) that the fitted level adds to a rate estimated as
    /// Σ wⱼ xⱼ / Σ wⱼ with xⱼ = (dnⱼ − level(tⱼ)) / tⱼ: an error δb in the bias moves every xⱼ by
    /// −δb/tⱼ, one in the slope by −δs, so the rate moves by −(δb·A + δs) with
    /// A = Σ wⱼ/tⱼ / Σ wⱼ (`inverse_time`). Multiply by gain² for electrons.
    pub fn rate_variance(&self, p: usize, inverse_time: f64) -> f64 {
        if self.hot[p] {
            let [vb, cov, vs] = self.line_covariance;
            inverse_time * inverse_time * vb + 2.0 * inverse_time * cov + vs
        } else {
            inverse_time * inverse_time * self.bias_variance
        }
    }
}

fn median(values: &[f64]) -> f64 {
    let mut sorted: Vec<f64> = values.iter().copied().filter(|v| v.is_finite()).collect();
    if sorted.is_empty() {
        return 0.0;
    }
    let middle = sorted.len() / 2;
    let (_, m, _) = sorted.select_nth_unstable_by(middle, f64::total_cmp);
    *m
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Dark frames of a sensor with a fixed bias pattern and a few hot pixels, drawn independently
    /// of the fit: bias 200 + (p mod 7) DN, dark current 5 e⁻/s (hot pixels 2000 e⁻/s), Gaussian
    /// read noise and Poisson dark shot noise from a small generator of its own.
    fn frames(times: &[f64], pixels: usize, seed: u64) -> (Vec<Vec<u16>>, SensorModel) {
        let sensor = SensorModel::default();
        let mut state = seed;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut normal = move || {
            let (u, v) = (uniform().max(1e-300), uniform());
            (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos()
        };
        let frames = times
            .iter()
            .map(|&t| {
                (0..pixels)
                    .map(|p| {
                        let current = if p % 97 == 3 { 2000.0 } else { sensor.dark_current_e_per_s };
                        let mean_e = current * t;
                        let electrons = mean_e + mean_e.sqrt() * normal() + sensor.read_noise_e * normal();
                        let dn = 200.0 + (p % 7) as f64 + electrons / sensor.gain_e_per_dn;
                        dn.round().clamp(0.0, 16383.0) as u16
                    })
                    .collect()
            })
            .collect();
        (frames, sensor)
    }

    #[test]
    fn the_fit_keeps_the_pattern_finds_hot_pixels_and_averages_the_noise() {
        let times = [0.001, 0.004, 0.016, 0.064, 0.256, 1.024, 4.096, 16.0];
        let pixels = 20_000;
        let (darks, sensor) = frames(&times, pixels, 7);
        let input: Vec<(f64, &[u16])> = times.iter().zip(&darks).map(|(&t, f)| (t, f.as_slice())).collect();
        let fit = FittedDark::fit(&input, &sensor).unwrap();
        let hot = (0..pixels).filter(|p| p % 97 == 3).count();
        assert_eq!(fit.hot_pixels, hot, "every hot pixel found, no false alarm");
        // Against the sensor's true dark level at 16 s, held out of nothing but drawn afresh.
        let (fresh, _) = frames(&[16.0], pixels, 99);
        let true_level = |p: usize| {
            let current = if p % 97 == 3 { 2000.0 } else { sensor.dark_current_e_per_s };
            200.0 + (p % 7) as f64 + current * 16.0 / sensor.gain_e_per_dn
        };
        let normal: Vec<usize> = (0..pixels).filter(|p| p % 97 != 3).collect();
        let mse_fit =
            normal.iter().map(|&p| (fit.level(p, 16.0) - true_level(p)).powi(2)).sum::<f64>() / normal.len() as f64;
        let mse_frame =
            normal.iter().map(|&p| (fresh[0][p] as f64 - true_level(p)).powi(2)).sum::<f64>() / normal.len() as f64;
        // One frame's variance is (8² + 80 + 2.75²/12)/2.75² ≈ 19 DN²; the fit's about 1/8 of the
        // read part and a sliver of the shot part.
        assert!(mse_frame > 15.0 && mse_fit < mse_frame / 5.0, "fit {mse_fit} DN², one frame {mse_frame} DN²");
        let predicted = fit.rate_variance(normal[0], 1.0 / 16.0) * 16.0 * 16.0;
        assert!((mse_fit / predicted - 1.0).abs() < 0.3, "the stated variance {predicted} vs measured {mse_fit}");
        let hot_error = (fit.level(3, 16.0) - true_level(3)).abs();
        assert!(hot_error < 5.0 * (fit.rate_variance(3, 1.0 / 16.0)).sqrt() * 16.0, "hot pixel off by {hot_error} DN");
    }

    #[test]
    fn one_exposure_time_averages_its_frames_and_mismatched_frames_are_errors() {
        let (darks, sensor) = frames(&[0.1, 0.1], 10, 1);
        let input: Vec<(f64, &[u16])> = darks.iter().map(|f| (0.1, f.as_slice())).collect();
        let fit = FittedDark::fit(&input, &sensor).unwrap();
        for (p, (&first, &second)) in darks[0].iter().zip(&darks[1]).enumerate() {
            let mean = (first as f64 + second as f64) / 2.0;
            assert!((fit.level(p, 0.1) - mean).abs() < 1e-9, "pixel {p}: {} vs {mean}", fit.level(p, 0.1));
        }
        assert_eq!(fit.hot_pixels, 0);
        assert!(FittedDark::fit(&[], &sensor).unwrap_err().contains("no dark frame"));
        let short = [0u16; 5];
        let mixed: Vec<(f64, &[u16])> = vec![(0.1, darks[0].as_slice()), (0.2, &short)];
        assert!(FittedDark::fit(&mixed, &sensor).unwrap_err().contains("5 pixels"));
    }
}
