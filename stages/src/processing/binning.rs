//! Angular parameterizations of an isotropic BRRDF on an n×n×n grid, and multilinear lookup.
//!
//! * Rusinkiewicz (MERL, Matusik et al. 2003): (θ_h, θ_d, φ_d) with θ_h warped as
//!   √(θ_h/(π/2)) so the highlight gets more bins, and φ_d folded into [0, π) by reciprocity of
//!   the isotropic reflection.
//! * Angles: (θ_i, θ_o, Δφ) with Δφ folded into [0, π].
//!
//! Coordinates are in [0, 1)³; bin k of n covers [k/n, (k+1)/n) and its centre is (k+½)/n.

use crate::acquisition::materials::{dot, normalize, Vec3};
use serde::{Deserialize, Serialize};
use std::f64::consts::{FRAC_PI_2, PI};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Parameterization {
    #[default]
    Rusinkiewicz,
    Angles,
}

fn rotate_z(v: Vec3, angle: f64) -> Vec3 {
    let (s, c) = angle.sin_cos();
    [c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]]
}

fn rotate_y(v: Vec3, angle: f64) -> Vec3 {
    let (s, c) = angle.sin_cos();
    [c * v[0] + s * v[2], v[1], -s * v[0] + c * v[2]]
}

impl Parameterization {
    /// Unit-cube coordinates of a direction pair (both above the surface).
    pub fn coordinates(self, wi: Vec3, wo: Vec3) -> [f64; 3] {
        match self {
            Parameterization::Rusinkiewicz => {
                let h = normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
                let theta_h = h[2].clamp(-1.0, 1.0).acos();
                let phi_h = h[1].atan2(h[0]);
                let d = rotate_y(rotate_z(wi, -phi_h), -theta_h);
                let theta_d = d[2].clamp(-1.0, 1.0).acos();
                let phi_d = d[1].atan2(d[0]).rem_euclid(PI);
                [(theta_h / FRAC_PI_2).sqrt(), theta_d / FRAC_PI_2, phi_d / PI]
            }
            Parameterization::Angles => {
                let theta_i = wi[2].clamp(-1.0, 1.0).acos();
                let theta_o = wo[2].clamp(-1.0, 1.0).acos();
                let delta = (wo[1].atan2(wo[0]) - wi[1].atan2(wi[0])).rem_euclid(2.0 * PI);
                let delta = if delta > PI { 2.0 * PI - delta } else { delta };
                [theta_i / FRAC_PI_2, theta_o / FRAC_PI_2, delta / PI]
            }
        }
    }

    /// A direction pair at unit-cube coordinates (the inverse of `coordinates`).
    pub fn directions(self, c: [f64; 3]) -> (Vec3, Vec3) {
        match self {
            Parameterization::Rusinkiewicz => {
                let theta_h = c[0] * c[0] * FRAC_PI_2;
                let (theta_d, phi_d) = (c[1] * FRAC_PI_2, c[2] * PI);
                let d = [theta_d.sin() * phi_d.cos(), theta_d.sin() * phi_d.sin(), theta_d.cos()];
                let wi = rotate_y(d, theta_h);
                let h = [theta_h.sin(), 0.0, theta_h.cos()];
                let wo = {
                    let k = 2.0 * dot(wi, h);
                    [k * h[0] - wi[0], k * h[1] - wi[1], k * h[2] - wi[2]]
                };
                (wi, wo)
            }
            Parameterization::Angles => {
                let (theta_i, theta_o, delta) = (c[0] * FRAC_PI_2, c[1] * FRAC_PI_2, c[2] * PI);
                let wi = [theta_i.sin(), 0.0, theta_i.cos()];
                let wo = [theta_o.sin() * delta.cos(), theta_o.sin() * delta.sin(), theta_o.cos()];
                (wi, wo)
            }
        }
    }
}

/// The bin of a coordinate triple on an n³ grid.
pub fn bin_of(c: [f64; 3], n: usize) -> Option<usize> {
    let mut index = 0;
    for &x in &c {
        if !(0.0..1.0 + 1e-12).contains(&x) {
            return None;
        }
        index = index * n + ((x * n as f64) as usize).min(n - 1);
    }
    Some(index)
}

/// The centre of a bin.
pub fn bin_centre(index: usize, n: usize) -> [f64; 3] {
    let (a, b, c) = (index / (n * n), (index / n) % n, index % n);
    [(a as f64 + 0.5) / n as f64, (b as f64 + 0.5) / n as f64, (c as f64 + 0.5) / n as f64]
}

/// Trilinear interpolation of an n³ grid (row-major) at unit-cube coordinates, clamped to the
/// bin centres at the faces.
pub fn trilinear(grid: &[f32], n: usize, c: [f64; 3]) -> f64 {
    trilinear_corners(n, c).iter().map(|&(index, weight)| weight * grid[index] as f64).sum()
}

/// The eight cells and weights of a trilinear lookup (weights sum to 1).
pub fn trilinear_corners(n: usize, c: [f64; 3]) -> [(usize, f64); 8] {
    let mut base = [0usize; 3];
    let mut frac = [0.0f64; 3];
    for k in 0..3 {
        let x = (c[k] * n as f64 - 0.5).clamp(0.0, (n - 1) as f64);
        base[k] = (x.floor() as usize).min(n.saturating_sub(2));
        frac[k] = if n > 1 { x - base[k] as f64 } else { 0.0 };
    }
    std::array::from_fn(|corner| {
        let mut index = 0;
        let mut weight = 1.0;
        for k in 0..3 {
            let bit = (corner >> (2 - k)) & 1;
            index = index * n + (base[k] + bit).min(n - 1);
            weight *= if bit == 1 { frac[k] } else { 1.0 - frac[k] };
        }
        (index, weight)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn direction(theta_deg: f64, phi_deg: f64) -> Vec3 {
        let (t, p) = (theta_deg.to_radians(), phi_deg.to_radians());
        [t.sin() * p.cos(), t.sin() * p.sin(), t.cos()]
    }

    #[test]
    fn rusinkiewicz_round_trip_and_reciprocity_fold() {
        let p = Parameterization::Rusinkiewicz;
        for (wi, wo) in
            [(direction(30.0, 10.0), direction(50.0, 200.0)), (direction(70.0, 90.0), direction(10.0, 300.0))]
        {
            let c = p.coordinates(wi, wo);
            let (wi2, wo2) = p.directions(c);
            // Isotropy: the pair is recovered up to a rotation about the normal, so compare
            // what is invariant: both polar angles and the angle between the directions.
            let (a, b) = (p.coordinates(wi2, wo2), c);
            for k in 0..3 {
                assert!((a[k] - b[k]).abs() < 1e-9, "{a:?} vs {b:?}");
            }
            assert!((dot(wi, wo) - dot(wi2, wo2)).abs() < 1e-9);
            // Reciprocity: swapping ω_i and ω_o lands in the same bin after the φ_d fold.
            let swapped = p.coordinates(wo, wi);
            assert!(
                (swapped[0] - c[0]).abs() < 1e-9
                    && (swapped[1] - c[1]).abs() < 1e-9
                    && (swapped[2] - c[2]).abs() < 1e-9
            );
        }
    }

    #[test]
    fn the_highlight_gets_more_bins() {
        let p = Parameterization::Rusinkiewicz;
        let near = p.coordinates(direction(30.0, 0.0), direction(31.0, 180.0));
        // θ_h ≈ 0.5°: with the square-root warp it lands well inside the first of 32 bins' span ×3.
        assert!(near[0] > 0.05 && near[0] < 0.15, "{near:?}");
    }

    #[test]
    fn trilinear_reproduces_a_linear_field() {
        let n = 8;
        let grid: Vec<f32> = (0..n * n * n)
            .map(|i| {
                let c = bin_centre(i, n);
                (2.0 * c[0] + 3.0 * c[1] - c[2]) as f32
            })
            .collect();
        let at = [0.37, 0.52, 0.81];
        assert!((trilinear(&grid, n, at) - (2.0 * 0.37 + 3.0 * 0.52 - 0.81)).abs() < 1e-5);
        assert_eq!(bin_of([0.0, 0.5, 0.999], 4), Some(2 * 4 + 3));
    }
}
