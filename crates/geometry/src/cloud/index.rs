//! Exact 3-D neighbour search over a fixed set of points (a k-d tree from `kiddo`).
//!
//! All radii are plain distances in metres here; the squared-distance convention of the
//! underlying tree stays inside this file.

use kiddo::NearestNeighbour;
use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use std::num::NonZero;

/// A k-d tree over a slice of points; items are indices into that slice.
pub struct SpatialIndex {
    tree: ImmutableKdTree<f32, u32, 3, 32>,
    len: usize,
}

/// One neighbour: its index and squared distance to the query.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbour {
    pub index: u32,
    pub dist2: f32,
}

impl SpatialIndex {
    pub fn new(points: &[[f32; 3]]) -> Self {
        SpatialIndex { tree: ImmutableKdTree::new_from_slice(points), len: points.len() }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// The nearest point, or `None` for an empty index.
    pub fn nearest(&self, q: &[f32; 3]) -> Option<Neighbour> {
        if self.len == 0 {
            return None;
        }
        let n = self.tree.nearest_one::<SquaredEuclidean>(q);
        Some(Neighbour { index: n.item, dist2: n.distance })
    }

    /// The nearest point within `radius`, if any. Much cheaper than [`Self::nearest`] for
    /// queries far from every point: the search never leaves the radius.
    pub fn nearest_within(&self, q: &[f32; 3], radius: f32) -> Option<Neighbour> {
        if self.len == 0 {
            return None;
        }
        // The tree's bounded search for one item prunes by the best distance found so far as
        // well as by the radius; a plain radius query collects every point in the ball first
        // (measured 2.2x slower at the refinement's widest stage, 2 voxels, and 1.2x at half a
        // voxel; equal for queries far from every point, where nearest-one search is 50x slower).
        let one = NonZero::new(1).expect("1 is not zero");
        self.tree
            .nearest_n_within::<SquaredEuclidean>(q, radius * radius, one, false)
            .into_iter()
            .next()
            .map(|n| Neighbour { index: n.item, dist2: n.distance })
    }

    /// Up to `max_nn` nearest points within `radius`, nearest first (Open3D's hybrid search).
    /// Equal distances are ordered by index so results never depend on the tree's layout.
    pub fn hybrid(&self, q: &[f32; 3], radius: f32, max_nn: usize) -> Vec<Neighbour> {
        if max_nn == 0 || self.len == 0 {
            return Vec::new();
        }
        // A plain radius query, sorted and cut here, beats the tree's bounded-heap search for the
        // neighbourhood sizes used (tens to a hundred points).
        let mut v: Vec<Neighbour> = self
            .tree
            .within_unsorted::<SquaredEuclidean>(q, radius * radius)
            .into_iter()
            .map(|n| Neighbour { index: n.item, dist2: n.distance })
            .collect();
        let order = |a: &Neighbour, b: &Neighbour| a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index));
        if v.len() > max_nn {
            v.select_nth_unstable_by(max_nn - 1, order);
            v.truncate(max_nn);
        }
        v.sort_unstable_by(order);
        v
    }

    /// Like [`Self::hybrid`] around point `center` of the index itself, without that point and
    /// in no particular (but deterministic) order: at most `max_nn - 1` others, the nearest
    /// ones (ties by index). Cheaper where order does not matter (descriptor sums).
    pub fn hybrid_others(&self, q: &[f32; 3], center: u32, radius: f32, max_nn: usize) -> Vec<Neighbour> {
        if max_nn <= 1 || self.len == 0 {
            return Vec::new();
        }
        let mut v: Vec<Neighbour> = self
            .tree
            .within_unsorted::<SquaredEuclidean>(q, radius * radius)
            .into_iter()
            .filter(|n| n.item != center)
            .map(|n| Neighbour { index: n.item, dist2: n.distance })
            .collect();
        let keep = max_nn - 1;
        if v.len() > keep {
            v.select_nth_unstable_by(keep - 1, |a, b| {
                a.dist2.total_cmp(&b.dist2).then(a.index.cmp(&b.index))
            });
            v.truncate(keep);
        }
        v
    }

    /// The `k` nearest points, nearest first.
    pub fn knn(&self, q: &[f32; 3], k: usize) -> Vec<Neighbour> {
        let Some(k) = NonZero::new(k.min(self.len)) else { return Vec::new() };
        self.tree
            .nearest_n::<SquaredEuclidean>(q, k)
            .into_iter()
            .map(|n| Neighbour { index: n.item, dist2: n.distance })
            .collect()
    }

    /// The `k` nearest points, nearest first (ties by index), found first by a radius
    /// query of `likely_radius`: when the ball holds `k` points they are the nearest, and
    /// collecting a ball of a few dozen beats the tree's k-nearest search (1.3-1.8x at 20
    /// neighbours in three point spacings, `benches/geometry_kernels`). Sparser places fall back
    /// to the plain search; the radius only sets the cost.
    pub fn knn_near(&self, q: &[f32; 3], k: usize, likely_radius: f32) -> Vec<Neighbour> {
        let k = k.min(self.len);
        if k == 0 {
            return Vec::new();
        }
        let mut v = self.tree.within_unsorted::<SquaredEuclidean>(q, likely_radius * likely_radius);
        if v.len() < k {
            return self.knn(q, k);
        }
        let order = |a: &NearestNeighbour<f32, u32>, b: &NearestNeighbour<f32, u32>| {
            a.distance.total_cmp(&b.distance).then(a.item.cmp(&b.item))
        };
        if v.len() > k {
            v.select_nth_unstable_by(k - 1, order);
            v.truncate(k);
        }
        v.sort_unstable_by(order);
        v.into_iter().map(|n| Neighbour { index: n.item, dist2: n.distance }).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute(points: &[[f32; 3]], q: &[f32; 3], r: f32) -> Vec<u32> {
        let mut v: Vec<(f32, u32)> = points
            .iter()
            .enumerate()
            .map(|(i, p)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2), i as u32))
            .filter(|(d, _)| *d <= r * r)
            .collect();
        v.sort_by(|a, b| a.partial_cmp(b).unwrap());
        v.into_iter().map(|(_, i)| i).collect()
    }

    #[test]
    fn hybrid_matches_brute_force() {
        let pts: Vec<[f32; 3]> = (0..500)
            .map(|i| [(i % 10) as f32 * 0.1, ((i / 10) % 10) as f32 * 0.1, (i / 100) as f32 * 0.1])
            .collect();
        let idx = SpatialIndex::new(&pts);
        let q = [0.43, 0.51, 0.22];
        let got: Vec<u32> = idx.hybrid(&q, 0.25, 1000).iter().map(|n| n.index).collect();
        assert_eq!(got, brute(&pts, &q, 0.25));
        assert_eq!(idx.hybrid(&q, 0.25, 3).len(), 3);
        assert_eq!(idx.nearest(&[0.0, 0.0, 0.0]).unwrap().index, 0);
        assert!(SpatialIndex::new(&[]).nearest(&q).is_none());
    }

    /// Irregular points, so that distances rarely tie and the brute-force order is the answer.
    fn scattered(n: usize) -> Vec<[f32; 3]> {
        (0..n)
            .map(|i| {
                let t = i as f32;
                [(t * 0.618).fract(), (t * 0.414).fract(), (t * 0.732).fract() * 0.5]
            })
            .collect()
    }

    #[test]
    fn the_nearest_within_a_radius_is_the_brute_force_nearest() {
        let pts = scattered(800);
        let idx = SpatialIndex::new(&pts);
        for (i, q) in [[0.3, 0.7, 0.2], [0.05, 0.95, 0.4], [2.0, 2.0, 2.0]].iter().enumerate() {
            for r in [0.01f32, 0.05, 0.2, 1.0] {
                let want = brute(&pts, q, r).first().copied();
                assert_eq!(idx.nearest_within(q, r).map(|n| n.index), want, "query {i}, radius {r}");
            }
        }
    }

    #[test]
    fn knn_near_finds_the_k_nearest_whatever_the_radius() {
        let pts = scattered(800);
        let idx = SpatialIndex::new(&pts);
        let q = [0.41, 0.52, 0.23];
        let want: Vec<u32> = brute(&pts, &q, 10.0).into_iter().take(20).collect();
        // A ball too small (the fallback), about right, and far too large.
        for r in [0.001f32, 0.12, 5.0] {
            let got: Vec<u32> = idx.knn_near(&q, 20, r).iter().map(|n| n.index).collect();
            assert_eq!(got, want, "radius {r}");
        }
        assert_eq!(idx.knn_near(&q, 2000, 0.1).len(), 800);
        assert!(SpatialIndex::new(&[]).knn_near(&q, 5, 0.1).is_empty());
    }
}
