//! How the stages report an error against a truth, one definition for all of them.

/// A class of samples (a pair, or pairs near the diagonal) carries signal when its truth reaches
/// this fraction of the reference's: 60 dB below it. Below, a relative error or a PSNR with that
/// class's own peak measures noise against almost nothing (10⁵⁶ was printed for a material with
/// no fluorescence next to the diagonal); it is not reported (NaN, shown as null).
pub const SIGNAL_FLOOR: f64 = 1e-3;

/// The median of sorted values (NaN when there are none): the middle one, or the mean of the
/// middle two.
pub fn median_of_sorted(sorted: &[f64]) -> f64 {
    match sorted.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => sorted[n / 2],
        n => 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]),
    }
}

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

/// The true material a record names, to compare with: `Ok(None)` when it names none (a lab
/// recording), `Err(warning)` when it names one this project cannot build — truth metrics are
/// then off, and the stage says so rather than leaving them out in silence.
pub fn truth_material(named: Option<&str>) -> Result<Option<crate::acquisition::materials::Material>, String> {
    let Some(name) = named else { return Ok(None) };
    crate::acquisition::materials::by_name(name).map(Some).ok_or_else(|| {
        let shown: String = name.chars().take(80).collect();
        format!(
            "the truth names the material `{shown}`, which this project does not know (the library: {}; or a \
             material file's definition): truth metrics are off",
            crate::acquisition::materials::LIBRARY.join(", ")
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_unknown_truth_material_is_a_warning_not_a_silence() {
        assert!(truth_material(None).unwrap().is_none());
        assert!(truth_material(Some("fluorescent_yellow")).unwrap().is_some());
        let warning = truth_material(Some("herpiora_coated")).err().unwrap();
        assert!(warning.contains("`herpiora_coated`") && warning.contains("truth metrics are off"), "{warning}");
    }

    #[test]
    fn a_relative_error_needs_a_truth_above_the_floor() {
        assert!((relative_rmse(1e-4, 1.0, 10, 1.0) - 0.01).abs() < 1e-15);
        // RMS truth 10⁻³·⁵ of the reference: below the floor.
        assert!(relative_rmse(1e-8, 10.0 * 1e-7, 10, 1.0).is_nan());
        assert!(relative_rmse(1e-8, 0.0, 10, 1.0).is_nan() && relative_rmse(0.0, 0.0, 0, 0.0).is_nan());
    }
}
