//! CPU kernels for the hot paths, written because candle 0.11's CPU versions leave most of the
//! time on the table here (measured with `gpcr bench generation`): its convolution re-lays the
//! weights and the input out for every call on one thread, and its elementwise and softmax ops
//! use scalar `exp`/`erf` on one thread. Each kernel takes contiguous f32 tensors on the CPU;
//! callers fall back to candle's ops for other devices and dtypes.

pub mod activations;
pub mod attention;
pub mod attention_grad;
pub mod conv;
pub mod conv_grad;
pub mod direct;
pub mod linear;
pub mod math;
pub mod norm;

use candle_core::{CpuStorage, Layout, Result, Storage};

/// The CPU storage of a tensor a CPU kernel was handed (the training kernels read their weights
/// through it).
pub(crate) fn cpu_storage<'a>(s: &'a Storage, what: &str) -> Result<&'a CpuStorage> {
    match s {
        Storage::Cpu(c) => Ok(c),
        _ => candle_core::bail!("{what}: a CPU kernel got a tensor on another device"),
    }
}

/// The f32 data of a contiguous tensor.
pub(crate) fn slice<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else { candle_core::bail!("{what}: f32 only") };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{what}: input must be contiguous"),
    }
}

/// Run `f` on the f32 data of `ts`, each made contiguous first (`what` names them in errors):
/// how the training ops' backward passes read their operands.
pub(crate) fn with_slices<T>(
    ts: &[&candle_core::Tensor],
    what: &str,
    f: impl FnOnce(&[&[f32]]) -> Result<T>,
) -> Result<T> {
    let owned: Vec<candle_core::Tensor> = ts.iter().map(|t| t.contiguous()).collect::<Result<_>>()?;
    let guards: Vec<_> = owned.iter().map(|t| t.storage_and_layout()).collect();
    let mut views = Vec::with_capacity(guards.len());
    for (s, l) in &guards {
        views.push(slice(cpu_storage(s, what)?, l, what)?);
    }
    f(&views)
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
