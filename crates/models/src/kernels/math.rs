//! Vectorisable `exp`, softmax and GEGLU for f32 slices. The loops are written branch-free so
//! LLVM vectorises them; on x86-64 they are compiled again with AVX2 + FMA and with AVX-512
//! enabled, and the widest the CPU has is chosen at run time. (`mul_add` is a real FMA there;
//! on a baseline x86-64 without FMA it is a slow but exact library call.)
//!
//! `exp`: Cephes `expf` (range reduction by ln 2, degree-6 polynomial), about 1 ulp.
//! `erf`: Abramowitz & Stegun 7.1.26 (max abs error 1.5e-7), the approximation PyTorch's own
//! vectorised CPU `erf` uses, so GEGLU here rounds like PyTorch's.

use rayon::prelude::*;

/// 1.5 * 2^23: adding it rounds an f32 of magnitude < 2^22 to an integer, held in the low
/// mantissa bits (no `floor`, no float-to-int cast: both keep LLVM from vectorising).
const ROUND: f32 = 12_582_912.0;

/// `a * b + c`: fused where the function is compiled with FMA, plain otherwise (a fused
/// multiply-add without the instruction is a slow library call).
trait MulAdd {
    fn ma(a: f32, b: f32, c: f32) -> f32;
}

struct Fused;
struct Plain;

impl MulAdd for Fused {
    #[inline(always)]
    fn ma(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

impl MulAdd for Plain {
    #[inline(always)]
    fn ma(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

#[inline(always)]
fn exp1<M: MulAdd>(x: f32) -> f32 {
    // max/min rather than clamp: NaN-free selects that vectorise (clamp keeps NaN and asserts).
    #[allow(clippy::manual_clamp)]
    let x = x.max(-87.336_54).min(88.376_26);
    let t = M::ma(x, std::f32::consts::LOG2_E, ROUND);
    let n = t - ROUND;
    let two_n = f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits()).wrapping_add(127) << 23);
    let r = M::ma(n, 2.121_944_4e-4, M::ma(n, -0.693_359_4, x));
    let mut p = 1.987_569_1e-4f32;
    for c in [1.398_199_9e-3, 8.333_452e-3, 4.166_579_6e-2, 1.666_666_5e-1, 0.5] {
        p = M::ma(p, r, c);
    }
    M::ma(p * r, r, r + 1.0) * two_n
}

#[inline(always)]
fn erf1<M: MulAdd>(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly =
        ((((1.061_405_4 * t - 1.453_152_1) * t + 1.421_413_8) * t - 0.284_496_74) * t + 0.254_829_6) * t;
    let y = 1.0 - poly * exp1::<M>(-a * a);
    y.copysign(x)
}

/// Lanes per vector step: one AVX-512 register, two AVX2 ones.
const LANES: usize = 16;

/// Row softmax body: `row = exp(row - max)`, returns the sum (the caller divides).
#[inline(always)]
fn softmax_body<M: MulAdd>(row: &mut [f32]) -> f32 {
    let mut m = [f32::NEG_INFINITY; LANES];
    let chunks = row.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..LANES {
            m[i] = m[i].max(c[i]);
        }
    }
    let mut max = m.iter().fold(f32::NEG_INFINITY, |a, &b| a.max(b));
    for &v in rest {
        max = max.max(v);
    }
    let mut s = [0f32; LANES];
    let mut chunks = row.chunks_exact_mut(LANES);
    for c in &mut chunks {
        for i in 0..LANES {
            c[i] = exp1::<M>(c[i] - max);
            s[i] += c[i];
        }
    }
    let mut sum: f32 = s.iter().sum();
    for v in chunks.into_remainder() {
        *v = exp1::<M>(*v - max);
        sum += *v;
    }
    sum
}

#[inline(always)]
fn geglu_body<M: MulAdd>(hg: &[f32], out: &mut [f32]) {
    let inner = out.len();
    let (h, g) = hg.split_at(inner);
    for ((o, &h), &g) in out.iter_mut().zip(h).zip(g) {
        *o = h * (0.5 * g * (1.0 + erf1::<M>(g * std::f32::consts::FRAC_1_SQRT_2)));
    }
}

/// GELU in place: exact (erf, as above) or PyTorch's tanh approximation, with
/// `tanh(u) = 1 - 2 / (1 + exp(2u))` (exp saturates cleanly at both ends).
#[inline(always)]
fn gelu_body<M: MulAdd>(x: &mut [f32], erf: bool) {
    if erf {
        for v in x.iter_mut() {
            *v = 0.5 * *v * (1.0 + erf1::<M>(*v * std::f32::consts::FRAC_1_SQRT_2));
        }
    } else {
        const K: f32 = 0.797_884_6; // sqrt(2 / pi)
        for v in x.iter_mut() {
            let u = K * M::ma(0.044_715 * *v * *v, *v, *v);
            let tanh = 1.0 - 2.0 / (1.0 + exp1::<M>(2.0 * u));
            *v = 0.5 * *v * (1.0 + tanh);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn gelu_avx512(x: &mut [f32], erf: bool) {
    gelu_body::<Fused>(x, erf)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_avx2(x: &mut [f32], erf: bool) {
    gelu_body::<Fused>(x, erf)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn softmax_avx512(row: &mut [f32]) -> f32 {
    softmax_body::<Fused>(row)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn geglu_avx512(hg: &[f32], out: &mut [f32]) {
    geglu_body::<Fused>(hg, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn softmax_avx2(row: &mut [f32]) -> f32 {
    softmax_body::<Fused>(row)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn geglu_avx2(hg: &[f32], out: &mut [f32]) {
    geglu_body::<Fused>(hg, out)
}

/// The widest vector unit: 2 = AVX-512, 1 = AVX2 + FMA, 0 = baseline.
#[cfg(target_arch = "x86_64")]
fn simd_level() -> u8 {
    use std::sync::OnceLock;
    static F: OnceLock<u8> = OnceLock::new();
    *F.get_or_init(|| {
        if is_x86_feature_detected!("avx512f") && is_x86_feature_detected!("fma") {
            2
        } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            1
        } else {
            0
        }
    })
}

/// `exp(x)` of one value, the vector kernels' polynomial (relative error under 3e-7).
pub fn exp_scalar(x: f32) -> f32 {
    exp1::<Plain>(x)
}

/// `erf(x)` of one value, the vector kernels' approximation (within 4e-7).
pub fn erf_scalar(x: f32) -> f32 {
    erf1::<Plain>(x)
}

/// `row = exp(row - max(row))`; returns the sum of the new row.
pub fn softmax_unnormalised(row: &mut [f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    match simd_level() {
        // SAFETY: the CPU supports the enabled features (checked at run time).
        2 => return unsafe { softmax_avx512(row) },
        1 => return unsafe { softmax_avx2(row) },
        _ => {}
    }
    softmax_body::<Plain>(row)
}

/// GEGLU over rows of `[h | g]` (each `2 * inner` wide): `out = h * gelu_erf(g)`.
pub fn geglu(hg: &[f32], out: &mut [f32], inner: usize) {
    out.par_chunks_mut(inner).zip(hg.par_chunks(2 * inner)).for_each(|(o, x)| {
        #[cfg(target_arch = "x86_64")]
        match simd_level() {
            // SAFETY: the CPU supports the enabled features (checked at run time).
            2 => return unsafe { geglu_avx512(x, o) },
            1 => return unsafe { geglu_avx2(x, o) },
            _ => {}
        }
        geglu_body::<Plain>(x, o)
    });
}

/// GELU of every element in place (`erf`: exact; else the tanh approximation), in parallel.
pub fn gelu(x: &mut [f32], erf: bool) {
    x.par_chunks_mut(1 << 14).for_each(|c| {
        #[cfg(target_arch = "x86_64")]
        match simd_level() {
            // SAFETY: the CPU supports the enabled features (checked at run time).
            2 => return unsafe { gelu_avx512(c, erf) },
            1 => return unsafe { gelu_avx2(c, erf) },
            _ => {}
        }
        gelu_body::<Plain>(c, erf)
    });
}

/// Sums of `x - c` and of its squares: f32 lanes within blocks of 1024, blocks added in f64
/// (vectorised, and as accurate as a plain f64 sum for these sizes).
#[inline(always)]
fn sums_body<M: MulAdd>(x: &[f32], c: f32) -> (f64, f64) {
    let (mut s, mut q) = (0f64, 0f64);
    for blk in x.chunks(1024) {
        let (mut ls, mut lq) = ([0f32; LANES], [0f32; LANES]);
        let chunks = blk.chunks_exact(LANES);
        let rest = chunks.remainder();
        for ch in chunks {
            for i in 0..LANES {
                let d = ch[i] - c;
                ls[i] += d;
                lq[i] = M::ma(d, d, lq[i]);
            }
        }
        let (mut bs, mut bq): (f32, f32) = (ls.iter().sum(), lq.iter().sum());
        for &v in rest {
            let d = v - c;
            bs += d;
            bq += d * d;
        }
        s += bs as f64;
        q += bq as f64;
    }
    (s, q)
}

/// `dst = src * scale + shift`, then SiLU when asked.
#[inline(always)]
fn affine_body<M: MulAdd>(src: &[f32], dst: &mut [f32], scale: f32, shift: f32, silu: bool) {
    if silu {
        for (o, &v) in dst.iter_mut().zip(src) {
            let y = M::ma(v, scale, shift);
            *o = y / (1.0 + exp1::<M>(-y));
        }
    } else {
        for (o, &v) in dst.iter_mut().zip(src) {
            *o = M::ma(v, scale, shift);
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn sums_avx512(x: &[f32], c: f32) -> (f64, f64) {
    sums_body::<Fused>(x, c)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn sums_avx2(x: &[f32], c: f32) -> (f64, f64) {
    sums_body::<Fused>(x, c)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma")]
unsafe fn affine_avx512(src: &[f32], dst: &mut [f32], scale: f32, shift: f32, silu: bool) {
    affine_body::<Fused>(src, dst, scale, shift, silu)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn affine_avx2(src: &[f32], dst: &mut [f32], scale: f32, shift: f32, silu: bool) {
    affine_body::<Fused>(src, dst, scale, shift, silu)
}

/// Mean and (biased) variance of `x`, two passes.
pub fn mean_var(x: &[f32]) -> (f64, f64) {
    let sums = |c: f32| -> (f64, f64) {
        #[cfg(target_arch = "x86_64")]
        match simd_level() {
            // SAFETY: the CPU supports the enabled features (checked at run time).
            2 => return unsafe { sums_avx512(x, c) },
            1 => return unsafe { sums_avx2(x, c) },
            _ => {}
        }
        sums_body::<Plain>(x, c)
    };
    let n = x.len().max(1) as f64;
    let mean = sums(0.0).0 / n;
    let (s, q) = sums(mean as f32);
    let d = s / n;
    (mean + d, (q / n - d * d).max(0.0))
}

/// `dst = src * scale + shift` (then SiLU when `silu`).
pub fn affine(src: &[f32], dst: &mut [f32], scale: f32, shift: f32, silu: bool) {
    #[cfg(target_arch = "x86_64")]
    match simd_level() {
        // SAFETY: the CPU supports the enabled features (checked at run time).
        2 => return unsafe { affine_avx512(src, dst, scale, shift, silu) },
        1 => return unsafe { affine_avx2(src, dst, scale, shift, silu) },
        _ => {}
    }
    affine_body::<Plain>(src, dst, scale, shift, silu)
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
            let e = exp1::<Plain>(x) as f64;
            worst = worst.max((e - (x as f64).exp()).abs() / (x as f64).exp());
        }
        assert!(worst < 3e-7, "exp relative error {worst}");
        for i in -600..600 {
            let x = i as f32 * 0.01;
            let want = libm_erf(x as f64);
            // A&S 7.1.26 is within 1.5e-7; f32 evaluation adds a few ulps.
            let (p, f) = (erf1::<Plain>(x) as f64, erf1::<Fused>(x) as f64);
            assert!((p - want).abs() < 4e-7 && (f - want).abs() < 4e-7, "erf({x}): {p} / {f} vs {want}");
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
    fn gelu_matches_both_definitions() {
        let xs: Vec<f32> = (-1200..1200).map(|i| i as f32 * 0.01).collect();
        let (mut e, mut t) = (xs.clone(), xs.clone());
        gelu(&mut e, true);
        gelu(&mut t, false);
        for ((&x, &e), &t) in xs.iter().zip(&e).zip(&t) {
            let xd = x as f64;
            let want_e = 0.5 * xd * (1.0 + libm_erf(xd / 2f64.sqrt()));
            let u = (2.0 / std::f64::consts::PI).sqrt() * (xd + 0.044715 * xd.powi(3));
            let want_t = 0.5 * xd * (1.0 + u.tanh());
            let tol = 1e-6 * (1.0 + xd.abs());
            assert!((e as f64 - want_e).abs() < tol, "erf gelu({x}): {e} vs {want_e}");
            assert!((t as f64 - want_t).abs() < tol, "tanh gelu({x}): {t} vs {want_t}");
        }
    }

    #[test]
    fn mean_var_is_accurate() {
        let x: Vec<f32> = (0..100_003).map(|i| 3.0 + ((i * 7919) % 1000) as f32 * 1e-3).collect();
        let n = x.len() as f64;
        let m = x.iter().map(|&v| v as f64).sum::<f64>() / n;
        let v = x.iter().map(|&a| (a as f64 - m).powi(2)).sum::<f64>() / n;
        let (mm, vv) = mean_var(&x);
        assert!((mm - m).abs() < 1e-6 && (vv - v).abs() / v < 1e-5, "{mm} {m} {vv} {v}");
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
