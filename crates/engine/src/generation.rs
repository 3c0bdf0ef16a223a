//! Match-ControlNet for registrations: render both clouds to depth, build the coupled control
//! image, and turn a generated pair into the views the fusion lifts features from. Shared by
//! the worker (batches in lockstep) and `gpcr register`.

use super::Capabilities;
use crate::camera::DepthImage;
use crate::cloud::PointCloud;
use crate::error::{Error, ErrorCode, Result};
use crate::features::lift::Pose;
use crate::features::{FusionOptions, GeneratedView, GeneratedViews, ImageBackend, ImageSource};
use crate::generate::{
    CameraKind, DepthNormalization, GenerationParams, PairOutput, PairRequest, ViewCamera, condition_image,
    render_view,
};

/// One pair's depth renders and control image, ready for the generator.
pub struct PairConditions {
    pub source: (DepthImage, ViewCamera),
    pub target: (DepthImage, ViewCamera),
    pub condition: image::RgbImage,
}

/// Render both clouds at the generation size (their own intrinsics, or a virtual camera) and
/// stack the jointly normalised inverse depths into one control image.
pub fn conditions(source: &PointCloud, target: &PointCloud, p: &GenerationParams) -> Result<PairConditions> {
    let (s, t) =
        rayon::join(|| render_view(source, p.width, p.height), || render_view(target, p.width, p.height));
    let (s, t) = (s?, t?);
    let condition = condition_image(&s.0, &t.0, DepthNormalization::Joint)?;
    Ok(PairConditions { source: s, target: t, condition })
}

impl PairConditions {
    pub fn request(&self, seed: u64) -> PairRequest {
        PairRequest { condition: self.condition.clone(), seed, init_latents: None }
    }

    /// The generated images as views on the grids they were generated on.
    pub fn views(&self, out: &PairOutput) -> GeneratedViews {
        let view = |(depth, cam): &(DepthImage, ViewCamera), image: &image::RgbImage| GeneratedView {
            image: image.clone(),
            depth: depth.clone(),
            camera: cam.intrinsics,
            pose: (cam.kind != CameraKind::Given)
                .then_some(Pose { rotation: cam.rotation, translation: cam.translation }),
            camera_description: cam.describe(),
        };
        GeneratedViews { source: view(&self.source, &out.source), target: view(&self.target, &out.target) }
    }
}

/// Whether a job generates images: as asked, else when its fusion will use them (image source
/// `generated`, or `auto` without uploaded colour for both views) and the generator is loaded.
/// Asking for what this server cannot do fails at submission, not minutes later in the queue.
pub fn decide(
    asked: Option<bool>,
    fusion: &FusionOptions,
    caps: &Capabilities,
    colour_views: bool,
) -> Result<bool> {
    let unavailable = |what: &str| {
        Error::new(
            ErrorCode::ModelUnavailable,
            format!(
                "{what}, but {}",
                caps.generation_reason.as_deref().unwrap_or("the generator is not loaded")
            ),
        )
    };
    if fusion.image_features.contains(&ImageBackend::Sd) && !caps.generation {
        return Err(unavailable("image_features asks for \"sd\""));
    }
    if fusion.image_features.contains(&ImageBackend::Dinov2)
        && !caps.image_features.iter().any(|f| f == "dinov2")
    {
        return Err(Error::new(
            ErrorCode::ModelUnavailable,
            "image_features asks for \"dinov2\", but no DINOv2 weights are configured (models.dinov2, \
             or --dinov2 DIR: a folder with config.json and model.safetensors as facebook/dinov2-small ships)",
        ));
    }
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
            && (generated || (fusion.image_source == ImageSource::Auto && !colour_views))),
    }
}
