//! Match-ControlNet for registrations: render both clouds to depth, build the coupled control
//! image, and turn a generated pair into the views the fusion lifts features from.

use crate::camera::DepthImage;
use crate::cloud::PointCloud;
use crate::error::Result;
use crate::features::lift::Pose;
use crate::features::{GeneratedView, GeneratedViews};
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
