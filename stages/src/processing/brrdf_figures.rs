//! Pictures of a binned BRRDF as the paper shows them: per wavelength pair a slice of the grid at
//! a fixed third coordinate (θ_d = 30° for Rusinkiewicz bins, θ_o = 30° for angle bins), and the
//! reradiation matrix at one direction pair as a heat map over λ_i and λ_o. Each is measured
//! beside the truth and their difference where the material is known.

use super::binning::{self, Parameterization};
use crate::acquisition::materials::Material;
use crate::acquisition::spectra::{self, Excitation, Pair};
use crate::images::figure::{self, Drawn, HeatMap, Matrices, Scale};
use crate::schema::brrdf::HighlightLobe;

/// The binned tensor with what is needed to read it.
pub struct View<'a> {
    pub tensor: &'a [f32],
    pub bins: usize,
    pub parameterization: Parameterization,
    pub pairs: &'a [Pair],
    /// The analytic material it samples, when known.
    pub truth: Option<&'a Material>,
    /// The fitted highlight lobe the grid is a residual of, if any.
    pub lobe: Option<&'a HighlightLobe>,
    pub material_name: &'a str,
}

/// The direction pair the reradiation matrix is shown at: ω_i at θ 30°, φ 0°; ω_o at θ 30°,
/// φ 90° — away from the highlight, where fluorescence is not hidden under reflection.
const MATRIX_AT: ([f64; 3], [f64; 3]) = {
    let (s, c) = (0.5, 0.8660254037844387);
    ([s, 0.0, c], [0.0, s, c])
};

/// Decades shown below the largest value on log scales.
const DECADES: f64 = 3.0;

impl View<'_> {
    fn cells(&self) -> usize {
        self.bins.pow(3)
    }

    /// The BRRDF of pair `k` at a bin: the grid's value, plus the lobe at the bin's centre.
    fn value(&self, k: usize, bin: usize) -> f64 {
        let grid = self.tensor[k * self.cells() + bin] as f64;
        match self.lobe {
            Some(lobe) => {
                let (wi, wo) = self.parameterization.directions(binning::bin_centre(bin, self.bins));
                grid + if wi[2] > 0.0 && wo[2] > 0.0 { lobe.value(k, wi, wo) } else { 0.0 }
            }
            None => grid,
        }
    }

    fn pair_index(&self, excitation: f64, emission: f64) -> Option<usize> {
        self.pairs.iter().position(|p| p.excitation == Excitation::Band(excitation) && p.emission == emission)
    }

    /// The truth of pair `k` at a bin's centre (or NaN where a direction is below the surface).
    fn truth_at(&self, material: &Material, k: usize, bin: usize) -> f64 {
        let (wi, wo) = self.parameterization.directions(binning::bin_centre(bin, self.bins));
        if wi[2] <= 0.0 || wo[2] <= 0.0 {
            return f64::NAN;
        }
        let (o, i) = band_indices(&self.pairs[k]);
        material.band_matrix(wi, wo)[o][i]
    }

    /// The diagonal pair at 560 nm and the fluorescent pair (Stokes shift of 40 nm or more, past
    /// the reach of the filters' reflection leak) with the most energy in the grid.
    pub fn slice_pairs(&self) -> Vec<usize> {
        let cells = self.cells();
        let mut chosen: Vec<usize> = self.pair_index(560.0, 560.0).into_iter().collect();
        let energy =
            |k: usize| self.tensor[k * cells..(k + 1) * cells].iter().map(|&v| (v as f64).max(0.0)).sum::<f64>();
        let fluorescent = (0..self.pairs.len())
            .filter(|&k| self.pairs[k].emission - self.pairs[k].excitation.wavelength() >= 40.0)
            .max_by(|&a, &b| energy(a).total_cmp(&energy(b)));
        chosen.extend(fluorescent);
        chosen
    }

    /// One pair on the plane of the first and third coordinates, the second fixed near 30°.
    pub fn slice(&self, k: usize) -> Result<Drawn, String> {
        let n = self.bins;
        let fixed = ((30.0 / 90.0) * n as f64) as usize;
        let bin = |a: usize, c: usize| (a * n + fixed.min(n - 1)) * n + c;
        let measured: Vec<f64> = (0..n * n).map(|p| self.value(k, bin(p / n, p % n))).collect();
        let truth: Option<Vec<f64>> =
            self.truth.map(|m| (0..n * n).map(|p| self.truth_at(m, k, bin(p / n, p % n))).collect());
        let (a_name, b_name, c_name) = axis_names(self.parameterization);
        let centre_b = (fixed as f64 + 0.5) / n as f64 * 90.0;
        let pair = &self.pairs[k];
        let title = format!("{}: BRRDF {} at {b_name} ≈ {centre_b:.0}°", self.material_name, pair.label());
        let notes = vec![
            format!(
                "{n}³ bins ({}); empty bins are filled by diffusion; values: reradiation matrix entry R (sr⁻¹)",
                parameterization_name(self.parameterization)
            ),
            "truth black, difference grey: a bin whose centre has a direction below the surface".into(),
        ];
        let cell = (256 / n).max(2) as f64;
        let panels = panels(measured, truth, n, n, "R (sr⁻¹)");
        figure::matrices(&Matrices {
            title,
            notes,
            x_label: format!("{c_name} (°)"),
            y_label: format!("{a_name} (°)"),
            x_ticks: degree_ticks(n, 180.0, false),
            y_ticks: degree_ticks(n, 90.0, self.parameterization == Parameterization::Rusinkiewicz),
            panels,
            cell,
        })
    }

    /// The 17 × 18 reradiation matrix at `MATRIX_AT`, emission increasing upwards.
    pub fn reradiation_matrix(&self) -> Result<Drawn, String> {
        let (wi, wo) = MATRIX_AT;
        let coordinates = self.parameterization.coordinates(wi, wo);
        let bin = binning::bin_of(coordinates, self.bins).ok_or("the matrix direction is outside the grid")?;
        let (emission, excitation) = (spectra::emission_bands(), spectra::excitation_bands());
        let (rows, columns) = (emission.len(), excitation.len());
        let cell_of = |r: usize, c: usize| (rows - 1 - r, c);
        let mut measured = vec![f64::NAN; rows * columns];
        let mut truth = self.truth.map(|_| vec![f64::NAN; rows * columns]);
        let truth_matrix = self.truth.map(|m| {
            let (wi, wo) = self.parameterization.directions(binning::bin_centre(bin, self.bins));
            m.band_matrix(wi, wo)
        });
        for (k, pair) in self.pairs.iter().enumerate() {
            let (o, i) = band_indices(pair);
            let (r, c) = cell_of(o, i);
            measured[r * columns + c] = self.value(k, bin);
            if let (Some(t), Some(m)) = (truth.as_mut(), &truth_matrix) {
                t[r * columns + c] = m[o][i];
            }
        }
        let x_ticks = (0..columns).step_by(4).map(|c| (c as f64 + 0.5, format!("{}", excitation[c]))).collect();
        let y_ticks =
            (0..rows).step_by(4).map(|o| (cell_of(o, 0).0 as f64 + 0.5, format!("{}", emission[o]))).collect();
        figure::matrices(&Matrices {
            title: format!("{}: reradiation matrix at one direction pair", self.material_name),
            notes: vec![
                "ω_i at θ 30°, φ 0°; ω_o at θ 30°, φ 90° (the bin holding them); the diagonal is reflection, below it fluorescence".into(),
                "black (grey in the difference): no such pair (anti-Stokes, λ_o < λ_i); black also: ≤ 0 (noise) or below the scale".into(),
            ],
            x_label: "excitation λ_i (nm)".into(),
            y_label: "emission λ_o (nm)".into(),
            x_ticks,
            y_ticks,
            panels: panels(measured, truth, rows, columns, "R (sr⁻¹)"),
            cell: 16.0,
        })
    }
}

/// Measured, and with truth also truth and measured − truth, on one log scale.
fn panels(measured: Vec<f64>, truth: Option<Vec<f64>>, rows: usize, columns: usize, quantity: &str) -> Vec<HeatMap> {
    let finite_max = |v: &[f64]| v.iter().copied().filter(|x| x.is_finite()).fold(0.0f64, f64::max);
    let max = finite_max(&measured).max(truth.as_deref().map_or(0.0, finite_max));
    let log = Scale::Log { max, decades: DECADES };
    let map = |title: &str, values: Vec<f64>, scale: Scale, quantity: String| HeatMap {
        title: title.into(),
        values,
        rows,
        columns,
        scale,
        quantity,
    };
    let Some(truth) = truth else {
        return vec![map("measured", measured, log, format!("{quantity}, log scale"))];
    };
    let difference: Vec<f64> = measured.iter().zip(&truth).map(|(m, t)| m - t).collect();
    let limit = difference.iter().copied().filter(|d| d.is_finite()).fold(0.0f64, |a, d| a.max(d.abs()));
    let limit = if limit > 0.0 { limit } else { 1.0 };
    vec![
        map("measured", measured, log, format!("{quantity}, log scale")),
        map("truth (analytic material)", truth, log, format!("{quantity}, log scale")),
        map("measured − truth", difference, Scale::Diverging { limit }, quantity.to_string()),
    ]
}

/// (emission row, excitation column) of a pair in the 17 × 18 band matrix.
pub(crate) fn band_indices(pair: &Pair) -> (usize, usize) {
    let o = ((pair.emission - 400.0) / spectra::BAND_WIDTH).round() as usize;
    let i = ((pair.excitation.wavelength() - 380.0) / spectra::BAND_WIDTH).round() as usize;
    (o, i)
}

fn axis_names(p: Parameterization) -> (&'static str, &'static str, &'static str) {
    match p {
        Parameterization::Rusinkiewicz => ("θ_h", "θ_d", "φ_d"),
        Parameterization::Angles => ("θ_i", "θ_o", "Δφ"),
    }
}

fn parameterization_name(p: Parameterization) -> &'static str {
    match p {
        Parameterization::Rusinkiewicz => "Rusinkiewicz, θ_h warped as √θ_h",
        Parameterization::Angles => "θ_i, θ_o, Δφ",
    }
}

/// Ticks along an axis of `n` bins spanning 0 to `span` degrees (warped as √ when `sqrt`).
fn degree_ticks(n: usize, span: f64, sqrt: bool) -> Vec<(f64, String)> {
    let marks: &[f64] = if sqrt { &[0.0, 2.0, 10.0, 25.0, 45.0, 90.0] } else { &[0.0, 45.0, 90.0, 135.0, 180.0] };
    marks
        .iter()
        .filter(|&&d| d <= span)
        .map(|&d| {
            let t = if sqrt { (d / span).sqrt() } else { d / span };
            (t * n as f64, format!("{d}"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn band_indices_match_the_band_grids() {
        let pair = Pair { excitation: Excitation::Band(440.0), emission: 540.0 };
        let (o, i) = band_indices(&pair);
        assert_eq!(spectra::emission_bands()[o], 540.0);
        assert_eq!(spectra::excitation_bands()[i], 440.0);
        // Every pair of the grid (resample's truth errors index the band matrix this way).
        for pair in spectra::all_pairs() {
            let (o, i) = band_indices(&pair);
            assert_eq!(spectra::emission_bands()[o], pair.emission, "{}", pair.label());
            assert_eq!(spectra::excitation_bands()[i], pair.excitation.wavelength(), "{}", pair.label());
        }
    }

    #[test]
    fn the_difference_panel_is_measured_minus_truth_on_a_symmetric_scale() {
        let panels = panels(vec![1.0, 0.5, f64::NAN], Some(vec![0.75, 0.5, 0.2]), 1, 3, "R");
        assert_eq!(panels.len(), 3);
        assert_eq!(panels[2].values[..2], [0.25, 0.0]);
        assert!(panels[2].values[2].is_nan());
        assert!(matches!(panels[2].scale, Scale::Diverging { limit } if limit == 0.25));
        assert!(matches!(panels[0].scale, Scale::Log { max, .. } if max == 1.0));
        assert_eq!(super::panels(vec![1.0], None, 1, 1, "R").len(), 1);
    }

    /// Figures of a grid holding the truth at its bin centres name their axes, pairs and scales.
    #[test]
    fn figures_name_their_axes_pairs_and_scales() {
        let material = crate::acquisition::materials::by_name("fluorescent_yellow").unwrap();
        let pairs = spectra::all_pairs();
        let bins = 8;
        let cells = bins * bins * bins;
        let mut view = View {
            tensor: &[],
            bins,
            parameterization: Parameterization::Rusinkiewicz,
            pairs: &pairs,
            truth: Some(&material),
            lobe: None,
            material_name: "fluorescent_yellow",
        };
        let mut tensor = vec![0.0f32; pairs.len() * cells];
        for bin in 0..cells {
            for k in 0..pairs.len() {
                let t = view.truth_at(&material, k, bin);
                tensor[k * cells + bin] = if t.is_finite() { t as f32 } else { 0.0 };
            }
        }
        view.tensor = &tensor;
        let chosen = view.slice_pairs();
        assert_eq!(chosen.len(), 2);
        let slice = view.slice(chosen[1]).unwrap();
        for word in
            ["measured", "truth (analytic material)", "measured − truth", "θ_h (°)", "φ_d (°)", "R (sr⁻¹), log scale"]
        {
            assert!(slice.svg.contains(&crate::images::svg::escape(word)), "slice lacks `{word}`");
        }
        let matrix = view.reradiation_matrix().unwrap();
        for word in ["excitation λ_i (nm)", "emission λ_o (nm)", ">380<", ">400<"] {
            assert!(matrix.svg.contains(word), "matrix lacks `{word}`");
        }
    }
}
