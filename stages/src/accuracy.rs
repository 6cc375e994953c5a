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

/// Error sums of one class of samples (a band, a pair).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ClassErrors {
    pub squared_error: f64,
    pub squared_truth: f64,
    pub count: usize,
}

impl ClassErrors {
    pub fn add(&mut self, squared_error: f64, squared_truth: f64) {
        self.squared_error += squared_error;
        self.squared_truth += squared_truth;
        self.count += 1;
    }

    /// Adds another part's sums (of the same class).
    pub fn merge(&mut self, other: &ClassErrors) {
        self.squared_error += other.squared_error;
        self.squared_truth += other.squared_truth;
        self.count += other.count;
    }

    fn rms_truth(&self) -> f64 {
        if self.count > 0 {
            (self.squared_truth / self.count as f64).sqrt()
        } else {
            0.0
        }
    }
}

/// Classes scored one by one, each against its own level: the median and the worst relative
/// RMSE, which class is worst, and how many were scored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ByClass {
    pub median: f64,
    pub worst: f64,
    pub worst_index: usize,
    pub scored: usize,
}

/// Each class's relative RMSE, over the classes whose RMS truth reaches [`SIGNAL_FLOOR`] of the
/// brightest class's (below, the relative error is noise over nothing). Pooled, the brightest
/// classes set the error; here a dim one counts as much. None when no class carries signal.
pub fn by_class(classes: &[ClassErrors]) -> Option<ByClass> {
    let brightest = classes.iter().map(ClassErrors::rms_truth).fold(0.0, f64::max);
    let mut scored: Vec<(f64, usize)> = classes
        .iter()
        .enumerate()
        .filter(|(_, c)| brightest > 0.0 && c.squared_truth > 0.0 && c.rms_truth() >= SIGNAL_FLOOR * brightest)
        .map(|(k, c)| ((c.squared_error / c.squared_truth).sqrt(), k))
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    let &(worst, worst_index) = scored.last()?;
    let median = median_of_sorted(&scored.iter().map(|s| s.0).collect::<Vec<_>>());
    Some(ByClass { median, worst, worst_index, scored: scored.len() })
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

    /// Classes of different sample counts are held to the floor by their RMS truth; nothing to
    /// score is None, not a perfect score; a NaN error (a bug upstream) is the worst, not hidden.
    #[test]
    fn classes_are_scored_against_their_own_level() {
        let class = |rms: f64, relative_error: f64, count: usize| ClassErrors {
            squared_error: count as f64 * (rms * relative_error).powi(2),
            squared_truth: count as f64 * rms * rms,
            count,
        };
        let classes = [class(1.0, 0.01, 4), class(0.1, 0.03, 400), class(0.002, 0.02, 9), class(5e-4, 0.5, 4)];
        let scored = by_class(&classes).unwrap();
        assert_eq!((scored.scored, scored.worst_index), (3, 1), "{scored:?}");
        assert!((scored.worst - 0.03).abs() < 1e-12 && (scored.median - 0.02).abs() < 1e-12, "{scored:?}");
        assert!(by_class(&[]).is_none() && by_class(&[ClassErrors::default(); 3]).is_none());
        let broken = [class(1.0, 0.01, 4), ClassErrors { squared_error: f64::NAN, ..class(1.0, 0.0, 4) }];
        assert!(by_class(&broken).unwrap().worst.is_nan());
    }
}
