//! PCA of image features, fitted on both clouds' rows together so that both views land in one
//! shared basis (fitting each view separately would give incomparable axes).

use crate::register::matching::Features;
use nalgebra::{DMatrix, SymmetricEigen};

/// A fitted projection: `k` principal axes of `dim`-dimensional rows.
#[derive(Debug, Clone)]
pub struct Pca {
    pub mean: Vec<f32>,
    /// k x dim, one axis a row, strongest first.
    pub axes: DMatrix<f32>,
    /// Variance along each axis.
    pub variances: Vec<f32>,
}

impl Pca {
    /// Fit on the rows of `sets` whose flag is set; `k` is capped at the dimension.
    /// `None` when fewer than two rows are usable.
    pub fn fit(sets: &[(&Features, &[bool])], k: usize) -> Option<Pca> {
        let dim = sets.first()?.0.dim;
        let rows: Vec<&[f32]> =
            sets.iter().flat_map(|(f, ok)| (0..f.len()).filter(|&i| ok[i]).map(move |i| f.row(i))).collect();
        if rows.len() < 2 || dim == 0 {
            return None;
        }
        let n = rows.len() as f64;
        let mut mean = vec![0f64; dim];
        for r in &rows {
            mean.iter_mut().zip(*r).for_each(|(m, x)| *m += *x as f64);
        }
        mean.iter_mut().for_each(|m| *m /= n);
        // Covariance in f64 (sums over thousands of rows), dim x dim.
        let centred = DMatrix::<f64>::from_fn(dim, rows.len(), |d, i| rows[i][d] as f64 - mean[d]);
        let cov = (&centred * centred.transpose()) / (n - 1.0);
        let eig = SymmetricEigen::new(cov);
        let mut order: Vec<usize> = (0..dim).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]).then(a.cmp(&b)));
        let k = k.min(dim);
        let axes = DMatrix::<f32>::from_fn(k, dim, |r, d| {
            let col = order[r];
            // Fix each axis's sign (largest component positive): deterministic across platforms.
            let v = eig.eigenvectors.column(col);
            let big = (0..dim).max_by(|&a, &b| v[a].abs().total_cmp(&v[b].abs())).unwrap_or(0);
            (v[d] * v[big].signum()) as f32
        });
        let variances = order[..k].iter().map(|&c| eig.eigenvalues[c].max(0.0) as f32).collect();
        Some(Pca { mean: mean.into_iter().map(|m| m as f32).collect(), axes, variances })
    }

    pub fn dims(&self) -> usize {
        self.axes.nrows()
    }

    /// Project rows (k columns out); rows whose flag is unset become zeros.
    pub fn project(&self, f: &Features, ok: &[bool]) -> Features {
        let k = self.dims();
        let mut data = vec![0f32; f.len() * k];
        for i in 0..f.len() {
            if !ok[i] {
                continue;
            }
            let row = f.row(i);
            for a in 0..k {
                let axis = self.axes.row(a);
                data[i * k + a] = axis.iter().zip(row).zip(&self.mean).map(|((w, x), m)| w * (x - m)).sum();
            }
        }
        Features { dim: k, data }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_dominant_direction_and_reduces_dimension() {
        // Rows spread along (1, 1, 0) / sqrt 2 with small noise in the other directions.
        let rows: Vec<[f32; 3]> = (0..200)
            .map(|i| {
                let t = i as f32 / 20.0 - 5.0;
                let e = ((i * 7919) % 13) as f32 / 130.0 - 0.05;
                [t + e, t - e, 0.3 * e + 2.0]
            })
            .collect();
        let (a, b) = (Features::from_rows(&rows[..120]), Features::from_rows(&rows[120..]));
        let (oka, okb) = (vec![true; 120], vec![true; 80]);
        let pca = Pca::fit(&[(&a, &oka), (&b, &okb)], 2).unwrap();
        assert_eq!(pca.dims(), 2);
        let ax = pca.axes.row(0);
        assert!(
            (ax[0] - ax[1]).abs() < 1e-3 && (ax[0].abs() - std::f32::consts::FRAC_1_SQRT_2).abs() < 1e-3,
            "{ax:?}"
        );
        assert!(pca.variances[0] > 100.0 * pca.variances[1]);
        let p = pca.project(&a, &oka);
        assert_eq!(p.dim, 2);
        // The first coordinate is the position along the line (up to sign).
        assert!((p.row(0)[0].abs() - (5.0f32 * 2f32.sqrt() - 0.0).abs()).abs() < 0.5, "{:?}", p.row(0));
        let mut some = vec![true; 120];
        some[3] = false;
        assert!(pca.project(&a, &some).row(3).iter().all(|x| *x == 0.0));
        assert!(Pca::fit(&[(&a, &[false; 120])], 2).is_none());
    }
}
