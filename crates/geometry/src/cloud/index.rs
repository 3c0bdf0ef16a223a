//! Exact 3-D neighbour search over a fixed set of points (a k-d tree from `kiddo`).
//!
//! All radii are plain distances in metres here; the squared-distance convention of the
//! underlying tree stays inside this file.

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
        // A radius query (a handful of points at the refinement's distances) and its minimum:
        // cheaper than the tree's bounded n-nearest search with its heap, and unlike the
        // unbounded nearest-one search it never leaves the radius for far queries.
        self.tree
            .within_unsorted::<SquaredEuclidean>(q, radius * radius)
            .into_iter()
            .min_by(|a, b| a.distance.total_cmp(&b.distance).then(a.item.cmp(&b.item)))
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
}
