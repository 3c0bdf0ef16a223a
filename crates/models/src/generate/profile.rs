//! A tiny opt-in profiler: wall time per kind of operation, for `gpcr bench generation`.
//! Candle's CPU ops run synchronously, so timing the call is timing the work. Off by default:
//! then the cost is one relaxed atomic load per layer call.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;

#[derive(Debug, Clone, Copy)]
pub enum Op {
    Conv3x3,
    Conv1x1,
    Linear,
    Attention,
    GroupNorm,
    LayerNorm,
    Geglu,
    Elementwise,
    Layout,
}

pub const OPS: [(Op, &str); 9] = [
    (Op::Conv3x3, "conv 3x3 (and strided)"),
    (Op::Conv1x1, "conv 1x1"),
    (Op::Linear, "linear"),
    (Op::Attention, "attention (QK^T, softmax, AV)"),
    (Op::GroupNorm, "group norm (+SiLU)"),
    (Op::LayerNorm, "layer norm"),
    (Op::Geglu, "GEGLU gate (erf GELU x)"),
    (Op::Elementwise, "adds, scales, concat, upsample"),
    (Op::Layout, "head split/merge, permutes"),
];

static ENABLED: AtomicBool = AtomicBool::new(false);
static NANOS: [AtomicU64; 9] = [const { AtomicU64::new(0) }; 9];
static CALLS: [AtomicU64; 9] = [const { AtomicU64::new(0) }; 9];
static FLOPS: [AtomicU64; 9] = [const { AtomicU64::new(0) }; 9];

pub fn enable(on: bool) {
    ENABLED.store(on, Ordering::Relaxed);
}

pub fn reset() {
    for i in 0..NANOS.len() {
        NANOS[i].store(0, Ordering::Relaxed);
        CALLS[i].store(0, Ordering::Relaxed);
        FLOPS[i].store(0, Ordering::Relaxed);
    }
}

/// Run `f`, charging its wall time to `op` when profiling is on.
#[inline]
pub fn time<T>(op: Op, f: impl FnOnce() -> T) -> T {
    if !ENABLED.load(Ordering::Relaxed) {
        return f();
    }
    let t = Instant::now();
    let out = f();
    NANOS[op as usize].fetch_add(t.elapsed().as_nanos() as u64, Ordering::Relaxed);
    CALLS[op as usize].fetch_add(1, Ordering::Relaxed);
    out
}

/// Count `flops` floating-point operations (multiply-adds count 2) against `op`.
#[inline]
pub fn flops(op: Op, flops: u64) {
    if ENABLED.load(Ordering::Relaxed) {
        FLOPS[op as usize].fetch_add(flops, Ordering::Relaxed);
    }
}

/// One row of the profile.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    pub op: &'static str,
    pub seconds: f64,
    pub calls: u64,
    /// Matrix-product FLOPs counted for this kind of op (0 where not counted).
    pub gflop: f64,
}

/// One row per kind of operation, in table order.
pub fn report() -> Vec<Row> {
    OPS.iter()
        .map(|(op, name)| {
            let i = *op as usize;
            Row {
                op: name,
                seconds: NANOS[i].load(Ordering::Relaxed) as f64 * 1e-9,
                calls: CALLS[i].load(Ordering::Relaxed),
                gflop: FLOPS[i].load(Ordering::Relaxed) as f64 * 1e-9,
            }
        })
        .collect()
}
