//! Profiling of the convolution kernels: wall-time counters per product, read (and reset) by
//! `vo bench --profile` through [`take_kernel_times`], and the `VO_CONV_TRACE` switch that
//! prints every kernel call's shape and time to stderr (per-layer profiles of a whole training
//! step).
//!
//! This is the only place in the crate that reads an environment variable: the kernels ask
//! [`conv_trace`] and never look at the environment themselves, and the ignored timing tests
//! take their shape list from `VO_SHAPES` through `shapes_from_env`.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// Wall time spent inside the kernels since the last [`take_kernel_times`], one slot per
/// [`Counter`], in nanoseconds.
static KERNEL_NS: [AtomicU64; 5] = [const { AtomicU64::new(0) }; 5];

/// Seconds spent in the convolution kernels, by product (including their im2col / col2im).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct KernelTimes {
    /// `conv_like`: conv forward, deconv input gradient.
    pub conv_s: f64,
    /// `adjoint_like`: deconv forward, conv input gradient.
    pub adjoint_s: f64,
    /// `filter_like`: weight gradients.
    pub filter_s: f64,
    /// im2col inside the three (part of them).
    pub im2col_s: f64,
    /// col2im inside `adjoint_like` (part of it).
    pub col2im_s: f64,
}

/// The accumulated kernel times, resetting the counters.
pub fn take_kernel_times() -> KernelTimes {
    let t = |c: Counter| KERNEL_NS[c as usize].swap(0, Ordering::Relaxed) as f64 * 1e-9;
    KernelTimes {
        conv_s: t(Counter::Conv),
        adjoint_s: t(Counter::Adjoint),
        filter_s: t(Counter::Filter),
        im2col_s: t(Counter::Im2col),
        col2im_s: t(Counter::Col2im),
    }
}

/// One wall-time counter of [`KernelTimes`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Counter {
    /// The conv product ([`KernelTimes::conv_s`]).
    Conv = 0,
    /// The adjoint product ([`KernelTimes::adjoint_s`]).
    Adjoint = 1,
    /// The weight-gradient product ([`KernelTimes::filter_s`]).
    Filter = 2,
    /// im2col / im2row column building ([`KernelTimes::im2col_s`]).
    Im2col = 3,
    /// col2im folding ([`KernelTimes::col2im_s`]).
    Col2im = 4,
}

impl Counter {
    /// The product's name in trace lines (`conv`, `adjoint`, `filter`; the column passes are
    /// never traced on their own).
    pub(crate) fn name(self) -> &'static str {
        match self {
            Counter::Conv => "conv",
            Counter::Adjoint => "adjoint",
            Counter::Filter => "filter",
            Counter::Im2col => "im2col",
            Counter::Col2im => "col2im",
        }
    }
}

/// Adds the time since `start` to `counter`.
#[inline]
pub(crate) fn count(counter: Counter, start: Instant) {
    KERNEL_NS[counter as usize].fetch_add(start.elapsed().as_nanos() as u64, Ordering::Relaxed);
}

/// Whether `VO_CONV_TRACE` is set (read once per process).
#[inline]
pub(crate) fn conv_trace() -> bool {
    static TRACE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *TRACE.get_or_init(|| std::env::var_os("VO_CONV_TRACE").is_some())
}

/// A conv shape of the timing tests: `(batch, c, h, w, k, stride, padding, m)`.
#[cfg(test)]
pub(crate) type ConvCase = (usize, usize, usize, usize, usize, usize, usize, usize);

/// Rounds of a timing test: `VO_ROUNDS`, or `default` when it is unset or not a number.
#[cfg(test)]
pub(crate) fn rounds_from_env(default: usize) -> usize {
    std::env::var("VO_ROUNDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The shapes in `VO_SHAPES="b,c,h,w,k,s,p,m;…"`, or `default` when it is unset (timing tests
/// only: a malformed list panics).
#[cfg(test)]
pub(crate) fn shapes_from_env(default: &[ConvCase]) -> Vec<ConvCase> {
    let Ok(list) = std::env::var("VO_SHAPES") else {
        return default.to_vec();
    };
    list.split(';')
        .map(|t| {
            let n: Vec<usize> = t.split(',').map(|x| x.trim().parse().unwrap()).collect();
            assert_eq!(
                n.len(),
                8,
                "VO_SHAPES entry {t:?}: expected b,c,h,w,k,s,p,m"
            );
            (n[0], n[1], n[2], n[3], n[4], n[5], n[6], n[7])
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counters_accumulate_and_reset() {
        // Other tests run kernels concurrently (and add to the counters): only check that the
        // counted slot holds at least what was added.
        let start = Instant::now() - std::time::Duration::from_millis(5);
        count(Counter::Filter, start);
        assert!(take_kernel_times().filter_s >= 5e-3);
        assert_eq!(Counter::Adjoint.name(), "adjoint");
    }
}
