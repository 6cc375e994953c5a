//! Files a render writes: a spectral EXR in the layout of Fichet, Pacanowski & Wilkie (JCGT
//! 10(3), 2021) — emissive channels `S0.<λ>nm` with a comma decimal separator, the
//! `spectralLayoutVersion` and `emissiveUnits` attributes, plus linear sRGB `R`, `G`, `B` for
//! viewers that know no spectra — an RGB EXR, tone-mapped sRGB PNGs and the comparison sheet.

#[cfg(test)]
use super::colour::EXCITATION_BANDS;
use super::colour::{self, EMISSION_BANDS};
use super::integrator::Image;
use super::representation::{Matrix, Radiance};

fn wavelength_text(nm: f64) -> String {
    format!("{nm:.6}").replace('.', ",")
}

/// `S0.550,000000nm` for 550 nm.
pub fn emissive_channel_name(nm: f64) -> String {
    format!("S0.{}nm", wavelength_text(nm))
}

/// `T.550,000000nm`: the reflective (wavelength-preserving) part at 550 nm.
pub fn reflective_channel_name(nm: f64) -> String {
    format!("T.{}nm", wavelength_text(nm))
}

/// `T.450,000000nm.550,000000nm`: reradiation from 450 nm into 550 nm.
pub fn reradiation_channel_name(excitation_nm: f64, emission_nm: f64) -> String {
    format!("{}.{}nm", reflective_channel_name(excitation_nm), wavelength_text(emission_nm))
}

pub fn linear_srgb(image: &Image) -> Vec<[f64; 3]> {
    image.radiance.iter().map(|l| colour::xyz_to_linear_srgb(colour::bands_to_xyz(l))).collect()
}

fn write_exr(width: usize, height: usize, channels: Vec<(String, Vec<f32>)>, attributes: &[(&str, &str)]) -> Vec<u8> {
    use crate::images::exr_file;
    exr_file::encode_with(&exr_file::image(width, height, channels, attributes), exr_file::Lossless::Rle)
}

fn rgb_channels(rgb: &[[f64; 3]]) -> Vec<(String, Vec<f32>)> {
    ["R", "G", "B"]
        .iter()
        .enumerate()
        .map(|(c, name)| (name.to_string(), rgb.iter().map(|p| p[c] as f32).collect()))
        .collect()
}

/// The spectral EXR: band-mean spectral radiance (W m⁻² sr⁻¹ nm⁻¹) at each band centre.
pub fn spectral_exr(image: &Image) -> Vec<u8> {
    let mut channels = rgb_channels(&linear_srgb(image));
    for (o, nm) in colour::bands().into_iter().enumerate() {
        channels.push((emissive_channel_name(nm), image.radiance.iter().map(|l| l[o] as f32).collect()));
    }
    write_exr(
        image.width,
        image.height,
        channels,
        &[("spectralLayoutVersion", "1.0"), ("emissiveUnits", "W.m^-2.sr^-1")],
    )
}

/// A bispectral reflective EXR: per pixel the radiance factor β = π R (Donaldson's convention; 1
/// for a white Lambertian surface), reflective channels `T.<λ>nm` on the diagonal and reradiation
/// channels `T.<λ_i>nm.<λ_o>nm` for λ_o > λ_i, over the 17 bands 400–720 nm (the 380 nm excitation
/// band has no diagonal and is left out). Pixels without a surface are zero.
pub fn reradiation_exr(width: usize, height: usize, matrices: &[Option<Matrix>]) -> Vec<u8> {
    reradiation_exr_of(width, height, |p| matrices[p])
}

/// The same from a function of the pixel (evaluated once per pixel, in parallel): only the f32
/// channels are held, never a 17 × 18 f64 matrix per pixel.
pub fn reradiation_exr_of(width: usize, height: usize, matrix_at: impl Fn(usize) -> Option<Matrix> + Sync) -> Vec<u8> {
    use rayon::prelude::*;
    let bands = colour::bands();
    // (name, o, i) of every channel, in file order.
    let mut layout = vec![];
    for (o, &lo) in bands.iter().enumerate() {
        layout.push((reflective_channel_name(lo), o, super::representation::diagonal(o)));
        for (k, &li) in bands.iter().enumerate().take(o) {
            layout.push((reradiation_channel_name(li, lo), o, super::representation::diagonal(k)));
        }
    }
    let count = layout.len();
    let mut pixel_major = vec![0.0f32; width * height * count];
    pixel_major.par_chunks_mut(count).enumerate().for_each(|(p, values)| {
        if let Some(m) = matrix_at(p) {
            for (value, (_, o, i)) in values.iter_mut().zip(&layout) {
                *value = (std::f64::consts::PI * m[*o][*i]) as f32;
            }
        }
    });
    let channels = layout
        .into_iter()
        .enumerate()
        .map(|(c, (name, _, _))| (name, pixel_major.iter().skip(c).step_by(count).copied().collect()))
        .collect();
    drop(pixel_major);
    write_exr(width, height, channels, &[("spectralLayoutVersion", "1.0")])
}

pub fn rgb_exr(image: &Image) -> Vec<u8> {
    write_exr(image.width, image.height, rgb_channels(&linear_srgb(image)), &[])
}

/// The exposure that maps the 99th percentile of luminance over the object pixels to 1 (or over
/// all pixels when no object is seen). Every representation of a scene uses the bispectral
/// render's exposure, so their pictures and ΔE compare like for like.
pub fn exposure(image: &Image) -> f64 {
    let luminance = |l: &Radiance| colour::bands_to_xyz(l)[1];
    let mut values: Vec<f64> = image
        .radiance
        .iter()
        .zip(&image.surface)
        .filter(|(_, &s)| s >= 0)
        .map(|(l, _)| luminance(l))
        .filter(|y| y.is_finite() && *y > 0.0)
        .collect();
    if values.is_empty() {
        values = image.radiance.iter().map(luminance).filter(|y| y.is_finite() && *y > 0.0).collect();
    }
    if values.is_empty() {
        return 1.0;
    }
    values.sort_by(f64::total_cmp);
    1.0 / values[((values.len() as f64 * 0.99) as usize).min(values.len() - 1)]
}

/// 8-bit sRGB pixels of an image at an exposure.
pub fn tone_mapped(image: &Image, exposure: f64) -> Vec<u8> {
    linear_srgb(image).iter().flat_map(|rgb| rgb.map(|c| colour::encode_srgb(c * exposure))).collect()
}

pub fn png(image: &Image, exposure: f64) -> Vec<u8> {
    crate::images::heatmap::encode_rgb_png(&tone_mapped(image, exposure), image.width, image.height)
}

/// Per-pixel ΔE2000 of `image` against `reference` at an exposure (NaN where neither shows an
/// object).
pub fn delta_e_map(image: &Image, reference: &Image, exposure: f64) -> Vec<f64> {
    use rayon::prelude::*;
    image
        .radiance
        .par_iter()
        .zip(&reference.radiance)
        .map(|(a, b)| {
            let scale = |l: &Radiance| colour::bands_to_xyz(l).map(|v| v * exposure);
            colour::delta_e_2000(scale(a), scale(b))
        })
        .collect()
}

/// One row of the comparison figure: a picture and, except for the reference, its per-pixel
/// ΔE2000 with the summary statistics the row's label quotes.
pub struct SheetRow<'a> {
    pub name: String,
    pub image: &'a Image,
    pub delta_e: Option<DeltaE<'a>>,
}

pub struct DeltaE<'a> {
    pub map: &'a [f64],
    pub mean: f64,
    pub p95: f64,
    /// What the ΔE is measured against, and over which pixels.
    pub against: String,
}

/// ΔE2000 per pixel as viridis from 0 to `max_delta_e` (clipped above; black where no object).
fn delta_e_png(map: &[f64], width: usize, height: usize, max_delta_e: f64) -> Vec<u8> {
    let pixels: Vec<u8> = map
        .iter()
        .flat_map(|&de| if de.is_finite() { crate::images::heatmap::viridis(de / max_delta_e) } else { [0, 0, 0] })
        .collect();
    crate::images::heatmap::encode_rgb_png(&pixels, width, height)
}

/// The comparison figure: one row per representation (the reference first), its picture on the
/// left at the reference's exposure and its ΔE2000 on the right, every row labelled with its
/// representation and ΔE mean and p95, under a title naming the scene and light, with the ΔE
/// colour bar and its scale.
pub fn comparison_figure(
    title: &str,
    notes: Vec<String>,
    rows: &[SheetRow],
    exposure: f64,
    max_delta_e: f64,
) -> Result<crate::images::figure::Drawn, String> {
    use crate::images::figure::{self, ColourBar, Grid, Row};
    let (width, height) = (rows[0].image.width, rows[0].image.height);
    // Small renders are enlarged to at least 200 px across, by a whole factor.
    let zoom = (200.0 / width as f64).ceil().clamp(1.0, 8.0);
    let grid_rows = rows
        .iter()
        .map(|row| {
            let picture = Some(png(row.image, exposure));
            match &row.delta_e {
                None => Row { label: vec![row.name.clone(), "reference".into()], panels: vec![picture, None] },
                Some(de) => Row {
                    label: vec![
                        row.name.clone(),
                        format!("ΔE2000 mean {:.2}, p95 {:.2}", de.mean, de.p95),
                        de.against.clone(),
                    ],
                    panels: vec![picture, Some(delta_e_png(de.map, width, height, max_delta_e))],
                },
            }
        })
        .collect();
    let bar_label = format!("ΔE2000 per pixel (CIEDE2000 at that exposure; clipped at {max_delta_e})");
    figure::grid(&Grid {
        title: title.into(),
        notes,
        columns: vec!["render (sRGB)".into(), "ΔE2000".into()],
        rows: grid_rows,
        cell: (width, height),
        zoom,
        colour_bars: vec![ColourBar::linear(&bar_label, crate::images::heatmap::viridis, 0.0, max_delta_e)],
    })
}

/// H × W × 17 float32 band radiance, for numpy.
pub fn bands_npy(values: &[Radiance], width: usize, height: usize) -> stage_api::npy::Array<f32> {
    stage_api::npy::Array::new(
        vec![height, width, EMISSION_BANDS],
        values.iter().flat_map(|l| l.iter().map(|&v| v as f32)).collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spectral_exr_follows_the_fichet_layout() {
        assert_eq!(emissive_channel_name(550.0), "S0.550,000000nm");
        let image = Image {
            width: 3,
            height: 2,
            radiance: (0..6).map(|p| std::array::from_fn(|o| (p * 100 + o) as f64)).collect(),
            variance: vec![[0.0; EMISSION_BANDS]; 6],
            surface: vec![0; 6],
        };
        let read = crate::images::exr_file::decode(&spectral_exr(&image)).unwrap();
        let attribute = |name: &str| read.attributes[name].clone();
        assert_eq!(attribute("spectralLayoutVersion"), "1.0");
        assert_eq!(attribute("emissiveUnits"), "W.m^-2.sr^-1");
        let names: Vec<String> = read.channels.iter().map(|c| c.0.clone()).collect();
        assert_eq!(names.len(), 3 + 17);
        assert_eq!(read.channel("S0.460,000000nm").unwrap(), &[3.0, 103.0, 203.0, 303.0, 403.0, 503.0]);
        assert!(names.contains(&"R".to_string()) && names.contains(&"S0.720,000000nm".to_string()));
    }

    #[test]
    fn reradiation_exr_names_reflective_and_reradiation_channels() {
        assert_eq!(reradiation_channel_name(450.0, 550.0), "T.450,000000nm.550,000000nm");
        let mut m = [[0.0; EXCITATION_BANDS]; EMISSION_BANDS];
        m[5][6] = 0.2; // 500 nm → 500 nm
        m[5][2] = 0.05; // 420 nm → 500 nm
        let read = crate::images::exr_file::decode(&reradiation_exr(2, 1, &[Some(m), None])).unwrap();
        assert_eq!(read.channels.len(), 17 + 17 * 16 / 2);
        let get = |name: &str| read.channel(name).unwrap().to_vec();
        let pi = std::f32::consts::PI;
        assert_eq!(get("T.500,000000nm"), vec![0.2 * pi, 0.0]);
        assert_eq!(get("T.420,000000nm.500,000000nm"), vec![0.05 * pi, 0.0]);
        assert!(read.channels.iter().all(|c| !c.0.contains("380")));
    }

    #[test]
    fn exposure_uses_object_pixels_and_survives_black_images() {
        let mut radiance = vec![[0.0; EMISSION_BANDS]; 100];
        for (k, l) in radiance.iter_mut().enumerate() {
            *l = [k as f64 / 100.0; EMISSION_BANDS];
        }
        let surface = (0..100).map(|k| if k < 50 { 0 } else { -1 }).collect();
        let image = Image { width: 10, height: 10, radiance, variance: vec![[0.0; 17]; 100], surface };
        let y49 = colour::bands_to_xyz(&[0.49; EMISSION_BANDS])[1];
        assert!((exposure(&image) * y49 - 1.0).abs() < 1e-12);
        let black = Image { radiance: vec![[0.0; 17]; 100], ..image };
        assert_eq!(exposure(&black), 1.0);
    }
}
