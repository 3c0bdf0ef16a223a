//! 3-D real FFTs for cross-correlating voxel grids: every translation's score at once.
//!
//! A grid is `[x][y][z]` with z fastest. The forward transform runs real-to-complex along z,
//! then complex along y and x, each pass gathering its lines into a fresh buffer (so every line
//! is contiguous and the passes parallelise without shared writes). The spectrum therefore comes
//! out in `[kz][y][x]` order; only elementwise products happen there, and [`Fft3::inverse`]
//! undoes the same passes, so the order never leaks out.

use rayon::prelude::*;
use realfft::num_complex::Complex32;
use realfft::{ComplexToReal, RealFftPlanner, RealToComplex};
use rustfft::{Fft, FftPlanner};
use std::sync::Arc;

/// Plans for one grid size, reused for every grid of that size.
pub struct Fft3 {
    dims: [usize; 3],
    /// Complex bins along z: nz / 2 + 1.
    half: usize,
    r2c: Arc<dyn RealToComplex<f32>>,
    c2r: Arc<dyn ComplexToReal<f32>>,
    y_fwd: Arc<dyn Fft<f32>>,
    y_inv: Arc<dyn Fft<f32>>,
    x_fwd: Arc<dyn Fft<f32>>,
    x_inv: Arc<dyn Fft<f32>>,
}

/// A grid's spectrum, in the transform's own order.
pub struct Spectrum(pub Vec<Complex32>);

impl Fft3 {
    pub fn new(dims: [usize; 3]) -> Self {
        let [nx, ny, nz] = dims;
        let mut real = RealFftPlanner::<f32>::new();
        let mut complex = FftPlanner::<f32>::new();
        Fft3 {
            dims,
            half: nz / 2 + 1,
            r2c: real.plan_fft_forward(nz),
            c2r: real.plan_fft_inverse(nz),
            y_fwd: complex.plan_fft_forward(ny),
            y_inv: complex.plan_fft_inverse(ny),
            x_fwd: complex.plan_fft_forward(nx),
            x_inv: complex.plan_fft_inverse(nx),
        }
    }

    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// The forward transform of a real grid (consumed: the z pass uses it as scratch).
    pub fn forward(&self, mut grid: Vec<f32>) -> Spectrum {
        let [nx, ny, nz] = self.dims;
        let h = self.half;
        assert_eq!(grid.len(), nx * ny * nz, "grid size");
        // z: rows [x][y] of nz reals -> rows of h bins.
        let mut a = vec![Complex32::default(); nx * ny * h];
        grid.par_chunks_mut(nz).zip(a.par_chunks_mut(h)).for_each_init(
            || self.r2c.make_scratch_vec(),
            |scratch, (row, out)| {
                self.r2c.process_with_scratch(row, out, scratch).expect("sizes match the plan");
            },
        );
        // y: lines [x][kz] gathered from a[x][y][kz].
        let b = gathered_lines(&a, nx * h, ny, |line, y| (line / h * ny + y) * h + line % h, &*self.y_fwd);
        drop(a);
        // x: lines [kz][y] gathered from b[x][kz][y].
        Spectrum(gathered_lines(&b, h * ny, nx, |line, x| (x * h + line / ny) * ny + line % ny, &*self.x_fwd))
    }

    /// The inverse transform, normalised: `inverse(forward(g)) == g` up to rounding.
    pub fn inverse(&self, spectrum: Spectrum) -> Vec<f32> {
        let [nx, ny, nz] = self.dims;
        let h = self.half;
        let mut c = spectrum.0;
        assert_eq!(c.len(), h * ny * nx, "spectrum size");
        c.par_chunks_mut(nx).for_each(|line| self.x_inv.process(line));
        // y: lines [x][kz] gathered from c[kz][y][x].
        let b = gathered_lines(&c, nx * h, ny, |line, y| (line % h * ny + y) * nx + line / h, &*self.y_inv);
        drop(c);
        let scale = 1.0 / (nx * ny * nz) as f32;
        let mut grid = vec![0f32; nx * ny * nz];
        grid.par_chunks_mut(nz).enumerate().for_each_init(
            || (vec![Complex32::default(); h], self.c2r.make_scratch_vec()),
            |(row, scratch), (line, out)| {
                let (x, y) = (line / ny, line % ny);
                for (kz, slot) in row.iter_mut().enumerate() {
                    *slot = b[(x * h + kz) * ny + y];
                }
                // A real signal's DC (and, for even lengths, Nyquist) bins are real; products of
                // spectra keep them real up to rounding, which the real inverse refuses.
                row[0].im = 0.0;
                if nz % 2 == 0 {
                    row[h - 1].im = 0.0;
                }
                self.c2r.process_with_scratch(row, out, scratch).expect("sizes match the plan");
                for v in out.iter_mut() {
                    *v *= scale;
                }
            },
        );
        grid
    }
}

/// `lines` lines of `len` values, value k of line l taken from `src[at(l, k)]`, each line then
/// transformed in place: one pass of the 3-D transform, every line contiguous.
fn gathered_lines(
    src: &[Complex32],
    lines: usize,
    len: usize,
    at: impl Fn(usize, usize) -> usize + Sync,
    fft: &dyn Fft<f32>,
) -> Vec<Complex32> {
    let mut out = vec![Complex32::default(); lines * len];
    out.par_chunks_mut(len).enumerate().for_each(|(line, dst)| {
        for (k, slot) in dst.iter_mut().enumerate() {
            *slot = src[at(line, k)];
        }
        fft.process(dst);
    });
    out
}

/// The smallest length >= `n` whose only prime factors are 2, 3 and 5 (fast FFT sizes).
pub fn fast_len(n: usize) -> usize {
    (n.max(1)..)
        .find(|&m| {
            let mut k = m;
            for p in [2, 3, 5] {
                while k % p == 0 {
                    k /= p;
                }
            }
            k == 1
        })
        .expect("there is always a larger 5-smooth number")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_undoes_forward() {
        let dims = [6, 5, 8];
        let g: Vec<f32> = (0..240).map(|i| ((i * 37) % 11) as f32 - 5.0).collect();
        let fft = Fft3::new(dims);
        let back = fft.inverse(fft.forward(g.clone()));
        for (a, b) in g.iter().zip(&back) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }

    /// corr(d) = sum_i s(i) t(i + d), circular, against the direct sum.
    #[test]
    fn products_of_spectra_correlate() {
        let dims = [5, 4, 7];
        let n = 140;
        let s: Vec<f32> = (0..n).map(|i| ((i * 13) % 7) as f32).collect();
        let t: Vec<f32> = (0..n).map(|i| ((i * 29) % 5) as f32 - 1.0).collect();
        let fft = Fft3::new(dims);
        let (fs, ft) = (fft.forward(s.clone()), fft.forward(t.clone()));
        let prod = Spectrum(fs.0.iter().zip(&ft.0).map(|(a, b)| a.conj() * b).collect());
        let corr = fft.inverse(prod);
        let at = |x: usize, y: usize, z: usize| (x * 4 + y) * 7 + z;
        for (dx, dy, dz) in [(0, 0, 0), (1, 2, 3), (4, 3, 6), (2, 0, 5)] {
            let mut direct = 0.0;
            for x in 0..5 {
                for y in 0..4 {
                    for z in 0..7 {
                        direct += s[at(x, y, z)] * t[at((x + dx) % 5, (y + dy) % 4, (z + dz) % 7)];
                    }
                }
            }
            let got = corr[at(dx, dy, dz)];
            assert!((got - direct).abs() < 1e-2, "offset {dx},{dy},{dz}: {got} vs {direct}");
        }
    }

    #[test]
    fn fast_lengths_are_five_smooth() {
        assert_eq!(fast_len(1), 1);
        assert_eq!(fast_len(7), 8);
        assert_eq!(fast_len(121), 125);
        assert_eq!(fast_len(161), 162);
    }
}
