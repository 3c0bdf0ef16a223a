//! What each estimator reports about the pose it returns: typed, so a reader (a log, a report,
//! a test) names the figure it wants and the compiler checks it exists. The JSON is one flat
//! object per estimate, tagged by `estimator`.

use super::{KcoreParams, RansacParams, SeedCliqueParams};
use serde::{Deserialize, Serialize};

/// One estimate's figures, by estimator.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(tag = "estimator", rename_all = "snake_case")]
pub enum EstimateStats {
    Kcore(KcoreStats),
    Ransac(RansacStats),
    SeedCliques(SeedCliqueStats),
}

impl EstimateStats {
    /// The seed its random choices took (seed cliques draw nothing at random).
    pub fn seed(&self) -> Option<u64> {
        match self {
            EstimateStats::Kcore(k) => Some(k.params.seed),
            EstimateStats::Ransac(r) => Some(r.params.seed),
            EstimateStats::SeedCliques(_) => None,
        }
    }
}

/// The k-core estimator: its consistency graph, the core and clique it kept, the GNC rotation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct KcoreStats {
    pub correspondences: usize,
    /// Pairs of correspondences whose lengths agree within twice the noise bound.
    pub edges: usize,
    pub max_core_number: u32,
    pub max_core_size: usize,
    /// Correspondences the rotation was estimated from (the clique, else the max core).
    pub consensus_size: usize,
    /// Translation-invariant measurements fed to GNC.
    pub tims: usize,
    pub gnc_iterations: usize,
    pub gnc_inlier_tims: usize,
    pub gnc_final_mu: f64,
    pub gnc_final_cost: f64,
    pub inliers_before_refit: usize,
    pub inliers: usize,
    /// The maximum clique inside the high cores, when `max_clique` searched one.
    #[serde(flatten, default, skip_serializing_if = "Option::is_none")]
    pub clique: Option<CliqueStats>,
    #[cfg_attr(feature = "schema", schema(value_type = Object))]
    pub params: KcoreParams,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct CliqueStats {
    pub clique_size: usize,
    /// False when the search hit its budget and kept the best clique found.
    pub clique_exact: bool,
    pub clique_greedy_size: usize,
    pub clique_candidates: usize,
}

/// RANSAC: its trials and checks, and how the hypothesis this estimate grew from scored.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct RansacStats {
    /// Place among the distinct hypotheses kept, best first.
    pub rank: usize,
    pub correspondences: usize,
    pub trials: usize,
    pub waves: usize,
    pub edge_check_passed: usize,
    pub degenerate_samples: usize,
    pub distance_check_passed: usize,
    pub best_trial_fitness: f64,
    pub best_trial_rmse: f64,
    /// Trials the confidence rule asks for at that fitness (null: no finite number suffices).
    pub trials_needed: Option<f64>,
    pub inliers_before_refit: usize,
    pub inliers: usize,
    pub fitness: f64,
    #[cfg_attr(feature = "schema", schema(value_type = Object))]
    pub params: RansacParams,
}

/// Seed cliques: the seeds tried and grown, and the clique this estimate grew from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct SeedCliqueStats {
    pub rank: usize,
    pub correspondences: usize,
    pub edges: usize,
    pub graph_vertices: usize,
    pub seeds: usize,
    pub seeds_grown: usize,
    pub seeds_collinear: usize,
    pub best_seed_inliers: usize,
    pub inliers_before_refit: usize,
    pub inliers: usize,
    #[cfg_attr(feature = "schema", schema(value_type = Object))]
    pub params: SeedCliqueParams,
}
