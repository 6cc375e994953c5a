//! `hdr_merge`: per-pixel signal rate (electrons/s) from each exposure series of a capture.
//!
//! The default estimator is noise-aware: each unsaturated exposure k gives s_k = g·(d_k − dark_k)
//! electrons, an unbiased estimate s_k/t_k of the rate r with variance
//! v_k(r) = r·t_k + D·t_k + σ_r² + g²/12 (+ the dark frame's own D·t_k + σ_r² + g²/12 when a
//! single dark frame is subtracted), and the estimates are combined with weights t_k²/v_k(r),
//! iterating r from the pooled estimate Σs/Σt (Granados et al. 2010, "Optimal HDR reconstruction
//! with linear digital cameras"). The reported variance is 1/Σ t_k²/v_k. The Cramér–Rao bound of
//! a series, for a dark level known exactly, is 1/Σ t_k²/(r t_k + D t_k + σ_r² + g²/12) over its
//! unsaturated exposures. The Debevec–Malik hat-weighted merge is kept as `method = "hat"`.

use crate::acquisition::devices::{FrameKind, FrameRecord};
use crate::acquisition::sensor::SensorModel;
use crate::processing::dark_fit::FittedDark;
pub use crate::processing::merge_estimator::{merge_series, Exposure, Merged};
use crate::schema::dataset::{self, Manifest, TruthSetting};
use crate::schema::merge::{MergeInfo, Setting};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use stage_api::{
    ArrayView, Artifact, Context, Inputs, JobResources, NpyWriter, Outputs, ParamError, Params, Port, StageError,
    StageKind,
};
use std::collections::BTreeMap;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Inverse-variance weights from the sensor's noise model.
    #[default]
    NoiseOptimal,
    /// Debevec & Malik 1997: a hat over the DN range (the baseline).
    Hat,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DarkModel {
    /// Subtract a dark level fitted to every dark frame of the angle (the session's where the
    /// angle has none): per-pixel bias plus a shared dark current, hot pixels with their own
    /// (keeps fixed pattern and hot pixels out; adds about 1/n of one frame's noise for n dark
    /// frames). See [`super::dark_fit`].
    #[default]
    Fitted,
    /// Subtract the dark frame of the same exposure, pixel by pixel (keeps hot pixels and fixed
    /// pattern out; adds the dark frame's noise: twice the variance of a dim pixel).
    Frame,
    /// Subtract the dark frame's mean (no added noise; assumes no fixed pattern).
    Mean,
    /// Subtract bias + dark current · t from the sensor model (no dark frames needed).
    Model,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MergeParams {
    pub method: Method,
    pub dark: DarkModel,
    /// DN below the clip level that already count as saturated, in read-noise sigmas.
    pub saturation_margin_sigma: f64,
}

impl Default for MergeParams {
    fn default() -> Self {
        MergeParams { method: Method::NoiseOptimal, dark: DarkModel::Fitted, saturation_margin_sigma: 2.0 }
    }
}

impl Params for MergeParams {
    fn validate(&self) -> Result<(), ParamError> {
        if !(self.saturation_margin_sigma.is_finite() && (0.0..=100.0).contains(&self.saturation_margin_sigma)) {
            return Err(ParamError::new("saturation_margin_sigma", "must be between 0 and 100"));
        }
        Ok(())
    }
}

pub struct HdrMerge;

impl StageKind for HdrMerge {
    const KIND: &'static str = "hdr_merge";
    const VERSION: u32 = 5;
    const DESCRIPTION: &'static str =
        "Merges exposure series into per-pixel signal rates with variances and a validity mask.";
    type Params = MergeParams;

    fn inputs() -> Vec<Port> {
        vec![Port::new("capture", "capture", "a capture (dataset with frames and dark frames)")]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(
            "radiance",
            "radiance",
            "radiance.npy, variance.npy (float32, settings × H × W, e⁻/s), valid.npy (uint8), merge.json, preview.png",
        )]
    }
    fn job_resources(_: &MergeParams) -> JobResources {
        JobResources { cpus: 4, memory_mb: 256, memory_per_input_mb: 1.0, time_limit_minutes: 60 }
    }

    fn run(params: &MergeParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        let capture = inputs.get("capture")?;
        let manifest: Manifest = capture.json(dataset::MANIFEST)?;
        let series = group_series(&manifest);
        let darks = dark_frames(&manifest);
        let (width, height) = (manifest.setup.width, manifest.setup.height);
        let pixels = width * height;
        let settings: Vec<Setting> = series.iter().map(|s| s.setting.clone()).collect();
        let truth = TruthRates::of(capture, &manifest, &settings)?;
        let mut accuracy = Accuracy::new(&manifest, params.saturation_margin_sigma, truth.is_some());
        let shape = [settings.len(), height, width];
        let (mut radiance, mut variance, mut valid) =
            (NpyWriter::create(ctx, &shape)?, NpyWriter::create(ctx, &shape)?, NpyWriter::create(ctx, &shape)?);
        // One series at a time: its light frames are decoded, merged, written and dropped; dark
        // frames are decoded once and kept while the series of one angle use them (a handful
        // per exposure), then dropped: kept for every angle they grew memory with the angles.
        let mut dark_cache: BTreeMap<usize, Vec<u16>> = BTreeMap::new();
        let mut cached_angle: Option<u64> = None;
        let mut fitted: Option<(Vec<usize>, FittedDark)> = None;
        let (mut fitted_frames, mut hot_pixels) = (usize::MAX, 0usize);
        let mut preview: Vec<Vec<f32>> = vec![];
        for (done, serie) in series.iter().enumerate() {
            if ctx.cancelled() {
                return Err(StageError::Cancelled);
            }
            let records: Vec<&FrameRecord> = serie.frames.iter().map(|&f| &manifest.frames[f].record).collect();
            let dark_of: Vec<Option<usize>> = records.iter().map(|r| darks.find(r.angle_deg, r.exposure_s)).collect();
            let angle = serie.setting.angle_deg.to_bits();
            if cached_angle != Some(angle) {
                dark_cache.retain(|d, _| dark_of.contains(&Some(*d)));
                cached_angle = Some(angle);
                if params.dark == DarkModel::Fitted {
                    // Angles without dark frames of their own share the session's: one fit
                    // serves them all (it was decoded and fitted again at each angle).
                    let frames = darks.of_angle(serie.setting.angle_deg);
                    if fitted.as_ref().is_none_or(|(of, _)| *of != frames) {
                        let fit = fit_dark(capture, &manifest, &frames, serie.setting.angle_deg)?;
                        fitted = Some((frames, fit));
                    }
                    let fit = &fitted.as_ref().expect("fitted just above").1;
                    (fitted_frames, hot_pixels) = (fitted_frames.min(fit.frames), hot_pixels.max(fit.hot_pixels));
                }
            }
            for &d in dark_of.iter().flatten().filter(|_| params.dark != DarkModel::Fitted) {
                if let std::collections::btree_map::Entry::Vacant(slot) = dark_cache.entry(d) {
                    slot.insert(decode_frame(capture, &manifest, d)?);
                }
            }
            let lights =
                serie.frames.par_iter().map(|&f| decode_frame(capture, &manifest, f)).collect::<Result<Vec<_>, _>>()?;
            let exposures: Vec<Exposure> = records
                .iter()
                .zip(&lights)
                .zip(&dark_of)
                .map(|((record, light), dark)| Exposure {
                    exposure_s: record.exposure_s,
                    light,
                    dark: dark.and_then(|d| dark_cache.get(&d)).map(Vec::as_slice),
                })
                .collect();
            let merged =
                merge_series(&exposures, fitted.as_ref().map(|(_, fit)| fit), &manifest.sensor, params, pixels)?;
            accuracy.add(serie, &merged, truth.as_ref().map(|t| t.row(done)));
            if let Some(truth) = &truth {
                truth.release(done);
            }
            radiance.write(&merged.radiance)?;
            variance.write(&merged.variance)?;
            valid.write(&merged.valid)?;
            if preview.len() < PREVIEW_SETTINGS {
                preview.push(merged.radiance);
            }
            ctx.progress(done as u64 + 1, series.len() as u64);
        }
        let info = MergeInfo {
            units: "electrons per second of signal (dark current and bias removed)".into(),
            settings,
            setup: manifest.setup,
            sensor: manifest.sensor,
            spectra: manifest.spectra.clone(),
            material: manifest.truth.as_ref().map(|t| t.material.clone()),
            acquisition_hours: Some(manifest.acquisition.hours),
        };
        let preview = preview_figure(&preview, &info.settings, width, height).map_err(StageError::Failed)?;
        let artifact = Artifact::new("radiance")
            .with_data("radiance.npy", radiance.finish()?)
            .with_data("variance.npy", variance.finish()?)
            .with_data("valid.npy", valid.finish()?)
            .with_json("merge.json", &info)
            .with_file("preview.png", preview.png)
            .with_file("preview.svg", preview.svg.into_bytes());
        let mut outputs = Outputs::default().with("radiance", artifact);
        if series.is_empty() {
            // A round whose plan chose no angles: an empty result, and no figures of nothing.
            return Ok(
                outputs.warning("the capture holds no light frames (a plan that chose no angles?): nothing merged")
            );
        }
        if params.dark == DarkModel::Fitted {
            outputs = outputs
                .metric("dark_frames_fitted_min_per_angle", fitted_frames as f64)
                .metric("hot_pixels_max_per_angle", hot_pixels as f64);
        }
        for (name, value) in accuracy.finish() {
            outputs = outputs.metric(name, value);
        }
        Ok(outputs)
    }
}

/// Settings shown in `preview.png`.
const PREVIEW_SETTINGS: usize = 12;

fn decode_frame(capture: &Artifact, manifest: &Manifest, frame: usize) -> Result<Vec<u16>, StageError> {
    let (width, height, max_dn) = (manifest.setup.width, manifest.setup.height, manifest.sensor.max_dn());
    let entry = &manifest.frames[frame];
    let data = capture.data(&entry.file)?;
    let decoded = dataset::decode_frame_file(&entry.file, data.as_bytes(), width, height, max_dn)
        .map_err(|m| StageError::Input { port: "capture".into(), message: format!("{}: {m}", entry.file) });
    // Each frame is decoded once (darks are kept decoded): its mapped pages can go, or the
    // resident set grows with every frame of the capture.
    data.release(0..data.as_bytes().len());
    decoded
}

/// The dark level of one angle, fitted to its dark `frames` (`DarkFrames::of_angle`: the
/// session's where the angle has none), decoded side by side.
fn fit_dark(
    capture: &Artifact,
    manifest: &Manifest,
    frames: &[usize],
    angle_deg: f64,
) -> Result<FittedDark, StageError> {
    let decoded = frames.par_iter().map(|&f| decode_frame(capture, manifest, f)).collect::<Result<Vec<_>, _>>()?;
    let input: Vec<(f64, &[u16])> =
        frames.iter().zip(&decoded).map(|(&f, d)| (manifest.frames[f].record.exposure_s, d.as_slice())).collect();
    if input.is_empty() {
        return Err(StageError::Input {
            port: "capture".into(),
            message: format!("no dark frame for angle {angle_deg}°; capture them, or set `dark = \"model\"`"),
        });
    }
    FittedDark::fit(&input, &manifest.sensor)
        .map_err(|m| StageError::Input { port: "capture".into(), message: format!("angle {angle_deg}°: {m}") })
}

struct Series {
    setting: Setting,
    /// Indices of its light frames in the manifest.
    frames: Vec<usize>,
}

/// Light frames grouped by (angle, pair), in the order the settings were first measured.
fn group_series(manifest: &Manifest) -> Vec<Series> {
    let mut series: Vec<Series> = vec![];
    for (i, entry) in manifest.frames.iter().enumerate() {
        let r = &entry.record;
        let Some(excitation) = r.excitation.filter(|_| r.kind == FrameKind::Light) else { continue };
        let setting = Setting { angle_deg: r.angle_deg, excitation, emission_nm: r.emission_nm };
        match series.iter_mut().find(|s| s.setting == setting) {
            Some(s) => s.frames.push(i),
            None => series.push(Series { setting, frames: vec![i] }),
        }
    }
    series
}

/// The dark frames of a capture by (angle, exposure) and by exposure alone (a session's darks
/// taken once serve every angle).
struct DarkFrames {
    by_angle: BTreeMap<(u64, u64), usize>,
    by_exposure: BTreeMap<u64, usize>,
}

impl DarkFrames {
    /// Every dark frame taken at `angle_deg`, or the session's (one per exposure time) if none was.
    fn of_angle(&self, angle_deg: f64) -> Vec<usize> {
        let at_angle: Vec<usize> =
            self.by_angle.iter().filter(|((a, _), _)| *a == angle_deg.to_bits()).map(|(_, &i)| i).collect();
        if at_angle.is_empty() {
            self.by_exposure.values().copied().collect()
        } else {
            at_angle
        }
    }

    fn find(&self, angle_deg: f64, exposure_s: f64) -> Option<usize> {
        self.by_angle
            .get(&(angle_deg.to_bits(), exposure_s.to_bits()))
            .or_else(|| self.by_exposure.get(&exposure_s.to_bits()))
            .copied()
    }
}

fn dark_frames(manifest: &Manifest) -> DarkFrames {
    let darks: Vec<(usize, &FrameRecord)> = manifest
        .frames
        .iter()
        .enumerate()
        .filter(|(_, e)| e.record.kind == FrameKind::Dark)
        .map(|(i, e)| (i, &e.record))
        .collect();
    DarkFrames {
        by_angle: darks.iter().map(|(i, r)| ((r.angle_deg.to_bits(), r.exposure_s.to_bits()), *i)).collect(),
        by_exposure: darks.iter().map(|(i, r)| (r.exposure_s.to_bits(), *i)).collect(),
    }
}

/// The capture's truth rates (viewed in place), row of each merged setting, if it carries them
/// for every setting.
struct TruthRates<'a> {
    rates: ArrayView<'a, f32>,
    rows: Vec<usize>,
    pixels: usize,
}

impl<'a> TruthRates<'a> {
    fn of(
        capture: &'a Artifact,
        manifest: &Manifest,
        settings: &[Setting],
    ) -> Result<Option<TruthRates<'a>>, StageError> {
        let Some(truth) = &manifest.truth else { return Ok(None) };
        let rates = capture.array::<f32>(&truth.rates_file)?;
        let pixels = manifest.setup.width * manifest.setup.height;
        let position = |s: &Setting| {
            truth.settings.iter().position(|t: &TruthSetting| {
                t.angle_deg == s.angle_deg && t.excitation == s.excitation && t.emission_nm == s.emission_nm
            })
        };
        let Some(rows) = settings.iter().map(position).collect::<Option<Vec<usize>>>() else { return Ok(None) };
        if rows.iter().any(|&r| (r + 1) * pixels > rates.len()) {
            return Err(StageError::Input {
                port: "capture".into(),
                message: format!("{} is smaller than its settings × pixels", truth.rates_file),
            });
        }
        Ok(Some(TruthRates { rates, rows, pixels }))
    }

    /// The truth of merged setting `s`.
    fn row(&self, s: usize) -> &[f32] {
        let r = self.rows[s];
        &self.rates[r * self.pixels..(r + 1) * self.pixels]
    }

    /// Gives back the mapped pages of setting `s`'s truth once compared (the truth of 29 angles
    /// × 5 pairs at 512² is 152 MB).
    fn release(&self, s: usize) {
        self.rates.release_rows(self.rows[s]..self.rows[s] + 1);
    }
}

/// The Cramér–Rao bound of a pixel's series for the true rate (dark level known exactly).
pub fn crlb(rate: f64, exposures: &[(f64, bool)], sensor: &SensorModel) -> f64 {
    let read = sensor.read_noise_e * sensor.read_noise_e + sensor.gain_e_per_dn * sensor.gain_e_per_dn / 12.0;
    let information: f64 = exposures
        .iter()
        .filter(|(_, saturated)| !saturated)
        .map(|&(t, _)| t * t / (rate.max(0.0) * t + sensor.dark_current_e_per_s * t + read))
        .sum();
    1.0 / information
}

/// What one pixel of a series adds to the accuracy sums.
enum PixelTerm {
    Unlit,
    Invalid,
    /// Squared error, squared true rate, and the bound with its brightness bin where finite.
    Valid {
        error2: f64,
        truth2: f64,
        bound: Option<(f64, i32)>,
    },
}

/// Pixels whose terms are held at once (32 bytes each).
const PIXELS_PER_BATCH: usize = 1 << 16;

/// The merge's accuracy against the truth (when the capture has one), series by series.
struct Accuracy<'m> {
    manifest: &'m Manifest,
    saturated: f64,
    with_truth: bool,
    error2: f64,
    truth2: f64,
    lit: usize,
    invalid: usize,
    /// The bound's sums leave out pixels whose mean saturates every exposure (a noise draw just
    /// under the clip made them valid; their bound is infinite).
    bounded_error2: f64,
    bound: f64,
    by_brightness: BrightnessBins,
    samples: usize,
}

/// Squared error and bound by true rate, in bins of 1/32 decade, so the ratio can be given per
/// brightness quartile without holding a value per pixel: pooled, bright pixels dominate it, and
/// the dim ones (where fluorescence lives) are exactly where a noisy dark frame adds variance.
#[derive(Default)]
struct BrightnessBins(BTreeMap<i32, (usize, f64, f64)>);

impl BrightnessBins {
    const PER_DECADE: f64 = 32.0;

    fn bin(rate: f64) -> i32 {
        (rate.log10() * Self::PER_DECADE).floor() as i32
    }

    fn add(&mut self, bin: i32, error2: f64, bound: f64) {
        let entry = self.0.entry(bin).or_default();
        *entry = (entry.0 + 1, entry.1 + error2, entry.2 + bound);
    }

    /// error² / bound in each quartile of pixels by true rate, dimmest first (a bin goes to the
    /// quartile its middle pixel falls in; 1/32 decade is finer than any quartile of a capture).
    fn quartile_ratios(&self) -> [f64; 4] {
        let total: usize = self.0.values().map(|b| b.0).sum();
        let mut sums = [(0.0, 0.0); 4];
        let mut before = 0usize;
        for &(count, error2, bound) in self.0.values() {
            let middle = before as f64 + count as f64 / 2.0;
            let q = ((4.0 * middle / total as f64) as usize).min(3);
            sums[q] = (sums[q].0 + error2, sums[q].1 + bound);
            before += count;
        }
        sums.map(|(error2, bound)| if bound > 0.0 { error2 / bound } else { f64::NAN })
    }
}

impl<'m> Accuracy<'m> {
    fn new(manifest: &'m Manifest, margin_sigma: f64, with_truth: bool) -> Accuracy<'m> {
        Accuracy {
            manifest,
            saturated: manifest.sensor.saturation_dn(margin_sigma),
            with_truth,
            error2: 0.0,
            truth2: 0.0,
            lit: 0,
            invalid: 0,
            bounded_error2: 0.0,
            bound: 0.0,
            by_brightness: BrightnessBins::default(),
            samples: 0,
        }
    }

    fn add(&mut self, serie: &Series, merged: &Merged, truth: Option<&[f32]>) {
        self.samples += merged.valid.len();
        let Some(truth) = truth else {
            self.invalid += merged.valid.iter().filter(|&&v| v == 0).count();
            return;
        };
        let (sensor, saturated) = (&self.manifest.sensor, self.saturated);
        let exposures: Vec<f64> = serie.frames.iter().map(|&f| self.manifest.frames[f].record.exposure_s).collect();
        let term = |p: usize| -> PixelTerm {
            let true_rate = truth[p] as f64;
            if true_rate <= 0.0 {
                return PixelTerm::Unlit;
            }
            if merged.valid[p] == 0 {
                return PixelTerm::Invalid;
            }
            let e = merged.radiance[p] as f64 - true_rate;
            let unsaturated: Vec<(f64, bool)> =
                exposures.iter().map(|&t| (t, sensor.mean_dn(true_rate, t) >= saturated)).collect();
            let bound = crlb(true_rate, &unsaturated, sensor);
            let bound = bound.is_finite().then(|| (bound, BrightnessBins::bin(true_rate)));
            PixelTerm::Valid { error2: e * e, truth2: true_rate * true_rate, bound }
        };
        // Each pixel's terms in parallel (its bound is most of the work), summed here in pixel
        // order, so the sums are those of a plain loop on any thread count.
        for start in (0..truth.len()).step_by(PIXELS_PER_BATCH) {
            let end = (start + PIXELS_PER_BATCH).min(truth.len());
            let terms: Vec<PixelTerm> = (start..end).into_par_iter().map(term).collect();
            for term in terms {
                match term {
                    PixelTerm::Unlit => {}
                    PixelTerm::Invalid => {
                        self.lit += 1;
                        self.invalid += 1;
                    }
                    PixelTerm::Valid { error2, truth2, bound } => {
                        self.lit += 1;
                        self.error2 += error2;
                        self.truth2 += truth2;
                        if let Some((bound, bin)) = bound {
                            self.bound += bound;
                            self.bounded_error2 += error2;
                            self.by_brightness.add(bin, error2, bound);
                        }
                    }
                }
            }
        }
    }

    fn finish(self) -> Vec<(&'static str, f64)> {
        if !self.with_truth {
            return vec![("invalid_fraction", self.invalid as f64 / self.samples.max(1) as f64)];
        }
        let (error2, truth2) = (self.error2, self.truth2);
        // No valid lit pixel: there is no error to report (NaN, shown as null), not a perfect 0.
        let rel_rmse = if truth2 > 0.0 { (error2 / truth2).sqrt() } else { f64::NAN };
        let [q1, q2, q3, q4] = self.by_brightness.quartile_ratios();
        vec![
            ("rel_rmse", rel_rmse),
            ("snr_db", if error2 > 0.0 { 10.0 * (truth2 / error2).log10() } else { f64::INFINITY }),
            ("variance_to_crlb", if self.bound > 0.0 { self.bounded_error2 / self.bound } else { f64::NAN }),
            ("variance_to_crlb_dimmest_quarter", q1),
            ("variance_to_crlb_second_quarter", q2),
            ("variance_to_crlb_third_quarter", q3),
            ("variance_to_crlb_brightest_quarter", q4),
            ("invalid_fraction", if self.lit > 0 { self.invalid as f64 / self.lit as f64 } else { 0.0 }),
        ]
    }
}

/// The first merged settings as labelled tiles on one log scale (e⁻/s), a row per angle.
fn preview_figure(
    images: &[Vec<f32>],
    settings: &[Setting],
    width: usize,
    height: usize,
) -> Result<crate::images::figure::Drawn, String> {
    use crate::images::figure::{self, Grid, Row};
    let views: Vec<&[f32]> = images.iter().map(Vec::as_slice).collect();
    let (tiles, bar) = figure::log_tiles(&views, width, height, 5.0, "merged signal rate (e⁻/s), log scale");
    let label =
        |s: &Setting| crate::acquisition::spectra::Pair { excitation: s.excitation, emission: s.emission_nm }.label();
    let mut rows: Vec<Row> = vec![];
    let mut columns: Vec<String> = vec![];
    let mut last_angle = None;
    let mut aligned = true;
    for (tile, setting) in tiles.iter().zip(settings) {
        if last_angle != Some(setting.angle_deg) {
            rows.push(Row { label: vec![format!("θ = {}°", setting.angle_deg)], panels: vec![] });
            last_angle = Some(setting.angle_deg);
        }
        let row = rows.last_mut().expect("a row was pushed");
        match columns.get(row.panels.len()) {
            None => columns.push(label(setting)),
            Some(heading) => aligned &= *heading == label(setting),
        }
        row.panels.push(Some(tile.clone()));
    }
    if !aligned {
        // Angles with different pairs: one labelled row per setting.
        columns = vec!["merged".into()];
        rows = tiles
            .into_iter()
            .zip(settings)
            .map(|(tile, s)| Row { label: vec![format!("θ = {}°", s.angle_deg), label(s)], panels: vec![Some(tile)] })
            .collect();
    }
    figure::grid(&Grid {
        title: "HDR merge: the first merged settings".into(),
        notes: vec![format!(
            "{} of {} settings shown (rows: turntable angle; columns: excitation → emission)",
            images.len(),
            settings.len()
        )],
        columns,
        rows,
        cell: (width, height),
        zoom: (96.0 / width as f64).ceil().max(1.0),
        colour_bars: vec![bar],
    })
}
#[cfg(test)]
mod tests {
    use super::*;

    /// Four decades of rates, evenly in log: each quartile is one decade. The dimmest decade has
    /// twice the bound's error, the rest exactly the bound; the pooled ratio hides it under the
    /// bright pixels' far larger bound.
    #[test]
    fn brightness_quartiles_show_what_pooling_hides() {
        let mut bins = BrightnessBins::default();
        let (mut error2, mut bound) = (0.0, 0.0);
        for i in 0..1280 {
            let rate = 10f64.powf(4.0 * (i as f64 + 0.5) / 1280.0);
            let b = rate + 64.0;
            let e2 = if rate < 10.0 { 2.0 * b } else { b };
            bins.add(BrightnessBins::bin(rate), e2, b);
            (error2, bound) = (error2 + e2, bound + b);
        }
        let [q1, q2, q3, q4] = bins.quartile_ratios();
        assert!(
            (q1 - 2.0).abs() < 1e-12 && [q2, q3, q4].iter().all(|q| (q - 1.0).abs() < 1e-12),
            "{q1} {q2} {q3} {q4}"
        );
        assert!(error2 / bound < 1.03, "pooled {}", error2 / bound);
        assert!(BrightnessBins::default().quartile_ratios().iter().all(|q| q.is_nan()), "no pixel: no ratio");
    }

    fn series_for(rates: &[f32], times: &[f64], sensor: &SensorModel, seed: u64) -> (Vec<Vec<u16>>, Vec<Vec<u16>>) {
        let zeros = vec![0.0f32; rates.len()];
        let lights =
            times.iter().enumerate().map(|(k, &t)| sensor.expose(rates, rates.len(), t, seed, k as u64)).collect();
        let darks = times
            .iter()
            .enumerate()
            .map(|(k, &t)| sensor.expose(&zeros, rates.len(), t, seed, 100 + k as u64))
            .collect();
        (lights, darks)
    }

    fn merge(rates: &[f32], times: &[f64], params: &MergeParams) -> Merged {
        let sensor = SensorModel::default();
        let (lights, darks) = series_for(rates, times, &sensor, 5);
        let exposures: Vec<Exposure> = times
            .iter()
            .zip(lights.iter().zip(&darks))
            .map(|(&t, (l, d))| Exposure { exposure_s: t, light: l, dark: Some(d) })
            .collect();
        let frames: Vec<(f64, &[u16])> = times.iter().zip(&darks).map(|(&t, d)| (t, d.as_slice())).collect();
        let fit = (params.dark == DarkModel::Fitted).then(|| FittedDark::fit(&frames, &sensor).unwrap());
        merge_series(&exposures, fit.as_ref(), &sensor, params, rates.len()).unwrap()
    }

    /// A dim pixel's noise is mostly read noise: subtracting one dark frame doubles it, the
    /// fitted dark level (5 frames here) adds about a fifth. Both report what they add.
    #[test]
    fn a_fitted_dark_keeps_dim_pixels_near_the_bound() {
        let sensor = SensorModel::default();
        let rate = 40.0f32;
        let rates = vec![rate; 20_000];
        let exposures: Vec<(f64, bool)> = SERIES.iter().map(|&t| (t, false)).collect();
        let bound = crlb(rate as f64, &exposures, &sensor);
        let ratio = |dark: DarkModel| {
            let merged = merge(&rates, &SERIES, &MergeParams { dark, ..Default::default() });
            let n = rates.len() as f64;
            let mse = merged.radiance.iter().map(|&r| (r as f64 - rate as f64).powi(2)).sum::<f64>() / n;
            let reported = merged.variance.iter().map(|&v| v as f64).sum::<f64>() / n;
            (mse / bound, reported / mse)
        };
        let (frame, frame_honesty) = ratio(DarkModel::Frame);
        let (fitted, fitted_honesty) = ratio(DarkModel::Fitted);
        assert!(frame > 1.7 && frame < 2.3, "one dark frame: {frame}× the bound");
        assert!(fitted < 1.3, "fitted dark: {fitted}× the bound");
        // Each pixel's bias error is its own (only the shared slope is common, and it is fitted to
        // all pixels), so the spread over pixels measures the variance the merge reports.
        for honesty in [frame_honesty, fitted_honesty] {
            assert!((honesty - 1.0).abs() < 0.1, "reported variance / measured: {honesty}");
        }
    }

    const SERIES: [f64; 5] = [0.001, 0.004, 0.016, 0.064, 0.256];

    #[test]
    fn noise_optimal_merge_reaches_the_cramer_rao_bound() {
        let sensor = SensorModel::default();
        let rate = 50_000.0f32;
        let rates = vec![rate; 20_000];
        let params = MergeParams { dark: DarkModel::Model, ..Default::default() };
        let merged = merge(&rates, &SERIES, &params);
        let n = rates.len() as f64;
        let mean = merged.radiance.iter().map(|&r| r as f64).sum::<f64>() / n;
        let mse = merged.radiance.iter().map(|&r| (r as f64 - rate as f64).powi(2)).sum::<f64>() / n;
        let exposures: Vec<(f64, bool)> =
            SERIES.iter().map(|&t| (t, sensor.mean_dn(rate as f64, t) >= sensor.saturation_dn(2.0))).collect();
        let bound = crlb(rate as f64, &exposures, &sensor);
        assert!((mean / rate as f64 - 1.0).abs() < 1e-3, "unbiased: {mean}");
        assert!((mse / bound - 1.0).abs() < 0.1, "variance {mse} vs bound {bound}");
        let reported = merged.variance.iter().map(|&v| v as f64).sum::<f64>() / n;
        assert!((reported / mse - 1.0).abs() < 0.1, "the reported variance is honest: {reported} vs {mse}");
        // Where the best sample lies above mid-range, the hat down-weights it; the optimum does not.
        let bright = vec![150_000.0f32; 20_000];
        let mse_of = |m: &Merged| m.radiance.iter().map(|&r| (r as f64 - 150_000.0).powi(2)).sum::<f64>() / n;
        let optimal = mse_of(&merge(&bright, &SERIES, &params));
        let hat = mse_of(&merge(
            &bright,
            &SERIES,
            &MergeParams { method: Method::Hat, dark: DarkModel::Model, ..Default::default() },
        ));
        assert!(hat > 1.2 * optimal, "the hat baseline is worse: {hat} vs {optimal}");
    }

    #[test]
    fn every_exposure_saturated_is_flagged_not_guessed() {
        let merged = merge(&vec![1e9f32; 64], &SERIES, &MergeParams::default());
        assert!(merged.valid.iter().all(|&v| v == 0));
        assert!(merged.variance.iter().all(|v| v.is_infinite()));
        assert!(merged.radiance.iter().all(|&r| r > 1e7), "the lower bound the shortest exposure allows");
    }

    #[test]
    fn every_exposure_dark_gives_an_unbiased_zero() {
        let merged = merge(&vec![0.0f32; 20_000], &SERIES, &MergeParams::default());
        assert!(merged.valid.iter().all(|&v| v == 1));
        let mean = merged.radiance.iter().map(|&r| r as f64).sum::<f64>() / 20_000.0;
        let sigma = (merged.variance.iter().map(|&v| v as f64).sum::<f64>() / 20_000.0).sqrt();
        assert!(mean.abs() < 4.0 * sigma / (20_000f64).sqrt(), "mean {mean}, σ {sigma}");
    }

    #[test]
    fn single_exposure_out_of_order_and_a_million_to_one_highlight() {
        let single = merge(&vec![2e5f32; 1000], &[0.05], &MergeParams { dark: DarkModel::Frame, ..Default::default() });
        let mean = single.radiance.iter().map(|&r| r as f64).sum::<f64>() / 1000.0;
        assert!((mean / 2e5 - 1.0).abs() < 0.01, "{mean}");
        let rates: Vec<f32> = (0..2000).map(|i| if i % 2 == 0 { 1e7 } else { 10.0 }).collect();
        let ladder = [0.001, 0.004, 0.016, 0.064, 0.256, 1.024, 4.096, 16.0];
        let mut shuffled = ladder;
        shuffled.reverse();
        let forward = merge(&rates, &ladder, &MergeParams::default());
        let backward = merge(&rates, &shuffled, &MergeParams::default());
        let mean = |m: &Merged, parity: usize| {
            m.radiance.iter().skip(parity).step_by(2).map(|&r| r as f64).sum::<f64>() / 1000.0
        };
        assert!((mean(&forward, 0) / 1e7 - 1.0).abs() < 0.01, "highlight {}", mean(&forward, 0));
        assert!((mean(&forward, 1) / 10.0 - 1.0).abs() < 0.1, "diffuse {}", mean(&forward, 1));
        assert!(forward.valid.iter().all(|&v| v == 1));
        // Order changes only the noise draws (frames are seeded by position), not the estimate's quality.
        assert!((mean(&backward, 0) / 1e7 - 1.0).abs() < 0.01);
    }

    #[test]
    fn a_missing_dark_frame_is_a_clear_error() {
        let sensor = SensorModel::default();
        let light = vec![300u16; 4];
        let exposures = [Exposure { exposure_s: 0.1, light: &light, dark: None }];
        let frame = MergeParams { dark: DarkModel::Frame, ..Default::default() };
        let error = merge_series(&exposures, None, &sensor, &frame, 4).unwrap_err().to_string();
        assert!(error.contains("no dark frame for exposure 0.1 s") && error.contains("dark = \"model\""), "{error}");
        let model = MergeParams { dark: DarkModel::Model, ..Default::default() };
        assert!(merge_series(&exposures, None, &sensor, &model, 4).is_ok());
        let error = merge_series(&exposures, None, &sensor, &MergeParams::default(), 4).unwrap_err().to_string();
        assert!(error.contains("without a fitted dark level"), "{error}");
    }
}
