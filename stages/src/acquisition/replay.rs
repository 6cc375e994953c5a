//! Replay of a recorded dataset through the same device traits as the hardware: the turntable
//! and filters remember what was asked, the camera returns the recorded frame for it.

use crate::acquisition::devices::{
    series_key, Camera, DarkSchedule, DeviceError, EmissionFilter, ExcitationSource, FrameKind, MeterReading, RawFrame,
    RecordedSeries, Turntable,
};
use crate::acquisition::spectra::{Excitation, Pair};
use crate::schema::dataset::LoadedDataset;
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

#[derive(Default)]
struct Settings {
    angle_deg: f64,
    excitation: Option<Excitation>,
    emission_nm: f64,
}

type FrameKey = (FrameKind, u64, Option<(bool, u64)>, u64, u64);

fn frame_key(kind: FrameKind, angle: f64, excitation: Option<Excitation>, emission: f64, exposure: f64) -> FrameKey {
    let excitation = excitation.map(|e| (matches!(e, Excitation::Led(_)), e.wavelength().to_bits()));
    (kind, angle.to_bits(), excitation, emission.to_bits(), exposure.to_bits())
}

/// Where each recorded frame is: read from its file when the camera is asked for it.
type FrameIndex = HashMap<FrameKey, (usize, f64)>;

/// Dark frames by exposure alone, when the dataset took them once per session (at one angle): a
/// replay of a subset of its angles ends at another angle, and the session's darks still serve.
type SessionDarks = HashMap<u64, (usize, f64)>;

pub struct ReplayRig {
    dataset: Arc<LoadedDataset>,
    frames: Arc<FrameIndex>,
    session_darks: Arc<SessionDarks>,
    settings: Arc<Mutex<Settings>>,
    camera_id: String,
}

impl ReplayRig {
    pub fn new(dataset: Arc<LoadedDataset>) -> ReplayRig {
        let frames = dataset
            .manifest
            .frames
            .iter()
            .enumerate()
            .map(|(n, entry)| {
                let r = &entry.record;
                (frame_key(r.kind, r.angle_deg, r.excitation, r.emission_nm, r.exposure_s), (n, r.timestamp_s))
            })
            .collect();
        let mut dark_angles: Vec<u64> = vec![];
        let mut session_darks = SessionDarks::new();
        for (n, entry) in dataset.manifest.frames.iter().enumerate().filter(|(_, e)| e.record.kind == FrameKind::Dark) {
            if !dark_angles.contains(&entry.record.angle_deg.to_bits()) {
                dark_angles.push(entry.record.angle_deg.to_bits());
            }
            session_darks.insert(entry.record.exposure_s.to_bits(), (n, entry.record.timestamp_s));
        }
        if dark_angles.len() != 1 {
            session_darks.clear();
        }
        ReplayRig {
            frames: Arc::new(frames),
            session_darks: Arc::new(session_darks),
            settings: Arc::default(),
            camera_id: dataset.manifest.devices.camera.clone(),
            dataset,
        }
    }

    /// The angles, pairs and exposure series the dataset holds, in recorded order, and when its
    /// dark frames were taken.
    pub fn plan(dataset: &LoadedDataset) -> (Vec<f64>, Vec<Pair>, BTreeMap<String, RecordedSeries>, DarkSchedule) {
        let (mut angles, mut pairs, mut series) = (vec![], vec![], BTreeMap::<String, RecordedSeries>::new());
        for entry in &dataset.manifest.frames {
            let r = &entry.record;
            if !angles.contains(&r.angle_deg) {
                angles.push(r.angle_deg);
            }
            let Some(excitation) = r.excitation.filter(|_| r.kind == FrameKind::Light) else { continue };
            let pair = Pair { excitation, emission: r.emission_nm };
            if !pairs.contains(&pair) {
                pairs.push(pair);
            }
            let recorded = series.entry(series_key(r.angle_deg, &pair)).or_default();
            recorded.exposures_s.push(r.exposure_s);
            recorded.metering_s += r.metering_s;
        }
        let mut dark_angles: Vec<f64> = vec![];
        for r in dataset.manifest.frames.iter().map(|e| &e.record).filter(|r| r.kind == FrameKind::Dark) {
            if !dark_angles.contains(&r.angle_deg) {
                dark_angles.push(r.angle_deg);
            }
        }
        let darks = if angles.len() > 1 && dark_angles.len() == 1 && dark_angles.last() == angles.last() {
            DarkSchedule::PerSession
        } else {
            DarkSchedule::PerAngle
        };
        (angles, pairs, series, darks)
    }

    pub fn devices(&self) -> (ReplayCamera, ReplaySettings, ReplaySettings, ReplaySettings) {
        let settings = || ReplaySettings { settings: self.settings.clone() };
        (
            ReplayCamera {
                dataset: self.dataset.clone(),
                frames: self.frames.clone(),
                session_darks: self.session_darks.clone(),
                settings: self.settings.clone(),
                id: self.camera_id.clone(),
            },
            settings(),
            settings(),
            settings(),
        )
    }
}

pub struct ReplayCamera {
    dataset: Arc<LoadedDataset>,
    frames: Arc<FrameIndex>,
    session_darks: Arc<SessionDarks>,
    settings: Arc<Mutex<Settings>>,
    id: String,
}

/// The excitation, emission and turntable sides of a replay: they only remember settings.
pub struct ReplaySettings {
    settings: Arc<Mutex<Settings>>,
}

impl Camera for ReplayCamera {
    fn id(&self) -> String {
        self.id.clone()
    }
    fn expose(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError> {
        let s = self.settings.lock().unwrap();
        let (kind, emission) = match s.excitation {
            Some(_) => (FrameKind::Light, s.emission_nm),
            None => (FrameKind::Dark, 0.0),
        };
        let recorded = self.frames.get(&frame_key(kind, s.angle_deg, s.excitation, emission, exposure_s));
        let session_dark = || self.session_darks.get(&exposure_s.to_bits()).filter(|_| kind == FrameKind::Dark);
        let &(n, timestamp_s) = recorded.or_else(session_dark).ok_or_else(|| DeviceError::Failed {
            device: "replay".into(),
            message: format!(
                "the dataset has no {kind:?} frame at {}° for {:?} → {emission} nm, {exposure_s} s",
                s.angle_deg, s.excitation
            ),
        })?;
        let pixels =
            self.dataset.frame(n).map_err(|message| DeviceError::Failed { device: "replay".into(), message })?;
        let (width, height) = (self.dataset.manifest.setup.width, self.dataset.manifest.setup.height);
        Ok(RawFrame { width, height, pixels, timestamp_s: Some(timestamp_s) })
    }
    fn meter(&mut self) -> Result<MeterReading, DeviceError> {
        Err(DeviceError::Failed {
            device: "replay".into(),
            message: "a replay has no light meter: exposures come from the dataset".into(),
        })
    }
}

impl ExcitationSource for ReplaySettings {
    fn id(&self) -> String {
        "replay".into()
    }
    fn select(&mut self, excitation: Excitation) -> Result<(), DeviceError> {
        self.settings.lock().unwrap().excitation = Some(excitation);
        Ok(())
    }
    fn off(&mut self) -> Result<(), DeviceError> {
        self.settings.lock().unwrap().excitation = None;
        Ok(())
    }
}

impl EmissionFilter for ReplaySettings {
    fn id(&self) -> String {
        "replay".into()
    }
    fn tune(&mut self, emission_nm: f64) -> Result<(), DeviceError> {
        self.settings.lock().unwrap().emission_nm = emission_nm;
        Ok(())
    }
}

impl Turntable for ReplaySettings {
    fn id(&self) -> String {
        "replay".into()
    }
    fn rotate_to(&mut self, angle_deg: f64) -> Result<(), DeviceError> {
        self.settings.lock().unwrap().angle_deg = angle_deg;
        Ok(())
    }
}
