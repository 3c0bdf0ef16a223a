//! How firmly the overlap's surfaces pin a pose's translation: the translation part of ICP's
//! stability analysis (Gelfand et al., "Geometrically stable sampling for the ICP algorithm",
//! 2003). A point on a surface constrains a shift only along its normal, so the mean of n n^T
//! over the points in contact has a small eigenvalue along any direction few normals face: a
//! floor and one wall leave the line they share free, a corridor its axis. Along such a direction
//! the dense surfaces cannot tell the right translation from one 30 cm off, and only the
//! correspondences can.
//!
//! Measured on the 7-Scenes suites in every input form (descriptor resolution, contacts within
//! one voxel): right poses 0.020-0.17 (the lowest with 87 supporting matches), the poses 31-52 cm
//! off or turned 90 degrees that passed with 9-24 matches 0.009-0.017; right 3DLoMatch poses down
//! to 0.013 with 41-56 matches.

use super::refine::RefineTarget;
use super::{Transform, transform_point};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use serde::Serialize;

/// The weakest translation constraint of a pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct TranslationConstraint {
    /// Smallest eigenvalue of the mean n n^T over the source points in contact with the target
    /// (1/3 for normals facing every way evenly, 0 for a direction no normal faces).
    pub weakest: f64,
    /// The direction it belongs to (unit, target frame).
    pub direction: [f64; 3],
    /// Source points within `contact` of the target surface.
    pub contacts: usize,
}

/// Contacts below this count say nothing about the overlap's shape.
const MIN_CONTACTS: usize = 10;

/// The constraint `t` leaves on translation: over the `source` points that land within `contact`
/// of a `target` point, the target's normals there. `None` without target normals or contacts.
pub fn translation_constraint(
    source: &[[f32; 3]],
    target: &RefineTarget,
    t: &Transform,
    contact: f64,
) -> Option<TranslationConstraint> {
    let normals = target.normals?;
    let mut sum = Matrix3::<f64>::zeros();
    let mut contacts = 0usize;
    for p in source {
        let q = transform_point(t, *p);
        let Some(hit) = target.index.nearest_within(&q, contact as f32) else { continue };
        let n = normals[hit.index as usize];
        let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
        sum += n * n.transpose();
        contacts += 1;
    }
    if contacts < MIN_CONTACTS {
        return None;
    }
    let eig = SymmetricEigen::new(sum / contacts as f64);
    let k = eig.eigenvalues.imin();
    let d = eig.eigenvectors.column(k);
    Some(TranslationConstraint {
        weakest: eig.eigenvalues[k].max(0.0),
        direction: [d[0], d[1], d[2]],
        contacts,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cloud::index::SpatialIndex;

    /// A floor (z = 0) and, when `with_side_wall`, walls at x = 0 and y = 0, 5 cm apart.
    fn room(with_side_wall: bool) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let (mut pts, mut nrm) = (Vec::new(), Vec::new());
        for i in 0..40 {
            for j in 0..40 {
                let (a, b) = (i as f32 * 0.05, j as f32 * 0.05);
                pts.push([a, b, 0.0]);
                nrm.push([0.0, 0.0, 1.0]);
                pts.push([0.0, a, b + 0.05]);
                nrm.push([1.0, 0.0, 0.0]);
                if with_side_wall {
                    pts.push([a + 0.05, 0.0, b + 0.05]);
                    nrm.push([0.0, 1.0, 0.0]);
                }
            }
        }
        (pts, nrm)
    }

    fn measure(with_side_wall: bool) -> TranslationConstraint {
        let (pts, nrm) = room(with_side_wall);
        let index = SpatialIndex::new(&pts);
        let target = RefineTarget { points: &pts, normals: Some(&nrm), covariances: None, index: &index };
        translation_constraint(&pts, &target, &Transform::identity(), 0.05).unwrap()
    }

    #[test]
    fn a_corner_pins_every_direction() {
        let c = measure(true);
        assert!((c.weakest - 1.0 / 3.0).abs() < 0.01, "{c:?}");
    }

    #[test]
    fn a_floor_and_one_wall_leave_their_common_line_free() {
        let c = measure(false);
        assert!(c.weakest < 1e-9, "{c:?}");
        // The free direction is the y axis, where floor and wall meet.
        assert!(c.direction[1].abs() > 0.999, "{c:?}");
    }
}
