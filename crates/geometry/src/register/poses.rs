//! The vocabulary the estimation rounds, the slide search, the selection and the verdict share:
//! correspondences as positions, how far apart two poses are, and which correspondences a pose
//! explains. A module of its own, so that none of them reaches into another for it.

use super::{Transform, transform_point};
use nalgebra::Rotation3;

/// Correspondences as positions: the source points and, at the same index, the target points
/// they were matched to.
pub type Positions = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// Rotation angle (degrees) between two transforms and how far apart they put `pivot`, a
/// physical point of the source's scene (where its sensor stood: [`super::sensing::Sensing::anchor`]),
/// not its coordinate origin: the same two poses then differ by the same distance in whatever
/// frame the clouds come (with an origin 5 m away, 1 degree alone would read as 8.7 cm).
pub fn pose_difference(a: &Transform, b: &Transform, pivot: [f32; 3]) -> (f64, f64) {
    let d = a.try_inverse().unwrap_or_else(Transform::identity) * b;
    let r = Rotation3::from_matrix(&d.fixed_view::<3, 3>(0, 0).into_owned());
    let (qa, qb) = (transform_point(a, pivot), transform_point(b, pivot));
    let t = ((qa[0] - qb[0]).powi(2) + (qa[1] - qb[1]).powi(2) + (qa[2] - qb[2]).powi(2)).sqrt();
    (r.angle().to_degrees(), t as f64)
}

/// The correspondences (indices) that `t` maps within `dist` of the points they were matched to.
pub fn inliers_under(t: &Transform, sx: &[[f32; 3]], tx: &[[f32; 3]], dist: f64) -> Vec<usize> {
    let d2 = (dist * dist) as f32;
    (0..sx.len())
        .filter(|&i| {
            let q = transform_point(t, sx[i]);
            let b = tx[i];
            (q[0] - b[0]).powi(2) + (q[1] - b[1]).powi(2) + (q[2] - b[2]).powi(2) <= d2
        })
        .collect()
}
