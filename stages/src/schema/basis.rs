//! `pca.json`: the record beside a PCA basis (mean.npy, basis.npy: pairs × k), written by `pca`,
//! read by `select_pairs` and `reconstruct`.

use crate::acquisition::spectra::Pair;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PcaInfo {
    /// The wavelength pair of each column (and of each row of `basis.npy`).
    pub pairs: Vec<Pair>,
    pub saturated: bool,
    pub components: usize,
    pub rows: usize,
    pub material: Option<String>,
    /// Per pair: the crosstalk leak c left in the samples the basis was computed from (value =
    /// R[o][i] + c·R[i][i]; 0 when calibration removed it), so a reconstruction can tell which
    /// leak its measurements carry beyond the basis's.
    #[serde(default)]
    pub leak_coefficient: Vec<f64>,
    /// How the axes were computed: `"gram"` (eigenvectors of AᵀA) or `"streamed_qr"` (SVD of
    /// the R of a block-wise QR, where the Gram route would lose accuracy).
    #[serde(default)]
    pub decomposition: String,
    /// Per pair: the mean noise variance of one sample, in the space of the basis (sat′(x)²·σ²
    /// for saturated PCA), from the calibrated samples' variance: what a measurement of that
    /// pair adds to a reconstruction's noise.
    #[serde(default)]
    pub noise_variance: Vec<f64>,
    /// Per pair: the RMS of its samples in the space of the basis, the level a per-pair error
    /// (PSNR with the pair's own peak) is relative to.
    #[serde(default)]
    pub signal_rms: Vec<f64>,
    /// Per pair: it leaks and its excitation band has no diagonal pair (see
    /// `CalibrationInfo::leak_without_diagonal`): measured at a sparse angle without the stand-in
    /// diagonal, its leak can be neither removed nor modelled.
    #[serde(default)]
    pub leak_without_diagonal: Vec<bool>,
}
