//! The figures a result reports beside its numbers: per candidate (its estimator's, the
//! free-space search's) and per match set (what the image features found). Typed like the rest
//! of the result, so the JSON keeps one shape and readers name fields the compiler knows.

use super::robust::EstimateStats;
use super::sets::ImageBackend;
use serde::{Deserialize, Serialize};

/// One candidate's figures.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct CandidateStats {
    /// The robust estimator's own figures (tagged by `estimator`); absent for failures and for
    /// the free-space search's candidates.
    #[serde(flatten, default, skip_serializing_if = "Option::is_none")]
    pub estimate: Option<EstimateStats>,
    /// The free-space translation search, run on this candidate while it led (or, on a
    /// `free_space` candidate, the search that made it).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub free_space_search: Option<FreeSpaceSearch>,
    /// On a `free_space` candidate: the index of the candidate whose rotation it kept.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub replaces: Option<usize>,
}

/// What the free-space search found for one pose, or why it did not run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum FreeSpaceSearch {
    Searched(FreeSpaceOffer),
    /// Why the search did not run, in words.
    Skipped(String),
}

/// The search's best translation against the pose's own, and whether the selection took it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct FreeSpaceOffer {
    /// Distance between the pose's translation and the best one (m).
    pub shift: f64,
    pub score_here: f64,
    pub score_best: f64,
    pub agree_here: usize,
    pub agree_best: usize,
    /// Grid cells of one correlation.
    pub cells: usize,
    pub taken: bool,
}

/// What made one match set: nothing to report for geometry (null), the keypoints' counts, or
/// the dense backend's lifted features.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(untagged)]
pub enum SetStats {
    Keypoints(KeypointSetStats),
    Dense(DenseSetStats),
    /// FPFH matches: their figures are the result's own.
    Geometry,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct KeypointSetStats {
    /// Keypoints detected in the source and target images.
    pub keypoints: [usize; 2],
    /// Image matches found, and those lifted onto points of both clouds.
    pub matched: usize,
    pub lifted: usize,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct DenseSetStats {
    #[cfg_attr(feature = "schema", schema(value_type = String))]
    pub backend: ImageBackend,
    /// Descriptor-resolution points of the source and target with an image feature, of all.
    pub valid_points: [usize; 2],
    pub points: [usize; 2],
    pub pca_dims: usize,
    pub feature_seconds: f64,
    pub match_seconds: f64,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::register::robust::{
        CliqueStats, KcoreParams, KcoreStats, RansacParams, RansacStats, SeedCliqueParams, SeedCliqueStats,
    };

    fn kcore() -> EstimateStats {
        EstimateStats::Kcore(KcoreStats {
            correspondences: 900,
            edges: 15000,
            max_core_number: 40,
            max_core_size: 60,
            consensus_size: 55,
            tims: 1485,
            gnc_iterations: 30,
            gnc_inlier_tims: 1400,
            gnc_final_mu: 1.5,
            gnc_final_cost: 10.0,
            inliers_before_refit: 50,
            inliers: 52,
            clique: Some(CliqueStats {
                clique_size: 55,
                clique_exact: true,
                clique_greedy_size: 50,
                clique_candidates: 60,
            }),
            params: KcoreParams::for_voxel(0.05, 7),
        })
    }

    fn ransac(trials_needed: Option<f64>) -> EstimateStats {
        EstimateStats::Ransac(RansacStats {
            rank: 1,
            correspondences: 900,
            trials: 4000,
            waves: 4,
            edge_check_passed: 900,
            degenerate_samples: 3,
            distance_check_passed: 800,
            best_trial_fitness: 0.02,
            best_trial_rmse: 0.03,
            trials_needed,
            inliers_before_refit: 20,
            inliers: 21,
            fitness: 0.023,
            params: RansacParams::for_voxel(0.05, 9),
        })
    }

    fn round_trip<T: Serialize + serde::de::DeserializeOwned + PartialEq + std::fmt::Debug>(
        x: &T,
    ) -> serde_json::Value {
        let json = serde_json::to_value(x).unwrap();
        let back: T = serde_json::from_value(json.clone()).unwrap_or_else(|e| panic!("{e}: {json}"));
        assert_eq!(&back, x, "{json}");
        json
    }

    #[test]
    fn candidate_stats_keep_one_flat_shape_and_read_back_as_written() {
        let json = round_trip(&CandidateStats { estimate: Some(kcore()), ..Default::default() });
        // The estimator's figures sit at the top, tagged, the clique's beside them.
        assert_eq!(
            (&json["estimator"], &json["clique_size"], &json["params"]["seed"]),
            (&"kcore".into(), &55.into(), &7.into())
        );
        // No finite number of trials suffices: null, and null reads back as none.
        let json = round_trip(&CandidateStats { estimate: Some(ransac(None)), ..Default::default() });
        assert!(json["trials_needed"].is_null());
        round_trip(&CandidateStats { estimate: Some(ransac(Some(120.0))), ..Default::default() });
        let seeds = EstimateStats::SeedCliques(SeedCliqueStats {
            rank: 0,
            correspondences: 900,
            edges: 15000,
            graph_vertices: 700,
            seeds: 600,
            seeds_grown: 500,
            seeds_collinear: 2,
            best_seed_inliers: 40,
            inliers_before_refit: 40,
            inliers: 41,
            params: SeedCliqueParams { noise_bound: 0.075, max_seeds: 600 },
        });
        assert_eq!(seeds.seed(), None);
        round_trip(&CandidateStats { estimate: Some(seeds), ..Default::default() });
        // A searched leader, a skipped one, and the search's own candidate.
        let offer = FreeSpaceOffer {
            shift: 0.4,
            score_here: 100.0,
            score_best: 300.0,
            agree_here: 200,
            agree_best: 190,
            cells: 40000,
            taken: true,
        };
        let json = round_trip(&CandidateStats {
            estimate: Some(kcore()),
            free_space_search: Some(FreeSpaceSearch::Searched(offer)),
            replaces: None,
        });
        assert_eq!(json["free_space_search"]["taken"], true);
        let skipped = FreeSpaceSearch::Skipped("skipped: too many cells".into());
        round_trip(&CandidateStats {
            estimate: Some(ransac(None)),
            free_space_search: Some(skipped),
            replaces: None,
        });
        let json = round_trip(&CandidateStats {
            estimate: None,
            free_space_search: Some(FreeSpaceSearch::Searched(offer)),
            replaces: Some(3),
        });
        assert!(json.get("estimator").is_none() && json["replaces"] == 3);
        // A failed estimator's: an empty object.
        assert_eq!(round_trip(&CandidateStats::default()), serde_json::json!({}));
    }

    #[test]
    fn set_stats_read_back_as_the_kind_written() {
        assert!(round_trip(&SetStats::Geometry).is_null());
        round_trip(&SetStats::Keypoints(KeypointSetStats {
            keypoints: [500, 480],
            matched: 200,
            lifted: 150,
        }));
        let dense = DenseSetStats {
            backend: ImageBackend::Color,
            valid_points: [2900, 2300],
            points: [3200, 2400],
            pca_dims: 44,
            feature_seconds: 0.1,
            match_seconds: 0.13,
        };
        assert_eq!(round_trip(&SetStats::Dense(dense))["backend"], "color");
    }
}
