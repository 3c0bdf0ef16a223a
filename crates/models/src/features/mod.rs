//! Image features lifted onto the points and fused with the geometric descriptors.
//!
//! One registration: choose an image source per view (uploaded colour, generated images, or
//! none), compute an image feature per view (a dense map from a backend, or 2-D keypoints),
//! lift it onto the descriptor-resolution points through each point's pixel (with a visibility
//! test against the cloud's own z-buffer), fuse it with FPFH (`concat`, `noisy-and`) or add
//! lifted keypoint matches as their own correspondence set, and let every set compete in the
//! selection of the registration layer (`gpcr_geometry::register::selection`), which also owns
//! the fallback to geometry. What to run for a request is the engine's plan; this module builds
//! the sets (`sets.rs`).
//!
//! The backends are one table (`backends.rs`): the weight-free ones, the generator's, and the
//! trained ones, which need model weights and say so instead of producing features.

pub mod alike;
pub mod backends;
pub mod cnn;
pub mod cnn_tensors;
pub mod color;
pub mod dense;
pub mod dinov2;
pub mod fuse;
pub mod keypoints;
pub mod lift;
pub mod onnx;
pub mod pca;
pub mod sd_features;
pub mod sets;
pub mod softmax;
mod vit;
pub mod xfeat;

use serde::{Deserialize, Serialize};

/// Where a view's image comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageSource {
    /// Uploaded colour if present (a colour image, else per-point colours), else generated
    /// images when a generator is configured, else none.
    Auto,
    /// Uploaded colour only.
    Color,
    /// The Match-ControlNet image pair (needs the generator and its weights).
    Generated,
    /// Geometry only.
    None,
}

pub use crate::register::sets::{FusionStrategy, ImageBackend};

gpcr_geometry::choice_names!(ImageSource => "image source");

/// Every knob of the fusion, with serde so the server's `options` can carry the same fields.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FusionOptions {
    pub image_source: ImageSource,
    /// Backends to run (each adds its own match set(s)).
    pub image_features: Vec<ImageBackend>,
    /// Dense fusion strategies, each its own match set (one name or a list; "none" adds none).
    #[serde(deserialize_with = "one_or_many")]
    pub fusion: Vec<FusionStrategy>,
    /// w in `concat`: the weight of the normalised FPFH block (the paper: 0.5).
    pub fusion_weight: f32,
    /// k in `concat`: PCA dimensions of the image feature (the paper: 64).
    pub pca_dims: usize,
    /// noisy-AND: prior probability that a pair is a match; `None` = 1 / (target points).
    pub noisy_and_prior: Option<f64>,
    /// noisy-AND: dual-softmax temperatures on cosine similarities (geometry, image).
    pub softmax_temperature_geometry: f32,
    pub softmax_temperature_image: f32,
    /// noisy-AND: top the mutual matches up to this many with one-way best entries
    /// (`None` = the registration's `matching.min_correspondences`).
    pub noisy_and_min_correspondences: Option<usize>,
    /// Keep geometry when a fused estimate disagrees with it and has fewer inliers.
    pub fallback: bool,
    pub color: color::ColorParams,
    pub keypoints: keypoints::KeypointParams,
    /// Depth tolerance of the lifting visibility test, as a factor of the voxel size.
    pub visibility_tolerance_factor: f32,
    pub sd: SdFeatureOptions,
}

/// What the `sd` backend extracts (DIFT-style: one up block's output for the image noised to a
/// moderate timestep).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SdFeatureOptions {
    /// Prompt of the feature pass (DIFT: empty works about as well as a caption).
    pub prompt: String,
    /// Training timestep the image latents are noised to (DIFT uses 261 for SD).
    pub timestep: usize,
    /// Up block whose output is taken (0 = coarsest, 1/32 of the image; 1 = 1/16; 2 = 1/8).
    pub block: usize,
    /// Seed of the noise added to the latents.
    pub seed: u64,
}

impl Default for SdFeatureOptions {
    fn default() -> Self {
        SdFeatureOptions { prompt: String::new(), timestep: 261, block: 1, seed: 0 }
    }
}

impl Default for FusionOptions {
    fn default() -> Self {
        FusionOptions {
            image_source: ImageSource::Auto,
            // The best measured combination (bench/fusion/RESULTS.md): colour statistics fused
            // with FPFH by noisy-AND. Without colour for both views, `auto` means geometry only.
            image_features: vec![ImageBackend::Color],
            fusion: vec![FusionStrategy::NoisyAnd],
            fusion_weight: 0.5,
            pca_dims: 64,
            noisy_and_prior: None,
            softmax_temperature_geometry: 0.02,
            softmax_temperature_image: 0.02,
            noisy_and_min_correspondences: None,
            fallback: true,
            color: color::ColorParams::default(),
            keypoints: keypoints::KeypointParams::default(),
            visibility_tolerance_factor: 1.0,
            sd: SdFeatureOptions::default(),
        }
    }
}

/// A strategy or a list of them (the server's `options` may give either).
fn one_or_many<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<FusionStrategy>, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum OneOrMany {
        One(FusionStrategy),
        Many(Vec<FusionStrategy>),
    }
    Ok(match OneOrMany::deserialize(d)? {
        OneOrMany::One(f) => vec![f],
        OneOrMany::Many(v) => v,
    })
}

impl FusionOptions {
    /// The strategies that make a match set ("none" dropped, duplicates once, order kept).
    pub fn strategies(&self) -> Vec<FusionStrategy> {
        let mut out: Vec<FusionStrategy> = Vec::new();
        for f in &self.fusion {
            if *f != FusionStrategy::None && !out.contains(f) {
                out.push(*f);
            }
        }
        out
    }

    /// Geometry only: what `--image-source none` or `--fusion none` without keypoints means.
    pub fn geometry_only() -> Self {
        FusionOptions { image_source: ImageSource::None, image_features: vec![], ..Default::default() }
    }

    pub fn validate(&self) -> crate::Result<()> {
        use crate::Error;
        if !(0.0..=1.0).contains(&self.fusion_weight) {
            return Err(Error::invalid_argument("fusion-weight", self.fusion_weight, "must be in [0, 1]"));
        }
        if self.pca_dims == 0 {
            return Err(Error::invalid_argument("pca_dims", self.pca_dims, "must be at least 1"));
        }
        if let Some(pi) = self.noisy_and_prior
            && !(pi > 0.0 && pi < 1.0)
        {
            return Err(Error::invalid_argument("noisy_and_prior", pi, "must be in (0, 1)"));
        }
        let temps = [self.softmax_temperature_geometry, self.softmax_temperature_image];
        if temps.iter().any(|t| !(t.is_finite() && *t > 0.0)) {
            return Err(Error::invalid_argument("softmax_temperature", format!("{temps:?}"), "must be > 0"));
        }
        Error::check_positive("visibility_tolerance_factor", self.visibility_tolerance_factor, 1e3)?;
        self.color.validate()?;
        self.keypoints.validate()
    }
}

/// One generated view: the image, on the pixel grid of the depth it was generated from.
#[derive(Debug, Clone)]
pub struct GeneratedView {
    pub image: image::RgbImage,
    pub depth: crate::camera::DepthImage,
    pub camera: crate::camera::Intrinsics,
    /// Cloud frame to camera frame when the camera was virtual.
    pub pose: Option<lift::Pose>,
    /// Which camera rendered it, for reports.
    pub camera_description: String,
}

/// The Match-ControlNet pair of one registration.
#[derive(Debug, Clone)]
pub struct GeneratedViews {
    pub source: GeneratedView,
    pub target: GeneratedView,
}

/// Loaded models the learned backends run on (absent: that backend is unavailable).
#[derive(Clone, Default)]
pub struct FeatureModels {
    /// The generator, whose UNet gives the `sd` backend's decoder features.
    pub sd: Option<std::sync::Arc<crate::generate::Generator>>,
    /// The trained backends whose weights loaded (rows of `backends::BACKENDS` with weights).
    pub learned: Vec<(ImageBackend, std::sync::Arc<dyn dense::LoadedFeatures>)>,
}

impl FeatureModels {
    pub fn learned(&self, b: ImageBackend) -> Option<&std::sync::Arc<dyn dense::LoadedFeatures>> {
        self.learned.iter().find(|(l, _)| *l == b).map(|(_, m)| m)
    }
}

impl std::fmt::Debug for FeatureModels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let learned: Vec<String> =
            self.learned.iter().map(|(b, m)| format!("{b}: {:?}", m.loaded().path)).collect();
        f.debug_struct("FeatureModels").field("sd", &self.sd.is_some()).field("learned", &learned).finish()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_errors_list_choices() {
        for s in ["auto", "color", "generated", "none"] {
            assert_eq!(s.parse::<ImageSource>().unwrap().to_string(), s);
        }
        for s in ["color", "keypoints", "dinov2", "sd", "alike", "xfeat"] {
            assert_eq!(s.parse::<ImageBackend>().unwrap().to_string(), s);
        }
        for s in ["concat", "noisy_and", "none"] {
            assert_eq!(s.parse::<FusionStrategy>().unwrap().to_string(), s);
        }
        let e = "bogus".parse::<FusionStrategy>().unwrap_err();
        assert!(e.contains("\"bogus\"") && e.contains("concat") && e.contains("noisy_and"), "{e}");
    }

    #[test]
    fn options_deserialize_with_defaults_and_validate() {
        let o: FusionOptions = serde_json::from_str(r#"{"fusion":"noisy_and","fusion_weight":0.3}"#).unwrap();
        assert_eq!(o.fusion, vec![FusionStrategy::NoisyAnd]);
        let o: FusionOptions = serde_json::from_str(r#"{"fusion":["concat","none","concat"]}"#).unwrap();
        assert_eq!(o.strategies(), vec![FusionStrategy::Concat]);
        assert_eq!(o.pca_dims, 64);
        assert!(o.validate().is_ok());
        let bad = FusionOptions { fusion_weight: 1.5, ..Default::default() };
        assert!(bad.validate().is_err());
        assert!(serde_json::from_str::<FusionOptions>(r#"{"nope":1}"#).is_err());
    }

    #[test]
    fn nested_options_outside_their_ranges_are_refused_by_name() {
        // Each of these once panicked (0 shells or bins), aborted on an allocation (1e12 levels)
        // or ran past a minute (1e12 corners) on a 7-Scenes pair.
        let cases = [
            ("color.shells", r#"{"color":{"shells":0}}"#),
            ("color.intensity_bins", r#"{"color":{"intensity_bins":0}}"#),
            ("color.radius_factor", r#"{"color":{"radius_factor":-1}}"#),
            ("color.samples_per_radius", r#"{"color":{"samples_per_radius":1e30}}"#),
            ("keypoints.levels", r#"{"keypoints":{"levels":1000000000000}}"#),
            ("keypoints.max_keypoints", r#"{"keypoints":{"max_keypoints":1000000000000}}"#),
            ("keypoints.scale_factor", r#"{"keypoints":{"scale_factor":0}}"#),
            ("keypoints.ratio", r#"{"keypoints":{"ratio":-1}}"#),
            ("visibility_tolerance_factor", r#"{"visibility_tolerance_factor":-1}"#),
        ];
        for (field, json) in cases {
            let o: FusionOptions = serde_json::from_str(json).unwrap();
            let e = o.validate().expect_err(field);
            assert_eq!(e.details["field"], field, "{}", e.message);
            assert!(e.message.contains("must be in"), "{}", e.message);
        }
    }
}
