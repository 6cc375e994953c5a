//! Light spectra by name, averaged over the renderer's excitation bands, and the RGB → spectrum
//! conversion for RGB environment maps.
//!
//! Names: `daylight_5600k` (CIE D-series, Figure 12), `d65`, `equal_energy`, `uv` (a near-UV
//! 400 nm line, 10 nm FWHM, Figure 11), `blue` (a 450 nm LED, 20 nm FWHM, Figure 13),
//! `blackbody:<kelvin>`, `narrowband:<nm>[:<fwhm nm>]`. Every spectrum is scaled to a peak band
//! value of 1; the light's `intensity` scales it.

use super::colour::{self, EXCITATION_BANDS};
use std::sync::OnceLock;

/// Band averages over the 18 excitation bands (380–720 nm, 20 nm boxes).
pub type LightBands = [f64; EXCITATION_BANDS];

pub const NAMES: &str = "daylight_5600k, d65, equal_energy, uv, blue, blackbody:<kelvin>, narrowband:<nm>[:<fwhm>]";

/// The bands of a named spectrum, or a message saying what names exist.
pub fn named(name: &str) -> Result<LightBands, String> {
    let bands = match name {
        "daylight_5600k" => average(|nm| table(daylight_5600k(), nm)),
        "d65" => average(|nm| table(d65(), nm)),
        "equal_energy" => [1.0; EXCITATION_BANDS],
        "uv" => average(|nm| gaussian(nm, 400.0, 10.0)),
        "blue" => average(|nm| gaussian(nm, 450.0, 20.0)),
        _ => parametric(name)?,
    };
    normalized(bands).ok_or_else(|| format!("light spectrum `{name}` has no power between 370 and 730 nm"))
}

fn parametric(name: &str) -> Result<LightBands, String> {
    let unknown = || format!("unknown light spectrum `{name}`; use one of {NAMES}");
    let mut parts = name.split(':');
    let number = |text: Option<&str>| -> Result<f64, String> {
        text.and_then(|t| t.trim().parse::<f64>().ok()).filter(|v| v.is_finite() && *v > 0.0).ok_or_else(unknown)
    };
    match parts.next() {
        Some("blackbody") => {
            let kelvin = number(parts.next())?;
            Ok(average(|nm| planck(nm, kelvin)))
        }
        Some("narrowband") => {
            let centre = number(parts.next())?;
            let fwhm = match parts.next() {
                Some(t) => number(Some(t))?,
                None => 10.0,
            };
            Ok(average(|nm| gaussian(nm, centre, fwhm)))
        }
        _ => Err(unknown()),
    }
}

fn normalized(bands: LightBands) -> Option<LightBands> {
    let peak = bands.iter().copied().fold(0.0, f64::max);
    (peak > 0.0 && peak.is_finite()).then(|| bands.map(|b| b / peak))
}

/// Mean of a spectrum over each 20 nm box (1 nm trapezoid).
fn average(spectrum: impl Fn(f64) -> f64) -> LightBands {
    let mut bands = [0.0; EXCITATION_BANDS];
    for (i, centre) in colour::excitation_bands().into_iter().enumerate() {
        let mut sum = 0.0;
        for k in 0..=20 {
            let w = if k == 0 || k == 20 { 0.5 } else { 1.0 };
            sum += w * spectrum(centre - 10.0 + k as f64);
        }
        bands[i] = sum / 20.0;
    }
    bands
}

fn gaussian(nm: f64, centre: f64, fwhm: f64) -> f64 {
    let sigma = fwhm / 2.354_820_045;
    (-0.5 * ((nm - centre) / sigma).powi(2)).exp()
}

/// Planck's law (relative spectral radiance).
fn planck(nm: f64, kelvin: f64) -> f64 {
    let metres = nm * 1e-9;
    let c2 = 1.438_776_877e-2;
    1.0 / (metres.powi(5) * ((c2 / (metres * kelvin)).exp_m1()))
}

fn parse_table(text: &str) -> Vec<(f64, f64)> {
    text.lines()
        .skip(1)
        .map(|line| {
            let mut columns = line.split(',').map(|x| x.trim().parse::<f64>().expect("illuminant table parses"));
            (columns.next().unwrap(), columns.next().unwrap())
        })
        .collect()
}

fn d65() -> &'static [(f64, f64)] {
    static T: OnceLock<Vec<(f64, f64)>> = OnceLock::new();
    T.get_or_init(|| parse_table(include_str!("../../data/cie/cie_d65_300_830_5nm.csv")))
}

fn daylight_5600k() -> &'static [(f64, f64)] {
    static T: OnceLock<Vec<(f64, f64)>> = OnceLock::new();
    T.get_or_init(|| parse_table(include_str!("../../data/cie/cie_d_series_5600K_300_830_5nm.csv")))
}

/// Linear interpolation in a 5 nm table (zero outside).
fn table(points: &[(f64, f64)], nm: f64) -> f64 {
    let (first, step) = (points[0].0, points[1].0 - points[0].0);
    let x = (nm - first) / step;
    if x < 0.0 || x > (points.len() - 1) as f64 {
        return 0.0;
    }
    let i = (x.floor() as usize).min(points.len() - 2);
    let f = x - i as f64;
    points[i].1 * (1.0 - f) + points[i + 1].1 * f
}

/// The three box spectra an RGB colour is expanded into: blue 380–480 nm, green 500–580 nm, red
/// 600–720 nm band centres (the same groups as the RGB reductions).
pub fn colour_group(band_nm: f64) -> usize {
    if band_nm < 490.0 {
        2
    } else if band_nm < 590.0 {
        1
    } else {
        0
    }
}

/// Linear sRGB of a light spectrum seen directly (its emission bands 400–720 nm).
pub fn linear_srgb_of(bands: &LightBands) -> [f64; 3] {
    colour::xyz_to_linear_srgb(colour::bands_to_xyz(&bands[1..]))
}

/// RGB → spectrum, the method for RGB environment maps: the spectrum is a non-negative
/// combination of the three box spectra whose linear sRGB equals the given colour (a 3×3 solve).
/// It round-trips exactly when the weights are non-negative (white and most colours of real
/// scenes); otherwise negative weights are clamped to zero and the colour is the nearest the
/// boxes can give. The 380 nm band takes the blue weight, so blue in an RGB map excites a little.
pub fn spectrum_from_linear_srgb(rgb: [f64; 3]) -> LightBands {
    let weights = rgb_to_box_weights(rgb);
    let mut bands = [0.0; EXCITATION_BANDS];
    for (i, nm) in colour::excitation_bands().into_iter().enumerate() {
        bands[i] = weights[colour_group(nm)].max(0.0);
    }
    bands
}

fn rgb_to_box_weights(rgb: [f64; 3]) -> [f64; 3] {
    static INVERSE: OnceLock<[[f64; 3]; 3]> = OnceLock::new();
    let inverse = INVERSE.get_or_init(|| {
        // Column g is the linear sRGB of box g.
        let mut forward = [[0.0; 3]; 3];
        for g in 0..3 {
            let mut bands = [0.0; EXCITATION_BANDS];
            for (i, nm) in colour::excitation_bands().into_iter().enumerate() {
                bands[i] = f64::from(u8::from(colour_group(nm) == g));
            }
            let srgb = linear_srgb_of(&bands);
            for c in 0..3 {
                forward[c][g] = srgb[c];
            }
        }
        colour::invert3(forward)
    });
    let mut w = [0.0; 3];
    for (g, row) in inverse.iter().enumerate() {
        w[g] = row[0] * rgb[0] + row[1] * rgb[1] + row[2] * rgb[2];
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn daylight_is_bluer_than_a_3000k_blackbody_and_d65_bluer_than_5600k() {
        let ratio = |b: &LightBands| b[4] / b[15]; // 460 nm over 680 nm
        let d5600 = named("daylight_5600k").unwrap();
        let d65 = named("d65").unwrap();
        let warm = named("blackbody:3000").unwrap();
        assert!(ratio(&warm) < 0.5 && ratio(&d5600) > 0.9 && ratio(&d65) > ratio(&d5600));
        // A 5600 K blackbody and D5600 have nearly the same chromaticity.
        let xy = |b: &LightBands| {
            let xyz = colour::bands_to_xyz(&b[1..]);
            [xyz[0] / (xyz[0] + xyz[1] + xyz[2]), xyz[1] / (xyz[0] + xyz[1] + xyz[2])]
        };
        let (a, b) = (xy(&d5600), xy(&named("blackbody:5600").unwrap()));
        assert!((a[0] - b[0]).abs() < 0.01 && (a[1] - b[1]).abs() < 0.02, "{a:?} {b:?}");
        // CIE: D65 chromaticity (0.3127, 0.3290), within the band approximation.
        let w = xy(&d65);
        assert!((w[0] - 0.3127).abs() < 0.003 && (w[1] - 0.3290).abs() < 0.003, "{w:?}");
    }

    #[test]
    fn uv_light_is_in_the_violet_bands_only() {
        let uv = named("uv").unwrap();
        assert_eq!(uv[1], 1.0);
        assert!(uv[3..].iter().all(|&b| b < 1e-6));
        assert!(named("narrowband:560:5").unwrap()[9] == 1.0);
    }

    #[test]
    fn bad_names_say_what_exists() {
        for bad in ["sun", "blackbody:", "blackbody:-5", "narrowband:abc", "narrowband:1000"] {
            let message = named(bad).unwrap_err();
            assert!(message.contains(bad), "{message}");
        }
        assert!(named("sun").unwrap_err().contains("daylight_5600k"));
        assert!(named("narrowband:1000").unwrap_err().contains("no power"));
    }

    #[test]
    fn rgb_round_trips_through_the_box_spectra() {
        for rgb in [[1.0, 1.0, 1.0], [0.2, 0.5, 0.9], [0.8, 0.4, 0.1], [0.3, 0.3, 0.25]] {
            let back = linear_srgb_of(&spectrum_from_linear_srgb(rgb));
            for c in 0..3 {
                assert!((back[c] - rgb[c]).abs() < 1e-9, "{rgb:?} → {back:?}");
            }
        }
        // Out of the boxes' gamut: clamped, never negative power.
        assert!(spectrum_from_linear_srgb([0.0, 1.0, 0.0]).iter().all(|&b| b >= 0.0));
    }
}
