//! What a registration returns: the transform and everything needed to trust (or not) it.

use super::params::RegistrationParams;
use super::sets::{FusionStrategy, ImageBackend, MatchSetLabel};
use super::stats::{CandidateStats, SetStats};
use crate::cloud::voxel::VoxelChoice;
use serde::Serialize;

/// Which robust estimator produced a pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Estimator {
    Kcore,
    Ransac,
    /// A local clique grown from one seed correspondence (no random choice).
    SeedCliques,
    /// The free-space translation search: another candidate's rotation with the translation
    /// that the views' free space favours (`stats.replaces` names that candidate).
    FreeSpace,
    /// No estimator produced a pose.
    None,
}

crate::choice_names!(Estimator => "estimator");

/// One supporting correspondence, by indices into the clouds as given and by coordinates.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct SupportingPair {
    pub source_index: u32,
    pub target_index: u32,
    pub source: [f32; 3],
    pub target: [f32; 3],
    /// |T source - target| after refinement.
    pub residual: f32,
}

/// Seconds spent per stage (file loading excluded).
#[derive(Debug, Clone, Default, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct Timings {
    pub downsample: f64,
    pub normals: f64,
    pub features: f64,
    pub matching: f64,
    pub estimation: f64,
    pub refinement: f64,
    pub total: f64,
}

/// What one estimator proposed, before and after refinement (the report of a
/// [`super::contenders::Contender`]).
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct Candidate {
    pub estimator: Estimator,
    /// The match set the estimator worked on ("geometry", or an image-feature set).
    #[cfg_attr(feature = "schema", schema(value_type = String))]
    pub match_set: MatchSetLabel,
    pub ok: bool,
    /// Failure message when the estimator found nothing.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub inliers: usize,
    pub fitness: f64,
    pub inlier_rmse: f64,
    /// Free-space check of the polished pose (clouds with cameras only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub visibility: Option<super::free_space_check::Visibility>,
    pub seconds: f64,
    pub stats: CandidateStats,
    pub transform: [[f64; 4]; 4],
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct CloudSummary {
    pub points: usize,
    pub downsampled: usize,
    pub refine_points: usize,
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct RegistrationResult {
    /// True only when the verdict checks passed; false always comes with a `reason`.
    pub success: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// 4x4 row-major, maps source points into the target frame.
    pub transform: [[f64; 4]; 4],
    /// The estimator that produced the transform.
    pub estimator: Estimator,
    /// The match set it worked on ("geometry", or an image-feature set when fusion ran).
    #[cfg_attr(feature = "schema", schema(value_type = String))]
    pub match_set: MatchSetLabel,
    /// Correspondences within the inlier distance under the final transform.
    pub inliers: usize,
    /// inliers / putative correspondences.
    pub inlier_ratio: f64,
    pub putative_correspondences: usize,
    /// Fraction of (refinement-resolution) source points with a target point within the final
    /// refinement distance, and the RMS distance over them.
    pub fitness: f64,
    pub inlier_rmse: f64,
    /// Free-space check of the chosen pose, when both clouds have a camera.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub visibility: Option<super::free_space_check::Visibility>,
    /// Without both sensors: the same check from each fused cloud's best viewpoint (and the
    /// other's sensor), which can refuse a pose but never vouches for one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub best_view_visibility: Option<super::free_space_check::Visibility>,
    pub correspondences: Vec<SupportingPair>,
    pub candidates: Vec<Candidate>,
    pub voxel: VoxelChoice,
    /// How the final refinement ran (`refine = auto` decides per pair).
    pub refinement: super::refine_plan::RefinePlan,
    pub seed: u64,
    /// Estimation rounds run: 1 when the first round's pose passed the verdict; each later one
    /// ran RANSAC again with its own seed (`stats.params.seed` of its candidates).
    pub estimation_rounds: usize,
    pub threads: usize,
    pub source: CloudSummary,
    pub target: CloudSummary,
    pub timings: Timings,
    pub params: RegistrationParams,
    /// What image-feature fusion chose and why (absent when only geometry ran).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fusion: Option<FusionChoice>,
}

/// Which images the fusion used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ImageSourceUsed {
    /// Uploaded colour images or per-point colours, seen through each cloud's camera.
    Color,
    /// The Match-ControlNet image pair.
    Generated,
    /// No images: geometry only (`why` says why).
    None,
}

/// Where one view's image came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum ImageOrigin {
    /// A colour image given with the cloud (resized to the camera's grid when needed).
    UploadedImage,
    /// Rendered from per-point colours through the camera (holes filled from neighbours).
    PointColors,
    /// Generated by Match-ControlNet from the view's rendered depth (same pixel grid).
    Generated,
}

crate::choice_names!(ImageSourceUsed => "image source", ImageOrigin => "image origin");

/// What image-feature fusion used and chose, reported with its result. Every field is a typed
/// value; the reasons are in `why`.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct FusionChoice {
    /// The images used: "color", "generated" or "none".
    pub image_source: ImageSourceUsed,
    /// Each view's image ("uploaded_image", "point_colors", "generated"; null: no image).
    pub source_view: Option<ImageOrigin>,
    pub target_view: Option<ImageOrigin>,
    /// The image feature backends that ran.
    pub backends: Vec<ImageBackend>,
    /// The dense fusion strategies that made sets, in the order asked for (empty: none).
    pub strategy: Vec<FusionStrategy>,
    /// Every match set that competed, with its size.
    pub sets: Vec<FusionSet>,
    /// The match set whose estimate became the result.
    #[cfg_attr(feature = "schema", schema(value_type = String))]
    pub winner: MatchSetLabel,
    /// True when the fallback rule kept geometry over a fused estimate.
    pub fallback_applied: bool,
    /// Which images were used and why the winner won, in words.
    pub why: String,
    /// Seconds spent on image features and fused matching (inside the total).
    pub seconds: f64,
}

#[derive(Debug, Clone, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct FusionSet {
    #[cfg_attr(feature = "schema", schema(value_type = String))]
    pub label: MatchSetLabel,
    pub matches: usize,
    /// Set-specific numbers (keypoints detected, points with a valid image feature, ...).
    pub stats: SetStats,
}

/// The 4x4 rows of a result (`transform`, a candidate's) as a transform: [`matrix_rows`] undone.
pub fn from_matrix_rows(rows: &[[f64; 4]; 4]) -> super::Transform {
    super::Transform::from_fn(|i, j| rows[i][j])
}

pub fn matrix_rows(t: &super::Transform) -> [[f64; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for (r, row) in m.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = t[(r, c)];
        }
    }
    m
}
