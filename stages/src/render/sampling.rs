//! Importance sampling of the material lobe (local frame, normal +z): a mixture of a cosine lobe
//! and a GGX half-vector lobe, with its density for multiple importance sampling.

use super::representation::Lobe;
use crate::acquisition::materials::Vec3;
use std::f64::consts::PI;

fn ggx_d(alpha: f64, cos_h: f64) -> f64 {
    let a2 = alpha * alpha;
    let d = cos_h * cos_h * (a2 - 1.0) + 1.0;
    a2 / (PI * d * d)
}

/// Density per steradian of sampling ω_i given ω_o.
pub fn pdf(lobe: Lobe, wo: Vec3, wi: Vec3) -> f64 {
    if wi[2] <= 0.0 || wo[2] <= 0.0 {
        return 0.0;
    }
    let cosine = wi[2] / PI;
    if lobe.glossy_fraction <= 0.0 {
        return cosine;
    }
    let h = crate::acquisition::materials::normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
    let glossy = ggx_d(lobe.alpha, h[2]) * h[2] / (4.0 * crate::acquisition::materials::dot(wo, h).abs().max(1e-12));
    (1.0 - lobe.glossy_fraction) * cosine + lobe.glossy_fraction * glossy
}

/// A direction ω_i and its density, or None when the sample falls below the surface.
pub fn sample(lobe: Lobe, wo: Vec3, u: [f64; 3]) -> Option<(Vec3, f64)> {
    let wi = if u[0] >= lobe.glossy_fraction {
        let r = u[1].sqrt();
        let phi = 2.0 * PI * u[2];
        [r * phi.cos(), r * phi.sin(), (1.0 - u[1]).max(0.0).sqrt()]
    } else {
        let tan2 = lobe.alpha * lobe.alpha * u[1] / (1.0 - u[1]).max(1e-12);
        let cos_h = 1.0 / (1.0 + tan2).sqrt();
        let sin_h = (1.0 - cos_h * cos_h).max(0.0).sqrt();
        let phi = 2.0 * PI * u[2];
        let h = [sin_h * phi.cos(), sin_h * phi.sin(), cos_h];
        let k = 2.0 * crate::acquisition::materials::dot(wo, h);
        [k * h[0] - wo[0], k * h[1] - wo[1], k * h[2] - wo[2]]
    };
    let density = pdf(lobe, wo, wi);
    (wi[2] > 0.0 && density > 0.0).then_some((wi, density))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// The density integrates to the probability of landing above the surface, and the
    /// sampled histogram matches it (E[g/pdf] = ∫g for a test function g).
    #[test]
    fn density_matches_the_sampler() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let wo = crate::acquisition::materials::normalize([0.4, 0.1, 0.9]);
        for lobe in [Lobe { glossy_fraction: 0.0, alpha: 1.0 }, Lobe { glossy_fraction: 0.5, alpha: 0.1 }] {
            // ∫ cosθ dω over the hemisphere is π; samples lost below the surface do not bias it.
            let n = 400_000;
            let mut estimate = 0.0;
            for _ in 0..n {
                if let Some((wi, p)) = sample(lobe, wo, [rng.random(), rng.random(), rng.random()]) {
                    estimate += wi[2] / p;
                }
            }
            let estimate = estimate / n as f64;
            assert!((estimate / PI - 1.0).abs() < 0.02, "{lobe:?}: {estimate}");
            // ∫ pdf dω over the hemisphere by uniform sampling.
            let mut integral = 0.0;
            for _ in 0..n {
                let z: f64 = rng.random();
                let a: f64 = rng.random_range(0.0..2.0 * PI);
                let r = (1.0 - z * z).sqrt();
                integral += pdf(lobe, wo, [r * a.cos(), r * a.sin(), z]) * 2.0 * PI;
            }
            let integral = integral / n as f64;
            assert!(integral <= 1.02 && integral > 0.9, "{lobe:?}: {integral}");
        }
    }
}
