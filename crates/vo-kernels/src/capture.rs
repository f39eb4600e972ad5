//! Gradient capture for the trainer: [`backward_capturing`] is `loss.backward()` with the weight
//! and bias gradients of the fused convolutions (`crate::conv`) kept outside candle's gradient
//! store and merged into it at the end.
//!
//! candle's backward pass puts every gradient onto a freshly zeroed tensor of its variable's
//! shape and adds; the convolutions' backward (`CustomOp3::bwd`) instead hands its parameter
//! gradients to [`stash_param_grad`], which keeps them here while a capture runs.
//!
//! The stash is a thread-local, and has to be: candle calls `bwd(&self, …)` with no context
//! argument, from inside `loss.backward()` on the calling thread, and the op structs are built
//! at forward time, before anyone knows whether a capture will follow. A process-wide stash
//! would mix the gradients of two backward passes running on different threads (tests, or two
//! trainers); a thread-local scopes a capture to exactly the `backward()` call it wraps.

use candle_core::{Result, Tensor, TensorId};
use std::collections::HashMap;

thread_local! {
    /// While [`backward_capturing`] runs: the gradients of the weights and biases (variables)
    /// of every fused convolution, by variable, summed in place. One frame per capture open on
    /// this thread, innermost last: a rayon worker waiting inside one backward pass may run
    /// another thread's whole training step ([`crate::pool`]), whose capture then nests and
    /// finishes before the outer one resumes.
    static PARAM_GRADS: std::cell::RefCell<Vec<HashMap<TensorId, (Tensor, Tensor)>>> =
        const { std::cell::RefCell::new(Vec::new()) };
}

/// Keeps `grad` for `param` in [`PARAM_GRADS`] when capturing and `param` is a variable (and
/// returns `None`, so candle neither zero-fills nor adds a gradient for it); else `Some(grad)`.
pub(crate) fn stash_param_grad(param: &Tensor, grad: Tensor) -> Result<Option<Tensor>> {
    PARAM_GRADS.with(|cell| {
        let mut frames = cell.borrow_mut();
        let Some(store) = frames.last_mut().filter(|_| param.is_variable()) else {
            return Ok(Some(grad));
        };
        match store.entry(param.id()) {
            std::collections::hash_map::Entry::Occupied(mut e) => {
                // A weight used more than once (the pose net runs once per re-estimation step).
                let sum = e.get().1.add(&grad)?;
                e.get_mut().1 = sum;
            }
            std::collections::hash_map::Entry::Vacant(e) => {
                e.insert((param.clone(), grad));
            }
        }
        Ok(None)
    })
}

/// Closes this capture's frame even when the backward pass fails.
struct CaptureGuard {
    /// The frame's depth: the stack holds `depth + 1` frames while it is open.
    depth: usize,
}

impl CaptureGuard {
    /// Takes the frame's gradients (the frame stays until the guard drops).
    fn take(&self) -> HashMap<TensorId, (Tensor, Tensor)> {
        PARAM_GRADS.with(|cell| {
            cell.borrow_mut()
                .get_mut(self.depth)
                .map(std::mem::take)
                .unwrap_or_default()
        })
    }
}

impl Drop for CaptureGuard {
    fn drop(&mut self) {
        PARAM_GRADS.with(|cell| cell.borrow_mut().truncate(self.depth));
    }
}

/// `loss.backward()`, with the fused convolutions' weight and bias gradients summed outside
/// candle's gradient store and merged into it at the end.
///
/// candle's backward pass puts every gradient onto a freshly zeroed tensor of its variable's
/// shape and adds (a memset and an add pass over 35 M weights in a `paper` step); here the gradient
/// each kernel returns is kept as it is, and only a variable used more than once is added.
/// The result is the same store (same values) as `loss.backward()`.
pub fn backward_capturing(loss: &Tensor) -> Result<candle_core::backprop::GradStore> {
    let depth = PARAM_GRADS.with(|cell| {
        let mut frames = cell.borrow_mut();
        frames.push(HashMap::new());
        frames.len() - 1
    });
    let guard = CaptureGuard { depth };
    let mut grads = loss.backward()?;
    let captured = guard.take();
    drop(guard);
    for (param, grad) in captured.into_values() {
        // The same variable may also feed ops other than the fused convolutions.
        let grad = match grads.get(&param) {
            Some(other) => other.add(&grad)?,
            None => grad,
        };
        grads.insert(&param, grad);
    }
    Ok(grads)
}

/// Whether a capture is open on this thread (tests check that none is left behind).
#[cfg(test)]
pub(crate) fn is_capturing() -> bool {
    PARAM_GRADS.with(|c| !c.borrow().is_empty())
}
