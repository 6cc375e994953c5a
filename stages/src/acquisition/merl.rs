//! The MERL BRDF interchange format (Matusik et al. 2003), so that existing BRDF viewers and
//! renderers can open the wavelength-preserving part of a measurement: three int32 dimensions
//! (90, 90, 180), then 3 × 1,458,000 little-endian float64 in R, G, B blocks, indexed
//! φ_d + 180·θ_d + 180·90·θ_h with θ_h warped as √(θ_h/(π/2)); stored values are divided by
//! the scale factors 1/1500, 1.15/1500, 1.66/1500 that readers multiply by.

use crate::acquisition::materials::Vec3;
use std::f64::consts::{FRAC_PI_2, PI};

pub const DIMENSIONS: [usize; 3] = [90, 90, 180];
pub const SCALE: [f64; 3] = [1.0 / 1500.0, 1.15 / 1500.0, 1.66 / 1500.0];

/// The directions at the centre of MERL bin (θ_h, θ_d, φ_d) in our unit-cube Rusinkiewicz
/// coordinates (√-warped θ_h, θ_d/(π/2), φ_d/π).
pub fn bin_coordinates(theta_h: usize, theta_d: usize, phi_d: usize) -> [f64; 3] {
    [(theta_h as f64 + 0.5) / 90.0, (theta_d as f64 + 0.5) / 90.0, (phi_d as f64 + 0.5) / 180.0]
}

/// Linear-sRGB weights of the 17 emission bands (400–720 nm, 20 nm boxes) from the CIE 1931 2°
/// colour matching functions, normalised so that a spectrally flat reflectance maps to equal
/// R, G and B (white under the equal-energy illuminant).
pub fn band_rgb_weights(band_centres: &[f64]) -> Vec<[f64; 3]> {
    let cmf = cie_1931();
    // XYZ → linear sRGB (IEC 61966-2-1).
    const M: [[f64; 3]; 3] = [[3.2406, -1.5372, -0.4986], [-0.9689, 1.8758, 0.0415], [0.0557, -0.2040, 1.0570]];
    let mut weights: Vec<[f64; 3]> = band_centres
        .iter()
        .map(|&centre| {
            let mut xyz = [0.0; 3];
            for &(nm, x, y, z) in &cmf {
                if nm >= centre - 10.0 && nm < centre + 10.0 {
                    xyz[0] += x;
                    xyz[1] += y;
                    xyz[2] += z;
                }
            }
            [0, 1, 2].map(|c| M[c][0] * xyz[0] + M[c][1] * xyz[1] + M[c][2] * xyz[2])
        })
        .collect();
    for c in 0..3 {
        let total: f64 = weights.iter().map(|w| w[c]).sum();
        for w in &mut weights {
            w[c] /= total;
        }
    }
    weights
}

/// (nm, x̄, ȳ, z̄) from the CIE table shipped in `stages/data/cie/`.
fn cie_1931() -> Vec<(f64, f64, f64, f64)> {
    include_str!("../../data/cie/cie1931_2deg_cmfs_360_830_1nm.csv")
        .lines()
        .skip(1)
        .filter_map(|line| {
            let v: Vec<f64> = line.split(',').filter_map(|x| x.trim().parse().ok()).collect();
            (v.len() == 4).then(|| (v[0], v[1], v[2], v[3]))
        })
        .collect()
}

/// Encodes a MERL file; `rgb(θ_h, θ_d, φ_d)` gives the linear RGB reflectance (sr⁻¹) of a bin.
pub fn encode(rgb: impl Fn(usize, usize, usize) -> [f64; 3]) -> Vec<u8> {
    let count = DIMENSIONS.iter().product::<usize>();
    let mut channels = vec![vec![0.0f64; count]; 3];
    for h in 0..90 {
        for d in 0..90 {
            for p in 0..180 {
                let value = rgb(h, d, p);
                let index = p + 180 * d + 180 * 90 * h;
                for c in 0..3 {
                    channels[c][index] = value[c] / SCALE[c];
                }
            }
        }
    }
    let mut out = Vec::with_capacity(12 + 3 * count * 8);
    for d in DIMENSIONS {
        out.extend_from_slice(&(d as i32).to_le_bytes());
    }
    for channel in channels {
        for v in channel {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

/// Whether both directions of a bin centre are above the surface.
pub fn above_surface(wi: Vec3, wo: Vec3) -> bool {
    wi[2] > 0.0 && wo[2] > 0.0
}

/// θ_h of a MERL index, for documentation and tests: the warp is θ_h = (i/90)²·π/2 at bin edges.
pub fn theta_half_of(index: f64) -> f64 {
    (index / 90.0).powi(2) * FRAC_PI_2
}

/// φ_d of a MERL index (bin edges).
pub fn phi_diff_of(index: f64) -> f64 {
    index / 180.0 * PI
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_spectra_map_to_equal_rgb_and_green_is_green() {
        let bands: Vec<f64> = (0..17).map(|i| 400.0 + 20.0 * i as f64).collect();
        let w = band_rgb_weights(&bands);
        for c in 0..3 {
            assert!((w.iter().map(|x| x[c]).sum::<f64>() - 1.0).abs() < 1e-12);
        }
        let green = bands.iter().position(|&b| b == 540.0).unwrap();
        assert!(w[green][1] > w[green][0] && w[green][1] > w[green][2], "{:?}", w[green]);
    }
}
