//! The virtual gonioreflectometer: a physically based stand-in for camera, excitation side,
//! emission filter and turntable, rendering each frame from a material's closed-form BRRDF.
//!
//! A pixel's signal rate (electrons/s) is
//! `scale · cosθ_i · Σ_terms angular(ω_i, ω_o) · ∫∫ R_o(λ_o) k(λ_o, λ_i) E_x(λ_i) dλ_i dλ_o`,
//! where E_x is the excitation spectrum at the sample, R_o the emission filter times the camera's
//! quantum efficiency times λ/560 nm (power to photons), and k the wavelength kernel of each
//! term (a delta for reflection, φ for fluorescence). `scale` is set so that Spectralon seen
//! face-on at the 560/560 nm pair gives [`REFERENCE_RATE`].

use crate::acquisition::devices::{
    Camera, DeviceError, EmissionFilter, ExcitationSource, MeterReading, RawFrame, Turntable,
};
use crate::acquisition::geometry::Setup;
use crate::acquisition::instrument::Instrument;
use crate::acquisition::materials::{AngularTerms, Layer, Material};
use crate::acquisition::sensor::SensorModel;
use crate::acquisition::spectra::{self, Excitation, Spectrum, GRID_LEN};
use rayon::prelude::*;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};

/// Electrons per second of a face-on Spectralon pixel at the 560/560 nm pair.
pub const REFERENCE_RATE: f64 = 2.0e6;

/// Faults to inject, for testing the session driver.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Faults {
    /// Every n-th exposure times out once (0: never).
    pub timeout_every: u64,
    /// The camera fails for good after this many frames (0: never).
    pub fail_after_frames: u64,
}

#[derive(Clone, Copy)]
struct PixelTerms {
    cos_i: f64,
    layer: usize,
    terms: AngularTerms,
}

/// Every pixel's terms at one turntable angle (None off the sphere).
type AnglePixelTerms = Arc<Vec<Option<PixelTerms>>>;

/// ∫∫ of each term for one wavelength setting, per layer.
#[derive(Clone, Copy, Default)]
struct LayerIntegrals {
    diffuse: f64,
    emission: f64,
}

struct Integrals {
    flat: f64,
    layers: Vec<LayerIntegrals>,
}

pub struct Simulator {
    pub material: Material,
    pub setup: Setup,
    pub sensor: SensorModel,
    pub seed: u64,
    /// The optics as built (datasheet or deviating from it).
    pub instrument: Instrument,
    scale: f64,
    /// The pixel terms of the angle last asked for. One angle only: a session takes an angle's
    /// frames together, and keeping every angle grew memory by 12 MB per angle at 512².
    geometry: Mutex<Option<(u64, AnglePixelTerms)>>,
    spectral: Mutex<HashMap<(u64, u64, bool), Arc<Integrals>>>,
}

fn photon_response(emission_nm: f64) -> Spectrum {
    spectra::photon_response(&spectra::tunable_filter(emission_nm), &spectra::camera_quantum_efficiency())
}

fn layer_integrals(layer: &Layer, excitation: &Spectrum, response: &Spectrum) -> LayerIntegrals {
    let diffuse = excitation.times(response).times(&layer.diffuse).integral();
    let emission = match &layer.fluorescence {
        None => 0.0,
        Some(phi) => {
            let mut total = 0.0;
            for o in 0..GRID_LEN {
                if response.0[o] < 1e-12 {
                    continue;
                }
                let row = &phi[o * GRID_LEN..o * GRID_LEN + o];
                let inner: f64 = row.iter().zip(&excitation.0[..o]).map(|(p, e)| p * e).sum();
                total += response.0[o] * inner;
            }
            total * spectra::GRID_STEP * spectra::GRID_STEP
        }
    };
    LayerIntegrals { diffuse, emission }
}

impl Simulator {
    pub fn new(material: Material, setup: Setup, sensor: SensorModel, seed: u64) -> Simulator {
        Simulator::with_instrument(material, setup, sensor, seed, Instrument::nominal())
    }

    /// As `new`, with the given optics. The rate scale stays the datasheet's, so that a deviating
    /// instrument is brighter or dimmer where its optics are.
    pub fn with_instrument(
        material: Material,
        setup: Setup,
        sensor: SensorModel,
        seed: u64,
        instrument: Instrument,
    ) -> Simulator {
        let excitation = spectra::excitation_spectrum(Excitation::Band(560.0));
        let reference = excitation.times(&photon_response(560.0)).integral() * 0.99 / std::f64::consts::PI;
        Simulator {
            material,
            setup,
            sensor,
            seed,
            instrument,
            scale: REFERENCE_RATE / reference,
            geometry: Mutex::new(None),
            spectral: Mutex::new(HashMap::new()),
        }
    }

    fn pixel_terms(&self, angle_deg: f64) -> AnglePixelTerms {
        if let Some((angle, cached)) = self.geometry.lock().unwrap().as_ref() {
            if *angle == angle_deg.to_bits() {
                return cached.clone();
            }
        }
        let layers = self.material.layers();
        let terms: Vec<Option<PixelTerms>> = self
            .setup
            .pixels(angle_deg)
            .into_par_iter()
            .map(|sample| {
                let s = sample?;
                let layer = self.material.layer_at(s.normal);
                let index = layers.iter().position(|(l, _)| std::ptr::eq(*l, layer)).unwrap_or(0);
                Some(PixelTerms {
                    cos_i: s.wi[2].max(0.0),
                    layer: index,
                    terms: self.material.angular_terms(layer, s.wi, s.wo),
                })
            })
            .collect();
        let terms = Arc::new(terms);
        *self.geometry.lock().unwrap() = Some((angle_deg.to_bits(), terms.clone()));
        terms
    }

    fn integrals(&self, excitation: Excitation, emission_nm: f64) -> Arc<Integrals> {
        let key = (excitation.wavelength().to_bits(), emission_nm.to_bits(), matches!(excitation, Excitation::Led(_)));
        if let Some(cached) = self.spectral.lock().unwrap().get(&key) {
            return cached.clone();
        }
        let e = self.instrument.excitation(excitation);
        let r = self.instrument.response(emission_nm);
        let integrals = Arc::new(Integrals {
            flat: e.times(&r).integral(),
            layers: self.material.layers().iter().map(|(l, _)| layer_integrals(l, &e, &r)).collect(),
        });
        self.spectral.lock().unwrap().insert(key, integrals.clone());
        integrals
    }

    /// The noise-free signal rate of every pixel (e⁻/s, row-major): the ground truth a frame
    /// measures. `None` excitation (light off) gives zeros.
    pub fn rates(&self, angle_deg: f64, excitation: Option<Excitation>, emission_nm: f64) -> Vec<f32> {
        let Some(excitation) = excitation else { return vec![0.0; self.setup.width * self.setup.height] };
        let pixels = self.pixel_terms(angle_deg);
        let s = self.integrals(excitation, emission_nm);
        pixels
            .iter()
            .map(|p| match p {
                None => 0.0,
                Some(p) => {
                    let l = &s.layers[p.layer];
                    (self.scale
                        * p.cos_i
                        * (p.terms.specular * s.flat + p.terms.diffuse * l.diffuse + p.terms.emission * l.emission))
                        as f32
                }
            })
            .collect()
    }
}

#[derive(Default)]
struct RigState {
    angle_deg: f64,
    excitation: Option<Excitation>,
    emission_nm: f64,
    frames: u64,
    exposures: u64,
}

/// The four virtual devices, sharing one simulated scene.
pub struct VirtualRig {
    pub simulator: Arc<Simulator>,
    pub faults: Faults,
    state: Arc<Mutex<RigState>>,
}

impl VirtualRig {
    pub fn new(simulator: Simulator, faults: Faults) -> VirtualRig {
        VirtualRig {
            simulator: Arc::new(simulator),
            faults,
            state: Arc::new(Mutex::new(RigState { emission_nm: 560.0, ..Default::default() })),
        }
    }

    pub fn devices(&self) -> (VirtualCamera, VirtualExcitation, VirtualEmissionFilter, VirtualTurntable) {
        (
            VirtualCamera { rig: self.simulator.clone(), state: self.state.clone(), faults: self.faults },
            VirtualExcitation { state: self.state.clone() },
            VirtualEmissionFilter { state: self.state.clone() },
            VirtualTurntable { state: self.state.clone() },
        )
    }
}

pub struct VirtualCamera {
    rig: Arc<Simulator>,
    state: Arc<Mutex<RigState>>,
    faults: Faults,
}

pub struct VirtualExcitation {
    state: Arc<Mutex<RigState>>,
}
pub struct VirtualEmissionFilter {
    state: Arc<Mutex<RigState>>,
}
pub struct VirtualTurntable {
    state: Arc<Mutex<RigState>>,
}

impl Camera for VirtualCamera {
    fn id(&self) -> String {
        format!("virtual-ccd-{}x{}-{}bit", self.rig.setup.width, self.rig.setup.height, self.rig.sensor.bits)
    }

    fn expose(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError> {
        let mut state = self.state.lock().unwrap();
        state.exposures += 1;
        if self.faults.fail_after_frames > 0 && state.frames >= self.faults.fail_after_frames {
            return Err(DeviceError::Failed {
                device: self.id(),
                message: "no response from the camera (simulated failure)".into(),
            });
        }
        if self.faults.timeout_every > 0 && state.exposures.is_multiple_of(self.faults.timeout_every) {
            return Err(DeviceError::Timeout { device: self.id(), message: "readout timed out (simulated)".into() });
        }
        let rates = self.rig.rates(state.angle_deg, state.excitation, state.emission_nm);
        let pixels = self.rig.sensor.expose(&rates, self.rig.setup.width, exposure_s, self.rig.seed, state.frames);
        state.frames += 1;
        Ok(RawFrame { width: self.rig.setup.width, height: self.rig.setup.height, pixels, timestamp_s: None })
    }

    fn meter(&mut self) -> Result<MeterReading, DeviceError> {
        let state = self.state.lock().unwrap();
        let rates = self.rig.rates(state.angle_deg, state.excitation, state.emission_nm);
        let mut lit: Vec<f32> = rates.into_iter().filter(|&r| r > 0.0).collect();
        if lit.is_empty() {
            return Ok(MeterReading { peak_dn_per_s: 0.0, dim_dn_per_s: 0.0 });
        }
        // The brightest pixel and the 10th percentile: order statistics, not a sort.
        let peak = lit.iter().copied().max_by(f32::total_cmp).unwrap();
        let rank = lit.len() / 10;
        let dim = *lit.select_nth_unstable_by(rank, f32::total_cmp).1;
        let gain = self.rig.sensor.gain_e_per_dn;
        Ok(MeterReading { peak_dn_per_s: peak as f64 / gain, dim_dn_per_s: dim as f64 / gain })
    }
}

impl ExcitationSource for VirtualExcitation {
    fn id(&self) -> String {
        "virtual-xenon-lctf+uv-led-wheel".into()
    }
    fn select(&mut self, excitation: Excitation) -> Result<(), DeviceError> {
        let nm = excitation.wavelength();
        let known = match excitation {
            Excitation::Band(_) => spectra::excitation_bands().contains(&nm),
            Excitation::Led(_) => spectra::led_wavelengths().contains(&nm),
        };
        if !known {
            return Err(DeviceError::Failed { device: self.id(), message: format!("no setting for {excitation:?}") });
        }
        self.state.lock().unwrap().excitation = Some(excitation);
        Ok(())
    }
    fn off(&mut self) -> Result<(), DeviceError> {
        self.state.lock().unwrap().excitation = None;
        Ok(())
    }
}

impl EmissionFilter for VirtualEmissionFilter {
    fn id(&self) -> String {
        "virtual-lctf-camera".into()
    }
    fn tune(&mut self, emission_nm: f64) -> Result<(), DeviceError> {
        if !(400.0..=720.0).contains(&emission_nm) {
            return Err(DeviceError::Failed {
                device: self.id(),
                message: format!("cannot tune to {emission_nm} nm (400–720 nm)"),
            });
        }
        self.state.lock().unwrap().emission_nm = emission_nm;
        Ok(())
    }
}

impl Turntable for VirtualTurntable {
    fn id(&self) -> String {
        "virtual-turntable".into()
    }
    fn rotate_to(&mut self, angle_deg: f64) -> Result<(), DeviceError> {
        if !(0.0..=180.0).contains(&angle_deg) {
            return Err(DeviceError::Failed {
                device: self.id(),
                message: format!("angle {angle_deg}° outside 0–180°"),
            });
        }
        self.state.lock().unwrap().angle_deg = angle_deg;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::materials;
    use std::f64::consts::PI;

    /// Disk-integrated brightness of a Lambertian sphere at phase angle α (Russell's law):
    /// ∫ L dΩ over the image = 2ρR²/(3πD²) · [sin α + (π − α) cos α] per unit irradiance.
    fn lambert_sphere_flux(rho: f64, radius: f64, distance: f64, alpha: f64) -> f64 {
        2.0 * rho * radius * radius / (3.0 * PI * distance * distance) * (alpha.sin() + (PI - alpha) * alpha.cos())
    }

    #[test]
    fn lambertian_sphere_frame_matches_its_closed_form() {
        // A distant camera, so the visible cap is a full hemisphere as the closed form assumes.
        let mut setup = Setup::new(400, 400);
        setup.camera_distance_mm = 60_000.0;
        setup.focal_px = 0.45 * 400.0 / (25.0f64 / 60_000.0).asin().tan();
        let sim = Simulator::new(materials::by_name("spectralon").unwrap(), setup, SensorModel::default(), 1);
        let excitation = Excitation::Band(560.0);
        let per_radiance =
            sim.scale * spectra::excitation_spectrum(excitation).times(&photon_response(560.0)).integral();
        for alpha_deg in [5.0, 60.0, 120.0] {
            let rates = sim.rates(alpha_deg, Some(excitation), 560.0);
            // Σ L Ω_pixel, with Ω_pixel = 1/f² for a narrow field of view.
            let measured: f64 =
                rates.iter().map(|&r| r as f64 / per_radiance).sum::<f64>() / (setup.focal_px * setup.focal_px);
            let expected = lambert_sphere_flux(0.99, 25.0, 60_000.0, alpha_deg.to_radians());
            assert!((measured / expected - 1.0).abs() < 0.01, "α {alpha_deg}°: {measured} vs {expected}");
        }
    }

    #[test]
    fn spectralon_face_on_gives_the_reference_rate() {
        let sim =
            Simulator::new(materials::by_name("spectralon").unwrap(), Setup::new(65, 65), SensorModel::default(), 1);
        let rates = sim.rates(0.0, Some(Excitation::Band(560.0)), 560.0);
        let centre = rates[32 * 65 + 32] as f64;
        assert!((centre / REFERENCE_RATE - 1.0).abs() < 1e-3, "{centre}");
    }

    #[test]
    fn fluorescence_appears_off_the_diagonal_only_for_fluorescent_materials() {
        let setup = Setup::new(32, 32);
        let yellow =
            Simulator::new(materials::by_name("fluorescent_yellow").unwrap(), setup, SensorModel::default(), 1);
        let blue = Simulator::new(materials::by_name("glossy_blue").unwrap(), setup, SensorModel::default(), 1);
        let total = |s: &Simulator, e: f64, o: f64| {
            s.rates(40.0, Some(Excitation::Band(e)), o).iter().map(|&r| r as f64).sum::<f64>()
        };
        let yellow_ratio = total(&yellow, 440.0, 540.0) / total(&yellow, 540.0, 540.0);
        let blue_ratio = total(&blue, 440.0, 540.0) / total(&blue, 540.0, 540.0);
        assert!(yellow_ratio > 0.05, "yellow fluoresces: {yellow_ratio}");
        // Only filter crosstalk leaks into the off-diagonal of a non-fluorescent material.
        assert!(blue_ratio < 0.02, "blue only leaks crosstalk: {blue_ratio}");
    }
}
