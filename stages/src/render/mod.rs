//! `render`: pictures of a bispectral BRRDF (measured or analytic) in a scene, and the paper's
//! comparison against reduced models (Figures 1, 11–14): the same scene rendered with the full
//! bispectral representation and with the spectral, RGB×RGB and RGB reductions, ΔE2000 of each
//! against the bispectral picture, and — given an error budget — the cheapest representation per
//! material that meets it.

// Band and colour-channel loops index several arrays at once; indices read better there.
#![allow(clippy::needless_range_loop)]

pub mod budget;
pub mod colour;
pub mod environment;
pub mod integrator;
pub mod light_spectra;
pub mod output;
pub mod random;
pub mod representation;
pub mod sampling;
pub mod scene;
pub mod trace;
pub mod vector;

use crate::acquisition::material_spec;
use crate::acquisition::materials::{self, Material};
use crate::schema::brrdf::BinnedBrrdf;
use integrator::{Image, Settings};
use rayon::prelude::*;
use representation::{Lobe, MeasuredBrrdf, Reduction, Representation};
use scene::{CameraParams, GroundParams, LightParams, Scene, SphereParams};
use serde::{Deserialize, Serialize};
use stage_api::npy::Array;
use stage_api::{Artifact, Context, Inputs, JobResources, Outputs, ParamError, Params, Port, StageError, StageKind};
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Instant;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderParams {
    pub width: usize,
    pub height: usize,
    /// Camera samples per pixel (each with one sample per light and one material sample).
    pub samples: usize,
    pub seed: u64,
    pub camera: CameraParams,
    pub spheres: Vec<SphereParams>,
    pub ground: GroundParams,
    pub lights: Vec<LightParams>,
    /// Reduced representations rendered next to the bispectral reference.
    pub compare: Vec<String>,
    /// If set: choose per sphere the cheapest representation whose ΔE2000 (95th percentile) stays
    /// within this budget, and render with it.
    pub budget_delta_e: Option<f64>,
    /// GGX α of the importance-sampling lobe for measured materials (analytic ones use their
    /// coat). Unset: the α of the binned BRRDF's fitted highlight lobe, or 0.05 without one.
    pub sampling_alpha: Option<f64>,
}

/// The importance-sampling lobe's α for a measured material with no fitted highlight.
const DEFAULT_SAMPLING_ALPHA: f64 = 0.05;

impl Default for RenderParams {
    fn default() -> Self {
        RenderParams {
            width: 256,
            height: 192,
            samples: 32,
            seed: 1,
            camera: CameraParams::default(),
            spheres: scene::default_objects(),
            ground: GroundParams::default(),
            lights: scene::default_lights(),
            compare: vec!["spectral".into(), "rgbxrgb".into(), "rgb".into()],
            budget_delta_e: None,
            sampling_alpha: None,
        }
    }
}

impl Params for RenderParams {
    fn validate(&self) -> Result<(), ParamError> {
        if !(1..=8192).contains(&self.width) || !(1..=8192).contains(&self.height) {
            return Err(ParamError::new("width", "width and height must be between 1 and 8192 pixels"));
        }
        if !(1..=1 << 20).contains(&self.samples) {
            return Err(ParamError::new("samples", "must be between 1 and 1048576 per pixel"));
        }
        if self.spheres.is_empty() {
            return Err(ParamError::new("spheres", "the scene needs at least one sphere"));
        }
        for (k, sphere) in self.spheres.iter().enumerate() {
            if !(sphere.radius > 0.0 && sphere.radius.is_finite()) {
                return Err(ParamError::new("spheres", format!("spheres[{k}].radius must be positive")));
            }
            if sphere.material != material_spec::FROM_INPUT {
                MaterialSource::parse(&sphere.material)
                    .map_err(|m| ParamError::new("spheres", format!("spheres[{k}]: {m}")))?;
            }
        }
        MaterialSource::parse(&self.ground.material).map_err(|m| ParamError::new("ground", m))?;
        scene::build_lights(&self.lights, scene::EnvironmentInput::Unknown)
            .map_err(|m| ParamError::new("lights", m))?;
        scene::Camera::new(&self.camera, self.width, self.height).map_err(|m| ParamError::new("camera", m))?;
        if self.ground.material == "measured" {
            return Err(ParamError::new("ground", "the ground takes an analytic material (e.g. \"grey:0.4\")"));
        }
        for name in &self.compare {
            Reduction::parse(name).map_err(|m| ParamError::new("compare", m))?;
        }
        if let Some(budget) = self.budget_delta_e {
            if !(budget > 0.0 && budget.is_finite()) {
                return Err(ParamError::new("budget_delta_e", "must be a positive ΔE2000, e.g. 1.0"));
            }
        }
        if self.sampling_alpha.is_some_and(|a| !(a > 0.0 && a <= 1.0)) {
            return Err(ParamError::new("sampling_alpha", "must be in (0, 1]"));
        }
        Ok(())
    }
}

/// The material of the `material` input, when a sphere asks for it; an input no sphere uses, or a
/// sphere asking for a missing one, is an error.
fn material_input(params: &RenderParams, inputs: &Inputs) -> Result<Option<Material>, StageError> {
    let wanted = params.spheres.iter().any(|s| s.material == material_spec::FROM_INPUT);
    let port = |message: String| StageError::Input { port: "material".into(), message };
    match (wanted, inputs.optional("material")) {
        (true, Some(artifact)) => material_spec::from_input(artifact).map(|(_, m)| Some(m)).map_err(port),
        (true, None) => Err(port(
            "a sphere has material = \"input\" but no material file is connected: add \
             `inputs = { material = \"<a file stage>\" }`"
                .into(),
        )),
        (false, Some(_)) => Err(port(
            "a material file is connected but no sphere has material = \"input\": \
             set a sphere's material to \"input\" or remove the input"
                .into(),
        )),
        (false, None) => Ok(None),
    }
}

/// Where a sphere's material comes from.
#[derive(Debug, Clone)]
pub enum MaterialSource {
    Measured,
    /// Shared, so that its representations share their angular terms in a fused render.
    Analytic(Arc<Material>),
}

impl MaterialSource {
    pub fn parse(name: &str) -> Result<MaterialSource, String> {
        if name == "measured" {
            return Ok(MaterialSource::Measured);
        }
        if let Some(albedo) = name.strip_prefix("grey:") {
            return match albedo.parse::<f64>() {
                Ok(a) if (0.0..=1.0).contains(&a) => Ok(MaterialSource::Analytic(Arc::new(materials::grey(a)))),
                _ => Err(format!("`{name}`: the albedo after `grey:` must be a number from 0 to 1")),
            };
        }
        materials::by_name(name).map(|m| MaterialSource::Analytic(Arc::new(m))).ok_or_else(|| {
            format!(
                "unknown material `{name}`; use `measured` (the brrdf input), `grey:<albedo>` or one of: {}",
                materials::LIBRARY.join(", ")
            )
        })
    }
}

pub struct Render;

impl StageKind for Render {
    const KIND: &'static str = "render";
    const VERSION: u32 = 2;
    const DESCRIPTION: &'static str = "Renders spheres of measured or analytic bispectral materials under spectral \
                                       lights, and compares the spectral, RGB×RGB and RGB reductions (ΔE2000).";
    type Params = RenderParams;

    fn inputs() -> Vec<Port> {
        vec![
            Port::new("brrdf", "brrdf", "the binned BRRDF for spheres with material = \"measured\"").optional(),
            Port::new("environment", "file", "a latitude–longitude EXR for an environment light with map = \"input\"")
                .optional(),
            Port::new(
                "material",
                "file",
                "a material file (TOML, README \"Materials from files\") for spheres with material = \"input\"",
            )
            .optional(),
        ]
    }
    fn outputs() -> Vec<Port> {
        vec![Port::new(
            "render",
            "render",
            "spectral.exr (S0.<λ>nm, Fichet et al. 2021), reradiation.exr (T.<λ>nm, T.<λi>nm.<λo>nm), render.exr \
             (linear sRGB), render.png, comparison.png and .svg (labelled), <representation>.png, bands.npy / stderr.npy (H × W × 17), \
             render.json",
        )]
    }
    fn job_resources(_params: &RenderParams) -> JobResources {
        JobResources { cpus: 4, memory_mb: 1024, memory_per_input_mb: 16.0, time_limit_minutes: 60 }
    }

    fn run(params: &RenderParams, inputs: &Inputs, ctx: &dyn Context) -> Result<Outputs, StageError> {
        let job = Job::new(params, inputs)?;
        job.run(ctx)
    }
}

/// One render stage's work: the scene, its materials, and the renders it needs.
pub struct Job<'a> {
    params: &'a RenderParams,
    pub scene: Scene,
    sources: Vec<MaterialSource>,
    measured: Option<MeasuredBrrdf>,
    ground: Option<Representation>,
    excited: [bool; colour::EXCITATION_BANDS],
}

/// A finished render of one assignment of representations.
pub struct Rendered {
    pub image: Image,
    /// CPU seconds a render of this assignment alone takes: the tracing (shared in a fused
    /// render) and its own shading, summed over the worker threads.
    pub seconds: f64,
    pub representations: Vec<Representation>,
    /// What the representations were, kept when their tables are dropped.
    pub described: Vec<Described>,
}

/// A representation's name and cost model, without its tables.
#[derive(Debug, Clone)]
pub struct Described {
    pub reduction: Reduction,
    pub name: String,
    pub coefficients: usize,
    pub cost: f64,
}

impl Described {
    pub fn of(representation: &Representation) -> Described {
        Described {
            reduction: representation.reduction,
            name: representation.name(),
            coefficients: representation.coefficients(),
            cost: representation.cost(),
        }
    }
}

/// The renders of several assignments, and what their passes cost.
pub struct RenderedAll {
    pub renders: Vec<Rendered>,
    /// Traced passes: one per set of assignments sampled alike.
    pub passes: usize,
    pub wall_seconds: f64,
    /// CPU seconds of tracing over all passes.
    pub tracing_seconds: f64,
}

impl Rendered {
    /// The image and time without the representations' tables (tens of megabytes each at 32³
    /// bins): what a comparison keeps of a render once it is done.
    pub fn image_only(self) -> Rendered {
        Rendered { representations: vec![], ..self }
    }
}

impl<'a> Job<'a> {
    pub fn new(params: &'a RenderParams, inputs: &Inputs) -> Result<Job<'a>, StageError> {
        let failed = StageError::Failed;
        let environment_file = match inputs.optional("environment") {
            None => scene::EnvironmentInput::NotConnected,
            Some(artifact) => {
                if artifact.files.len() != 1 {
                    return Err(StageError::Input {
                        port: "environment".into(),
                        message: format!(
                            "holds {} files; connect a `file` stage whose path is one EXR",
                            artifact.files.len()
                        ),
                    });
                }
                let (name, bytes) = artifact.files.iter().next().expect("one file");
                scene::EnvironmentInput::File(name, bytes)
            }
        };
        let (lights, environment) = scene::build_lights(&params.lights, environment_file).map_err(failed)?;
        let camera = scene::Camera::new(&params.camera, params.width, params.height).map_err(failed)?;
        let spheres = params.spheres.iter().map(|s| scene::Sphere { centre: s.centre, radius: s.radius }).collect();
        let ground_quad = params.ground_quad();
        let scene = Scene { camera, spheres, ground: ground_quad, lights, environment };
        let from_file = material_input(params, inputs)?;
        let sources: Vec<MaterialSource> = params
            .spheres
            .iter()
            .map(|s| match &from_file {
                Some(material) if s.material == material_spec::FROM_INPUT => {
                    Ok(MaterialSource::Analytic(Arc::new(material.clone())))
                }
                _ => MaterialSource::parse(&s.material),
            })
            .collect::<Result<_, _>>()
            .map_err(failed)?;
        let needs_measured = sources.iter().any(|s| matches!(s, MaterialSource::Measured));
        let measured = match (needs_measured, inputs.optional("brrdf")) {
            (false, _) => None,
            (true, None) => {
                return Err(StageError::Input {
                    port: "brrdf".into(),
                    message: "a sphere has material = \"measured\" but no binned BRRDF is connected; add \
                              `inputs = { brrdf = \"<a resample stage>\" }` or name a library material"
                        .into(),
                })
            }
            (true, Some(artifact)) => Some(
                MeasuredBrrdf::from_binned(&BinnedBrrdf::read(artifact)?)
                    .map_err(|message| StageError::Input { port: "brrdf".into(), message })?,
            ),
        };
        let peak = scene.light_peak();
        let strongest = peak.iter().copied().fold(0.0, f64::max);
        let excited = peak.map(|p| p > 1e-4 * strongest);
        let ground = match MaterialSource::parse(&params.ground.material).map_err(failed)? {
            MaterialSource::Analytic(m) if scene.ground.is_some() => {
                let ground = Representation::analytic(&m, Reduction::Bispectral, &excited).map_err(failed)?;
                Some(ground.lit_by(&scene.fixed_light_spectra()))
            }
            _ => None,
        };
        Ok(Job { params, scene, sources, measured, ground, excited })
    }

    pub fn settings(&self) -> Settings {
        Settings {
            width: self.params.width,
            height: self.params.height,
            samples: self.params.samples,
            seed: self.params.seed,
        }
    }

    /// The representation of sphere `k` under a reduction, or None where it does not apply
    /// (PCA of an analytic material).
    pub fn representation(&self, k: usize, reduction: Reduction) -> Option<Representation> {
        match &self.sources[k] {
            MaterialSource::Measured => {
                Some(Representation::measured(self.measured.as_ref()?, reduction, &self.excited, self.measured_lobe()))
            }
            MaterialSource::Analytic(m) => Representation::analytic_shared(m, reduction, &self.excited).ok(),
        }
    }

    /// Renders with one representation per sphere.
    pub fn render(
        &self,
        representations: Vec<Representation>,
        ctx: &dyn Context,
        progress: &Progress,
    ) -> Result<Rendered, StageError> {
        let mut rendered = self.render_all(vec![representations], ctx, progress)?;
        Ok(rendered.renders.remove(0))
    }

    /// Renders every assignment (one representation per sphere each), tracing once for all
    /// assignments that sample the spheres alike (`integrator::render_fused`): the images are
    /// those of separate renders, the time is not.
    pub fn render_all(
        &self,
        assignments: Vec<Vec<Representation>>,
        ctx: &dyn Context,
        progress: &Progress,
    ) -> Result<RenderedAll, StageError> {
        let start = Instant::now();
        let spectra = self.scene.fixed_light_spectra();
        // Contracting a 32³ grid with a light takes tens of milliseconds: in parallel.
        let assignments: Vec<Vec<Representation>> =
            assignments.into_par_iter().map(|a| a.into_par_iter().map(|r| r.lit_by(&spectra)).collect()).collect();
        let lobes = |a: &[Representation]| -> Vec<representation::Lobe> { a.iter().map(|r| r.lobe).collect() };
        let mut groups: Vec<(Vec<representation::Lobe>, Vec<usize>)> = vec![];
        for (a, assignment) in assignments.iter().enumerate() {
            let key = lobes(assignment);
            match groups.iter_mut().find(|(lobes, _)| *lobes == key) {
                Some((_, members)) => members.push(a),
                None => groups.push((key, vec![a])),
            }
        }
        let mut renders: Vec<Option<Rendered>> = assignments.iter().map(|_| None).collect();
        let mut tracing_seconds = 0.0;
        let mut slots: Vec<Option<Vec<Representation>>> = assignments.into_iter().map(Some).collect();
        for (_, members) in &groups {
            let group: Vec<Vec<Representation>> =
                members.iter().map(|&a| slots[a].take().expect("each assignment is in one group")).collect();
            let materials: Vec<Vec<&Representation>> = group.iter().map(|a| self.surface_materials(a)).collect();
            let materials: Vec<&[&Representation]> = materials.iter().map(|m| m.as_slice()).collect();
            let row_done = || {
                progress.rows(ctx, members.len() as u64);
                !ctx.cancelled()
            };
            let (images, timing) = integrator::render_fused(&self.scene, &materials, &self.settings(), &row_done)
                .ok_or(StageError::Cancelled)?;
            tracing_seconds += timing.tracing;
            for (((&a, image), representations), shading) in members.iter().zip(images).zip(group).zip(timing.shading) {
                let described = representations.iter().map(Described::of).collect();
                renders[a] = Some(Rendered { image, seconds: timing.tracing + shading, representations, described });
            }
        }
        Ok(RenderedAll {
            renders: renders.into_iter().map(|r| r.expect("every assignment rendered")).collect(),
            passes: groups.len(),
            wall_seconds: start.elapsed().as_secs_f64(),
            tracing_seconds,
        })
    }

    /// The material of every surface, indexed as the scene numbers them: the spheres' then the
    /// ground's.
    fn surface_materials<'r>(&'r self, spheres: &'r [Representation]) -> Vec<&'r Representation> {
        spheres.iter().chain(self.ground.as_ref()).collect()
    }

    /// Every sphere under the same reduction (bispectral where it does not apply).
    pub fn uniform_assignment(&self, reduction: Reduction) -> Vec<Representation> {
        (0..self.sources.len())
            .map(|k| {
                self.representation(k, reduction)
                    .or_else(|| self.representation(k, Reduction::Bispectral))
                    .expect("bispectral always applies")
            })
            .collect()
    }

    fn measured_lobe(&self) -> Lobe {
        let fitted = self.measured.as_ref().and_then(|m| m.highlight.as_ref()).map(|h| h.alpha.clamp(0.005, 1.0));
        Lobe { glossy_fraction: 0.5, alpha: self.params.sampling_alpha.or(fitted).unwrap_or(DEFAULT_SAMPLING_ALPHA) }
    }

    /// Pixels whose centre sees a sphere of the measured material.
    fn measured_mask(&self, image: &Image) -> Vec<bool> {
        image
            .surface
            .iter()
            .map(|&s| s >= 0 && matches!(self.sources.get(s as usize), Some(MaterialSource::Measured)))
            .collect()
    }

    /// Pixels whose centre sees a sphere (not the ground or the sky).
    pub fn sphere_mask(&self, image: &Image) -> Vec<bool> {
        image.surface.iter().map(|&s| s >= 0 && (s as usize) < self.sphere_count()).collect()
    }

    pub fn sphere_count(&self) -> usize {
        self.sources.len()
    }

    /// comparison.svg / .png: every representation beside the reference with its ΔE2000, the
    /// analytic original last where the scene has one.
    fn comparison_figure(
        &self,
        reference: &Image,
        sheet: &[(Reduction, Vec<f64>)],
        rendered: &BTreeMap<Reduction, Rendered>,
        analytic: Option<&(Image, Vec<f64>, f64, f64)>,
        exposure: f64,
    ) -> Result<crate::images::figure::Drawn, StageError> {
        let mask = self.sphere_mask(reference);
        let mut rows = vec![output::SheetRow { name: "bispectral".into(), image: reference, delta_e: None }];
        for (reduction, map) in sheet {
            let (mean, p95) = masked_stats(map, &mask);
            let against = "vs bispectral, sphere pixels".to_string();
            let delta_e = Some(output::DeltaE { map, mean, p95, against });
            rows.push(output::SheetRow { name: reduction.name(), image: &rendered[reduction].image, delta_e });
        }
        if let Some((image, map, mean, p95)) = analytic {
            let against = "vs bispectral, measured spheres".to_string();
            let delta_e = Some(output::DeltaE { map, mean: *mean, p95: *p95, against });
            rows.push(output::SheetRow { name: "analytic original".into(), image, delta_e });
        }
        let (title, notes) = self.describe();
        output::comparison_figure(&title, notes, &rows, exposure, 10.0).map_err(StageError::Failed)
    }

    /// A figure's title and notes: the spheres, the lights, the sampling.
    fn describe(&self) -> (String, Vec<String>) {
        let mut spectra: Vec<&str> = self.params.lights.iter().map(|l| l.spectrum_name()).collect();
        spectra.dedup();
        let materials: Vec<String> = self
            .params
            .spheres
            .iter()
            .zip(&self.sources)
            .map(|(s, source)| match (s.material.as_str(), source) {
                ("measured", _) => "measured BRRDF (brrdf input)".to_string(),
                // A material file is named by the name it gives itself: a copy of a built-in draws
                // the same figure as the built-in.
                (_, MaterialSource::Analytic(material)) => material.name.clone(),
                (other, _) => other.to_string(),
            })
            .collect();
        let lights: Vec<String> = self.params.lights.iter().map(|l| l.describe()).collect();
        let p = self.params;
        let notes = vec![
            format!("spheres: {}", materials.join(", ")),
            format!("lights: {}", lights.join("; ")),
            format!(
                "{} × {} px, {} samples per pixel; one exposure (99th percentile of the reference's object luminance) for every row",
                p.width, p.height, p.samples
            ),
        ];
        (format!("Render comparison under {}", spectra.join(" + ")), notes)
    }

    /// How many of the 18 excitation bands some light of the scene reaches.
    pub fn excited_bands(&self) -> usize {
        self.excited.iter().filter(|&&e| e).count()
    }

    pub fn has_measured(&self) -> bool {
        self.measured.is_some()
    }

    fn run(&self, ctx: &dyn Context) -> Result<Outputs, StageError> {
        let compare: Vec<Reduction> = self
            .params
            .compare
            .iter()
            .map(|n| Reduction::parse(n))
            .collect::<Result<_, _>>()
            .map_err(StageError::Failed)?;
        let truth = self.analytic_truth();
        // Every render the stage needs whose assignment is known before any is done, in one
        // fused pass: the reference, the comparisons, the analytic original, the budget's
        // candidates; the budget's choice is rendered after.
        let candidates: Vec<Reduction> = match self.params.budget_delta_e {
            Some(_) => budget::candidates(self).into_iter().filter(|c| !compare.contains(c)).collect(),
            None => vec![],
        };
        let renders = 1 + compare.len() + usize::from(truth.is_some()) + candidates.len();
        let chosen_renders = usize::from(self.params.budget_delta_e.is_some());
        let progress = Progress::new((renders + chosen_renders) as u64 * self.params.height as u64);
        let reductions: Vec<Reduction> = std::iter::once(Reduction::Bispectral)
            .chain(compare.iter().copied())
            .chain(candidates.iter().copied())
            .collect();
        if let Some(measured) = &self.measured {
            // The pca:k representations made next share one projection of the grid.
            let most = reductions.iter().filter_map(|r| if let Reduction::Pca(k) = r { Some(*k) } else { None }).max();
            measured.prepare_components(most.unwrap_or(0));
        }
        let mut assignments: Vec<Vec<Representation>> =
            reductions.par_iter().map(|&r| self.uniform_assignment(r)).collect();
        let has_truth = truth.is_some();
        assignments.extend(truth);
        let all = self.render_all(assignments, ctx, &progress)?;
        let (passes, mut wall_seconds, tracing_seconds) = (all.passes, all.wall_seconds, all.tracing_seconds);
        let mut renders_left = all.renders.into_iter();
        let reference = renders_left.next().expect("the reference is rendered");
        // What is kept of the other renders: their images (their representations' tables are
        // tens of megabytes each at 32³ bins).
        let compared: Vec<Rendered> = renders_left.by_ref().take(compare.len()).map(Rendered::image_only).collect();
        let fresh: Vec<Rendered> = renders_left.by_ref().take(candidates.len()).map(Rendered::image_only).collect();
        let truth_render = if has_truth { renders_left.next().map(Rendered::image_only) } else { None };

        let exposure = output::exposure(&reference.image);
        let mut outputs = Outputs::default();
        let mut summary = Summary { exposure, ..Summary::default() };
        let mut rendered: BTreeMap<Reduction, Rendered> = BTreeMap::new();
        let mut sheet: Vec<(Reduction, Vec<f64>)> = vec![];
        let mut files: Vec<(String, Vec<u8>)> = vec![];
        let mask = self.sphere_mask(&reference.image);
        for (&reduction, r) in compare.iter().zip(compared) {
            let map = output::delta_e_map(&r.image, &reference.image, exposure);
            let (mean, p95) = masked_stats(&map, &mask);
            let tag = metric_tag(reduction);
            outputs = outputs
                .metric(&format!("delta_e_mean_{tag}"), mean)
                .metric(&format!("delta_e_p95_{tag}"), p95)
                .metric(&format!("seconds_{tag}"), r.seconds);
            summary.comparisons.push(Comparison {
                representation: reduction.name(),
                delta_e_mean: mean,
                delta_e_p95: p95,
                per_sphere: per_sphere_stats(&map, &reference.image.surface, self.sphere_count()),
            });
            files.push((format!("{}.png", file_tag(reduction)), output::png(&r.image, exposure)));
            sheet.push((reduction, map));
            rendered.insert(reduction, r);
        }
        // The measured spheres, and their brightest pixels: where the highlight is, for its ΔE
        // and for the noise the importance-sampling lobe leaves there.
        let measured = self.measured_mask(&reference.image);
        let highlight = brightest_of(&reference.image, &measured, BRIGHTEST_SHARE);
        let mut analytic = None;
        if let Some(r) = truth_render {
            let map = output::delta_e_map(&reference.image, &r.image, exposure);
            let (mean, p95) = masked_stats(&map, &measured);
            outputs = outputs.metric("delta_e_mean_vs_analytic", mean).metric("delta_e_p95_vs_analytic", p95);
            let (highlight_mean, highlight_p95) = masked_stats(&map, &highlight);
            outputs = outputs
                .metric("delta_e_mean_vs_analytic_highlight", highlight_mean)
                .metric("delta_e_p95_vs_analytic_highlight", highlight_p95);
            summary.vs_analytic = Some([mean, p95]);
            files.push(("analytic.png".into(), output::png(&r.image, exposure)));
            analytic = Some((r.image, map, mean, p95));
        }
        let mut chosen_passes = 0;
        if let Some(budget_delta_e) = self.params.budget_delta_e {
            rendered.extend(candidates.iter().copied().zip(fresh));
            let report = budget::choose(self, budget_delta_e, &reference, &rendered, ctx, &progress)?;
            wall_seconds += report.chosen_wall_seconds;
            chosen_passes = 1;
            outputs = report.metrics(outputs);
            files.push(("budget.png".into(), output::png(&report.chosen_render.image, exposure)));
            summary.budget = Some(report.table);
        }

        let figure = self.comparison_figure(&reference.image, &sheet, &rendered, analytic.as_ref(), exposure)?;
        let samples =
            ((renders + chosen_renders) as f64) * (self.params.width * self.params.height * self.params.samples) as f64;
        let noise = relative_noise(&reference.image, &mask);
        let noise_highlight = measured.contains(&true).then(|| relative_noise(&reference.image, &highlight));
        summary.representations =
            std::iter::once(Reduction::Bispectral).chain(compare.iter().copied()).map(|r| r.name()).collect();
        summary.sheet_rows = summary.representations.clone();
        if analytic.is_some() {
            summary.sheet_rows.push("analytic original".into());
        }
        let (w, h) = (self.params.width, self.params.height);
        let stderr: Vec<representation::Radiance> = reference.image.variance.iter().map(|v| v.map(f64::sqrt)).collect();
        let mut artifact = Artifact::new("render")
            .with_file("spectral.exr", output::spectral_exr(&reference.image))
            .with_file("render.exr", output::rgb_exr(&reference.image))
            .with_file("reradiation.exr", self.reradiation_exr(&reference))
            .with_file("render.png", output::png(&reference.image, exposure))
            .with_file("comparison.png", figure.png)
            .with_file("comparison.svg", figure.svg.into_bytes())
            .with_npy("bands.npy", &output::bands_npy(&reference.image.radiance, w, h))
            .with_npy("stderr.npy", &output::bands_npy(&stderr, w, h))
            .with_npy(
                "surface.npy",
                &Array::new(vec![h, w], reference.image.surface.iter().map(|&s| s as i64).collect()),
            )
            .with_json("render.json", &summary);
        for (name, bytes) in files {
            artifact = artifact.with_file(&name, bytes);
        }
        if let Some(noise) = noise_highlight {
            outputs = outputs.metric("relative_noise_measured_highlight", noise);
        }
        Ok(outputs
            .metric("seconds_bispectral", reference.seconds)
            .metric("samples_per_second", samples / wall_seconds.max(1e-9))
            .metric("render_passes", (passes + chosen_passes) as f64)
            .metric("seconds_tracing", tracing_seconds)
            .metric("relative_noise", noise)
            .metric("exposure", exposure)
            .with("render", artifact))
    }

    /// Per pixel, the bispectral BRRDF of the surface its centre sees, for light from the first
    /// point or area light (the normal when there is none) towards the camera.
    /// `reradiation.exr`: the matrices are evaluated pixel by pixel into its f32 channels.
    fn reradiation_exr(&self, reference: &Rendered) -> Vec<u8> {
        let materials = self.surface_materials(&reference.representations);
        let (w, h) = (self.params.width, self.params.height);
        let scene = &self.scene;
        output::reradiation_exr_of(w, h, |p| {
            let d = scene.camera.direction((p % w) as f64 + 0.5, (p / w) as f64 + 0.5);
            let Some(scene::Hit::Surface { index, t }) = scene.intersect(scene.camera.position, d) else {
                return None;
            };
            let (point, normal) = scene.surface_point(index, scene.camera.position, d, t);
            let to_light = match scene.lights.first() {
                Some(scene::Light::Point { position, .. }) => vector::normalize(vector::sub(*position, point)),
                Some(scene::Light::Area { quad, .. }) => vector::normalize(vector::sub(quad.point(0.5, 0.5), point)),
                None => normal,
            };
            let frame = vector::Frame::around(normal);
            let (wi, wo) = (frame.to_local(to_light), frame.to_local(vector::scale(d, -1.0)));
            Some(materials[index].matrix(normal, wi, wo))
        })
    }

    /// The measured spheres replaced by the analytic material they were measured from, when the
    /// binned BRRDF names a library material.
    fn analytic_truth(&self) -> Option<Vec<Representation>> {
        let name = self.measured.as_ref()?.material.as_deref()?;
        let material = materials::by_name(name)?;
        let mut truth =
            Representation::analytic_shared(&Arc::new(material), Reduction::Bispectral, &self.excited).ok()?;
        // Sampled like the measured spheres, the two renders share their random directions: the
        // difference is the representation's, not Monte Carlo noise.
        truth.lobe = self.measured_lobe();
        Some(
            (0..self.sphere_count())
                .map(|k| match self.sources[k] {
                    MaterialSource::Measured => truth.clone(),
                    MaterialSource::Analytic(_) => self.representation(k, Reduction::Bispectral).expect("applies"),
                })
                .collect(),
        )
    }
}

impl RenderParams {
    fn ground_quad(&self) -> Option<scene::Quad> {
        let g = &self.ground;
        if !g.enabled {
            return None;
        }
        let s = g.half_size;
        scene::Quad::new([-s, g.height, s], [2.0 * s, 0.0, 0.0], [0.0, 0.0, -2.0 * s])
    }
}

/// The `brrdf` artifact `resample` would write for a complete, noise-free measurement of a
/// material (Rusinkiewicz bins): for tests and benchmarks of the measured path.
pub fn noise_free_brrdf(material: &Material, bins: usize) -> Artifact {
    let binned =
        MeasuredBrrdf::from_material(material, bins, crate::processing::binning::Parameterization::Rusinkiewicz);
    let (pairs, cells) = (representation::pair_positions().len(), bins.pow(3));
    let mut tensor = vec![0.0f32; pairs * cells];
    for cell in 0..cells {
        for p in 0..pairs {
            tensor[p * cells + cell] = binned.values[cell * pairs + p];
        }
    }
    let info = crate::schema::brrdf::ResampleInfo {
        units: "per-band reradiation matrix entries R[o][i], sr⁻¹".into(),
        layout: "brrdf[pair, a, b, c]: noise-free bin-centre values".into(),
        parameterization: crate::processing::binning::Parameterization::Rusinkiewicz,
        bins,
        pairs: crate::acquisition::spectra::all_pairs(),
        material: Some(material.name.clone()),
        solver_iterations_max: 0,
        solver_residual_max: 0.0,
        highlight: None,
    };
    Artifact::new("brrdf")
        .with_json("resample.json", &info)
        .with_npy("brrdf.npy", &Array::new(vec![pairs, bins, bins, bins], tensor))
}

/// Rows rendered over all renders of a stage, reported to the engine's progress bar.
pub struct Progress {
    done: AtomicU64,
    total: u64,
}

impl Progress {
    pub fn new(total: u64) -> Progress {
        Progress { done: AtomicU64::new(0), total }
    }
    /// `rows` more rows done (a fused pass finishes a row of each of its images at once).
    fn rows(&self, ctx: &dyn Context, rows: u64) {
        let done = self.done.fetch_add(rows, Ordering::Relaxed) + rows;
        ctx.progress(done.min(self.total), self.total);
    }
}

/// `pca:3` → `pca3` (metric names are plain identifiers).
pub fn metric_tag(reduction: Reduction) -> String {
    reduction.name().replace(':', "")
}

fn file_tag(reduction: Reduction) -> String {
    reduction.name().replace(':', "_")
}

/// Mean and 95th percentile of the finite values under a mask.
pub fn masked_stats(values: &[f64], mask: &[bool]) -> (f64, f64) {
    let chosen: Vec<f64> = values.iter().zip(mask).filter(|(v, &m)| m && v.is_finite()).map(|(v, _)| *v).collect();
    colour::mean_and_p95(&chosen)
}

fn per_sphere_stats(map: &[f64], surface: &[i32], spheres: usize) -> Vec<[f64; 2]> {
    (0..spheres)
        .map(|k| {
            let mask: Vec<bool> = surface.iter().map(|&s| s == k as i32).collect();
            let (mean, p95) = masked_stats(map, &mask);
            [mean, p95]
        })
        .collect()
}

/// The share of the measured spheres' pixels, the brightest, over which
/// `relative_noise_measured_highlight` and `delta_e_*_vs_analytic_highlight` are taken (about
/// 15 of the main job's 3,000).
const BRIGHTEST_SHARE: f64 = 0.005;

/// Every pixel's luminance Y: its emission bands weighted by the CIE ȳ band weights.
pub fn luminance(image: &Image) -> Vec<f32> {
    let weights = colour::band_xyz_weights();
    image
        .radiance
        .iter()
        .map(|r| (0..colour::EMISSION_BANDS).map(|o| r[o] * weights[o][1]).sum::<f64>() as f32)
        .collect()
}

/// The brightest `share` of the pixels in `mask` by luminance (at least one; all for a share of
/// 1), as a mask: where the highlights are.
pub fn brightest_of(image: &Image, mask: &[bool], share: f64) -> Vec<bool> {
    let mut object: Vec<usize> = (0..image.radiance.len()).filter(|&p| mask[p]).collect();
    if share < 1.0 {
        let luminance = luminance(image);
        object.sort_by(|&a, &b| luminance[b].total_cmp(&luminance[a]));
        object.truncate(((object.len() as f64 * share).ceil() as usize).max(1));
    }
    let mut chosen = vec![false; image.radiance.len()];
    for p in object {
        chosen[p] = true;
    }
    chosen
}

/// The same median over the brightest `share` of the object pixels (by luminance): where the
/// highlights are, which the median over all pixels does not see.
pub fn relative_noise_of(image: &Image, mask: &[bool], share: f64) -> f64 {
    relative_noise(image, &brightest_of(image, mask, share))
}

/// Median over object pixels of the standard error of luminance relative to luminance.
pub fn relative_noise(image: &Image, mask: &[bool]) -> f64 {
    let weights = colour::band_xyz_weights();
    let luminance = luminance(image);
    let mut ratios: Vec<f64> = (0..image.radiance.len())
        .filter(|&p| mask[p])
        .filter_map(|p| {
            let y = luminance[p] as f64;
            // Bands are estimated from the same samples; the luminance variance is bounded by the
            // correlated sum of band standard errors.
            let se: f64 = (0..colour::EMISSION_BANDS).map(|o| image.variance[p][o].sqrt() * weights[o][1]).sum();
            (y > 0.0).then_some(se / y)
        })
        .collect();
    if ratios.is_empty() {
        return f64::NAN;
    }
    ratios.sort_by(f64::total_cmp);
    ratios[ratios.len() / 2]
}

#[derive(Debug, Default, Serialize)]
struct Summary {
    /// Exposure applied to every picture and before ΔE (1 / 99th-percentile object luminance).
    exposure: f64,
    /// Rows of comparison.png / .svg, top to bottom (left: picture, right: ΔE2000, 0–10, viridis).
    sheet_rows: Vec<String>,
    representations: Vec<String>,
    comparisons: Vec<Comparison>,
    /// ΔE2000 mean and p95 of the measured spheres against the analytic material they sample.
    vs_analytic: Option<[f64; 2]>,
    budget: Option<Vec<budget::Row>>,
}

#[derive(Debug, Serialize)]
struct Comparison {
    representation: String,
    delta_e_mean: f64,
    delta_e_p95: f64,
    /// [mean, p95] per sphere, in the order of `spheres`.
    per_sphere: Vec<[f64; 2]>,
}

#[cfg(test)]
mod tests;
