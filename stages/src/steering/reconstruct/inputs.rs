//! What `reconstruct` reads: the PCA basis, and calibrated samples (dense, sparse, and the
//! optional dense reference) as views of their arrays.

use crate::acquisition::material_spec;
use crate::acquisition::spectra::{Excitation, Pair};
use crate::schema::basis::PcaInfo;
use crate::schema::calibration::CalibrationInfo;
use crate::steering::pca::{desaturate, desaturate_slope, saturate};
use faer::Mat;
use stage_api::{ArrayView, Artifact, StageError};

/// The PCA basis: mean and B (pairs × k), in the (possibly saturated) space of the decomposition.
#[derive(Clone)]
pub(crate) struct Basis {
    pub pairs: Vec<Pair>,
    pub mean: Vec<f64>,
    pub rows: Vec<f64>,
    /// The same rows as a matrix (n × k), built once for the products B·P⁺.
    pub matrix: Mat<f64>,
    pub k: usize,
    pub saturated: bool,
    pub leak: Vec<f64>,
}

impl Basis {
    pub fn read(artifact: &Artifact) -> Result<Basis, StageError> {
        let info: PcaInfo = artifact.json("pca.json")?;
        let mean = artifact.npy::<f64>("mean.npy")?.data;
        let basis = artifact.npy::<f64>("basis.npy")?;
        let bad = |message: String| StageError::Input { port: "basis".into(), message };
        if basis.shape.len() != 2 || basis.shape[0] != info.pairs.len() || mean.len() != info.pairs.len() {
            return Err(bad(format!(
                "basis.npy {:?} and mean.npy ({}) do not match the {} pairs of pca.json",
                basis.shape,
                mean.len(),
                info.pairs.len()
            )));
        }
        if basis.data.iter().chain(&mean).any(|v| !v.is_finite()) {
            return Err(bad("the basis holds NaN or Inf: recompute the PCA from finite samples".into()));
        }
        let mut leak = info.leak_coefficient.clone();
        leak.resize(info.pairs.len(), 0.0);
        let k = basis.shape[1];
        let matrix = Mat::<f64>::from_fn(info.pairs.len(), k, |r, l| basis.data[r * k + l]);
        Ok(Basis { k, pairs: info.pairs, mean, rows: basis.data, matrix, saturated: info.saturated, leak })
    }

    pub fn row(&self, r: usize) -> &[f64] {
        &self.rows[r * self.k..(r + 1) * self.k]
    }

    pub fn index_of(&self, excitation: Excitation, emission: f64) -> Option<usize> {
        self.pairs.iter().position(|p| p.excitation == excitation && p.emission == emission)
    }

    /// The measurement transform: what the basis lives in.
    pub fn forward(&self, x: f64) -> f64 {
        if self.saturated {
            saturate(x)
        } else {
            x
        }
    }

    pub fn inverse(&self, y: f64) -> f64 {
        if self.saturated {
            desaturate(y)
        } else {
            y
        }
    }

    /// d inverse(y)/dy.
    pub fn inverse_slope(&self, y: f64) -> f64 {
        if self.saturated {
            desaturate_slope(y)
        } else {
            1.0
        }
    }
}

/// Calibrated samples, viewed in place (memory-mapped inputs are read as they are touched).
pub(super) struct Samples<'a> {
    pub info: CalibrationInfo,
    pub value: ArrayView<'a, f32>,
    pub variance: ArrayView<'a, f32>,
    pub valid: ArrayView<'a, u8>,
    pub wi: ArrayView<'a, f32>,
    pub wo: ArrayView<'a, f32>,
    pub pixels: usize,
}

impl<'a> Samples<'a> {
    pub fn read(artifact: &'a Artifact, port: &str) -> Result<Samples<'a>, StageError> {
        let info: CalibrationInfo = artifact.json("calibration.json")?;
        let pixels = info.setup.width * info.setup.height;
        let value = artifact.array::<f32>("value.npy")?;
        let variance = artifact.array::<f32>("variance.npy")?;
        let valid = artifact.array::<u8>("valid.npy")?;
        let wi = artifact.array::<f32>("wi.npy")?;
        let wo = artifact.array::<f32>("wo.npy")?;
        let settings = info.settings.len();
        let directions = info.angles_deg.len() * pixels * 3;
        if [value.len(), variance.len(), valid.len()].iter().any(|&n| n != settings * pixels)
            || wi.len() != directions
            || wo.len() != directions
        {
            return Err(StageError::Input {
                port: port.into(),
                message: "value/variance/valid/wi/wo.npy do not match calibration.json".into(),
            });
        }
        Ok(Samples { info, value, variance, valid, wi, wo, pixels })
    }

    fn direction(data: &[f32], angle: usize, pixels: usize, p: usize) -> [f64; 3] {
        let i = (angle * pixels + p) * 3;
        [data[i] as f64, data[i + 1] as f64, data[i + 2] as f64]
    }

    pub fn wi(&self, angle: usize, p: usize) -> [f64; 3] {
        Samples::direction(&self.wi, angle, self.pixels, p)
    }

    pub fn wo(&self, angle: usize, p: usize) -> [f64; 3] {
        Samples::direction(&self.wo, angle, self.pixels, p)
    }

    /// Gives back the mapped pages of one angle's images and directions once they are read, so
    /// that resident memory does not grow with the number of angles.
    pub fn release_angle(&self, angle: usize) {
        for (s, _) in self.info.angle_index.iter().enumerate().filter(|(_, &a)| a == angle) {
            self.value.release_rows(s..s + 1);
            self.variance.release_rows(s..s + 1);
            self.valid.release_rows(s..s + 1);
        }
        self.wi.release_rows(angle..angle + 1);
        self.wo.release_rows(angle..angle + 1);
    }
}

pub(super) fn check_compatible(dense: &Samples, sparse: &Samples) -> Result<(), StageError> {
    let bad = |message: String| StageError::Input { port: "sparse".into(), message };
    let (d, s) = (&dense.info.setup, &sparse.info.setup);
    if (d.width, d.height) != (s.width, s.height) {
        return Err(bad(format!(
            "frames are {}×{} but the dense capture's are {}×{}: capture both at the same size",
            s.width, s.height, d.width, d.height
        )));
    }
    if let Some(angle) = sparse.info.angles_deg.iter().find(|a| dense.info.angles_deg.contains(a)) {
        return Err(bad(format!(
            "angle {angle}° is both a dense and a sparse angle: leave it out of the sparse capture's `angles_deg`"
        )));
    }
    if let (Some(a), Some(b)) = (&dense.info.material, &sparse.info.material) {
        if a != b {
            let (a, b) = (material_spec::display_name(a), material_spec::display_name(b));
            return Err(bad(format!("the sparse capture is of {b} but the dense one (and the basis) of {a}")));
        }
    }
    Ok(())
}

/// A dense capture at the sparse angles, indexed like the basis.
pub(super) struct Reference<'a> {
    pub samples: Samples<'a>,
    /// Per sparse angle, per basis pair: the reference's setting.
    settings: Vec<Vec<Option<usize>>>,
    /// Per sparse angle: the reference's angle.
    angles: Vec<usize>,
}

impl<'a> Reference<'a> {
    pub fn new(samples: Samples<'a>, basis: &Basis, sparse: &Samples) -> Result<Reference<'a>, StageError> {
        let (mut settings, mut angles) = (vec![], vec![]);
        for &a in &sparse.info.angles_deg {
            let Some(r) = samples.info.angles_deg.iter().position(|&x| x == a) else {
                return Err(StageError::Input {
                    port: "reference".into(),
                    message: format!("the reference lacks the sparse angle {a}°: capture it at every sparse angle"),
                });
            };
            angles.push(r);
            settings.push(
                basis
                    .pairs
                    .iter()
                    .map(|pair| {
                        samples.info.settings.iter().enumerate().position(|(s, x)| {
                            samples.info.angle_index[s] == r
                                && x.excitation == pair.excitation
                                && x.emission_nm == pair.emission
                        })
                    })
                    .collect(),
            );
        }
        if samples.pixels != sparse.pixels {
            return Err(StageError::Input {
                port: "reference".into(),
                message: "the reference's frames differ in size from the sparse capture's".into(),
            });
        }
        Ok(Reference { samples, settings, angles })
    }

    /// See [`Samples::release_angle`]; `angle` is a sparse angle.
    pub fn release_angle(&self, angle: usize) {
        self.samples.release_angle(self.angles[angle]);
    }

    /// The reference's value of every basis pair at pixel p of sparse angle `angle` (NaN where
    /// it has none).
    pub fn values(&self, angle: usize, p: usize) -> Vec<f64> {
        self.settings[angle]
            .iter()
            .map(|s| match s {
                Some(s) if self.samples.valid[s * self.samples.pixels + p] == 1 => {
                    self.samples.value[s * self.samples.pixels + p] as f64
                }
                _ => f64::NAN,
            })
            .collect()
    }
}
