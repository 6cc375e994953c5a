//! The per-pixel estimators of `hdr_merge` (noise-optimal and hat-weighted), run over chunks of
//! pixels: each chunk's samples are laid out exposure by exposure, so every loop runs over pixels
//! with nothing to reorder and vectorises (f64 lanes; AVX2 where the CPU has it, no FMA, so the
//! results are the same bits on every machine and thread count). No allocation per pixel.

use super::hdr_merge::{DarkModel, MergeParams, Method};
use crate::acquisition::sensor::SensorModel;
use crate::processing::dark_fit::FittedDark;
use rayon::prelude::*;
use stage_api::StageError;

/// Pixels merged together: a chunk's samples (exposures × 1024 × 8 B, a few arrays) stay in cache.
const CHUNK: usize = 1024;

/// Fixed-point iterations of the noise-optimal weights from the pooled start. More move no rate
/// by more than 0.53 % of its standard deviation over six decades of rate (test
/// `two_iterations_have_converged`; a third iteration, 0.03 %, costs a third more time).
const ITERATIONS: usize = 2;

pub struct Exposure<'a> {
    pub exposure_s: f64,
    pub light: &'a [u16],
    pub dark: Option<&'a [u16]>,
}

/// Merged arrays, settings × pixels, concatenated.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Merged {
    pub radiance: Vec<f32>,
    pub variance: Vec<f32>,
    pub valid: Vec<u8>,
}

/// Merges one exposure series (any order) pixel by pixel.
/// `fitted` is the angle's fitted dark level, which `dark = "fitted"` needs.
pub fn merge_series(
    exposures: &[Exposure],
    fitted: Option<&FittedDark>,
    sensor: &SensorModel,
    params: &MergeParams,
    pixels: usize,
) -> Result<Merged, StageError> {
    let darks = dark_sources(exposures, fitted, sensor, params, pixels)?;
    if let Some(short) = exposures.iter().find(|e| e.light.len() < pixels) {
        return Err(StageError::Failed(format!(
            "a frame of exposure {} s has {} pixels, not {pixels}",
            short.exposure_s,
            short.light.len()
        )));
    }
    let constants = SeriesConstants::new(exposures, sensor, params);
    let mut merged = Merged { radiance: vec![0.0; pixels], variance: vec![0.0; pixels], valid: vec![0; pixels] };
    let outputs = merged
        .radiance
        .par_chunks_mut(CHUNK)
        .zip(merged.variance.par_chunks_mut(CHUNK))
        .zip(merged.valid.par_chunks_mut(CHUNK));
    outputs.enumerate().for_each_init(Scratch::default, |scratch, (c, ((radiance, variance), valid))| {
        let start = c * CHUNK;
        scratch.samples.gather(exposures, &darks, &constants, start, radiance.len());
        let out = ChunkOut { radiance, variance, valid };
        let dark_error = DarkError { fitted: fitted.filter(|_| params.dark == DarkModel::Fitted), start, sensor };
        merge_chunk(scratch, &constants, params.method, &dark_error, out);
    });
    Ok(merged)
}

/// Where each exposure's dark level comes from.
enum DarkSource<'a> {
    Frame(&'a [u16]),
    Level(f64),
    Fitted(&'a FittedDark, f64),
}

fn dark_sources<'a>(
    exposures: &[Exposure<'a>],
    fitted: Option<&'a FittedDark>,
    sensor: &SensorModel,
    params: &MergeParams,
    pixels: usize,
) -> Result<Vec<DarkSource<'a>>, StageError> {
    if exposures.is_empty() {
        return Err(StageError::Failed("an exposure series without frames".into()));
    }
    if params.dark == DarkModel::Fitted {
        return match fitted {
            None => Err(StageError::Failed("`dark = \"fitted\"` without a fitted dark level".into())),
            Some(f) if f.pixels() != pixels => {
                Err(StageError::Failed(format!("a fitted dark level of {} pixels for {pixels}", f.pixels())))
            }
            Some(f) => Ok(exposures.iter().map(|e| DarkSource::Fitted(f, e.exposure_s)).collect()),
        };
    }
    exposures
        .iter()
        .map(|e| {
            let modelled = sensor.bias_dn + sensor.dark_current_e_per_s * e.exposure_s / sensor.gain_e_per_dn;
            match (params.dark, e.dark) {
                (DarkModel::Model, _) => Ok(DarkSource::Level(modelled)),
                (_, None) => Err(StageError::Input {
                    port: "capture".into(),
                    message: format!(
                        "no dark frame for exposure {} s; capture one, or set `dark = \"model\"`",
                        e.exposure_s
                    ),
                }),
                (_, Some(dark)) if dark.len() < pixels => Err(StageError::Failed(format!(
                    "the dark frame of exposure {} s has {} pixels, not {pixels}",
                    e.exposure_s,
                    dark.len()
                ))),
                (DarkModel::Mean, Some(dark)) => {
                    Ok(DarkSource::Level(dark.iter().map(|&d| d as f64).sum::<f64>() / dark.len() as f64))
                }
                (_, Some(dark)) => Ok(DarkSource::Frame(dark)),
            }
        })
        .collect()
}

/// What every pixel of the series shares: per exposure, t, 1/t, t², the noise that does not depend
/// on the rate, and the saturation level.
struct SeriesConstants {
    time: Vec<f64>,
    inverse_time: Vec<f64>,
    time_squared: Vec<f64>,
    /// D·t + σ_r² + g²/12, doubled for a subtracted dark frame: v_k(r) = r·t + this.
    rate_free_variance: Vec<f64>,
    saturated_dn: f64,
    gain: f64,
    bias_dn: f64,
    /// The rate of a pixel that saturates every exposure: the shortest exposure's lower bound.
    saturated_bound: f64,
    iterations: usize,
}

impl SeriesConstants {
    fn new(exposures: &[Exposure], sensor: &SensorModel, params: &MergeParams) -> SeriesConstants {
        let read = sensor.read_noise_e * sensor.read_noise_e + sensor.gain_e_per_dn * sensor.gain_e_per_dn / 12.0;
        let dark_frames = if params.dark == DarkModel::Frame { 2.0 } else { 1.0 };
        let time: Vec<f64> = exposures.iter().map(|e| e.exposure_s).collect();
        let saturated_dn = sensor.saturation_dn(params.saturation_margin_sigma);
        let shortest = time.iter().copied().fold(f64::INFINITY, f64::min);
        SeriesConstants {
            inverse_time: time.iter().map(|t| 1.0 / t).collect(),
            time_squared: time.iter().map(|t| t * t).collect(),
            rate_free_variance: time.iter().map(|t| dark_frames * (sensor.dark_current_e_per_s * t + read)).collect(),
            saturated_dn,
            gain: sensor.gain_e_per_dn,
            bias_dn: sensor.bias_dn,
            saturated_bound: (saturated_dn - sensor.bias_dn) * sensor.gain_e_per_dn / shortest,
            time,
            iterations: ITERATIONS,
        }
    }
}

/// A worker's buffers, reused from chunk to chunk instead of ten vectors allocated and zeroed
/// per 1,024 pixels (`perf` showed the `memset`): the peers bench's merge went from 689 to 746
/// M samples/s (medians of 30 alternated runs, the same bits). Every buffer is written before
/// it is read, so what a chunk leaves in them never matters.
#[derive(Default)]
struct Scratch {
    samples: ChunkSamples,
    estimate: Estimate,
    /// The estimators' per-pixel sums.
    sums: [Vec<f64>; 4],
}

/// One chunk's samples, exposure-major: rate estimate s_k/t_k, DN, and whether it is unsaturated.
#[derive(Default)]
struct ChunkSamples {
    len: usize,
    rate: Vec<f64>,
    dn: Vec<f64>,
    unsaturated: Vec<bool>,
}

impl ChunkSamples {
    /// Fills the samples of pixels `start..start + len` (every element of the first
    /// `exposures × len` is written).
    fn gather(
        &mut self,
        exposures: &[Exposure],
        darks: &[DarkSource],
        constants: &SeriesConstants,
        start: usize,
        len: usize,
    ) {
        let n = exposures.len() * len;
        self.len = len;
        for buffer in [&mut self.rate, &mut self.dn] {
            buffer.resize(n, 0.0);
        }
        self.unsaturated.resize(n, false);
        for (k, (exposure, dark)) in exposures.iter().zip(darks).enumerate() {
            let light = &exposure.light[start..start + len];
            let at = k * len..(k + 1) * len;
            let (rate, dn, unsaturated) =
                (&mut self.rate[at.clone()], &mut self.dn[at.clone()], &mut self.unsaturated[at]);
            for i in 0..len {
                dn[i] = light[i] as f64;
                unsaturated[i] = dn[i] < constants.saturated_dn;
            }
            // Electrons above the dark level, per second of this exposure.
            let scale = constants.gain * constants.inverse_time[k];
            match dark {
                DarkSource::Frame(frame) => {
                    let frame = &frame[start..start + len];
                    for i in 0..len {
                        rate[i] = (dn[i] - frame[i] as f64) * scale;
                    }
                }
                DarkSource::Level(level) => {
                    for i in 0..len {
                        rate[i] = (dn[i] - level) * scale;
                    }
                }
                DarkSource::Fitted(fit, t) => {
                    for i in 0..len {
                        rate[i] = (dn[i] - fit.level(start + i, *t)) * scale;
                    }
                }
            }
        }
    }

    fn exposure(&self, k: usize) -> (&[f64], &[f64], &[bool]) {
        let at = k * self.len..(k + 1) * self.len;
        (&self.rate[at.clone()], &self.dn[at.clone()], &self.unsaturated[at])
    }
}

struct ChunkOut<'a> {
    radiance: &'a mut [f32],
    variance: &'a mut [f32],
    valid: &'a mut [u8],
}

/// The variance a fitted dark level adds (its error is common to every exposure: once, not per
/// sample), in e⁻²/s².
struct DarkError<'a> {
    fitted: Option<&'a FittedDark>,
    start: usize,
    sensor: &'a SensorModel,
}

impl DarkError<'_> {
    fn at(&self, i: usize, inverse_time: f64) -> f64 {
        let gain2 = self.sensor.gain_e_per_dn * self.sensor.gain_e_per_dn;
        self.fitted.map_or(0.0, |fit| fit.rate_variance(self.start + i, inverse_time) * gain2)
    }
}

fn merge_chunk(scratch: &mut Scratch, constants: &SeriesConstants, method: Method, dark: &DarkError, out: ChunkOut) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: this CPU has AVX2 (checked just above).
        return unsafe { merge_chunk_avx2(scratch, constants, method, dark, out) };
    }
    merge_chunk_portable(scratch, constants, method, dark, out)
}

/// The same code compiled for AVX2's four f64 lanes (no FMA: the same bits as without).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn merge_chunk_avx2(
    scratch: &mut Scratch,
    constants: &SeriesConstants,
    method: Method,
    dark: &DarkError,
    out: ChunkOut,
) {
    merge_chunk_portable(scratch, constants, method, dark, out)
}

#[inline(always)]
fn merge_chunk_portable(
    scratch: &mut Scratch,
    constants: &SeriesConstants,
    method: Method,
    dark: &DarkError,
    out: ChunkOut,
) {
    let Scratch { samples, estimate, sums } = scratch;
    let len = samples.len;
    for buffer in [&mut estimate.rate, &mut estimate.information, &mut estimate.mean_inverse_time] {
        buffer.resize(len, 0.0);
    }
    for buffer in sums.iter_mut() {
        buffer.resize(len, 0.0);
    }
    match method {
        Method::NoiseOptimal => noise_optimal(samples, constants, estimate, sums),
        Method::Hat => hat(samples, constants, estimate, sums),
    }
    let Estimate { rate, information, mean_inverse_time } = estimate;
    for i in 0..len {
        // Every unsaturated sample adds a positive weight to the information, so it is 0 (or
        // 0/0 for the hat) exactly where no sample is unsaturated. Such a pixel is invalid: its
        // rate is the lower bound the shortest exposure gives and its variance infinite.
        if information[i] > 0.0 {
            out.radiance[i] = rate[i] as f32;
            out.variance[i] = (1.0 / information[i] + dark.at(i, mean_inverse_time[i])) as f32;
            out.valid[i] = 1;
        } else {
            out.radiance[i] = constants.saturated_bound as f32;
            out.variance[i] = f32::INFINITY;
            out.valid[i] = 0;
        }
    }
}

/// What an estimator gives per pixel of a chunk (every element written by the estimator).
#[derive(Default)]
struct Estimate {
    rate: Vec<f64>,
    /// 1/variance.
    information: Vec<f64>,
    /// Σ(w/t)/Σw, for the error a fitted dark level adds.
    mean_inverse_time: Vec<f64>,
}

/// Inverse-variance weights w_k = t_k²/v_k(r), iterated from the pooled estimate Σs/Σt; the
/// information is Σw.
#[inline(always)]
fn noise_optimal(
    samples: &ChunkSamples,
    constants: &SeriesConstants,
    estimate: &mut Estimate,
    sums: &mut [Vec<f64>; 4],
) {
    let len = samples.len;
    let Estimate { rate, information, mean_inverse_time } = estimate;
    let [electrons, total_time, numerator, per_time] = sums;
    let (rate, information, mean_inverse_time) =
        (&mut rate[..len], &mut information[..len], &mut mean_inverse_time[..len]);
    let (electrons, total_time, numerator, per_time) =
        (&mut electrons[..len], &mut total_time[..len], &mut numerator[..len], &mut per_time[..len]);
    electrons.fill(0.0);
    total_time.fill(0.0);
    for (k, &t) in constants.time.iter().enumerate() {
        let (estimate, _, unsaturated) = samples.exposure(k);
        for i in 0..len {
            let used = if unsaturated[i] { 1.0 } else { 0.0 };
            electrons[i] += used * estimate[i] * t;
            total_time[i] += used * t;
        }
    }
    for i in 0..len {
        rate[i] = electrons[i] / total_time[i];
    }
    for _ in 0..constants.iterations {
        numerator.fill(0.0);
        information.fill(0.0);
        per_time.fill(0.0);
        for k in 0..constants.time.len() {
            let (estimate, _, unsaturated) = samples.exposure(k);
            let (t, t2, free) = (constants.time[k], constants.time_squared[k], constants.rate_free_variance[k]);
            for i in 0..len {
                let w = if unsaturated[i] { t2 / (rate[i].max(0.0) * t + free) } else { 0.0 };
                numerator[i] += w * estimate[i];
                information[i] += w;
                per_time[i] += w * constants.inverse_time[k];
            }
        }
        for i in 0..len {
            rate[i] = numerator[i] / information[i];
        }
    }
    for i in 0..len {
        mean_inverse_time[i] = per_time[i] / information[i];
    }
}

/// Debevec–Malik: weights from a hat over the DN range, the variance propagated through them.
#[inline(always)]
fn hat(samples: &ChunkSamples, constants: &SeriesConstants, estimate: &mut Estimate, sums: &mut [Vec<f64>; 4]) {
    let len = samples.len;
    let Estimate { rate, information, mean_inverse_time } = estimate;
    let (rate, information, mean_inverse_time) =
        (&mut rate[..len], &mut information[..len], &mut mean_inverse_time[..len]);
    let (low, high) = (constants.bias_dn, constants.saturated_dn);
    let middle = 0.5 * (low + high);
    let [numerator, denominator, variance, per_time] = sums;
    let (numerator, denominator, variance, per_time) =
        (&mut numerator[..len], &mut denominator[..len], &mut variance[..len], &mut per_time[..len]);
    for sum in [&mut *numerator, &mut *denominator, &mut *variance, &mut *per_time] {
        sum.fill(0.0);
    }
    for k in 0..constants.time.len() {
        let (estimate, dn, unsaturated) = samples.exposure(k);
        let (t, inverse_t2, free) =
            (constants.time[k], 1.0 / constants.time_squared[k], constants.rate_free_variance[k]);
        for i in 0..len {
            let hat = if dn[i] <= middle { dn[i] - low } else { high - dn[i] };
            let w = if unsaturated[i] { hat.max(1e-3) } else { 0.0 };
            numerator[i] += w * estimate[i];
            denominator[i] += w;
            per_time[i] += w * constants.inverse_time[k];
            variance[i] += w * w * (estimate[i].max(0.0) * t + free) * inverse_t2;
        }
    }
    for i in 0..len {
        rate[i] = numerator[i] / denominator[i];
        information[i] = denominator[i] * denominator[i] / variance[i];
        mean_inverse_time[i] = per_time[i] / denominator[i];
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::sensor::SensorModel;

    /// Rates over six decades and every exposure from all saturated to all dark, merged with
    /// the default iterations and with many more.
    #[test]
    fn two_iterations_have_converged() {
        let sensor = SensorModel::default();
        let times = [0.001, 0.004, 0.016, 0.064, 0.256, 1.024, 4.096];
        let rates: Vec<f32> = (0..CHUNK).map(|i| 10f32.powf(i as f32 * 6.0 / CHUNK as f32)).collect();
        let frames: Vec<Vec<u16>> =
            times.iter().enumerate().map(|(k, &t)| sensor.expose(&rates, 32, t, 1, k as u64)).collect();
        let exposures: Vec<Exposure> =
            times.iter().zip(&frames).map(|(&t, f)| Exposure { exposure_s: t, light: f, dark: None }).collect();
        let params = MergeParams { dark: DarkModel::Model, ..Default::default() };
        let darks = dark_sources(&exposures, None, &sensor, &params, CHUNK).unwrap();
        let merge = |iterations: usize| {
            let mut constants = SeriesConstants::new(&exposures, &sensor, &params);
            constants.iterations = iterations;
            let mut scratch = Scratch::default();
            scratch.samples.gather(&exposures, &darks, &constants, 0, CHUNK);
            let mut merged = Merged { radiance: vec![0.0; CHUNK], variance: vec![0.0; CHUNK], valid: vec![0; CHUNK] };
            let out =
                ChunkOut { radiance: &mut merged.radiance, variance: &mut merged.variance, valid: &mut merged.valid };
            let dark = DarkError { fitted: None, start: 0, sensor: &sensor };
            merge_chunk(&mut scratch, &constants, Method::NoiseOptimal, &dark, out);
            merged
        };
        let (default, converged) = (merge(ITERATIONS), merge(20));
        assert_eq!(default.valid, converged.valid);
        let worst = (0..CHUNK)
            .filter(|&i| default.valid[i] == 1)
            .map(|i| {
                (default.radiance[i] as f64 - converged.radiance[i] as f64).abs()
                    / (converged.variance[i] as f64).sqrt()
            })
            .fold(0.0, f64::max);
        assert!(worst < 1e-2, "a rate moved by {worst} σ past {ITERATIONS} iterations (measured 0.0053)");
        let fewer = merge(1);
        let moved = (0..CHUNK).filter(|&i| fewer.radiance[i] != converged.radiance[i]).count();
        assert!(moved > CHUNK / 4, "one iteration should not have converged ({moved} pixels moved)");
    }
}
