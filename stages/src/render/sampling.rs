//! Importance sampling of the material lobe (local frame, normal +z): a mixture of a cosine lobe
//! and a GGX half-vector lobe, with its density for multiple importance sampling.

use super::representation::Lobe;
use super::vector::{self, Vec3};
use std::f64::consts::PI;

#[inline(always)]
fn ggx_d(alpha: f64, cos_h: f64) -> f64 {
    let a2 = alpha * alpha;
    let d = cos_h * cos_h * (a2 - 1.0) + 1.0;
    a2 / (PI * d * d)
}

/// Density per steradian of sampling ω_i given ω_o. Written without early returns (both lobes
/// are evaluated, the result selected) so that four lanes of it compile to vector instructions.
#[inline(always)]
pub fn pdf(lobe: Lobe, wo: Vec3, wi: Vec3) -> f64 {
    let cosine = wi[2] / PI;
    let h = vector::normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
    let glossy = ggx_d(lobe.alpha, h[2]) * h[2] / (4.0 * vector::dot(wo, h).abs().max(1e-12));
    let mixed = if lobe.glossy_fraction <= 0.0 {
        cosine
    } else {
        (1.0 - lobe.glossy_fraction) * cosine + lobe.glossy_fraction * glossy
    };
    if wi[2] <= 0.0 || wo[2] <= 0.0 {
        0.0
    } else {
        mixed
    }
}

/// `pdf` of a lobe without a glossy part (`glossy_fraction` ≤ 0), the same value without the
/// half vector.
#[inline(always)]
pub fn cosine_pdf(wo: Vec3, wi: Vec3) -> f64 {
    if wi[2] <= 0.0 || wo[2] <= 0.0 {
        0.0
    } else {
        wi[2] / PI
    }
}

/// A direction ω_i and its density; the density is 0 when the sample falls below the surface.
/// Both lobes' directions are computed and one selected (vector lanes, as `pdf`).
#[inline(always)]
pub fn sample(lobe: Lobe, wo: Vec3, u: [f64; 3]) -> (Vec3, f64) {
    let (sin, cos) = sin_cos_turns(u[2]);
    let tan2 = lobe.alpha * lobe.alpha * u[1] / (1.0 - u[1]).max(1e-12);
    let cos_h = 1.0 / (1.0 + tan2).sqrt();
    let sin_h = (1.0 - cos_h * cos_h).max(0.0).sqrt();
    let h = [sin_h * cos, sin_h * sin, cos_h];
    let k = 2.0 * vector::dot(wo, h);
    let glossy = [k * h[0] - wo[0], k * h[1] - wo[1], k * h[2] - wo[2]];
    let wi = if u[0] >= lobe.glossy_fraction { cosine_direction(u[1], sin, cos) } else { glossy };
    let density = if lobe.glossy_fraction <= 0.0 { cosine_pdf(wo, wi) } else { pdf(lobe, wo, wi) };
    (wi, if wi[2] > 0.0 && density > 0.0 { density } else { 0.0 })
}

/// `sample` of a lobe without a glossy part: the same direction and density.
#[inline(always)]
pub fn sample_cosine(wo: Vec3, u: [f64; 3]) -> (Vec3, f64) {
    let (sin, cos) = sin_cos_turns(u[2]);
    let wi = cosine_direction(u[1], sin, cos);
    let density = cosine_pdf(wo, wi);
    (wi, if wi[2] > 0.0 && density > 0.0 { density } else { 0.0 })
}

/// The cosine lobe's direction for radius² `u` and the azimuth's sine and cosine.
#[inline(always)]
fn cosine_direction(u: f64, sin: f64, cos: f64) -> Vec3 {
    let r = u.sqrt();
    [r * cos, r * sin, (1.0 - u).max(0.0).sqrt()]
}

/// A direction uniform over the sphere (y up, as the environment maps' axes).
#[inline(always)]
pub fn uniform_sphere(u0: f64, u1: f64) -> Vec3 {
    let z = 1.0 - 2.0 * u0;
    let r = (1.0 - z * z).max(0.0).sqrt();
    let (sin, cos) = sin_cos_turns(u1);
    [r * cos, z, r * sin]
}

/// Taylor coefficients of sin(r)/r and cos(r) in r², highest power first (Horner's order).
const SIN_TAYLOR: [f64; 8] = [
    -1.0 / 1_307_674_368_000.0,
    1.0 / 6_227_020_800.0,
    -1.0 / 39_916_800.0,
    1.0 / 362_880.0,
    -1.0 / 5_040.0,
    1.0 / 120.0,
    -1.0 / 6.0,
    1.0,
];
const COS_TAYLOR: [f64; 9] = [
    1.0 / 20_922_789_888_000.0,
    -1.0 / 87_178_291_200.0,
    1.0 / 479_001_600.0,
    -1.0 / 3_628_800.0,
    1.0 / 40_320.0,
    -1.0 / 720.0,
    1.0 / 24.0,
    -0.5,
    1.0,
];

/// sin and cos of 2π·`turns`, within an ulp or two of libm's for the sampler's [0, 1): the
/// angle is reduced to the nearest quarter turn (exactly: a multiple of 1/4 off `turns`), the
/// remainder of at most π/4 goes through Taylor polynomials (sin to r¹⁵, cos to r¹⁶; the first
/// terms left out are below 5·10⁻¹⁷) and the quarter turns swap and negate the results. Written
/// with selects, not calls, so that four lanes of it compile to vector instructions, where
/// libm's `sin_cos` is a call per lane.
#[inline(always)]
pub fn sin_cos_turns(turns: f64) -> (f64, f64) {
    let quarter = (turns * 4.0 + 0.5).floor();
    let r = (turns - quarter * 0.25) * (2.0 * PI);
    let x = r * r;
    let (mut sin, mut cos) = (0.0, 0.0);
    for c in SIN_TAYLOR {
        sin = sin * x + c;
    }
    for c in COS_TAYLOR {
        cos = cos * x + c;
    }
    let (sin, cos) = (r * sin, cos);
    // The quarter turn k = quarter mod 4: sin(r + kπ/2) and cos(r + kπ/2).
    let k = quarter - 4.0 * (quarter * 0.25).floor();
    let odd = k == 1.0 || k == 3.0;
    let (s, c) = if odd { (cos, sin) } else { (sin, cos) };
    let s = if k >= 2.0 { -s } else { s };
    let c = if k == 1.0 || k == 2.0 { -c } else { c };
    (s, c)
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
                let (wi, p) = sample(lobe, wo, [rng.random(), rng.random(), rng.random()]);
                if p > 0.0 {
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

    /// The polynomial sine and cosine against libm's over the sampler's range.
    #[test]
    fn sin_cos_of_turns_match_libm_to_the_rounding_of_its_argument() {
        let mut worst: f64 = 0.0;
        for k in 0..200_000 {
            let turns = k as f64 / 200_000.0;
            let (sin, cos) = sin_cos_turns(turns);
            let (sin_libm, cos_libm) = (2.0 * PI * turns).sin_cos();
            worst = worst.max((sin - sin_libm).abs()).max((cos - cos_libm).abs());
        }
        // libm's own argument 2π·turns is rounded once (up to 4.4·10⁻¹⁶ near a full turn).
        assert!(worst < 1e-15, "largest difference {worst:e}");
        for turns in [0.0, 0.25, 0.5, 0.75] {
            let (sin, cos) = sin_cos_turns(turns);
            assert!((sin - (2.0 * PI * turns).sin()).abs() < 1e-15 && (cos - (2.0 * PI * turns).cos()).abs() < 1e-15);
        }
        assert_eq!(sin_cos_turns(0.0), (0.0, 1.0));
    }
}
