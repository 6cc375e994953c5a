//! Materials described in files: the TOML format of the layered model (README "Materials from
//! files"), its validation, and the built-in library, which is the same format shipped in
//! `stages/data/materials/` (one path for every material: a built-in is a file the project ships).
//!
//! ```toml
//! name = "my_paint"
//! description = "fluorescent orange, coated"
//! coat = { ior = 1.5, alpha = 0.03 }                # optional: GGX clear coat
//! [base]
//! lobe = "lambert"                                  # or "face_on"
//! reflectance = { sum = [{ constant = 0.04 }, { step = { edge_nm = 572, width_nm = 10, scale = 0.86 } }] }
//! [base.fluorophore]                                # optional
//! absorption = { gaussian = { peak_nm = 490, fwhm_nm = 80, scale = 0.85 } }
//! emission = { csv = "emission.csv" }               # any shape; normalised to unit area
//! quantum_yield = 0.75
//! anisotropy = 0.15
//! ```
//!
//! or, measured: `[base] donaldson = "SAMPLE.BFC"` (a BFC-450 matrix beside the file). A
//! spectrum is a `constant`, `gaussian`, `skewed_gaussian`, `step`, `table = [[nm, value], …]`,
//! `csv = "file.csv"` (two columns, nm and value, `#` comments and a header allowed), or a `sum`
//! of spectra.

use super::bfc;
use super::materials::{self, Coat, DiffuseLobe, Layer, Material, Speckles};
use super::spectra::{self, Spectrum};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MaterialSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub coat: Option<CoatSpec>,
    pub base: LayerSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speckles: Option<SpeckleSpec>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CoatSpec {
    pub ior: f64,
    /// GGX α (the square of the perceptual roughness).
    pub alpha: f64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LobeSpec {
    #[default]
    Lambert,
    FaceOn,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayerSpec {
    #[serde(default)]
    pub lobe: LobeSpec,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub reflectance: Option<SpectrumSpec>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fluorophore: Option<FluorophoreSpec>,
    /// A measured Donaldson matrix: a BFC-450 file beside the material file (or, once read, its
    /// content inline, so that a record of the material is self-contained).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub donaldson: Option<DonaldsonSpec>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum DonaldsonSpec {
    File(String),
    Inline { file: String, text: String },
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FluorophoreSpec {
    /// A(λ), the fraction absorbed (0–1).
    pub absorption: SpectrumSpec,
    /// The photon emission spectrum's shape (normalised to unit area).
    pub emission: SpectrumSpec,
    pub quantum_yield: f64,
    /// β of the emission's angular profile (1 + β cosθ_o)/(1 + 2β/3).
    #[serde(default)]
    pub anisotropy: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SpeckleSpec {
    pub coverage: f64,
    pub cell_deg: f64,
    pub layer: LayerSpec,
}

fn one() -> f64 {
    1.0
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
pub enum SpectrumSpec {
    Constant(f64),
    Gaussian {
        peak_nm: f64,
        fwhm_nm: f64,
        #[serde(default = "one")]
        scale: f64,
    },
    /// Narrower below the peak (0.8 × FWHM) than above (1.2 ×): an emission band's shape.
    SkewedGaussian {
        peak_nm: f64,
        fwhm_nm: f64,
        #[serde(default = "one")]
        scale: f64,
    },
    /// A logistic edge: scale / (1 + exp(−(λ − edge)/width)).
    Step {
        edge_nm: f64,
        width_nm: f64,
        #[serde(default = "one")]
        scale: f64,
    },
    /// (nm, value) points, ascending, linearly interpolated and held constant past the ends.
    Table(Vec<[f64; 2]>),
    Csv(String),
    Sum(Vec<SpectrumSpec>),
}

fn gaussian(nm: f64, centre: f64, fwhm: f64) -> f64 {
    let sigma = fwhm / 2.354_820_045;
    (-0.5 * ((nm - centre) / sigma).powi(2)).exp()
}

fn step(nm: f64, edge: f64, width: f64) -> f64 {
    1.0 / (1.0 + (-(nm - edge) / width).exp())
}

/// Linear interpolation through ascending (nm, value) points, held constant past the ends.
pub fn interpolate(points: &[[f64; 2]], x: f64) -> f64 {
    let (first, last) = (points[0], points[points.len() - 1]);
    if x <= first[0] {
        return first[1];
    }
    if x >= last[0] {
        return last[1];
    }
    let k = points.partition_point(|p| p[0] <= x).clamp(1, points.len() - 1);
    let (a, b) = (points[k - 1], points[k]);
    let f = (x - a[0]) / (b[0] - a[0]);
    a[1] * (1.0 - f) + b[1] * f
}

impl SpectrumSpec {
    /// The value at `nm`. The arithmetic is the closed forms' (scale × shape, sums in order from
    /// 0), so a built-in evaluates exactly as the code it replaced.
    pub fn at(&self, nm: f64) -> f64 {
        match self {
            SpectrumSpec::Constant(value) => *value,
            SpectrumSpec::Gaussian { peak_nm, fwhm_nm, scale } => scale * gaussian(nm, *peak_nm, *fwhm_nm),
            SpectrumSpec::SkewedGaussian { peak_nm, fwhm_nm, scale } => {
                let width = if nm < *peak_nm { fwhm_nm * 0.8 } else { fwhm_nm * 1.2 };
                scale * gaussian(nm, *peak_nm, width)
            }
            SpectrumSpec::Step { edge_nm, width_nm, scale } => scale * step(nm, *edge_nm, *width_nm),
            SpectrumSpec::Table(points) => interpolate(points, nm),
            SpectrumSpec::Csv(file) => unreachable!("csv `{file}` is read into a table when the material is loaded"),
            SpectrumSpec::Sum(terms) => terms.iter().fold(0.0, |sum, t| sum + t.at(nm)),
        }
    }

    pub fn sampled(&self) -> Spectrum {
        Spectrum::from_fn(|nm| self.at(nm))
    }

    /// Reads `csv` files into tables and checks tables, so the spectrum stands alone.
    fn resolve(&mut self, files: &dyn Fn(&str) -> Result<String, String>, what: &str) -> Result<(), String> {
        match self {
            SpectrumSpec::Csv(file) => {
                let text = files(file)?;
                *self = SpectrumSpec::Table(parse_csv(file, &text)?);
                self.resolve(files, what)
            }
            SpectrumSpec::Table(points) => {
                if points.len() < 2 {
                    return Err(format!("{what}: a table needs at least two (nm, value) points"));
                }
                if let Some(w) = points.windows(2).find(|w| !(w[1][0] > w[0][0])) {
                    return Err(format!("{what}: wavelengths must ascend ({} nm then {} nm)", w[0][0], w[1][0]));
                }
                if let Some(p) = points.iter().find(|p| !p[0].is_finite() || !p[1].is_finite()) {
                    return Err(format!("{what}: ({}, {}) is not a finite point", p[0], p[1]));
                }
                Ok(())
            }
            SpectrumSpec::Sum(terms) => terms.iter_mut().try_for_each(|t| t.resolve(files, what)),
            _ => Ok(()),
        }
    }
}

/// Two columns, nm and value; blank lines, `#` comments and one non-numeric header line allowed.
fn parse_csv(file: &str, text: &str) -> Result<Vec<[f64; 2]>, String> {
    let mut points = vec![];
    for (number, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let fields: Vec<&str> = line.split([',', ';', '\t', ' ']).filter(|f| !f.is_empty()).collect();
        let parsed: Option<Vec<f64>> = fields.iter().map(|f| f.parse().ok()).collect();
        match parsed {
            Some(values) if values.len() == 2 => points.push([values[0], values[1]]),
            None if points.is_empty() && number == 0 => {} // a header
            _ => return Err(format!("{file}, line {}: expected two numbers (nm, value), found `{line}`", number + 1)),
        }
    }
    Ok(points)
}

/// What a material file names relative to itself, by path.
pub type FileLookup<'a> = &'a dyn Fn(&str) -> Result<String, String>;

impl MaterialSpec {
    pub fn parse(file: &str, text: &str) -> Result<MaterialSpec, String> {
        toml::from_str(text).map_err(|e| format!("{file}: {}", e.to_string().trim()))
    }

    /// Reads every file the material refers to (CSV spectra, a BFC matrix) into the spec.
    pub fn resolve(&mut self, files: FileLookup) -> Result<(), String> {
        resolve_layer(&mut self.base, files, "base")?;
        if let Some(s) = &mut self.speckles {
            resolve_layer(&mut s.layer, files, "speckles.layer")?;
        }
        Ok(())
    }
}

fn resolve_layer(layer: &mut LayerSpec, files: FileLookup, at: &str) -> Result<(), String> {
    if let Some(r) = &mut layer.reflectance {
        r.resolve(files, &format!("{at}.reflectance"))?;
    }
    if let Some(f) = &mut layer.fluorophore {
        f.absorption.resolve(files, &format!("{at}.fluorophore.absorption"))?;
        f.emission.resolve(files, &format!("{at}.fluorophore.emission"))?;
    }
    if let Some(DonaldsonSpec::File(file)) = &layer.donaldson {
        let text = files(file)?;
        layer.donaldson = Some(DonaldsonSpec::Inline { file: file.clone(), text });
    }
    Ok(())
}

/// Anti-Stokes entries of a measured matrix up to this are noise (the shipped files: ≤ 0.066);
/// above it, the file claims emission at a shorter wavelength than the excitation.
const ANTI_STOKES_NOISE: f64 = 0.1;
/// Reflectance + absorption, or a measured column's total, may exceed 1 by this (measurement noise).
const ENERGY_TOLERANCE: f64 = 0.02;

/// Builds the model, checking what physics requires; errors name the place, wavelength and value.
pub fn build(spec: &MaterialSpec) -> Result<Material, String> {
    if spec.name.trim().is_empty() {
        return Err("`name` is empty: give the material a name".into());
    }
    let coat = match spec.coat {
        Some(c) if !(c.ior > 1.0 && c.ior < 4.0) => {
            return Err(format!("coat.ior = {}: a coat's index is between 1 and 4", c.ior))
        }
        Some(c) if !(c.alpha > 0.0 && c.alpha <= 1.0) => {
            return Err(format!("coat.alpha = {}: GGX α is in (0, 1]", c.alpha))
        }
        Some(c) => Some(Coat { ior: c.ior, alpha: c.alpha }),
        None => None,
    };
    let base = build_layer(&spec.base, "base")?;
    let speckles = match &spec.speckles {
        Some(s) if !(0.0..=1.0).contains(&s.coverage) => {
            return Err(format!("speckles.coverage = {}: a fraction of the surface, 0–1", s.coverage))
        }
        Some(s) if !(s.cell_deg > 0.0 && s.cell_deg <= 90.0) => {
            return Err(format!("speckles.cell_deg = {}: degrees in (0, 90]", s.cell_deg))
        }
        Some(s) => Some(Speckles {
            layer: build_layer(&s.layer, "speckles.layer")?,
            coverage: s.coverage,
            cell_deg: s.cell_deg,
        }),
        None => None,
    };
    Ok(Material { name: spec.name.clone(), description: spec.description.clone(), coat, base, speckles })
}

fn check_range(spectrum: &Spectrum, what: &str) -> Result<(), String> {
    for (i, &v) in spectrum.0.iter().enumerate() {
        if !(-1e-12..=1.0 + 1e-12).contains(&v) || !v.is_finite() {
            return Err(format!("{what} is {v} at {} nm: it is a fraction, 0–1", spectra::grid_wavelength(i)));
        }
    }
    Ok(())
}

fn build_layer(spec: &LayerSpec, at: &str) -> Result<Layer, String> {
    let lobe = match spec.lobe {
        LobeSpec::Lambert => DiffuseLobe::Lambert,
        LobeSpec::FaceOn => DiffuseLobe::FaceOn,
    };
    match (&spec.donaldson, &spec.reflectance, &spec.fluorophore) {
        (Some(d), None, None) => {
            let (file, text) = match d {
                DonaldsonSpec::Inline { file, text } => (file.as_str(), text.as_str()),
                DonaldsonSpec::File(file) => return Err(format!("{at}.donaldson: `{file}` was not read")),
            };
            let matrix = bfc::parse(file, text).map_err(|e| e.to_string())?;
            check_donaldson(&matrix, file)?;
            Ok(Layer { lobe, ..materials::layer_from_donaldson(&matrix) })
        }
        (Some(_), _, _) => Err(format!(
            "{at}: a measured `donaldson` matrix gives the reflectance and the fluorescence; remove `reflectance` and `fluorophore`"
        )),
        (None, None, _) => Err(format!("{at}: give a `reflectance` spectrum (or a measured `donaldson` matrix)")),
        (None, Some(reflectance), None) => {
            let diffuse = reflectance.sampled();
            check_range(&diffuse, &format!("{at}.reflectance"))?;
            Ok(materials::plain_layer(diffuse, lobe))
        }
        (None, Some(reflectance), Some(f)) => {
            let diffuse = reflectance.sampled();
            check_range(&diffuse, &format!("{at}.reflectance"))?;
            let fluorophore = fluorophore(f, at)?;
            // The worst wavelength is the one to name.
            let worst = diffuse.0.iter().zip(&fluorophore.absorption.0).enumerate().max_by(|x, y| (x.1 .0 + x.1 .1).total_cmp(&(y.1 .0 + y.1 .1)));
            if let Some((i, (r, a))) = worst {
                if r + a > 1.0 + ENERGY_TOLERANCE {
                    return Err(format!(
                        "{at}: reflectance {r:.3} + absorption {a:.3} = {:.3} at {} nm exceeds 1: a surface cannot \
                         return more light than it receives",
                        r + a,
                        spectra::grid_wavelength(i)
                    ));
                }
            }
            Ok(materials::fluorescent_layer(diffuse, fluorophore, f.anisotropy, lobe))
        }
    }
}

fn fluorophore(f: &FluorophoreSpec, at: &str) -> Result<materials::Fluorophore, String> {
    let absorption = f.absorption.sampled();
    check_range(&absorption, &format!("{at}.fluorophore.absorption"))?;
    if !(0.0..=1.0).contains(&f.quantum_yield) {
        return Err(format!(
            "{at}.fluorophore.quantum_yield = {}: photons out per photon absorbed, 0–1",
            f.quantum_yield
        ));
    }
    if !(f.anisotropy >= 0.0 && f.anisotropy.is_finite()) {
        return Err(format!("{at}.fluorophore.anisotropy = {}: β ≥ 0", f.anisotropy));
    }
    let emission = f.emission.sampled();
    if let Some((i, v)) = emission.0.iter().enumerate().find(|(_, v)| !(**v >= 0.0) || !v.is_finite()) {
        return Err(format!(
            "{at}.fluorophore.emission is {v} at {} nm: an emission spectrum is ≥ 0",
            spectra::grid_wavelength(i)
        ));
    }
    let area = emission.integral();
    if !(area > 0.0) {
        return Err(format!("{at}.fluorophore.emission is zero everywhere between 340 and 800 nm"));
    }
    // Stokes: a fluorophore re-emits at longer wavelengths than it absorbs.
    let centroid = |s: &Spectrum| {
        let total: f64 = s.0.iter().sum();
        s.0.iter().enumerate().map(|(i, v)| spectra::grid_wavelength(i) * v).sum::<f64>() / total
    };
    let absorbed_peak =
        absorption.0.iter().enumerate().max_by(|a, b| a.1.total_cmp(b.1)).map(|(i, _)| spectra::grid_wavelength(i));
    if let Some(peak) = absorbed_peak.filter(|_| absorption.0.iter().any(|&a| a > 0.0)) {
        let emitted = centroid(&emission);
        if emitted <= peak {
            return Err(format!(
                "{at}.fluorophore: the emission is centred at {emitted:.0} nm, below the absorption peak at {peak:.0} nm; \
                 a fluorophore emits at longer wavelengths than it absorbs (Stokes shift): check the two spectra"
            ));
        }
    }
    Ok(materials::Fluorophore {
        absorption,
        emission: Spectrum(emission.0.into_iter().map(|v| v / area).collect()),
        quantum_yield: f.quantum_yield,
    })
}

fn check_donaldson(m: &bfc::DonaldsonMatrix, file: &str) -> Result<(), String> {
    let mut column_sums = vec![0.0; m.excitation_nm.len()];
    for (r, &lo) in m.emission_nm.iter().enumerate() {
        for (c, &li) in m.excitation_nm.iter().enumerate() {
            let v = m.get(r, c);
            if lo < li && v > ANTI_STOKES_NOISE {
                return Err(format!(
                    "{file}: D(λo = {lo} nm, λi = {li} nm) = {v}: emission below the excitation wavelength \
                     (anti-Stokes) above the noise level {ANTI_STOKES_NOISE}; check the matrix's orientation (rows are emission)"
                ));
            }
            if lo >= li {
                column_sums[c] += v.max(0.0);
            }
        }
    }
    for (c, &sum) in column_sums.iter().enumerate() {
        if sum > 1.0 + ENERGY_TOLERANCE {
            return Err(format!(
                "{file}: the column λi = {} nm sums to {sum:.3} > 1: it returns more light than it receives",
                m.excitation_nm[c]
            ));
        }
    }
    Ok(())
}

/// The shipped library: `stages/data/materials/NAME.toml`, and the matrices they name.
const LIBRARY_FILES: [(&str, &str); 17] = [
    ("fluorescent_yellow", include_str!("../../data/materials/fluorescent_yellow.toml")),
    ("large_stokes_red", include_str!("../../data/materials/large_stokes_red.toml")),
    ("fluorescent_red", include_str!("../../data/materials/fluorescent_red.toml")),
    ("fluorescent_green", include_str!("../../data/materials/fluorescent_green.toml")),
    ("fluorescent_orange", include_str!("../../data/materials/fluorescent_orange.toml")),
    ("fluorescent_pink", include_str!("../../data/materials/fluorescent_pink.toml")),
    ("dull_red", include_str!("../../data/materials/dull_red.toml")),
    ("white_paper", include_str!("../../data/materials/white_paper.toml")),
    ("white_cloth", include_str!("../../data/materials/white_cloth.toml")),
    ("speckled", include_str!("../../data/materials/speckled.toml")),
    ("glossy_blue", include_str!("../../data/materials/glossy_blue.toml")),
    ("spectralon", include_str!("../../data/materials/spectralon.toml")),
    ("measured_textile_yellow", include_str!("../../data/materials/measured_textile_yellow.toml")),
    ("measured_fluorescent_green", include_str!("../../data/materials/measured_fluorescent_green.toml")),
    ("measured_pigment_cerise", include_str!("../../data/materials/measured_pigment_cerise.toml")),
    (
        "measured_brightened_plastic_ciba12",
        include_str!("../../data/materials/measured_brightened_plastic_ciba12.toml"),
    ),
    (
        "measured_brightened_plastic_ciplaw10",
        include_str!("../../data/materials/measured_brightened_plastic_ciplaw10.toml"),
    ),
];

const LIBRARY_MATRICES: [(&str, &str); 5] = [
    ("../reradiation/TEXTYELL.BFC", include_str!("../../data/reradiation/TEXTYELL.BFC")),
    ("../reradiation/POLGREE.BFC", include_str!("../../data/reradiation/POLGREE.BFC")),
    ("../reradiation/HERPICER.BFC", include_str!("../../data/reradiation/HERPICER.BFC")),
    ("../reradiation/CIBA12.BFC", include_str!("../../data/reradiation/CIBA12.BFC")),
    ("../reradiation/CIPLAW10.BFC", include_str!("../../data/reradiation/CIPLAW10.BFC")),
];

pub fn library_names() -> impl Iterator<Item = &'static str> {
    LIBRARY_FILES.iter().map(|(name, _)| *name)
}

/// A built-in's spec, its files read.
pub fn library_spec(name: &str) -> Option<MaterialSpec> {
    let (_, text) = LIBRARY_FILES.iter().find(|(n, _)| *n == name)?;
    let file = format!("stages/data/materials/{name}.toml");
    let mut spec = MaterialSpec::parse(&file, text).expect("the shipped material files parse");
    let lookup = |path: &str| {
        LIBRARY_MATRICES
            .iter()
            .find(|(p, _)| *p == path)
            .map(|(_, t)| t.to_string())
            .ok_or_else(|| format!("{path} is not shipped"))
    };
    spec.resolve(&lookup).expect("the shipped material files name shipped matrices");
    Some(spec)
}

/// A user's material file (`file`, read through `files`), resolved and checked. A file that
/// takes a built-in's name must be that built-in: downstream stages know a material by name.
pub fn load_file(file: &str, files: FileLookup) -> Result<(MaterialSpec, Material), String> {
    let text = files(file)?;
    let mut spec = MaterialSpec::parse(file, &text)?;
    spec.resolve(files).map_err(|e| format!("{file}: {e}"))?;
    let material = build(&spec).map_err(|e| format!("{file}: {e}"))?;
    if let Some(builtin) = library_spec(&spec.name) {
        if builtin != spec {
            return Err(format!(
                "{file}: `name = \"{}\"` is a built-in material with other values; give your material its own name",
                spec.name
            ));
        }
    }
    Ok((spec, material))
}

/// The value of a `material` parameter that takes the material from the stage's `material` input.
pub const FROM_INPUT: &str = "input";

/// The material a `file` input holds: its one `.toml` file, with the CSV and BFC files it names
/// beside it (a directory input), read and checked.
pub fn from_input(artifact: &stage_api::Artifact) -> Result<(MaterialSpec, Material), String> {
    let tomls: Vec<&String> = artifact.files.keys().filter(|n| n.ends_with(".toml")).collect();
    let file = match tomls.as_slice() {
        [one] => one.to_string(),
        [] => return Err("the material input holds no `.toml` file: point its `file` stage at a material file".into()),
        many => {
            let names: Vec<&str> = many.iter().map(|s| s.as_str()).collect();
            return Err(format!("the material input holds several `.toml` files ({}): give it one", names.join(", ")));
        }
    };
    load_file(&file, &artifact_lookup(artifact))
}

/// How records name a material: a built-in by its name, any other by its whole (resolved) spec,
/// so that a stage reading the record can rebuild the material it was measured from.
pub fn identity(spec: &MaterialSpec) -> String {
    if library_spec(&spec.name).as_ref() == Some(spec) {
        spec.name.clone()
    } else {
        format!("{DEFINITION_PREFIX}{}", serde_json::to_string(spec).expect("specs serialize"))
    }
}

pub const DEFINITION_PREFIX: &str = "definition:";

/// The material a record names (see [`identity`]).
pub fn resolve(identity: &str) -> Option<Material> {
    match identity.strip_prefix(DEFINITION_PREFIX) {
        Some(json) => build(&serde_json::from_str(json).ok()?).ok(),
        None => build(&library_spec(identity)?).ok(),
    }
}

/// A short name for messages and tables (a definition's `name`).
pub fn display_name(identity: &str) -> String {
    match identity.strip_prefix(DEFINITION_PREFIX) {
        Some(json) => {
            serde_json::from_str::<MaterialSpec>(json).map(|s| format!("{} (from a file)", s.name)).unwrap_or_default()
        }
        None => identity.to_string(),
    }
}

/// Files of an artifact by name, as text (a `file` stage's output), read in place.
pub fn artifact_lookup(artifact: &stage_api::Artifact) -> impl Fn(&str) -> Result<String, String> + '_ {
    move |name: &str| {
        let bytes = artifact.file(name.trim_start_matches("./")).map_err(|_| {
            format!(
                "`{name}` is not among the material input's files ({})",
                artifact.files.keys().cloned().collect::<Vec<_>>().join(", ")
            )
        })?;
        std::str::from_utf8(bytes).map(str::to_string).map_err(|_| format!("{name} is not UTF-8 text"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layer_digest(h: &mut blake3::Hasher, l: &Layer) {
        l.diffuse.0.iter().for_each(|v| {
            h.update(&v.to_le_bytes());
        });
        if let Some(kernel) = &l.fluorescence {
            kernel.iter().for_each(|v| {
                h.update(&v.to_le_bytes());
            });
        }
        h.update(&l.emission_anisotropy.to_le_bytes());
        h.update(&[matches!(l.lobe, DiffuseLobe::Lambert) as u8]);
    }

    /// The shipped files give the values of the Rust code they replaced, bit for bit: digests of
    /// every sampled spectrum, kernel and coat, recorded from that code (commit 7c1f… and before).
    #[test]
    fn library_files_reproduce_the_closed_forms_they_replaced() {
        const RECORDED: [(&str, &str); 17] = [
            ("fluorescent_yellow", "f5719bd78e9bb1d5"),
            ("large_stokes_red", "59842d32be088bda"),
            ("fluorescent_red", "39e839a9aed35146"),
            ("fluorescent_green", "bd215a531e5e0df0"),
            ("fluorescent_orange", "0076ec7c4b2581b5"),
            ("fluorescent_pink", "f03db6137e2d3e32"),
            ("dull_red", "855a6113e9e3a8d8"),
            ("white_paper", "e10543f416e66891"),
            ("white_cloth", "6f81abf0fed4671e"),
            ("speckled", "74ced68a2f6a0a87"),
            ("glossy_blue", "604ef2f9dc8a4a40"),
            ("spectralon", "ee838dc4d27d6e91"),
            ("measured_textile_yellow", "02f836dd10f9f69f"),
            ("measured_fluorescent_green", "9e3fb7894b03e13a"),
            ("measured_pigment_cerise", "5c905455e39c4bd4"),
            ("measured_brightened_plastic_ciba12", "48e985ae91040518"),
            ("measured_brightened_plastic_ciplaw10", "f59c2182eb538f70"),
        ];
        for (name, expected) in RECORDED {
            let m = materials::by_name(name).unwrap();
            let mut h = blake3::Hasher::new();
            layer_digest(&mut h, &m.base);
            if let Some(c) = m.coat {
                h.update(&c.ior.to_le_bytes());
                h.update(&c.alpha.to_le_bytes());
            }
            if let Some(s) = &m.speckles {
                layer_digest(&mut h, &s.layer);
                h.update(&s.coverage.to_le_bytes());
                h.update(&s.cell_deg.to_le_bytes());
            }
            assert_eq!(&h.finalize().to_hex()[..16], expected, "{name}");
        }
        assert_eq!(library_names().collect::<Vec<_>>(), materials::LIBRARY.to_vec());
    }

    fn lookup(files: &'static [(&'static str, &'static str)]) -> impl Fn(&str) -> Result<String, String> {
        move |name: &str| files.iter().find(|(n, _)| *n == name).map(|(_, t)| t.to_string()).ok_or(format!("no {name}"))
    }

    #[test]
    fn a_copy_of_a_builtin_is_that_builtin_and_an_edited_copy_under_its_name_is_refused() {
        static COPY: [(&str, &str); 1] = [("m.toml", include_str!("../../data/materials/fluorescent_yellow.toml"))];
        let (spec, _) = load_file("m.toml", &lookup(&COPY)).unwrap();
        assert_eq!(identity(&spec), "fluorescent_yellow");
        static EDITED: [(&str, &str); 1] =
            [("m.toml", "name = \"fluorescent_yellow\"\n[base]\nreflectance = { constant = 0.5 }\n")];
        let e = load_file("m.toml", &lookup(&EDITED)).unwrap_err();
        assert!(e.contains("is a built-in material with other values"), "{e}");
    }

    #[test]
    fn a_file_material_with_csv_spectra_is_recorded_by_its_whole_definition() {
        static FILES: [(&str, &str); 3] = [
            ("paint.toml", "name = \"my_paint\"\n[base]\nreflectance = { csv = \"r.csv\" }\n[base.fluorophore]\nabsorption = { gaussian = { peak_nm = 450.0, fwhm_nm = 60.0, scale = 0.5 } }\nemission = { csv = \"e.csv\" }\nquantum_yield = 0.6\n"),
            ("r.csv", "nm,value\n380,0.05\n500,0.05\n520,0.8\n780,0.8\n"),
            ("e.csv", "# emission\n480 0\n530 1\n600 0\n"),
        ];
        let (spec, material) = load_file("paint.toml", &lookup(&FILES)).unwrap();
        // Independent arithmetic: halfway between the 500 and 520 nm points.
        assert!((material.base.diffuse.at(510.0) - 0.425).abs() < 1e-12);
        let id = identity(&spec);
        assert!(id.starts_with(DEFINITION_PREFIX));
        let again = resolve(&id).unwrap();
        assert_eq!(again.base.diffuse.0, material.base.diffuse.0);
        assert_eq!(again.base.fluorescence, material.base.fluorescence);
        assert_eq!(display_name(&id), "my_paint (from a file)");
    }

    fn error_of(text: &'static str) -> String {
        let files: &'static [(&'static str, &'static str)] = Box::leak(Box::new([("m.toml", text)]));
        load_file("m.toml", &lookup(files)).unwrap_err()
    }

    #[test]
    fn physically_impossible_materials_are_errors_naming_the_wavelength_and_value() {
        let e = error_of("name = \"x\"\n[base]\nreflectance = { constant = 0.7 }\n[base.fluorophore]\nabsorption = { gaussian = { peak_nm = 450.0, fwhm_nm = 60.0, scale = 0.6 } }\nemission = { gaussian = { peak_nm = 550.0, fwhm_nm = 40.0 } }\nquantum_yield = 0.8\n");
        assert!(e.contains("reflectance 0.700 + absorption 0.600 = 1.300 at 450 nm exceeds 1"), "{e}");
        let e = error_of("name = \"x\"\n[base]\nreflectance = { constant = 0.1 }\n[base.fluorophore]\nabsorption = { gaussian = { peak_nm = 550.0, fwhm_nm = 40.0, scale = 0.5 } }\nemission = { gaussian = { peak_nm = 450.0, fwhm_nm = 40.0 } }\nquantum_yield = 0.8\n");
        assert!(e.contains("emission is centred at 450 nm, below the absorption peak at 550 nm"), "{e}");
        let e = error_of("name = \"x\"\n[base]\nreflectance = { constant = 1.2 }\n");
        assert!(e.contains("base.reflectance is 1.2 at 340 nm"), "{e}");
        let e = error_of("name = \"x\"\n[base]\nreflectance = { constant = 0.1 }\n[base.fluorophore]\nabsorption = { constant = 0.1 }\nemission = { gaussian = { peak_nm = 600.0, fwhm_nm = 40.0 } }\nquantum_yield = 1.5\n");
        assert!(e.contains("quantum_yield = 1.5"), "{e}");
        let e = error_of("name = \"x\"\n[base]\nreflectance = { table = [[500.0, 0.1], [400.0, 0.2]] }\n");
        assert!(e.contains("wavelengths must ascend (500 nm then 400 nm)"), "{e}");
        let e = error_of("name = \"x\"\n[base]\nreflectance = { csv = \"missing.csv\" }\n");
        assert!(e.contains("no missing.csv"), "{e}");
        let e = error_of("name = \"x\"\ncolour = 3\n[base]\nreflectance = { constant = 0.1 }\n");
        assert!(e.contains("unknown field `colour`"), "{e}");
    }

    #[test]
    fn a_measured_matrix_with_anti_stokes_emission_or_excess_energy_is_refused() {
        let text = include_str!("../../data/reradiation/TEXTYELL.BFC");
        let mut m = bfc::parse("T.BFC", text).unwrap();
        let (r, c) = (
            m.emission_nm.iter().position(|&v| v == 450.0).unwrap(),
            m.excitation_nm.iter().position(|&v| v == 500.0).unwrap(),
        );
        m.values[r * m.excitation_nm.len() + c] = 0.3;
        let e = check_donaldson(&m, "T.BFC").unwrap_err();
        assert!(e.contains("D(λo = 450 nm, λi = 500 nm) = 0.3") && e.contains("anti-Stokes"), "{e}");
        let mut m = bfc::parse("T.BFC", text).unwrap();
        let (r, c) = (
            m.emission_nm.iter().position(|&v| v == 600.0).unwrap(),
            m.excitation_nm.iter().position(|&v| v == 500.0).unwrap(),
        );
        m.values[r * m.excitation_nm.len() + c] = 0.9;
        let e = check_donaldson(&m, "T.BFC").unwrap_err();
        assert!(e.contains("the column λi = 500 nm sums to") && e.contains("> 1"), "{e}");
    }
}
