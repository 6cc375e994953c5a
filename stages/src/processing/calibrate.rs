//! `calibrate`: from merged signal rates to calibrated bispectral samples, each with its
//! directions, ready for binning.
//!
//! Geometric: every pixel's normal and (ω_i, ω_o) from the camera intrinsics and the sphere
//! (see `geometry.rs`), validated by reciprocity: with the light and camera swapped by the mirror
//! across their bisecting plane, a pixel with normal n and its mirror pixel M·n see the same
//! reflection with ω_i and ω_o exchanged, so f̂(n) = f̂(M·n) on the diagonal pairs of any sample
//! (fluorescence is not reciprocal and is left out of the check).
//!
//! Spectral: a capture of the Spectralon (99 % Lambertian) fixes, for every pair, the scale that
//! turns signal into the per-band reradiation matrix R[o][i] (sr⁻¹, as `materials::band_matrix`
//! defines it): on the diagonal m/(cosθ_i · a_ii) with a_ii = Spectralon/(0.99/π), so every
//! Spectralon row sums to 0.99 (as radiance factor π·R); off the diagonal the filters' crosstalk
//! leaks reflection into the measurement, m_io − (ref_io/ref_ii)·m_ii removes it, and the rest
//! is fluorescence, normalised by ∫R_o·∫E_i/w from the dataset's spectral data. An excitation
//! band below the emission grid (380 nm) has no diagonal pair: its leak is reflection from
//! between its passband and the first emission band's (≈390 nm for 380 → 400 nm), so where that
//! band's diagonal pair (400 → 400 nm) was measured at the same angle, it stands in for the
//! missing one (the Spectralon's ratio to it gives the leak); elsewhere the leak stays in, and
//! `leak_without_diagonal` says so, so that selection can avoid the pair.
//!
//! Where every pair was measured at an angle, all of that is replaced by one solve per pixel:
//! bandpass rectification (`bandpass.rs`), which also undoes the passbands' weighting of the
//! reflectance. Elsewhere each setting records its `passband_response`, what its value is of the
//! rectified R, for reconstruction to model.

use crate::accuracy::ClassErrors;
use crate::acquisition::characterization;
use crate::acquisition::geometry::{PixelSample, Setup};
use crate::acquisition::materials::{self, dot, normalize, Vec3};
use crate::acquisition::spectra::{self, Excitation, Spectrum};
use crate::processing::bandpass;
use crate::schema::calibration::CalibrationInfo;
use crate::schema::dataset::SpectralData;
use crate::schema::merge::{MergeInfo, Setting};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use stage_api::{
    ArrayView, Artifact, Context, FileData, Inputs, JobResources, NpyWriter, Outputs, ParamError, Params, Port,
    StageError, StageKind,
};
use std::collections::BTreeMap;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CalibrateParams {
    /// Correct the reflection that filter crosstalk leaks into off-diagonal pairs.
    pub crosstalk_correction: bool,
    /// Reflectivity of the reference target.
    pub reference_reflectance: f64,
    /// Samples at more grazing light or view (cosθ below this) are dropped: tiny cosines
    /// amplify noise and the edge pixels mix sphere and background.
    pub min_cosine: f64,
    /// Pixels per angle at which the truth is evaluated for the error metrics.
    pub truth_pixels: usize,
    /// At angles where all 170 pairs were measured, undo the passbands' blur and leak with the
    /// forward operator of the filter shapes (see `bandpass.rs`); elsewhere the leak is removed
    /// (or recorded) pair by pair.
    pub bandpass_rectification: bool,
}

impl Default for CalibrateParams {
    fn default() -> Self {
        CalibrateParams {
            crosstalk_correction: true,
            reference_reflectance: 0.99,
            min_cosine: 0.1,
            truth_pixels: 400,
            bandpass_rectification: true,
        }
    }
}

impl Params for CalibrateParams {
    fn validate(&self) -> Result<(), ParamError> {
        if !(self.reference_reflectance > 0.0 && self.reference_reflectance <= 1.0) {
            return Err(ParamError::new("reference_reflectance", "must be in (0, 1]"));
        }
        if !(0.0..0.99).contains(&self.min_cosine) {
            return Err(ParamError::new("min_cosine", "must be in [0, 0.99)"));
        }
        Ok(())
    }
}

pub struct Calibrate;

impl StageKind for Calibrate {
    const KIND: &'static str = "calibrate";
    const VERSION: u32 = 5;
    const DESCRIPTION: &'static str = "Turns merged signal into calibrated bispectral samples with directions (Spectralon reference, bandpass rectification where every pair was measured, crosstalk correction, reciprocity check).";
    type Params = CalibrateParams;

    fn inputs() -> Vec<Port> {
        vec![
            Port::new("radiance", "radiance", "the merged capture of the sample"),
            Port::new("reference", "radiance", "the merged capture of the Spectralon target, with every diagonal pair"),
        ]
    }
    fn job_resources(_: &CalibrateParams) -> JobResources {
        JobResources { cpus: 2, memory_mb: 256, memory_per_input_mb: 1.0, time_limit_minutes: 60 }
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(
            "samples",
            "samples",
            "value.npy, variance.npy (float32, settings × H × W, sr⁻¹), valid.npy, wi.npy, wo.npy (angles × H × W × 3, local frame), calibration.json",
        )]
    }

    fn run(params: &CalibrateParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        let sample = Merged::read(inputs.get("radiance")?, "radiance")?;
        let reference = Merged::read(inputs.get("reference")?, "reference")?;
        let model = SpectralModel::new(&sample.info.spectra)
            .map_err(|message| StageError::Input { port: "radiance".into(), message })?;
        let angles = distinct_angles(&sample.info.settings);
        let geometry = Geometry::new(sample.info.setup, &angles);
        let references = reference.pair_levels(params.min_cosine)?;
        let mut calibrated = Calibrated::new(&sample, &angles);
        let shape = [sample.info.settings.len(), sample.info.setup.height, sample.info.setup.width];
        let (mut value, mut variance, mut valid) =
            (NpyWriter::create(ctx, &shape)?, NpyWriter::create(ctx, &shape)?, NpyWriter::create(ctx, &shape)?);
        let rectification = match params.bandpass_rectification {
            true => Some(Rectification::new(&sample.info.settings, &angles, &references, &model, params)?),
            false => None,
        };
        let context =
            CalibrationInputs { sample: &sample, geometry: &geometry, references: &references, model: &model, params };
        let rectified_angles = calibrated.rows(&context, rectification.as_ref(), ctx, |row| {
            value.write(&row.value)?;
            variance.write(&row.variance)?;
            valid.write(&row.valid)?;
            Ok(())
        })?;
        let artifact = calibrated.artifact(
            ctx,
            &sample,
            &geometry,
            &angles,
            Arrays { value: value.finish()?, variance: variance.finish()?, valid: valid.finish()? },
        )?;
        if sample.info.settings.is_empty() {
            return Ok(Outputs::default()
                .with("samples", artifact)
                .warning("the radiance holds no settings (a plan that chose no angles?): nothing calibrated"));
        }
        // The metrics read the output back from the store's file (page cache, not a copy).
        let (values, valids) = (artifact.array::<f32>("value.npy")?, artifact.array::<u8>("valid.npy")?);
        // Each metric pass gives back a setting's pages of the output once it has read them.
        let done = |s: usize| {
            values.release_rows(s..s + 1);
            valids.release_rows(s..s + 1);
        };
        let reciprocity = reciprocity_residual(&calibrated, &values, &valids, &sample, &geometry, &angles, done);
        let mut outputs = Outputs::default()
            .metric("reciprocity_residual", reciprocity)
            .metric("uncorrected_crosstalk_settings", calibrated.uncorrected as f64)
            .metric("rectified_angles", rectified_angles as f64);
        if sample.info.spectra != reference.info.spectra {
            let which = |m: &Merged| match m.info.spectra.filter_transmission {
                Some(_) => "measured spectra",
                None => "datasheet spectra",
            };
            outputs = outputs.warning(format!(
                "the radiance records {} and the reference {}{}: calibration uses the radiance's; capture both \
                 with the same `spectra` and instrument (one rig, one characterization)",
                which(&sample),
                which(&reference),
                if which(&sample) == which(&reference) { ", which differ" } else { "" }
            ));
        }
        if let Some(r) = rectification.as_ref().filter(|_| rectified_angles > 0) {
            // The most any rectified pair's noise grows (standard deviation, equal inputs).
            outputs = outputs.metric("rectification_noise_gain", r.rectifier.noise_gain);
        }
        match crate::accuracy::truth_material(sample.info.material.as_deref()) {
            Ok(Some(material)) => {
                for (name, value) in truth_errors(
                    &calibrated,
                    &values,
                    &valids,
                    &sample,
                    &geometry,
                    &material,
                    params.truth_pixels,
                    done,
                ) {
                    outputs = outputs.metric(name, value);
                }
            }
            Ok(None) => {}
            Err(warning) => outputs = outputs.warning(warning),
        }
        drop((values, valids));
        Ok(outputs.with("samples", artifact))
    }
}

/// A merged capture, viewed in place.
struct Merged<'a> {
    info: MergeInfo,
    radiance: ArrayView<'a, f32>,
    variance: ArrayView<'a, f32>,
    valid: ArrayView<'a, u8>,
    pixels: usize,
}

impl<'a> Merged<'a> {
    fn read(artifact: &'a Artifact, port: &str) -> Result<Merged<'a>, StageError> {
        let info: MergeInfo = artifact.json("merge.json")?;
        let pixels = info.setup.width * info.setup.height;
        let radiance = artifact.array::<f32>("radiance.npy")?;
        let variance = artifact.array::<f32>("variance.npy")?;
        let valid = artifact.array::<u8>("valid.npy")?;
        if [radiance.len(), variance.len(), valid.len()].iter().any(|&n| n != info.settings.len() * pixels) {
            return Err(StageError::Input {
                port: port.into(),
                message: "radiance.npy does not match merge.json".into(),
            });
        }
        Ok(Merged { info, radiance, variance, valid, pixels })
    }

    /// Gives back the mapped pages of setting `s` (a diagonal setting read again later is
    /// faulted back in from the page cache), so that resident memory does not grow with the
    /// number of settings.
    fn release_setting(&self, s: usize) {
        self.radiance.release_rows(s..s + 1);
        self.variance.release_rows(s..s + 1);
        self.valid.release_rows(s..s + 1);
    }

    /// Per (excitation, emission): the Lambertian level m/cosθ_i (median over well-lit pixels),
    /// the reference's signal per unit cosθ_i.
    fn pair_levels(&self, min_cosine: f64) -> Result<BTreeMap<PairKey, f64>, StageError> {
        let mut levels = BTreeMap::new();
        let angles = distinct_angles(&self.info.settings);
        let geometries: Vec<Vec<Option<PixelSample>>> = angles.iter().map(|&a| self.info.setup.pixels(a)).collect();
        // Each setting's median in parallel; the first setting of a pair gives its level.
        let medians: Vec<Option<f64>> = (0..self.info.settings.len())
            .into_par_iter()
            .map(|s| {
                let angle = self.info.settings[s].angle_deg;
                let geometry = &geometries[angles.iter().position(|&a| a == angle).expect("angle listed")];
                let mut ratios: Vec<f64> = geometry
                    .iter()
                    .enumerate()
                    .filter_map(|(p, g)| {
                        let g = g.as_ref()?;
                        let i = s * self.pixels + p;
                        (self.valid[i] == 1 && g.wi[2] > min_cosine.max(0.3) && g.wo[2] > 0.3)
                            .then(|| self.radiance[i] as f64 / g.wi[2])
                    })
                    .collect();
                let middle = ratios.len() / 2;
                (!ratios.is_empty()).then(|| *ratios.select_nth_unstable_by(middle, f64::total_cmp).1)
            })
            .collect();
        for (setting, median) in self.info.settings.iter().zip(medians) {
            if let Some(median) = median {
                levels.entry(pair_key(setting)).or_insert(median);
            }
        }
        Ok(levels)
    }
}

type PairKey = (u64, u64, bool);

fn pair_key(s: &Setting) -> PairKey {
    (s.excitation.wavelength().to_bits(), s.emission_nm.to_bits(), matches!(s.excitation, Excitation::Led(_)))
}

fn distinct_angles(settings: &[Setting]) -> Vec<f64> {
    let mut angles = vec![];
    for s in settings {
        if !angles.contains(&s.angle_deg) {
            angles.push(s.angle_deg);
        }
    }
    angles
}

/// What every pixel sees at one angle.
type AnglePixels = std::sync::Arc<Vec<Option<PixelSample>>>;

/// What each pixel sees at each turntable angle, computed one angle at a time and kept for the
/// angle last asked for: all angles at once are 128 bytes per pixel and angle (1 GB for 29
/// angles at 512²), and the settings of an angle come together.
struct Geometry {
    setup: Setup,
    angles: Vec<f64>,
    last: std::sync::Mutex<Option<(usize, AnglePixels)>>,
}

impl Geometry {
    fn new(setup: Setup, angles: &[f64]) -> Geometry {
        Geometry { setup, angles: angles.to_vec(), last: Default::default() }
    }

    fn angles(&self) -> usize {
        self.angles.len()
    }

    fn angle(&self, a: usize) -> AnglePixels {
        let mut last = self.last.lock().expect("geometry cache");
        match &*last {
            Some((cached, pixels)) if *cached == a => pixels.clone(),
            _ => {
                let pixels = std::sync::Arc::new(self.setup.pixels(self.angles[a]));
                *last = Some((a, pixels.clone()));
                pixels
            }
        }
    }
}

/// Model spectra of the setup, from the dataset's spectral data.
struct SpectralModel {
    lamp: Spectrum,
    quantum_efficiency: Spectrum,
    /// Each filter setting's measured shape (keyed by its nominal centre's bits), when the
    /// dataset recorded them; otherwise the datasheet's shape.
    measured_filters: Option<BTreeMap<u64, Spectrum>>,
    data: SpectralData,
    /// `integrals` already computed, by (LED?, excitation nm bits, emission nm bits): each
    /// setting asks for its own pair and its diagonal's, settings without a diagonal for every
    /// band's, and each answer costs a thousand `exp`s of filter shapes (most of a dense
    /// calibration's serial time before).
    integrals_known: std::sync::Mutex<std::collections::HashMap<IntegralsOf, (f64, f64)>>,
}

/// Which pair `SpectralModel::integrals` was asked for: (LED?, excitation nm, emission nm) as bits.
type IntegralsOf = (bool, u64, u64);

impl SpectralModel {
    /// The model of a dataset's spectra; with measured filters, every excitation band (the 20 nm
    /// grid from 380 nm, which the emission bands share) must be among them.
    fn new(data: &SpectralData) -> Result<SpectralModel, String> {
        let resample = |values: &[f64]| {
            Spectrum::from_fn(|nm| {
                let x = (nm - data.grid_start_nm) / data.grid_step_nm;
                let i = x.floor();
                if i < 0.0 || i as usize + 1 >= values.len() {
                    return 0.0;
                }
                let f = x - i;
                values[i as usize] * (1.0 - f) + values[i as usize + 1] * f
            })
        };
        let measured_filters = match &data.filter_transmission {
            None => None,
            Some(readings) => {
                let filters = &readings.filters;
                let corrected =
                    |t: &[f64]| characterization::without_slit_blur(t, readings.resolution_fwhm_nm, data.grid_step_nm);
                let table: BTreeMap<u64, Spectrum> =
                    filters.iter().map(|f| (f.centre_nm.to_bits(), resample(&corrected(&f.transmission)))).collect();
                let recorded: Vec<String> = filters.iter().map(|f| f.centre_nm.to_string()).collect();
                if let Some(missing) = spectra::excitation_bands().iter().find(|nm| !table.contains_key(&nm.to_bits()))
                {
                    return Err(format!(
                        "the dataset's spectra.filter_transmission has no reading of the {missing} nm filter setting \
                         (it has {}): record every setting from 380 to 720 nm, or remove filter_transmission to \
                         calibrate with the datasheet's shape",
                        recorded.join(", ")
                    ));
                }
                Some(table)
            }
        };
        Ok(SpectralModel {
            lamp: resample(&data.lamp),
            quantum_efficiency: resample(&data.camera_quantum_efficiency),
            measured_filters,
            data: data.clone(),
            integrals_known: Default::default(),
        })
    }

    fn filter(&self, nm: f64) -> Spectrum {
        if let Some(measured) = self.measured_filters.as_ref().and_then(|table| table.get(&nm.to_bits())) {
            return measured.clone();
        }
        spectra::filter_shape(
            nm,
            self.data.filter_fwhm_nm,
            self.data.filter_crosstalk,
            self.data.filter_peak_transmission,
        )
    }

    fn excitation(&self, e: Excitation) -> Spectrum {
        match e {
            Excitation::Band(nm) => self.lamp.times(&self.filter(nm)),
            Excitation::Led(nm) => spectra::led(nm),
        }
    }

    fn response(&self, emission: f64) -> Spectrum {
        spectra::photon_response(&self.filter(emission), &self.quantum_efficiency)
    }

    /// ∫R_o E_i (reflection through both filters) and ∫R_o·∫E_i/w (fluorescence), per pair.
    /// (A pure function of its arguments: remembered, so each pair is integrated once.)
    fn integrals(&self, e: Excitation, emission: f64) -> (f64, f64) {
        let key = (matches!(e, Excitation::Led(_)), e.wavelength().to_bits(), emission.to_bits());
        if let Some(&known) = self.integrals_known.lock().unwrap_or_else(|e| e.into_inner()).get(&key) {
            return known;
        }
        let (excitation, response) = (self.excitation(e), self.response(emission));
        let integrals =
            (excitation.times(&response).integral(), excitation.integral() * response.integral() / spectra::BAND_WIDTH);
        self.integrals_known.lock().unwrap_or_else(|e| e.into_inner()).insert(key, integrals);
        integrals
    }
}

/// What every setting's calibration reads.
struct CalibrationInputs<'a, 'b> {
    sample: &'a Merged<'b>,
    geometry: &'a Geometry,
    references: &'a BTreeMap<PairKey, f64>,
    model: &'a SpectralModel,
    params: &'a CalibrateParams,
}

/// The calibrated arrays, streamed and finished (settings × H × W).
struct Arrays {
    value: FileData,
    variance: FileData,
    valid: FileData,
}

/// One calibrated setting.
struct Row {
    value: Vec<f32>,
    variance: Vec<f32>,
    valid: Vec<u8>,
}

/// What calibration records per setting, beside the arrays it writes.
struct Calibrated {
    angle_index: Vec<usize>,
    scale: Vec<f64>,
    crosstalk: Vec<f64>,
    leak: Vec<f64>,
    /// Per setting: it leaks, and its excitation band has no diagonal pair of its own.
    without_diagonal: Vec<bool>,
    /// Settings whose crosstalk leak could not be removed (no diagonal pair at their angle).
    uncorrected: usize,
    /// Per setting: rectified, and (where not) what its value is of R (`passband_response`).
    rectified: Vec<bool>,
    response: Vec<Vec<(usize, f64)>>,
    /// Per setting: the pair whose diagonal removed its leak pair by pair (index into
    /// `spectra::all_pairs`).
    removed_with: Vec<Option<usize>>,
}

impl Calibrated {
    fn new(sample: &Merged, angles: &[f64]) -> Calibrated {
        let angle_index =
            sample.info.settings.iter().map(|s| angles.iter().position(|&a| a == s.angle_deg).unwrap()).collect();
        Calibrated {
            angle_index,
            scale: vec![],
            crosstalk: vec![],
            leak: vec![],
            without_diagonal: vec![],
            uncorrected: 0,
            rectified: vec![],
            response: vec![],
            removed_with: vec![],
        }
    }

    /// Every setting's row, in setting order, into `emit`: straight into the output, so no
    /// calibrated array is held whole. The settings of a rectified angle wait for each other (one
    /// angle's worth when a capture groups its settings by angle, as captures do). Returns the
    /// number of angles rectified.
    fn rows(
        &mut self,
        c: &CalibrationInputs,
        rectification: Option<&Rectification>,
        ctx: &dyn Context,
        mut emit: impl FnMut(Row) -> Result<(), StageError>,
    ) -> Result<usize, StageError> {
        let no_angles = vec![None; self.angle_index.iter().max().map_or(0, |a| a + 1)];
        let complete = rectification.map_or(&no_angles, |r| &r.complete);
        let (mut waiting, mut angle_rows) = (BTreeMap::<usize, Row>::new(), BTreeMap::<usize, Row>::new());
        let mut written = 0;
        let settings = &c.sample.info.settings;
        for (s, setting) in settings.iter().enumerate() {
            if ctx.cancelled() {
                return Err(StageError::Cancelled);
            }
            let own_angle = complete[self.angle_index[s]].as_ref().filter(|angle| angle.contains(&s));
            let row =
                self.setting(s, setting, c.sample, c.geometry, c.references, c.model, c.params, own_angle.is_some())?;
            c.sample.release_setting(s);
            self.rectified.push(own_angle.is_some());
            let response = match (own_angle, rectification) {
                (None, Some(r)) => r.response(setting, self.removed_with[s]),
                _ => vec![],
            };
            self.response.push(response);
            match (own_angle, rectification) {
                (Some(angle), Some(r)) => {
                    angle_rows.insert(s, row);
                    if angle.iter().all(|x| angle_rows.contains_key(x)) {
                        let inputs: Vec<Row> = angle.iter().map(|x| angle_rows.remove(x).expect("held")).collect();
                        for (&x, row) in angle.iter().zip(r.rectifier_rows(&inputs)) {
                            waiting.insert(x, row);
                        }
                    }
                }
                _ => {
                    waiting.insert(s, row);
                }
            }
            while let Some(row) = waiting.remove(&written) {
                emit(row)?;
                written += 1;
            }
            ctx.progress(s as u64 + 1, settings.len() as u64);
        }
        Ok(complete.iter().filter(|a| a.is_some()).count())
    }

    #[allow(clippy::too_many_arguments)]
    fn setting(
        &mut self,
        s: usize,
        setting: &Setting,
        sample: &Merged,
        geometry: &Geometry,
        references: &BTreeMap<PairKey, f64>,
        model: &SpectralModel,
        params: &CalibrateParams,
        raw: bool,
    ) -> Result<Row, StageError> {
        let diagonal = Setting { emission_nm: setting.excitation.wavelength(), ..setting.clone() };
        let (reflect_model, fluoresce_model) = model.integrals(setting.excitation, setting.emission_nm);
        let (diagonal_model, _) = model.integrals(setting.excitation, diagonal.emission_nm);
        let reference_diagonal = references.get(&pair_key(&diagonal)).copied();
        let has_diagonal = spectra::emission_bands().contains(&diagonal.emission_nm);
        let per_unit = per_unit_signal(setting, references, model, params)?;
        let is_diagonal = setting.emission_nm == diagonal.emission_nm;
        let scale = per_unit * if is_diagonal { reflect_model } else { fluoresce_model };
        // Reflection leaked through crosstalk can only be removed where the diagonal was measured.
        let leaks = !is_diagonal && reflect_model / diagonal_model > 1e-3;
        // Without a diagonal pair of its own, the first emission band's stands in (see above).
        let stand_in = match (has_diagonal, setting.excitation) {
            (false, Excitation::Band(_)) => Some(Setting {
                excitation: Excitation::Band(spectra::emission_bands()[0]),
                emission_nm: spectra::emission_bands()[0],
                ..setting.clone()
            }),
            _ => None,
        };
        let diagonal_index = sample.info.settings.iter().position(|x| *x == diagonal).or_else(|| {
            let stand_in = stand_in.as_ref()?;
            let measured = references.contains_key(&pair_key(stand_in)) && references.contains_key(&pair_key(setting));
            measured.then(|| sample.info.settings.iter().position(|x| x == stand_in)).flatten()
        });
        if leaks && params.crosstalk_correction && diagonal_index.is_none() && !raw {
            self.uncorrected += 1;
        }
        // The leak, in signal units: m_io = a_io·R_io + ratio·m_ii (the Spectralon's off-diagonal
        // signal is nothing but leak).
        let leak_ratio = match (reference_diagonal, stand_in.as_ref().and_then(|d| references.get(&pair_key(d)))) {
            (Some(level), _) => {
                references.get(&pair_key(setting)).map_or(reflect_model / diagonal_model, |r| r / level)
            }
            // Both measured on the Spectralon (checked where the stand-in was chosen).
            (None, Some(&level)) if diagonal_index.is_some() => references[&pair_key(setting)] / level,
            _ => reflect_model / diagonal_model,
        };
        let corrected = !is_diagonal && params.crosstalk_correction && (diagonal_index.is_some() || raw);
        // A raw row (for rectification) keeps its leak: the rectifier's solve removes it.
        let ratio = if corrected && !raw { leak_ratio } else { 0.0 };
        let removed_with = diagonal_index.filter(|_| ratio > 1e-6).and_then(|d| pair_index(&sample.info.settings[d]));
        self.removed_with.push(removed_with);
        // What stays in the value when the leak is not removed: c_io·R_ii with c_io in units of R,
        // recorded so that a reconstruction can model it. Only where R_ii is a pair of the grid.
        let leak = if !is_diagonal && !corrected && leaks && reference_diagonal.is_some() {
            leak_ratio * per_unit * diagonal_model / scale
        } else {
            0.0
        };
        let angle = self.angle_index[s];
        let p_count = sample.pixels;
        let pixels = geometry.angle(angle);
        let results: Vec<(f32, f32, u8)> = (0..p_count)
            .into_par_iter()
            .map(|p| {
                let Some(g) = &pixels[p] else { return (0.0, f32::INFINITY, 0) };
                let i = s * p_count + p;
                if sample.valid[i] == 0 || g.wi[2] < params.min_cosine || g.wo[2] < params.min_cosine {
                    return (0.0, f32::INFINITY, 0);
                }
                let (mut m, mut v) = (sample.radiance[i] as f64, sample.variance[i] as f64);
                if let (true, Some(d)) = (ratio > 1e-6, diagonal_index) {
                    let j = d * p_count + p;
                    if sample.valid[j] == 0 {
                        return (0.0, f32::INFINITY, 0);
                    }
                    m -= ratio * sample.radiance[j] as f64;
                    v += ratio * ratio * sample.variance[j] as f64;
                }
                let divisor = g.wi[2] * scale;
                ((m / divisor) as f32, (v / (divisor * divisor)) as f32, 1)
            })
            .collect();
        let mut row = Row { value: vec![], variance: vec![], valid: vec![] };
        for (value, variance, valid) in results {
            row.value.push(value);
            row.variance.push(variance);
            row.valid.push(valid);
        }
        self.scale.push(scale);
        self.crosstalk.push(ratio);
        self.leak.push(leak);
        self.without_diagonal.push(leaks && !has_diagonal);
        Ok(row)
    }

    fn artifact(
        &self,
        ctx: &dyn Context,
        sample: &Merged,
        geometry: &Geometry,
        angles: &[f64],
        arrays: Arrays,
    ) -> Result<Artifact, StageError> {
        let (w, h) = (sample.info.setup.width, sample.info.setup.height);
        // Both directions in one pass over the angles (each angle's geometry computed once).
        let shape = [angles.len(), h, w, 3];
        let (mut wi, mut wo) = (NpyWriter::<f32>::create(ctx, &shape)?, NpyWriter::<f32>::create(ctx, &shape)?);
        for a in 0..angles.len() {
            let g = geometry.angle(a);
            let pick = |f: fn(&PixelSample) -> Vec3| -> Vec<f32> {
                g.iter().flat_map(|s| s.as_ref().map_or([f32::NAN; 3], |s| f(s).map(|c| c as f32))).collect()
            };
            wi.write(&pick(|s| s.wi))?;
            wo.write(&pick(|s| s.wo))?;
        }
        let (wi, wo) = (wi.finish(), wo.finish());
        let info = CalibrationInfo {
            units: "per-band reradiation matrix entries R[o][i], sr⁻¹ (radiance in band o per irradiance in band i)"
                .into(),
            settings: sample.info.settings.clone(),
            angle_index: self.angle_index.clone(),
            angles_deg: angles.to_vec(),
            setup: sample.info.setup,
            material: sample.info.material.clone(),
            scale: self.scale.clone(),
            crosstalk_ratio: self.crosstalk.clone(),
            leak_coefficient: self.leak.clone(),
            leak_without_diagonal: self.without_diagonal.clone(),
            rectified: self.rectified.clone(),
            passband_response: self.response.clone(),
            acquisition_hours: sample.info.acquisition_hours,
        };
        Ok(Artifact::new("samples")
            .with_data("value.npy", arrays.value)
            .with_data("variance.npy", arrays.variance)
            .with_data("valid.npy", arrays.valid)
            .with_data("wi.npy", wi?)
            .with_data("wo.npy", wo?)
            .with_json("calibration.json", &info))
    }
}

/// The index of a setting's pair in `spectra::all_pairs` (none for an LED or a pair off the grid).
fn pair_index(setting: &Setting) -> Option<usize> {
    spectra::all_pairs().iter().position(|p| p.excitation == setting.excitation && p.emission == setting.emission_nm)
}

/// Signal per unit R and unit cosθ_i for a setting's excitation band, from the Spectralon; bands
/// without a diagonal pair (λ_i below the lowest emission band) take the median over bands.
fn per_unit_signal(
    setting: &Setting,
    references: &BTreeMap<PairKey, f64>,
    model: &SpectralModel,
    params: &CalibrateParams,
) -> Result<f64, StageError> {
    let diagonal = Setting { emission_nm: setting.excitation.wavelength(), ..setting.clone() };
    match references.get(&pair_key(&diagonal)) {
        Some(level) => Ok(level
            / (params.reference_reflectance / std::f64::consts::PI)
            / model.integrals(setting.excitation, diagonal.emission_nm).0),
        None => median_per_unit(references, model, params),
    }
}

/// The bandpass rectifier of this calibration and the angles it applies to.
struct Rectification {
    rectifier: bandpass::Rectifier,
    /// c_s of every pair (`pair_leak`).
    leak: Vec<f64>,
    /// Per angle: the setting of each of the 170 pairs (in `spectra::all_pairs` order), where
    /// all of them were measured there.
    complete: Vec<Option<Vec<usize>>>,
}

impl Rectification {
    fn new(
        settings: &[Setting],
        angles: &[f64],
        references: &BTreeMap<PairKey, f64>,
        model: &SpectralModel,
        params: &CalibrateParams,
    ) -> Result<Rectification, StageError> {
        let pairs = spectra::all_pairs();
        let complete = angles
            .iter()
            .map(|&angle| {
                pairs
                    .iter()
                    .map(|p| {
                        settings.iter().position(|s| {
                            s.angle_deg == angle && s.excitation == p.excitation && s.emission_nm == p.emission
                        })
                    })
                    .collect::<Option<Vec<usize>>>()
            })
            .collect();
        let leak = pairs
            .iter()
            .map(|p| {
                let setting = Setting { angle_deg: 0.0, excitation: p.excitation, emission_nm: p.emission };
                pair_leak(&setting, references, model, params)
            })
            .collect::<Result<Vec<_>, _>>()?;
        let passbands = bandpass::Passbands {
            excitation: spectra::excitation_bands().iter().map(|&nm| model.excitation(Excitation::Band(nm))).collect(),
            response: spectra::emission_bands().iter().map(|&nm| model.response(nm)).collect(),
        };
        let rectifier = bandpass::Rectifier::new(&passbands, &leak)
            .map_err(|message| StageError::Input { port: "radiance".into(), message })?;
        Ok(Rectification { rectifier, leak, complete })
    }

    /// What a setting calibrated pair by pair holds of the rectified R (see
    /// `CalibrationInfo::passband_response`): its row of F, less c times the diagonal's row where
    /// the leak was removed with that diagonal (`removed_with`, a pair index).
    fn response(&self, setting: &Setting, removed_with: Option<usize>) -> Vec<(usize, f64)> {
        let Some(pair) = pair_index(setting) else { return vec![] };
        let mut terms: BTreeMap<usize, f64> = self.rectifier.forward_row(pair).into_iter().collect();
        if let Some(d) = removed_with {
            for (unknown, w) in self.rectifier.forward_row(d) {
                *terms.entry(unknown).or_insert(0.0) -= self.leak[pair] * w;
            }
        }
        terms.into_iter().filter(|(_, w)| w.abs() > 1e-9).collect()
    }

    /// The rectified rows of one angle's 170 pairs, from their raw rows (in pair order).
    fn rectifier_rows(&self, raw: &[Row]) -> Vec<Row> {
        let rectified = self.rectifier.apply(
            &raw.iter().map(|r| r.value.as_slice()).collect::<Vec<_>>(),
            &raw.iter().map(|r| r.variance.as_slice()).collect::<Vec<_>>(),
            &raw.iter().map(|r| r.valid.as_slice()).collect::<Vec<_>>(),
        );
        rectified.into_iter().map(|(value, variance, valid)| Row { value, variance, valid }).collect()
    }
}

/// The leak of an off-diagonal pair as the forward operator needs it: what the Spectralon
/// measures there (it is nothing but leak), in units of R per unit reflectance (0 on the
/// diagonal and without crosstalk correction).
fn pair_leak(
    setting: &Setting,
    references: &BTreeMap<PairKey, f64>,
    model: &SpectralModel,
    params: &CalibrateParams,
) -> Result<f64, StageError> {
    let (reflect, fluoresce) = model.integrals(setting.excitation, setting.emission_nm);
    if setting.emission_nm == setting.excitation.wavelength() {
        return Ok(0.0);
    }
    let leak = if !params.crosstalk_correction {
        0.0
    } else {
        let scale = per_unit_signal(setting, references, model, params)? * fluoresce;
        match references.get(&pair_key(setting)) {
            Some(level) => level / (scale * params.reference_reflectance / std::f64::consts::PI),
            None => reflect / fluoresce,
        }
    };
    Ok(leak)
}

/// The median over excitation bands of the reference's signal per unit R (for bands that have
/// no diagonal pair).
fn median_per_unit(
    references: &BTreeMap<PairKey, f64>,
    model: &SpectralModel,
    params: &CalibrateParams,
) -> Result<f64, StageError> {
    let mut values: Vec<f64> = references
        .iter()
        .filter(|((excitation, emission, led), _)| excitation == emission && !led)
        .map(|((excitation, _, _), level)| {
            let nm = f64::from_bits(*excitation);
            level / (params.reference_reflectance / std::f64::consts::PI) / model.integrals(Excitation::Band(nm), nm).0
        })
        .collect();
    if values.is_empty() {
        return Err(StageError::Input {
            port: "reference".into(),
            message: "the reference holds no diagonal pair (λ_o = λ_i): capture the Spectralon with `pairs = \"all\"`"
                .into(),
        });
    }
    values.sort_by(f64::total_cmp);
    Ok(values[values.len() / 2])
}

/// Mirror across the plane bisecting the directions to light and camera: swaps them.
fn mirror(v: Vec3, light: Vec3, camera: Vec3) -> Vec3 {
    let axis = normalize([light[0] - camera[0], light[1] - camera[1], light[2] - camera[2]]);
    let d = 2.0 * dot(v, axis);
    [v[0] - d * axis[0], v[1] - d * axis[1], v[2] - d * axis[2]]
}

/// RMS relative difference between f̂(n) and f̂(M·n) over the diagonal pairs.
fn reciprocity_residual(
    c: &Calibrated,
    values: &[f32],
    valids: &[u8],
    sample: &Merged,
    geometry: &Geometry,
    angles: &[f64],
    setting_done: impl Fn(usize),
) -> f64 {
    let setup = &sample.info.setup;
    let (mut sum, mut count) = (0.0, 0usize);
    for (s, setting) in sample.info.settings.iter().enumerate() {
        if setting.emission_nm != setting.excitation.wavelength() {
            continue;
        }
        let angle = angles[c.angle_index[s]];
        let light = Setup::light_direction(angle);
        let row = s * sample.pixels..(s + 1) * sample.pixels;
        let term = |(p, g): (usize, &Option<PixelSample>)| -> Option<f64> {
            let g = g.as_ref()?;
            // Within 15° of the mirror direction a highlight changes faster than a pixel can
            // resolve; the check uses the rest of the sphere.
            let half = normalize([light[0] + g.wo_world[0], light[1] + g.wo_world[1], light[2] + g.wo_world[2]]);
            if dot(half, g.normal) > 15f64.to_radians().cos() || valids[row.start + p] == 0 {
                return None;
            }
            let target = mirror(g.normal, light, g.wo_world);
            let b = interpolate_at_normal(setup, target, &values[row.clone()], &valids[row.clone()])?;
            let a = values[row.start + p] as f64;
            (a + b > 0.0).then(|| ((a - b) / (0.5 * (a + b))).powi(2))
        };
        // Each pixel's term in parallel, summed in pixel order (the same sum on any thread count).
        let terms: Vec<Option<f64>> = geometry.angle(c.angle_index[s]).par_iter().enumerate().map(term).collect();
        for t in terms.into_iter().flatten() {
            sum += t;
            count += 1;
        }
        setting_done(s);
    }
    if count > 0 {
        (sum / count as f64).sqrt()
    } else {
        f64::NAN
    }
}

/// The calibrated value where the sphere point with normal `n` projects, bilinearly
/// interpolated between the four nearest pixel centres (None unless all four are valid).
fn interpolate_at_normal(setup: &Setup, n: Vec3, values: &[f32], valid: &[u8]) -> Option<f64> {
    if n[2] <= 0.0 {
        return None;
    }
    let p = [n[0] * setup.sphere_radius_mm, n[1] * setup.sphere_radius_mm, n[2] * setup.sphere_radius_mm];
    let depth = setup.camera_distance_mm - p[2];
    // Continuous pixel coordinates with pixel centres at integers.
    let u = setup.cx + setup.focal_px * p[0] / depth - 0.5;
    let v = setup.cy - setup.focal_px * p[1] / depth - 0.5;
    let (u0, v0) = (u.floor(), v.floor());
    if u0 < 0.0 || v0 < 0.0 || u0 as usize + 1 >= setup.width || v0 as usize + 1 >= setup.height {
        return None;
    }
    let (fu, fv) = (u - u0, v - v0);
    let (u0, v0) = (u0 as usize, v0 as usize);
    let mut total = 0.0;
    for (du, dv, weight) in
        [(0, 0, (1.0 - fu) * (1.0 - fv)), (1, 0, fu * (1.0 - fv)), (0, 1, (1.0 - fu) * fv), (1, 1, fu * fv)]
    {
        let index = (v0 + dv) * setup.width + u0 + du;
        if valid[index] == 0 {
            return None;
        }
        total += weight * values[index] as f64;
    }
    Some(total)
}

/// Pixels whose half vector lies within this of the normal are the highlight (as
/// `reconstruct`'s default `specular_cone_deg`), left out of the per-band diagonal errors.
const SPECULAR_CONE_DEG: f64 = 15.0;

/// The diagonal band by band, off the highlight: each band's relative RMSE against its own
/// level, as a spectrophotometer's accuracy is stated per wavelength. Pooled over bands and
/// pixels, the error is the brightest bands' and the highlight's: on the cerise pigment a band
/// 5 % off hid under a pooled 0.76 %.
fn diagonal_band_metrics(bands: &[ClassErrors], emission: &[f64]) -> Vec<(&'static str, f64)> {
    let Some(by_band) = crate::accuracy::by_class(bands) else { return vec![] };
    let pooled = bands.iter().fold((0.0, 0.0), |(e, t), b| (e + b.squared_error, t + b.squared_truth));
    vec![
        ("rel_rmse_diagonal_nonspecular", (pooled.0 / pooled.1).sqrt()),
        ("rel_rmse_diagonal_band_median_nonspecular", by_band.median),
        ("rel_rmse_diagonal_band_max_nonspecular", by_band.worst),
        ("diagonal_band_max_nm", emission[by_band.worst_index]),
        ("diagonal_bands_scored", by_band.scored as f64),
    ]
}

/// Errors against `band_matrix` of the true material at a deterministic subset of pixels.
#[allow(clippy::too_many_arguments)]
fn truth_errors(
    c: &Calibrated,
    values: &[f32],
    valids: &[u8],
    sample: &Merged,
    geometry: &Geometry,
    material: &materials::Material,
    per_angle: usize,
    setting_done: impl Fn(usize),
) -> Vec<(&'static str, f64)> {
    let emission = spectra::emission_bands();
    let excitation = spectra::excitation_bands();
    // (emission row, excitation column) of each pair in `all_pairs` order.
    let grid: Vec<(usize, usize)> = bandpass::pair_indices().into_iter().map(|(i, o)| (o, i)).collect();
    let (mut e_diag, mut t_diag, mut e_off, mut t_off, mut e_cross, mut t_cross) =
        (0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64, 0.0f64);
    let (mut e_far, mut t_far) = (0.0f64, 0.0f64);
    let (mut e_near, mut t_near) = (0.0f64, 0.0f64);
    // Samples per class, so a class's RMS truth can be held against the diagonal's.
    let (mut n_diag, mut n_off, mut n_near, mut n_far) = (0usize, 0usize, 0usize, 0usize);
    let (mut e_model, mut t_model) = (0.0f64, 0.0f64);
    let mut diagonal_bands = vec![ClassErrors::default(); emission.len()];
    let cone = SPECULAR_CONE_DEG.to_radians().cos();
    for a in 0..geometry.angles() {
        let pixels = geometry.angle(a);
        let lit: Vec<usize> =
            (0..pixels.len()).filter(|&p| pixels[p].is_some_and(|g| g.wi[2] > 0.1 && g.wo[2] > 0.1)).collect();
        let stride = (lit.len() / per_angle.max(1)).max(1);
        let chosen: Vec<usize> = lit.iter().copied().step_by(stride).collect();
        let truths: Vec<Vec<Vec<f64>>> = chosen
            .par_iter()
            .map(|&p| {
                let g = pixels[p].unwrap();
                material.band_matrix_at(g.normal, g.wi, g.wo)
            })
            .collect();
        let off_highlight: Vec<bool> = chosen
            .iter()
            .map(|&p| {
                let g = pixels[p].unwrap();
                normalize([g.wi[0] + g.wo[0], g.wi[1] + g.wo[1], g.wi[2] + g.wo[2]])[2] < cone
            })
            .collect();
        for (s, setting) in sample.info.settings.iter().enumerate() {
            let (Excitation::Band(li), true) = (setting.excitation, c.angle_index[s] == a) else { continue };
            let (Some(o), Some(i)) =
                (emission.iter().position(|&x| x == setting.emission_nm), excitation.iter().position(|&x| x == li))
            else {
                continue;
            };
            for (k, &p) in chosen.iter().enumerate() {
                let idx = s * sample.pixels + p;
                if valids[idx] == 0 {
                    continue;
                }
                let truth = truths[k][o][i];
                let error = (values[idx] as f64 - truth).powi(2);
                // What the value claims to hold: its passband response of R where calibration
                // recorded one, else R_io + c·R_ii where the leak was recorded rather than removed.
                let modelled = match c.response.get(s).filter(|r| !r.is_empty()) {
                    Some(terms) => terms
                        .iter()
                        .map(|&(pair, w)| {
                            let (po, pi) = grid[pair];
                            w * truths[k][po][pi]
                        })
                        .sum(),
                    None => truth + emission.iter().position(|&x| x == li).map_or(0.0, |d| c.leak[s] * truths[k][d][i]),
                };
                (e_model, t_model) = (e_model + (values[idx] as f64 - modelled).powi(2), t_model + modelled * modelled);
                if setting.emission_nm == li {
                    (e_diag, t_diag, n_diag) = (e_diag + error, t_diag + truth * truth, n_diag + 1);
                    if off_highlight[k] {
                        diagonal_bands[o].add(error, truth * truth);
                    }
                } else {
                    (e_off, t_off, n_off) = (e_off + error, t_off + truth * truth, n_off + 1);
                    if spectra::is_far_fluorescence(li, setting.emission_nm) {
                        (e_far, t_far, n_far) = (e_far + error, t_far + truth * truth, n_far + 1);
                    } else {
                        (e_near, t_near, n_near) = (e_near + error, t_near + truth * truth, n_near + 1);
                    }
                    let diagonal_row = emission.iter().position(|&x| x == li);
                    if let (true, Some(d)) = (setting.emission_nm - li <= spectra::BAND_WIDTH, diagonal_row) {
                        let leak = truths[k][d][i];
                        (e_cross, t_cross) = (e_cross + error, t_cross + leak * leak);
                    }
                }
            }
            setting_done(s);
        }
    }
    let ratio = |e: f64, t: f64| if t > 0.0 { (e / t).sqrt() } else { f64::NAN };
    // A fluorescence class is held against the reflection's RMS: with (almost) no fluorescence
    // there, its relative error is noise over nothing, and not reported.
    let reflection_rms = if n_diag > 0 { (t_diag / n_diag as f64).sqrt() } else { 0.0 };
    let fluorescence = |e: f64, t: f64, n: usize| crate::accuracy::relative_rmse(e, t, n, reflection_rms);
    let mut metrics = vec![
        ("rel_rmse", ratio(e_diag + e_off, t_diag + t_off)),
        ("rel_rmse_diagonal", ratio(e_diag, t_diag)),
        ("rel_rmse_fluorescence", fluorescence(e_off, t_off, n_off)),
        // Stokes shifts up to 40 nm: where reflection leaks in through the passbands' tails.
        ("rel_rmse_fluorescence_near", fluorescence(e_near, t_near, n_near)),
        // Stokes shifts above 40 nm: away from where the filters' passbands overlap the diagonal.
        ("rel_rmse_fluorescence_far", fluorescence(e_far, t_far, n_far)),
        // Error left in the pairs next to the diagonal, relative to the reflection that leaks
        // into them: what crosstalk correction has not removed.
        ("crosstalk_residual", ratio(e_cross, t_cross)),
        // Against what the samples claim to hold: R, or its passband response, or R plus the
        // recorded leak where it was left in (what a reconstruction that models it builds on).
        ("rel_rmse_as_recorded", ratio(e_model, t_model)),
    ];
    metrics.extend(diagonal_band_metrics(&diagonal_bands, &emission));
    metrics
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::instrument::Instrument;
    use crate::acquisition::sensor::SensorModel;
    use crate::acquisition::virtual_rig::Simulator;

    /// Noise-free merged diagonal pairs of a matte sample at one angle.
    fn merged(material: &str, setup: Setup) -> Merged<'static> {
        merged_pairs(material, setup, &[(480.0, 480.0), (560.0, 560.0), (640.0, 640.0)])
    }

    /// Noise-free merged (excitation, emission) pairs at one angle.
    fn merged_pairs(material: &str, setup: Setup, pairs: &[(f64, f64)]) -> Merged<'static> {
        merged_pairs_with(material, setup, pairs, Instrument::nominal())
    }

    fn merged_pairs_with(
        material: &str,
        setup: Setup,
        pairs: &[(f64, f64)],
        instrument: Instrument,
    ) -> Merged<'static> {
        let library = materials::by_name(material).unwrap();
        let sim = Simulator::with_instrument(library, setup, SensorModel::default(), 1, instrument);
        let settings: Vec<Setting> = pairs
            .iter()
            .map(|&(e, o)| Setting { angle_deg: 60.0, excitation: Excitation::Band(e), emission_nm: o })
            .collect();
        let radiance: Vec<f32> =
            settings.iter().flat_map(|s| sim.rates(s.angle_deg, Some(s.excitation), s.emission_nm)).collect();
        let n = radiance.len();
        let valid: Vec<u8> = radiance.iter().map(|&r| u8::from(r > 0.0)).collect();
        let info = MergeInfo {
            units: String::new(),
            settings,
            setup,
            sensor: SensorModel::default(),
            spectra: crate::schema::dataset::SpectralData::of_virtual_rig(),
            material: Some(material.into()),
            acquisition_hours: None,
        };
        let shape = [info.settings.len(), setup.height, setup.width];
        let artifact = Artifact::new("merged")
            .with_json("merge.json", &info)
            .with_npy_slice("radiance.npy", &shape, &radiance)
            .with_npy_slice("variance.npy", &shape, &vec![1.0f32; n])
            .with_npy_slice("valid.npy", &shape, &valid);
        // Tests only: the views borrow the artifact for the rest of the test process.
        Merged::read(Box::leak(Box::new(artifact)), "radiance").unwrap()
    }

    fn residual(sample: &Merged, assumed: Setup) -> f64 {
        let reference = merged("spectralon", sample.info.setup);
        let mut sample = clone(sample);
        sample.info.setup = assumed;
        let angles = distinct_angles(&sample.info.settings);
        let geometry = Geometry::new(assumed, &angles);
        let references = reference.pair_levels(0.1).unwrap();
        let model = SpectralModel::new(&sample.info.spectra).unwrap();
        let mut c = Calibrated::new(&sample, &angles);
        let (mut values, mut valids) = (vec![], vec![]);
        for (s, setting) in sample.info.settings.clone().iter().enumerate() {
            let row = c
                .setting(s, setting, &sample, &geometry, &references, &model, &CalibrateParams::default(), false)
                .unwrap();
            values.extend(row.value);
            valids.extend(row.valid);
        }
        reciprocity_residual(&c, &values, &valids, &sample, &geometry, &angles, |_| {})
    }

    fn clone<'a>(m: &Merged<'a>) -> Merged<'a> {
        Merged {
            info: m.info.clone(),
            radiance: m.radiance.clone(),
            variance: m.variance.clone(),
            valid: m.valid.clone(),
            pixels: m.pixels,
        }
    }

    /// The same, with the instrument off its datasheet (three draws; the dataset records the
    /// datasheet). Measured noise-free, pair by pair → rectified: near-diagonal 13.5–13.8 % →
    /// 7.8–11.1 % (fluorescent yellow), 23–29 % → 10.7–12.9 % (orange); diagonal 0.74–1.64 % →
    /// 0.59–1.54 %; far 4.7–5.9 % → 4.3–6.0 %, against 0.05–0.1 % on the datasheet rig: the
    /// fluorescence scale ∫E·∫R/w comes from the nominal passbands, which the Spectralon's
    /// diagonal cannot correct (it measures ∫E·R). That gap is what a self-calibration of the
    /// passbands from the Spectralon's leak pattern would close; this test pins where it stands.
    #[test]
    fn a_deviating_instrument_keeps_the_rectification_gain_and_shows_the_datasheet_gap() {
        let off = CalibrateParams { bandpass_rectification: false, ..CalibrateParams::default() };
        for seed in [7, 8, 9] {
            let instrument = Instrument::deviating(seed);
            for material in ["fluorescent_yellow", "fluorescent_orange"] {
                let before = class_errors_with(material, &off, &instrument);
                let after = class_errors_with(material, &CalibrateParams::default(), &instrument);
                let context = format!("seed {seed} {material}: {before:?} → {after:?}");
                assert!(after[1] < 0.9 * before[1] && after[1] < 0.14, "{context}");
                // Orange with seed 7 keeps its diagonal (1.536 % → 1.540 %): within 1 %.
                assert!(after[0] < 1.01 * before[0] && after[0] < 0.016, "{context}");
                assert!((0.04..0.07).contains(&after[2]), "{context}");
            }
        }
    }

    /// Which deviation makes the far-fluorescence gap (noise-free, fluorescent yellow, seeds 7–9,
    /// one deviation at a time). Measured far error: filter centres 3.9–6.6 %, filter widths
    /// 1.4–2.8 %, QE shape 0.24–1.2 %, lamp shape 0.04–0.21 %; the centres also make the
    /// diagonal's 0.6–1.3 % (the others leave it at 0.03 %). A filter's centre is where a band
    /// measures, and the Spectralon's diagonal (same filter on both sides) cannot see it; its
    /// leak into the next band can see only the difference between neighbouring centres. The
    /// bounds are the measured ranges widened by a fifth.
    #[test]
    fn filter_centres_make_most_of_the_datasheet_gap() {
        use crate::acquisition::instrument::Deviation;
        let bounds = [
            (Deviation::FilterCentres, 0.031..0.079),
            (Deviation::FilterWidths, 0.011..0.034),
            (Deviation::QuantumEfficiency, 0.0..0.015),
            (Deviation::Lamp, 0.0..0.0026),
        ];
        for seed in [7, 8, 9] {
            let instrument = Instrument::deviating(seed);
            for (part, range) in bounds.clone() {
                let [diagonal, _, far] =
                    class_errors_with("fluorescent_yellow", &CalibrateParams::default(), &instrument.only(part));
                assert!(range.contains(&far), "seed {seed} {part:?}: far {far}");
                let diagonal_range = if part == Deviation::FilterCentres { 0.005..0.016 } else { 0.0..0.0005 };
                assert!(diagonal_range.contains(&diagonal), "seed {seed} {part:?}: diagonal {diagonal}");
            }
        }
    }

    /// The rig characterized against absolute references (`spectra = "measured"`: filters and
    /// lamp read by a spectrometer, QE measured) closes most of the datasheet gap, noise-free,
    /// seeds 7–9. Measured far fluorescence, datasheet → measured: fluorescent yellow 4.3 / 4.9 /
    /// 5.2 % → 0.43 / 0.62 / 0.58 % (diagonal 0.64 / 0.59 / 1.25 % → 0.035 / 0.075 / 0.090 %);
    /// brightened plastic CIBA12 5.6 / 10.1 / 8.2 % → 1.43 / 1.46 / 1.15 %. What is left is the
    /// readings' own error (a nominal rig read the same way: yellow 0.36–0.48 %, CIBA12
    /// 0.69–1.02 %; read by its datasheet 0.10 % and 0.66 %). Bounds: the largest measured value
    /// plus 20 % (nothing here is random).
    #[test]
    fn a_characterized_rig_closes_the_datasheet_gap() {
        use crate::acquisition::characterization::measured_spectra;
        let params = CalibrateParams::default();
        for (material, far_bound, diagonal_bound) in
            [("fluorescent_yellow", 0.0075, 0.0011), ("measured_brightened_plastic_ciba12", 0.0175, 0.009)]
        {
            for seed in [7, 8, 9] {
                let instrument = Instrument::deviating(seed);
                let [_, _, far_datasheet] = class_errors_with(material, &params, &instrument);
                let read = measured_spectra(&instrument, seed);
                let [diagonal, _, far] = class_errors_recorded(material, &params, &instrument, &read);
                assert!(
                    far < far_bound && far < far_datasheet / 3.0,
                    "{material} seed {seed}: far {far_datasheet} → {far}"
                );
                assert!(diagonal < diagonal_bound, "{material} seed {seed}: diagonal {diagonal}");
            }
        }
    }

    #[test]
    fn reciprocity_validates_the_geometry() {
        let setup = Setup::new(96, 96);
        let sample = merged("dull_red", setup);
        let right = residual(&sample, setup);
        let wrong = residual(&sample, Setup { focal_px: setup.focal_px * 1.1, ..setup });
        assert!(right < 0.03, "the true geometry is reciprocal: {right}");
        assert!(wrong > 2.0 * right, "a 10 % focal-length error shows: {wrong} vs {right}");
    }

    /// Measured filter readings replace the datasheet's shapes (the slit's blur taken out), and a
    /// reading set that lacks a setting is refused by name.
    #[test]
    fn measured_filter_readings_stand_in_for_the_datasheet() {
        use crate::acquisition::characterization::Characterization;
        let instrument = Instrument::deviating(7);
        let mut data = SpectralData::of_virtual_rig();
        data.filter_transmission = Some(Characterization::new(7).filters(&instrument));
        let model = SpectralModel::new(&data).unwrap();
        let datasheet = SpectralModel::new(&SpectralData::of_virtual_rig()).unwrap();
        // Relative L2 difference from the instrument's true shape, for the worst setting.
        let off = |a: &Spectrum, b: &Spectrum| {
            let d: f64 = a.0.iter().zip(&b.0).map(|(x, y)| (x - y).powi(2)).sum();
            (d / b.0.iter().map(|y| y * y).sum::<f64>()).sqrt()
        };
        let worst = |m: &SpectralModel| {
            spectra::excitation_bands().iter().map(|&c| off(&m.filter(c), &instrument.filter(c))).fold(0.0, f64::max)
        };
        // Measured: 0.63 % from the readings (the spectrometer's wavelength error and noise), 21.7 %
        // from the datasheet (centres off by up to 2 nm).
        assert!(worst(&model) < 0.01 && worst(&datasheet) > 0.15, "{} {}", worst(&model), worst(&datasheet));
        data.filter_transmission.as_mut().unwrap().filters.retain(|f| f.centre_nm != 460.0);
        let message = SpectralModel::new(&data).err().unwrap();
        assert!(message.contains("no reading of the 460 nm filter setting"), "{message}");
    }

    /// A dim band 5 % off hides under a pooled error of the bright ones; per band it is the
    /// worst, named by its wavelength. A band with (almost) no signal is not scored.
    #[test]
    fn a_dim_band_off_by_five_percent_is_the_worst_band_not_a_pooled_fraction() {
        let emission = spectra::emission_bands();
        let band = |level: f64, relative_error: f64| ClassErrors {
            squared_error: 100.0 * (level * relative_error).powi(2),
            squared_truth: 100.0 * level * level,
            count: 100,
        };
        let mut bands: Vec<ClassErrors> = emission.iter().map(|_| band(0.8, 0.005)).collect();
        bands[9] = band(0.04, 0.05);
        bands[16] = band(1e-6, 0.9);
        let metrics: BTreeMap<&str, f64> = diagonal_band_metrics(&bands, &emission).into_iter().collect();
        assert!((metrics["rel_rmse_diagonal_nonspecular"] - 0.005).abs() < 1e-4, "{metrics:?}");
        assert!((metrics["rel_rmse_diagonal_band_max_nonspecular"] - 0.05).abs() < 1e-12, "{metrics:?}");
        assert_eq!(metrics["diagonal_band_max_nm"], emission[9]);
        assert!((metrics["rel_rmse_diagonal_band_median_nonspecular"] - 0.005).abs() < 1e-12, "{metrics:?}");
        assert_eq!(metrics["diagonal_bands_scored"], 16.0);
        assert!(diagonal_band_metrics(&vec![ClassErrors::default(); 17], &emission).is_empty());
    }

    #[test]
    fn spectralon_rows_sum_to_its_reflectivity() {
        let setup = Setup::new(64, 64);
        let reference = merged("spectralon", setup);
        let references = reference.pair_levels(0.1).unwrap();
        let model = SpectralModel::new(&reference.info.spectra).unwrap();
        let angles = distinct_angles(&reference.info.settings);
        let geometry = Geometry::new(setup, &angles);
        let mut c = Calibrated::new(&reference, &angles);
        let (mut value, mut valid) = (vec![], vec![]);
        for (s, setting) in reference.info.settings.iter().enumerate() {
            let row = c
                .setting(s, setting, &reference, &geometry, &references, &model, &CalibrateParams::default(), false)
                .unwrap();
            value.extend(row.value);
            valid.extend(row.valid);
        }
        // Calibrated Spectralon: R = 0.99/π on every diagonal pair, at every lit pixel.
        let expected = 0.99 / std::f64::consts::PI;
        let values: Vec<f64> = value.iter().zip(&valid).filter(|(_, &v)| v == 1).map(|(&x, _)| x as f64).collect();
        assert!(!values.is_empty());
        assert!(values.iter().all(|v| (v / expected - 1.0).abs() < 1e-3), "{:?}", &values[..3]);
    }

    /// Calibrated values of every setting (settings × pixels) and their validity, as the stage
    /// computes them (rectified where `params` and the settings allow).
    fn calibrate(sample: &Merged, reference: &Merged, params: &CalibrateParams) -> (Calibrated, Vec<f32>, Vec<u8>) {
        let angles = distinct_angles(&sample.info.settings);
        let geometry = Geometry::new(sample.info.setup, &angles);
        let references = reference.pair_levels(0.1).unwrap();
        let model = SpectralModel::new(&sample.info.spectra).unwrap();
        let rectification = params
            .bandpass_rectification
            .then(|| Rectification::new(&sample.info.settings, &angles, &references, &model, params).unwrap());
        let mut c = Calibrated::new(sample, &angles);
        let (mut value, mut valid) = (vec![], vec![]);
        let inputs = CalibrationInputs { sample, geometry: &geometry, references: &references, model: &model, params };
        c.rows(&inputs, rectification.as_ref(), &stage_api::TestContext, |row| {
            value.extend(row.value);
            valid.extend(row.valid);
            Ok(())
        })
        .unwrap();
        (c, value, valid)
    }

    /// Noise-free, all pairs at 60°: each diagonal band's relative RMSE off the highlight, as the
    /// stage's `rel_rmse_diagonal_band_*` metrics score it, against `band_matrix_at`.
    fn diagonal_band_errors(material: &str, params: &CalibrateParams) -> Vec<(f64, f64)> {
        let setup = Setup::new(32, 32);
        let pairs: Vec<(f64, f64)> =
            spectra::all_pairs().iter().map(|p| (p.excitation.wavelength(), p.emission)).collect();
        let reference = merged_pairs_with("spectralon", setup, &pairs, Instrument::nominal());
        let sample = merged_pairs_with(material, setup, &pairs, Instrument::nominal());
        let truth = materials::by_name(material).unwrap();
        let (_, value, valid) = calibrate(&sample, &reference, params);
        let pixels = Geometry::new(setup, &[60.0]).angle(0);
        let emission = spectra::emission_bands();
        let cone = SPECULAR_CONE_DEG.to_radians().cos();
        let mut bands = vec![ClassErrors::default(); emission.len()];
        for p in 0..sample.pixels {
            let Some(g) = pixels[p].filter(|g| g.wi[2] > 0.1 && g.wo[2] > 0.1) else { continue };
            if normalize([g.wi[0] + g.wo[0], g.wi[1] + g.wo[1], g.wi[2] + g.wo[2]])[2] >= cone {
                continue;
            }
            let r = truth.band_matrix_at(g.normal, g.wi, g.wo);
            for (s, &(li, lo)) in pairs.iter().enumerate() {
                let k = s * sample.pixels + p;
                if li != lo || valid[k] == 0 {
                    continue;
                }
                let o = emission.iter().position(|&x| x == lo).unwrap();
                let i = spectra::excitation_bands().iter().position(|&x| x == li).unwrap();
                bands[o].add((value[k] as f64 - r[o][i]).powi(2), r[o][i].powi(2));
            }
        }
        emission.iter().zip(&bands).map(|(&nm, b)| (nm, (b.squared_error / b.squared_truth).sqrt())).collect()
    }

    /// What pooling hides: noise-free, the rectified diagonal of the cerise pigment is 0.16 %
    /// off pooled over its pixels and bands, but its 560 nm band is 5.7 % off the highlight,
    /// next to the absorption edge (reflectance 0.03 at 570 nm, 0.42 at 600 nm), which one
    /// smooth value per 20 nm band cannot follow: a piecewise-linear or blended reflectance
    /// basis did no better (5.0–9.1 %), and pair by pair the band is 1.3 % off (worst 1.65 %, at
    /// 520 nm). Measured worst bands, rectified (pair by pair): fluorescent yellow 0.82 % at
    /// 440 nm (1.23 % at 480), CIBA12 7.8 % at 400 nm (3.65 % at 420: the brightener's
    /// reflectance climbs steeply below 400 nm, where no band measures it), textile yellow
    /// 2.1 % at 400 nm (4.6 %). Bounds: the measured values plus 20 % (nothing here is random).
    #[test]
    fn band_by_band_the_diagonal_shows_what_pooling_hides() {
        let worst = |material: &str, rectified: bool| {
            let params = CalibrateParams { bandpass_rectification: rectified, ..CalibrateParams::default() };
            diagonal_band_errors(material, &params).into_iter().fold((0.0, 0.0), |a, b| if b.1 > a.1 { b } else { a })
        };
        let cerise = worst("measured_pigment_cerise", true);
        assert_eq!(cerise.0, 560.0, "{cerise:?}");
        assert!(cerise.1 < 0.068, "{cerise:?}");
        assert!(class_errors("measured_pigment_cerise", &CalibrateParams::default())[0] < 0.05 * cerise.1);
        for (material, rectified, measured) in [
            ("fluorescent_yellow", true, 0.0082),
            ("fluorescent_yellow", false, 0.0123),
            ("measured_pigment_cerise", false, 0.0165),
            ("measured_brightened_plastic_ciba12", true, 0.078),
            ("measured_textile_yellow", true, 0.0213),
            ("measured_textile_yellow", false, 0.0464),
        ] {
            let (nm, error) = worst(material, rectified);
            assert!(error < 1.2 * measured, "{material} (rectified: {rectified}): {error} at {nm} nm");
        }
    }

    /// RMS error over RMS truth per class (diagonal, Stokes shift ≤ 40 nm, > 40 nm) of noise-free
    /// calibrated values of all 170 pairs against `band_matrix_at` (the simulator integrates the
    /// continuous spectra through the filters; the truth box-averages them: independent paths).
    fn class_errors(material: &str, params: &CalibrateParams) -> [f64; 3] {
        class_errors_with(material, params, &Instrument::nominal())
    }

    fn class_errors_with(material: &str, params: &CalibrateParams, instrument: &Instrument) -> [f64; 3] {
        class_errors_recorded(material, params, instrument, &crate::schema::dataset::SpectralData::of_virtual_rig())
    }

    /// As `class_errors_with`, with the datasets recording `spectra` (e.g. filter readings).
    fn class_errors_recorded(
        material: &str,
        params: &CalibrateParams,
        instrument: &Instrument,
        spectra_recorded: &SpectralData,
    ) -> [f64; 3] {
        let setup = Setup::new(32, 32);
        let pairs: Vec<(f64, f64)> =
            spectra::all_pairs().iter().map(|p| (p.excitation.wavelength(), p.emission)).collect();
        let mut reference = merged_pairs_with("spectralon", setup, &pairs, instrument.clone());
        let mut sample = merged_pairs_with(material, setup, &pairs, instrument.clone());
        reference.info.spectra = spectra_recorded.clone();
        sample.info.spectra = spectra_recorded.clone();
        let truth = materials::by_name(material).unwrap();
        let (_, value, valid) = calibrate(&sample, &reference, params);
        let pixels = Geometry::new(setup, &[60.0]).angle(0);
        let (emission, excitation) = (spectra::emission_bands(), spectra::excitation_bands());
        let (mut error, mut total) = ([0.0; 3], [0.0; 3]);
        let mut diagonal_total = 0.0;
        for p in 0..sample.pixels {
            let Some(g) = pixels[p].filter(|g| g.wi[2] > 0.1 && g.wo[2] > 0.1) else { continue };
            let r = truth.band_matrix_at(g.normal, g.wi, g.wo);
            for (s, &(li, lo)) in pairs.iter().enumerate() {
                let k = s * sample.pixels + p;
                if valid[k] == 0 {
                    continue;
                }
                let (o, i) = (
                    emission.iter().position(|&x| x == lo).unwrap(),
                    excitation.iter().position(|&x| x == li).unwrap(),
                );
                let class = if lo == li {
                    0
                } else if lo - li <= 40.0 {
                    1
                } else {
                    2
                };
                error[class] += (value[k] as f64 - r[o][i]).powi(2);
                total[class] += r[o][i].powi(2);
                if class == 0 {
                    diagonal_total += r[o][i].powi(2);
                }
            }
        }
        // Fluorescence classes against the reflection where they carry (almost) nothing.
        [0, 1, 2].map(|c| (error[c] / total[c].max(1e-6 * diagonal_total)).sqrt())
    }

    /// Noise-free, all 170 pairs at one angle: rectification (reflection and fluorescence
    /// deconvolved together) against the per-pair leak correction. Measured (before → after;
    /// near = Stokes shift ≤ 40 nm, far above it):
    ///
    /// | material | diagonal | near | far |
    /// |---|---|---|---|
    /// | fluorescent yellow | 0.30 → 0.030 % | 12.8 → 0.59 % | 2.13 → 0.099 % |
    /// | fluorescent orange | 0.26 → 0.022 % | 23.1 → 0.52 % | 1.70 → 0.053 % |
    /// | fluorescent pink | 0.35 → 0.071 % | 8.3 → 0.77 % | 1.61 → 0.058 % |
    /// | textile yellow (measured) | 0.43 → 0.21 % | 6.6 → 1.39 % | 1.42 → 0.37 % |
    /// | cerise (measured) | 0.40 → 0.16 % | 9.0 → 1.59 % | 1.25 → 0.61 % |
    /// | brightened plastic CIBA12 (measured) | 0.70 → 0.52 % | 7.9 → 6.7 % | 1.73 → 0.66 % |
    ///
    /// With reflection rectified alone (the fluorescence as piecewise constant band pairs) near
    /// was 1.9–3.8 % and far unchanged. The measured matrices are not separable, so their kernels
    /// are not the model's smooth tensor spline: they keep more. The optically brightened plastic
    /// gains least next to the diagonal: its reflectance climbs steeply just below 400 nm, where
    /// no diagonal pair exists and the basis's straight continuation is a guess. Bounds: the
    /// measured values plus 20 % (nothing here is random).
    #[test]
    fn bandpass_rectification_removes_the_leak_and_the_passbands_blur() {
        let off = CalibrateParams { bandpass_rectification: false, ..CalibrateParams::default() };
        // (material, [diagonal, near, far] measured after rectification)
        let materials = [
            ("fluorescent_yellow", [0.00030, 0.0059, 0.00099]),
            ("fluorescent_orange", [0.00022, 0.0052, 0.00053]),
            ("fluorescent_pink", [0.00071, 0.0077, 0.00058]),
            ("measured_textile_yellow", [0.0021, 0.0139, 0.0037]),
            ("measured_pigment_cerise", [0.0016, 0.0159, 0.0061]),
            ("measured_brightened_plastic_ciba12", [0.0052, 0.0674, 0.0066]),
        ];
        for (material, measured) in materials {
            let (before, after) = (class_errors(material, &off), class_errors(material, &CalibrateParams::default()));
            for (class, name) in ["diagonal", "near", "far"].iter().enumerate() {
                assert!(
                    after[class] < 1.2 * measured[class] && after[class] < 0.9 * before[class],
                    "{material}: {name} {} → {}",
                    before[class],
                    after[class]
                );
            }
        }
    }

    /// 380 nm has no diagonal pair; its leak into 380 → 400 nm is reflection near 390 nm, which
    /// the 400 → 400 nm pair stands in for. The truth is `band_matrix` of the material, its own
    /// code path (the simulator integrates the continuous spectra through the filters).
    #[test]
    fn the_380_nm_leak_is_removed_with_the_first_diagonal_standing_in() {
        let setup = Setup::new(48, 48);
        let pairs = [(380.0, 400.0), (400.0, 400.0)];
        let reference = merged_pairs("spectralon", setup, &pairs);
        let left_in = CalibrateParams { crosstalk_correction: false, ..CalibrateParams::default() };
        let geometry = Geometry::new(setup, &[60.0]);
        let pixels = geometry.angle(0);
        for material in ["dull_red", "fluorescent_yellow", "measured_brightened_plastic_ciba12"] {
            let sample = merged_pairs(material, setup, &pairs);
            let truth = materials::by_name(material).unwrap();
            // Mean |error| of 380 → 400 nm relative to the mean 400 nm reflection.
            let error = |params: &CalibrateParams| {
                let (c, value, valid) = calibrate(&sample, &reference, params);
                assert_eq!(c.without_diagonal, [true, false]);
                let p = sample.pixels;
                let (mut error, mut diagonal, mut n) = (0.0, 0.0, 0.0);
                for i in (0..p).filter(|&i| valid[i] == 1 && valid[p + i] == 1) {
                    let g = pixels[i].unwrap();
                    let r = truth.band_matrix_at(g.normal, g.wi, g.wo);
                    error += (value[i] as f64 - r[0][0]).abs();
                    diagonal += r[0][1];
                    n += 1.0;
                }
                assert!(n > 100.0);
                error / diagonal
            };
            let (kept, removed) = (error(&left_in), error(&CalibrateParams::default()));
            assert!(kept > 0.05, "{material}: the leak is there to remove: {kept}");
            // Measured (error / R[400][400]): 11.4 % → 5·10⁻⁹ (dull red), 11.4 % → 3.7·10⁻⁵
            // (fluorescent yellow); 8.7 % → 3.1 % on the optically brightened plastic, whose
            // reflectance climbs steeply from 390 to 400 nm (its brightener absorbs the UV), so
            // the 400 nm pair is an imperfect stand-in there and part of what is left is the
            // passbands' shape next to the diagonal (bandpass rectification is not done yet).
            let bound = if material.contains("brightened") { 0.4 } else { 1e-3 };
            assert!(removed < bound * kept, "{material}: the stand-in removes it: {removed} vs {kept}");
        }
    }
}
