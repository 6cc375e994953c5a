//! `import_reradiation`: reads a measured bispectral reradiation (Donaldson) matrix in the
//! Labsphere BFC-450 text format into an open array artifact, with its noise handled on purpose:
//! entries below the diagonal-in-wavelength (λ_o < λ_i, anti-Stokes) are zero by physics and
//! negative entries are measurement noise.

use crate::acquisition::bfc;
use serde::{Deserialize, Serialize};
use stage_api::npy::Array;
use stage_api::{Artifact, Context, Inputs, Outputs, ParamError, Params, Port, StageError, StageKind};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NegativePolicy {
    /// Set negative entries to zero (they are noise around zero), and report how many there were.
    #[default]
    Clamp,
    /// Keep them: for noise studies.
    Keep,
    /// Fail: for data that should have none.
    Error,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AntiStokesPolicy {
    /// Energy never moves to shorter wavelengths: entries with λ_o < λ_i are set to zero.
    #[default]
    Zero,
    Keep,
}

#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ImportParams {
    /// Which file of a directory input to read; empty when the input is a single file.
    pub member: String,
    pub negative: NegativePolicy,
    pub anti_stokes: AntiStokesPolicy,
}

impl Params for ImportParams {
    fn validate(&self) -> Result<(), ParamError> {
        if self.member.contains("..") {
            return Err(ParamError::new("member", "name a file inside the input directory, without `..`"));
        }
        Ok(())
    }
}

pub struct ImportReradiation;

impl StageKind for ImportReradiation {
    const KIND: &'static str = "import_reradiation";
    const VERSION: u32 = 1;
    const DESCRIPTION: &'static str = "Reads a measured Donaldson matrix (Labsphere BFC-450 text) into matrix.npy.";
    type Params = ImportParams;

    fn inputs() -> Vec<Port> {
        vec![Port::new("source", "file", "a .BFC file, or a directory holding one (see `member`)")]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(
            "reradiation",
            "reradiation",
            "matrix.npy (emission × excitation), emission_nm.npy, excitation_nm.npy, meta.json, matrix.png / .svg (labelled heat map)",
        )]
    }

    fn run(params: &ImportParams, inputs: &Inputs, _ctx: &dyn Context) -> Result<Outputs, StageError> {
        let source = inputs.get("source")?;
        let (name, bytes) = choose_member(source, &params.member)?;
        let text = std::str::from_utf8(bytes).map_err(|_| StageError::Input {
            port: "source".into(),
            message: format!("{name} is not text: expected a BFC-450 matrix file"),
        })?;
        let mut matrix =
            bfc::parse(&name, text).map_err(|e| StageError::Input { port: "source".into(), message: e.to_string() })?;
        let report = clean(&mut matrix, params)?;
        let rows = matrix.emission_nm.len();
        let columns = matrix.excitation_nm.len();
        let figure = matrix_figure(&matrix, &name).map_err(StageError::Failed)?;
        let artifact = Artifact::new("reradiation")
            .with_npy("matrix.npy", &Array::new(vec![rows, columns], matrix.values.clone()))
            .with_npy("emission_nm.npy", &Array::new(vec![rows], matrix.emission_nm.clone()))
            .with_npy("excitation_nm.npy", &Array::new(vec![columns], matrix.excitation_nm.clone()))
            .with_json(
                "meta.json",
                &serde_json::json!({
                    "sample": matrix.sample,
                    "source_file": name,
                    "comments": matrix.comments,
                    "layout": "matrix[row = emission λ_o, column = excitation λ_i], bispectral radiance factor",
                    "negative_policy": params.negative,
                    "anti_stokes_policy": params.anti_stokes,
                }),
            )
            .with_file("matrix.png", figure.png)
            .with_file("matrix.svg", figure.svg.into_bytes());
        let mut outputs = Outputs::default().with("reradiation", artifact);
        for (metric, value) in report.metrics(&matrix) {
            outputs = outputs.metric(metric, value);
        }
        Ok(outputs)
    }
}

/// The matrix as a labelled heat map: excitation across, emission increasing upwards, log scale
/// over four decades.
fn matrix_figure(matrix: &bfc::DonaldsonMatrix, file: &str) -> Result<crate::images::figure::Drawn, String> {
    use crate::images::figure::{self, HeatMap, Matrices, Scale};
    let (rows, columns) = (matrix.emission_nm.len(), matrix.excitation_nm.len());
    let flipped: Vec<f64> =
        (0..rows).rev().flat_map(|r| matrix.values[r * columns..(r + 1) * columns].to_vec()).collect();
    let max = flipped.iter().copied().filter(|v| v.is_finite()).fold(0.0f64, f64::max);
    let every = |count: usize| (count / 6).max(1);
    let x_ticks = (0..columns)
        .step_by(every(columns))
        .map(|c| (c as f64 + 0.5, format!("{}", matrix.excitation_nm[c])))
        .collect();
    let y_ticks = (0..rows)
        .step_by(every(rows))
        .map(|r| ((rows - 1 - r) as f64 + 0.5, format!("{}", matrix.emission_nm[r])))
        .collect();
    figure::matrices(&Matrices {
        title: format!("Donaldson matrix: {}", matrix.sample),
        notes: vec![format!(
            "from {file}; bispectral radiance factor; black: ≤ 0 or more than four decades below the maximum"
        )],
        x_label: "excitation λ_i (nm)".into(),
        y_label: "emission λ_o (nm)".into(),
        x_ticks,
        y_ticks,
        panels: vec![HeatMap {
            title: "measured".into(),
            values: flipped,
            rows,
            columns,
            scale: Scale::Log { max, decades: 4.0 },
            quantity: "radiance factor, log scale".into(),
        }],
        cell: (360.0 / columns.max(rows) as f64).clamp(3.0, 16.0),
    })
}

fn choose_member<'a>(source: &'a Artifact, member: &str) -> Result<(String, &'a [u8]), StageError> {
    let fail = |message: String| StageError::Input { port: "source".into(), message };
    if !member.is_empty() {
        let bytes = source.files.get(member).ok_or_else(|| {
            fail(format!(
                "no file `{member}` in the input; it holds: {}",
                source.files.keys().cloned().collect::<Vec<_>>().join(", ")
            ))
        })?;
        return Ok((member.to_string(), bytes));
    }
    match source.files.len() {
        1 => {
            let (name, bytes) = source.files.iter().next().unwrap();
            Ok((name.clone(), bytes))
        }
        0 => Err(fail("the input holds no file".into())),
        n => Err(fail(format!("the input holds {n} files: set `member` to the one to read"))),
    }
}

/// What cleaning found and changed.
struct CleanReport {
    negative_entries: usize,
    min_value: f64,
    anti_stokes_rms: f64,
}

fn clean(matrix: &mut bfc::DonaldsonMatrix, params: &ImportParams) -> Result<CleanReport, StageError> {
    let columns = matrix.excitation_nm.len();
    let mut report = CleanReport { negative_entries: 0, min_value: f64::INFINITY, anti_stokes_rms: 0.0 };
    let mut anti_stokes = (0.0f64, 0usize);
    for (row, &emission) in matrix.emission_nm.iter().enumerate() {
        for (column, &excitation) in matrix.excitation_nm.iter().enumerate() {
            let value = &mut matrix.values[row * columns + column];
            if emission < excitation {
                anti_stokes = (anti_stokes.0 + *value * *value, anti_stokes.1 + 1);
                if params.anti_stokes == AntiStokesPolicy::Zero {
                    *value = 0.0;
                }
                continue;
            }
            report.min_value = report.min_value.min(*value);
            if *value < 0.0 {
                report.negative_entries += 1;
                match params.negative {
                    NegativePolicy::Clamp => *value = 0.0,
                    NegativePolicy::Keep => {}
                    NegativePolicy::Error => {
                        return Err(StageError::Failed(format!(
                            "entry (λ_o {emission} nm, λ_i {excitation} nm) is negative ({value}); \
                             set `negative = \"clamp\"` to treat negatives as noise"
                        )))
                    }
                }
            }
        }
    }
    report.anti_stokes_rms = if anti_stokes.1 > 0 { (anti_stokes.0 / anti_stokes.1 as f64).sqrt() } else { 0.0 };
    Ok(report)
}

impl CleanReport {
    /// Mean reflectance (the diagonal) and the ratio of fluorescent to reflected energy under an
    /// equal-energy illuminant over the excitation range, after cleaning.
    fn metrics(&self, m: &bfc::DonaldsonMatrix) -> Vec<(&'static str, f64)> {
        let columns = m.excitation_nm.len();
        let (mut diagonal, mut diagonal_count, mut fluorescent) = (0.0, 0usize, 0.0);
        for (row, &emission) in m.emission_nm.iter().enumerate() {
            for (column, &excitation) in m.excitation_nm.iter().enumerate() {
                let value = m.values[row * columns + column];
                if emission == excitation {
                    diagonal += value;
                    diagonal_count += 1;
                } else if emission > excitation {
                    fluorescent += value;
                }
            }
        }
        vec![
            ("negative_entries", self.negative_entries as f64),
            ("min_value", self.min_value),
            ("anti_stokes_rms", self.anti_stokes_rms),
            ("mean_reflectance", diagonal / diagonal_count.max(1) as f64),
            ("fluorescence_ratio", if diagonal > 0.0 { fluorescent / diagonal } else { 0.0 }),
        ]
    }
}
