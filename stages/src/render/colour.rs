//! Colour: band spectra → CIE XYZ (1931 2° observer) → linear sRGB, display encoding, and
//! CIEDE2000 differences.
//!
//! The renderer works in the 17 emission bands of the measurement (400–720 nm, 20 nm boxes, so
//! 390–730 nm). XYZ = Σ_o L̄_o ∫_band_o x̄ dλ, without the 683 lm/W factor. The CMF mass outside
//! 390–730 nm is 0.3 % of ȳ (tested). Linear sRGB uses the IEC 61966-2-1 primaries and D65 white;
//! images are not white-balanced to the scene's light: they show what a D65-adapted display
//! shows (a 5600 K scene looks slightly warm, a UV scene violet).

use crate::acquisition::spectra;
use palette::color_difference::Ciede2000;
use palette::white_point::D65;
use palette::{FromColor, Lab, Xyz};
use std::sync::OnceLock;

/// Emission bands the renderer carries (λ_o of the measured pairs).
pub fn bands() -> Vec<f64> {
    spectra::emission_bands()
}

/// The excitation bands (λ_i): light spectra are carried in these (one more band, 380 nm, than
/// the emission bands; it only excites).
pub fn excitation_bands() -> Vec<f64> {
    spectra::excitation_bands()
}

pub const EMISSION_BANDS: usize = 17;
pub const EXCITATION_BANDS: usize = 18;

/// Tabulated CIE 1931 2° CMFs, 1 nm from 360 nm.
fn cmf_table() -> &'static Vec<[f64; 3]> {
    static TABLE: OnceLock<Vec<[f64; 3]>> = OnceLock::new();
    TABLE.get_or_init(|| {
        include_str!("../../data/cie/cie1931_2deg_cmfs_360_830_1nm.csv")
            .lines()
            .skip(1)
            .map(|line| {
                let v: Vec<f64> = line.split(',').map(|x| x.trim().parse().expect("CMF table parses")).collect();
                [v[1], v[2], v[3]]
            })
            .collect()
    })
}

/// x̄, ȳ, z̄ at an integer wavelength (zero outside 360–830 nm).
pub fn cmf(nm: i32) -> [f64; 3] {
    let index = nm - 360;
    if !(0..471).contains(&index) {
        return [0.0; 3];
    }
    cmf_table()[index as usize]
}

/// ∫ over each emission band's 20 nm box of (x̄, ȳ, z̄), trapezoid rule on the 1 nm table.
pub fn band_xyz_weights() -> &'static [[f64; 3]; EMISSION_BANDS] {
    static WEIGHTS: OnceLock<[[f64; 3]; EMISSION_BANDS]> = OnceLock::new();
    WEIGHTS.get_or_init(|| {
        let mut weights = [[0.0; 3]; EMISSION_BANDS];
        for (o, &centre) in bands().iter().enumerate() {
            let (start, end) = (centre as i32 - 10, centre as i32 + 10);
            for nm in start..=end {
                let w = if nm == start || nm == end { 0.5 } else { 1.0 };
                let c = cmf(nm);
                for k in 0..3 {
                    weights[o][k] += w * c[k];
                }
            }
        }
        weights
    })
}

pub fn bands_to_xyz(radiance: &[f64]) -> [f64; 3] {
    let weights = band_xyz_weights();
    let mut xyz = [0.0; 3];
    for (o, &l) in radiance.iter().enumerate() {
        for k in 0..3 {
            xyz[k] += l * weights[o][k];
        }
    }
    xyz
}

/// XYZ → linear sRGB (D65), IEC 61966-2-1.
const XYZ_TO_SRGB: [[f64; 3]; 3] = [
    [3.240_454_2, -1.537_138_5, -0.498_531_4],
    [-0.969_266_0, 1.876_010_8, 0.041_556_0],
    [0.055_643_4, -0.204_025_9, 1.057_225_2],
];

pub fn xyz_to_linear_srgb(xyz: [f64; 3]) -> [f64; 3] {
    let mut rgb = [0.0; 3];
    for (c, row) in XYZ_TO_SRGB.iter().enumerate() {
        rgb[c] = row[0] * xyz[0] + row[1] * xyz[1] + row[2] * xyz[2];
    }
    rgb
}

pub fn linear_srgb_to_xyz(rgb: [f64; 3]) -> [f64; 3] {
    let inverse = invert3(XYZ_TO_SRGB);
    let mut xyz = [0.0; 3];
    for (k, row) in inverse.iter().enumerate() {
        xyz[k] = row[0] * rgb[0] + row[1] * rgb[1] + row[2] * rgb[2];
    }
    xyz
}

pub fn invert3(m: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1]) - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    let mut inv = [[0.0; 3]; 3];
    for r in 0..3 {
        for c in 0..3 {
            let (r1, r2) = ((c + 1) % 3, (c + 2) % 3);
            let (c1, c2) = ((r + 1) % 3, (r + 2) % 3);
            inv[r][c] = (m[r1][c1] * m[r2][c2] - m[r1][c2] * m[r2][c1]) / det;
        }
    }
    inv
}

/// The sRGB transfer function, clamped to [0, 1], as 8 bits.
pub fn encode_srgb(linear: f64) -> u8 {
    let x = if linear.is_finite() { linear.clamp(0.0, 1.0) } else { 0.0 };
    let v = if x <= 0.003_130_8 { 12.92 * x } else { 1.055 * x.powf(1.0 / 2.4) - 0.055 };
    (v * 255.0).round() as u8
}

/// CIELAB of an XYZ relative to the D65 white with Y = 1.
pub fn lab(xyz: [f64; 3]) -> Lab<D65, f64> {
    Lab::from_color(Xyz::<D65, f64>::new(xyz[0], xyz[1], xyz[2]))
}

/// CIEDE2000 between two XYZ colours (white Y = 1).
pub fn delta_e_2000(a: [f64; 3], b: [f64; 3]) -> f64 {
    lab(a).difference(lab(b))
}

/// Mean and 95th percentile of a set of differences (NaN when empty).
pub fn mean_and_p95(values: &[f64]) -> (f64, f64) {
    if values.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let mut sorted = values.to_vec();
    sorted.sort_by(f64::total_cmp);
    let mean = sorted.iter().sum::<f64>() / sorted.len() as f64;
    let rank = ((0.95 * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    (mean, sorted[rank - 1])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ciede2000_matches_sharma_wu_dalal_test_data() {
        // Pairs 1, 7 and 12 of Sharma, Wu & Dalal (2005), Table 1, in Lab (L*, a*, b*).
        let cases = [
            ([50.0, 2.6772, -79.7751], [50.0, 0.0, -82.7485], 2.0425),
            ([50.0, 0.0, 0.0], [50.0, -1.0, 2.0], 2.3669),
            ([50.0, 2.5, 0.0], [50.0, 0.0, -2.5], 4.3065),
        ];
        for (a, b, expected) in cases {
            let la = Lab::<D65, f64>::new(a[0], a[1], a[2]);
            let lb = Lab::<D65, f64>::new(b[0], b[1], b[2]);
            let de = la.difference(lb);
            assert!((de - expected).abs() < 1e-4, "{a:?} {b:?}: {de} vs {expected}");
        }
    }

    #[test]
    fn white_is_d65_and_lab_scale_is_relative_to_y_one() {
        let white = linear_srgb_to_xyz([1.0, 1.0, 1.0]);
        assert!((white[1] - 1.0).abs() < 1e-6);
        assert!((white[0] / (white[0] + white[1] + white[2]) - 0.3127).abs() < 1e-4);
        let l = lab(white);
        assert!((l.l - 100.0).abs() < 1e-6 && l.a.abs() < 1e-3 && l.b.abs() < 1e-3);
        assert!(delta_e_2000(white, [white[0] * 0.5, 0.5, white[2] * 0.5]) > 10.0);
    }

    #[test]
    fn bands_cover_almost_all_of_the_luminance_function() {
        let total: f64 = (360..=830).map(|nm| cmf(nm)[1]).sum();
        let covered: f64 = band_xyz_weights().iter().map(|w| w[1]).sum();
        assert!(covered / total > 0.995 && covered / total < 1.0, "{}", covered / total);
    }

    #[test]
    fn srgb_encoding_endpoints_and_matrix_inverse() {
        assert_eq!(encode_srgb(0.0), 0);
        assert_eq!(encode_srgb(1.0), 255);
        assert_eq!(encode_srgb(f64::NAN), 0);
        assert_eq!(encode_srgb(0.215_861), 128);
        assert_eq!(encode_srgb(0.212_231), 127);
        let back = xyz_to_linear_srgb(linear_srgb_to_xyz([0.2, 0.5, 0.9]));
        for (x, y) in back.iter().zip([0.2, 0.5, 0.9]) {
            assert!((x - y).abs() < 1e-12);
        }
    }

    #[test]
    fn percentile_of_small_sets() {
        assert_eq!(mean_and_p95(&[1.0, 2.0, 3.0, 4.0]), (2.5, 4.0));
        let many: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(mean_and_p95(&many).1, 95.0);
        assert!(mean_and_p95(&[]).0.is_nan());
    }
}
