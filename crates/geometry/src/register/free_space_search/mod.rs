//! The volumetric free-space translation search.
//!
//! On repetitive structure (a row of identical cabinet doors) every local descriptor prefers a
//! pose slid by one element, and the slide explains the matches as well as the truth. What the
//! sensors saw of empty space does not repeat: under the slid pose one view's surfaces land in
//! the space the other saw through. Keeping a candidate's rotation, this scores every
//! translation in a window at once by 3-D cross-correlation of voxel grids (FFT):
//!
//! * agree(t) = source occupied voxels on target occupied voxels,
//! * violate(t) = source occupied in target free space + source free space on target surfaces,
//! * score(t) = agree(t) - 2 violate(t) (violations are the stronger evidence, as in the
//!   per-point free-space check).
//!
//! Whether the best translation replaces the candidate's is the selection's decision
//! ([`crate::register::selection::take_offer`]).

pub mod fft3;
pub mod grid;

use super::Transform;
use fft3::{Fft3, Spectrum, fast_len};
use grid::{Block, Grids, ViewSpace};

/// The largest correlation grid searched: 8 M cells, about 0.5 GB across the search's grids and
/// spectra (7-Scenes frames at 5 cm take 1-1.5 M).
pub const MAX_CELLS: usize = 8_000_000;

/// Both views' occupied and free samples, prepared once per registration.
pub struct FreeSpaceScene {
    /// Where the source's sensor was, in its cloud's frame.
    origin: [f32; 3],
    /// The views (source, target), or the samples the larger one would have needed.
    views: Result<(ViewSpace, ViewSpace), u64>,
    voxel: f64,
    /// Half-width of the translation window, in voxels.
    window: usize,
    /// Only translations keeping this fraction of the pose's agreeing voxels compete.
    keep_agreement: f32,
}

/// What the search found around one pose.
#[derive(Debug, Clone, Copy)]
pub struct SearchOutcome {
    /// The pose's own translation and the best one in the window.
    pub here: [f64; 3],
    pub best: [f64; 3],
    pub score_here: f64,
    pub score_best: f64,
    pub agree_here: usize,
    pub agree_best: usize,
    /// Distance between the two translations (m).
    pub shift: f64,
    /// Grid cells of one correlation.
    pub cells: usize,
}

/// Why a pose was not searched: the scene is too large for its voxel size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SearchSkip {
    /// A view's rays need more free-space samples than [`grid::MAX_FREE_SAMPLES`].
    TooManySamples { samples: u64 },
    /// The correlation grid needs more cells than [`MAX_CELLS`].
    TooManyCells { cells: usize },
}

impl std::fmt::Display for SearchSkip {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SearchSkip::TooManySamples { samples } => write!(
                f,
                "skipped: the views' rays need {samples} free-space samples, more than the search allows \
                 ({}): the scene is far larger than the voxel",
                grid::MAX_FREE_SAMPLES
            ),
            SearchSkip::TooManyCells { cells } => write!(
                f,
                "skipped: the scene needs {cells} grid cells, more than the search allows ({MAX_CELLS})"
            ),
        }
    }
}

impl FreeSpaceScene {
    /// The clouds with their sensors' positions (source, target), each in its cloud's frame;
    /// free space stops `margin`
    /// before each surface; translations within `window_voxels` voxels of a pose that keep
    /// `keep_agreement` of its agreeing voxels are searched.
    pub fn new(
        source: &[[f32; 3]],
        target: &[[f32; 3]],
        origins: ([f32; 3], [f32; 3]),
        voxel: f64,
        margin: f64,
        window_voxels: f64,
        keep_agreement: f64,
    ) -> Self {
        let (s, t) = rayon::join(
            || ViewSpace::new(source, origins.0, voxel, margin),
            || ViewSpace::new(target, origins.1, voxel, margin),
        );
        let views = match (s, t) {
            (Ok(s), Ok(t)) => Ok((s, t)),
            (Err(a), Err(b)) => Err(a.max(b)),
            (Err(n), _) | (_, Err(n)) => Err(n),
        };
        FreeSpaceScene {
            origin: origins.0,
            views,
            voxel,
            window: window_voxels.max(1.0).round() as usize,
            keep_agreement: keep_agreement as f32,
        }
    }

    /// Score every translation within the window around `pose`'s, keeping its rotation, unless
    /// the scene is too large for its voxel size ([`SearchSkip`]).
    pub fn search(&self, pose: &Transform) -> Result<SearchOutcome, SearchSkip> {
        let (source, target) =
            self.views.as_ref().map_err(|&samples| SearchSkip::TooManySamples { samples })?;
        let v = self.voxel;
        let w = self.window;
        let rot = pose.fixed_view::<3, 3>(0, 0).into_owned();
        let t0 = [pose[(0, 3)], pose[(1, 3)], pose[(2, 3)]];
        let turn = |p: &[f64; 3]| {
            let q = rot * nalgebra::Vector3::from(*p);
            [q.x, q.y, q.z]
        };
        let (s_occ, s_free): (Vec<[f64; 3]>, Vec<[f64; 3]>) =
            (source.occupied.iter().map(turn).collect(), source.free.iter().map(turn).collect());
        // The free space lies between the sensor and the surfaces, so surfaces and sensor bound it.
        let origin = self.origin.map(f64::from);
        let tight = Block::around_bulk(&s_occ, turn(&origin), v);
        // The source block, padded so that every offset in [0, 2w] stays clear of wrap-around:
        // source cell i meets target cell i + d with i + d < ns + 2w <= n.
        // Checked before the 5-smooth lengths are sought: above the limit that search is slow,
        // and the product can overflow.
        let padded = tight.dims.map(|ns| ns.saturating_add(2 * w + 1));
        let at_least = padded.iter().fold(1usize, |n, &d| n.saturating_mul(d));
        if at_least > MAX_CELLS {
            return Err(SearchSkip::TooManyCells { cells: at_least });
        }
        let dims = padded.map(fast_len);
        let cells = dims[0] * dims[1] * dims[2];
        if cells > MAX_CELLS {
            return Err(SearchSkip::TooManyCells { cells });
        }
        let source_block = Block { dims, ..tight };
        // Target cell j sits where source cell j - w lands under the pose's own translation.
        let target_block =
            Block { origin: [0, 1, 2].map(|k| tight.origin[k] + t0[k] - w as f64 * v), voxel: v, dims };
        let (gs, gt) = rayon::join(
            || Grids::new(&source_block, &s_occ, &s_free),
            || Grids::new(&target_block, &target.occupied, &target.free),
        );
        drop((s_occ, s_free));
        let fft = Fft3::new(dims);
        // The target's free grid becomes To - 2 Tf in place: the grids go into the transforms
        // as they are, with no copies.
        let Grids { occupied: so, free: sf } = gs;
        let Grids { occupied: to, free: mut tw } = gt;
        for (f, o) in tw.iter_mut().zip(&to) {
            *f = o - 2.0 * *f;
        }
        let ((fso, fsf), (fto, ftw)) = rayon::join(
            || rayon::join(|| fft.forward(so), || fft.forward(sf)),
            || rayon::join(|| fft.forward(to), || fft.forward(tw)),
        );
        // score = corr(So, To - 2 Tf) - 2 corr(Sf, To), with corr(a, b) <-> conj(A) B; and
        // agree = corr(So, To) on its own, since the best score is sought only among
        // translations that keep enough of the pose's agreement.
        let (score, agree) = rayon::join(
            || {
                let product = (0..fso.0.len())
                    .map(|i| fso.0[i].conj() * ftw.0[i] - 2.0 * fsf.0[i].conj() * fto.0[i])
                    .collect();
                fft.inverse(Spectrum(product))
            },
            || fft.inverse(Spectrum(fso.0.iter().zip(&fto.0).map(|(a, b)| a.conj() * b).collect())),
        );
        let [nx, ny, nz] = dims;
        debug_assert!(nx > 2 * w && ny > 2 * w && nz > 2 * w);
        let cell = |d: [usize; 3]| (d[0] * ny + d[1]) * nz + d[2];
        let agree_here = agree[cell([w; 3])].round() as usize;
        let floor = self.keep_agreement * agree_here as f32;
        let mut best = [w; 3];
        for dx in 0..=2 * w {
            for dy in 0..=2 * w {
                let row = (dx * ny + dy) * nz;
                for dz in 0..=2 * w {
                    if agree[row + dz] + 0.5 >= floor && score[row + dz] > score[cell(best)] {
                        best = [dx, dy, dz];
                    }
                }
            }
        }
        let translation = |d: [usize; 3]| [0, 1, 2].map(|k| t0[k] + (d[k] as f64 - w as f64) * v);
        let tb = translation(best);
        let shift = ((tb[0] - t0[0]).powi(2) + (tb[1] - t0[1]).powi(2) + (tb[2] - t0[2]).powi(2)).sqrt();
        Ok(SearchOutcome {
            here: t0,
            best: tb,
            score_here: score[cell([w; 3])].round() as f64,
            score_best: score[cell(best)].round() as f64,
            agree_here,
            agree_best: agree[cell(best)].round() as usize,
            shift,
            cells,
        })
    }
}

#[cfg(test)]
mod tests;
