//! The output, written as it is produced: the dense angles as measured, then every basis pair at
//! each sparse angle as soon as that angle is reconstructed, in the `samples` format of
//! `calibrate`. Nothing of more than one angle is ever held (two when they are small, one written
//! while the next is reconstructed): at paper scale (512² frames, 29 sparse angles) the whole
//! set is over 12 GB.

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

/// Hands each reconstructed angle to the writer, with `beside` on a thread of its own, so that
/// the next angle is reconstructed while this one is written: storing is mostly the kernel's
/// work (filling fresh page-cache pages), which would otherwise stop the solver. A handover
/// waits until the writer has taken the item before, so at most two are held (one with `beside`
/// off); `Handover::recycled` gives back a written item for its buffers to be filled again. The
/// writer's error, if it fails, is the one returned.
pub(super) fn write_beside<W: Send, T: Send, R>(
    writer: W,
    beside: bool,
    append: impl Fn(&mut W, T) -> Result<T, StageError> + Send,
    produce: impl FnOnce(&mut Handover<'_, T>) -> Result<R, StageError>,
) -> Result<(R, W), StageError> {
    let (give_back, written_items) = std::sync::mpsc::channel::<T>();
    if !beside {
        let mut writer = writer;
        let produced = {
            let mut send = |item| append(&mut writer, item).map(|written| drop(give_back.send(written)));
            produce(&mut Handover { send: &mut send, written: written_items })?
        };
        return Ok((produced, writer));
    }
    std::thread::scope(|scope| {
        let (sender, receiver) = std::sync::mpsc::sync_channel::<T>(0);
        let written = scope.spawn(move || {
            let mut writer = writer;
            for item in receiver {
                // The producer may have finished: a written item nobody takes back is dropped.
                let _ = give_back.send(append(&mut writer, item)?);
            }
            Ok::<_, StageError>(writer)
        });
        let produced = {
            // A closed channel means the writer failed: its error is the one returned below.
            let mut send = |item| sender.send(item).map_err(|_| StageError::Failed("the output writer stopped".into()));
            produce(&mut Handover { send: &mut send, written: written_items })
        };
        drop(sender);
        let writer = written.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))?;
        Ok((produced?, writer))
    })
}

/// The producer's end of `write_beside`.
pub(super) struct Handover<'h, T> {
    send: &'h mut dyn FnMut(T) -> Result<(), StageError>,
    written: std::sync::mpsc::Receiver<T>,
}

impl<T> Handover<'_, T> {
    /// Gives `item` to the writer, once it has taken the one before.
    pub fn send(&mut self, item: T) -> Result<(), StageError> {
        (self.send)(item)
    }

    /// An item the writer has finished with, if one is waiting.
    pub fn recycled(&mut self) -> Option<T> {
        self.written.try_recv().ok()
    }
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
        self.value.write(&reconstructed.arrays.value)?;
        self.variance.write(&reconstructed.arrays.variance)?;
        self.valid.write(&reconstructed.arrays.valid)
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

#[cfg(test)]
mod tests {
    use super::write_beside;
    use stage_api::StageError;

    #[test]
    fn items_are_written_in_order_and_come_back_to_be_filled_again() {
        for beside in [true, false] {
            let (recycled, written) = write_beside(
                Vec::new(),
                beside,
                |out: &mut Vec<usize>, item| {
                    out.push(item);
                    Ok(item)
                },
                |handover| {
                    let mut recycled = 0;
                    for item in 0..50 {
                        handover.send(item)?;
                        recycled += handover.recycled().map_or(0, |_| 1);
                    }
                    Ok(recycled)
                },
            )
            .unwrap();
            assert_eq!(written, (0..50).collect::<Vec<_>>());
            // Beside: once a handover returns, the item before it has been written and given
            // back, so every item comes back but at most the last (two in circulation). In line:
            // each comes back at once (one).
            let expected = if beside { 49..=50 } else { 50..=50 };
            assert!(expected.contains(&recycled), "beside {beside}: {recycled} of 50 recycled");
        }
    }

    #[test]
    fn a_failing_writer_stops_the_producer_and_its_error_is_returned() {
        for beside in [true, false] {
            let mut produced = 0;
            let result = write_beside(
                0usize,
                beside,
                |written: &mut usize, item: usize| {
                    if item == 3 {
                        return Err(StageError::Failed("disk full at item 3".into()));
                    }
                    *written += 1;
                    Ok(item)
                },
                |handover| {
                    for item in 0..1000 {
                        handover.send(item)?;
                        produced += 1;
                    }
                    Ok(())
                },
            );
            match result {
                Err(StageError::Failed(message)) => assert_eq!(message, "disk full at item 3"),
                other => panic!("beside {beside}: expected the writer's error, got {other:?}"),
            }
            // Beside, items 0–3 were handed over (the writer took 3 and failed on it) and the
            // handover of 4 found the writer gone; in line, the handover of 3 failed.
            assert_eq!(produced, if beside { 4 } else { 3 }, "beside {beside}");
        }
    }

    #[test]
    fn a_failing_producer_returns_its_own_error_after_the_writer_drains() {
        for beside in [true, false] {
            let result = write_beside(
                Vec::new(),
                beside,
                |out: &mut Vec<usize>, item| {
                    out.push(item);
                    Ok(item)
                },
                |handover| -> Result<(), StageError> {
                    handover.send(1)?;
                    Err(StageError::Cancelled)
                },
            );
            assert!(matches!(result, Err(StageError::Cancelled)), "beside {beside}");
        }
    }
}
