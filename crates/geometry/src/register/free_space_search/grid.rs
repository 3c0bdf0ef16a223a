//! What one view says about space: the surfaces it saw (occupied) and the space its rays crossed
//! on the way (free), as points in the view's own frame, and their voxel grids.
//!
//! A ray from the sensor to a surface point is empty up to shortly before the point; sampling it
//! every 0.7 voxel marks every voxel it crosses. Rays to a voxel-downsampled surface are at most
//! a voxel apart at the surface and closer nearer the sensor, so together they fill the seen
//! free space without holes. The same construction serves a pinhole camera and a spherical
//! sweep: only the sensor's position matters, not how it scanned.

/// Occupied and free-space samples of one view, in its own frame (f64, as the grids place them).
pub struct ViewSpace {
    pub occupied: Vec<[f64; 3]>,
    pub free: Vec<[f64; 3]>,
}

/// The most free-space samples one view may hold: as many as the largest correlation grid has
/// cells ([`super::MAX_CELLS`]; 192 MB of samples). Real views take far fewer (7-Scenes frames
/// at 5 cm 0.1-0.6 M, the LiDAR pair at 0.5 m 0.2 M). A view that needs more is far larger than
/// its voxel (500 copies of one point get a voxel of 2.5e-10; a frame 1e9 m from its sensor gets
/// rays of 3e10 samples), and sampling it would exhaust memory before the grid's own limit is
/// even checked.
pub const MAX_FREE_SAMPLES: u64 = super::MAX_CELLS as u64;

impl ViewSpace {
    /// Surface points seen from `origin`; free samples stop `margin` before each surface. `Err`
    /// with the samples its rays would need when that is over [`MAX_FREE_SAMPLES`].
    pub fn new(points: &[[f32; 3]], origin: [f32; 3], voxel: f64, margin: f64) -> Result<Self, u64> {
        let step = (0.7 * voxel) as f32;
        let margin = margin as f32;
        let rays: Vec<([f32; 3], f32)> = points.iter().filter_map(|p| ray(p, origin, margin)).collect();
        // Counted before anything is sampled, in f64 (a degenerate voxel overflows any integer),
        // as an upper bound: one sample more per ray. Within the budget the loop below cannot
        // stall either: `s += step` stops moving only past 2^24 steps along one ray.
        let needed: f64 =
            rays.iter().map(|&(_, r)| (f64::from(r - margin) / f64::from(step)).floor() + 1.0).sum();
        if needed > MAX_FREE_SAMPLES as f64 {
            return Err(needed.min(u64::MAX as f64) as u64);
        }
        let mut free = Vec::with_capacity(needed as usize);
        for (u, r) in rays {
            let mut s = 0.5 * step;
            while s < r - margin {
                free.push([0, 1, 2].map(|k| (origin[k] + u[k] * s) as f64));
                s += step;
            }
        }
        Ok(ViewSpace { occupied: points.iter().map(|p| p.map(f64::from)).collect(), free })
    }
}

/// The unit direction from `origin` to `p` and its length, for points beyond `margin`.
fn ray(p: &[f32; 3], origin: [f32; 3], margin: f32) -> Option<([f32; 3], f32)> {
    let d = [p[0] - origin[0], p[1] - origin[1], p[2] - origin[2]];
    let r = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    (r.is_finite() && r > margin).then(|| ([d[0] / r, d[1] / r, d[2] / r], r))
}

/// An axis-aligned block of voxels: cell `i` spans `origin + i * voxel` onwards.
#[derive(Debug, Clone, Copy)]
pub struct Block {
    pub origin: [f64; 3],
    pub voxel: f64,
    pub dims: [usize; 3],
}

impl Block {
    /// The block that holds every point, one voxel of slack on each side.
    pub fn around<'a>(points: impl Iterator<Item = &'a [f64; 3]>, voxel: f64) -> Self {
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in points {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        if !lo[0].is_finite() {
            return Block { origin: [0.0; 3], voxel, dims: [1; 3] };
        }
        let origin = [lo[0] - voxel, lo[1] - voxel, lo[2] - voxel];
        // Saturating: a block too large to count is refused by the search, not wrapped to a small one.
        let dims = [0, 1, 2].map(|k| (((hi[k] - origin[k]) / voxel).floor() as usize).saturating_add(2));
        Block { origin, voxel, dims }
    }

    /// The block that holds the bulk of `points` (the 0.5-99.5 percentiles per axis, so a few
    /// stray far returns cannot blow the grid up) and `keep` (the sensor), one voxel of slack.
    pub fn around_bulk(points: &[[f64; 3]], keep: [f64; 3], voxel: f64) -> Self {
        if points.is_empty() {
            return Block::around(std::iter::once(&keep), voxel);
        }
        let mut lo = [0.0; 3];
        let mut hi = [0.0; 3];
        let mut axis: Vec<f64> = Vec::with_capacity(points.len());
        for k in 0..3 {
            axis.clear();
            axis.extend(points.iter().map(|p| p[k]));
            let n = axis.len();
            let (a, b) = (n / 200, (n - 1) - n / 200);
            lo[k] = *axis.select_nth_unstable_by(a, f64::total_cmp).1;
            hi[k] = *axis.select_nth_unstable_by(b, f64::total_cmp).1;
        }
        Block::around([lo, hi, keep].iter(), voxel)
    }

    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The cell a point falls in, `None` outside.
    #[inline]
    pub fn cell(&self, p: &[f64; 3]) -> Option<usize> {
        let mut i = [0usize; 3];
        for k in 0..3 {
            let f = ((p[k] - self.origin[k]) / self.voxel).floor();
            if !(f >= 0.0 && f < self.dims[k] as f64) {
                return None;
            }
            i[k] = f as usize;
        }
        Some((i[0] * self.dims[1] + i[1]) * self.dims[2] + i[2])
    }
}

/// A view voxelised: 1 where occupied, and 1 where free (and not occupied).
pub struct Grids {
    pub occupied: Vec<f32>,
    pub free: Vec<f32>,
}

impl Grids {
    /// Voxelise samples already placed in the block's frame.
    pub fn new(block: &Block, occupied: &[[f64; 3]], free: &[[f64; 3]]) -> Self {
        let n = block.len();
        let mut occ = vec![0f32; n];
        let mut fr = vec![0f32; n];
        for p in occupied {
            if let Some(c) = block.cell(p) {
                occ[c] = 1.0;
            }
        }
        for p in free {
            if let Some(c) = block.cell(p)
                && occ[c] == 0.0
            {
                fr[c] = 1.0;
            }
        }
        Grids { occupied: occ, free: fr }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rays_fill_the_space_in_front_of_the_surface_only() {
        // A wall 2 m ahead, seen from the origin (points two voxels apart: one cell each).
        let wall: Vec<[f32; 3]> = (0..11)
            .flat_map(|i| (0..11).map(move |j| [-0.5 + i as f32 * 0.1, -0.5 + j as f32 * 0.1, 2.0]))
            .collect();
        let v = ViewSpace::new(&wall, [0.0; 3], 0.05, 0.1).expect("a small wall is within the budget");
        assert!(v.free.iter().all(|p| p[2] < 1.95 && p[2] > 0.0), "free space stops before the wall");
        let (occ, free) = (&v.occupied, &v.free);
        let block = Block::around(occ.iter().chain(free), 0.05);
        let g = Grids::new(&block, occ, free);
        assert_eq!(g.occupied.iter().sum::<f32>(), (11 * 11) as f32, "one cell per wall point");
        // The voxel halfway to the wall on the optical axis is free.
        let mid = block.cell(&[0.01, 0.01, 1.0]).unwrap();
        assert_eq!((g.free[mid], g.occupied[mid]), (1.0, 0.0));
        // Behind the wall nothing is known.
        assert!(block.cell(&[0.0, 0.0, 2.5]).is_none());
    }
}
