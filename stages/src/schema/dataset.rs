//! The on-disk format of a recorded capture, written by every capture and read back by replay.
//! Documented for labs in README ("Recorded datasets"); this module is its reference.

use crate::acquisition::devices::{FrameKind, FrameRecord, Overheads};
use crate::acquisition::geometry::Setup;
use crate::acquisition::sensor::SensorModel;
use crate::acquisition::spectra::{self, Excitation};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Component, Path};

pub const FORMAT: &str = "bispectral-capture";
pub const VERSION: u32 = 1;
pub const MANIFEST: &str = "dataset.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Devices {
    pub camera: String,
    pub excitation: String,
    pub emission: String,
    pub turntable: String,
}

/// Spectral data of the setup, sampled on `grid_start_nm + k · grid_step_nm`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SpectralData {
    pub grid_start_nm: f64,
    pub grid_step_nm: f64,
    /// Relative spectral power of the lamp at the sample.
    pub lamp: Vec<f64>,
    /// Electrons per photon.
    pub camera_quantum_efficiency: Vec<f64>,
    pub filter_fwhm_nm: f64,
    /// Peak-relative leak into each neighbouring band.
    pub filter_crosstalk: f64,
    pub filter_peak_transmission: f64,
    pub leds_nm: Vec<f64>,
    /// Each tunable-filter setting's transmission as measured (a lab's spectrometer readings; on
    /// the same grid). When present, calibration uses these shapes instead of the datasheet's
    /// FWHM, crosstalk and peak, which stay recorded beside them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub filter_transmission: Option<FilterReadings>,
}

/// The tunable filters as a spectrometer read them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FilterReadings {
    /// The spectrometer's resolution (FWHM of its slit function, taken as Gaussian): calibration
    /// takes it out of every reading. 0 for readings already corrected.
    pub resolution_fwhm_nm: f64,
    pub filters: Vec<MeasuredFilter>,
}

/// Largest spectrometer resolution whose blur a first-order correction takes out of a 15 nm
/// passband (the correction's error grows as the fourth power of the ratio: 10⁻³ here).
pub const MAX_SPECTROMETER_FWHM_NM: f64 = 3.0;

/// One tunable-filter setting, named by its nominal centre, as a spectrometer saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeasuredFilter {
    pub centre_nm: f64,
    pub transmission: Vec<f64>,
}

impl SpectralData {
    pub fn of_virtual_rig() -> SpectralData {
        SpectralData {
            grid_start_nm: spectra::GRID_START,
            grid_step_nm: spectra::GRID_STEP,
            lamp: spectra::xenon_lamp().0,
            camera_quantum_efficiency: spectra::camera_quantum_efficiency().0,
            filter_fwhm_nm: spectra::FILTER_FWHM,
            filter_crosstalk: spectra::FILTER_CROSSTALK,
            filter_peak_transmission: 0.6,
            leds_nm: spectra::led_wavelengths(),
            filter_transmission: None,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Acquisition {
    pub hours: f64,
    pub exposure_hours: f64,
    pub overheads: Overheads,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameEntry {
    /// Path relative to the dataset directory: a 16-bit grayscale PNG of raw ADC values.
    pub file: String,
    #[serde(flatten)]
    pub record: FrameRecord,
}

/// Ground truth of a virtual capture: the noise-free signal rate of every pixel for every
/// (angle, excitation, emission) measured, as `truth/rates.npy` (float32, settings × H × W).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Truth {
    pub material: String,
    pub rates_file: String,
    pub settings: Vec<TruthSetting>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TruthSetting {
    pub angle_deg: f64,
    pub excitation: Excitation,
    pub emission_nm: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub devices: Devices,
    /// Geometry: see `geometry.rs` and README for the frame conventions.
    pub setup: Setup,
    pub sensor: SensorModel,
    pub spectra: SpectralData,
    pub acquisition: Acquisition,
    pub frames: Vec<FrameEntry>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<Truth>,
}

pub fn frame_file(index: usize) -> String {
    format!("frames/{index:06}.png")
}

/// A 16-bit grayscale PNG of raw values.
pub fn encode_frame(width: usize, height: usize, pixels: &[u16]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width as u32, height as u32);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Sixteen);
    encoder.set_compression(png::Compression::Fast);
    let mut writer = encoder.write_header().expect("PNG header into memory");
    let bytes: Vec<u8> = pixels.iter().flat_map(|v| v.to_be_bytes()).collect();
    writer.write_image_data(&bytes).expect("PNG data into memory");
    writer.finish().expect("PNG into memory");
    out
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("dataset {dataset}: {place}: {message}")]
pub struct DatasetError {
    pub dataset: String,
    /// `dataset.json`, or `frames[N] (FILE)`.
    pub place: String,
    pub message: String,
}

/// A dataset checked on disk. Its frames are read and decoded once to validate them and then
/// dropped: a replay reads each again when it is asked for (see [`LoadedDataset::frame`]), so
/// replaying a dataset larger than memory works.
pub struct LoadedDataset {
    pub manifest: Manifest,
    /// The file of every frame, in manifest order.
    pub frame_paths: Vec<std::path::PathBuf>,
    /// The truth rates file, when the manifest has one.
    pub truth_path: Option<std::path::PathBuf>,
}

impl LoadedDataset {
    /// Frame `n`'s pixels, read and decoded from its file.
    pub fn frame(&self, n: usize) -> Result<Vec<u16>, String> {
        let entry = &self.manifest.frames[n];
        let path = &self.frame_paths[n];
        let bytes = std::fs::read(path).map_err(|e| format!("{}: cannot read the frame: {e}", path.display()))?;
        let (width, height) = (self.manifest.setup.width, self.manifest.setup.height);
        decode_frame_file(&entry.file, &bytes, width, height, self.manifest.sensor.max_dn())
    }
}

fn error_in(dir: &Path) -> impl Fn(&str, String) -> DatasetError + '_ {
    move |place: &str, message: String| DatasetError {
        dataset: dir.display().to_string(),
        place: place.to_string(),
        message,
    }
}

/// Reads and checks `dataset.json`: its format, and that it names at least one frame.
fn read_manifest(dir: &Path) -> Result<Manifest, DatasetError> {
    let err = error_in(dir);
    let manifest_path = dir.join(MANIFEST);
    let text = std::fs::read_to_string(&manifest_path).map_err(|e| err(MANIFEST, format!("cannot read: {e}")))?;
    let manifest: Manifest = serde_json::from_str(&text)
        .map_err(|e| err(MANIFEST, format!("line {}, column {}: {e}", e.line(), e.column())))?;
    if manifest.format != FORMAT || manifest.version != VERSION {
        return Err(err(
            MANIFEST,
            format!(
                "format `{}` version {}; this tool reads `{FORMAT}` version {VERSION}",
                manifest.format, manifest.version
            ),
        ));
    }
    if manifest.frames.is_empty() {
        return Err(err(MANIFEST, "names no frames: a dataset needs its light and dark frames in `frames`".into()));
    }
    Ok(manifest)
}

/// The path of a file the manifest names, which must stay inside the dataset directory: no `..`,
/// no absolute path, and no symbolic link that leads out of it.
fn inside(dir: &Path, file: &str) -> Result<std::path::PathBuf, String> {
    check_relative(file)?;
    let path = dir.join(file);
    let real = std::fs::canonicalize(&path).map_err(|e| format!("cannot read {file}: {e}"))?;
    let root = std::fs::canonicalize(dir).map_err(|e| format!("cannot read the dataset directory: {e}"))?;
    if !real.starts_with(&root) {
        return Err(format!(
            "`{file}` is a link to {}, outside the dataset directory: copy the file into the dataset",
            real.display()
        ));
    }
    if !real.is_file() {
        return Err(format!("`{file}` is not a regular file"));
    }
    Ok(path)
}

/// Every file a replay of the dataset reads, checked (see `inside`): `dataset.json`, the frames
/// and the truth file. Their content is what a replay's key covers.
pub fn content_files(dir: &Path) -> Result<Vec<(String, std::path::PathBuf)>, DatasetError> {
    let err = error_in(dir);
    let manifest = read_manifest(dir)?;
    let mut files = vec![(MANIFEST.to_string(), dir.join(MANIFEST))];
    for (n, entry) in manifest.frames.iter().enumerate() {
        let path = inside(dir, &entry.file).map_err(|m| err(&format!("frames[{n}] ({})", entry.file), m))?;
        files.push((entry.file.clone(), path));
    }
    if let Some(truth) = &manifest.truth {
        let path = inside(dir, &truth.rates_file).map_err(|m| err("truth", m))?;
        files.push((truth.rates_file.clone(), path));
    }
    Ok(files)
}

/// Measured filter shapes, when recorded: one per setting, on the lamp's grid, finite, with
/// some transmission.
fn check_measured_filters(spectra: &SpectralData) -> Result<(), String> {
    let Some(readings) = &spectra.filter_transmission else { return Ok(()) };
    let fwhm = readings.resolution_fwhm_nm;
    if !(0.0..=MAX_SPECTROMETER_FWHM_NM).contains(&fwhm) {
        return Err(format!(
            "resolution_fwhm_nm {fwhm}: between 0 (readings already corrected) and {MAX_SPECTROMETER_FWHM_NM} nm, \
             where correcting a 15 nm passband for the slit is reliable; read the filters with a finer spectrometer"
        ));
    }
    let filters = &readings.filters;
    let mut seen = Vec::new();
    for (n, filter) in filters.iter().enumerate() {
        let name = format!("filters[{n}] (centre_nm {})", filter.centre_nm);
        if !filter.centre_nm.is_finite() || seen.contains(&filter.centre_nm.to_bits()) {
            return Err(format!("{name}: each filter setting is recorded once, under a finite centre"));
        }
        seen.push(filter.centre_nm.to_bits());
        if filter.transmission.len() != spectra.lamp.len() {
            return Err(format!(
                "{name}: {} transmission values, but the lamp has {} (one per grid step from grid_start_nm)",
                filter.transmission.len(),
                spectra.lamp.len()
            ));
        }
        if let Some(k) = filter.transmission.iter().position(|t| !t.is_finite()) {
            return Err(format!("{name}: transmission[{k}] is not a finite number"));
        }
        if filter.transmission.iter().all(|&t| t <= 0.0) {
            return Err(format!("{name}: no transmission anywhere: a reading of a closed filter?"));
        }
    }
    Ok(())
}

/// Reads and validates a dataset directory. Every problem names the file and entry.
pub fn load(dir: &Path) -> Result<LoadedDataset, DatasetError> {
    let err = error_in(dir);
    let manifest = read_manifest(dir)?;
    let (width, height) = (manifest.setup.width, manifest.setup.height);
    let mut frame_paths = Vec::with_capacity(manifest.frames.len());
    let mut seen: BTreeMap<String, usize> = BTreeMap::new();
    for (n, entry) in manifest.frames.iter().enumerate() {
        let place = format!("frames[{n}] ({})", entry.file);
        let path = inside(dir, &entry.file).map_err(|m| err(&place, m))?;
        let identity = series_identity(&entry.record);
        if let Some(first) = seen.insert(identity, n) {
            return Err(err(
                &place,
                format!("duplicates frames[{first}] (same kind, angle, wavelengths and exposure)"),
            ));
        }
        let bytes = std::fs::read(&path).map_err(|e| err(&place, format!("cannot read the frame: {e}")))?;
        decode_frame_file(&entry.file, &bytes, width, height, manifest.sensor.max_dn()).map_err(|m| err(&place, m))?;
        frame_paths.push(path);
    }
    check_dark_frames(&manifest).map_err(|(n, m)| err(&format!("frames[{n}] ({})", manifest.frames[n].file), m))?;
    check_measured_filters(&manifest.spectra)
        .map_err(|m| err(&format!("{MANIFEST}: spectra.filter_transmission"), m))?;
    let mut truth_path = None;
    if let Some(truth) = &manifest.truth {
        let path = inside(dir, &truth.rates_file).map_err(|m| err("truth", m))?;
        let bytes = std::fs::read(&path).map_err(|e| err(&truth.rates_file, format!("cannot read: {e}")))?;
        let array = stage_api::npy::decode::<f32>(&bytes).map_err(|e| err(&truth.rates_file, e.to_string()))?;
        if array.shape != [truth.settings.len(), height, width] {
            return Err(err(
                &truth.rates_file,
                format!("shape {:?}, expected [{}, {height}, {width}]", array.shape, truth.settings.len()),
            ));
        }
        if array.data.iter().any(|v| !v.is_finite()) {
            return Err(err(&truth.rates_file, "holds NaN or infinite values".into()));
        }
        truth_path = Some(path);
    }
    Ok(LoadedDataset { manifest, frame_paths, truth_path })
}

fn series_identity(r: &FrameRecord) -> String {
    format!("{:?}|{}|{:?}|{}|{}", r.kind, r.angle_deg, r.excitation, r.emission_nm, r.exposure_s)
}

/// Paths must stay inside the dataset directory.
fn check_relative(file: &str) -> Result<(), String> {
    let path = Path::new(file);
    if file.is_empty() || path.components().any(|c| !matches!(c, Component::Normal(_))) {
        return Err(format!("path `{file}` leaves the dataset directory: use a relative path without `..`"));
    }
    Ok(())
}

/// Every light exposure needs a dark frame of the same exposure: at its angle, or taken once for
/// the session.
fn check_dark_frames(manifest: &Manifest) -> Result<(), (usize, String)> {
    let dark_exposures: Vec<f64> =
        manifest.frames.iter().filter(|f| f.record.kind == FrameKind::Dark).map(|f| f.record.exposure_s).collect();
    for (n, f) in manifest.frames.iter().enumerate() {
        let r = &f.record;
        if r.kind == FrameKind::Light && !dark_exposures.contains(&r.exposure_s) {
            return Err((n, format!("no dark frame with exposure {} s (at angle {}° or for the session): add one (the light series needs it for dark subtraction)", r.exposure_s, r.angle_deg)));
        }
        if r.kind == FrameKind::Light && r.excitation.is_none() {
            return Err((n, "a light frame needs an `excitation`".into()));
        }
        if !(r.exposure_s.is_finite() && r.exposure_s > 0.0) {
            return Err((n, format!("exposure {} s is not a positive time", r.exposure_s)));
        }
        if !(r.metering_s.is_finite() && r.metering_s >= 0.0) {
            return Err((
                n,
                format!(
                    "metering {} s is not a time: write the seconds the test shots took, or leave it out",
                    r.metering_s
                ),
            ));
        }
    }
    Ok(())
}

/// Decodes a frame file of a dataset (16-bit PNG, or float EXR by its extension).
pub fn decode_frame_file(
    name: &str,
    bytes: &[u8],
    width: usize,
    height: usize,
    max_dn: u16,
) -> Result<Vec<u16>, String> {
    if name.to_ascii_lowercase().ends_with(".exr") {
        decode_exr_frame(bytes, width, height, max_dn)
    } else {
        let pixels = decode_frame(bytes, width, height)?;
        match pixels.iter().position(|&v| v > max_dn) {
            Some(i) => Err(format!(
                "pixel ({}, {}) is {}, above the ADC's largest value {max_dn} (2^bits − 1 for the sensor's `bits`): \
                 the frame does not come from this sensor, or `sensor.bits` is wrong",
                i % width,
                i / width,
                pixels[i]
            )),
            None => Ok(pixels),
        }
    }
}

fn decode_frame(bytes: &[u8], width: usize, height: usize) -> Result<Vec<u16>, String> {
    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut reader = decoder.read_info().map_err(|e| format!("not a readable PNG: {e}"))?;
    let info = reader.info();
    if info.color_type != png::ColorType::Grayscale || info.bit_depth != png::BitDepth::Sixteen {
        return Err(format!(
            "a {:?} {:?}-bit PNG; frames must be 16-bit grayscale",
            info.color_type, info.bit_depth as u8
        ));
    }
    if (info.width as usize, info.height as usize) != (width, height) {
        return Err(format!("{}×{} pixels; the setup says {width}×{height}", info.width, info.height));
    }
    let mut buffer = vec![0u8; reader.output_buffer_size().ok_or("PNG too large")?];
    reader.next_frame(&mut buffer).map_err(|e| format!("corrupt PNG data: {e}"))?;
    Ok(buffer.chunks_exact(2).take(width * height).map(|c| u16::from_be_bytes([c[0], c[1]])).collect())
}

/// A single-channel float EXR of raw values in DN (as some camera SDKs write them): every value
/// must be finite and within the ADC range; values are rounded to whole DN.
fn decode_exr_frame(bytes: &[u8], width: usize, height: usize, max_dn: u16) -> Result<Vec<u16>, String> {
    let image = crate::images::exr_file::decode(bytes)?;
    if (image.width, image.height) != (width, height) {
        return Err(format!("{}×{} pixels; the setup says {width}×{height}", image.width, image.height));
    }
    if image.channels.len() != 1 {
        return Err(format!("{} channels; a raw frame has one (e.g. `Y`)", image.channels.len()));
    }
    let mut pixels = Vec::with_capacity(width * height);
    for (i, &value) in image.channels[0].1.iter().enumerate() {
        if !value.is_finite() {
            return Err(format!("pixel ({}, {}) is {value}: frames must hold finite values", i % width, i / width));
        }
        if value < 0.0 || value > max_dn as f32 {
            return Err(format!("pixel ({}, {}) is {value}, outside the ADC range 0..={max_dn}", i % width, i / width));
        }
        pixels.push(value.round() as u16);
    }
    Ok(pixels)
}

/// Writes a single-channel (`Y`) float EXR frame, the float alternative to 16-bit PNG.
pub fn encode_exr_frame(width: usize, height: usize, values: &[f32]) -> Vec<u8> {
    crate::images::exr_file::encode(&crate::images::exr_file::image(
        width,
        height,
        vec![("Y".into(), values.to_vec())],
        &[],
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exr_frames_are_read_and_non_finite_values_named() {
        let values: Vec<f32> = (0..12).map(|i| i as f32 * 100.4).collect();
        let bytes = encode_exr_frame(4, 3, &values);
        let decoded = decode_exr_frame(&bytes, 4, 3, 16383).unwrap();
        assert_eq!(decoded[1], 100);
        assert_eq!(decoded[11], 1104);
        let mut bad = values.clone();
        bad[6] = f32::NAN;
        let message = decode_exr_frame(&encode_exr_frame(4, 3, &bad), 4, 3, 16383).unwrap_err();
        assert!(message.contains("pixel (2, 1) is NaN"), "{message}");
        bad[6] = f32::INFINITY;
        assert!(decode_exr_frame(&encode_exr_frame(4, 3, &bad), 4, 3, 16383).unwrap_err().contains("inf"));
    }

    #[test]
    fn frames_roundtrip_through_png() {
        let pixels: Vec<u16> = (0..12).map(|i| i * 1000 + 7).collect();
        let bytes = encode_frame(4, 3, &pixels);
        assert_eq!(decode_frame(&bytes, 4, 3).unwrap(), pixels);
        assert!(decode_frame(&bytes, 3, 4).unwrap_err().contains("4×3 pixels"));
        let eight_bit = crate::images::heatmap::encode_rgb_png(&[0; 12], 2, 2);
        assert!(decode_frame(&eight_bit, 2, 2).unwrap_err().contains("16-bit grayscale"));
    }

    #[test]
    fn paths_must_stay_inside() {
        assert!(check_relative("frames/1.png").is_ok());
        assert!(check_relative("../secret.png").is_err());
        assert!(check_relative("/etc/passwd").is_err());
        assert!(check_relative("frames/../../x.png").is_err());
    }
}
