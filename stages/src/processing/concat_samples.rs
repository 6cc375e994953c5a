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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acquisition::geometry::Setup;
    use crate::acquisition::spectra::Excitation;
    use crate::schema::merge::Setting;
    use stage_api::npy::Array;

    /// Calibrated samples of 2×2 pixels: one setting per (angle, band), values angle + band/1000.
    fn samples(angles: &[f64], bands: &[f64], hours: Option<f64>) -> Artifact {
        let settings: Vec<(usize, Setting)> = (0..angles.len())
            .flat_map(|a| {
                bands.iter().map(move |&nm| {
                    (a, Setting { angle_deg: angles[a], excitation: Excitation::Band(nm), emission_nm: nm })
                })
            })
            .collect();
        let value: Vec<f32> =
            settings.iter().flat_map(|(_, s)| [(s.angle_deg + s.emission_nm / 1000.0) as f32; 4]).collect();
        let n = value.len();
        let info = CalibrationInfo {
            units: "sr⁻¹".into(),
            settings: settings.iter().map(|(_, s)| s.clone()).collect(),
            angle_index: settings.iter().map(|(a, _)| *a).collect(),
            angles_deg: angles.to_vec(),
            setup: Setup::new(2, 2),
            material: Some("spectralon".into()),
            scale: vec![1.0; settings.len()],
            crosstalk_ratio: vec![],
            leak_coefficient: vec![0.25; settings.len()],
            leak_without_diagonal: vec![],
            rectified: vec![true; settings.len()],
            passband_response: vec![],
            acquisition_hours: hours,
        };
        let directions: Vec<f32> = angles.iter().flat_map(|&a| [a as f32; 12]).collect();
        Artifact::new("samples")
            .with_npy("value.npy", &Array::new(vec![settings.len(), 2, 2], value))
            .with_npy("variance.npy", &Array::new(vec![settings.len(), 2, 2], vec![1e-6f32; n]))
            .with_npy("valid.npy", &Array::new(vec![settings.len(), 2, 2], vec![1u8; n]))
            .with_npy("wi.npy", &Array::new(vec![angles.len(), 2, 2, 3], directions.clone()))
            .with_npy("wo.npy", &Array::new(vec![angles.len(), 2, 2, 3], directions))
            .with_json("calibration.json", &info)
    }

    fn join(parts: Vec<(&str, Artifact)>) -> Result<Outputs, StageError> {
        let mut inputs = Inputs::default();
        for (port, artifact) in parts {
            inputs.artifacts.insert(port.into(), artifact);
        }
        ConcatSamples::run(&ConcatParams {}, &inputs, &stage_api::TestContext)
    }

    #[test]
    fn settings_angles_and_arrays_are_appended_in_input_name_order() {
        let out = join(vec![
            ("b", samples(&[90.0], &[500.0], Some(0.5))),
            ("a", samples(&[10.0, 30.0], &[500.0, 600.0], Some(1.0))),
        ])
        .unwrap();
        let joined = &out.artifacts["samples"];
        let info: CalibrationInfo = joined.json("calibration.json").unwrap();
        assert_eq!(info.angles_deg, vec![10.0, 30.0, 90.0]);
        assert_eq!(info.angle_index, vec![0, 0, 1, 1, 2]);
        assert_eq!(info.acquisition_hours, Some(1.5));
        // Lists one input left short are padded with what an absent entry means.
        assert_eq!(info.crosstalk_ratio, vec![0.0; 5]);
        assert_eq!(info.leak_coefficient, vec![0.25; 5]);
        assert_eq!(info.passband_response.len(), 5);
        let value = joined.npy::<f32>("value.npy").unwrap();
        assert_eq!(value.shape, vec![5, 2, 2]);
        let firsts: Vec<f32> = value.data.chunks(4).map(|c| c[0]).collect();
        assert_eq!(firsts, vec![10.5, 10.6, 30.5, 30.6, 90.5]);
        let wi = joined.npy::<f32>("wi.npy").unwrap();
        assert_eq!((wi.shape.clone(), wi.data[12 * 2]), (vec![3, 2, 2, 3], 90.0));
        assert_eq!(out.metrics["angles"], 3.0);
    }

    #[test]
    fn an_empty_round_adds_nothing_and_unknown_hours_stay_unknown() {
        let out =
            join(vec![("a", samples(&[10.0], &[500.0], Some(1.0))), ("b", samples(&[], &[500.0], None))]).unwrap();
        let info: CalibrationInfo = out.artifacts["samples"].json("calibration.json").unwrap();
        assert_eq!((info.settings.len(), info.angles_deg.len(), info.acquisition_hours), (1, 1, None));
    }

    #[test]
    fn an_angle_twice_another_rig_or_nothing_is_an_error_naming_the_input() {
        let twice = join(vec![("a", samples(&[10.0], &[500.0], None)), ("b", samples(&[10.0], &[600.0], None))]);
        let message = twice.unwrap_err().to_string();
        assert!(message.contains("input `b`") && message.contains("10°"), "{message}");
        let mut other = samples(&[20.0], &[500.0], None);
        let mut info: CalibrationInfo = other.json("calibration.json").unwrap();
        info.setup.focal_px *= 2.0;
        other = other.with_json("calibration.json", &info);
        let rig = join(vec![("a", samples(&[10.0], &[500.0], None)), ("b", other)]).unwrap_err().to_string();
        assert!(rig.contains("input `b`") && rig.contains("camera setup"), "{rig}");
        assert!(join(vec![]).unwrap_err().to_string().contains("nothing to join"));
    }
}
