//! The binned bispectral BRRDF (brrdf.npy: pairs × n × n × n, sr⁻¹; mask.npy; resample.json),
//! written by `resample`, read by `render`.
//!
//! Where `resample.json` carries a `highlight` lobe, the BRRDF is that lobe plus the grid:
//! R(ω_i, ω_o) = scale[pair] · f(ω_i, ω_o) + trilinear(brrdf.npy[pair]), with f the microfacet
//! coat reflection D·G₁(ω_i)·G₁(ω_o)·F(ω_i·h)/(4 cosθ_i cosθ_o): D the tabulated `distribution`
//! (GGX of `alpha` without one), Smith G₁ for GGX of `alpha`, unpolarized dielectric Fresnel F
//! of `ior`. The grid alone is then the residual, not the BRRDF.

use crate::acquisition::materials::{dot, fresnel_dielectric, normalize, Coat, Vec3};
use crate::acquisition::spectra::{Excitation, Pair};
use crate::processing::binning::{self, Parameterization};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use stage_api::{Artifact, StageError};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ResampleInfo {
    pub units: String,
    pub layout: String,
    pub parameterization: Parameterization,
    pub bins: usize,
    /// λ_i, λ_o of each row of the tensor (the 170 pairs).
    pub pairs: Vec<Pair>,
    pub material: Option<String>,
    pub solver_iterations_max: usize,
    pub solver_residual_max: f64,
    /// The fitted highlight lobe the grid is a residual of (None: the grid is the BRRDF).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub highlight: Option<HighlightLobe>,
}

/// θ_h up to which a lobe's tabulated distribution is defined; its nodes are uniform in
/// √(θ_h / this), so they crowd at the peak.
pub const DISTRIBUTION_MAX_DEG: f64 = 15.0;

/// An analytic microfacet highlight shared by the pairs with a nonzero `scale` (the diagonal).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HighlightLobe {
    /// GGX α (the square of the perceptual roughness): of the shadowing term, and of the
    /// distribution where no table is given.
    pub alpha: f64,
    /// Refractive index of the dielectric whose Fresnel factor shapes the lobe over θ_d.
    pub ior: f64,
    /// Per pair (as in `pairs`), the lobe's weight: 1 is a perfectly clear, spectrally flat coat.
    pub scale: Vec<f64>,
    /// The measured normal distribution D (sr⁻¹) at nodes θ_h = max·(k/(n−1))², max =
    /// `DISTRIBUTION_MAX_DEG`, linear between nodes; past max, GGX's tail scaled to meet the last
    /// node. Empty: GGX.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub distribution: Vec<f64>,
}

impl HighlightLobe {
    pub fn coat(&self) -> Coat {
        Coat { ior: self.ior, alpha: self.alpha }
    }

    /// The normal distribution D at cosθ_h.
    pub fn distribution_at(&self, cos_h: f64) -> f64 {
        let coat = self.coat();
        let nodes = self.distribution.len();
        if nodes < 2 {
            return coat.ggx_d(cos_h);
        }
        let (theta, max) = (cos_h.clamp(-1.0, 1.0).acos(), DISTRIBUTION_MAX_DEG.to_radians());
        if theta >= max {
            return coat.ggx_d(cos_h) * self.distribution[nodes - 1] / coat.ggx_d(max.cos());
        }
        let x = (theta / max).sqrt() * (nodes - 1) as f64;
        let k = (x as usize).min(nodes - 2);
        let t = x - k as f64;
        (1.0 - t) * self.distribution[k] + t * self.distribution[k + 1]
    }

    /// The lobe's shape D·G₁·G₁·F/(4 cosθ_i cosθ_o) at (ω_i, ω_o), sr⁻¹, before a pair's scale.
    pub fn shape(&self, wi: Vec3, wo: Vec3) -> f64 {
        let (ci, co) = (wi[2], wo[2]);
        if ci <= 0.0 || co <= 0.0 {
            return 0.0;
        }
        let h = normalize([wi[0] + wo[0], wi[1] + wo[1], wi[2] + wo[2]]);
        let f = fresnel_dielectric(dot(wi, h), self.ior);
        self.distribution_at(h[2]) * self.coat().shadowing(ci, co) * f / (4.0 * ci * co)
    }

    /// The lobe of pair `pair` at (ω_i, ω_o), sr⁻¹.
    pub fn value(&self, pair: usize, wi: Vec3, wo: Vec3) -> f64 {
        match self.scale.get(pair) {
            Some(&s) if s != 0.0 => s * self.shape(wi, wo),
            _ => 0.0,
        }
    }
}

/// The binned BRRDF as the renderer will use it: multilinear lookup per pair.
pub struct BinnedBrrdf {
    pub info: ResampleInfo,
    pub tensor: Vec<f32>,
}

impl BinnedBrrdf {
    pub fn read(artifact: &Artifact) -> Result<BinnedBrrdf, StageError> {
        Ok(BinnedBrrdf { info: artifact.json("resample.json")?, tensor: artifact.npy::<f32>("brrdf.npy")?.data })
    }

    /// R[o][i] of pair `pair` at directions (ω_i, ω_o) in the local frame, trilinear in the bins.
    pub fn lookup(&self, pair: usize, wi: Vec3, wo: Vec3) -> f64 {
        if wi[2] <= 0.0 || wo[2] <= 0.0 {
            return 0.0;
        }
        let cells = self.info.bins.pow(3);
        let coordinates = self.info.parameterization.coordinates(wi, wo);
        let lobe = self.info.highlight.as_ref().map_or(0.0, |h| h.value(pair, wi, wo));
        lobe + binning::trilinear(&self.tensor[pair * cells..(pair + 1) * cells], self.info.bins, coordinates)
    }
}

impl BinnedBrrdf {
    /// The wavelength-preserving part (the diagonal pairs) in linear sRGB, as a MERL file.
    pub fn merl(&self) -> Vec<u8> {
        let diagonal: Vec<(usize, f64)> = self
            .info
            .pairs
            .iter()
            .enumerate()
            .filter(|(_, p)| p.excitation == Excitation::Band(p.emission))
            .map(|(k, p)| (k, p.emission))
            .collect();
        let weights = crate::acquisition::merl::band_rgb_weights(&diagonal.iter().map(|d| d.1).collect::<Vec<_>>());
        let rgb: Vec<[f64; 3]> = (0..90 * 90 * 180)
            .into_par_iter()
            .map(|index| {
                let (h, d, p) = (index / (90 * 180), (index / 180) % 90, index % 180);
                let (wi, wo) =
                    Parameterization::Rusinkiewicz.directions(crate::acquisition::merl::bin_coordinates(h, d, p));
                if !crate::acquisition::merl::above_surface(wi, wo) {
                    return [0.0; 3];
                }
                let mut value = [0.0; 3];
                for ((pair, _), w) in diagonal.iter().zip(&weights) {
                    let r = self.lookup(*pair, wi, wo);
                    for c in 0..3 {
                        value[c] += w[c] * r;
                    }
                }
                value
            })
            .collect();
        crate::acquisition::merl::encode(|h, d, p| rgb[p + 180 * d + 180 * 90 * h])
    }
}
