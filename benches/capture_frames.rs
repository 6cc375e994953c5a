//! Frames simulated per second by the virtual gonioreflectometer at the default and a
//! paper-like size, on one thread and on all cores; and the 16-bit PNG encoding that recording
//! a frame adds. `cargo bench --bench capture_frames`.

use fluoro_stages::acquisition::devices::{Camera, EmissionFilter, ExcitationSource, Turntable};
use fluoro_stages::acquisition::geometry::Setup;
use fluoro_stages::acquisition::materials;
use fluoro_stages::acquisition::sensor::SensorModel;
use fluoro_stages::acquisition::spectra::Excitation;
use fluoro_stages::acquisition::virtual_rig::{Faults, Simulator, VirtualRig};
use fluoro_stages::schema::dataset::encode_frame;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Seconds per frame, median over `frames` exposures (geometry and spectra cached, as in a session).
fn seconds_per_frame(size: usize, frames: usize, threads: usize) -> (f64, f64) {
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
    pool.install(|| {
        let sim = Simulator::new(
            materials::by_name("fluorescent_yellow").unwrap(),
            Setup::new(size, size),
            SensorModel::default(),
            1,
        );
        let rig = VirtualRig::new(sim, Faults::default());
        let (mut camera, mut excitation, mut emission, mut turntable) = rig.devices();
        turntable.rotate_to(45.0).unwrap();
        excitation.select(Excitation::Band(440.0)).unwrap();
        emission.tune(540.0).unwrap();
        let _ = camera.expose(0.01).unwrap(); // warm the caches
        let mut simulate = vec![];
        let mut encode = vec![];
        for _ in 0..frames {
            let start = Instant::now();
            let frame = camera.expose(0.5).unwrap();
            simulate.push(start.elapsed().as_secs_f64());
            let start = Instant::now();
            std::hint::black_box(encode_frame(frame.width, frame.height, &frame.pixels));
            encode.push(start.elapsed().as_secs_f64());
        }
        (median(simulate), median(encode))
    })
}

fn main() {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    println!("| frame | threads | frames/s simulated | frames/s PNG-encoded |");
    println!("|---|---:|---:|---:|");
    for (size, frames) in [(128, 41), (512, 11)] {
        for threads in [1, cores] {
            let (simulate, encode) = seconds_per_frame(size, frames, threads);
            println!("| {size}×{size} | {threads} | {:.0} | {:.0} |", 1.0 / simulate, 1.0 / encode);
        }
    }
}
