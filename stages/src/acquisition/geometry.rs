//! Geometry of the gonioreflectometer: a sphere on a turntable with the camera on the same arm
//! and the light fixed, so the turntable angle α is the angle between the directions to the
//! light and to the camera, seen from the sphere's centre (Hullin et al. 2010, Fig. 3).
//!
//! Frame (fixed to the arm, millimetres): sphere centre at the origin; camera at (0, 0, D)
//! looking along −z, image x to the right (+x), image y downwards (−y); distant light from
//! direction l(α) = (sin α, 0, cos α). Pinhole intrinsics in pixels: focal length f, principal
//! point (W/2, H/2); pixel (u, v) is sampled at its centre (u + ½, v + ½).

use crate::acquisition::materials::{dot, normalize, Vec3};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Setup {
    pub width: usize,
    pub height: usize,
    pub focal_px: f64,
    pub cx: f64,
    pub cy: f64,
    pub camera_distance_mm: f64,
    pub sphere_radius_mm: f64,
}

impl Setup {
    /// The default rig: a 25 mm sphere 600 mm from the camera, filling 90 % of the image width.
    pub fn new(width: usize, height: usize) -> Setup {
        let (radius, distance): (f64, f64) = (25.0, 600.0);
        let half_angle = (radius / distance).asin();
        let focal_px = 0.45 * width.min(height) as f64 / half_angle.tan();
        Setup {
            width,
            height,
            focal_px,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            camera_distance_mm: distance,
            sphere_radius_mm: radius,
        }
    }

    /// Direction towards the light at turntable angle α.
    pub fn light_direction(angle_deg: f64) -> Vec3 {
        let a = angle_deg.to_radians();
        [a.sin(), 0.0, a.cos()]
    }

    /// The surface sample a pixel sees, if it sees the sphere.
    pub fn pixel(&self, u: usize, v: usize, angle_deg: f64) -> Option<PixelSample> {
        let d =
            normalize([(u as f64 + 0.5 - self.cx) / self.focal_px, -(v as f64 + 0.5 - self.cy) / self.focal_px, -1.0]);
        let camera = [0.0, 0.0, self.camera_distance_mm];
        let b = dot(camera, d);
        let c = dot(camera, camera) - self.sphere_radius_mm * self.sphere_radius_mm;
        let discriminant = b * b - c;
        if discriminant < 0.0 {
            return None;
        }
        let t = -b - discriminant.sqrt();
        let p = [camera[0] + t * d[0], camera[1] + t * d[1], camera[2] + t * d[2]];
        let normal = normalize(p);
        let wo = [-d[0], -d[1], -d[2]];
        let wi = Setup::light_direction(angle_deg);
        let (tangent, bitangent) = tangent_frame(normal);
        let local = |w: Vec3| [dot(w, tangent), dot(w, bitangent), dot(w, normal)];
        Some(PixelSample { normal, wi: local(wi), wo: local(wo), wi_world: wi, wo_world: wo })
    }

    /// Every pixel's sample, row by row; computed in parallel (calibration asks for one angle's
    /// pixels many times over, and each is a few trigonometric calls).
    pub fn pixels(&self, angle_deg: f64) -> Vec<Option<PixelSample>> {
        use rayon::prelude::*;
        (0..self.width * self.height)
            .into_par_iter()
            .map(|p| self.pixel(p % self.width, p / self.width, angle_deg))
            .collect()
    }
}

/// What one pixel sees: the surface normal (also the point on the unit sphere) and the
/// directions to light and camera, in the surface's local frame (normal = +z) and in the world.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PixelSample {
    pub normal: Vec3,
    pub wi: Vec3,
    pub wo: Vec3,
    pub wi_world: Vec3,
    pub wo_world: Vec3,
}

/// A tangent frame for a normal (isotropic materials: any orthonormal frame serves).
pub fn tangent_frame(n: Vec3) -> (Vec3, Vec3) {
    let helper = if n[0].abs() < 0.9 { [1.0, 0.0, 0.0] } else { [0.0, 1.0, 0.0] };
    let t = normalize(cross(helper, n));
    (t, cross(n, t))
}

fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sphere_fills_ninety_percent_of_the_width() {
        let setup = Setup::new(128, 128);
        let row: Vec<bool> = (0..128).map(|u| setup.pixel(u, 64, 90.0).is_some()).collect();
        let covered = row.iter().filter(|&&x| x).count();
        assert!((113..=117).contains(&covered), "{covered}");
    }

    #[test]
    fn centre_pixel_looks_straight_at_the_sphere() {
        let setup = Setup::new(64, 64);
        let s = setup.pixel(32, 32, 60.0).unwrap();
        assert!(s.wo[2] > 0.999);
        assert!((s.wi[2] - 60f64.to_radians().cos()).abs() < 0.02);
    }
}
