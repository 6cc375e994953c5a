use super::inputs::Samples;
use super::*;
use crate::acquisition::geometry::Setup;
use crate::acquisition::spectra::{self, Excitation, Pair};
use crate::schema::basis::PcaInfo;
use crate::schema::calibration::CalibrationInfo;
use crate::schema::merge::Setting;
use crate::steering::pca::desaturate;
use faer::Mat;
use stage_api::npy::Array;
use stage_api::Artifact;
use stage_api::TestContext;

const PIXELS: usize = 8;

/// A synthetic basis: orthonormal columns (the left singular vectors of a fixed matrix) and
/// a positive mean, over the 170 pairs.
struct Synthetic {
    pairs: Vec<Pair>,
    mean: Vec<f64>,
    b: Vec<f64>,
    k: usize,
    saturated: bool,
}

impl Synthetic {
    fn new(k: usize, saturated: bool) -> Synthetic {
        let pairs = spectra::all_pairs();
        let n = pairs.len();
        let m = Mat::<f64>::from_fn(n, k, |r, c| ((r * 7 + c * 13) as f64 * 0.618).sin() + 0.1 * c as f64);
        let u = m.thin_svd().unwrap().U().to_owned();
        let b = (0..n).flat_map(|r| (0..k).map(move |c| (r, c))).map(|(r, c)| u[(r, c)]).collect();
        let mean = (0..n).map(|r| 0.2 + 0.05 * (r % 7) as f64).collect();
        Synthetic { pairs, mean, b, k, saturated }
    }

    /// The true value of pair r at (angle a, pixel p): inverse(mean + B·w(a, p)).
    fn truth(&self, a: usize, p: usize, r: usize) -> f64 {
        let y = self.mean[r]
            + (0..self.k).map(|c| self.b[r * self.k + c] * 0.1 * ((a * 31 + p * 5 + c * 3) as f64).cos()).sum::<f64>();
        if self.saturated {
            desaturate(y)
        } else {
            y
        }
    }

    fn artifact(&self) -> Artifact {
        let n = self.pairs.len();
        let info = PcaInfo {
            pairs: self.pairs.clone(),
            saturated: self.saturated,
            components: self.k,
            rows: 100,
            material: None,
            leak_coefficient: vec![0.0; n],
            decomposition: "gram".into(),
            noise_variance: vec![1e-8; n],
            signal_rms: vec![],
            leak_without_diagonal: vec![false; n],
        };
        Artifact::new("basis")
            .with_npy("mean.npy", &Array::new(vec![n], self.mean.clone()))
            .with_npy("basis.npy", &Array::new(vec![n, self.k], self.b.clone()))
            .with_json("pca.json", &info)
    }

    fn row_of(&self, excitation: f64, emission: f64) -> Option<usize> {
        self.pairs.iter().position(|p| p.excitation == Excitation::Band(excitation) && p.emission == emission)
    }
}

/// Samples of the given pairs (basis rows) at the given angles; `leak[j]` adds c·R_ii.
fn samples(basis: &Synthetic, angles: &[f64], first_angle: usize, rows: &[usize], leak: &[f64]) -> Artifact {
    let terms: Vec<Vec<(usize, f64)>> = rows
        .iter()
        .zip(leak)
        .map(|(&r, &c)| {
            let pair = basis.pairs[r];
            let diagonal = basis.row_of(pair.excitation.wavelength(), pair.excitation.wavelength());
            std::iter::once((r, 1.0)).chain(diagonal.map(|d| (d, c))).collect()
        })
        .collect();
    let mut info_and_arrays = samples_of_terms(basis, angles, first_angle, rows, &terms);
    info_and_arrays.0.leak_coefficient = angles.iter().flat_map(|_| leak.iter().copied()).collect();
    artifact_of(info_and_arrays)
}

/// Samples whose value at (angle, pixel) is Σ weight·truth(row) over each measured row's terms.
fn samples_of_terms(
    basis: &Synthetic,
    angles: &[f64],
    first_angle: usize,
    rows: &[usize],
    terms: &[Vec<(usize, f64)>],
) -> (CalibrationInfo, Vec<f32>) {
    let (mut settings, mut angle_index, mut value) = (vec![], vec![], vec![]);
    for (a, &angle) in angles.iter().enumerate() {
        for (j, &r) in rows.iter().enumerate() {
            let pair = basis.pairs[r];
            settings.push(Setting { angle_deg: angle, excitation: pair.excitation, emission_nm: pair.emission });
            angle_index.push(a);
            value
                .extend((0..PIXELS).map(|p| {
                    terms[j].iter().map(|&(t, w)| w * basis.truth(first_angle + a, p, t)).sum::<f64>() as f32
                }));
        }
    }
    let n = settings.len();
    let info = CalibrationInfo {
        units: String::new(),
        settings,
        angle_index,
        angles_deg: angles.to_vec(),
        setup: Setup::new(PIXELS, 1),
        material: None,
        scale: vec![1.0; n],
        crosstalk_ratio: vec![0.0; n],
        leak_coefficient: vec![0.0; n],
        leak_without_diagonal: vec![],
        rectified: vec![],
        passband_response: vec![],
        acquisition_hours: Some(angles.len() as f64 * rows.len() as f64 * 0.01),
    };
    (info, value)
}

fn artifact_of((info, value): (CalibrationInfo, Vec<f32>)) -> Artifact {
    let (n, angles) = (info.settings.len(), info.angles_deg.len());
    let directions: Vec<f32> = (0..angles * PIXELS)
        .flat_map(|i| {
            let x = 0.1 * (i % PIXELS) as f32;
            [x, 0.0, (1.0 - x * x).sqrt()]
        })
        .collect();
    Artifact::new("samples")
        .with_npy("value.npy", &Array::new(vec![n, 1, PIXELS], value))
        .with_npy("variance.npy", &Array::new(vec![n, 1, PIXELS], vec![1e-8f32; n * PIXELS]))
        .with_npy("valid.npy", &Array::new(vec![n, 1, PIXELS], vec![1u8; n * PIXELS]))
        .with_npy("wi.npy", &Array::new(vec![angles, 1, PIXELS, 3], directions.clone()))
        .with_npy("wo.npy", &Array::new(vec![angles, 1, PIXELS, 3], directions))
        .with_json("calibration.json", &info)
}

fn run(basis: &Synthetic, sparse: Artifact, params: &ReconstructParams) -> Result<Outputs, StageError> {
    run_with_dense(basis, sparse, params, false)
}

/// As `run`, the dense samples flagged rectified (or not).
fn run_with_dense(
    basis: &Synthetic,
    sparse: Artifact,
    params: &ReconstructParams,
    rectified: bool,
) -> Result<Outputs, StageError> {
    let all: Vec<usize> = (0..basis.pairs.len()).collect();
    let own: Vec<Vec<(usize, f64)>> = all.iter().map(|&r| vec![(r, 1.0)]).collect();
    let mut dense = samples_of_terms(basis, &[40.0], 0, &all, &own);
    dense.0.rectified = vec![rectified; all.len()];
    let mut inputs = Inputs::default();
    inputs.artifacts.insert("basis".into(), basis.artifact());
    inputs.artifacts.insert("dense".into(), artifact_of(dense));
    inputs.artifacts.insert("sparse".into(), sparse);
    Reconstruct::run(params, &inputs, &TestContext)
}

/// Largest relative error of the reconstructed sparse angles against the synthetic truth.
fn worst_error(basis: &Synthetic, outputs: &Outputs, sparse_angles: usize) -> f64 {
    let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
    let n = basis.pairs.len();
    let mut worst: f64 = 0.0;
    for a in 0..sparse_angles {
        for r in 0..n {
            for p in 0..PIXELS {
                let s = n + a * n + r;
                assert_eq!(samples.valid[s * PIXELS + p], 1);
                let truth = basis.truth(1 + a, p, r);
                worst = worst.max((samples.value[s * PIXELS + p] as f64 - truth).abs() / truth.abs().max(1e-3));
            }
        }
    }
    worst
}

const MEASURED: [usize; 5] = [0, 30, 77, 120, 169];

#[test]
fn recovers_every_pair_of_a_sample_in_the_basis_span() {
    for saturated in [false, true] {
        let basis = Synthetic::new(3, saturated);
        let sparse = samples(&basis, &[60.0, 80.0], 1, &MEASURED, &[0.0; 5]);
        let outputs = run(&basis, sparse, &ReconstructParams::default()).unwrap();
        let error = worst_error(&basis, &outputs, 2);
        assert!(error < 1e-5, "saturated = {saturated}: {error}");
        assert_eq!(outputs.metrics["truncated_directions"], 0.0);
    }
}

#[test]
fn crosstalk_leak_is_modelled_in_both_spaces_and_matters() {
    for saturated in [false, true] {
        let basis = Synthetic::new(3, saturated);
        // 400 → 420 nm leaks its diagonal 400 → 400 nm, which is not measured.
        let rows = [basis.row_of(400.0, 420.0).unwrap(), 30, 77, 120, 169];
        let leak = [0.3, 0.0, 0.0, 0.0, 0.0];
        let modelled = run(&basis, samples(&basis, &[60.0, 80.0], 1, &rows, &leak), &ReconstructParams::default());
        let error = worst_error(&basis, &modelled.unwrap(), 2);
        assert!(error < 1e-5, "saturated = {saturated}: {error}");
        let ignored = ReconstructParams { model_crosstalk: false, ..Default::default() };
        let naive =
            worst_error(&basis, &run(&basis, samples(&basis, &[60.0, 80.0], 1, &rows, &leak), &ignored).unwrap(), 2);
        assert!(naive > 100.0 * error.max(1e-9), "ignoring the leak costs accuracy: {naive} vs {error}");
    }
}

/// Sparse values that are passband-weighted views of R (a diagonal blurred into its neighbours'
/// reflectance, a fluorescent pair with a leak split over two diagonals): with the response
/// recorded and a rectified basis, recovered exactly in both spaces; ignored, they cost accuracy;
/// with a basis that is not rectified, the response does not apply.
#[test]
fn passband_responses_are_modelled_where_the_basis_is_rectified() {
    for saturated in [false, true] {
        let basis = Synthetic::new(3, saturated);
        let d = |nm: f64| basis.row_of(nm, nm).unwrap();
        let rows = [d(480.0), basis.row_of(420.0, 480.0).unwrap(), basis.row_of(500.0, 520.0).unwrap(), 120, 169];
        let terms = vec![
            vec![(d(460.0), 0.04), (d(480.0), 0.9), (d(500.0), 0.06)],
            vec![(rows[1], 1.0)],
            vec![(rows[2], 1.0), (d(500.0), 0.05), (d(520.0), 0.04)],
            vec![(120, 1.0)],
            vec![(169, 1.0)],
        ];
        let sparse = || {
            let (mut info, value) = samples_of_terms(&basis, &[60.0, 80.0], 1, &rows, &terms);
            info.passband_response = [&terms, &terms].into_iter().flatten().cloned().collect();
            artifact_of((info, value))
        };
        let modelled = run_with_dense(&basis, sparse(), &ReconstructParams::default(), true).unwrap();
        let error = worst_error(&basis, &modelled, 2);
        assert!(error < 1e-5, "saturated = {saturated}: {error}");
        let ignored = ReconstructParams { model_crosstalk: false, ..Default::default() };
        let naive = worst_error(&basis, &run_with_dense(&basis, sparse(), &ignored, true).unwrap(), 2);
        assert!(naive > 100.0 * error.max(1e-9), "ignoring the response costs accuracy: {naive} vs {error}");
        let unrectified =
            worst_error(&basis, &run_with_dense(&basis, sparse(), &ReconstructParams::default(), false).unwrap(), 2);
        assert!((unrectified - naive).abs() < 1e-9, "an unrectified basis does not take it: {unrectified} vs {naive}");
    }
}

#[test]
fn duplicate_measurements_and_more_pairs_than_components_are_consistent() {
    let basis = Synthetic::new(2, false);
    let rows = [0, 0, 30, 77, 120, 120, 169];
    let outputs = run(&basis, samples(&basis, &[60.0], 1, &rows, &[0.0; 7]), &ReconstructParams::default()).unwrap();
    assert!(worst_error(&basis, &outputs, 1) < 1e-5);
    assert_eq!(outputs.metrics["measured_pairs"], 7.0);
}

#[test]
fn fewer_pairs_than_components_reproduce_the_measured_pairs() {
    // m < k: the minimum-norm solution; it cannot know the rest, but it must fit what it saw
    // and stay finite.
    let basis = Synthetic::new(5, false);
    let rows = [0, 77];
    let outputs = run(&basis, samples(&basis, &[60.0], 1, &rows, &[0.0; 2]), &ReconstructParams::default()).unwrap();
    let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
    let n = basis.pairs.len();
    for &r in &rows {
        for p in 0..PIXELS {
            let v = samples.value[(n + r) * PIXELS + p] as f64;
            assert!((v - basis.truth(1, p, r)).abs() < 1e-5, "pair {r}: {v}");
        }
    }
    assert!(samples.value.iter().all(|v| v.is_finite()));
}

#[test]
fn a_nearly_singular_p_is_truncated_not_amplified() {
    // Two measured rows nearly parallel: cond(P) ≈ 10¹³. Noise of 10⁻⁶ on the measurements
    // would come back multiplied by ~10¹³ without the truncation.
    let mut basis = Synthetic::new(2, false);
    for c in 0..2 {
        basis.b[77 * 2 + c] = basis.b[30 * 2 + c] * (1.0 + 1e-13 * c as f64);
    }
    let rows = [30, 77];
    let sparse = samples(&basis, &[60.0], 1, &rows, &[0.0; 2]);
    let outputs = run(&basis, sparse, &ReconstructParams::default()).unwrap();
    assert!(outputs.metrics["cond_p"] > 1e12, "{:?}", outputs.metrics);
    assert_eq!(outputs.metrics["truncated_directions"], 1.0);
    let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
    let largest = samples.value.iter().fold(0f32, |m, v| m.max(v.abs()));
    assert!(largest.is_finite() && largest < 10.0, "bounded: {largest}");
    let tikhonov = ReconstructParams { regularization: Regularization::Tikhonov, ..Default::default() };
    let outputs = run(&basis, samples_with_noise(&basis, &rows), &tikhonov).unwrap();
    let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
    assert!(samples.value.iter().all(|v| v.is_finite() && v.abs() < 10.0));
}

fn samples_with_noise(basis: &Synthetic, rows: &[usize]) -> Artifact {
    let clean = samples(basis, &[60.0], 1, rows, &vec![0.0; rows.len()]);
    let mut value = clean.npy::<f32>("value.npy").unwrap();
    for (i, v) in value.data.iter_mut().enumerate() {
        *v += 1e-6 * if i % 2 == 0 { 1.0 } else { -1.0 };
    }
    clean.with_npy("value.npy", &value)
}

#[test]
fn a_nan_sample_invalidates_its_pixel_only() {
    let basis = Synthetic::new(3, false);
    let sparse = samples(&basis, &[60.0], 1, &MEASURED, &[0.0; 5]);
    let mut value = sparse.npy::<f32>("value.npy").unwrap();
    value.data[2 * PIXELS + 3] = f32::NAN;
    let outputs = run(&basis, sparse.with_npy("value.npy", &value), &ReconstructParams::default()).unwrap();
    assert_eq!(outputs.metrics["invalid_pixels"], 1.0);
    let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
    let n = basis.pairs.len();
    for p in 0..PIXELS {
        assert_eq!(samples.valid[(n + 10) * PIXELS + p], u8::from(p != 3), "pixel {p}");
    }
    assert!(samples.value.iter().all(|v| v.is_finite()));
}

#[test]
fn a_pair_without_light_is_named() {
    let basis = Synthetic::new(3, false);
    let sparse = samples(&basis, &[60.0], 1, &MEASURED, &[0.0; 5]);
    let mut valid = sparse.npy::<u8>("valid.npy").unwrap();
    valid.data[PIXELS..2 * PIXELS].fill(0);
    let error = run(&basis, sparse.with_npy("valid.npy", &valid), &ReconstructParams::default()).unwrap_err();
    assert!(
        error.to_string().contains("no valid pixel at 60°") && error.to_string().contains("unavailable"),
        "{error}"
    );
}

#[test]
fn mismatched_inputs_are_clear_errors() {
    let basis = Synthetic::new(3, false);
    let overlapping = run(&basis, samples(&basis, &[40.0], 1, &MEASURED, &[0.0; 5]), &ReconstructParams::default());
    assert!(overlapping.unwrap_err().to_string().contains("both a dense and a sparse angle"));
    let mut broken = basis.artifact();
    let mut b = broken.npy::<f64>("basis.npy").unwrap();
    b.data[5] = f64::NAN;
    broken = broken.with_npy("basis.npy", &b);
    let mut inputs = Inputs::default();
    inputs.artifacts.insert("basis".into(), broken);
    let error = Reconstruct::run(&ReconstructParams::default(), &inputs, &TestContext).unwrap_err();
    assert!(error.to_string().contains("NaN or Inf"), "{error}");
}

#[test]
fn the_intermediate_angle_is_the_interior_one_farthest_from_the_dense_angles() {
    assert_eq!(intermediate_angle(&[40.0, 110.0], &[0.0, 30.0, 50.0, 75.0, 100.0, 150.0]), 75.0);
    assert_eq!(intermediate_angle(&[40.0], &[0.0, 10.0, 90.0]), 10.0);
}

/// The pixel-block kernel against the plain sum written out here, over more pixels than one
/// chunk, with unusable pixels, a value that overflows, and measurement counts both inside (5)
/// and outside (12) the fixed-size specialisations.
#[test]
fn eq8_over_pixels_matches_the_plain_sum() {
    let (pairs, pixels) = (7, 2500);
    for m in [5, 12] {
        let gain = Mat::<f64>::from_fn(pairs, m, |c, j| ((c * m + j) as f64 * 0.37).sin());
        let offset: Vec<f64> = (0..pairs).map(|c| 0.1 * c as f64).collect();
        let mut value: Vec<Vec<f64>> =
            (0..m).map(|j| (0..pixels).map(|p| ((p * 3 + j) as f64 * 0.11).cos()).collect()).collect();
        let variance: Vec<Vec<f64>> =
            (0..m).map(|j| (0..pixels).map(|p| 1e-4 * (1 + (p + j) % 5) as f64).collect()).collect();
        value[0][1700] = f64::INFINITY; // ±∞ or NaN (0·∞) in every pair
        let usable: Vec<bool> = (0..pixels).map(|p| p % 97 != 3).collect();
        let input = PixelMeasurements { value: &value, variance: &variance, usable: &usable };
        let (mut v, mut s, mut ok) =
            (vec![9f32; pairs * pixels], vec![9f32; pairs * pixels], vec![9u8; pairs * pixels]);
        let not_finite =
            eq8_over_pixels(&gain, &offset, &input, PairRows { value: &mut v, variance: &mut s, valid: &mut ok });
        let mut expected_not_finite = vec![];
        for c in 0..pairs {
            for p in 0..pixels {
                let at = c * pixels + p;
                if !usable[p] {
                    assert_eq!((v[at], s[at], ok[at]), (0.0, f32::INFINITY, 0), "pair {c}, pixel {p}");
                    continue;
                }
                let y = offset[c] + (0..m).map(|j| gain[(c, j)] * value[j][p]).sum::<f64>();
                let s2: f64 = (0..m).map(|j| gain[(c, j)] * gain[(c, j)] * variance[j][p]).sum();
                if !y.is_finite() {
                    expected_not_finite.push(p);
                }
                let bits = (v[at].to_bits(), s[at].to_bits(), ok[at]);
                assert_eq!(bits, ((y as f32).to_bits(), (s2 as f32).to_bits(), 1), "m {m}, pair {c}, pixel {p}");
            }
        }
        let (mut got, mut expected) = (not_finite, expected_not_finite);
        got.sort_unstable();
        expected.sort_unstable();
        assert!(!expected.is_empty(), "the overflowing pixel must test the not-finite path");
        assert_eq!(got, expected);
    }
}

/// The relative error of every pair but the measured ones at one pixel of the one sparse angle.
fn pixel_error(basis: &Synthetic, outputs: &Outputs, p: usize, skip: &[usize]) -> f64 {
    let samples = Samples::read(&outputs.artifacts["samples"], "samples").unwrap();
    let n = basis.pairs.len();
    (0..n)
        .filter(|r| !skip.contains(r))
        .map(|r| {
            let s = n + r;
            assert_eq!(samples.valid[s * PIXELS + p], 1);
            (samples.value[s * PIXELS + p] as f64 - basis.truth(1, p, r)).abs() / basis.truth(1, p, r).abs().max(1e-3)
        })
        .fold(0.0, f64::max)
}

#[test]
fn the_weighted_fit_recovers_the_basis_span_and_is_the_plain_fit_under_equal_weights() {
    let basis = Synthetic::new(3, false);
    let sparse = samples(&basis, &[60.0], 1, &MEASURED, &[0.0; 5]);
    let plain = run(&basis, sparse.clone(), &ReconstructParams::default()).unwrap();
    let weighted =
        run(&basis, sparse.clone(), &ReconstructParams { model_error: Some(0.0), ..Default::default() }).unwrap();
    assert!(worst_error(&basis, &weighted, 1) < 1e-5);
    let (a, b) = (
        Samples::read(&plain.artifacts["samples"], "samples").unwrap(),
        Samples::read(&weighted.artifacts["samples"], "samples").unwrap(),
    );
    for (x, y) in a.value.iter().zip(b.value.iter()) {
        assert!((x - y).abs() <= 1e-6 * x.abs().max(1e-3), "{x} against {y}");
    }
    for (x, y) in a.variance.iter().zip(b.variance.iter()) {
        assert!((x - y).abs() <= 1e-4 * x.abs(), "variance {x} against {y}");
    }
    // A NaN sample invalidates its pixel only, as in the plain solve.
    let mut value = sparse.npy::<f32>("value.npy").unwrap();
    value.data[2 * PIXELS + 3] = f32::NAN;
    let params = ReconstructParams { model_error: Some(0.01), ..Default::default() };
    let outputs = run(&basis, sparse.with_npy("value.npy", &value), &params).unwrap();
    assert_eq!(outputs.metrics["invalid_pixels"], 1.0);
}

/// A highlight the basis does not hold, on one measured pair at one pixel (50 times its value,
/// its variance photon noise of that brightness): the plain fit carries it into every pair,
/// the weighted one (variance plus a 1 % floor) counts that pair by its relative accuracy.
#[test]
fn a_highlight_the_basis_does_not_hold_is_weighed_by_its_relative_accuracy() {
    let basis = Synthetic::new(3, false);
    let sparse = samples(&basis, &[60.0], 1, &MEASURED, &[0.0; 5]);
    let mut value = sparse.npy::<f32>("value.npy").unwrap();
    let highlight = 3;
    value.data[highlight] *= 51.0;
    let variance = Array::new(value.shape.clone(), value.data.iter().map(|v| (1e-3 * v) * (1e-3 * v)).collect());
    let sparse = sparse.with_npy("value.npy", &value).with_npy("variance.npy", &variance);
    let plain =
        pixel_error(&basis, &run(&basis, sparse.clone(), &ReconstructParams::default()).unwrap(), highlight, &MEASURED);
    let params = ReconstructParams { model_error: Some(0.01), ..Default::default() };
    let weighted = pixel_error(&basis, &run(&basis, sparse.clone(), &params).unwrap(), highlight, &MEASURED);
    assert!(plain > 1.0, "the plain fit carries the highlight: {plain}");
    assert!(weighted < plain / 100.0, "weighted {weighted} against plain {plain}");
    // Every other pixel is exact either way.
    assert!(pixel_error(&basis, &run(&basis, sparse, &params).unwrap(), 5, &[]) < 1e-5);
}

#[test]
fn the_weighted_fit_refuses_what_it_cannot_honour() {
    let bad = ReconstructParams { model_error: Some(-0.1), ..Default::default() };
    assert_eq!(bad.validate().unwrap_err().param, "model_error");
    let damped =
        ReconstructParams { model_error: Some(0.01), regularization: Regularization::Tikhonov, ..Default::default() };
    assert_eq!(damped.validate().unwrap_err().param, "model_error");
    // Two nearly parallel rows: P needs truncation, which the weighted fit does not do.
    let mut basis = Synthetic::new(2, false);
    for c in 0..2 {
        basis.b[77 * 2 + c] = basis.b[30 * 2 + c] * (1.0 + 1e-13 * c as f64);
    }
    let sparse = samples(&basis, &[60.0], 1, &[30, 77], &[0.0; 2]);
    let message = run(&basis, sparse, &ReconstructParams { model_error: Some(0.01), ..Default::default() })
        .unwrap_err()
        .to_string();
    assert!(message.contains("model_error") && message.contains("truncated"), "{message}");
    // A saturated basis is solved by Gauss–Newton, not weighted.
    let saturated = Synthetic::new(3, true);
    let sparse = samples(&saturated, &[60.0], 1, &MEASURED, &[0.0; 5]);
    let message = run(&saturated, sparse, &ReconstructParams { model_error: Some(0.01), ..Default::default() })
        .unwrap_err()
        .to_string();
    assert!(message.contains("saturated"), "{message}");
}
