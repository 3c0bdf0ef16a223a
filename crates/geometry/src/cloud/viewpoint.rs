//! Where a cloud's sensor stood, read from its points alone.
//!
//! A depth frame is a 2.5-D surface: seen from its sensor every point is visible, so along each
//! line of sight nothing lies in front of the surface the points form. Seen from anywhere else,
//! parts of that surface hide others. [`self_occlusion`] measures the fraction of points hidden
//! from a candidate origin behind the cloud's own surface (a z-buffer over bearings, with a depth
//! tolerance that grows at grazing incidence, where one bin spans a long stretch of surface).
//! Measured on 7-Scenes Kinect frames at 2.5 cm: 0.4-3.3 % from each frame's own sensor; 4.1 %
//! from 13 cm away and 6-17 % from 0.3-1.2 m away (the first frame's camera, as a SLAM export puts
//! every frame in it). [`recover`] searches for the origin that hides the fewest points; the
//! callers decide what fraction makes a single view (`register::sensing`).

use super::normals::covariance;
use nalgebra::{SymmetricEigen, Vector3};
use rayon::prelude::*;

/// A pinhole view has all its bearings within this angle of their mean (depth cameras: 30-60
/// degrees half-diagonal); farther spreads are no single pinhole view from there.
pub const MAX_HALF_ANGLE_DEG: f64 = 75.0;

/// Points allowed outside that cone (stray returns) before the origin is ruled out.
const OUTSIDE_CONE: f64 = 0.002;

/// Enclosed gaps longer than this many bins are openings (windows, out of range), not shadows.
const GAP_RUN: usize = 40;

/// The z-buffer's bins at most: coarser bins beyond (a far origin sees the cloud tiny).
const MAX_BINS: usize = 4_000_000;

/// What one candidate origin sees of a cloud.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Occlusion {
    /// Fraction of points hidden behind the cloud's own surface.
    pub hidden: f64,
    /// Uncovered bins enclosed by covered ones along rows and columns (shadows seen from the
    /// side), as a fraction of the covered bins.
    pub gaps: f64,
    /// Mean bearing from the origin (unit).
    pub axis: [f64; 3],
    /// Largest angle between a bearing and the axis, degrees (stray returns excluded).
    pub half_angle_deg: f64,
}

/// The fraction of `points` hidden from `origin` behind the cloud's own surface. `normals`
/// (unoriented, one per point) set the incidence; `spacing` is the points' spacing (their voxel
/// size). `None` when the points are not one pinhole view from `origin`: bearings wider than
/// [`MAX_HALF_ANGLE_DEG`], or a point at the origin itself.
pub fn self_occlusion(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    origin: [f64; 3],
    spacing: f64,
) -> Option<Occlusion> {
    if points.is_empty() || normals.len() != points.len() || spacing.is_nan() || spacing <= 0.0 {
        return None;
    }
    let mut bearings = Vec::with_capacity(points.len());
    let mut ranges = Vec::with_capacity(points.len());
    let mut sum = Vector3::zeros();
    for p in points {
        let d = Vector3::new(p[0] as f64 - origin[0], p[1] as f64 - origin[1], p[2] as f64 - origin[2]);
        let r = d.norm();
        if !(r > 1e-6 && r.is_finite()) {
            return None;
        }
        let b = d / r;
        sum += b;
        bearings.push(b);
        ranges.push(r);
    }
    let axis = sum.try_normalize(1e-12)?;
    let min_cos = MAX_HALF_ANGLE_DEG.to_radians().cos();
    // Gnomonic coordinates around the axis: a virtual pinhole looking along it. Bearings outside
    // the cone keep NaN coordinates and take no part below.
    let helper = if axis.x.abs() < 0.9 { Vector3::x() } else { Vector3::y() };
    let e1 = axis.cross(&helper).normalize();
    let e2 = axis.cross(&e1);
    let (mut outside, mut widest) = (0usize, 1.0f64);
    let (mut u0, mut u1, mut v0, mut v1) =
        (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    let uv: Vec<[f64; 2]> = bearings
        .iter()
        .map(|b| {
            let c = b.dot(&axis);
            if c < min_cos {
                outside += 1;
                return [f64::NAN; 2];
            }
            widest = widest.min(c);
            let (u, v) = (b.dot(&e1) / c, b.dot(&e2) / c);
            (u0, u1, v0, v1) = (u0.min(u), u1.max(u), v0.min(v), v1.max(v));
            [u, v]
        })
        .collect();
    if outside as f64 > OUTSIDE_CONE * points.len() as f64 {
        return None;
    }
    let half_angle_deg = widest.clamp(-1.0, 1.0).acos().to_degrees();
    let mut median = ranges.clone();
    let mid = median.len() / 2;
    let median = *median.select_nth_unstable_by(mid, f64::total_cmp).1;
    // One bin spans about 0.7 point spacings at the median range (the prototype's 0.4 degrees for
    // 2.5 cm voxels at 2.5 m), coarser when the grid would be too large.
    let mut bin = 0.7 * spacing / median.max(1e-9);
    let cells = |bin: f64| ((u1 - u0) / bin + 1.0) * ((v1 - v0) / bin + 1.0);
    while cells(bin) > MAX_BINS as f64 {
        bin *= 1.5;
    }
    let cols = ((u1 - u0) / bin) as usize + 1;
    let rows = ((v1 - v0) / bin) as usize + 1;
    // Each point's bin (column, row) once: u0 <= u <= u1 keeps both inside the grid.
    const OUT: u32 = u32::MAX;
    let bins: Vec<[u32; 2]> = uv
        .iter()
        .map(|&[u, v]| {
            if u.is_nan() {
                return [OUT; 2];
            }
            let (c, r) = (((u - u0) / bin) as usize, ((v - v0) / bin) as usize);
            [c.min(cols - 1) as u32, r.min(rows - 1) as u32]
        })
        .collect();
    drop(uv);
    let slot = |[c, r]: [u32; 2]| r as usize * cols + c as usize;
    let mut nearest = vec![f64::INFINITY; rows * cols];
    for (&q, &r) in bins.iter().zip(&ranges) {
        if q[0] != OUT {
            let s = &mut nearest[slot(q)];
            *s = s.min(r);
        }
    }
    let mut hidden = 0usize;
    let mut covered = vec![false; rows * cols];
    for (((&q, &r), b), n) in bins.iter().zip(&ranges).zip(&bearings).zip(normals) {
        if q[0] == OUT {
            continue;
        }
        // The tolerance is at least `spacing`: most points (the visible ones) need no more.
        let front = nearest[slot(q)];
        if r > front + spacing {
            let n = Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64);
            let incidence = n.dot(b).abs().clamp(0.1, 1.0);
            // Along a surface at this incidence one bin spans bin * r * tan(incidence angle) in
            // depth.
            let tolerance = spacing + bin * r * (1.0 - incidence * incidence).sqrt() / incidence;
            if r > front + tolerance {
                hidden += 1;
            }
        }
        // The point's patch of surface (0.75 spacings across) as bins, for the coverage.
        let reach = (0.75 * spacing / (r * bin)).round() as usize;
        let (c, row) = (q[0] as usize, q[1] as usize);
        let (c0, c1) = (c.saturating_sub(reach), c.saturating_add(reach).min(cols - 1));
        for rr in row.saturating_sub(reach)..=row.saturating_add(reach).min(rows - 1) {
            covered[rr * cols + c0..=rr * cols + c1].fill(true);
        }
    }
    let filled = covered.iter().filter(|c| **c).count().max(1);
    let gaps = enclosed_gaps(&covered, rows, cols, GAP_RUN)
        .min(enclosed_gaps_columns(&covered, rows, cols, GAP_RUN));
    Some(Occlusion {
        hidden: hidden as f64 / points.len() as f64,
        gaps: gaps as f64 / filled as f64,
        axis: [axis.x, axis.y, axis.z],
        half_angle_deg,
    })
}

/// Uncovered bins between covered ones in the same row, in runs of at most `run`.
fn enclosed_gaps(covered: &[bool], rows: usize, cols: usize, run: usize) -> usize {
    (0..rows).map(|r| gaps_in(covered[r * cols..(r + 1) * cols].iter().copied(), run)).sum()
}

/// The same down the columns, read row by row (one open run per column) to stay in cache.
fn enclosed_gaps_columns(covered: &[bool], rows: usize, cols: usize, run: usize) -> usize {
    let (mut open, mut seen, mut total) = (vec![0usize; cols], vec![false; cols], 0);
    for row in covered.chunks_exact(cols).take(rows) {
        for ((&c, open), seen) in row.iter().zip(&mut open).zip(&mut seen) {
            if c {
                if *seen && *open <= run {
                    total += *open;
                }
                (*open, *seen) = (0, true);
            } else {
                *open += 1;
            }
        }
    }
    total
}

fn gaps_in(line: impl Iterator<Item = bool>, run: usize) -> usize {
    let (mut total, mut open, mut seen) = (0, 0, false);
    for c in line {
        if c {
            if seen && open <= run {
                total += open;
            }
            (open, seen) = (0, true);
        } else {
            open += 1;
        }
    }
    total
}

impl Occlusion {
    /// What the search minimises: hidden points (an origin too far forward or aside) plus
    /// enclosed gaps (one too far back or aside sees the shadows behind objects).
    pub fn cost(&self) -> f64 {
        self.hidden + self.gaps
    }
}

/// The search renders every start and step on at most this many points (every k-th, at a
/// spacing sqrt(k) times coarser, so a sparser cloud hides and leaves gaps alike): one
/// rendering of a 40 000-point fragment cost as much as the rest of its registration.
const SEARCH_POINTS: usize = 6000;

/// Renderings of the full-resolution polish after the search on fewer points: without it the
/// normals of fused fragments (which face the best viewpoint found) moved enough to cost
/// 3DLoMatch 5 of 42 pairs.
const POLISH_EVALUATIONS: usize = 36;

/// The origin from which the fewest points are hidden, searched deterministically: starts in 26
/// directions around the centroid at 0.4, 0.8 and 1.5 times the cloud's extent, the four best
/// refined by a shrinking pattern search, on at most [`SEARCH_POINTS`] points; then polished
/// and measured on all of them down to `spacing` (what the single-view thresholds were
/// calibrated on). `None` when no start sees the cloud as one
/// pinhole view.
pub fn recover(points: &[[f32; 3]], normals: &[[f32; 3]], spacing: f64) -> Option<([f64; 3], Occlusion)> {
    let frame = Frame::of(points, spacing)?;
    let k = points.len().div_ceil(SEARCH_POINTS).max(1);
    if k == 1 || normals.len() != points.len() {
        let (o, s) = search(points, normals, spacing, &frame)?;
        return Some(([o.x, o.y, o.z], s));
    }
    let (few, few_normals): (Vec<[f32; 3]>, Vec<[f32; 3]>) =
        points.iter().zip(normals).step_by(k).map(|(p, n)| (*p, *n)).unzip();
    let coarse = spacing * (k as f64).sqrt();
    let (o, _) = search(&few, &few_normals, coarse, &frame)?;
    let score = |o: &Vector3<f64>| self_occlusion(points, normals, [o.x, o.y, o.z], spacing);
    let s = score(&o)?;
    let (o, s) = pattern_search(&score, &frame.axes, o, s, coarse, spacing, POLISH_EVALUATIONS);
    Some(([o.x, o.y, o.z], s))
}

/// A cloud's centroid, principal axes and extent: where the search starts and which way it steps.
struct Frame {
    centroid: Vector3<f64>,
    axes: Vec<Vector3<f64>>,
    extent: f64,
}

impl Frame {
    fn of(points: &[[f32; 3]], spacing: f64) -> Option<Frame> {
        let (cov, n) = covariance(points.iter().copied());
        if n < 10 {
            return None;
        }
        let mut centroid = Vector3::zeros();
        for p in points {
            centroid += Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        }
        centroid /= n as f64;
        let extent = points
            .iter()
            .map(|p| (Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - centroid).norm())
            .fold(0.0f64, f64::max)
            .max(spacing);
        let eig = SymmetricEigen::new(cov);
        let axes = (0..3).map(|k| eig.eigenvectors.column(k).into_owned()).collect();
        Some(Frame { centroid, axes, extent })
    }
}

fn search(
    points: &[[f32; 3]],
    normals: &[[f32; 3]],
    spacing: f64,
    frame: &Frame,
) -> Option<(Vector3<f64>, Occlusion)> {
    let score = |o: &Vector3<f64>| self_occlusion(points, normals, [o.x, o.y, o.z], spacing);
    // Starts all around the cloud: the 26 directions of a cube in its principal frame (faces,
    // edges, corners) at three distances. Axis-only starts missed sensors that look along a
    // diagonal of the room (28 of 72 7-Scenes frames under random poses).
    let axes = &frame.axes;
    let origins: Vec<Vector3<f64>> = cube_directions()
        .flat_map(|(a, b, c)| {
            let dir = (axes[0] * a + axes[1] * b + axes[2] * c).normalize();
            [0.4, 0.8, 1.5].map(|f| frame.centroid + dir * (f * frame.extent))
        })
        .collect();
    // In parallel, in a fixed order: the two clouds of a pair search side by side, and a
    // smaller one no longer leaves a core idle while the larger finishes.
    let mut starts: Vec<(Vector3<f64>, Occlusion)> =
        origins.into_par_iter().filter_map(|o| score(&o).map(|s| (o, s))).collect();
    starts.sort_by(|a, b| a.1.cost().total_cmp(&b.1.cost()));
    starts.truncate(4);
    let refined: Vec<(Vector3<f64>, Occlusion)> = starts
        .into_par_iter()
        .map(|(o, s)| pattern_search(&score, axes, o, s, 0.25 * frame.extent, spacing, 120))
        .collect();
    let mut best: Option<(Vector3<f64>, Occlusion)> = None;
    for (o, s) in refined {
        if best.as_ref().is_none_or(|b| s.cost() < b.1.cost()) {
            best = Some((o, s));
        }
    }
    best
}

/// Steps along the principal axes while one lowers the cost, halving the step when none does,
/// down to `min_step` or `evaluations` renderings.
fn pattern_search(
    score: &impl Fn(&Vector3<f64>) -> Option<Occlusion>,
    axes: &[Vector3<f64>],
    mut o: Vector3<f64>,
    mut s: Occlusion,
    mut step: f64,
    min_step: f64,
    evaluations: usize,
) -> (Vector3<f64>, Occlusion) {
    let mut spent = 0;
    // The point the search last moved away from: a step back lands on it again, and it cost
    // more than where the search stands (it moved only to lower the cost), so it is not
    // rendered again (13 % of the pattern searches' renderings on 3DMatch fragments); the same
    // path and result.
    let mut left: Option<Vector3<f64>> = None;
    while step >= min_step && spent < evaluations {
        let mut moved = false;
        for axis in axes {
            for sign in [1.0, -1.0] {
                let q = o + axis * (sign * step);
                spent += 1;
                if left.is_some_and(|l| (l - q).norm() <= 1e-9 * step) {
                    continue;
                }
                if let Some(t) = score(&q)
                    && t.cost() < s.cost()
                {
                    left = Some(o);
                    (o, s, moved) = (q, t, true);
                }
            }
        }
        if !moved {
            step *= 0.5;
        }
    }
    (o, s)
}

/// The 26 neighbours of a cube's centre, as direction weights.
fn cube_directions() -> impl Iterator<Item = (f64, f64, f64)> {
    (0..27)
        .map(|k| ((k % 3) as f64 - 1.0, ((k / 3) % 3) as f64 - 1.0, (k / 9) as f64 - 1.0))
        .filter(|&d| d != (0.0, 0.0, 0.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A room corner seen from `eye`: a back wall at z = 3 with a box in front, as the surface
    /// points a depth camera at the origin would return (every ray's first hit). The box's shadow
    /// on the wall (0.6 m across) stays under [`GAP_RUN`] bins: a shadow, not an opening.
    fn frame() -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        let (mut pts, mut nrm) = (Vec::new(), Vec::new());
        for i in 0..120 {
            for j in 0..90 {
                let (x, y) = (-0.8 + i as f32 * (1.6 / 120.0), -0.6 + j as f32 * (1.2 / 90.0));
                // The ray through (x, y, 1) hits the box face at z = 1.5 when it passes inside.
                let (z, n) = if x.abs() < 0.1 && y.abs() < 0.1 {
                    (1.5, [0.0, 0.0, 1.0])
                } else {
                    (3.0, [0.0, 0.0, 1.0])
                };
                pts.push([x * z, y * z, z]);
                nrm.push(n);
            }
        }
        (pts, nrm)
    }

    #[test]
    fn the_sensor_sees_every_point_and_a_displaced_origin_does_not() {
        let (pts, nrm) = frame();
        // 0.04 m: the wall's sample spacing (rays 0.0133 rad apart at 3 m).
        let at = self_occlusion(&pts, &nrm, [0.0; 3], 0.04).unwrap();
        assert!(at.hidden < 0.005 && at.gaps < 0.02, "{at:?}");
        // The frame's corner rays: atan(hypot(0.8, 0.6)) = 45 degrees off the axis.
        assert!((at.half_angle_deg - 45.0).abs() < 3.0, "{at:?}");
        let off = self_occlusion(&pts, &nrm, [0.4, 0.0, 0.0], 0.04).unwrap();
        assert!(off.hidden > 4.0 * at.hidden.max(0.002), "{off:?}");
    }

    #[test]
    fn bearings_all_around_are_no_pinhole_view() {
        let pts: Vec<[f32; 3]> =
            (0..360).map(|d| (d as f32).to_radians()).map(|a| [a.cos(), a.sin(), 0.0]).collect();
        let nrm = vec![[1.0, 0.0, 0.0]; pts.len()];
        assert!(self_occlusion(&pts, &nrm, [0.0; 3], 0.02).is_none());
    }

    #[test]
    fn the_search_finds_a_moved_sensor() {
        let (pts, nrm) = frame();
        let shift = [1.0f32, -2.0, 0.5];
        let moved: Vec<[f32; 3]> =
            pts.iter().map(|p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]]).collect();
        let (o, s) = recover(&moved, &nrm, 0.04).unwrap();
        // Occlusion pins the sensor across the view, not along it (backing away hides nothing):
        // check the distance to the true viewing axis, the line x = 1, y = -2.
        let lateral = ((o[0] - 1.0).powi(2) + (o[1] + 2.0).powi(2)).sqrt();
        assert!(s.hidden < 0.01 && lateral < 0.2, "{o:?} {s:?}");
    }
}
