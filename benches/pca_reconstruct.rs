//! PCA and reconstruction at paper scale: a 64³-bin sample matrix (262,144 rows × 170 pairs)
//! decomposed by faer's thin SVD and, as the reference, by nalgebra's SVD (an independent
//! implementation: Householder bidiagonalisation and implicit QR), with the singular values
//! compared; then Eq. 8 reconstruction time and error as the number of measured pairs m and of
//! components k vary. The matrix follows a low-rank model with a heavy-tailed (highlight-like)
//! first factor and sensor-like noise, so that k and m trade as they do on real data.
//! `cargo bench --bench pca_reconstruct` (`-- rows=32768` for 32³).

use faer::Mat;
use fluoro_stages::acquisition::capture::PairList;
use fluoro_stages::acquisition::spectra;
use fluoro_stages::linalg::principal_axes::{gram_axes, gram_is_accurate, streamed_qr_axes, InMemory};
use fluoro_stages::schema::basis::PcaInfo;
use fluoro_stages::steering::reconstruct::{LinearReconstruction, Regularization};
use fluoro_stages::steering::select_pairs::{SelectPairs, SelectParams};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use stage_api::npy::Array;
use stage_api::{Artifact, Inputs, StageKind, TestContext};
use std::time::Instant;

const PAIRS: usize = 170;
const RANK: usize = 8;
const NOISE: f64 = 1e-3;

/// Rows of the model: mean + Σ_t σ_t·a_t(row)·v_t + noise, and their noise-free truth.
struct Model {
    mean: Vec<f64>,
    factors: Vec<Vec<f64>>,
    scales: Vec<f64>,
}

impl Model {
    fn new(rng: &mut ChaCha8Rng) -> Model {
        let mean = (0..PAIRS).map(|c| 0.05 + 0.02 * ((c as f64) * 0.37).sin().abs()).collect();
        let factors = (0..RANK).map(|_| (0..PAIRS).map(|_| rng.random::<f64>() - 0.5).collect()).collect();
        let scales = (0..RANK).map(|t| 0.05 * 0.4f64.powi(t as i32)).collect();
        Model { mean, factors, scales }
    }

    fn row(&self, rng: &mut ChaCha8Rng, noisy: bool) -> (Vec<f64>, Vec<f64>) {
        let normal = Normal::new(0.0, 1.0).unwrap();
        // The first factor's weight is heavy-tailed, as a highlight is.
        let weights: Vec<f64> = (0..RANK)
            .map(|t| if t == 0 { (4.0 * rng.random::<f64>()).exp() / 10.0 } else { normal.sample(rng) })
            .collect();
        let truth: Vec<f64> = (0..PAIRS)
            .map(|c| self.mean[c] + (0..RANK).map(|t| self.scales[t] * weights[t] * self.factors[t][c]).sum::<f64>())
            .collect();
        let measured =
            truth.iter().map(|v| if noisy { v + NOISE * normal.sample(rng) } else { *v }).collect::<Vec<f64>>();
        (measured, truth)
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let rows: usize =
        std::env::args().find_map(|a| a.strip_prefix("rows=").and_then(|v| v.parse().ok())).unwrap_or(64 * 64 * 64);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let model = Model::new(&mut rng);
    let data: Vec<Vec<f64>> = (0..rows).map(|_| model.row(&mut rng, true).0).collect();
    let mean: Vec<f64> = (0..PAIRS).map(|c| data.iter().map(|r| r[c]).sum::<f64>() / rows as f64).collect();
    let centred = Mat::<f64>::from_fn(rows, PAIRS, |r, c| data[r][c] - mean[c]);
    println!("sample matrix: {rows} rows × {PAIRS} pairs (threads: {})", rayon::current_num_threads());

    let mut faer_times = vec![];
    let mut svd = None;
    for _ in 0..3 {
        let start = Instant::now();
        svd = Some(centred.thin_svd().expect("faer SVD"));
        faer_times.push(start.elapsed().as_secs_f64());
    }
    let svd = svd.unwrap();
    let faer_sigma: Vec<f64> = svd.S().column_vector().iter().copied().collect();

    let reference = nalgebra::DMatrix::<f64>::from_fn(rows, PAIRS, |r, c| centred[(r, c)]);
    let start = Instant::now();
    let reference_svd = reference.svd(false, false);
    let nalgebra_time = start.elapsed().as_secs_f64();
    let mut reference_sigma: Vec<f64> = reference_svd.singular_values.iter().copied().collect();
    reference_sigma.sort_by(|a, b| b.total_cmp(a));
    let agreement =
        faer_sigma.iter().zip(&reference_sigma).take(RANK + 2).map(|(a, b)| ((a - b) / b).abs()).fold(0.0, f64::max);
    println!(
        "SVD: faer median {:.3} s (of 3), nalgebra {:.3} s: faer {:.1}× faster; leading singular values agree to {:.1e}",
        median(faer_times.clone()),
        nalgebra_time,
        nalgebra_time / median(faer_times),
        agreement
    );

    // The stage's streamed routes, alternated with faer's SVD of the held matrix in the same run.
    let held = InMemory(&centred);
    let (mut gram_times, mut qr_times, mut svd_times) = (vec![], vec![], vec![]);
    let (mut gram, mut qr) = (None, None);
    for _ in 0..5 {
        let start = Instant::now();
        gram = Some(gram_axes(&held).expect("Gram route"));
        gram_times.push(start.elapsed().as_secs_f64());
        let start = Instant::now();
        qr = Some(streamed_qr_axes(&held).expect("streamed QR"));
        qr_times.push(start.elapsed().as_secs_f64());
        let start = Instant::now();
        let _ = centred.thin_svd().expect("faer SVD");
        svd_times.push(start.elapsed().as_secs_f64());
    }
    let (gram, qr) = (gram.unwrap(), qr.unwrap());
    let largest = reference_sigma[0];
    let worst_above = |sigma: &[f64], floor: f64| {
        sigma
            .iter()
            .zip(&reference_sigma)
            .filter(|(_, r)| **r >= floor * largest)
            .map(|(a, b)| ((a - b) / b).abs())
            .fold(0.0, f64::max)
    };
    let svd_median = median(svd_times);
    println!(
        "streamed PCA (median of 5, alternated with faer's SVD {svd_median:.3} s): Gram {:.3} s ({:.1}× faster), \
         streamed QR {:.3} s ({:.1}×); the stage takes the {} route here (σ_min/σ_max = {:.1e})",
        median(gram_times.clone()),
        svd_median / median(gram_times),
        median(qr_times.clone()),
        svd_median / median(qr_times),
        if gram_is_accurate(&gram.singular_values, PAIRS) { "Gram" } else { "streamed QR" },
        gram.singular_values[PAIRS - 1] / gram.singular_values[0],
    );
    println!(
        "  largest relative σ difference from nalgebra's SVD: Gram {:.1e} (all σ), streamed QR {:.1e} (all σ)",
        worst_above(&gram.singular_values, 0.0),
        worst_above(&qr.singular_values, 0.0),
    );

    // Reconstruction: time and error of Eq. 8 from m pairs with k components.
    let test: Vec<(Vec<f64>, Vec<f64>)> = (0..20_000).map(|_| model.row(&mut rng, true)).collect();
    let v = svd.V();
    println!("\n| k | m | rel. RMSE vs truth | reconstruct (ns/sample) |\n|---|---|---|---|");
    for k in [1, 2, 4, 6, 8, 10] {
        let b = Mat::<f64>::from_fn(PAIRS, k, |r, c| v[(r, c)]);
        let mut counts = vec![k, 5, 10];
        counts.retain(|&m| m >= k);
        counts.dedup();
        for m in counts {
            let chosen = select(&b, &mean, m);
            let p = Mat::<f64>::from_fn(m, k, |j, c| b[(chosen[j], c)]);
            let p_mean: Vec<f64> = chosen.iter().map(|&r| mean[r]).collect();
            let eq8 = LinearReconstruction::new(&b, &mean, &p, &p_mean, Regularization::TruncatedSvd, 1e-3).unwrap();
            let start = Instant::now();
            let (mut error, mut total) = (0.0, 0.0);
            for (measured, truth) in &test {
                let picked: Vec<f64> = chosen.iter().map(|&r| measured[r]).collect();
                let estimate = eq8.apply(&picked);
                for c in 0..PAIRS {
                    error += (estimate[c] - truth[c]).powi(2);
                    total += truth[c] * truth[c];
                }
            }
            let ns = start.elapsed().as_secs_f64() * 1e9 / test.len() as f64;
            println!("| {k} | {m} | {:.2e} | {ns:.0} |", (error / total).sqrt());
        }
    }
}

/// The pairs `select_pairs` (the paper's greedy rule) picks from this basis, as rows of it.
fn select(b: &Mat<f64>, mean: &[f64], m: usize) -> Vec<usize> {
    let pairs = spectra::all_pairs();
    let k = b.ncols();
    let info = PcaInfo {
        pairs: pairs.clone(),
        saturated: false,
        components: k,
        rows: 0,
        material: None,
        leak_coefficient: vec![0.0; PAIRS],
        decomposition: "gram".into(),
        noise_variance: vec![],
        signal_rms: vec![],
        leak_without_diagonal: vec![],
    };
    let basis = Artifact::new("basis")
        .with_npy("mean.npy", &Array::new(vec![PAIRS], mean.to_vec()))
        .with_npy("basis.npy", &Array::new(vec![PAIRS, k], (0..PAIRS * k).map(|i| b[(i / k, i % k)]).collect()))
        .with_json("pca.json", &info);
    let mut inputs = Inputs::default();
    inputs.artifacts.insert("basis".into(), basis);
    let params = SelectParams { pairs: m, ..Default::default() };
    let outputs = SelectPairs::run(&params, &inputs, &TestContext).expect("selection");
    let list: PairList = outputs.artifacts["pairs"].json("pairs.json").unwrap();
    list.pairs.iter().map(|p| pairs.iter().position(|q| q == p).unwrap()).collect()
}
