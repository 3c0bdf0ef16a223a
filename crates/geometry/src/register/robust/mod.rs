//! Robust estimation of a rigid transform from putative correspondences.
//!
//! Input everywhere: two equally long slices, `src[i]` putatively matching `tgt[i]` (typically
//! FPFH matches between two scans, 50-99% of them wrong). All arithmetic is f64.
//!
//! Two estimators:
//! - [`estimate_kcore`]: TEASER++ / KISS-Matcher style. Length-consistency graph, max k-core,
//!   maximum clique inside the high cores, GNC-TLS rotation on translation-invariant
//!   measurements, TLS voting for the translation, one least-squares refit.
//! - [`estimate_ransac`]: Open3D style 3-point RANSAC with edge-length and distance checks and
//!   the confidence stopping rule, parallel yet deterministic for a seed.
//! - [`estimate_seed_cliques`]: a local clique grown from every well-connected correspondence,
//!   ranked by second-order consistency; no random choice at all, so its candidates are the
//!   same for every seed (see `seeds.rs` for why that matters on hard pairs).
//!
//! Neither gives up on data that holds no true matches: they return the best hypothesis, whose
//! `inliers` is then a handful of chance agreements. Judging that (minimum inlier count or
//! fraction) is the caller's decision; see the `all_outlier_*` tests for what to expect.

mod clique;
mod gnc;
mod kabsch;
mod kcore;
mod ransac;
mod seeds;
mod stats;
#[cfg(test)]
pub(crate) mod synth;

use crate::register::Transform;
use kabsch::{V3, fit, inliers_of, spread_across_line, to_f64, to_transform};
use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};
pub use stats::{CliqueStats, EstimateStats, KcoreStats, RansacStats, SeedCliqueStats};
use std::fmt;

/// A robust estimate and the evidence for it.
#[derive(Debug, Clone)]
pub struct Estimate {
    pub transform: Transform,
    /// Indices into the correspondence list, sorted, with |T src[i] - tgt[i]| <= the inlier
    /// threshold (the noise bound, or RANSAC's max correspondence distance).
    pub inliers: Vec<u32>,
    /// RMSE of the inlier residuals, in input units.
    pub rmse: f64,
    /// GNC iterations (k-core) or RANSAC trials run.
    pub iterations: usize,
    /// Estimator-specific numbers (core size, max core number, clique size, GNC iterations,
    /// RANSAC trials, ...), for logs and reports.
    pub stats: EstimateStats,
}

/// Why no transform could be estimated.
#[derive(Debug, Clone, PartialEq)]
pub enum Failure {
    TooFewCorrespondences {
        found: usize,
        needed: usize,
    },
    /// The consistent matches do not pin down a rotation (collinear points).
    Degenerate(String),
    /// No sufficiently large set of mutually consistent matches exists.
    NoConsensus(String),
    /// A parameter is out of range (zero noise bound, confidence outside [0, 1], ...).
    InvalidParameters(String),
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Failure::TooFewCorrespondences { found, needed } => write!(
                f,
                "too few correspondences to estimate a rigid transform: found {found}, need at least {needed}"
            ),
            Failure::Degenerate(why) => write!(f, "degenerate correspondences: {why}"),
            Failure::NoConsensus(why) => write!(f, "no consistent set of correspondences: {why}"),
            Failure::InvalidParameters(why) => write!(f, "invalid estimator parameters: {why}"),
        }
    }
}

impl std::error::Error for Failure {}

/// Weighted least-squares rigid fit (Umeyama without scale): the transform minimising
/// sum w_i |T src_i - tgt_i|^2, always a proper rotation. None when fewer than 3 points carry
/// positive weight or either side is collinear (or non-finite).
///
/// # Panics
/// When the slices (or the weights) differ in length.
pub fn kabsch(src: &[[f32; 3]], tgt: &[[f32; 3]], weights: Option<&[f64]>) -> Option<Transform> {
    assert_eq!(src.len(), tgt.len(), "kabsch: source and target lengths differ");
    if let Some(w) = weights {
        assert_eq!(w.len(), src.len(), "kabsch: weights length differs from the point count");
    }
    let (r, t) = fit(&to_f64(src), &to_f64(tgt), weights, None)?;
    Some(to_transform(&r, &t))
}

/// Parameters of [`estimate_kcore`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct KcoreParams {
    /// Largest residual |T src - tgt| of a true match (input units); also the inlier threshold.
    pub noise_bound: f64,
    /// Growth of the GNC control parameter per iteration (TEASER: 1.4).
    pub gnc_factor: f64,
    pub gnc_max_iterations: usize,
    /// GNC stops when the cost changes by less than this.
    pub gnc_cost_threshold: f64,
    /// Most translation-invariant measurements fed to GNC (all pairs when fewer).
    pub max_tims: usize,
    /// Search the maximum clique inside the high cores (TEASER) instead of using the whole max
    /// k-core (KISS-Matcher). Needed beyond ~90% random outliers, and costs ~1 ms.
    pub max_clique: bool,
    pub seed: u64,
}

impl KcoreParams {
    /// Defaults for clouds downsampled at voxel size `v`: noise bound 1.5 v.
    pub fn for_voxel(v: f64, seed: u64) -> Self {
        KcoreParams {
            noise_bound: 1.5 * v,
            gnc_factor: 1.4,
            gnc_max_iterations: 100,
            gnc_cost_threshold: 1e-6,
            max_tims: 20_000,
            max_clique: true,
            seed,
        }
    }

    fn validate(&self) -> Result<(), Failure> {
        let bad = |w: &str| Err(Failure::InvalidParameters(w.to_string()));
        if !(self.noise_bound > 0.0 && self.noise_bound.is_finite()) {
            return bad("noise_bound must be a positive number");
        }
        if !(self.gnc_factor > 1.0 && self.gnc_factor.is_finite()) {
            return bad("gnc_factor must be greater than 1");
        }
        if self.max_tims < 3 {
            return bad("max_tims must be at least 3");
        }
        Ok(())
    }
}

/// Parameters of [`estimate_ransac`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RansacParams {
    /// Inlier threshold on |T src - tgt| (input units).
    pub max_correspondence_distance: f64,
    /// Open3D's edge-length checker ratio (0.9).
    pub edge_length_ratio: f64,
    pub max_iterations: usize,
    /// Stop once trials >= log(1 - confidence) / log(1 - fitness^3).
    pub confidence: f64,
    pub seed: u64,
}

impl RansacParams {
    /// Defaults for clouds downsampled at voxel size `v`: max distance 1.5 v.
    pub fn for_voxel(v: f64, seed: u64) -> Self {
        RansacParams {
            max_correspondence_distance: 1.5 * v,
            edge_length_ratio: 0.9,
            max_iterations: 100_000,
            confidence: 0.999,
            seed,
        }
    }

    fn validate(&self) -> Result<(), Failure> {
        let bad = |w: &str| Err(Failure::InvalidParameters(w.to_string()));
        let d = self.max_correspondence_distance;
        if !(d > 0.0 && d.is_finite()) {
            return bad("max_correspondence_distance must be a positive number");
        }
        if !(0.0..=1.0).contains(&self.edge_length_ratio) {
            return bad("edge_length_ratio must lie in [0, 1]");
        }
        if !(0.0..=1.0).contains(&self.confidence) {
            return bad("confidence must lie in [0, 1]");
        }
        if self.max_iterations == 0 {
            return bad("max_iterations must be at least 1");
        }
        Ok(())
    }
}

/// Parameters of [`estimate_seed_cliques`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SeedCliqueParams {
    /// Largest residual |T src - tgt| of a true match (input units); also the inlier threshold.
    pub noise_bound: f64,
    /// Seeds tried at most, best-connected first.
    pub max_seeds: usize,
}

impl SeedCliqueParams {
    fn validate(&self) -> Result<(), Failure> {
        if !(self.noise_bound > 0.0 && self.noise_bound.is_finite()) {
            return Err(Failure::InvalidParameters("noise_bound must be a positive number".into()));
        }
        if self.max_seeds == 0 {
            return Err(Failure::InvalidParameters("max_seeds must be at least 1".into()));
        }
        Ok(())
    }
}

fn check_input(src: &[[f32; 3]], tgt: &[[f32; 3]]) -> Result<(), Failure> {
    assert_eq!(src.len(), tgt.len(), "robust estimation: source and target lengths differ");
    if src.len() < 3 {
        return Err(Failure::TooFewCorrespondences { found: src.len(), needed: 3 });
    }
    Ok(())
}

/// The consensus set must extend across a line by more than the noise, or the rotation about
/// that line is noise. Half the inlier threshold flags only genuinely line-like sets.
fn check_spread(src: &[V3], set: &[u32], thr: f64) -> Result<(), Failure> {
    let spread = spread_across_line(src, set);
    if spread < 0.5 * thr {
        return Err(Failure::Degenerate(format!(
            "the {} consistent correspondences lie along a line (spread across it {spread:.3e} < {:.3e}); \
             the rotation about that line cannot be determined",
            set.len(),
            0.5 * thr
        )));
    }
    Ok(())
}

/// Inliers of (R, t), then one least-squares refit on them and the inliers of the refit. The
/// refit is kept unless it would leave fewer than 3 inliers.
struct Refined {
    r: Matrix3<f64>,
    t: V3,
    inliers: Vec<u32>,
    rmse: f64,
    inliers_before_refit: usize,
}

fn refine(src: &[V3], tgt: &[V3], r: Matrix3<f64>, t: V3, thr: f64) -> Refined {
    let (inliers, rmse) = inliers_of(&r, &t, src, tgt, thr);
    let before = inliers.len();
    if let Some((r2, t2)) = fit(src, tgt, None, Some(&inliers)) {
        let (in2, rmse2) = inliers_of(&r2, &t2, src, tgt, thr);
        if in2.len() >= 3 {
            return Refined { r: r2, t: t2, inliers: in2, rmse: rmse2, inliers_before_refit: before };
        }
    }
    Refined { r, t, inliers, rmse, inliers_before_refit: before }
}

/// Each hypothesis refit on its inliers ([`refine`]), with the stats `stats` writes for it;
/// those whose inliers lie along a line are dropped, the first such failure returned beside.
fn refit_each(
    s: &[V3],
    g: &[V3],
    list: &[ransac::Hypothesis],
    thr: f64,
    iterations: usize,
    stats: impl Fn(usize, &ransac::Hypothesis, &Refined) -> EstimateStats,
) -> (Vec<Estimate>, Option<Failure>) {
    let mut estimates = Vec::new();
    let mut first_failure = None;
    for (rank, h) in list.iter().enumerate() {
        let fin = refine(s, g, h.r, h.t, thr);
        if let Err(f) = check_spread(s, &fin.inliers, thr) {
            first_failure.get_or_insert(f);
            continue;
        }
        let stats = stats(rank, h, &fin);
        estimates.push(Estimate {
            transform: to_transform(&fin.r, &fin.t),
            inliers: fin.inliers,
            rmse: fin.rmse,
            iterations,
            stats,
        });
    }
    (estimates, first_failure)
}

/// TEASER++ / KISS-Matcher style estimate; see the module docs for the pipeline.
///
/// # Panics
/// When `src` and `tgt` differ in length.
pub fn estimate_kcore(src: &[[f32; 3]], tgt: &[[f32; 3]], p: &KcoreParams) -> Result<Estimate, Failure> {
    check_input(src, tgt)?;
    p.validate()?;
    let (s, g) = (to_f64(src), to_f64(tgt));
    let nb = p.noise_bound;

    // Two true matches each off by <= nb change a length by <= 2 nb (TEASER's TIM bound).
    let graph = kcore::Graph::build(&s, &g, 2.0 * nb);
    let core = kcore::core_numbers(&graph);
    let kmax = core.iter().copied().max().unwrap_or(0);
    if kmax < 2 {
        return Err(Failure::NoConsensus(format!(
            "no three of the {} correspondences agree on their pairwise distances within {:.3e}",
            s.len(),
            2.0 * nb
        )));
    }
    let max_core: Vec<u32> = (0..s.len() as u32).filter(|&v| core[v as usize] == kmax).collect();
    let (consensus, clique_stats) = if p.max_clique {
        let c = clique::max_clique(&graph, &core);
        let st = CliqueStats {
            clique_size: c.members.len(),
            clique_exact: c.exact,
            clique_greedy_size: c.greedy_size,
            clique_candidates: c.candidates,
        };
        (c.members, Some(st))
    } else {
        (max_core.clone(), None)
    };
    if consensus.len() < 3 {
        return Err(Failure::NoConsensus(format!(
            "no three of the {} correspondences are mutually consistent within {:.3e}",
            s.len(),
            2.0 * nb
        )));
    }
    check_spread(&s, &consensus, nb)?;

    let pairs = gnc::select_tims(&consensus, p.max_tims, p.seed);
    let vs: Vec<V3> = pairs.iter().map(|&(a, b)| s[b as usize] - s[a as usize]).collect();
    let vt: Vec<V3> = pairs.iter().map(|&(a, b)| g[b as usize] - g[a as usize]).collect();
    let rot =
        gnc::gnc_tls_rotation(&vs, &vt, 2.0 * nb, p.gnc_factor, p.gnc_max_iterations, p.gnc_cost_threshold)
            .ok_or_else(|| {
            Failure::Degenerate("the consistent correspondences do not determine a rotation".into())
        })?;
    let t = gnc::vote_translation(&s, &g, &consensus, &rot.rotation, nb);

    let fin = refine(&s, &g, rot.rotation, t, nb);
    if fin.inliers.len() < 3 {
        return Err(Failure::NoConsensus(format!(
            "the estimated transform explains only {} of {} correspondences",
            fin.inliers.len(),
            s.len()
        )));
    }
    let stats = EstimateStats::Kcore(KcoreStats {
        correspondences: s.len(),
        edges: graph.edges(),
        max_core_number: kmax,
        max_core_size: max_core.len(),
        consensus_size: consensus.len(),
        tims: pairs.len(),
        gnc_iterations: rot.iterations,
        gnc_inlier_tims: rot.inlier_tims,
        gnc_final_mu: rot.final_mu,
        gnc_final_cost: rot.final_cost,
        inliers_before_refit: fin.inliers_before_refit,
        inliers: fin.inliers.len(),
        clique: clique_stats,
        params: p.clone(),
    });
    Ok(Estimate {
        transform: to_transform(&fin.r, &fin.t),
        inliers: fin.inliers,
        rmse: fin.rmse,
        iterations: rot.iterations,
        stats,
    })
}

/// Open3D style RANSAC estimate; deterministic for a seed, whatever the rayon thread count.
///
/// # Panics
/// When `src` and `tgt` differ in length.
pub fn estimate_ransac(src: &[[f32; 3]], tgt: &[[f32; 3]], p: &RansacParams) -> Result<Estimate, Failure> {
    estimate_ransac_top(src, tgt, p, 1).map(|mut v| v.swap_remove(0))
}

/// Like [`estimate_ransac`], but returns up to `keep` hypotheses with distinct poses (rotation
/// 5 degrees or translation 3 inlier distances apart), best first, each refit on its inliers.
/// Never an empty vector.
///
/// # Panics
/// When `src` and `tgt` differ in length.
pub fn estimate_ransac_top(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    p: &RansacParams,
    keep: usize,
) -> Result<Vec<Estimate>, Failure> {
    check_input(src, tgt)?;
    p.validate()?;
    let (s, g) = (to_f64(src), to_f64(tgt));
    let thr = p.max_correspondence_distance;
    let out = ransac::search(&s, &g, p, keep.max(1));
    if out.top.list.is_empty() {
        return Err(ransac::no_hypothesis(&out));
    }
    let n = s.len() as f64;
    let (estimates, first_failure) = refit_each(&s, &g, &out.top.list, thr, out.trials, |rank, best, fin| {
        EstimateStats::Ransac(RansacStats {
            rank,
            correspondences: s.len(),
            trials: out.trials,
            waves: out.waves,
            edge_check_passed: out.counters.edge_ok,
            degenerate_samples: out.counters.degenerate,
            distance_check_passed: out.counters.scored,
            best_trial_fitness: best.count as f64 / n,
            best_trial_rmse: best.rmse,
            trials_needed: Some(ransac::trials_needed(p.confidence, best.count as f64 / n))
                .filter(|k| k.is_finite()),
            inliers_before_refit: fin.inliers_before_refit,
            inliers: fin.inliers.len(),
            fitness: fin.inliers.len() as f64 / n,
            params: p.clone(),
        })
    });
    match (estimates.is_empty(), first_failure) {
        (true, Some(f)) => Err(f),
        (true, None) => Err(ransac::no_hypothesis(&out)),
        _ => Ok(estimates),
    }
}

/// Up to `keep` distinct poses (rotation 5 degrees or translation 3 noise bounds apart), best
/// first by inlier count, each grown from one seed correspondence and refit on its inliers.
/// The same for any seed and thread count. Never an empty vector.
///
/// # Panics
/// When `src` and `tgt` differ in length.
pub fn estimate_seed_cliques(
    src: &[[f32; 3]],
    tgt: &[[f32; 3]],
    p: &SeedCliqueParams,
    keep: usize,
) -> Result<Vec<Estimate>, Failure> {
    check_input(src, tgt)?;
    p.validate()?;
    let (s, g) = (to_f64(src), to_f64(tgt));
    let nb = p.noise_bound;
    // The k-core estimator's graph: two true matches change a length by at most 2 nb.
    let graph = kcore::Graph::build(&s, &g, 2.0 * nb);
    let out = seeds::search(&s, &g, &graph, nb, keep.max(1), p.max_seeds);
    if out.top.list.is_empty() && out.collinear > 0 {
        return Err(Failure::Degenerate(format!(
            "all {} mutually consistent sets of correspondences lie along a line; the rotation about it \
             cannot be determined",
            out.collinear
        )));
    }
    if out.top.list.is_empty() {
        return Err(Failure::NoConsensus(format!(
            "no three of the {} correspondences are mutually consistent within {:.3e}",
            s.len(),
            2.0 * nb
        )));
    }
    let (estimates, first_failure) = refit_each(&s, &g, &out.top.list, nb, out.seeds, |rank, h, fin| {
        EstimateStats::SeedCliques(SeedCliqueStats {
            rank,
            correspondences: s.len(),
            edges: graph.edges(),
            graph_vertices: out.vertices,
            seeds: out.seeds,
            seeds_grown: out.grown,
            seeds_collinear: out.collinear,
            best_seed_inliers: h.count,
            inliers_before_refit: fin.inliers_before_refit,
            inliers: fin.inliers.len(),
            params: p.clone(),
        })
    });
    match (estimates.is_empty(), first_failure) {
        (true, Some(f)) => Err(f),
        (true, None) => Err(Failure::NoConsensus("no seed clique gave a usable pose".into())),
        _ => Ok(estimates),
    }
}
