//! Both clouds made ready for matching, and the match sets made from them: what the pipeline's
//! first stages hand to the contest among poses and to image-feature fusion.

use super::matching::{Features, Match};
use super::poses::Positions;
use super::result::Timings;
use super::sensing::Sensing;
use super::sets::MatchSetLabel;
use crate::cloud::PointCloud;
use crate::cloud::index::SpatialIndex;
use crate::cloud::voxel::{Downsampled, VoxelChoice};
use std::time::Instant;

/// One cloud at the descriptor resolution.
pub struct Prepared {
    pub down: Downsampled,
    pub normals: Vec<[f32; 3]>,
    pub features: Features,
    pub index: SpatialIndex,
}

/// Both clouds ready for matching: descriptor-resolution clouds with normals, FPFH and a
/// spatial index, plus the refinement-resolution clouds. Image-feature fusion (`features/`)
/// starts from here, adds its own match sets and calls [`super::pipeline::finish`].
pub struct PreparedPair {
    pub voxel: VoxelChoice,
    pub source: Prepared,
    pub target: Prepared,
    /// The refinement-resolution clouds, taken by the contest ([`PreparedPair::take_fine`]).
    pub(super) fine: (Downsampled, Downsampled),
    /// Where each cloud's sensor stood, decided once ([`super::sensing`]).
    pub sensing: Sensing,
    pub timings: Timings,
    pub(super) started: Instant,
}

impl PreparedPair {
    /// The refinement-resolution clouds, moved out (an empty pair stays behind).
    pub(super) fn take_fine(&mut self) -> (Downsampled, Downsampled) {
        let empty = || Downsampled { cloud: PointCloud::default(), representative: vec![], counts: vec![] };
        std::mem::replace(&mut self.fine, (empty(), empty()))
    }
}

/// A labelled set of putative correspondences between the descriptor-resolution clouds.
/// Every set gets its own robust estimates; all candidates compete in one verdict, and the
/// result says which set won.
pub struct MatchSet {
    pub label: MatchSetLabel,
    pub matches: Vec<Match>,
}

impl MatchSet {
    /// The correspondences as positions in the descriptor-resolution clouds.
    pub fn positions(&self, pair: &PreparedPair) -> Positions {
        let s = &pair.source.down.cloud.points;
        let t = &pair.target.down.cloud.points;
        (
            self.matches.iter().map(|m| s[m.source as usize]).collect(),
            self.matches.iter().map(|m| t[m.target as usize]).collect(),
        )
    }
}
