//! The working record of one pose competing in a registration: what proposed it, from which
//! match set, the pose after its polish, how it scores and whether it may still win. The
//! estimation rounds add records, the fallback rule and the free-space search withdraw them,
//! the verdict picks one; clients see each as a [`Candidate`], made at the end.

use super::Transform;
use super::free_space_check::Visibility;
use super::result::{Candidate, Estimator, matrix_rows};
use super::sets::MatchSetLabel;
use super::stats::CandidateStats;

#[derive(Debug, Clone)]
pub struct Contender {
    pub estimator: Estimator,
    /// Index of the match set whose correspondences proposed it (and whose inliers judge it).
    pub set: usize,
    pub label: MatchSetLabel,
    /// The pose after the per-candidate polish; `None` when the estimator failed (`error`).
    pub pose: Option<Transform>,
    /// False once the fallback rule or a taken free-space offer withdrew it: it is still
    /// reported, but can no longer win.
    pub competing: bool,
    pub error: Option<String>,
    /// The estimator's inliers (for a free-space candidate: the set's under its pose).
    pub inliers: usize,
    pub fitness: f64,
    pub inlier_rmse: f64,
    /// Free-space check of the polished pose (clouds with cameras only).
    pub visibility: Option<Visibility>,
    pub seconds: f64,
    pub stats: CandidateStats,
}

impl Contender {
    /// Whether the estimator produced a pose.
    pub fn ok(&self) -> bool {
        self.pose.is_some()
    }

    /// The pose, while it may still win.
    pub fn admissible(&self) -> Option<&Transform> {
        self.pose.as_ref().filter(|_| self.competing)
    }

    /// An estimator's failure, kept so the result can say why it proposed nothing.
    pub fn failed(
        estimator: Estimator,
        set: usize,
        label: MatchSetLabel,
        error: String,
        seconds: f64,
    ) -> Self {
        Contender {
            estimator,
            set,
            label,
            pose: None,
            competing: false,
            error: Some(error),
            inliers: 0,
            fitness: 0.0,
            inlier_rmse: 0.0,
            visibility: None,
            seconds,
            stats: CandidateStats::default(),
        }
    }

    /// What the result reports of it.
    pub fn report(&self) -> Candidate {
        Candidate {
            estimator: self.estimator,
            match_set: self.label,
            ok: self.ok(),
            error: self.error.clone(),
            inliers: self.inliers,
            fitness: self.fitness,
            inlier_rmse: self.inlier_rmse,
            visibility: self.visibility,
            seconds: self.seconds,
            stats: self.stats.clone(),
            transform: matrix_rows(&self.pose.unwrap_or_else(Transform::identity)),
        }
    }
}
