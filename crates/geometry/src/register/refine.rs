//! Local refinement: point-to-plane ICP and generalized ICP (GICP), Gauss-Newton on SE(3).
//!
//! Both share one loop: find each transformed source point's nearest target point within the
//! correspondence distance, linearise the residual around the current pose (left perturbation
//! [omega, t]), solve the 6x6 normal equations, compose. A Tukey-style weight (zero beyond the
//! distance, smooth inside) keeps the late iterations from being pulled by wrong pairs.

use super::{Transform, transform_point};
use crate::cloud::eigen3::smallest_eigenpair;
use crate::cloud::index::SpatialIndex;
use nalgebra::{Matrix3, Matrix6, Rotation3, Vector3, Vector6};
use rayon::prelude::*;
use serde::Serialize;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum RefineMethod {
    /// Chosen per pair from how the clouds were sensed ([`super::refine_plan`]).
    Auto,
    #[serde(alias = "point-to-plane", alias = "icp")]
    PointToPlane,
    Gicp,
    None,
}

crate::choice_names!(RefineMethod => "refinement");

/// The residual one refinement pass minimises.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Residual {
    /// Distance along the target's normal.
    PointToPlane,
    /// Mahalanobis distance under both points' plane covariances (GICP).
    Gicp,
}

#[derive(Debug, Clone, Copy, Serialize)]
pub struct IcpParams {
    /// `None`: no refinement, the pose is only scored.
    pub method: Option<Residual>,
    pub max_correspondence_distance: f64,
    pub max_iterations: usize,
    /// Stop when an update rotates less than this (rad)...
    pub rotation_epsilon: f64,
    /// ...and moves less than this (cloud units).
    pub translation_epsilon: f64,
}

/// Target-side data refinement needs: points, normals (point-to-plane) or covariances (GICP).
pub struct RefineTarget<'a> {
    pub points: &'a [[f32; 3]],
    pub normals: Option<&'a [[f32; 3]]>,
    pub covariances: Option<&'a [Matrix3<f64>]>,
    pub index: &'a SpatialIndex,
}

#[derive(Debug, Clone, Serialize)]
pub struct IcpResult {
    #[serde(skip)]
    pub transform: Transform,
    /// Fraction of source points with a target within the correspondence distance, at the end.
    pub fitness: f64,
    /// RMS distance over those pairs (m).
    pub inlier_rmse: f64,
    pub iterations: usize,
    pub converged: bool,
}

/// Regularised plane covariances for GICP (Segal et al.; small_gicp's "plane" rule):
/// eigenvalues replaced by (1e-3, 1, 1), so every point is a thin disc along its surface. With
/// orthonormal eigenvectors that is I - (1 - 1e-3) n n^T: only the normal is needed.
/// `spacing` is the points' typical distance to their neighbours: it only sets the cost.
pub fn plane_covariances(
    points: &[[f32; 3]],
    index: &SpatialIndex,
    k: usize,
    spacing: f32,
) -> Vec<Matrix3<f64>> {
    // On a surface sampled at `spacing`, 20 neighbours lie within about 2.5 spacings.
    let likely = KNN_BALL_SPACINGS * spacing;
    points
        .par_iter()
        .map(|p| {
            let nb = index.knn_near(p, k, likely);
            let (cov, n) = crate::cloud::normals::covariance(nb.iter().map(|n| points[n.index as usize]));
            if n < 3 {
                return Matrix3::identity();
            }
            let (_, normal) = smallest_eigenpair(&cov);
            Matrix3::identity() - (1.0 - 1e-3) * normal * normal.transpose()
        })
        .collect()
}

/// The first ball tried for the covariances' neighbours, in point spacings (on a synthetic room
/// corner 3 left 3 % of the points to the fallback for 20 neighbours, and cost less than 2.5 or 4).
const KNN_BALL_SPACINGS: f32 = 3.0;

fn v3(p: [f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Compose a left update with `t0`: the rotation exp(omega) about `pivot`, then the
/// translation t (q -> R (q - pivot) + pivot + t).
fn apply_update(delta: &Vector6<f64>, t0: &Transform, pivot: &Vector3<f64>) -> Transform {
    let rot = Rotation3::new(Vector3::new(delta[0], delta[1], delta[2]));
    let shift = pivot - rot * pivot + Vector3::new(delta[3], delta[4], delta[5]);
    let mut up = Transform::identity();
    up.fixed_view_mut::<3, 3>(0, 0).copy_from(rot.matrix());
    up[(0, 3)] = shift.x;
    up[(1, 3)] = shift.y;
    up[(2, 3)] = shift.z;
    up * t0
}

/// Where the updates rotate: the source's centroid under `t`. Rotating about the frame's
/// origin instead makes the step's second-order error |omega|^2 |q| grow with the distance to
/// it: clouds 1e5 m from their origin (georeferenced scans) diverged by 31 m.
fn pivot_of(source: &[[f32; 3]], t: &Transform) -> Vector3<f64> {
    v3(transform_point(t, crate::cloud::centroid(source)))
}

struct Accum {
    h: Matrix6<f64>,
    b: Vector6<f64>,
    count: usize,
    sq: f64,
}

impl Accum {
    fn zero() -> Self {
        Accum { h: Matrix6::zeros(), b: Vector6::zeros(), count: 0, sq: 0.0 }
    }
    fn merge(mut self, o: Accum) -> Self {
        self.h += o.h;
        self.b += o.b;
        self.count += o.count;
        self.sq += o.sq;
        self
    }
}

/// Refine `init` so that `source` (optionally with covariances for GICP) aligns to `target`.
pub fn refine(
    source: &[[f32; 3]],
    source_cov: Option<&[Matrix3<f64>]>,
    target: &RefineTarget,
    init: &Transform,
    p: &IcpParams,
) -> IcpResult {
    let mut t = *init;
    let mut iterations = 0;
    let mut converged = false;
    let d_max = p.max_correspondence_distance;
    if let Some(method) = p.method {
        let pivot = pivot_of(source, init);
        for _ in 0..p.max_iterations {
            iterations += 1;
            let acc = linearise(source, source_cov, target, &t, method, d_max, &pivot);
            if acc.count < 6 {
                break;
            }
            let Some(delta) = acc.h.cholesky().map(|c| c.solve(&(-acc.b))) else { break };
            t = apply_update(&delta, &t, &pivot);
            let rot = Vector3::new(delta[0], delta[1], delta[2]).norm();
            let trans = Vector3::new(delta[3], delta[4], delta[5]).norm();
            if rot < p.rotation_epsilon && trans < p.translation_epsilon {
                converged = true;
                break;
            }
        }
    }
    let (fitness, inlier_rmse) = evaluate(source, target, &t, d_max);
    IcpResult { transform: t, fitness, inlier_rmse, iterations, converged }
}

fn linearise(
    source: &[[f32; 3]],
    source_cov: Option<&[Matrix3<f64>]>,
    target: &RefineTarget,
    t: &Transform,
    method: Residual,
    d_max: f64,
    pivot: &Vector3<f64>,
) -> Accum {
    let rot = t.fixed_view::<3, 3>(0, 0).into_owned();
    let d2_max = (d_max * d_max) as f32;
    // Fixed chunks summed in order: the floating-point sums (and so the pose) do not depend on
    // how rayon happens to split the work.
    let parts: Vec<Accum> = source
        .par_chunks(CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let mut acc = Accum::zero();
            for (k, p) in chunk.iter().enumerate() {
                let i = c * CHUNK + k;
                accumulate(&mut acc, i, p, source_cov, target, t, &rot, method, (d_max, d2_max), pivot);
            }
            acc
        })
        .collect();
    parts.into_iter().fold(Accum::zero(), Accum::merge)
}

const CHUNK: usize = 512;

#[allow(clippy::too_many_arguments)]
#[inline]
fn accumulate(
    acc: &mut Accum,
    i: usize,
    p: &[f32; 3],
    source_cov: Option<&[Matrix3<f64>]>,
    target: &RefineTarget,
    t: &Transform,
    rot: &Matrix3<f64>,
    method: Residual,
    (d_max, d2_max): (f64, f32),
    pivot: &Vector3<f64>,
) {
    let q = transform_point(t, *p);
    let Some(nn) = target.index.nearest_within(&q, d_max as f32) else { return };
    if nn.dist2 > d2_max {
        return;
    }
    let j = nn.index as usize;
    let (qv, tv) = (v3(q), v3(target.points[j]));
    // Tukey biweight on the point distance: smooth, and zero at the correspondence distance.
    let u = (nn.dist2 as f64) / (d_max * d_max);
    let w = (1.0 - u) * (1.0 - u);
    match method {
        Residual::PointToPlane => {
            let Some(ns) = target.normals else { return };
            let n = v3(ns[j]);
            let r = (qv - tv).dot(&n);
            let mut jac = Vector6::zeros();
            jac.fixed_rows_mut::<3>(0).copy_from(&(qv - pivot).cross(&n));
            jac.fixed_rows_mut::<3>(3).copy_from(&n);
            acc.h += w * jac * jac.transpose();
            acc.b += w * r * jac;
        }
        Residual::Gicp => {
            let (Some(tc), Some(sc)) = (target.covariances, source_cov) else { return };
            let c = tc[j] + rot * sc[i] * rot.transpose();
            let Some(m) = c.try_inverse() else { return };
            let e = qv - tv;
            // e(delta) = q + omega x (q - pivot) + t - target: de/domega = -[q - pivot]x,
            // de/dt = I.
            let mut jac = nalgebra::Matrix3x6::zeros();
            jac.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-skew(&(qv - pivot))));
            jac.fixed_view_mut::<3, 3>(0, 3).copy_from(&Matrix3::identity());
            let jm = jac.transpose() * m;
            acc.h += w * jm * jac;
            acc.b += w * jm * e;
        }
    }
    acc.count += 1;
    acc.sq += nn.dist2 as f64;
}

/// Fitness (fraction of source points with a target neighbour within `d_max`) and inlier RMSE.
pub fn evaluate(source: &[[f32; 3]], target: &RefineTarget, t: &Transform, d_max: f64) -> (f64, f64) {
    if source.is_empty() {
        return (0.0, 0.0);
    }
    let d2_max = (d_max * d_max) as f32;
    let parts: Vec<(usize, f64)> = source
        .par_chunks(CHUNK)
        .map(|chunk| {
            let mut out = (0usize, 0.0f64);
            for p in chunk {
                if let Some(nn) = target.index.nearest_within(&transform_point(t, *p), d_max as f32)
                    && nn.dist2 <= d2_max
                {
                    out.0 += 1;
                    out.1 += nn.dist2 as f64;
                }
            }
            out
        })
        .collect();
    let (count, sq) = parts.into_iter().fold((0, 0.0), |a, b| (a.0 + b.0, a.1 + b.1));
    let rmse = if count > 0 { (sq / count as f64).sqrt() } else { 0.0 };
    (count as f64 / source.len() as f64, rmse)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::normals::estimate_normals;

    /// A box corner (three planes) so all six degrees of freedom are constrained.
    fn corner() -> Vec<[f32; 3]> {
        let mut pts = Vec::new();
        for i in 0..40 {
            for j in 0..40 {
                let (a, b) = (i as f32 * 0.025, j as f32 * 0.025);
                pts.push([a, b, 0.0]);
                pts.push([a, 0.0, b]);
                pts.push([0.0, a, b]);
            }
        }
        pts
    }

    fn small_motion() -> Transform {
        let r = Rotation3::from_euler_angles(0.03, -0.02, 0.04);
        let mut t = Transform::identity();
        t.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
        t[(0, 3)] = 0.03;
        t[(1, 3)] = -0.02;
        t[(2, 3)] = 0.025;
        t
    }

    #[test]
    fn both_methods_recover_a_small_motion() {
        let target = corner();
        let truth = small_motion();
        let inv = truth.try_inverse().unwrap();
        let source: Vec<[f32; 3]> = target.iter().map(|p| transform_point(&inv, *p)).collect();
        let index = SpatialIndex::new(&target);
        let normals = estimate_normals(&target, &index, 0.06, 30, [1.0, 1.0, 1.0]);
        let tc = plane_covariances(&target, &index, 20, 0.025);
        let sidx = SpatialIndex::new(&source);
        let sc = plane_covariances(&source, &sidx, 20, 0.025);
        let tgt =
            RefineTarget { points: &target, normals: Some(&normals), covariances: Some(&tc), index: &index };
        for method in [Residual::PointToPlane, Residual::Gicp] {
            let p = IcpParams {
                method: Some(method),
                max_correspondence_distance: 0.15,
                max_iterations: 50,
                rotation_epsilon: 1e-7,
                translation_epsilon: 1e-7,
            };
            let r = refine(&source, Some(&sc), &tgt, &Transform::identity(), &p);
            let err = (r.transform - truth).abs().max();
            assert!(err < 1e-3, "{method:?}: error {err}, {r:?}");
            assert!(r.fitness > 0.99, "{r:?}");
        }
    }
}
