//! CPU kernels for the hot paths, written because candle 0.11's CPU versions leave most of the
//! time on the table here (measured with `gpcr bench generation`): its convolution re-lays the
//! weights and the input out for every call on one thread, and its elementwise and softmax ops
//! use scalar `exp`/`erf` on one thread. Each kernel takes contiguous f32 tensors on the CPU;
//! callers fall back to candle's ops for other devices and dtypes.

pub mod attention;
pub mod conv;
pub mod linear;
pub mod math;

use candle_core::{CpuStorage, Layout, Result};

/// The f32 data of a contiguous tensor.
pub(crate) fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{what}: f32 only") };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: input must be contiguous"),
    }
}

/// Threads for gemm's own parallel loops (rayon's pool size).
pub(crate) fn gemm_par() -> gemm::Parallelism {
    let n = rayon::current_num_threads();
    if n > 1 { gemm::Parallelism::Rayon(n) } else { gemm::Parallelism::None }
}

/// A raw pointer that may cross threads: used where parallel tasks write disjoint parts of one
/// output buffer.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr(pub *mut f32);
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    /// The pointer (a method, so closures capture the `Send` wrapper, not the raw field).
    pub fn get(self) -> *mut f32 {
        self.0
    }
}

#[cfg(test)]
mod tests {
    /// `cargo test --release gemm_throughput -- --ignored --nocapture`: what the gemm crate
    /// reaches on this machine for the UNet's typical shapes.
    #[test]
    #[ignore]
    fn gemm_throughput() {
        for (m, n, k) in [(2048, 2048, 2048), (640, 2048, 5760), (4096, 320, 320), (4096, 2560, 320)] {
            let a = vec![0.5f32; m * k];
            let b = vec![0.25f32; k * n];
            let mut c = vec![0f32; m * n];
            let run = |c: &mut Vec<f32>| unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    c.as_mut_ptr(),
                    1,
                    n as isize,
                    false,
                    a.as_ptr(),
                    1,
                    k as isize,
                    b.as_ptr(),
                    1,
                    n as isize,
                    0.0,
                    1.0,
                    false,
                    false,
                    false,
                    super::gemm_par(),
                )
            };
            run(&mut c);
            let t = std::time::Instant::now();
            for _ in 0..3 {
                run(&mut c);
            }
            let dt = t.elapsed().as_secs_f64() / 3.0;
            eprintln!("{m} {n} {k}: {:.0} GFLOP/s", 2.0 * (m * n * k) as f64 / dt / 1e9);
        }
    }
}
