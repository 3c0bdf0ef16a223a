//! Vectorisable `exp`, softmax and GEGLU for f32 slices. The loops are written branch-free so
//! LLVM vectorises them; on x86-64 they are compiled a second time with AVX2 + FMA enabled and
//! chosen at run time.
//!
//! `exp`: Cephes `expf` (range reduction by ln 2, degree-6 polynomial), about 1 ulp.
//! `erf`: Abramowitz & Stegun 7.1.26 (max abs error 1.5e-7), the approximation PyTorch's own
//! vectorised CPU `erf` uses, so GEGLU here rounds like PyTorch's.

use rayon::prelude::*;

#[inline(always)]
fn exp1(x: f32) -> f32 {
    let x = x.clamp(-87.336_54, 88.376_26);
    let n = (x * std::f32::consts::LOG2_E + 0.5).floor();
    let r = x - n * 0.693_359_4 - n * -2.121_944_4e-4;
    let z = r * r;
    let y = (((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 0.5)
        * z
        + r
        + 1.0;
    y * f32::from_bits(((n as i32 + 127) as u32) << 23)
}

#[inline(always)]
fn erf1(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly =
        ((((1.061_405_4 * t - 1.453_152_1) * t + 1.421_413_8) * t - 0.284_496_74) * t + 0.254_829_6) * t;
    let y = 1.0 - poly * exp1(-a * a);
    y.copysign(x)
}

/// Row softmax body: `row = exp(row - max)`, returns the sum (the caller divides).
#[inline(always)]
fn softmax_body(row: &mut [f32]) -> f32 {
    let mut m = [f32::NEG_INFINITY; 8];
    let chunks = row.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..8 {
            m[i] = m[i].max(c[i]);
        }
    }
    let mut max = m.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    for &v in rest {
        max = max.max(v);
    }
    let mut s = [0f32; 8];
    let mut chunks = row.chunks_exact_mut(8);
    for c in &mut chunks {
        for i in 0..8 {
            c[i] = exp1(c[i] - max);
            s[i] += c[i];
        }
    }
    let mut sum: f32 = s.iter().sum();
    for v in chunks.into_remainder() {
        *v = exp1(*v - max);
        sum += *v;
    }
    sum
}

#[inline(always)]
fn geglu_body(hg: &[f32], out: &mut [f32]) {
    let inner = out.len();
    let (h, g) = hg.split_at(inner);
    for ((o, &h), &g) in out.iter_mut().zip(h).zip(g) {
        *o = h * (0.5 * g * (1.0 + erf1(g * std::f32::consts::FRAC_1_SQRT_2)));
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_avx2(row: &mut [f32]) -> f32 {
    softmax_body(row)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn geglu_avx2(hg: &[f32], out: &mut [f32]) {
    geglu_body(hg, out)
}

#[cfg(target_arch = "x86_64")]
fn has_avx2() -> bool {
    use std::sync::OnceLock;
    static F: OnceLock<bool> = OnceLock::new();
    *F.get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
}

/// `row = exp(row - max(row))`; returns the sum of the new row.
pub fn softmax_unnormalised(row: &mut [f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2() {
        // SAFETY: the CPU supports AVX2 and FMA (checked above).
        return unsafe { softmax_avx2(row) };
    }
    softmax_body(row)
}

/// GEGLU over rows of `[h | g]` (each `2 * inner` wide): `out = h * gelu_erf(g)`.
pub fn geglu(hg: &[f32], out: &mut [f32], inner: usize) {
    out.par_chunks_mut(inner).zip(hg.par_chunks(2 * inner)).for_each(|(o, x)| {
        #[cfg(target_arch = "x86_64")]
        if has_avx2() {
            // SAFETY: the CPU supports AVX2 and FMA (checked above).
            unsafe { geglu_avx2(x, o) };
            return;
        }
        geglu_body(x, o)
    });
}

/// `[h | g] -> h * gelu_erf(g)` over the last dimension, as a candle op.
pub struct GegluOp;

impl candle_core::CustomOp1 for GegluOp {
    fn name(&self) -> &'static str {
        "gpcr-geglu"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let x = super::slice(s, l, "geglu")?;
        let mut dims = l.shape().dims().to_vec();
        let last = dims.last_mut().ok_or_else(|| candle_core::Error::Msg("geglu: scalar input".into()))?;
        let inner = *last / 2;
        *last = inner;
        let mut out = vec![0f32; x.len() / 2];
        geglu(x, &mut out, inner);
        Ok((candle_core::CpuStorage::F32(out), candle_core::Shape::from(dims)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_erf_are_accurate() {
        let mut worst = 0f64;
        for i in -8000..8000 {
            let x = i as f32 * 0.01;
            let e = exp1(x) as f64;
            worst = worst.max((e - (x as f64).exp()).abs() / (x as f64).exp());
        }
        assert!(worst < 3e-7, "exp relative error {worst}");
        for i in -600..600 {
            let x = i as f32 * 0.01;
            let want = libm_erf(x as f64);
            assert!((erf1(x) as f64 - want).abs() < 3e-7, "erf({x})");
        }
    }

    // erf by its series / continued fraction is overkill: integrate exp(-t^2) numerically.
    fn libm_erf(x: f64) -> f64 {
        let n = 20000;
        let h = x / n as f64;
        let mut s = 0.0;
        for k in 0..n {
            let t = (k as f64 + 0.5) * h;
            s += (-t * t).exp();
        }
        s * h * 2.0 / std::f64::consts::PI.sqrt()
    }

    #[test]
    fn softmax_matches_reference() {
        let mut row: Vec<f32> = (0..37).map(|i| (i as f32 * 0.37).sin() * 5.0).collect();
        let want: Vec<f64> = {
            let m = row.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b)) as f64;
            let e: Vec<f64> = row.iter().map(|&v| (v as f64 - m).exp()).collect();
            let s: f64 = e.iter().sum();
            e.iter().map(|v| v / s).collect()
        };
        let s = softmax_unnormalised(&mut row);
        for (a, b) in row.iter().zip(&want) {
            assert!((*a as f64 / s as f64 - b).abs() < 1e-6);
        }
    }
}
