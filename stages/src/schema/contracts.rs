//! Each artifact type's promise, as the engine checks it before storing an output of that type:
//! the files consumers read, their records parsing as the types above, and the arrays having the
//! element type and the shapes those records imply. Only headers are read, never the data.

use super::{
    angles::AnglePlan, basis::PcaInfo, brrdf::ResampleInfo, calibration::CalibrationInfo, dataset::Manifest,
    merge::MergeInfo,
};
use stage_api::{npy, Artifact, ArtifactSchema, Element};

/// Every domain artifact type that a stage (or a user's program) can produce for another.
pub fn artifact_schemas() -> Vec<ArtifactSchema> {
    vec![
        ArtifactSchema {
            artifact_type: "capture",
            required_files: &["dataset.json"],
            check: check_capture,
            doc: "a dataset directory: dataset.json and the frames it lists (README \"Dataset format\")",
        },
        ArtifactSchema {
            artifact_type: "radiance",
            required_files: &["merge.json", "radiance.npy", "variance.npy", "valid.npy"],
            check: check_radiance,
            doc: "radiance.npy, variance.npy (float32, settings × H × W), valid.npy (uint8), merge.json",
        },
        ArtifactSchema {
            artifact_type: "samples",
            required_files: &["calibration.json", "value.npy", "variance.npy", "valid.npy", "wi.npy", "wo.npy"],
            check: check_samples,
            doc: "value.npy, variance.npy (float32), valid.npy (uint8): settings × H × W; wi.npy, wo.npy \
                  (float32, angles × H × W × 3); calibration.json",
        },
        ArtifactSchema {
            artifact_type: "basis",
            required_files: &["pca.json", "mean.npy", "basis.npy"],
            check: check_basis,
            doc: "mean.npy (float64, pairs), basis.npy (float64, pairs × k), pca.json",
        },
        ArtifactSchema {
            artifact_type: "pairs",
            required_files: &["pairs.json"],
            check: check_pairs,
            doc: "pairs.json: the wavelength pairs to measure",
        },
        ArtifactSchema {
            artifact_type: "angles",
            required_files: &["angles.json"],
            check: check_angles,
            doc: "angles.json: the turntable angles to capture next, and why",
        },
        ArtifactSchema {
            artifact_type: "brrdf",
            required_files: &["resample.json", "brrdf.npy", "mask.npy"],
            check: check_brrdf,
            doc: "brrdf.npy (float32, pairs × n × n × n, sr⁻¹), mask.npy (uint8, same shape), resample.json",
        },
    ]
}

fn record<T: serde::de::DeserializeOwned>(artifact: &Artifact, name: &str) -> Result<T, String> {
    artifact.json(name).map_err(|e| e.to_string())
}

fn shape<T: Element>(artifact: &Artifact, name: &str) -> Result<Vec<usize>, String> {
    let bytes = artifact.file(name).map_err(|e| e.to_string())?;
    npy::header::<T>(bytes).map(|h| h.shape).map_err(|e| format!("file `{name}`: {e}"))
}

fn expect_shape(name: &str, found: &[usize], expected: &[usize], why: &str) -> Result<(), String> {
    if found == expected {
        Ok(())
    } else {
        Err(format!("file `{name}` has shape {found:?}, expected {expected:?} ({why})"))
    }
}

fn check_capture(artifact: &Artifact) -> Result<(), String> {
    let manifest: Manifest = record(artifact, "dataset.json")?;
    match manifest.frames.iter().find(|f| !artifact.files.contains_key(&f.file)) {
        Some(missing) => Err(format!("dataset.json lists frame `{}`, which the artifact does not hold", missing.file)),
        None => Ok(()),
    }
}

/// settings × H × W arrays beside a record listing the settings.
fn check_setting_arrays(artifact: &Artifact, settings: usize, floats: [&str; 2]) -> Result<Vec<usize>, String> {
    let first = shape::<f32>(artifact, floats[0])?;
    if first.len() != 3 || first[0] != settings {
        return Err(format!(
            "file `{}` has shape {first:?}, expected (settings = {settings}, H, W) as the record lists",
            floats[0]
        ));
    }
    expect_shape(floats[1], &shape::<f32>(artifact, floats[1])?, &first, "as the values")?;
    expect_shape("valid.npy", &shape::<u8>(artifact, "valid.npy")?, &first, "as the values")?;
    Ok(first)
}

fn check_radiance(artifact: &Artifact) -> Result<(), String> {
    let info: MergeInfo = record(artifact, "merge.json")?;
    check_setting_arrays(artifact, info.settings.len(), ["radiance.npy", "variance.npy"]).map(|_| ())
}

fn check_samples(artifact: &Artifact) -> Result<(), String> {
    let info: CalibrationInfo = record(artifact, "calibration.json")?;
    let values = check_setting_arrays(artifact, info.settings.len(), ["value.npy", "variance.npy"])?;
    let directions = [info.angles_deg.len(), values[1], values[2], 3];
    for name in ["wi.npy", "wo.npy"] {
        expect_shape(name, &shape::<f32>(artifact, name)?, &directions, "angles × H × W × 3")?;
    }
    if info.angle_index.len() != info.settings.len() || info.angle_index.iter().any(|&a| a >= info.angles_deg.len()) {
        return Err("calibration.json: `angle_index` must give every setting an index into `angles_deg`".into());
    }
    Ok(())
}

fn check_basis(artifact: &Artifact) -> Result<(), String> {
    let info: PcaInfo = record(artifact, "pca.json")?;
    let pairs = info.pairs.len();
    expect_shape("mean.npy", &shape::<f64>(artifact, "mean.npy")?, &[pairs], "one value per pair")?;
    expect_shape("basis.npy", &shape::<f64>(artifact, "basis.npy")?, &[pairs, info.components], "pairs × components")
}

fn check_pairs(artifact: &Artifact) -> Result<(), String> {
    let _: crate::acquisition::capture::PairList = record(artifact, "pairs.json")?;
    Ok(())
}

fn check_angles(artifact: &Artifact) -> Result<(), String> {
    let plan: AnglePlan = record(artifact, "angles.json")?;
    match plan.angles_deg.iter().find(|a| !(0.0..=180.0).contains(*a)) {
        Some(bad) => Err(format!("angles.json: angle {bad}° is outside the turntable's 0–180°")),
        None => Ok(()),
    }
}

fn check_brrdf(artifact: &Artifact) -> Result<(), String> {
    let info: ResampleInfo = record(artifact, "resample.json")?;
    let n = info.bins;
    let expected = [info.pairs.len(), n, n, n];
    expect_shape("brrdf.npy", &shape::<f32>(artifact, "brrdf.npy")?, &expected, "pairs × bins³ as resample.json says")?;
    expect_shape("mask.npy", &shape::<u8>(artifact, "mask.npy")?, &expected, "as brrdf.npy")
}
