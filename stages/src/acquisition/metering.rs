//! Metering by test shots: what a real camera does before a bracket. It takes a short timed
//! exposure of the sample, reads its brightest pixel and the dim end of the lit sample from the
//! noisy raw frame, shortens the shot when it clipped and lengthens it when the signal sat low,
//! and brackets from the last shot. Every test shot costs its exposure and a readout, counted in
//! the acquisition time; none is recorded as a frame.
//!
//! Which pixels are the lit sample comes from the calibrated geometry (the sphere's silhouette
//! and the light's direction at the turntable angle), never from the scene's truth.

use crate::acquisition::devices::{exposure_ladder, MeterReading, RawFrame};
use crate::acquisition::geometry::Setup;

/// The ladder step of the first test shot (16 ms): bright reflection pairs rarely clip there,
/// and one 16× step reaches most of the dim pairs.
const FIRST_SHOT: usize = 4;
/// The ladder step of the longest test shot (1.024 s): longer costs more than it tells.
const LONGEST_SHOT: usize = 10;
/// Ladder steps one retry moves (16×).
const STEP: usize = 4;
/// At most this many test shots per series.
pub const MAX_SHOTS: usize = 4;
/// The dim end of the lit sample: this quantile of its pixels (what the bracket's longest
/// exposure lifts to half full scale).
const DIM_QUANTILE: f64 = 0.1;

/// What metering needs to know of the sensor and the sample.
#[derive(Debug, Clone, PartialEq)]
pub struct TestShotMeter {
    pub setup: Setup,
    pub bias_dn: f64,
    /// The raw value from which a pixel counts as clipped.
    pub clip_dn: f64,
}

/// What one test shot shows, in DN above bias.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShotStats {
    pub clipped: bool,
    pub peak_dn: f64,
    pub dim_dn: f64,
}

impl TestShotMeter {
    /// The pixels that see the sample lit at a turntable angle (row-major).
    pub fn lit_pixels(&self, angle_deg: f64) -> Vec<bool> {
        self.setup.pixels(angle_deg).iter().map(|p| p.is_some_and(|p| p.wi[2] > 0.0 && p.wo[2] > 0.0)).collect()
    }

    /// The brightest pixel of the frame and the dim end of the lit sample.
    pub fn stats(&self, frame: &RawFrame, lit: &[bool]) -> ShotStats {
        let clipped = frame.pixels.iter().any(|&dn| dn as f64 >= self.clip_dn);
        let peak_dn = frame.pixels.iter().map(|&dn| dn as f64 - self.bias_dn).fold(0.0, f64::max);
        let mut lit_signal: Vec<f64> =
            frame.pixels.iter().zip(lit).filter(|(_, &l)| l).map(|(&dn, _)| dn as f64 - self.bias_dn).collect();
        let dim_dn = if lit_signal.is_empty() {
            0.0
        } else {
            let rank = ((lit_signal.len() as f64 * DIM_QUANTILE) as usize).min(lit_signal.len() - 1);
            *lit_signal.select_nth_unstable_by(rank, f64::total_cmp).1
        };
        ShotStats { clipped, peak_dn, dim_dn: dim_dn.max(0.0) }
    }
}

/// Chooses test shots: shorter by 16× after a clipped one, longer by 16× while the signal would
/// still fit (never back up to a length that clipped), at most [`MAX_SHOTS`].
#[derive(Debug, Clone)]
pub struct ShotSequence {
    step: usize,
    shots: usize,
    /// The shortest step that clipped so far.
    clipped_at: Option<usize>,
}

impl Default for ShotSequence {
    fn default() -> Self {
        ShotSequence { step: FIRST_SHOT, shots: 0, clipped_at: None }
    }
}

impl ShotSequence {
    /// Starts where the last series' metering ended: neighbouring settings of a session are
    /// alike in brightness, so one shot usually suffices.
    pub fn starting_at(step: usize) -> ShotSequence {
        ShotSequence { step: step.min(LONGEST_SHOT), ..ShotSequence::default() }
    }

    /// The ladder step of the current (after `observe` returned a reading: the last) test shot.
    pub fn step(&self) -> usize {
        self.step
    }

    /// The exposure of the next test shot, seconds.
    pub fn exposure_s(&self) -> f64 {
        exposure_ladder()[self.step]
    }

    /// Takes in what the last shot showed; returns the reading when metering is done.
    pub fn observe(&mut self, stats: ShotStats, usable_dn: f64) -> Option<MeterReading> {
        self.shots += 1;
        let exposure_s = self.exposure_s();
        let reading = MeterReading {
            peak_dn_per_s: if stats.clipped { f64::INFINITY } else { stats.peak_dn / exposure_s },
            dim_dn_per_s: stats.dim_dn / exposure_s,
        };
        if self.shots >= MAX_SHOTS {
            return Some(reading);
        }
        if stats.clipped {
            self.clipped_at = Some(self.step);
            if self.step == 0 {
                return Some(reading);
            }
            self.step = self.step.saturating_sub(STEP);
            return None;
        }
        let longer = (self.step + STEP).min(LONGEST_SHOT);
        let fits = stats.peak_dn * (exposure_ladder()[longer] / exposure_s) <= usable_dn;
        let allowed = self.clipped_at.is_none_or(|c| longer < c);
        if longer > self.step && fits && allowed {
            self.step = longer;
            return None;
        }
        Some(reading)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(clipped: bool, peak_dn: f64, dim_dn: f64) -> ShotStats {
        ShotStats { clipped, peak_dn, dim_dn }
    }

    #[test]
    fn a_well_exposed_first_shot_is_the_only_one() {
        let mut shots = ShotSequence::default();
        assert_eq!(shots.exposure_s(), 0.016);
        // 16× longer would clip (5,000 · 16 > 13,000): read at 16 ms.
        let reading = shots.observe(stats(false, 5_000.0, 100.0), 13_000.0).expect("done after one shot");
        assert_eq!(reading.peak_dn_per_s, 5_000.0 / 0.016);
        assert_eq!(reading.dim_dn_per_s, 100.0 / 0.016);
    }

    #[test]
    fn a_clipped_shot_is_retaken_shorter_and_never_lengthened_back() {
        let mut shots = ShotSequence::default();
        assert!(shots.observe(stats(true, 16_000.0, 900.0), 13_000.0).is_none());
        assert_eq!(shots.exposure_s(), 0.001);
        // Little signal at 1 ms, but 16 ms clipped: no going back.
        let reading = shots.observe(stats(false, 300.0, 20.0), 13_000.0).expect("done");
        assert_eq!(reading.peak_dn_per_s, 300.0 / 0.001);
        // Clipped even at 1 ms: the peak is unknown, the bracket starts at the shortest.
        let mut blinding = ShotSequence::starting_at(0);
        assert!(blinding.observe(stats(true, 16_000.0, 9_000.0), 13_000.0).unwrap().peak_dn_per_s.is_infinite());
    }

    #[test]
    fn a_dim_shot_is_lengthened_up_to_the_longest_test_shot() {
        let mut shots = ShotSequence::default();
        assert!(shots.observe(stats(false, 40.0, 2.0), 13_000.0).is_none());
        assert_eq!(shots.exposure_s(), 0.256);
        assert!(shots.observe(stats(false, 640.0, 32.0), 13_000.0).is_none());
        assert_eq!(shots.exposure_s(), 1.024, "16 s would be longer than the longest test shot");
        let reading = shots.observe(stats(false, 2_560.0, 128.0), 13_000.0).expect("at the longest");
        assert_eq!(reading.dim_dn_per_s, 128.0 / 1.024);
    }

    #[test]
    fn the_lit_sample_follows_the_light() {
        let meter = TestShotMeter { setup: Setup::new(32, 32), bias_dn: 200.0, clip_dn: 16_383.0 };
        let sphere = meter.setup.pixels(0.0).iter().filter(|p| p.is_some()).count();
        let lit_front = meter.lit_pixels(0.0).iter().filter(|&&l| l).count();
        let lit_side = meter.lit_pixels(90.0).iter().filter(|&&l| l).count();
        assert_eq!(lit_front, sphere, "light from the camera lights all it sees");
        assert!((lit_side as f64 / sphere as f64 - 0.5).abs() < 0.08, "{lit_side} of {sphere}");
    }
}
