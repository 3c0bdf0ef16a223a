//! Weight gradients collected beside candle's `GradStore` during a training backward.
//!
//! Why: candle 0.11's backward adds every gradient into its store through a zero-filled tensor
//! of the argument's size (`or_insert` then `add`: a fill, a read of both and a fresh output).
//! For the trained ControlNet's weights, 361 M values at SD 1.5's shapes, that is three extra
//! passes over 1.4 GB and 2.9 GB of short-lived allocations every step. The project's trained
//! layers (convolutions, linear layers, norms) hand their weight gradients here instead, and
//! [`collect`] returns them with candle's store; outside [`collect`] (tests, other callers) the
//! ops give candle the gradient as usual.

use candle_core::{Result, Tensor, TensorId};
use std::cell::RefCell;
use std::collections::HashMap;

thread_local! {
    /// The sink of the backward running on this thread (candle runs a backward on its caller's
    /// thread), when one collects.
    static SINK: RefCell<Option<HashMap<TensorId, Tensor>>> = const { RefCell::new(None) };
}

/// Run `backward` with the sink open; returns its result and the weight gradients deposited.
pub fn collect<T>(backward: impl FnOnce() -> T) -> (T, HashMap<TensorId, Tensor>) {
    /// Closes the sink however `backward` ends (a panic included).
    struct Close;
    impl Drop for Close {
        fn drop(&mut self) {
            SINK.with_borrow_mut(|s| *s = None);
        }
    }
    SINK.with_borrow_mut(|s| *s = Some(HashMap::new()));
    let close = Close;
    let out = backward();
    let grads = SINK.with_borrow_mut(|s| s.take()).unwrap_or_default();
    drop(close);
    (out, grads)
}

/// The gradient `grad` of the trained `weight`: kept in the open sink (added to what an earlier
/// use of the same weight left) and `None` returned, or handed back for candle's store when no
/// sink is open. `None` for a weight that is not trained.
pub fn deposit(weight: &Tensor, grad: Tensor) -> Result<Option<Tensor>> {
    if !weight.track_op() {
        return Ok(None);
    }
    SINK.with_borrow_mut(|s| match s {
        None => Ok(Some(grad)),
        Some(map) => {
            let sum = match map.remove(&weight.id()) {
                Some(prev) => (prev + grad)?,
                None => grad,
            };
            map.insert(weight.id(), sum);
            Ok(None)
        }
    })
}
