//! The virtual rig's optics as built, not as specified: a real instrument's filters, lamp and
//! camera deviate from their datasheet, and a dataset records only the datasheet (nominal
//! spectra). With deviations on, each tunable-filter band's centre is off by up to ±2 nm and its
//! width by up to ±5 %, and the lamp and the camera's QE are multiplied by smooth curves within
//! ±3 % — drawn once per instrument (its seed), so that every capture taken with the same seed
//! (sample and Spectralon) sees the same rig. Calibration knows only the nominal spectra and must
//! rely on what the Spectralon measures.

use crate::acquisition::spectra::{self, Excitation, Spectrum};
use rand::{Rng, SeedableRng};

/// Largest filter-centre offset (nm), relative width error and lamp/QE shape drift.
const CENTRE_OFFSET_NM: f64 = 2.0;
const WIDTH_ERROR: f64 = 0.05;
const SHAPE_DRIFT: f64 = 0.03;

/// A smooth relative factor 1 + amplitude·shape over the grid, the shape two slow sinusoids
/// with random phases and weights (one period over the grid, and `second_harmonic` periods),
/// within ±amplitude: how a lamp's or a detector's spectral shape drifts from its nominal one.
pub(crate) fn smooth_factor(rng: &mut rand_chacha::ChaCha8Rng, amplitude: f64, second_harmonic: f64) -> Spectrum {
    let (a, b) = (rng.random_range(0.0..std::f64::consts::TAU), rng.random_range(0.0..std::f64::consts::TAU));
    let (wa, wb) = (rng.random_range(-1.0..=1.0), rng.random_range(-1.0..=1.0));
    Spectrum::from_fn(|nm| {
        let t = (nm - spectra::GRID_START) / (spectra::GRID_END - spectra::GRID_START);
        let tau = std::f64::consts::TAU;
        let shape = 0.5 * (wa * (tau * t + a).sin() + wb * (second_harmonic * tau * t + b).sin());
        1.0 + amplitude * shape
    })
}

/// One kind of deviation from the datasheet.
#[cfg(test)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Deviation {
    FilterCentres,
    FilterWidths,
    Lamp,
    QuantumEfficiency,
}

/// The optics one virtual rig has.
#[derive(Debug, Clone)]
pub struct Instrument {
    /// Per tunable-filter setting (keyed by its nominal centre, on the 20 nm grid from 380 nm):
    /// (centre offset nm, width factor).
    filters: Vec<(f64, f64)>,
    lamp: Spectrum,
    quantum_efficiency: Spectrum,
}

impl Instrument {
    /// Exactly its datasheet.
    pub fn nominal() -> Instrument {
        Instrument {
            filters: vec![(0.0, 1.0); spectra::excitation_bands().len()],
            lamp: spectra::xenon_lamp(),
            quantum_efficiency: spectra::camera_quantum_efficiency(),
        }
    }

    /// Deviating from its datasheet as drawn from `seed`.
    pub fn deviating(seed: u64) -> Instrument {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x1257_u64);
        let filters = spectra::excitation_bands()
            .iter()
            .map(|_| {
                (
                    rng.random_range(-CENTRE_OFFSET_NM..=CENTRE_OFFSET_NM),
                    1.0 + rng.random_range(-WIDTH_ERROR..=WIDTH_ERROR),
                )
            })
            .collect();
        let mut drift = |base: Spectrum| base.times(&smooth_factor(&mut rng, SHAPE_DRIFT, 3.0));
        let lamp = drift(spectra::xenon_lamp());
        let quantum_efficiency = drift(spectra::camera_quantum_efficiency());
        Instrument { filters, lamp, quantum_efficiency }
    }

    /// This instrument with only some of its deviations (the rest as the datasheet): which part
    /// of a calibration error each one causes.
    #[cfg(test)]
    pub fn only(&self, part: Deviation) -> Instrument {
        let nominal = Instrument::nominal();
        let filters = self
            .filters
            .iter()
            .map(|&(offset, width)| match part {
                Deviation::FilterCentres => (offset, 1.0),
                Deviation::FilterWidths => (0.0, width),
                _ => (0.0, 1.0),
            })
            .collect();
        Instrument {
            filters,
            lamp: if part == Deviation::Lamp { self.lamp.clone() } else { nominal.lamp },
            quantum_efficiency: if part == Deviation::QuantumEfficiency {
                self.quantum_efficiency.clone()
            } else {
                nominal.quantum_efficiency
            },
        }
    }

    /// The lamp's spectral power at the sample, as built.
    pub fn lamp(&self) -> &Spectrum {
        &self.lamp
    }

    /// The camera's quantum efficiency, as built.
    pub fn quantum_efficiency(&self) -> &Spectrum {
        &self.quantum_efficiency
    }

    /// The tunable filter set to `centre` nm (nominal), as built.
    pub fn filter(&self, centre: f64) -> Spectrum {
        let index = ((centre - 380.0) / spectra::BAND_WIDTH).round();
        let (offset, width) = match index >= 0.0 {
            true => self.filters.get(index as usize).copied().unwrap_or((0.0, 1.0)),
            false => (0.0, 1.0),
        };
        spectra::filter_shape(centre + offset, spectra::FILTER_FWHM * width, spectra::FILTER_CROSSTALK, 0.6)
    }

    /// The excitation spectrum reaching the sample (LEDs are taken as specified).
    pub fn excitation(&self, excitation: Excitation) -> Spectrum {
        match excitation {
            Excitation::Band(nm) => self.lamp.times(&self.filter(nm)),
            Excitation::Led(nm) => spectra::led(nm),
        }
    }

    /// The camera's response through the emission filter, in photons.
    pub fn response(&self, emission_nm: f64) -> Spectrum {
        spectra::photon_response(&self.filter(emission_nm), &self.quantum_efficiency)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_nominal_instrument_is_its_datasheet() {
        let nominal = Instrument::nominal();
        assert_eq!(nominal.excitation(Excitation::Band(500.0)), spectra::excitation_spectrum(Excitation::Band(500.0)));
        let datasheet =
            spectra::photon_response(&spectra::tunable_filter(600.0), &spectra::camera_quantum_efficiency());
        assert_eq!(nominal.response(600.0), datasheet);
    }

    #[test]
    fn a_deviating_instrument_stays_within_its_tolerances_and_is_reproducible() {
        let (a, b) = (Instrument::deviating(3), Instrument::deviating(3));
        assert_eq!(a.filters, b.filters);
        assert_ne!(a.filters, Instrument::deviating(4).filters);
        for &(offset, width) in &a.filters {
            assert!(offset.abs() <= CENTRE_OFFSET_NM && (width - 1.0).abs() <= WIDTH_ERROR);
        }
        assert!(a.filters.iter().any(|&(offset, _)| offset.abs() > 0.5), "some band is visibly off");
        let nominal = spectra::xenon_lamp();
        for (v, n) in a.lamp.0.iter().zip(&nominal.0) {
            assert!((v - n).abs() <= SHAPE_DRIFT * n + 1e-15);
        }
        // The passband peak moved with the centre.
        let filter = a.filter(540.0);
        let peak = (0..spectra::GRID_LEN).max_by(|&x, &y| filter.0[x].total_cmp(&filter.0[y])).unwrap();
        let expected = 540.0 + a.filters[8].0;
        assert!((spectra::grid_wavelength(peak) - expected).abs() <= 0.5 + 1e-9, "{peak} vs {expected}");
    }
}
