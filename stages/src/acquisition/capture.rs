//! `capture`: the acquisition source stage. Drives the virtual gonioreflectometer (or replays a
//! recorded dataset) through the device traits, and outputs the raw frames with their metadata
//! as a dataset (see `dataset.rs`), plus, for the virtual device, the ground truth.

use crate::acquisition::characterization;
use crate::acquisition::devices::{
    self, Camera, DarkSchedule, EmissionFilter, ExcitationSource, ExposurePolicy, FrameKind, FrameRecord, Overheads,
    RawFrame, Rig, SessionPlan, Turntable,
};
use crate::acquisition::geometry::Setup;
use crate::acquisition::instrument::Instrument;
use crate::acquisition::material_spec;
use crate::acquisition::materials::{self, Material};
use crate::acquisition::metering::TestShotMeter;
use crate::acquisition::replay::ReplayRig;
use crate::acquisition::sensor::SensorModel;
use crate::acquisition::spectra::{self, Excitation, Pair};
use crate::acquisition::virtual_rig::{Faults, Simulator, VirtualRig};
use crate::schema::angles::{AnglePlan, AngleStep};
use crate::schema::dataset::{self, Acquisition, Devices, FrameEntry, Manifest, SpectralData, Truth, TruthSetting};
use serde::{Deserialize, Serialize};
use stage_api::{
    Artifact, ContentFile, Context, FileData, Inputs, JobResources, NpyWriter, Outputs, ParamError, Params, Port, Role,
    StageError, StageKind,
};
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Device {
    #[default]
    Virtual,
    Replay,
}

/// What the dataset's `spectra` block holds: the datasheets, or the rig's optics as they were
/// measured against calibrated references (`characterization.rs`): each filter setting's
/// transmission beside the datasheet's filter model, the lamp and the QE.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SpectraRecord {
    #[default]
    Datasheet,
    Measured,
}

/// `"all"` (the 170 pairs), or an explicit list of `[λ_i, λ_o]` in nm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum PairsParam {
    Named(String),
    List(Vec<[f64; 2]>),
}

/// `"auto"` (the camera's meter; the virtual one reads the noise-free scene at no time cost),
/// `"test_shot"` (timed, noisy test exposures, counted in the acquisition time), or an explicit
/// exposure series in seconds used for every pair.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ExposureParam {
    Named(String),
    Series(Vec<f64>),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CaptureParams {
    pub device: Device,
    /// A material of the library (`pipeline kinds capture` lists them); virtual device only.
    pub material: String,
    /// Turntable angles: the angle between light and camera, degrees. Unset: 20°, 75°, 130° for
    /// the virtual device, every recorded angle for a replay (which replays the subset given).
    pub angles_deg: Option<Vec<f64>>,
    /// `"all"`, or a list of [excitation_nm, emission_nm]; a replay plays the subset given.
    pub pairs: PairsParam,
    /// Near-UV LEDs (370–420 nm) to excite with, each measured at every emission band above it.
    pub leds_nm: Vec<f64>,
    pub exposure: ExposureParam,
    pub width: usize,
    pub height: usize,
    pub seed: u64,
    /// Replay: the dataset directory, relative to the pipeline file.
    pub dataset: String,
    pub sensor: SensorModel,
    pub overheads: Overheads,
    pub max_retries: u32,
    /// Dark frames `per_angle` (every distinct exposure time at each angle) or `per_session`
    /// (once, at the end).
    pub dark_frames: DarkSchedule,
    /// Virtual device fault injection: every n-th exposure times out once (0: never).
    pub fault_timeout_every: u64,
    /// Virtual device fault injection: the camera dies after n frames (0: never).
    pub fault_fail_after_frames: u64,
    /// Write the ground truth (virtual device): `truth/rates.npy`.
    pub truth: bool,
    /// The virtual rig's optics deviate from their datasheet as drawn from this seed (filter
    /// centres ±2 nm, widths ±5 %, lamp and QE shapes ±3 %; see `instrument.rs`); the dataset
    /// records the datasheet. Give the sample and the Spectralon capture the same seed: they are
    /// the same instrument. None: exactly the datasheet.
    pub instrument_seed: Option<u64>,
    /// `"measured"`: characterize the optics before the session (a spectrometer reads every
    /// filter setting and the lamp, an EMVA 1288 measurement gives the QE) and record the
    /// readings in the dataset's `spectra`, which calibration then uses instead of the
    /// datasheets. Give the sample and the Spectralon capture the same.
    pub spectra: SpectraRecord,
}

impl Default for CaptureParams {
    fn default() -> Self {
        CaptureParams {
            device: Device::Virtual,
            material: "fluorescent_yellow".into(),
            angles_deg: None,
            pairs: PairsParam::Named("all".into()),
            leds_nm: vec![],
            exposure: ExposureParam::Named("auto".into()),
            width: 128,
            height: 128,
            seed: 1,
            dataset: String::new(),
            sensor: SensorModel::default(),
            overheads: Overheads::default(),
            max_retries: 3,
            dark_frames: DarkSchedule::PerAngle,
            fault_timeout_every: 0,
            fault_fail_after_frames: 0,
            truth: true,
            instrument_seed: None,
            spectra: SpectraRecord::Datasheet,
        }
    }
}

impl CaptureParams {
    /// The angles asked for: the `angles` input's plan (e.g. from choose_angles), else
    /// `angles_deg`, else (None) the device's default. Both at once is an error. With them the
    /// plan's steps (none without a plan), which may name each angle's pairs.
    fn asked_angles(&self, inputs: &Inputs) -> Result<(Option<Vec<f64>>, Vec<AngleStep>), StageError> {
        let Some(artifact) = inputs.optional("angles") else { return Ok((self.angles_deg.clone(), vec![])) };
        if self.angles_deg.is_some() {
            return Err(StageError::Input {
                port: "angles".into(),
                message: "the angles come from this input and from `angles_deg`: remove one".into(),
            });
        }
        let plan: AnglePlan = artifact.json("angles.json")?;
        if let Some(twice) = first_repeat(&plan.angles_deg, f64::total_cmp) {
            return Err(StageError::Input {
                port: "angles".into(),
                message: format!("angles.json names {twice}° twice: each angle is measured once"),
            });
        }
        Ok((Some(plan.angles_deg), plan.steps))
    }

    /// The angles the virtual device measures, and the plan's steps.
    fn virtual_angles(&self, inputs: &Inputs) -> Result<(Vec<f64>, Vec<AngleStep>), StageError> {
        let (angles, steps) = self.asked_angles(inputs)?;
        Ok((angles.unwrap_or_else(|| vec![20.0, 75.0, 130.0]), steps))
    }

    /// The parameters of the virtual device that differ from their defaults: a replay cannot
    /// honour them, so naming one is an error rather than silently ignored. (A parameter written
    /// with its default value cannot be told apart from one left out.)
    fn virtual_only_settings(&self) -> Vec<&'static str> {
        let d = CaptureParams::default();
        let differs = [
            ("material", self.material != d.material),
            ("leds_nm", self.leds_nm != d.leds_nm),
            ("exposure", self.exposure != d.exposure),
            ("width", self.width != d.width),
            ("height", self.height != d.height),
            ("seed", self.seed != d.seed),
            ("sensor", self.sensor != d.sensor),
            ("overheads", self.overheads != d.overheads),
            ("max_retries", self.max_retries != d.max_retries),
            ("dark_frames", self.dark_frames != d.dark_frames),
            ("fault_timeout_every", self.fault_timeout_every != d.fault_timeout_every),
            ("fault_fail_after_frames", self.fault_fail_after_frames != d.fault_fail_after_frames),
            ("truth", self.truth != d.truth),
            ("instrument_seed", self.instrument_seed != d.instrument_seed),
            ("spectra", self.spectra != d.spectra),
        ];
        differs.into_iter().filter(|(_, differs)| *differs).map(|(name, _)| name).collect()
    }
}

impl Params for CaptureParams {
    fn validate(&self) -> Result<(), ParamError> {
        let from_file = self.material == material_spec::FROM_INPUT;
        if self.device == Device::Virtual && !from_file && materials::by_name(&self.material).is_none() {
            return Err(ParamError::new(
                "material",
                format!(
                    "unknown material; choose one of: {}, or \"input\" for a material file connected as \
                     `inputs = {{ material = \"<a file stage>\" }}`",
                    materials::LIBRARY.join(", ")
                ),
            ));
        }
        if self.device == Device::Replay && self.dataset.trim().is_empty() {
            return Err(ParamError::new("dataset", "replay needs `dataset = \"DIR\"`, a recorded dataset directory"));
        }
        if self.device == Device::Virtual && !self.dataset.is_empty() {
            return Err(ParamError::new(
                "dataset",
                "a dataset is replayed only with `device = \"replay\"`: set it, or remove `dataset`",
            ));
        }
        if self.device == Device::Replay {
            if let Some(name) = self.virtual_only_settings().into_iter().next() {
                return Err(ParamError::new(
                    name,
                    "applies to the virtual device only: a replayed dataset plays what was recorded \
                     (its material, exposures, frame size and sensor; `angles_deg` and `pairs` choose a \
                     subset of its angles and pairs); remove it",
                ));
            }
        }
        if self.angles_deg.as_ref().is_some_and(|a| a.is_empty() || a.iter().any(|a| !(0.0..=180.0).contains(a))) {
            return Err(ParamError::new("angles_deg", "give one or more turntable angles between 0 and 180 degrees"));
        }
        if let Some(twice) = self.angles_deg.as_deref().and_then(|a| first_repeat(a, f64::total_cmp)) {
            return Err(ParamError::new(
                "angles_deg",
                format!("names {twice}° twice: each angle is measured once; remove the repeat"),
            ));
        }
        if !(8..=4096).contains(&self.width) || !(8..=4096).contains(&self.height) {
            return Err(ParamError::new("width", "image width and height must be between 8 and 4096 pixels"));
        }
        match &self.pairs {
            PairsParam::Named(name) if name != "all" => {
                return Err(ParamError::new("pairs", "write \"all\" or a list of [excitation_nm, emission_nm]"))
            }
            PairsParam::List(list) => {
                for [excitation, emission] in list {
                    let valid = spectra::excitation_bands().contains(excitation)
                        && spectra::emission_bands().contains(emission);
                    if !valid || emission < excitation {
                        return Err(ParamError::new(
                            "pairs",
                            format!("[{excitation}, {emission}] is not a measurable pair: λ_i in 380..720, λ_o in 400..720 (20 nm steps), λ_o ≥ λ_i"),
                        ));
                    }
                }
                let lexical = |a: &[f64; 2], b: &[f64; 2]| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1]));
                if let Some([excitation, emission]) = first_repeat(list, lexical) {
                    return Err(ParamError::new(
                        "pairs",
                        format!(
                            "names [{excitation}, {emission}] twice: each pair is measured once; remove the repeat"
                        ),
                    ));
                }
            }
            _ => {}
        }
        if let Some(bad) = self.leds_nm.iter().find(|nm| !spectra::led_wavelengths().contains(nm)) {
            return Err(ParamError::new(
                "leds_nm",
                format!("no LED at {bad} nm; the wheel has 370, 380, 390, 400, 410, 420"),
            ));
        }
        match &self.exposure {
            ExposureParam::Named(name) if name != "auto" && name != "test_shot" => {
                return Err(ParamError::new("exposure", "write \"auto\", \"test_shot\" or a list of seconds"))
            }
            ExposureParam::Series(times)
                if times.is_empty() || times.iter().any(|t| !(t.is_finite() && (1e-4..=60.0).contains(t))) =>
            {
                return Err(ParamError::new("exposure", "exposure times must be between 0.0001 and 60 seconds"))
            }
            _ => {}
        }
        if !(1..=16).contains(&self.sensor.bits) || self.sensor.gain_e_per_dn <= 0.0 || self.sensor.full_well_e <= 0.0 {
            return Err(ParamError::new("sensor", "bits must be 1–16, gain and full well positive"));
        }
        Ok(())
    }
}

impl CaptureParams {
    fn plan_pairs(&self, inputs: &Inputs) -> Result<Vec<Pair>, StageError> {
        let mut pairs = match inputs.optional("pairs") {
            Some(artifact) => {
                let list: PairList = artifact.json("pairs.json")?;
                list.pairs
            }
            None => match &self.pairs {
                PairsParam::List(list) => {
                    list.iter().map(|&[e, o]| Pair { excitation: Excitation::Band(e), emission: o }).collect()
                }
                PairsParam::Named(_) => spectra::all_pairs(),
            },
        };
        for &led in &self.leds_nm {
            for emission in spectra::emission_bands().into_iter().filter(|&o| o >= led) {
                pairs.push(Pair { excitation: Excitation::Led(led), emission });
            }
        }
        if pairs.is_empty() {
            return Err(StageError::Input { port: "pairs".into(), message: "no wavelength pairs to measure".into() });
        }
        Ok(pairs)
    }
}

/// The artifact a selection stage hands to a sparse capture: `pairs.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairList {
    pub pairs: Vec<Pair>,
}

pub struct Capture;

impl StageKind for Capture {
    const KIND: &'static str = "capture";
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str =
        "Acquires raw HDR frame series of a sphere sample (virtual gonioreflectometer, or replay of a dataset).";
    type Params = CaptureParams;

    fn inputs() -> Vec<Port> {
        vec![
            Port::new("pairs", "pairs", "wavelength pairs to measure (e.g. from select_pairs); overrides `pairs`")
                .optional(),
            Port::new(
                "angles",
                "angles",
                "turntable angles to measure (e.g. from choose_angles), and the pairs at each where the plan names them; \
                 instead of `angles_deg`",
            )
            .optional(),
            Port::new(
                "material",
                "file",
                "a material file (TOML, README \"Materials from files\") for material = \"input\"",
            )
            .optional(),
        ]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(
            "capture",
            "capture",
            "a recorded dataset: dataset.json, frames/*.png (16-bit raw), truth/rates.npy, preview.png",
        )]
    }
    fn preview(params: &CaptureParams, inputs: &Inputs) -> Option<String> {
        let plan: AnglePlan = inputs.optional("angles")?.json("angles.json").ok()?;
        let pairs = params.plan_pairs(inputs).map(|p| p.len()).unwrap_or(0);
        let per_angle: Vec<usize> =
            plan.steps.iter().map(|s| if s.pairs.is_empty() { pairs } else { s.pairs.len() }).collect();
        let (fewest, most) = (per_angle.iter().min().copied(), per_angle.iter().max().copied());
        let pairs = match (fewest, most) {
            (Some(a), Some(b)) if a < b => format!("{a}–{b} pairs ({} in all)", per_angle.iter().sum::<usize>()),
            _ => format!("{pairs} pairs"),
        };
        Some(match plan.angles_deg.len() {
            0 => format!("captures {}", plan.summary()),
            n => format!("captures {pairs} at {n} angles: {}", plan.summary()),
        })
    }
    fn role(params: &CaptureParams) -> Role {
        // Both are code: the simulator's (and the replay's) fingerprint joins the device identity.
        match params.device {
            Device::Virtual => Role::Source { device: "virtual-gonioreflectometer".into(), simulated: true },
            Device::Replay => Role::Source { device: "replay".into(), simulated: true },
        }
    }
    fn exclusive_resources(params: &CaptureParams) -> Vec<String> {
        match params.device {
            Device::Virtual => vec!["turntable".into()],
            Device::Replay => vec![],
        }
    }
    fn content_files(params: &CaptureParams, pipeline_dir: &Path) -> Result<Option<Vec<ContentFile>>, ParamError> {
        match params.device {
            Device::Virtual => Ok(None),
            Device::Replay => dataset::content_files(&pipeline_dir.join(&params.dataset))
                .map(|files| {
                    Some(files.into_iter().map(|(name, path)| ContentFile { name, path, metadata: None }).collect())
                })
                .map_err(|e| ParamError::new("dataset", e.to_string())),
        }
    }
    fn job_resources(_: &CaptureParams) -> JobResources {
        JobResources { cpus: 2, memory_mb: 4096, memory_per_input_mb: 0.0, time_limit_minutes: 120 }
    }

    fn run(params: &CaptureParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        match params.device {
            Device::Virtual => capture_virtual(params, inputs, ctx),
            Device::Replay => {
                if inputs.optional("material").is_some() {
                    return Err(StageError::Input {
                        port: "material".into(),
                        message: "a replay plays a recorded sample; a material file means nothing to it: remove the \
                                  `material` input"
                            .into(),
                    });
                }
                replay(params, inputs, ctx)
            }
        }
    }
}

struct Thumbnail {
    series: String,
    angle_deg: f64,
    /// "450→520 nm" (excitation → emission).
    pair: String,
    signal: Vec<f32>,
}

/// Collects frames as the session delivers them.
struct Recorder {
    /// Frames as taken: each is written to the store as the encoder takes it (kept in memory only
    /// if that write fails, so that nothing measured is lost); filled in when the session ends.
    files: Vec<(String, FileData)>,
    entries: Vec<FrameEntry>,
    /// Per exposure series: (shortest exposure, saturated pixels in it, pixels).
    shortest: std::collections::BTreeMap<String, (f64, u64, u64)>,
    /// Per (angle, pair), in recorded order: the shortest exposure's signal in DN/s, box-averaged
    /// to at most `THUMBNAIL_SIDE` pixels a side, for the preview.
    thumbnails: Vec<Thumbnail>,
    /// The thumbnails' width (0 before the first light frame).
    width: usize,
    bias_dn: f64,
    saturation_dn: u16,
}

impl Recorder {
    fn new(sensor: &SensorModel) -> Recorder {
        Recorder {
            files: vec![],
            entries: vec![],
            shortest: Default::default(),
            thumbnails: vec![],
            width: 0,
            bias_dn: sensor.bias_dn,
            // Within two read-noise sigmas of the clip level counts as saturated.
            saturation_dn: sensor.saturation_dn(2.0).max(0.0) as u16,
        }
    }

    /// Pixels saturated even in the shortest exposure of their series: lost to HDR merging.
    fn saturated_fraction(&self) -> f64 {
        let (saturated, pixels) = self.shortest.values().fold((0, 0), |(s, p), e| (s + e.1, p + e.2));
        if pixels > 0 {
            saturated as f64 / pixels as f64
        } else {
            0.0
        }
    }

    /// A contact sheet: one row per angle, up to 12 pairs across, log-scaled signal (DN/s) of the
    /// shortest exposure of each series, labelled with its angle and pair. An angle that did not
    /// measure a pair shown (a plan's pairs per angle) leaves its panel empty.
    fn preview(&self) -> Option<Result<crate::images::figure::Drawn, String>> {
        use crate::images::figure::{self, Grid, Row};
        let mut angles: Vec<f64> = vec![];
        let mut pairs: Vec<&str> = vec![];
        for t in &self.thumbnails {
            if !angles.contains(&t.angle_deg) {
                angles.push(t.angle_deg);
            }
            if !pairs.contains(&t.pair.as_str()) {
                pairs.push(&t.pair);
            }
        }
        if pairs.is_empty() || self.width == 0 {
            return None;
        }
        let columns: Vec<&str> = {
            let shown = pairs.len().min(12);
            (0..shown).map(|c| pairs[c * pairs.len() / shown]).collect()
        };
        let at = |angle: f64, pair: &str| self.thumbnails.iter().find(|t| t.angle_deg == angle && t.pair == pair);
        let chosen: Vec<&Thumbnail> =
            angles.iter().flat_map(|&a| columns.iter().filter_map(move |&p| at(a, p))).collect();
        let height = chosen[0].signal.len() / self.width;
        let images: Vec<&[f32]> = chosen.iter().map(|t| t.signal.as_slice()).collect();
        let quantity = "signal of the shortest exposure (DN/s above bias), log scale";
        let (tiles, bar) = figure::log_tiles(&images, self.width, height, 5.0, quantity);
        let mut tiles = tiles.into_iter();
        let rows = angles
            .iter()
            .map(|&a| Row {
                label: vec![format!("θ = {a}°")],
                panels: columns.iter().map(|&p| at(a, p).and_then(|_| tiles.next())).collect(),
            })
            .collect();
        let shown = if columns.len() < pairs.len() {
            format!("{} of {} pairs shown", columns.len(), pairs.len())
        } else {
            format!("{} pairs", pairs.len())
        };
        let uneven = angles.iter().any(|&a| pairs.iter().any(|p| at(a, p).is_none()));
        let shown =
            if uneven { format!("{shown}; an empty panel: that angle did not measure that pair") } else { shown };
        let angles = angles.len();
        Some(figure::grid(&Grid {
            title: "Capture: one frame per exposure series".into(),
            notes: vec![format!("{angles} turntable angles (rows) × {shown} (columns: excitation → emission)")],
            columns: columns.iter().map(|p| p.to_string()).collect(),
            rows,
            cell: (self.width, height),
            zoom: (96.0 / self.width as f64).ceil().max(1.0),
            colour_bars: vec![bar],
        }))
    }

    /// Notes a frame as taken and returns the file it is stored as (the encoder stores it).
    fn record(&mut self, record: FrameRecord, frame: &RawFrame) -> String {
        if let (FrameKind::Light, Some(excitation)) = (record.kind, record.excitation) {
            let series = devices::series_key(record.angle_deg, &Pair { excitation, emission: record.emission_nm });
            let entry = self.shortest.entry(series).or_insert((f64::INFINITY, 0, 0));
            if record.exposure_s < entry.0 {
                let saturated = frame.pixels.iter().filter(|&&v| v >= self.saturation_dn).count() as u64;
                *entry = (record.exposure_s, saturated, frame.pixels.len() as u64);
                let (signal, width) = thumbnail(frame, self.bias_dn, record.exposure_s);
                let key = devices::series_key(record.angle_deg, &Pair { excitation, emission: record.emission_nm });
                self.width = width;
                let pair = Pair { excitation, emission: record.emission_nm }.label();
                let thumbnail = Thumbnail { series: key, angle_deg: record.angle_deg, pair, signal };
                match self.thumbnails.iter_mut().find(|t| t.series == thumbnail.series) {
                    Some(t) => *t = thumbnail,
                    None => self.thumbnails.push(thumbnail),
                }
            }
        }
        let file = dataset::frame_file(record.index);
        self.entries.push(FrameEntry { file: file.clone(), record });
        file
    }
}

/// The preview's tiles are at most this many pixels a side: a contact sheet of a 4096² camera
/// at full resolution would be gigabytes, and would hold every series' image until the end.
const THUMBNAIL_SIDE: usize = 128;

/// A frame's signal in DN/s (bias removed, clipped at zero), box-averaged by the smallest
/// integer factor that brings both sides to at most `THUMBNAIL_SIDE` (1 for the main job's
/// 128² frames: no averaging). Returns the pixels and the thumbnail's width.
fn thumbnail(frame: &RawFrame, bias_dn: f64, exposure_s: f64) -> (Vec<f32>, usize) {
    let factor = frame.width.max(frame.height).div_ceil(THUMBNAIL_SIDE).max(1);
    let (width, height) = (frame.width.div_ceil(factor), frame.height.div_ceil(factor));
    let mut sums = vec![0.0f64; width * height];
    let mut counts = vec![0u32; width * height];
    for y in 0..frame.height {
        for x in 0..frame.width {
            let signal = (frame.pixels[y * frame.width + x] as f64 - bias_dn).max(0.0) / exposure_s;
            let tile = (y / factor) * width + x / factor;
            sums[tile] += signal;
            counts[tile] += 1;
        }
    }
    let pixels = sums.iter().zip(&counts).map(|(s, &n)| (s / n.max(1) as f64) as f32).collect();
    (pixels, width)
}

/// Frames taken but not yet encoded, at most (each is one frame's pixels).
const FRAMES_IN_FLIGHT: usize = 2;

struct SessionResult {
    recorder: Recorder,
    clock: devices::Clock,
}

fn run_rig(
    rig: &mut Rig,
    plan: &SessionPlan,
    params_overheads: &Overheads,
    sensor: &SensorModel,
    ctx: &dyn Context,
    on_failure: &dyn Fn(&Recorder) -> String,
) -> Result<SessionResult, StageError> {
    let mut recorder = Recorder::new(sensor);
    // Frames are encoded (PNG) and stored on a thread of their own, in the order taken, while the
    // session takes the next exposure: in line, encoding was a tenth of a capture's CPU and ran
    // with the other core idle. A bounded channel keeps at most FRAMES_IN_FLIGHT frames waiting.
    let outcome = std::thread::scope(|scope| {
        let (frames, taken) = std::sync::mpsc::sync_channel::<(String, RawFrame)>(FRAMES_IN_FLIGHT);
        let encoder = scope.spawn(move || {
            let store = |(file, frame): (String, RawFrame)| {
                let encoded = dataset::encode_frame(frame.width, frame.height, &frame.pixels);
                (file, write_out(ctx, encoded))
            };
            taken.into_iter().map(store).collect::<Vec<_>>()
        });
        let outcome = devices::run_session(
            rig,
            plan,
            params_overheads,
            sensor.usable_dn(),
            &mut |record, frame| {
                let file = recorder.record(record, &frame);
                // The encoder takes frames until this sender is dropped; only its panic closes
                // the channel early, and the join below passes that panic on.
                let _ = frames.send((file, frame));
            },
            &mut |done, total| {
                ctx.progress(done, total);
                !ctx.cancelled()
            },
        );
        drop(frames);
        recorder.files = encoder.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic));
        outcome
    });
    match outcome {
        Ok(clock) => Ok(SessionResult { recorder, clock }),
        Err(_) if ctx.cancelled() => Err(StageError::Cancelled),
        Err(failure) => {
            let kept = on_failure(&recorder);
            Err(StageError::Device {
                device: failure.error.to_string(),
                message: format!("{} frames were taken before the failure; {kept}", failure.frames_kept),
            })
        }
    }
}

fn capture_virtual(params: &CaptureParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
    let (material, identity) = sample_material(params, inputs)?;
    let setup = Setup::new(params.width, params.height);
    let faults =
        Faults { timeout_every: params.fault_timeout_every, fail_after_frames: params.fault_fail_after_frames };
    let instrument = params.instrument_seed.map_or_else(Instrument::nominal, Instrument::deviating);
    // The instrument's own characterization session: the same readings for every capture with it.
    let spectral_data = match params.spectra {
        SpectraRecord::Datasheet => SpectralData::of_virtual_rig(),
        SpectraRecord::Measured => characterization::measured_spectra(&instrument, params.instrument_seed.unwrap_or(0)),
    };
    let rig =
        VirtualRig::new(Simulator::with_instrument(material, setup, params.sensor, params.seed, instrument), faults);
    let (mut camera, mut excitation, mut emission, mut turntable) = rig.devices();
    let devices = Devices {
        camera: camera.id(),
        excitation: excitation.id(),
        emission: emission.id(),
        turntable: turntable.id(),
    };
    let pairs = params.plan_pairs(inputs)?;
    let (angles, steps) = params.virtual_angles(inputs)?;
    let exposure = match &params.exposure {
        ExposureParam::Series(times) => ExposurePolicy::Explicit(times.clone()),
        ExposureParam::Named(name) if name == "test_shot" => ExposurePolicy::TestShot(TestShotMeter {
            setup,
            bias_dn: params.sensor.bias_dn,
            clip_dn: params.sensor.saturation_dn(2.0),
        }),
        ExposureParam::Named(_) => ExposurePolicy::Auto,
    };
    let pairs_at = pairs_at(&steps, &angles, &pairs)?;
    let plan = SessionPlan {
        angles_deg: angles.clone(),
        pairs_at: pairs_at.clone(),
        exposure,
        max_retries: params.max_retries,
        darks: params.dark_frames,
    };
    let mut rig_handles =
        Rig { camera: &mut camera, excitation: &mut excitation, emission: &mut emission, turntable: &mut turntable };
    let base_manifest = |recorder: &Recorder, clock: devices::Clock| Manifest {
        format: dataset::FORMAT.into(),
        version: dataset::VERSION,
        devices: devices.clone(),
        setup,
        sensor: params.sensor,
        spectra: spectral_data.clone(),
        acquisition: Acquisition {
            hours: clock.seconds / 3600.0,
            exposure_hours: clock.exposure_seconds / 3600.0,
            overheads: params.overheads,
        },
        frames: recorder.entries.clone(),
        truth: None,
    };
    let rescue = |recorder: &Recorder| {
        rescue_partial(ctx, &identity, base_manifest(recorder, devices::Clock::default()), &recorder.files)
    };
    let mut session = run_rig(&mut rig_handles, &plan, &params.overheads, &params.sensor, ctx, &rescue)?;
    let mut manifest = base_manifest(&session.recorder, session.clock);
    // The encoded frames move into the output; they are not copied.
    let mut files = std::mem::take(&mut session.recorder.files);
    if params.truth {
        let (truth, rates) = truth_rates(&rig.simulator, &angles, &pairs_at, &identity, ctx);
        files.push((truth.rates_file.clone(), rates));
        manifest.truth = Some(truth);
    }
    Ok(finish(manifest, files, &session.recorder, &pairs_at))
}

/// The sample's material and how records name it (see `material_spec::identity`): a library
/// material, or the file of the `material` input when `material = "input"`.
fn sample_material(params: &CaptureParams, inputs: &Inputs) -> Result<(Material, String), StageError> {
    let port = |message: String| StageError::Input { port: "material".into(), message };
    match (params.material == material_spec::FROM_INPUT, inputs.optional("material")) {
        (true, Some(artifact)) => {
            let (spec, material) = material_spec::from_input(artifact).map_err(port)?;
            Ok((material, material_spec::identity(&spec)))
        }
        (true, None) => Err(port(
            "material = \"input\" needs a material file: add `inputs = { material = \"<a file stage>\" }`".into(),
        )),
        (false, Some(_)) => Err(port(format!(
            "a material file is connected, but material = \"{}\": set material = \"input\" to measure the file's \
             material, or remove the input",
            params.material
        ))),
        (false, None) => Ok((materials::by_name(&params.material).expect("validated"), params.material.clone())),
    }
}

/// The true rates of every (angle, pair), streamed to the output setting by setting; kept in
/// memory instead when the output cannot be written (a full disk must not lose the capture:
/// the executor keeps what the store cannot take).
fn truth_rates(
    simulator: &Simulator,
    angles: &[f64],
    pairs_at: &[Vec<Pair>],
    material: &str,
    ctx: &dyn Context,
) -> (Truth, FileData) {
    let measured = pairs_at.iter().map(Vec::len).sum::<usize>();
    let shape = [measured, simulator.setup.height, simulator.setup.width];
    let mut settings = vec![];
    for (&angle, pairs) in angles.iter().zip(pairs_at) {
        for pair in pairs {
            settings.push(TruthSetting { angle_deg: angle, excitation: pair.excitation, emission_nm: pair.emission });
        }
    }
    let rates = |s: &TruthSetting| simulator.rates(s.angle_deg, Some(s.excitation), s.emission_nm);
    let streamed = NpyWriter::<f32>::create(ctx, &shape).and_then(|mut writer| {
        for setting in &settings {
            writer.write(&rates(setting))?;
        }
        writer.finish()
    });
    let data = streamed.unwrap_or_else(|_| {
        let mut bytes = stage_api::npy::header_bytes::<f32>(&shape);
        for setting in &settings {
            stage_api::npy::extend_le(&mut bytes, &rates(setting));
        }
        FileData::Bytes(bytes)
    });
    (Truth { material: material.into(), rates_file: "truth/rates.npy".into(), settings }, data)
}

fn finish(
    manifest: Manifest,
    mut files: Vec<(String, FileData)>,
    recorder: &Recorder,
    pairs_at: &[Vec<Pair>],
) -> Outputs {
    let angles = pairs_at.len();
    let mut distinct: Vec<Pair> = vec![];
    for pair in pairs_at.iter().flatten() {
        if !distinct.contains(pair) {
            distinct.push(*pair);
        }
    }
    let pair_angles = pairs_at.iter().map(Vec::len).sum::<usize>();
    let frames = manifest.frames.len();
    let dark = manifest.frames.iter().filter(|f| f.record.kind == FrameKind::Dark).count();
    let hours = manifest.acquisition.hours;
    let exposure_hours = manifest.acquisition.exposure_hours;
    let manifest_metering_s: f64 = manifest.frames.iter().map(|f| f.record.metering_s).sum();
    let manifest_bytes = serde_json::to_vec_pretty(&manifest).expect("manifest serializes");
    files.push((dataset::MANIFEST.into(), manifest_bytes.into()));
    match recorder.preview() {
        Some(Ok(preview)) => {
            files.push(("preview.png".into(), preview.png.into()));
            files.push(("preview.svg".into(), preview.svg.into_bytes().into()));
        }
        // A figure that cannot be drawn must not lose the capture: keep the frames, say why.
        Some(Err(e)) => files.push(("preview-error.txt".into(), e.into_bytes().into())),
        None => {}
    }
    let mut artifact = Artifact::new("capture");
    for (name, data) in files {
        artifact = artifact.with_data(&name, data);
    }
    let saturated_fraction = recorder.saturated_fraction();
    let metering_hours = manifest_metering_s / 3600.0;
    let outputs = Outputs::default()
        .with("capture", artifact)
        .metric("frames", frames as f64)
        .metric("dark_frames", dark as f64)
        .metric("acquisition_hours", hours)
        .metric("exposure_hours", exposure_hours)
        .metric("saturated_fraction", saturated_fraction)
        .metric("pairs", distinct.len() as f64)
        .metric("angles", angles as f64)
        .metric("pair_angles", pair_angles as f64)
        .metric("exposures_per_pair", (frames - dark) as f64 / pair_angles.max(1) as f64);
    // Only a capture metered by test shots spent time metering.
    if metering_hours > 0.0 {
        outputs.metric("metering_hours", metering_hours)
    } else {
        outputs
    }
}

/// The pairs measured at each of `angles`: those the plan's step for that angle names (a part
/// of `pairs`, kept in `pairs`' order), else every one of `pairs`. A step naming a pair `pairs`
/// does not hold is an error naming it.
fn pairs_at(steps: &[AngleStep], angles: &[f64], pairs: &[Pair]) -> Result<Vec<Vec<Pair>>, StageError> {
    angles
        .iter()
        .map(|&angle| {
            let Some(step) = steps.iter().find(|s| s.angle_deg == angle && !s.pairs.is_empty()) else {
                return Ok(pairs.to_vec());
            };
            if let Some(missing) = step.pairs.iter().find(|p| !pairs.contains(p)) {
                return Err(StageError::Input {
                    port: "angles".into(),
                    message: format!(
                        "angles.json asks for pair {} at {angle}°, which is not among the {} pairs this capture \
                         measures: connect the `pairs` the plan was made with",
                        missing.label(),
                        pairs.len()
                    ),
                });
            }
            Ok(pairs.iter().filter(|p| step.pairs.contains(p)).copied().collect())
        })
        .collect()
}

/// The smallest value `values` holds more than once (in `order`), if any.
fn first_repeat<T: Copy + PartialEq>(values: &[T], order: impl Fn(&T, &T) -> std::cmp::Ordering) -> Option<T> {
    let mut sorted = values.to_vec();
    sorted.sort_by(&order);
    sorted.windows(2).find(|w| w[0] == w[1]).map(|w| w[0])
}

/// Writes the frames of a failed session as a dataset beside the pipeline, so nothing measured
/// is lost, and says where.
fn rescue_partial(ctx: &dyn Context, label: &str, manifest: Manifest, files: &[(String, FileData)]) -> String {
    let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let dir = ctx.pipeline_dir().join("partial-captures").join(format!("{label}-{stamp}"));
    let write = || -> std::io::Result<()> {
        std::fs::create_dir_all(dir.join("frames"))?;
        for (name, data) in files {
            std::fs::write(dir.join(name), data.as_bytes())?;
        }
        std::fs::write(dir.join(dataset::MANIFEST), serde_json::to_vec_pretty(&manifest).expect("manifest serializes"))
    };
    match write() {
        Ok(()) => format!("they are kept as a dataset in {} (replay it with device = \"replay\")", dir.display()),
        Err(e) => format!("saving them to {} failed too: {e}", dir.display()),
    }
}

fn replay(params: &CaptureParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
    let dir = ctx.pipeline_dir().join(&params.dataset);
    let loaded =
        dataset::load(&dir).map_err(|e| StageError::Input { port: "dataset".into(), message: e.to_string() })?;
    let loaded = std::sync::Arc::new(loaded);
    let rig = ReplayRig::new(loaded.clone());
    let (recorded_angles, recorded_pairs, mut series, darks) = ReplayRig::plan(&loaded);
    let (asked_angles, steps) = params.asked_angles(inputs)?;
    let angles = match asked_angles {
        None => recorded_angles,
        Some(wanted) => subset(&wanted, &recorded_angles, |a| format!("{a}°"))
            .map_err(|message| StageError::Failed(format!("angles_deg: {message}")))?,
    };
    let asked = replay_pairs(params, inputs)?;
    let pairs = match &asked {
        None => recorded_pairs,
        Some((wanted, port)) => subset(wanted, &recorded_pairs, Pair::label)
            .map_err(|message| StageError::Input { port: (*port).into(), message })?,
    };
    let mut pairs_at = pairs_at(&steps, &angles, &pairs)?;
    if asked.is_none() {
        // Nothing asked for: each angle plays the pairs recorded there (a dataset whose angles
        // measured different pairs, as a plan's pairs per angle capture them, replays whole).
        for (&angle, pairs) in angles.iter().zip(&mut pairs_at) {
            pairs.retain(|p| series.contains_key(&devices::series_key(angle, p)));
        }
    }
    series.retain(|key, _| {
        angles.iter().zip(&pairs_at).any(|(&a, pairs)| pairs.iter().any(|p| devices::series_key(a, p) == *key))
    });
    let (mut camera, mut excitation, mut emission, mut turntable) = rig.devices();
    let mut handles =
        Rig { camera: &mut camera, excitation: &mut excitation, emission: &mut emission, turntable: &mut turntable };
    let plan = SessionPlan {
        angles_deg: angles.clone(),
        pairs_at: pairs_at.clone(),
        exposure: ExposurePolicy::Recorded(series),
        max_retries: 0,
        darks,
    };
    let recorded = &loaded.manifest;
    let mut session = run_rig(&mut handles, &plan, &recorded.acquisition.overheads, &recorded.sensor, ctx, &|_| {
        "the dataset on disk is unchanged".into()
    })?;
    let manifest = Manifest {
        acquisition: Acquisition {
            hours: session.clock.seconds / 3600.0,
            exposure_hours: session.clock.exposure_seconds / 3600.0,
            overheads: recorded.acquisition.overheads,
        },
        frames: session.recorder.entries.clone(),
        ..recorded.clone()
    };
    let mut files = std::mem::take(&mut session.recorder.files);
    if let (Some(truth), Some(path)) = (&recorded.truth, &loaded.truth_path) {
        files.push((truth.rates_file.clone(), copy_out(ctx, path)?));
    }
    let outputs = finish(manifest, files, &session.recorder, &pairs_at);
    Ok(match crate::accuracy::truth_material(recorded.truth.as_ref().map(|t| t.material.as_str())) {
        Err(warning) => outputs.warning(warning),
        Ok(_) => outputs,
    })
}

/// Copies a file of the dataset to the output as a stream (read whole only where no output
/// file can be made).
fn copy_out(ctx: &dyn Context, path: &Path) -> Result<FileData, StageError> {
    let unreadable = |e: std::io::Error| StageError::Input {
        port: "dataset".into(),
        message: format!("{}: cannot read: {e}", path.display()),
    };
    let streamed = ctx.create_output().and_then(|mut sink| {
        std::io::copy(&mut std::fs::File::open(path)?, &mut sink)?;
        sink.finish()
    });
    match streamed {
        Ok(data) => Ok(data),
        Err(_) => Ok(FileData::Bytes(std::fs::read(path).map_err(unreadable)?)),
    }
}

/// Writes a finished file to the output (the store's, for the engine); if that fails, the
/// bytes are kept in memory instead: a frame is never dropped for a write error here (the store
/// reports it when the capture is stored, and the executor keeps the capture elsewhere).
/// The pairs a replay is asked for — the `pairs` input, or a `pairs` list — and where they came
/// from; `None` for all it recorded.
fn replay_pairs(params: &CaptureParams, inputs: &Inputs) -> Result<Option<(Vec<Pair>, &'static str)>, StageError> {
    if let Some(artifact) = inputs.optional("pairs") {
        let list: PairList = artifact.json("pairs.json")?;
        return Ok(Some((list.pairs, "pairs")));
    }
    Ok(match &params.pairs {
        PairsParam::List(list) => Some((
            list.iter().map(|&[e, o]| Pair { excitation: Excitation::Band(e), emission: o }).collect(),
            "pairs (parameter)",
        )),
        PairsParam::Named(_) => None,
    })
}

/// `wanted` in the dataset's recorded order, or an error naming what the dataset lacks.
fn subset<T: PartialEq + Clone>(wanted: &[T], recorded: &[T], label: impl Fn(&T) -> String) -> Result<Vec<T>, String> {
    let missing: Vec<String> = wanted.iter().filter(|w| !recorded.contains(w)).map(&label).collect();
    if !missing.is_empty() {
        let had: Vec<String> = recorded.iter().map(&label).collect();
        return Err(format!(
            "the dataset did not record {}; it has {}",
            missing.join(", "),
            if had.len() > 12 {
                format!("{} of them ({} …)", had.len(), had[..12].join(", "))
            } else {
                had.join(", ")
            }
        ));
    }
    Ok(recorded.iter().filter(|r| wanted.contains(r)).cloned().collect())
}

fn write_out(ctx: &dyn Context, bytes: Vec<u8>) -> FileData {
    let written = ctx.create_output().and_then(|mut sink| {
        use std::io::Write;
        sink.write_all(&bytes)?;
        sink.finish()
    });
    written.unwrap_or(FileData::Bytes(bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_subset_keeps_the_recorded_order_and_names_what_is_missing() {
        let label = |a: &f64| format!("{a}°");
        assert_eq!(subset(&[130.0, 20.0], &[20.0, 75.0, 130.0], label).unwrap(), [20.0, 130.0]);
        let message = subset(&[20.0, 45.0], &[20.0, 75.0], label).unwrap_err();
        assert_eq!(message, "the dataset did not record 45°; it has 20°, 75°");
        let many: Vec<f64> = (0..20).map(f64::from).collect();
        assert!(subset(&[99.0], &many, label).unwrap_err().contains("20 of them (0°, 1°"));
    }

    #[test]
    fn thumbnails_box_average_large_frames_and_keep_small_ones_exact() {
        // 300 × 260 → factor 3 → 100 × 87 tiles, the last row of tiles two pixels high.
        let (width, height) = (300, 260);
        let pixels: Vec<u16> = (0..width * height).map(|i| (100 + (i % width) + 2 * (i / width)) as u16).collect();
        let frame = RawFrame { width, height, pixels, timestamp_s: None };
        let (tiles, tile_width) = thumbnail(&frame, 100.0, 0.5);
        assert_eq!((tile_width, tiles.len()), (100, 100 * 87));
        // Tile (x 1, y 0): x 3..6, y 0..3 → mean of x + 2y = 4 + 2 = 6 DN, over 0.5 s.
        assert_eq!(tiles[1], 12.0);
        // Last tile row: y 258, 259 → mean 2·258.5 = 517, plus x mean 298 for the last column.
        assert_eq!(tiles[86 * 100 + 99], ((298.0 + 517.0) / 0.5) as f32);
        let small = RawFrame { width: 8, height: 8, pixels: vec![90; 64], timestamp_s: None };
        assert_eq!(thumbnail(&small, 100.0, 1.0), (vec![0.0; 64], 8));
    }

    #[test]
    fn pairs_from_an_input_override_the_parameter() {
        let params = CaptureParams { width: 16, height: 16, angles_deg: Some(vec![45.0]), ..Default::default() };
        let chosen = PairList { pairs: vec![Pair { excitation: Excitation::Band(440.0), emission: 540.0 }] };
        let mut inputs = Inputs::default();
        inputs.artifacts.insert("pairs".into(), Artifact::new("pairs").with_json("pairs.json", &chosen));
        let outputs = Capture::run(&params, &inputs, &stage_api::TestContext).unwrap();
        assert_eq!(outputs.metrics["pairs"], 1.0);
        let manifest: Manifest = outputs.artifacts["capture"].json(dataset::MANIFEST).unwrap();
        assert!(manifest
            .frames
            .iter()
            .filter(|f| f.record.kind == FrameKind::Light)
            .all(|f| f.record.emission_nm == 540.0));
        assert_eq!(manifest.truth.unwrap().settings.len(), 1);
    }

    #[test]
    fn angles_come_from_the_plan_once_each_and_never_beside_angles_deg() {
        let plan = |angles: Vec<f64>| {
            let plan = AnglePlan {
                angles_deg: angles,
                measured_deg: vec![],
                range_deg: [0.0, 150.0],
                predicted_rel_rmse_before: None,
                target_rel_rmse: 0.01,
                predicted_rel_rmse_with_pairs: None,
                steps: vec![],
                stopped: false,
                why: String::new(),
            };
            let mut inputs = Inputs::default();
            inputs.artifacts.insert("angles".into(), Artifact::new("angles").with_json("angles.json", &plan));
            inputs
        };
        let params = CaptureParams::default();
        assert_eq!(params.virtual_angles(&plan(vec![95.0, 20.0])).unwrap().0, vec![95.0, 20.0]);
        let twice = params.virtual_angles(&plan(vec![20.0, 95.0, 20.0])).unwrap_err().to_string();
        assert!(twice.contains("input `angles`") && twice.contains("20° twice"), "{twice}");
        let both = CaptureParams { angles_deg: Some(vec![45.0]), ..Default::default() };
        let message = both.virtual_angles(&plan(vec![95.0])).unwrap_err().to_string();
        assert!(message.contains("`angles_deg`") && message.contains("remove one"), "{message}");
        assert_eq!(params.virtual_angles(&Inputs::default()).unwrap().0, vec![20.0, 75.0, 130.0]);
    }

    #[test]
    fn each_angle_measures_the_pairs_its_plan_step_names() {
        let pair = |e: f64, o: f64| Pair { excitation: Excitation::Band(e), emission: o };
        let selected = vec![pair(440.0, 540.0), pair(480.0, 480.0), pair(600.0, 600.0)];
        let step = |angle_deg: f64, pairs: Vec<Pair>| AngleStep {
            angle_deg,
            gap_deg: [0.0, 150.0],
            reason: "largest_predicted_error".into(),
            predicted_rel_rmse_after: None,
            pairs,
        };
        let inputs = |steps: Vec<AngleStep>| {
            let plan = AnglePlan {
                angles_deg: steps.iter().map(|s| s.angle_deg).collect(),
                measured_deg: vec![],
                range_deg: [0.0, 150.0],
                predicted_rel_rmse_before: None,
                target_rel_rmse: 0.01,
                predicted_rel_rmse_with_pairs: None,
                steps,
                stopped: false,
                why: String::new(),
            };
            let mut inputs = Inputs::default();
            inputs.artifacts.insert("angles".into(), Artifact::new("angles").with_json("angles.json", &plan));
            inputs.artifacts.insert(
                "pairs".into(),
                Artifact::new("pairs").with_json("pairs.json", &PairList { pairs: selected.clone() }),
            );
            inputs
        };
        let params = CaptureParams { width: 12, height: 12, ..Default::default() };
        // 30° names two of the three pairs (in another order: the capture keeps its own), 90°
        // none, so it measures all three.
        let chosen = inputs(vec![step(30.0, vec![selected[2], selected[0]]), step(90.0, vec![])]);
        let outputs = Capture::run(&params, &chosen, &stage_api::TestContext).unwrap();
        assert_eq!(
            (outputs.metrics["angles"], outputs.metrics["pairs"], outputs.metrics["pair_angles"]),
            (2.0, 3.0, 5.0)
        );
        let manifest: Manifest = outputs.artifacts["capture"].json(dataset::MANIFEST).unwrap();
        let measured = |angle: f64| -> Vec<f64> {
            let mut pairs: Vec<f64> = manifest
                .frames
                .iter()
                .filter(|f| f.record.kind == FrameKind::Light && f.record.angle_deg == angle)
                .map(|f| f.record.emission_nm)
                .collect();
            pairs.dedup();
            pairs
        };
        assert_eq!(measured(30.0), vec![540.0, 600.0]);
        assert_eq!(measured(90.0), vec![540.0, 480.0, 600.0]);
        let truth = manifest.truth.unwrap();
        assert_eq!(truth.settings.len(), 5, "the true rates follow the pairs measured");
        // A pair the capture does not measure is an error naming it.
        let stray = inputs(vec![step(30.0, vec![pair(380.0, 400.0)])]);
        let message = Capture::run(&params, &stray, &stage_api::TestContext).unwrap_err().to_string();
        assert!(message.contains("380→400") && message.contains("30°") && message.contains("`pairs`"), "{message}");
    }

    #[test]
    fn leds_add_their_pairs() {
        let params =
            CaptureParams { pairs: PairsParam::List(vec![[500.0, 520.0]]), leds_nm: vec![400.0], ..Default::default() };
        let pairs = params.plan_pairs(&Inputs::default()).unwrap();
        // 400 nm LED → every emission band from 400 to 720 nm.
        assert_eq!(pairs.len(), 1 + 17);
        assert!(pairs.iter().any(|p| p.excitation == Excitation::Led(400.0) && p.emission == 400.0));
    }
}
