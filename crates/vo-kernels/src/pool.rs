//! Running a whole computation on a worker of rayon's global pool, so that the parallel
//! kernels it starts (`par_iter`, `join`, gemm's threads) are forked and joined from inside the
//! pool rather than from a thread outside it (docs/performance.md, 2026-12-25: "the kernels'
//! caller inside the pool").
//!
//! A thread outside the pool that starts parallel work hands it to the pool and sleeps on a
//! lock until a worker reports back: one wake-up of the pool and one of the caller for every
//! kernel. A network's forward runs ~50 kernels of 0.1–6 ms each at batch 1, and those
//! hand-offs cost about a tenth of `vo bench`'s inference time on 2 cores. From a worker,
//! the same kernel keeps half its work on the calling thread and the idle worker steals the
//! rest.
//!
//! What runs inside must not block on other threads' pool work (a channel fed by threads that
//! themselves use the pool: with one worker that is a deadlock), and must not rely on the
//! caller's thread-locals: it runs on another thread. While it waits inside a `join`, its
//! worker may run unrelated pool jobs, including another thread's whole [`on_pool`] body,
//! nested on the same stack ([`crate::capture`] allows for that).

/// Runs `f` on a worker thread of rayon's global pool and returns its result; inline when the
/// calling thread already is one. Panics in `f` propagate to the caller.
pub fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    // From outside the pool a scope runs its body on a worker; from a worker, in place.
    rayon::scope(|_| f())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;

    #[test]
    fn runs_on_a_pool_worker_and_returns_the_result() {
        assert!(
            rayon::current_thread_index().is_none(),
            "tests run outside the pool"
        );
        let (inside, sum) = on_pool(|| {
            let s: u64 = (0..10_000u64).into_par_iter().map(|i| i * i).sum();
            (rayon::current_thread_index().is_some(), s)
        });
        assert!(inside);
        assert_eq!(sum, (0..10_000u64).map(|i| i * i).sum::<u64>());
        // Nested: runs inline on the same worker.
        let nested = on_pool(|| {
            let outer = rayon::current_thread_index();
            on_pool(|| rayon::current_thread_index() == outer)
        });
        assert!(nested);
    }

    #[test]
    fn errors_and_panics_come_back_to_the_caller() {
        let r: Result<(), String> = on_pool(|| Err("failed inside".to_string()));
        assert_eq!(r.unwrap_err(), "failed inside");
        let p = std::panic::catch_unwind(|| on_pool(|| panic!("boom")));
        assert!(p.is_err());
    }
}
