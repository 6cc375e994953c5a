//! `concat_samples`: joins calibrated samples of the same sample and rig captured in several
//! sessions (e.g. the rounds of an active acquisition, `choose_angles`) into one artifact, in the
//! order of the input names. Arrays are copied one setting (or angle) at a time, never whole;
//! inputs with no settings (a round whose plan chose nothing) add nothing.

use crate::schema::calibration::CalibrationInfo;
use serde::{Deserialize, Serialize};
use stage_api::{
    Artifact, Context, Element, Inputs, NpyWriter, Outputs, ParamError, Params, Port, StageError, StageKind,
};

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConcatParams {}

impl Params for ConcatParams {
    fn validate(&self) -> Result<(), ParamError> {
        Ok(())
    }
}

pub struct ConcatSamples;

impl StageKind for ConcatSamples {
    const KIND: &'static str = "concat_samples";
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str =
        "Joins calibrated samples of one sample from several sessions (inputs named freely, joined in name order).";
    type Params = ConcatParams;
    const OPEN_INPUTS: bool = true;

    fn inputs() -> Vec<Port> {
        vec![]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new("samples", "samples", "the inputs' settings and angles, in input-name order")]
    }

    fn run(_: &ConcatParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        let parts: Vec<(&String, &Artifact, CalibrationInfo)> = inputs
            .artifacts
            .iter()
            .map(|(port, a)| a.json::<CalibrationInfo>("calibration.json").map(|info| (port, a, info)))
            .collect::<Result<_, _>>()?;
        let Some((_, _, first)) = parts.first() else {
            return Err(StageError::Input {
                port: "inputs".into(),
                message: "nothing to join: name two or more calibrated samples in `inputs`".into(),
            });
        };
        let joined = join_records(&parts.iter().map(|(p, _, i)| (p.as_str(), i)).collect::<Vec<_>>(), first)?;
        let (h, w) = (first.setup.height, first.setup.width);
        let per_setting = [joined.settings.len(), h, w];
        let per_angle = [joined.angles_deg.len(), h, w, 3];
        let mut artifact = Artifact::new("samples").with_json("calibration.json", &joined);
        for (name, shape) in [
            ("value.npy", &per_setting[..]),
            ("variance.npy", &per_setting[..]),
            ("wi.npy", &per_angle[..]),
            ("wo.npy", &per_angle[..]),
        ] {
            artifact = artifact.with_data(name, copy_rows::<f32>(ctx, &parts, name, shape)?);
        }
        artifact = artifact.with_data("valid.npy", copy_rows::<u8>(ctx, &parts, "valid.npy", &per_setting)?);
        let outputs = Outputs::default()
            .metric("settings", joined.settings.len() as f64)
            .metric("angles", joined.angles_deg.len() as f64)
            .with("samples", artifact);
        Ok(match joined.acquisition_hours {
            Some(hours) => outputs.metric("acquisition_hours", hours),
            None => outputs,
        })
    }
}

/// The joined record: settings and angles appended, per-setting lists padded to their settings
/// with what an absent entry means (no leak, not rectified, the setting's own pair).
fn join_records(parts: &[(&str, &CalibrationInfo)], first: &CalibrationInfo) -> Result<CalibrationInfo, StageError> {
    let mismatch = |port: &str, what: &str| StageError::Input {
        port: port.into(),
        message: format!("its {what} differs from the first input's: only one sample on one rig can be joined"),
    };
    let mut joined = CalibrationInfo {
        settings: vec![],
        angle_index: vec![],
        angles_deg: vec![],
        scale: vec![],
        crosstalk_ratio: vec![],
        leak_coefficient: vec![],
        leak_without_diagonal: vec![],
        acquisition_hours: Some(0.0),
        rectified: vec![],
        passband_response: vec![],
        ..first.clone()
    };
    for &(port, info) in parts {
        if info.setup != first.setup {
            return Err(mismatch(port, "camera setup (frame size, focal length, distances)"));
        }
        if info.units != first.units || info.material != first.material {
            return Err(mismatch(port, "material or units"));
        }
        if let Some(twice) = info.angles_deg.iter().find(|a| joined.angles_deg.contains(a)) {
            return Err(StageError::Input {
                port: port.into(),
                message: format!("angle {twice}° is already in an earlier input: join each angle once"),
            });
        }
        let n = info.settings.len();
        let offset = joined.angles_deg.len();
        joined.settings.extend(info.settings.iter().cloned());
        joined.angle_index.extend(info.angle_index.iter().map(|a| a + offset));
        joined.angles_deg.extend(&info.angles_deg);
        joined.scale.extend(padded(&info.scale, n, 0.0));
        joined.crosstalk_ratio.extend(padded(&info.crosstalk_ratio, n, 0.0));
        joined.leak_coefficient.extend(padded(&info.leak_coefficient, n, 0.0));
        joined.leak_without_diagonal.extend(padded(&info.leak_without_diagonal, n, false));
        joined.rectified.extend(padded(&info.rectified, n, false));
        joined.passband_response.extend(padded(&info.passband_response, n, vec![]));
        joined.acquisition_hours = joined.acquisition_hours.zip(info.acquisition_hours).map(|(a, b)| a + b);
    }
    Ok(joined)
}

fn padded<T: Clone>(list: &[T], n: usize, absent: T) -> Vec<T> {
    let mut out: Vec<T> = list.iter().take(n).cloned().collect();
    out.resize(n, absent);
    out
}

/// One array of every input, appended along its first axis a row at a time.
fn copy_rows<T: Element>(
    ctx: &dyn Context,
    parts: &[(&String, &Artifact, CalibrationInfo)],
    name: &str,
    shape: &[usize],
) -> Result<stage_api::FileData, StageError> {
    let mut out = NpyWriter::<T>::create(ctx, shape)?;
    for (port, artifact, _) in parts {
        let view = artifact.array::<T>(name)?;
        if view.shape.get(1..) != shape.get(1..) {
            return Err(StageError::Input {
                port: port.to_string(),
                message: format!("{name} has shape {:?}; the first input's rows are {:?}", view.shape, &shape[1..]),
            });
        }
        for row in 0..view.shape[0] {
            out.write(view.rows(row..row + 1))?;
            view.release_rows(row..row + 1);
        }
    }
    out.finish()
}
