//! Characterizing the rig's optics against calibrated references: what a lab does once per
//! instrument so that calibration does not have to trust the datasheets.
//!
//! A filter band's centre is where it measures, and nothing the Spectralon shows pins it (its
//! diagonal uses the same filter on both sides; its leak into the next band sees only the
//! difference of neighbouring centres), nor does it separate the lamp's shape within a band from
//! the camera's. Spectrophotometry settles this with absolute references:
//! - a fibre spectrometer, its wavelength scale calibrated on the lines of a Hg–Ar lamp, reads
//!   each filter setting's transmission (light through the filter over light without it: its
//!   own response cancels) and the lamp's relative spectral power at the sample (its response
//!   calibrated against a standard lamp, which leaves a smooth error of about 1 %);
//! - the camera's quantum efficiency is measured as EMVA 1288 prescribes (a monochromator and a
//!   calibrated photodiode, whose own calibration leaves about 1 %).
//!
//! None of the readings is the truth: the spectrometer's slit widens every shape a little, its
//! wavelength scale is off by a fraction of a nanometre, the references carry their calibration
//! errors, and every sample carries noise. The virtual rig reads its own optics through that
//! model; a lab writes its own readings into the dataset's `spectra` block.

use crate::acquisition::instrument::{smooth_factor, Instrument};
use crate::acquisition::spectra::{self, Spectrum};
use crate::schema::dataset::{FilterReadings, MeasuredFilter, SpectralData};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

/// A compact CCD spectrometer of the kind used to check filters: 1.5 nm resolution (FWHM),
/// wavelength accuracy ±0.2 nm after its line-lamp calibration, 0.3 % noise per sample and an
/// absolute floor of 2·10⁻⁵ on a transmission ratio (its dark noise over the open beam).
const RESOLUTION_FWHM_NM: f64 = 1.5;
const WAVELENGTH_ACCURACY_NM: f64 = 0.2;
const RELATIVE_NOISE: f64 = 0.003;
const ABSOLUTE_NOISE: f64 = 2e-5;
/// Relative spectral response calibration (spectrometer against a standard lamp; photodiode of
/// the QE measurement): a smooth error within ±1 %.
const RESPONSE_CALIBRATION: f64 = 0.01;

/// One characterization session: its spectrometer's wavelength offset and its references'
/// calibration errors are fixed, its noise is drawn sample by sample.
pub struct Characterization {
    wavelength_offset_nm: f64,
    spectrometer_response: Spectrum,
    photodiode_response: Spectrum,
    rng: rand_chacha::ChaCha8Rng,
}

impl Characterization {
    /// The session of the instrument drawn from `seed`: the same seed reads the same.
    pub fn new(seed: u64) -> Characterization {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5bec_7a0e_u64);
        let wavelength_offset_nm = rng.random_range(-WAVELENGTH_ACCURACY_NM..=WAVELENGTH_ACCURACY_NM);
        let spectrometer_response = smooth_factor(&mut rng, RESPONSE_CALIBRATION, 2.0);
        let photodiode_response = smooth_factor(&mut rng, RESPONSE_CALIBRATION, 2.0);
        Characterization { wavelength_offset_nm, spectrometer_response, photodiode_response, rng }
    }

    fn noise(&mut self) -> (f64, f64) {
        (StandardNormal.sample(&mut self.rng), StandardNormal.sample(&mut self.rng))
    }

    /// What the spectrometer reports for a spectrum `truth` on the grid: smoothed by the slit and
    /// read at a shifted wavelength, times its response error (1 for a ratio such as a
    /// transmission), with noise relative to `scale`. Values may dip below zero where the truth
    /// is zero.
    fn spectrometer_reading(&mut self, truth: &Spectrum, response: Option<&Spectrum>, scale: f64) -> Vec<f64> {
        let sigma = RESOLUTION_FWHM_NM / 2.354_820_045;
        let reach = (4.0 * sigma).ceil() as i64;
        let weights: Vec<f64> = (-reach..=reach).map(|d| (-0.5 * (d as f64 / sigma).powi(2)).exp()).collect();
        let total: f64 = weights.iter().sum();
        (0..spectra::GRID_LEN)
            .map(|k| {
                // The sample the spectrometer labels λ looks at λ − offset.
                let nm = spectra::grid_wavelength(k) - self.wavelength_offset_nm;
                let seen = (-reach..=reach)
                    .zip(&weights)
                    .map(|(d, w)| w * truth.at(nm + d as f64 * spectra::GRID_STEP))
                    .sum::<f64>()
                    / total;
                let gain = response.map_or(1.0, |r| r.0[k]);
                let (relative, absolute) = self.noise();
                seen * gain * (1.0 + RELATIVE_NOISE * relative) + ABSOLUTE_NOISE * scale * absolute
            })
            .collect()
    }

    /// Every tunable-filter setting of `instrument` (the 20 nm grid from 380 to 720 nm, which
    /// serves excitation and emission alike), as read (the slit's blur is left in and its width
    /// recorded).
    pub fn filters(&mut self, instrument: &Instrument) -> FilterReadings {
        let filters = spectra::excitation_bands()
            .iter()
            .map(|&centre_nm| MeasuredFilter {
                centre_nm,
                transmission: self.spectrometer_reading(&instrument.filter(centre_nm), None, 1.0),
            })
            .collect();
        FilterReadings { resolution_fwhm_nm: RESOLUTION_FWHM_NM, filters }
    }

    /// The lamp's relative spectral power at the sample, scaled to the datasheet's integral.
    pub fn lamp(&mut self, instrument: &Instrument) -> Vec<f64> {
        let truth = instrument.lamp();
        let peak = truth.0.iter().cloned().fold(0.0, f64::max);
        let response = self.spectrometer_response.clone();
        let reading = self.spectrometer_reading(truth, Some(&response), peak);
        let scale = spectra::xenon_lamp().integral() / reading.iter().sum::<f64>();
        reading.into_iter().map(|v| v * scale).collect()
    }

    /// The camera's quantum efficiency as an EMVA 1288 measurement gives it (monochromator steps
    /// of 1 nm, each against the photodiode).
    pub fn quantum_efficiency(&mut self, instrument: &Instrument) -> Vec<f64> {
        let truth = instrument.quantum_efficiency().clone();
        (0..spectra::GRID_LEN)
            .map(|k| {
                let (relative, _) = self.noise();
                truth.0[k] * self.photodiode_response.0[k] * (1.0 + RELATIVE_NOISE * relative)
            })
            .collect()
    }
}

/// The dataset's `spectra` block for `instrument` characterized in the session of `seed`: the
/// measured lamp and QE in place of the datasheet's, and the filter readings beside the
/// datasheet's filter model.
pub fn measured_spectra(instrument: &Instrument, seed: u64) -> SpectralData {
    let mut session = Characterization::new(seed);
    let mut data = SpectralData::of_virtual_rig();
    data.filter_transmission = Some(session.filters(instrument));
    data.lamp = session.lamp(instrument);
    data.camera_quantum_efficiency = session.quantum_efficiency(instrument);
    data
}

/// A reading with the slit's blur taken out: for a Gaussian slit of variance s² the reading is
/// the transmission diffused by s²/2, so T ≈ M − (s²/2)·M″ to first order (the second
/// difference on the grid). Exact to 10⁻⁴ of the peak for a 1.5 nm slit on a 15 nm passband.
pub fn without_slit_blur(reading: &[f64], resolution_fwhm_nm: f64, grid_step_nm: f64) -> Vec<f64> {
    let variance = (resolution_fwhm_nm / 2.354_820_045).powi(2);
    let factor = 0.5 * variance / (grid_step_nm * grid_step_nm);
    (0..reading.len())
        .map(|k| {
            if k == 0 || k + 1 == reading.len() {
                return reading[k];
            }
            reading[k] - factor * (reading[k - 1] - 2.0 * reading[k] + reading[k + 1])
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Centroid and standard deviation of a reading over ±12 nm of `nominal`.
    fn centre_and_width(values: &[f64], nominal: f64) -> (f64, f64) {
        let near: Vec<(f64, f64)> = (0..spectra::GRID_LEN)
            .map(|k| (spectra::grid_wavelength(k), values[k]))
            .filter(|(nm, _)| (nm - nominal).abs() <= 12.0)
            .collect();
        let mass: f64 = near.iter().map(|(_, v)| v).sum();
        let mean = near.iter().map(|(nm, v)| nm * v).sum::<f64>() / mass;
        let var = near.iter().map(|(nm, v)| (nm - mean).powi(2) * v).sum::<f64>() / mass;
        (mean, var.sqrt())
    }

    #[test]
    fn filter_readings_find_a_deviating_centre_to_the_spectrometers_accuracy() {
        let instrument = Instrument::deviating(7);
        let nominal = Instrument::nominal();
        let readings = Characterization::new(7).filters(&instrument);
        assert_eq!(readings.filters.len(), spectra::excitation_bands().len());
        let mut worst_shift: f64 = 0.0;
        for reading in &readings.filters {
            let c = reading.centre_nm;
            // The truth's own centroid by the same estimator (its window is not symmetric about
            // a shifted centre, so estimator is compared with estimator).
            let (true_centre, true_width) = centre_and_width(&instrument.filter(c).0, c);
            let (read_centre, read_width) = centre_and_width(&reading.transmission, c);
            let corrected = without_slit_blur(&reading.transmission, readings.resolution_fwhm_nm, 1.0);
            let (_, corrected_width) = centre_and_width(&corrected, c);
            let (datasheet_centre, _) = centre_and_width(&nominal.filter(c).0, c);
            worst_shift = worst_shift.max((true_centre - datasheet_centre).abs());
            assert!(
                (read_centre - true_centre).abs() <= WAVELENGTH_ACCURACY_NM + 0.02,
                "{c}: {read_centre} vs {true_centre}"
            );
            // The slit widens a 15 nm passband by about 0.5 % (0.2–0.5 % inside this estimator's
            // window); the correction takes that out.
            let (widened, corrected) = (read_width / true_width - 1.0, corrected_width / true_width - 1.0);
            assert!((0.001..0.008).contains(&widened), "{c}: width {read_width} vs {true_width}");
            assert!(corrected.abs() < 0.001, "{c}: corrected width {corrected_width} vs {true_width}");
        }
        assert!(worst_shift > 1.0, "seed 7 deviates by more than the spectrometer's error: {worst_shift}");
    }

    #[test]
    fn lamp_and_qe_readings_follow_the_instrument_within_their_references_calibration() {
        let instrument = Instrument::deviating(7);
        let data = measured_spectra(&instrument, 7);
        // Shape against shape (each normalised in 420–700 nm, where both are well lit).
        let shape_error = |read: &[f64], truth: &Spectrum| {
            let range: Vec<usize> =
                (0..spectra::GRID_LEN).filter(|&k| (420.0..=700.0).contains(&spectra::grid_wavelength(k))).collect();
            let (a, b): (f64, f64) = range.iter().fold((0.0, 0.0), |(a, b), &k| (a + read[k], b + truth.0[k]));
            range.iter().map(|&k| (read[k] / a / (truth.0[k] / b) - 1.0).abs()).fold(0.0, f64::max)
        };
        let lamp = shape_error(&data.lamp, instrument.lamp());
        let qe = shape_error(&data.camera_quantum_efficiency, instrument.quantum_efficiency());
        let lamp_datasheet = shape_error(&spectra::xenon_lamp().0, instrument.lamp());
        assert!(lamp < 0.025 && qe < 0.025, "lamp {lamp}, QE {qe}: within the references' ±1 % and the noise");
        assert!(lamp_datasheet > lamp, "the reading is nearer the lamp than its datasheet: {lamp_datasheet}");
    }

    #[test]
    fn the_same_instrument_reads_the_same_and_another_session_differs() {
        let instrument = Instrument::deviating(3);
        assert_eq!(measured_spectra(&instrument, 3), measured_spectra(&instrument, 3));
        assert_ne!(measured_spectra(&instrument, 3), measured_spectra(&instrument, 4));
    }
}
