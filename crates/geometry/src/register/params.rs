//! Every knob of a registration, in one struct, with defaults that work on depth-camera frames,
//! scans and LiDAR sweeps alike (all radii scale with the voxel size).

use super::matching::MatchParams;
use super::refine::RefineMethod;
use serde::{Deserialize, Serialize};

/// Which robust estimator turns putative matches into a transform.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Consistency graph, maximum k-core, GNC-TLS rotation, robust translation.
    Kcore,
    /// Open3D-style RANSAC with edge-length and distance checkers.
    Ransac,
    /// A local clique grown from every well-connected correspondence, its best distinct poses.
    SeedCliques,
    /// k-core and seed cliques; later estimation rounds add RANSAC. Every candidate is refined
    /// and the verdict chooses. The first round draws nothing at random (k-core samples its
    /// pair measurements only when its clique passes ~200 matches, `max_tims`), so on hard
    /// pairs its poses do not depend on the seed the way RANSAC's draws do.
    Auto,
}

/// How the clouds were sensed, which decides what the free-space checks can know of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Sensor {
    /// Pinhole depth cameras: the intrinsics when given, else the camera position the points
    /// show (`sensing`); free space is checked when both clouds have one.
    Camera,
    /// Range sweeps around `viewpoint` (the origin by default; spinning LiDAR, terrestrial
    /// scanners): free space is checked on a spherical range image, no intrinsics needed.
    Spherical,
}

crate::choice_names!(Method => "method", Sensor => "sensor");

#[derive(Debug, Clone, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(default, deny_unknown_fields)]
pub struct RegistrationParams {
    /// Voxel size in the clouds' units; `None` chooses one from extent and density.
    pub voxel: Option<f32>,
    /// Downsampled point count the automatic voxel size aims at.
    pub auto_voxel_points: usize,
    /// Descriptor-resolution points a cloud may keep: a given voxel that keeps more is refused
    /// before matching, whose cost grows faster than the points (a 640 x 480 frame at 5 mm kept
    /// ~300 000: 393 s and 6.5 GB).
    pub max_descriptor_points: usize,
    pub method: Method,
    pub seed: u64,
    /// Normals: radius = factor x voxel, at most `normal_max_nn` neighbours (Open3D: 2, 30).
    pub normal_radius_factor: f32,
    pub normal_max_nn: usize,
    /// FPFH: radius = factor x voxel, at most `fpfh_max_nn` neighbours (Open3D: 5, 100).
    pub fpfh_radius_factor: f32,
    pub fpfh_max_nn: usize,
    /// Inlier distance of the estimators = factor x voxel (Open3D and KISS-Matcher: 1.5).
    pub inlier_factor: f64,
    pub ransac_max_iterations: usize,
    pub ransac_confidence: f64,
    /// RANSAC keeps this many distinct best poses as candidates (1 = Open3D's behaviour).
    pub ransac_hypotheses: usize,
    /// Seed cliques keep this many distinct best poses as candidates.
    pub seed_clique_hypotheses: usize,
    /// Seeds the seed-clique estimator tries at most, best-connected first.
    pub seed_clique_max_seeds: usize,
    /// Estimation rounds at most (1 = one): while the verdict refuses the pose of a pair whose
    /// clouds both have a sensor (so the free-space check can back a new pose), RANSAC runs
    /// on the same correspondences with the seed of the next round
    /// ([`round_seed`](super::hypotheses::round_seed)), its candidates join the earlier ones and
    /// the verdict judges them all. RANSAC's draws are what can offer something new on the
    /// same correspondences; with `auto` the first round has none, so on hard pairs the seed
    /// matters only for those that reach a second round.
    pub estimation_rounds: usize,
    pub matching: MatchParams,
    pub refine: RefineMethod,
    /// Refinement runs on the clouds downsampled at factor x voxel (Open3D's recipe: 0.5).
    pub refine_voxel_factor: f32,
    /// Correspondence distance of the per-candidate point-to-plane pass at the descriptor
    /// resolution, as a factor of the voxel size.
    pub refine_coarse_distance_factor: f64,
    /// Correspondence distances of the final refinement stages at the refinement resolution,
    /// as factors of the voxel size (coarse to fine).
    pub refine_distance_factors: Vec<f64>,
    /// The same for `refine = auto` on clouds without a sensor model (fused surfaces; see
    /// `refine_plan`).
    pub refine_fused_distance_factors: Vec<f64>,
    /// At most this many source points take part in the final refinement (regular subsample).
    pub refine_max_points: usize,
    pub refine_max_iterations: usize,
    /// Where both clouds' sensors stood, each in its cloud's frame, when the caller knows it;
    /// `null`: read from the data (a given camera is at the origin; otherwise the points tell,
    /// see `sensing`). Normals face the sensor; the free-space checks cast rays from it.
    pub viewpoint: Option<[f32; 3]>,
    /// How the clouds were sensed (what the free-space checks can use).
    pub sensor: Sensor,
    /// Rank candidates by the free-space check when both clouds have a sensor (a camera, one
    /// the points show, or `sensor = spherical`).
    pub visibility: bool,
    /// Search all translations around the leading candidate's rotation for the one the views'
    /// free space favours (FFT cross-correlation of voxel grids; needs the free-space check).
    pub free_space_search: bool,
    /// Half-width of the searched translation window, in voxels (16 at 5 cm: 0.8 m, a slide by
    /// one or two repeated elements such as cabinet doors; farther "better" translations were
    /// wrong on the 7-Scenes suites). 1 to 99: the correlation grids, (2w + 1)^3 cells at
    /// least, must fit the search's 8 M.
    pub free_space_window_voxels: f64,
    /// The search's translation replaces the candidate's only when its grid score is higher by
    /// more than this fraction of the candidate's agreeing voxels ...
    pub free_space_min_gain: f64,
    /// ... and it keeps at least this fraction of the candidate's agreeing voxels.
    pub free_space_keep_agreement: f64,
    /// Depth tolerance of the free-space check, as a factor of the voxel size.
    pub visibility_tolerance_factor: f64,
    /// Verdict: with the free-space check, at least this fraction of agreeing points among
    /// agreeing and violating ones.
    pub min_visibility_ratio: f64,
    /// Verdict: a free-space ratio at or above this counts as strong evidence, and then
    /// `min_inliers_with_visibility` supporting matches suffice.
    pub strong_visibility_ratio: f64,
    pub min_inliers_with_visibility: usize,
    /// Verdict: with the free-space check, at most this many points hidden behind the other
    /// camera's surfaces per point agreeing with them.
    pub max_hidden_per_agreeing: f64,
    /// Verdict: at least this many estimator inliers.
    pub min_inliers: usize,
    /// Verdict: at least this fraction of source points within the final inlier distance.
    pub min_fitness: f64,
    /// How many supporting correspondences a result lists (best first).
    pub max_reported_correspondences: usize,
    /// Two candidate poses disagree when they differ by more than this many degrees or
    /// `disagreement_voxels` voxel sizes: the verdict then distrusts a close call, and the
    /// selection's fallback to geometry compares the two estimates' support.
    pub disagreement_degrees: f64,
    /// The refined pose must keep this fraction of the correspondences that supported the
    /// estimate it started from (within the inlier distance), unless the free-space check
    /// strongly agrees with it; otherwise it is no success.
    pub refine_support_keep: f64,
    pub disagreement_voxels: f64,
    /// Verdict: a final pose whose overlap pins some translation direction with less than this
    /// share of its normals (the smallest eigenvalue of their mean n n^T, at most 1/3:
    /// `register::constraint`) is no success ...
    pub min_translation_constraint: f64,
    /// ... unless at least this many correspondences support it.
    pub constraint_waiver_inliers: usize,
}

impl Default for RegistrationParams {
    fn default() -> Self {
        RegistrationParams {
            voxel: None,
            auto_voxel_points: 2500,
            max_descriptor_points: 60_000,
            method: Method::Auto,
            seed: 0,
            normal_radius_factor: 2.0,
            normal_max_nn: 30,
            fpfh_radius_factor: 5.0,
            fpfh_max_nn: 100,
            inlier_factor: 1.5,
            ransac_max_iterations: 100_000,
            ransac_confidence: 0.999,
            ransac_hypotheses: 6,
            seed_clique_hypotheses: 6,
            seed_clique_max_seeds: 1000,
            estimation_rounds: 2,
            matching: MatchParams::default(),
            refine: RefineMethod::Auto,
            refine_voxel_factor: 0.5,
            refine_coarse_distance_factor: 1.0,
            refine_distance_factors: vec![2.0, 0.5],
            refine_fused_distance_factors: vec![0.4],
            refine_max_points: 6000,
            refine_max_iterations: 30,
            viewpoint: None,
            sensor: Sensor::Camera,
            visibility: true,
            free_space_search: true,
            free_space_window_voxels: 16.0,
            free_space_min_gain: 0.3,
            free_space_keep_agreement: 0.5,
            visibility_tolerance_factor: 1.0,
            min_visibility_ratio: 0.7,
            strong_visibility_ratio: 0.85,
            min_inliers_with_visibility: 6,
            max_hidden_per_agreeing: 1.0,
            min_inliers: 12,
            min_fitness: 0.08,
            max_reported_correspondences: 200,
            disagreement_degrees: 10.0,
            refine_support_keep: 0.8,
            disagreement_voxels: 4.0,
            min_translation_constraint: 0.02,
            constraint_waiver_inliers: 30,
        }
    }
}
