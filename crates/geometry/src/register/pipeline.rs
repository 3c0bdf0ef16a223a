//! The geometric registration pipeline: downsample -> normals -> FPFH -> matching ->
//! robust estimation -> refinement -> verdict. Each stage is parallel inside; the two clouds
//! are processed side by side with `rayon::join`.

use super::contest::{self, Arena};
use super::fine::{prepare_fine, refinement_voxel};
use super::fpfh::compute_fpfh;
use super::free_space_search::MAX_CELLS;
use super::matching::{Features, nearest_table, select_matches};
use super::params::RegistrationParams;
use super::poses::Positions;
pub use super::prepared::{MatchSet, Prepared, PreparedPair};
use super::refine_plan;
use super::report::Report;
use super::result::{RegistrationResult, Timings};
use super::selection::Fallback;
use super::sensing;
use super::sets::MatchSetLabel;
use crate::cloud::PointCloud;
use crate::cloud::index::SpatialIndex;
use crate::cloud::normals::estimate_normals;
use crate::cloud::voxel::{Downsampled, VoxelChoice, auto_voxel, downsample, downsample_again};
use crate::error::{Error, ErrorCode, Result};
use std::time::Instant;

/// Where a registration is, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Stage {
    Downsampling,
    Normals,
    Features,
    Matching,
    Estimating,
    Refining,
    /// After the registration: pictures and outputs (reported by callers such as the server).
    Rendering,
}

impl Stage {
    pub const ALL: [Stage; 7] = [
        Stage::Downsampling,
        Stage::Normals,
        Stage::Features,
        Stage::Matching,
        Stage::Estimating,
        Stage::Refining,
        Stage::Rendering,
    ];
}

/// Progress and cancellation, supplied by the caller (CLI progress bar, server job).
pub trait Observer: Sync {
    fn stage(&self, _stage: Stage) {}
    fn canceled(&self) -> bool {
        false
    }
}

/// An observer that ignores everything.
pub struct Quiet;
impl Observer for Quiet {}

fn check_canceled(obs: &dyn Observer) -> Result<()> {
    if obs.canceled() { Err(Error::new(ErrorCode::Canceled, "registration canceled")) } else { Ok(()) }
}

fn timed<T>(slot: &mut f64, f: impl FnOnce() -> T) -> T {
    let t0 = Instant::now();
    let out = f();
    *slot += t0.elapsed().as_secs_f64();
    out
}

/// Validate parameters that would make the pipeline meaningless.
pub fn validate(p: &RegistrationParams) -> Result<()> {
    if let Some(v) = p.voxel
        && !(v.is_finite() && v > 0.0)
    {
        return Err(Error::invalid_argument("voxel", v, "must be a positive number"));
    }
    if p.max_descriptor_points == 0 {
        return Err(Error::invalid_argument("max_descriptor_points", 0, "must be at least 1"));
    }
    for (name, n) in [
        ("estimation_rounds", p.estimation_rounds),
        ("seed_clique_hypotheses", p.seed_clique_hypotheses),
        ("seed_clique_max_seeds", p.seed_clique_max_seeds),
    ] {
        if n == 0 {
            return Err(Error::invalid_argument(name, 0, "must be at least 1"));
        }
    }
    let factors = [
        ("normal_radius_factor", p.normal_radius_factor as f64),
        ("fpfh_radius_factor", p.fpfh_radius_factor as f64),
        ("inlier_factor", p.inlier_factor),
        ("refine_voxel_factor", p.refine_voxel_factor as f64),
        ("refine_coarse_distance_factor", p.refine_coarse_distance_factor),
    ];
    for (name, f) in factors {
        if !(f.is_finite() && f > 0.0) {
            return Err(Error::invalid_argument(name, f, "must be a positive number"));
        }
    }
    for (field, factors) in [
        ("refine_distance_factors", &p.refine_distance_factors),
        ("refine_fused_distance_factors", &p.refine_fused_distance_factors),
    ] {
        if factors.is_empty() || factors.iter().any(|f| !(f.is_finite() && *f > 0.0)) {
            return Err(Error::invalid_argument(
                field,
                format!("{factors:?}"),
                "give at least one factor, all positive",
            ));
        }
    }
    // Thresholds on fractions: outside [0, 1] one either passes everything or nothing.
    let fractions = [
        ("matching.ratio", p.matching.ratio as f64),
        ("free_space_keep_agreement", p.free_space_keep_agreement),
        ("min_visibility_ratio", p.min_visibility_ratio),
        ("strong_visibility_ratio", p.strong_visibility_ratio),
        ("min_fitness", p.min_fitness),
        ("refine_support_keep", p.refine_support_keep),
    ];
    for (name, f) in fractions {
        Error::check_range(name, f, 0.0, 1.0)?;
    }
    let non_negative = [
        ("free_space_min_gain", p.free_space_min_gain),
        ("max_hidden_per_agreeing", p.max_hidden_per_agreeing),
        ("disagreement_degrees", p.disagreement_degrees),
        ("disagreement_voxels", p.disagreement_voxels),
    ];
    for (name, f) in non_negative {
        if !(f.is_finite() && f >= 0.0) {
            return Err(Error::invalid_argument(name, f, "must be a number of at least 0"));
        }
    }
    if !(p.visibility_tolerance_factor.is_finite() && p.visibility_tolerance_factor > 0.0) {
        let f = p.visibility_tolerance_factor;
        return Err(Error::invalid_argument("visibility_tolerance_factor", f, "must be a positive number"));
    }
    // A window of w voxels correlates grids of at least (2w + 1)^3 cells, which must fit the
    // search's limit.
    let widest = ((MAX_CELLS as f64).cbrt() - 1.0) / 2.0;
    if !(1.0..=widest.floor()).contains(&p.free_space_window_voxels) {
        return Err(Error::invalid_argument(
            "free_space_window_voxels",
            p.free_space_window_voxels,
            format!("must be in [1, {}] (the search's grid holds at most {MAX_CELLS} cells)", widest.floor()),
        ));
    }
    if !(0.0..1.0).contains(&p.ransac_confidence) {
        return Err(Error::invalid_argument("ransac_confidence", p.ransac_confidence, "must be in [0, 1)"));
    }
    // A mean of unit n n^T has eigenvalues summing to 1: its smallest is at most 1/3 (0 turns
    // the check off).
    if !(0.0..=1.0 / 3.0).contains(&p.min_translation_constraint) {
        return Err(Error::invalid_argument(
            "min_translation_constraint",
            p.min_translation_constraint,
            "must be in [0, 1/3]",
        ));
    }
    if p.normal_max_nn < 3 || p.fpfh_max_nn < 2 {
        return Err(Error::invalid_argument("normal_max_nn/fpfh_max_nn", p.normal_max_nn, "too small"));
    }
    Ok(())
}

/// The voxel sizes a registration of these two clouds may use, in the order to try them: a
/// given one alone; automatic, the denser cloud's first (so both get at least the target
/// resolution), then the other's, for when the first leaves the other cloud more points than
/// the descriptors allow (a degenerate cloud, a single point or a few sparse returns, gets a
/// voxel of 2.5e-10 that no real frame fits).
fn voxel_choices(source: &PointCloud, target: &PointCloud, p: &RegistrationParams) -> Vec<VoxelChoice> {
    match p.voxel {
        Some(v) => {
            vec![VoxelChoice { voxel: v, source: crate::cloud::voxel::VoxelSource::Given, target_points: 0 }]
        }
        None => {
            let (a, b) = rayon::join(
                || auto_voxel(source, p.auto_voxel_points),
                || auto_voxel(target, p.auto_voxel_points),
            );
            if a.voxel <= b.voxel { vec![a, b] } else { vec![b, a] }
        }
    }
}

/// Register `source` onto `target`: the transform maps source points into the target frame.
pub fn register(
    source: &PointCloud,
    target: &PointCloud,
    p: &RegistrationParams,
    obs: &dyn Observer,
) -> Result<RegistrationResult> {
    let mut pair = prepare(source, target, p, obs)?;
    let set = geometric_matches(&mut pair, p);
    check_canceled(obs)?;
    Ok(finish(source, target, pair, vec![set], p, obs, true)?.0)
}

/// A voxel that leaves a cloud more descriptor points than `max_descriptor_points` is refused,
/// with the voxel that would fit (a surface's points scale as 1 / voxel^2).
fn too_many_descriptor_points(role: &str, n: usize, voxel: f32, p: &RegistrationParams) -> Result<()> {
    let max = p.max_descriptor_points;
    if n <= max {
        return Ok(());
    }
    let fits = voxel as f64 * (n as f64 / max as f64).sqrt();
    let shown = rounded_up(fits);
    Err(Error::new(
        ErrorCode::ValidationFailed,
        format!(
            "voxel {voxel} keeps {n} {role} points for the descriptors, more than max_descriptor_points = {max}: \
             use a voxel of at least {shown} (or 0, automatic)"
        ),
    )
    .with("field", "voxel")
    .with("value", voxel)
    .with("points", n)
    .with("limit", max)
    .with("suggested_voxel", fits))
}

/// `x` to three significant digits, rounded up (a suggested lower bound still fits; "{:.3}" showed
/// a 2.1e-9 voxel as "0.000").
fn rounded_up(x: f64) -> String {
    let digits = (2 - x.log10().floor() as i32).max(0);
    let scale = 10f64.powi(digits);
    format!("{:.*}", digits as usize, (x * scale).ceil() / scale)
}

/// Downsample, estimate normals and compute FPFH for both clouds.
pub fn prepare(
    source: &PointCloud,
    target: &PointCloud,
    p: &RegistrationParams,
    obs: &dyn Observer,
) -> Result<PreparedPair> {
    validate(p)?;
    if source.is_empty() || target.is_empty() {
        return Err(Error::new(ErrorCode::InvalidPointCloud, "both clouds need at least one point"));
    }
    let started = Instant::now();
    let mut tm = Timings::default();
    let choices = timed(&mut tm.downsample, || voxel_choices(source, target, p));

    obs.stage(Stage::Downsampling);
    let mut tried = choices.iter().peekable();
    let (voxel, fine_voxel, ((ds, fs), (dt, ft))) = loop {
        let voxel = *tried.next().expect("at least one voxel choice");
        let (v, fine_voxel) = (voxel.voxel, refinement_voxel(voxel.voxel, p));
        // The descriptor resolution is derived from the refinement resolution (weighted by
        // counts): one pass over the full clouds instead of two.
        let clouds = timed(&mut tm.downsample, || {
            let both = |c: &PointCloud| {
                let fine = downsample(c, fine_voxel);
                (downsample_again(&fine, v), fine)
            };
            rayon::join(|| both(source), || both(target))
        });
        check_canceled(obs)?;
        let ((ds, _), (dt, _)) = &clouds;
        let fits = [("source", ds), ("target", dt)]
            .into_iter()
            .try_for_each(|(role, d)| too_many_descriptor_points(role, d.cloud.points.len(), v, p));
        match fits {
            Ok(()) => break (voxel, fine_voxel, clouds),
            Err(e) if tried.peek().is_none() => return Err(e),
            Err(_) => continue,
        }
    };
    let v = voxel.voxel;

    obs.stage(Stage::Normals);
    let sensing = timed(&mut tm.normals, || {
        sensing::sense((source, target), (&fs.cloud.points, &ft.cloud.points), fine_voxel as f64, p)
    });
    let (sp, tp) = timed(&mut tm.normals, || {
        let idx = |d: &Downsampled| SpatialIndex::new(&d.cloud.points);
        let (si, ti) = rayon::join(|| idx(&ds), || idx(&dt));
        let r = v * p.normal_radius_factor;
        let (sn, tn) = rayon::join(
            || estimate_normals(&ds.cloud.points, &si, r, p.normal_max_nn, sensing.anchor(0)),
            || estimate_normals(&dt.cloud.points, &ti, r, p.normal_max_nn, sensing.anchor(1)),
        );
        ((si, sn), (ti, tn))
    });
    check_canceled(obs)?;

    obs.stage(Stage::Features);
    let (src, tgt) = timed(&mut tm.features, || {
        let r = v * p.fpfh_radius_factor;
        let feat = |d: Downsampled, (index, normals): (SpatialIndex, Vec<[f32; 3]>)| {
            let f = compute_fpfh(&d.cloud.points, &normals, &index, r, p.fpfh_max_nn);
            Prepared { down: d, normals, features: Features::from_rows(&f), index }
        };
        rayon::join(|| feat(ds, sp), || feat(dt, tp))
    });
    check_canceled(obs)?;
    Ok(PreparedPair { voxel, source: src, target: tgt, fine: (fs, ft), sensing, timings: tm, started })
}

/// FPFH nearest-neighbour matches (mutual, topped up by the ratio test): the "geometry" set.
pub fn geometric_matches(pair: &mut PreparedPair, p: &RegistrationParams) -> MatchSet {
    let (src, tgt) = (&pair.source, &pair.target);
    let matches = timed(&mut pair.timings.matching, || {
        let table = nearest_table(&src.features, &tgt.features);
        select_matches(&table, &p.matching)
    });
    MatchSet { label: MatchSetLabel::Geometry, matches }
}

/// Robust estimation on every match set, the contest among their poses ([`contest`]), the
/// verdict and the result. With several sets, the selection's fallback rule
/// ([`selection::fallback`]; `fallback_to_geometry: false` turns it off) decides which
/// candidates may win, once all of them are polished; its decision comes back with the result.
pub fn finish(
    source: &PointCloud,
    target: &PointCloud,
    mut pair: PreparedPair,
    sets: Vec<MatchSet>,
    p: &RegistrationParams,
    obs: &dyn Observer,
    fallback_to_geometry: bool,
) -> Result<(RegistrationResult, Option<Fallback>)> {
    let v = pair.voxel.voxel as f64;
    let positions: Vec<Positions> = sets.iter().map(|s| s.positions(&pair)).collect();

    obs.stage(Stage::Estimating);
    let first = timed(&mut pair.timings.estimation, || contest::propose(&positions, v, p));
    check_canceled(obs)?;

    obs.stage(Stage::Refining);
    let (fs, ft) = pair.take_fine();
    let mut refinement_seconds = 0.0;
    let (plan, refine_points, mut outcome) = timed(&mut refinement_seconds, || {
        let plan = refine_plan::plan(p, &pair.sensing);
        let fine = prepare_fine(fs, ft, v, p, plan.residual, pair.sensing.anchor(1));
        let outcome = Arena::new(&pair, &fine, &plan, &sets, &positions, p, fallback_to_geometry).run(first);
        let counts = (fine.0.points.len(), fine.1.points.len());
        (plan, counts, outcome)
    });
    // The later rounds' RANSAC ran inside the refinement's clock: it is estimation.
    pair.timings.refinement += refinement_seconds - outcome.again_seconds;
    pair.timings.estimation += outcome.again_seconds;
    let fallback = outcome.fallback.take();
    let report = Report { source, target, pair: &pair, sets: &sets, refinement: plan, refine_points };
    Ok((report.result(outcome, p), fallback))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn suggested_sizes_keep_three_digits_and_round_up() {
        assert_eq!(rounded_up(2.136753707943922e-9), "0.00000000214");
        assert_eq!(rounded_up(0.0123), "0.0123");
        assert_eq!(rounded_up(0.01231), "0.0124");
        assert_eq!(rounded_up(7.2), "7.20");
        assert_eq!(rounded_up(1234.5), "1235");
    }

    #[test]
    fn a_degenerate_cloud_does_not_choose_a_voxel_the_other_cannot_take() {
        // One point gets a 2.5e-10 voxel; at it, a 300 x 300 plane keeps 90 000 points, over
        // max_descriptor_points. The automatic choice falls back to the plane's voxel and
        // registers (nothing to trust), where it once refused the pair.
        let one = PointCloud::from_points(vec![[0.1, 0.2, 1.0]]);
        let plane = PointCloud::from_points(
            (0..300).flat_map(|i| (0..300).map(move |j| [i as f32 * 0.01, j as f32 * 0.01, 2.0])).collect(),
        );
        let p = RegistrationParams::default();
        let r = register(&one, &plane, &p, &Quiet).expect("a result, not a refusal");
        assert!(!r.success);
        let own = auto_voxel(&plane, p.auto_voxel_points).voxel;
        assert_eq!(r.voxel.voxel, own, "the plane's own automatic voxel");
        // A given voxel is the user's: still refused, with the size that would fit.
        let given = RegistrationParams { voxel: Some(1e-4), ..Default::default() };
        let e = register(&one, &plane, &given, &Quiet).expect_err("too many descriptor points");
        assert_eq!(e.details["field"], "voxel", "{}", e.message);
    }

    #[test]
    fn thresholds_outside_their_ranges_are_refused_by_name() {
        validate(&RegistrationParams::default()).expect("the defaults are valid");
        type Spoil = fn(&mut RegistrationParams);
        let cases: [(&str, Spoil); 8] = [
            ("matching.ratio", |p| p.matching.ratio = -1.0),
            ("free_space_keep_agreement", |p| p.free_space_keep_agreement = 1.5),
            ("min_visibility_ratio", |p| p.min_visibility_ratio = -0.1),
            ("min_fitness", |p| p.min_fitness = f64::NAN),
            ("free_space_min_gain", |p| p.free_space_min_gain = -1.0),
            ("visibility_tolerance_factor", |p| p.visibility_tolerance_factor = 0.0),
            // 1e30 voxels once wrapped the grid's size to a small one and indexed past it.
            ("free_space_window_voxels", |p| p.free_space_window_voxels = 1e30),
            ("free_space_window_voxels", |p| p.free_space_window_voxels = 0.0),
        ];
        for (field, spoil) in cases {
            let mut p = RegistrationParams::default();
            spoil(&mut p);
            let e = validate(&p).expect_err(field);
            assert_eq!(e.details["field"], field, "{}", e.message);
        }
        let mut p = RegistrationParams { free_space_window_voxels: 99.0, ..Default::default() };
        validate(&p).expect("99 voxels fit the grid: 199^3 < 8 M cells");
        p.free_space_window_voxels = 100.0;
        assert!(validate(&p).is_err(), "201^3 cells do not");
    }
}
