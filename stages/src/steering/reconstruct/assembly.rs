//! The output, written as it is produced: the dense angles as measured, then every basis pair at
//! each sparse angle as soon as that angle is reconstructed, in the `samples` format of
//! `calibrate`. Nothing of more than one angle is ever held: at paper scale (512² frames, 29
//! sparse angles) the whole set is over 12 GB.

use super::inputs::{Basis, Samples};
use super::solver::ReconstructedAngle;
use crate::acquisition::geometry::Setup;
use crate::schema::calibration::CalibrationInfo;
use crate::schema::merge::Setting;
use stage_api::{ArrayView, Artifact, Context, Element, NpyWriter, StageError};

/// Settings copied from a dense input per write (bounded, so its pages can be given back).
const ROWS_PER_COPY: usize = 8;

pub(super) struct SamplesWriter<'s, 'a> {
    basis: &'s Basis,
    dense: &'s Samples<'a>,
    sparse: &'s Samples<'a>,
    value: NpyWriter<f32>,
    variance: NpyWriter<f32>,
    valid: NpyWriter<u8>,
    settings: Vec<Setting>,
    angle_index: Vec<usize>,
}

fn copy_rows<T: Element>(from: &ArrayView<'_, T>, to: &mut NpyWriter<T>) -> Result<(), StageError> {
    let rows = from.shape.first().copied().unwrap_or(0);
    for start in (0..rows).step_by(ROWS_PER_COPY) {
        let end = (start + ROWS_PER_COPY).min(rows);
        to.write(from.rows(start..end))?;
        from.release_rows(start..end);
    }
    Ok(())
}

impl<'s, 'a> SamplesWriter<'s, 'a> {
    /// Starts the output and writes the dense angles into it.
    pub fn create(
        ctx: &dyn Context,
        basis: &'s Basis,
        dense: &'s Samples<'a>,
        sparse: &'s Samples<'a>,
    ) -> Result<SamplesWriter<'s, 'a>, StageError> {
        let Setup { width, height, .. } = dense.info.setup;
        let total = dense.info.settings.len() + sparse.info.angles_deg.len() * basis.pairs.len();
        let shape = [total, height, width];
        let mut writer = SamplesWriter {
            basis,
            dense,
            sparse,
            value: NpyWriter::create(ctx, &shape)?,
            variance: NpyWriter::create(ctx, &shape)?,
            valid: NpyWriter::create(ctx, &shape)?,
            settings: dense.info.settings.clone(),
            angle_index: dense.info.angle_index.clone(),
        };
        copy_rows(&dense.value, &mut writer.value)?;
        copy_rows(&dense.variance, &mut writer.variance)?;
        copy_rows(&dense.valid, &mut writer.valid)?;
        Ok(writer)
    }

    /// Appends sparse angle `a`, every basis pair.
    pub fn append(&mut self, a: usize, reconstructed: &ReconstructedAngle) -> Result<(), StageError> {
        let dense_angles = self.dense.info.angles_deg.len();
        for pair in &self.basis.pairs {
            self.settings.push(Setting {
                angle_deg: reconstructed.summary.angle_deg,
                excitation: pair.excitation,
                emission_nm: pair.emission,
            });
            self.angle_index.push(dense_angles + a);
        }
        self.value.write(&reconstructed.value)?;
        self.variance.write(&reconstructed.variance)?;
        self.valid.write(&reconstructed.valid)
    }

    /// Closes the arrays and writes the directions and `calibration.json`.
    pub fn finish(self, ctx: &dyn Context) -> Result<Artifact, StageError> {
        let (dense, sparse) = (self.dense, self.sparse);
        let added = self.settings.len() - dense.info.settings.len();
        let pad = |v: &[f64]| v.iter().copied().chain(std::iter::repeat_n(0.0, added)).collect::<Vec<f64>>();
        let mut angles_deg = dense.info.angles_deg.clone();
        angles_deg.extend(&sparse.info.angles_deg);
        let Setup { width, height, .. } = dense.info.setup;
        let directions = |d: &ArrayView<'_, f32>, s: &ArrayView<'_, f32>| -> Result<_, StageError> {
            let mut out = NpyWriter::create(ctx, &[angles_deg.len(), height, width, 3])?;
            out.write(d)?;
            out.write(s)?;
            out.finish()
        };
        let (wi, wo) = (directions(&dense.wi, &sparse.wi)?, directions(&dense.wo, &sparse.wo)?);
        let info = CalibrationInfo {
            units: dense.info.units.clone(),
            settings: self.settings,
            angle_index: self.angle_index,
            angles_deg: angles_deg.clone(),
            setup: dense.info.setup,
            material: dense.info.material.clone().or(sparse.info.material.clone()),
            // Reconstructed settings have no calibration scale of their own: 0.
            scale: pad(&dense.info.scale),
            crosstalk_ratio: pad(&dense.info.crosstalk_ratio),
            leak_coefficient: pad(&dense.info.leak_coefficient),
            // The reconstruction models every leak it was told of; the dense settings keep theirs.
            leak_without_diagonal: match dense.info.leak_without_diagonal.as_slice() {
                [] => vec![],
                flags => flags.iter().copied().chain(std::iter::repeat_n(false, added)).collect(),
            },
            acquisition_hours: dense.info.acquisition_hours.zip(sparse.info.acquisition_hours).map(|(a, b)| a + b),
            // Reconstructed settings are R of their own pair in the basis's units.
            rectified: match dense.info.rectified.as_slice() {
                [] => vec![],
                flags => flags.iter().copied().chain(std::iter::repeat_n(false, added)).collect(),
            },
            passband_response: match dense.info.passband_response.as_slice() {
                [] => vec![],
                terms => terms.iter().cloned().chain(std::iter::repeat_n(vec![], added)).collect(),
            },
        };
        Ok(Artifact::new("samples")
            .with_data("value.npy", self.value.finish()?)
            .with_data("variance.npy", self.variance.finish()?)
            .with_data("valid.npy", self.valid.finish()?)
            .with_data("wi.npy", wi)
            .with_data("wo.npy", wo)
            .with_json("calibration.json", &info))
    }
}
