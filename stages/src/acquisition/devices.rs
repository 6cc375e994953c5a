//! The hardware interface of the setup (Hullin et al. 2010, Fig. 3) and the capture session
//! driver. A lab implements the four traits for its own drivers; the virtual gonioreflectometer
//! and dataset replay implement the same traits.

use crate::acquisition::metering::{ShotSequence, TestShotMeter};
use crate::acquisition::spectra::{Excitation, Pair};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DeviceError {
    /// Worth retrying (a USB hiccup, a filter that did not settle in time).
    #[error("{device} timed out: {message}")]
    Timeout { device: String, message: String },
    /// Failed for good: the session stops.
    #[error("{device} failed: {message}")]
    Failed { device: String, message: String },
}

/// A raw frame as the camera delivers it.
#[derive(Debug, Clone, PartialEq)]
pub struct RawFrame {
    pub width: usize,
    pub height: usize,
    pub pixels: Vec<u16>,
    /// The camera's own timestamp (seconds since the session start), if it keeps one.
    pub timestamp_s: Option<f64>,
}

/// Peak and dim signal of the scene under the current settings, in DN per second above bias:
/// what a real camera learns from a test exposure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MeterReading {
    pub peak_dn_per_s: f64,
    pub dim_dn_per_s: f64,
}

pub trait Camera {
    fn id(&self) -> String;
    fn expose(&mut self, exposure_s: f64) -> Result<RawFrame, DeviceError>;
    fn meter(&mut self) -> Result<MeterReading, DeviceError>;
}

/// The excitation side: a tunable filter in front of a xenon lamp, and near-UV LEDs on a wheel.
pub trait ExcitationSource {
    fn id(&self) -> String;
    fn select(&mut self, excitation: Excitation) -> Result<(), DeviceError>;
    /// Shutter closed / LEDs off, for dark frames.
    fn off(&mut self) -> Result<(), DeviceError>;
}

/// The tunable filter in front of the camera.
pub trait EmissionFilter {
    fn id(&self) -> String;
    fn tune(&mut self, emission_nm: f64) -> Result<(), DeviceError>;
}

pub trait Turntable {
    fn id(&self) -> String;
    fn rotate_to(&mut self, angle_deg: f64) -> Result<(), DeviceError>;
}

pub struct Rig<'a> {
    pub camera: &'a mut dyn Camera,
    pub excitation: &'a mut dyn ExcitationSource,
    pub emission: &'a mut dyn EmissionFilter,
    pub turntable: &'a mut dyn Turntable,
}

/// Time the hardware spends besides exposing, seconds (documented defaults of the virtual rig).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Overheads {
    /// Reading out one frame.
    pub readout_s: f64,
    /// Retuning one tunable filter.
    pub filter_switch_s: f64,
    /// Turning the LED wheel or switching between lamp and LED.
    pub led_switch_s: f64,
    /// Moving the turntable to the next angle and letting it settle.
    pub turntable_move_s: f64,
    /// Lost per device time-out before the retry.
    pub timeout_s: f64,
}

impl Default for Overheads {
    fn default() -> Self {
        Overheads { readout_s: 1.0, filter_switch_s: 0.5, led_switch_s: 2.0, turntable_move_s: 20.0, timeout_s: 5.0 }
    }
}

/// How exposure times are chosen for each wavelength pair.
#[derive(Debug, Clone, PartialEq)]
pub enum ExposurePolicy {
    /// Ask the camera's meter (the virtual camera reads the noise-free scene, at no time cost)
    /// and bracket from the peak (just unsaturated) to the dim end (half full scale, at most
    /// 16 s), in steps of 4×, from the ladder 1 ms · 2^k and 16 s.
    Auto,
    /// Meter by timed, noisy test shots of the sample (see `metering.rs`), counted in the
    /// acquisition time, and bracket from what they show as `Auto` does.
    TestShot(TestShotMeter),
    Explicit(Vec<f64>),
    /// The series a recorded dataset holds, by [`series_key`].
    Recorded(std::collections::BTreeMap<String, RecordedSeries>),
}

/// One recorded series: its exposure times, and the seconds its metering took before it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RecordedSeries {
    pub exposures_s: Vec<f64>,
    pub metering_s: f64,
}

/// Identifies the exposure series of one pair at one angle.
pub fn series_key(angle_deg: f64, pair: &Pair) -> String {
    format!("{angle_deg}|{:?}|{}", pair.excitation, pair.emission)
}

/// Exposure times an operator can set: 1 ms to 8.192 s in doublings, then 16 s.
pub fn exposure_ladder() -> Vec<f64> {
    let mut ladder: Vec<f64> = (0..14).map(|k| 0.001 * (1u64 << k) as f64).collect();
    ladder.push(16.0);
    ladder
}

/// The automatic bracket for a metered scene; `usable_dn` is the unsaturated signal range.
pub fn auto_exposures(meter: MeterReading, usable_dn: f64) -> Vec<f64> {
    let ladder = exposure_ladder();
    let short_index = ladder.iter().rposition(|&t| meter.peak_dn_per_s * t <= usable_dn).unwrap_or(0);
    let long_index = ladder
        .iter()
        .position(|&t| meter.dim_dn_per_s * t >= 0.5 * usable_dn)
        .unwrap_or(ladder.len() - 1)
        .max(short_index);
    let mut series: Vec<f64> = (short_index..=long_index).step_by(2).map(|i| ladder[i]).collect();
    if *series.last().unwrap() != ladder[long_index] {
        series.push(ladder[long_index]);
    }
    series
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameKind {
    Light,
    Dark,
}

/// Metadata of one recorded frame.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameRecord {
    pub index: usize,
    pub kind: FrameKind,
    pub angle_deg: f64,
    /// None for dark frames.
    pub excitation: Option<Excitation>,
    pub emission_nm: f64,
    pub exposure_s: f64,
    pub timestamp_s: f64,
    /// Seconds the test shots metering this frame's series took before it (on a series' first
    /// frame; absent when the series was not metered by test shots).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub metering_s: f64,
}

fn is_zero(seconds: &f64) -> bool {
    *seconds == 0.0
}

/// When dark frames are taken: one per distinct exposure time at each angle, or once for the
/// whole session at its end (dark current depends on exposure and sensor temperature, not on the
/// turntable; a short session on a cooled camera needs one set).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DarkSchedule {
    #[default]
    PerAngle,
    PerSession,
}

/// What a session measures: at each angle its pairs, each with an exposure series, and dark
/// frames for every distinct exposure time, as `darks` schedules them.
pub struct SessionPlan {
    pub angles_deg: Vec<f64>,
    /// The pairs measured at each angle of `angles_deg`, in that order.
    pub pairs_at: Vec<Vec<Pair>>,
    pub exposure: ExposurePolicy,
    pub max_retries: u32,
    pub darks: DarkSchedule,
}

#[derive(Debug)]
pub struct SessionFailure {
    pub error: DeviceError,
    pub frames_kept: usize,
}

/// The acquisition clock: what the hardware spends, as the paper counts hours.
#[derive(Debug, Default, Clone, Copy)]
pub struct Clock {
    pub seconds: f64,
    pub exposure_seconds: f64,
}

/// Runs a session, handing every frame to `record` as soon as it is taken (so a failure later
/// loses nothing already measured). `progress(done, total)` counts pair-angles and returns
/// false to stop the session (a user interrupt).
pub fn run_session(
    rig: &mut Rig,
    plan: &SessionPlan,
    overheads: &Overheads,
    usable_dn: f64,
    record: &mut dyn FnMut(FrameRecord, RawFrame),
    progress: &mut dyn FnMut(u64, u64) -> bool,
) -> Result<Clock, SessionFailure> {
    let mut session = Session {
        clock: Clock::default(),
        frames: 0,
        overheads,
        max_retries: plan.max_retries,
        metering_s: 0.0,
        last_test_shot: None,
    };
    let total = plan.pairs_at.iter().map(Vec::len).sum::<usize>() as u64;
    let mut done = 0;
    let mut last_excitation: Option<Excitation> = None;
    let mut dark_exposures: Vec<f64> = vec![];
    for (&angle, pairs) in plan.angles_deg.iter().zip(&plan.pairs_at) {
        session.retry(|| rig.turntable.rotate_to(angle))?;
        session.clock.seconds += overheads.turntable_move_s;
        let lit = match &plan.exposure {
            ExposurePolicy::TestShot(meter) => meter.lit_pixels(angle),
            _ => vec![],
        };
        for pair in pairs {
            if last_excitation != Some(pair.excitation) {
                session.retry(|| rig.excitation.select(pair.excitation))?;
                let led_change = matches!(pair.excitation, Excitation::Led(_))
                    || matches!(last_excitation, Some(Excitation::Led(_)));
                session.clock.seconds += if led_change { overheads.led_switch_s } else { overheads.filter_switch_s };
                last_excitation = Some(pair.excitation);
            }
            session.retry(|| rig.emission.tune(pair.emission))?;
            session.clock.seconds += overheads.filter_switch_s;
            let exposures = match &plan.exposure {
                ExposurePolicy::Explicit(times) => times.clone(),
                ExposurePolicy::Auto => auto_exposures(session.retry(|| rig.camera.meter())?, usable_dn),
                ExposurePolicy::TestShot(meter) => {
                    auto_exposures(session.meter(rig, meter, &lit, usable_dn)?, usable_dn)
                }
                ExposurePolicy::Recorded(series) => {
                    let recorded = series.get(&series_key(angle, pair)).ok_or_else(|| SessionFailure {
                        error: DeviceError::Failed {
                            device: "dataset".into(),
                            message: format!(
                                "the dataset did not record pair {} at {angle}°: ask only for pairs recorded at \
                                 every angle played (`pairs`, `angles_deg`)",
                                pair.label()
                            ),
                        },
                        frames_kept: session.frames,
                    })?;
                    session.count_metering(recorded.metering_s);
                    recorded.exposures_s.clone()
                }
            };
            for &t in &exposures {
                session.frame(rig, FrameKind::Light, angle, Some(pair.excitation), pair.emission, t, record)?;
                if !dark_exposures.contains(&t) {
                    dark_exposures.push(t);
                }
            }
            done += 1;
            if !progress(done, total) {
                let error = DeviceError::Failed { device: "session".into(), message: "stopped by the user".into() };
                return Err(SessionFailure { error, frames_kept: session.frames });
            }
        }
        let last_angle = Some(angle) == plan.angles_deg.last().copied();
        if plan.darks == DarkSchedule::PerAngle || last_angle {
            session.retry(|| rig.excitation.off())?;
            last_excitation = None;
            dark_exposures.sort_by(f64::total_cmp);
            for t in std::mem::take(&mut dark_exposures) {
                session.frame(rig, FrameKind::Dark, angle, None, 0.0, t, record)?;
            }
        }
    }
    Ok(session.clock)
}

struct Session<'o> {
    clock: Clock,
    frames: usize,
    overheads: &'o Overheads,
    max_retries: u32,
    /// Metering seconds not yet written into a frame record (the next frame's).
    metering_s: f64,
    /// The ladder step of the last test shot, where the next metering starts.
    last_test_shot: Option<usize>,
}

impl Session<'_> {
    fn retry<T>(&mut self, mut action: impl FnMut() -> Result<T, DeviceError>) -> Result<T, SessionFailure> {
        let mut attempt = 0;
        loop {
            match action() {
                Ok(value) => return Ok(value),
                Err(DeviceError::Timeout { .. }) if attempt < self.max_retries => {
                    attempt += 1;
                    self.clock.seconds += self.overheads.timeout_s;
                }
                Err(error) => return Err(SessionFailure { error, frames_kept: self.frames }),
            }
        }
    }

    /// Meters the current setting by test shots: each costs its exposure and a readout.
    fn meter(
        &mut self,
        rig: &mut Rig,
        meter: &TestShotMeter,
        lit: &[bool],
        usable_dn: f64,
    ) -> Result<MeterReading, SessionFailure> {
        let mut shots = self.last_test_shot.map_or_else(ShotSequence::default, ShotSequence::starting_at);
        let mut seconds = 0.0;
        loop {
            let exposure_s = shots.exposure_s();
            let frame = self.retry(|| rig.camera.expose(exposure_s))?;
            seconds += exposure_s + self.overheads.readout_s;
            if let Some(reading) = shots.observe(meter.stats(&frame, lit), usable_dn) {
                self.last_test_shot = Some(shots.step());
                self.count_metering(seconds);
                return Ok(reading);
            }
        }
    }

    /// Adds a series' metering time (what a replay adds for the series, in the same sums, so a
    /// replay's hours are the capture's to the bit).
    fn count_metering(&mut self, seconds: f64) {
        self.clock.seconds += seconds;
        self.metering_s += seconds;
    }

    #[allow(clippy::too_many_arguments)]
    fn frame(
        &mut self,
        rig: &mut Rig,
        kind: FrameKind,
        angle_deg: f64,
        excitation: Option<Excitation>,
        emission_nm: f64,
        exposure_s: f64,
        record: &mut dyn FnMut(FrameRecord, RawFrame),
    ) -> Result<(), SessionFailure> {
        let frame = self.retry(|| rig.camera.expose(exposure_s))?;
        self.clock.seconds += exposure_s + self.overheads.readout_s;
        self.clock.exposure_seconds += exposure_s;
        let metadata = FrameRecord {
            index: self.frames,
            kind,
            angle_deg,
            excitation,
            emission_nm,
            exposure_s,
            timestamp_s: frame.timestamp_s.unwrap_or(self.clock.seconds),
            metering_s: std::mem::take(&mut self.metering_s),
        };
        self.frames += 1;
        record(metadata, frame);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn auto_exposure_brackets_the_dynamic_range() {
        let series = auto_exposures(MeterReading { peak_dn_per_s: 1e6, dim_dn_per_s: 1e3 }, 10_000.0);
        // Peak: 1e6 · t ≤ 1e4 → t ≤ 8 ms. Dim: 1e3 · t ≥ 5e3 → t ≥ 8.192 s.
        assert_eq!(series.first(), Some(&0.008));
        assert_eq!(series.last(), Some(&8.192));
        assert!(series.windows(2).all(|w| w[1] / w[0] <= 4.0 + 1e-9));
        let dark = auto_exposures(MeterReading { peak_dn_per_s: 10.0, dim_dn_per_s: 0.0 }, 10_000.0);
        assert_eq!(dark.last(), Some(&16.0), "a dark pair gets the longest exposure");
        let blinding = auto_exposures(MeterReading { peak_dn_per_s: 1e9, dim_dn_per_s: 1e8 }, 10_000.0);
        assert_eq!(blinding, vec![0.001], "even the shortest exposure saturates: one frame, flagged downstream");
    }
}
