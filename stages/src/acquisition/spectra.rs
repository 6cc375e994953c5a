//! Spectra of the acquisition setup (Hullin et al. 2010, Fig. 3): the band grid, the xenon lamp,
//! near-UV LEDs, tunable filters with crosstalk, and the camera's quantum efficiency. Every
//! spectrum is sampled on one 1 nm grid, [`GRID_START`]..=[`GRID_END`], so integrals are sums.

use serde::{Deserialize, Serialize};

pub const GRID_START: f64 = 340.0;
pub const GRID_END: f64 = 800.0;
pub const GRID_STEP: f64 = 1.0;
pub const GRID_LEN: usize = 461;

/// Excitation band centres λ_i: 380..=720 nm in 20 nm steps.
pub fn excitation_bands() -> Vec<f64> {
    (0..18).map(|i| 380.0 + 20.0 * i as f64).collect()
}

/// Emission band centres λ_o: 400..=720 nm in 20 nm steps.
pub fn emission_bands() -> Vec<f64> {
    (0..17).map(|i| 400.0 + 20.0 * i as f64).collect()
}

/// Nominal width of a band (the spacing of the grid of centres).
pub const BAND_WIDTH: f64 = 20.0;

/// Near-UV LEDs on the wheel: 370..=420 nm in 10 nm steps.
pub fn led_wavelengths() -> Vec<f64> {
    (0..6).map(|i| 370.0 + 10.0 * i as f64).collect()
}

/// The 170 measurable pairs (λ_i, λ_o) with λ_o ≥ λ_i, ordered by λ_i then λ_o.
pub fn all_pairs() -> Vec<Pair> {
    let mut pairs = vec![];
    for &excitation in &excitation_bands() {
        for &emission in &emission_bands() {
            if emission >= excitation {
                pairs.push(Pair { excitation: Excitation::Band(excitation), emission });
            }
        }
    }
    pairs
}

/// What lights the sample: a band of the tunable filter on the xenon lamp, or an LED.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Excitation {
    Band(f64),
    Led(f64),
}

impl Excitation {
    pub fn wavelength(&self) -> f64 {
        match *self {
            Excitation::Band(nm) | Excitation::Led(nm) => nm,
        }
    }

    /// "450" for a band, "LED 400" for an LED (nm).
    pub fn label(&self) -> String {
        match self {
            Excitation::Band(nm) => format!("{nm}"),
            Excitation::Led(nm) => format!("LED {nm}"),
        }
    }
}

/// One wavelength pair: excitation and the emission band the camera filter passes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pair {
    pub excitation: Excitation,
    pub emission: f64,
}

/// Fluorescence whose Stokes shift exceeds two bands (40 nm): away from where the filters'
/// passbands overlap the diagonal, so no reflection leaks into it. The near/far split of every
/// fluorescence metric, and what `select_pairs` anchors on.
pub fn is_far_fluorescence(excitation_nm: f64, emission_nm: f64) -> bool {
    emission_nm - excitation_nm > 2.0 * BAND_WIDTH
}

impl Pair {
    /// Fluorescence far from the diagonal ([`is_far_fluorescence`]).
    pub fn is_far_fluorescence(&self) -> bool {
        is_far_fluorescence(self.excitation.wavelength(), self.emission)
    }

    /// "450→520 nm": excitation → emission, as figures and messages name a pair.
    pub fn label(&self) -> String {
        format!("{}→{} nm", self.excitation.label(), self.emission)
    }

    /// Whether the pair preserves wavelength (where reflection, and the highlight, is).
    pub fn is_diagonal(&self) -> bool {
        self.excitation == Excitation::Band(self.emission)
    }
}

pub fn grid_wavelength(index: usize) -> f64 {
    GRID_START + GRID_STEP * index as f64
}

/// A spectrum sampled on the common grid.
#[derive(Debug, Clone, PartialEq)]
pub struct Spectrum(pub Vec<f64>);

impl Spectrum {
    pub fn from_fn(f: impl Fn(f64) -> f64) -> Spectrum {
        Spectrum((0..GRID_LEN).map(|i| f(grid_wavelength(i))).collect())
    }

    /// Linear interpolation between grid samples; zero outside the grid.
    pub fn at(&self, nm: f64) -> f64 {
        let x = (nm - GRID_START) / GRID_STEP;
        if !(0.0..=(GRID_LEN - 1) as f64).contains(&x) {
            return 0.0;
        }
        let i = (x.floor() as usize).min(GRID_LEN - 2);
        let f = x - i as f64;
        self.0[i] * (1.0 - f) + self.0[i + 1] * f
    }

    pub fn times(&self, other: &Spectrum) -> Spectrum {
        Spectrum(self.0.iter().zip(&other.0).map(|(a, b)| a * b).collect())
    }

    /// ∫ s(λ) dλ over the grid (rectangle rule at 1 nm; the spectra are smooth at that scale).
    pub fn integral(&self) -> f64 {
        self.0.iter().sum::<f64>() * GRID_STEP
    }
}

fn gaussian(nm: f64, centre: f64, fwhm: f64) -> f64 {
    let sigma = fwhm / 2.354_820_045;
    (-0.5 * ((nm - centre) / sigma).powi(2)).exp()
}

fn smoothstep(nm: f64, edge: f64, width: f64) -> f64 {
    1.0 / (1.0 + (-(nm - edge) / width).exp())
}

/// Relative spectral power of the xenon arc lamp as it reaches the sample: flat in the visible,
/// falling off in the blue and near UV (lamp window and optics).
pub fn xenon_lamp() -> Spectrum {
    Spectrum::from_fn(|nm| smoothstep(nm, 400.0, 18.0) * (1.0 + 0.04 * gaussian(nm, 470.0, 40.0)))
}

/// An LED's spectral power: a 15 nm FWHM line, scaled so that its integral matches the lamp
/// through a 20 nm band at 550 nm (a fair UV source; documented in the capture README section).
pub fn led(centre: f64) -> Spectrum {
    let line = Spectrum::from_fn(|nm| gaussian(nm, centre, 15.0));
    let target = xenon_lamp().times(&tunable_filter(550.0)).integral();
    let scale = target / line.integral();
    Spectrum(line.0.into_iter().map(|v| v * scale).collect())
}

/// Fraction of a filter's peak transmission leaking into each neighbouring band.
pub const FILTER_CROSSTALK: f64 = 0.01;
/// Passband width (FWHM) of the tunable filters.
pub const FILTER_FWHM: f64 = 15.0;

/// A liquid-crystal tunable filter tuned to `centre`: a 15 nm FWHM passband with 60 % peak
/// transmission and 1 % crosstalk into the neighbouring 20 nm bands on each side.
pub fn tunable_filter(centre: f64) -> Spectrum {
    filter_shape(centre, FILTER_FWHM, FILTER_CROSSTALK, 0.6)
}

/// The tunable-filter model with explicit parameters (as a dataset records them).
pub fn filter_shape(centre: f64, fwhm: f64, crosstalk: f64, peak: f64) -> Spectrum {
    Spectrum::from_fn(|nm| {
        peak * (gaussian(nm, centre, fwhm)
            + crosstalk * (gaussian(nm, centre - BAND_WIDTH, fwhm) + gaussian(nm, centre + BAND_WIDTH, fwhm)))
    })
}

/// Camera response through the emission filter, in photons: filter × QE × λ/560 nm.
pub fn photon_response(filter: &Spectrum, quantum_efficiency: &Spectrum) -> Spectrum {
    Spectrum((0..GRID_LEN).map(|i| filter.0[i] * quantum_efficiency.0[i] * grid_wavelength(i) / 560.0).collect())
}

/// Quantum efficiency of the monochrome CCD (electrons per photon): a broad curve peaking at
/// 0.6 near 550 nm, low in the UV and the near infrared.
pub fn camera_quantum_efficiency() -> Spectrum {
    Spectrum::from_fn(|nm| 0.6 * (-0.5 * ((nm - 550.0) / 140.0).powi(2)).exp() * smoothstep(nm, 360.0, 12.0))
}

/// The excitation spectrum reaching the sample for an excitation setting.
pub fn excitation_spectrum(excitation: Excitation) -> Spectrum {
    match excitation {
        Excitation::Band(nm) => xenon_lamp().times(&tunable_filter(nm)),
        Excitation::Led(nm) => led(nm),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn there_are_170_pairs() {
        let pairs = all_pairs();
        assert_eq!(pairs.len(), 170);
        assert!(pairs.iter().all(|p| p.emission >= p.excitation.wavelength()));
    }

    #[test]
    fn filter_shape_and_crosstalk() {
        let f = tunable_filter(500.0);
        assert!((f.at(500.0) - 0.6).abs() < 1e-3);
        assert!((f.at(500.0 + FILTER_FWHM / 2.0) / f.at(500.0) - 0.5).abs() < 0.01);
        // At the neighbouring band's centre: the passband's own tail plus the sidelobe.
        let tail = (-0.5 * (BAND_WIDTH / (FILTER_FWHM / 2.354_820_045)).powi(2)).exp();
        let leak = f.at(520.0) / f.at(500.0);
        assert!((leak - (FILTER_CROSSTALK + tail)).abs() < 2e-4, "crosstalk {leak}");
    }

    #[test]
    fn lamp_is_weak_in_the_uv() {
        let lamp = xenon_lamp();
        assert!(lamp.at(380.0) < 0.3 * lamp.at(550.0));
        assert!((lamp.at(600.0) - lamp.at(700.0)).abs() < 0.01);
    }
}
