//! Point clouds: the in-memory type, sanitising, and the geometry that works on one cloud.

pub mod eigen3;
pub mod index;
pub mod io;
pub mod normals;
pub mod viewpoint;
pub mod voxel;

use crate::camera::Intrinsics;
use crate::error::{Error, ErrorCode, Result};
use serde::Serialize;

/// A point cloud in its own (sensor) frame, metres by convention.
///
/// Storage is plain `[f32; 3]` arrays: compact (12 bytes a point), directly usable by `kiddo`,
/// and convertible to nalgebra vectors where linear algebra is needed.
#[derive(Debug, Clone, Default)]
pub struct PointCloud {
    pub points: Vec<[f32; 3]>,
    /// Unit normals, when the file carried them or they were estimated.
    pub normals: Option<Vec<[f32; 3]>>,
    /// Per-point colour, 8 bits a channel.
    pub colors: Option<Vec<[u8; 3]>>,
    /// The camera the points were seen from, when known (depth images, or given by the caller).
    pub camera: Option<Intrinsics>,
    /// Where the sensor stood, in the points' frame, when the file says so (a PCD's VIEWPOINT
    /// other than the origin).
    pub viewpoint: Option<[f32; 3]>,
}

/// The mean of `points` (the origin for none), summed in f64: clouds of a million points at
/// metres from their origin lose centimetres summed in f32.
pub fn centroid(points: &[[f32; 3]]) -> [f32; 3] {
    let n = points.len().max(1) as f64;
    let mut c = [0f64; 3];
    for q in points {
        for k in 0..3 {
            c[k] += q[k] as f64 / n;
        }
    }
    c.map(|x| x as f32)
}

/// What sanitising did to a cloud, reported with every result.
#[derive(Debug, Clone, Copy, Default, Serialize, serde::Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "schema", derive(utoipa::ToSchema))]
pub struct SanitizeReport {
    pub points_in: usize,
    pub dropped_non_finite: usize,
    pub points_out: usize,
    /// The file's normals held NaN/Inf values and were discarded (points kept).
    pub normals_dropped: bool,
}

impl PointCloud {
    pub fn from_points(points: Vec<[f32; 3]>) -> Self {
        PointCloud { points, ..Default::default() }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Drop points with a NaN/Inf coordinate, then enforce the point limits.
    /// Non-finite normals do not cost the point (PCL and Open3D write NaN normals where they could
    /// not estimate one, and gpcr estimates its own): the file's normals are discarded instead.
    /// `name` is the file or upload part named in errors.
    pub fn sanitize(&mut self, name: &str, max_points: usize) -> Result<SanitizeReport> {
        let points_in = self.points.len();
        let normals_dropped =
            self.normals.as_ref().is_some_and(|ns| ns.iter().any(|n| n.iter().any(|c| !c.is_finite())));
        if normals_dropped {
            self.normals = None;
        }
        let keep: Vec<bool> = self.points.iter().map(|p| p.iter().all(|c| c.is_finite())).collect();
        let dropped = keep.iter().filter(|k| !**k).count();
        if dropped > 0 {
            retain_by(&mut self.points, &keep);
            if let Some(n) = self.normals.as_mut() {
                retain_by(n, &keep);
            }
            if let Some(c) = self.colors.as_mut() {
                retain_by(c, &keep);
            }
        }
        let report = SanitizeReport {
            points_in,
            dropped_non_finite: dropped,
            points_out: self.points.len(),
            normals_dropped,
        };
        if self.points.is_empty() {
            return Err(Error::invalid_cloud(
                name,
                format!("no usable points: {points_in} read, {dropped} dropped as NaN/Inf"),
            )
            .with("points_read", points_in)
            .with("dropped_non_finite", dropped));
        }
        if self.points.len() > max_points {
            return Err(Error::new(
                ErrorCode::PayloadTooLarge,
                format!("{name}: {} points exceed the limit of {max_points}", self.points.len()),
            )
            .with("file", name)
            .with("points", self.points.len())
            .with("limit", max_points));
        }
        Ok(report)
    }

    /// Axis-aligned bounding box (min, max). The cloud must not be empty.
    pub fn bounds(&self) -> ([f32; 3], [f32; 3]) {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in &self.points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        (lo, hi)
    }
}

fn retain_by<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
    let mut i = 0;
    v.retain(|_| {
        let k = keep[i];
        i += 1;
        k
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sanitize_drops_non_finite_and_reports() {
        let mut c =
            PointCloud::from_points(vec![[0.0, 0.0, 1.0], [f32::NAN, 0.0, 0.0], [1.0, f32::INFINITY, 0.0]]);
        c.colors = Some(vec![[1, 2, 3], [4, 5, 6], [7, 8, 9]]);
        let r = c.sanitize("x.ply", 10).unwrap();
        assert_eq!(
            r,
            SanitizeReport { points_in: 3, dropped_non_finite: 2, points_out: 1, normals_dropped: false }
        );
        assert_eq!(c.colors.unwrap(), vec![[1, 2, 3]]);
    }

    #[test]
    fn nan_normals_cost_the_normals_not_the_points() {
        let mut c = PointCloud::from_points(vec![[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]);
        c.normals = Some(vec![[0.0, 0.0, 1.0], [f32::NAN; 3]]);
        let r = c.sanitize("x.pcd", 10).unwrap();
        assert!(r.normals_dropped && c.normals.is_none() && c.len() == 2);
    }

    #[test]
    fn sanitize_rejects_empty_and_oversized() {
        let mut c = PointCloud::from_points(vec![[f32::NAN; 3]]);
        let e = c.sanitize("x.ply", 10).unwrap_err();
        assert_eq!(e.code, ErrorCode::InvalidPointCloud);
        assert!(e.message.contains("1 dropped"), "{}", e.message);
        let mut c = PointCloud::from_points(vec![[0.0; 3]; 5]);
        assert_eq!(c.sanitize("x.ply", 4).unwrap_err().code, ErrorCode::PayloadTooLarge);
    }
}
