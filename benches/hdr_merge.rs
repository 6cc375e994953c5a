//! HDR merge at paper scale: 512×512 frames, 7-exposure series of a fluorescent sphere, the
//! noise-optimal merge against the Debevec–Malik hat baseline, speed and error side by side.
//! `cargo bench --bench hdr_merge`.

use fluoro_stages::acquisition::geometry::Setup;
use fluoro_stages::acquisition::materials;
use fluoro_stages::acquisition::sensor::SensorModel;
use fluoro_stages::acquisition::spectra::Excitation;
use fluoro_stages::acquisition::virtual_rig::Simulator;
use fluoro_stages::processing::hdr_merge::{merge_series, DarkModel, Exposure, MergeParams, Method};
use std::time::Instant;

fn main() {
    let size = 512;
    let sensor = SensorModel::default();
    let sim = Simulator::new(materials::by_name("fluorescent_yellow").unwrap(), Setup::new(size, size), sensor, 3);
    let times = [0.001, 0.004, 0.016, 0.064, 0.256, 1.024, 4.096];
    let settings =
        [(Excitation::Band(540.0), 540.0), (Excitation::Band(440.0), 540.0), (Excitation::Band(380.0), 460.0)];
    println!("| setting | method | ms per series (7 × 512²) | rel. RMSE |");
    println!("|---|---|---:|---:|");
    for (s, &(excitation, emission)) in settings.iter().enumerate() {
        let truth = sim.rates(60.0, Some(excitation), emission);
        let zeros = vec![0.0f32; truth.len()];
        let lights: Vec<Vec<u16>> =
            times.iter().enumerate().map(|(k, &t)| sensor.expose(&truth, size, t, 1, (s * 100 + k) as u64)).collect();
        let darks: Vec<Vec<u16>> = times
            .iter()
            .enumerate()
            .map(|(k, &t)| sensor.expose(&zeros, size, t, 1, (s * 100 + 50 + k) as u64))
            .collect();
        let exposures: Vec<Exposure> = times
            .iter()
            .zip(lights.iter().zip(&darks))
            .map(|(&t, (l, d))| Exposure { exposure_s: t, light: l, dark: Some(d) })
            .collect();
        for method in [Method::NoiseOptimal, Method::Hat] {
            let params = MergeParams { method, dark: DarkModel::Frame, ..Default::default() };
            let mut runs = vec![];
            let mut merged = None;
            for _ in 0..5 {
                let start = Instant::now();
                merged = Some(merge_series(&exposures, None, &sensor, &params, truth.len()).unwrap());
                runs.push(start.elapsed().as_secs_f64());
            }
            runs.sort_by(f64::total_cmp);
            let merged = merged.unwrap();
            let (mut e2, mut t2) = (0.0f64, 0.0f64);
            for (i, &t) in truth.iter().enumerate() {
                if t > 0.0 && merged.valid[i] == 1 {
                    e2 += (merged.radiance[i] as f64 - t as f64).powi(2);
                    t2 += (t as f64).powi(2);
                }
            }
            println!(
                "| {excitation:?} → {emission} nm | {method:?} | {:.1} | {:.5} |",
                runs[2] * 1e3,
                (e2 / t2).sqrt()
            );
        }
    }
}
