//! How the stages report an error against a truth, one definition for all of them.

/// A class of samples (a pair, or pairs near the diagonal) carries signal when its truth reaches
/// this fraction of the reference's: 60 dB below it. Below, a relative error or a PSNR with that
/// class's own peak measures noise against almost nothing (10⁵⁶ was printed for a material with
/// no fluorescence next to the diagonal); it is not reported (NaN, shown as null).
pub const SIGNAL_FLOOR: f64 = 1e-3;

/// √(Σ error² / Σ truth²) of `count` samples, NaN where their RMS truth is below
/// [`SIGNAL_FLOOR`] × `reference_rms` (or zero).
pub fn relative_rmse(error2: f64, truth2: f64, count: usize, reference_rms: f64) -> f64 {
    let rms = if count > 0 { (truth2 / count as f64).sqrt() } else { 0.0 };
    if truth2 > 0.0 && rms >= SIGNAL_FLOOR * reference_rms {
        (error2 / truth2).sqrt()
    } else {
        f64::NAN
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_relative_error_needs_a_truth_above_the_floor() {
        assert!((relative_rmse(1e-4, 1.0, 10, 1.0) - 0.01).abs() < 1e-15);
        // RMS truth 10⁻³·⁵ of the reference: below the floor.
        assert!(relative_rmse(1e-8, 10.0 * 1e-7, 10, 1.0).is_nan());
        assert!(relative_rmse(1e-8, 0.0, 10, 1.0).is_nan() && relative_rmse(0.0, 0.0, 0, 0.0).is_nan());
    }
}
