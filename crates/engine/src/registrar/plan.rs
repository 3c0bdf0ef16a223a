//! Planning: every validation and decision of a registration, before any work.

use super::Registrar;
use crate::error::{Error, ErrorCode, Result};
use crate::features::{FusionOptions, FusionStrategy, ImageBackend, ImageSource};
use crate::generate::{GenerationParams, SamplerKind};
use crate::register::params::RegistrationParams;
use crate::request::{CloudInput, ImageName, Request, RequestOptions};

/// A registration, decided: what `run` executes.
#[derive(Debug, Clone)]
pub struct Plan {
    pub source: CloudInput,
    pub target: CloudInput,
    pub source_image: Option<image::RgbImage>,
    pub target_image: Option<image::RgbImage>,
    pub params: RegistrationParams,
    pub fusion: FusionOptions,
    pub generation: GenerationPlan,
    /// Images to make besides the result.
    pub images: Vec<ImageName>,
    /// The request's own choices, kept so a shared store can hand the request to a worker
    /// that plans it again (the plan is a function of the request and the settings).
    pub(crate) options: RequestOptions,
}

/// Whether the plan generates images, and with which settings.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerationPlan {
    pub run: bool,
    pub params: GenerationParams,
}

/// Plans whose generation settings are equal share a key and can be denoised in lockstep (one
/// batch shares one prompt encoding, so the prompts are part of it).
#[derive(Debug, Clone, PartialEq, Eq, Hash, serde::Serialize)]
pub struct BatchKey {
    steps: usize,
    width: u32,
    height: u32,
    scheduler: SamplerKind,
    /// The scales' bits: equal settings, equal keys.
    guidance_bits: u64,
    controlnet_scale_bits: u64,
    prompt: String,
    negative_prompt: String,
}

impl Plan {
    /// The lockstep batch this plan can join; `None` when it does not generate.
    pub fn batch_key(&self) -> Option<BatchKey> {
        let p = &self.generation.params;
        self.generation.run.then(|| BatchKey {
            steps: p.steps,
            width: p.width,
            height: p.height,
            scheduler: p.scheduler,
            guidance_bits: p.guidance_scale.to_bits(),
            controlnet_scale_bits: p.controlnet_scale.to_bits(),
            prompt: p.prompt.clone(),
            negative_prompt: p.negative_prompt.clone(),
        })
    }

    /// Rough bytes held, for the job store's memory budget.
    pub fn approx_bytes(&self) -> usize {
        let cloud = |c: &CloudInput| {
            let upload = c
                .upload
                .as_ref()
                .map_or(0, |u| u.bytes.len() + u.read.color_image.as_ref().map_or(0, Vec::len));
            let c = &c.cloud;
            upload
                + c.points.len() * 12
                + c.normals.as_ref().map_or(0, |n| n.len() * 12)
                + c.colors.as_ref().map_or(0, |c| c.len() * 3)
        };
        let image = |i: &Option<image::RgbImage>| i.as_ref().map_or(0, |i| i.as_raw().len());
        cloud(&self.source)
            + cloud(&self.target)
            + image(&self.source_image)
            + image(&self.target_image)
            + 1024
    }

    /// Whether both views can be seen in colour through a camera (uploaded images or per-point
    /// colours): the `auto` image source then uses colour, not generated images.
    pub fn colour_views(&self) -> bool {
        [(&self.source, &self.source_image), (&self.target, &self.target_image)]
            .iter()
            .all(|(c, img)| c.cloud.camera.is_some() && (img.is_some() || c.cloud.colors.is_some()))
    }
}

/// Why one side has no colour view, for messages.
fn no_colour_why(c: &CloudInput, image: bool) -> &'static str {
    match (c.cloud.camera.is_some(), image || c.cloud.colors.is_some()) {
        (false, _) => "no camera",
        (true, false) => "neither a colour image nor per-point colours",
        (true, true) => "colour through its camera",
    }
}

impl Registrar {
    /// Check and decide everything about `r`. Asking for what these models cannot do is
    /// `model_unavailable`; inconsistent or out-of-range choices are `validation_failed`.
    pub fn plan(&self, r: Request) -> Result<Plan> {
        let (params, fusion, gen_params) = self.check(&r.options)?;
        let caps = self.capabilities();
        let default_features = r.options.image_features.is_none() && r.options.fusion.is_none();
        for b in &fusion.image_features {
            if !caps.runs(*b) {
                let why = caps.why_not(*b);
                return Err(Error::new(
                    ErrorCode::ModelUnavailable,
                    format!(
                        "image_features asks for \"{b}\", but {}",
                        why.unwrap_or("its model is not loaded")
                    ),
                )
                .with("image_features", b.to_string()));
            }
        }
        let mut plan = Plan {
            source: r.source,
            target: r.target,
            source_image: r.source_image,
            target_image: r.target_image,
            params,
            fusion,
            generation: GenerationPlan { run: false, params: gen_params },
            images: r.options.images.clone(),
            options: r.options.clone(),
        };
        let colour = plan.colour_views();
        // The measured default with trained weights (bench/fusion/RESULTS-learned.md): ALIKE
        // fused by concat beats colour + noisy-AND on the tuned and the fresh 7-Scenes suites,
        // so with ALIKE loaded, colour for both views and no backend or strategy asked for, it
        // replaces them.
        if default_features
            && colour
            && matches!(plan.fusion.image_source, ImageSource::Auto | ImageSource::Color)
            && caps.runs(ImageBackend::Alike)
        {
            plan.fusion.image_features = vec![ImageBackend::Alike];
            plan.fusion.fusion = vec![FusionStrategy::Concat];
        }
        if plan.fusion.image_source == ImageSource::Color && !plan.fusion.image_features.is_empty() && !colour
        {
            return Err(Error::new(
                ErrorCode::ValidationFailed,
                format!(
                    "image_source \"color\" needs colour and a camera for both clouds: source has {}, target has {}",
                    no_colour_why(&plan.source, plan.source_image.is_some()),
                    no_colour_why(&plan.target, plan.target_image.is_some()),
                ),
            )
            .with("field", "image_source"));
        }
        plan.generation.run = self.decide_generation(r.options.generation, &plan.fusion, colour)?;
        Ok(plan)
    }

    /// The choices checked without the clouds: the registration parameters, the fusion options
    /// and the generator's settings, each against its ranges. Callers that read large files
    /// first (the CLI) check here before reading.
    pub fn check(&self, o: &RequestOptions) -> Result<(RegistrationParams, FusionOptions, GenerationParams)> {
        Ok((o.registration(&self.defaults)?, o.fusion()?, o.generation_params(&self.defaults)?))
    }

    /// Whether to generate: as asked, else when the fusion will use generated images (image
    /// source `generated`, or `auto` without colour for both views) and the generator is loaded.
    fn decide_generation(&self, asked: Option<bool>, fusion: &FusionOptions, colour: bool) -> Result<bool> {
        let caps = self.capabilities();
        let unavailable = |what: &str| {
            Error::new(
                ErrorCode::ModelUnavailable,
                format!(
                    "{what}, but {}",
                    caps.generation_reason.as_deref().unwrap_or("the generator is not loaded")
                ),
            )
        };
        let generated = fusion.image_source == ImageSource::Generated;
        match asked {
            Some(true) if !caps.generation => Err(unavailable("generation is requested")),
            Some(false) if generated => Err(Error::new(
                ErrorCode::ValidationFailed,
                "image_source is \"generated\" but generation is turned off: drop one of them",
            )
            .with("field", "generation")),
            Some(b) => Ok(b),
            None if generated && !caps.generation => Err(unavailable("image_source is \"generated\"")),
            None => Ok(caps.generation
                && !fusion.image_features.is_empty()
                && (generated || (fusion.image_source == ImageSource::Auto && !colour))),
        }
    }
}
