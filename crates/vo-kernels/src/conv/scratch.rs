//! The pool of recycled work buffers of the fused convolutions.

use candle_core::WithDType;

/// Recycled work buffers (columns, product outputs) that every use overwrites in full: a fresh
/// zeroed allocation per layer wrote each 4–15 MiB column buffer twice.
static SCRATCH: std::sync::Mutex<Vec<Box<dyn std::any::Any + Send>>> =
    std::sync::Mutex::new(Vec::new());

/// Buffers kept for reuse at most.
const SCRATCH_KEEP: usize = 8;

/// A work buffer of `n` elements with unspecified (stale) contents; back to the pool on drop.
pub(crate) struct Scratch<T: WithDType>(pub(crate) Vec<T>);

impl<T: WithDType> Scratch<T> {
    pub(crate) fn new(n: usize) -> Self {
        let reused = {
            let mut pool = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
            let best = (0..pool.len())
                .filter_map(|i| pool[i].downcast_ref::<Vec<T>>().map(|v| (i, v.capacity())))
                .filter(|&(_, cap)| cap >= n)
                .min_by_key(|&(_, cap)| cap)
                .map(|(i, _)| i);
            best.and_then(|i| pool.swap_remove(i).downcast::<Vec<T>>().ok())
        };
        let mut v = reused.map_or_else(|| Vec::with_capacity(n), |b| *b);
        // Shrinking writes nothing; only elements past the old length are initialised.
        if v.len() >= n {
            v.truncate(n);
        } else {
            v.resize(n, T::zero());
        }
        Scratch(v)
    }
}

impl<T: WithDType> std::ops::Deref for Scratch<T> {
    type Target = Vec<T>;
    fn deref(&self) -> &Vec<T> {
        &self.0
    }
}

impl<T: WithDType> std::ops::DerefMut for Scratch<T> {
    fn deref_mut(&mut self) -> &mut Vec<T> {
        &mut self.0
    }
}

impl<T: WithDType> Drop for Scratch<T> {
    fn drop(&mut self) {
        let v = std::mem::take(&mut self.0);
        if v.capacity() == 0 {
            return;
        }
        let mut pool = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
        pool.push(Box::new(v));
        if pool.len() > SCRATCH_KEEP {
            // Drop the smallest: the large column buffers are the ones worth keeping.
            let cap = |b: &Box<dyn std::any::Any + Send>| {
                b.downcast_ref::<Vec<T>>().map_or(0, |v| v.capacity())
            };
            if let Some(i) = (0..pool.len()).min_by_key(|&i| cap(&pool[i])) {
                pool.swap_remove(i);
            }
        }
    }
}
