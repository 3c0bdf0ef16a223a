//! What a registration returns: the transform and everything needed to trust (or not) it.

use super::params::RegistrationParams;
use crate::cloud::voxel::VoxelChoice;
use serde::Serialize;
use utoipa::ToSchema;

/// One supporting correspondence, by indices into the clouds as given and by coordinates.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct SupportingPair {
    pub source_index: u32,
    pub target_index: u32,
    pub source: [f32; 3],
    pub target: [f32; 3],
    /// |T source - target| after refinement.
    pub residual: f32,
}

/// Seconds spent per stage (file loading excluded).
#[derive(Debug, Clone, Default, Serialize, ToSchema)]
pub struct Timings {
    pub downsample: f64,
    pub normals: f64,
    pub features: f64,
    pub matching: f64,
    pub estimation: f64,
    pub refinement: f64,
    pub total: f64,
}

/// What one estimator proposed, before and after refinement.
#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct Candidate {
    pub estimator: &'static str,
    /// The match set the estimator worked on ("geometry", or an image-feature set).
    pub match_set: &'static str,
    pub ok: bool,
    /// Failure message when the estimator found nothing.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    pub inliers: usize,
    pub fitness: f64,
    pub inlier_rmse: f64,
    /// Free-space check of the polished pose (clouds with cameras only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub visibility: Option<super::visibility::Visibility>,
    pub seconds: f64,
    #[schema(value_type = Object)]
    pub stats: serde_json::Value,
    pub transform: [[f64; 4]; 4],
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct CloudSummary {
    pub points: usize,
    pub downsampled: usize,
    pub refine_points: usize,
}

#[derive(Debug, Clone, Serialize, ToSchema)]
pub struct RegistrationResult {
    /// True only when the verdict checks passed; false always comes with a `reason`.
    pub success: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reason: Option<String>,
    /// 4x4 row-major, maps source points into the target frame.
    pub transform: [[f64; 4]; 4],
    /// The estimator that produced the transform.
    pub estimator: &'static str,
    /// The match set it worked on ("geometry", or an image-feature set when fusion ran).
    pub match_set: &'static str,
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
    pub visibility: Option<super::visibility::Visibility>,
    pub correspondences: Vec<SupportingPair>,
    pub candidates: Vec<Candidate>,
    pub voxel: VoxelChoice,
    pub seed: u64,
    pub threads: usize,
    pub source: CloudSummary,
    pub target: CloudSummary,
    pub timings: Timings,
    pub params: RegistrationParams,
    /// What image-feature fusion chose and why (absent when only geometry ran).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fusion: Option<FusionChoice>,
}

/// The choices of an image-feature fusion run, reported with its result (`features/`).
#[derive(Debug, Clone, Default, Serialize, ToSchema)]
pub struct FusionChoice {
    /// The image source used per view: "uploaded_image", "point_colors", or "none" with why.
    pub image_source: String,
    pub source_view: String,
    pub target_view: String,
    /// The image feature backends that ran.
    pub backends: Vec<String>,
    /// The dense fusion strategy ("concat", "noisy-and" or "none").
    pub strategy: String,
    /// Every match set that competed, with its size.
    pub sets: Vec<FusionSet>,
    /// The match set whose estimate became the result.
    pub winner: String,
    /// True when the fallback rule kept geometry over a fused estimate.
    pub fallback_applied: bool,
    /// Why the winner won, in words.
    pub why: String,
    /// Seconds spent on image features and fused matching (inside the total).
    pub seconds: f64,
}

#[derive(Debug, Clone, Default, Serialize, ToSchema)]
pub struct FusionSet {
    pub label: String,
    pub matches: usize,
    /// Set-specific numbers (keypoints detected, points with a valid image feature, ...).
    #[schema(value_type = Object)]
    pub stats: serde_json::Value,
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
