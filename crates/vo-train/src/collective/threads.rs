//! An in-process group of N members, one per thread (issue 23: the data-parallel logic tested
//! without a GPU or a network). Each operation is one round: every member deposits its values,
//! the last to arrive combines them in rank order ([`super::combine`]), and every member takes
//! the same result. A member that is dropped (its thread ended or failed) makes the others' wait
//! fail naming its rank; every wait has a timeout.

use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use candle_core::Tensor;

use super::{check_root, combine, from_host, to_host, Collective, CollectiveError, Op};

/// A finished round: the combined values every member takes, or the failure (the rank it
/// names and the message) every member reports.
type RoundResult = Result<Arc<Vec<f32>>, (usize, String)>;

/// The state one round shares.
#[derive(Debug, Default)]
struct Round {
    /// The operation of the round under way (set by its first arrival).
    op: Option<Op>,
    /// Each rank's contribution to the round under way.
    slots: Vec<Option<Vec<f32>>>,
    /// The combined result, once every rank arrived; cleared when every rank took it.
    result: Option<RoundResult>,
    /// Ranks that took the result of the finished round.
    taken: usize,
    /// Ranks whose member was dropped.
    gone: Vec<bool>,
}

#[derive(Debug)]
struct Shared {
    round: Mutex<Round>,
    changed: Condvar,
}

/// Builds an in-process group.
#[derive(Debug)]
pub struct ThreadGroup;

impl ThreadGroup {
    /// `n` members (ranks 0..n) with the default peer timeout; move each into its own thread.
    #[allow(clippy::new_ret_no_self)]
    pub fn new(n: usize) -> Vec<ThreadMember> {
        Self::with_timeout(n, super::DEFAULT_PEER_TIMEOUT)
    }

    /// `n` members whose waits give up after `timeout`.
    pub fn with_timeout(n: usize, timeout: Duration) -> Vec<ThreadMember> {
        let shared = Arc::new(Shared {
            round: Mutex::new(Round {
                slots: vec![None; n],
                gone: vec![false; n],
                ..Round::default()
            }),
            changed: Condvar::new(),
        });
        (0..n)
            .map(|rank| ThreadMember {
                rank,
                world: n,
                shared: shared.clone(),
                timeout,
            })
            .collect()
    }
}

/// One member of a [`ThreadGroup`].
#[derive(Debug)]
pub struct ThreadMember {
    rank: usize,
    world: usize,
    shared: Arc<Shared>,
    timeout: Duration,
}

impl ThreadMember {
    /// Locks the round (a poisoned lock means a member panicked while holding it).
    fn lock(&self) -> Result<MutexGuard<'_, Round>, CollectiveError> {
        self.shared.round.lock().map_err(|_| {
            CollectiveError::Invalid("a member of the thread group panicked".to_string())
        })
    }

    /// Waits on the condition variable until `done` holds, failing on a dropped rank that
    /// `missing` names or on the timeout.
    fn wait_until<'a>(
        &'a self,
        mut g: MutexGuard<'a, Round>,
        op: Op,
        deadline: Instant,
        done: impl Fn(&Round) -> bool,
        missing: impl Fn(&Round) -> Option<usize>,
    ) -> Result<MutexGuard<'a, Round>, CollectiveError> {
        while !done(&g) {
            if let Some(rank) = missing(&g).filter(|&r| g.gone[r]) {
                return Err(CollectiveError::PeerGone {
                    rank,
                    op: op.name(),
                    detail: String::new(),
                });
            }
            let now = Instant::now();
            if now >= deadline {
                return Err(CollectiveError::Timeout {
                    rank: missing(&g).unwrap_or(self.rank),
                    op: op.name(),
                    secs: self.timeout.as_secs_f64(),
                });
            }
            g = self
                .shared
                .changed
                .wait_timeout(g, deadline - now)
                .map_err(|_| {
                    CollectiveError::Invalid("a member of the thread group panicked".to_string())
                })?
                .0;
        }
        Ok(g)
    }

    /// One round: deposit `values`, wait for every rank, take the combined result.
    fn exchange(&mut self, op: Op, values: Vec<f32>) -> Result<Vec<f32>, CollectiveError> {
        let deadline = Instant::now() + self.timeout;
        let g = self.lock()?;
        // The previous round may still be handing out its result (a member leaves only after
        // taking it, so only the timeout can end this wait).
        let mut g = self.wait_until(g, op, deadline, |r| r.result.is_none(), |_| None)?;
        match g.op {
            Some(o) if o != op => {
                return Err(CollectiveError::Mismatch {
                    rank: self.rank,
                    msg: format!(
                        "it joined a {} while the others run a {}",
                        op.name(),
                        o.name()
                    ),
                })
            }
            _ => g.op = Some(op),
        }
        g.slots[self.rank] = Some(values);
        if g.slots.iter().all(Option::is_some) {
            let all: Vec<Vec<f32>> = g.slots.iter_mut().filter_map(Option::take).collect();
            g.result = Some(match combine(op, &all) {
                Ok(v) => Ok(Arc::new(v)),
                Err(CollectiveError::Mismatch { rank, msg }) => Err((rank, msg)),
                Err(e) => Err((self.rank, e.to_string())),
            });
            self.shared.changed.notify_all();
        }
        let first_absent = |r: &Round| r.slots.iter().position(Option::is_none);
        let mut g = self.wait_until(g, op, deadline, |r| r.result.is_some(), first_absent)?;
        let result = g.result.clone().expect("waited for the result");
        g.taken += 1;
        if g.taken == self.world {
            g.result = None;
            g.op = None;
            g.taken = 0;
            self.shared.changed.notify_all();
        }
        match result {
            Ok(v) => Ok((*v).clone()),
            Err((rank, msg)) => Err(CollectiveError::Mismatch { rank, msg }),
        }
    }
}

impl Drop for ThreadMember {
    fn drop(&mut self) {
        if let Ok(mut g) = self.shared.round.lock() {
            g.gone[self.rank] = true;
        }
        self.shared.changed.notify_all();
    }
}

impl Collective for ThreadMember {
    fn rank(&self) -> usize {
        self.rank
    }

    fn world_size(&self) -> usize {
        self.world
    }

    fn all_reduce_sum(&mut self, flat: &Tensor) -> Result<Tensor, CollectiveError> {
        let v = self.exchange(Op::Sum, to_host(flat)?)?;
        from_host(v, flat.device())
    }

    fn broadcast(&mut self, flat: &Tensor, root: usize) -> Result<Tensor, CollectiveError> {
        check_root(root, self.world)?;
        let mine = to_host(flat)?;
        // Only the root's values matter: the others send nothing.
        let sent = if self.rank == root { mine } else { Vec::new() };
        let v = self.exchange(Op::Broadcast(root), sent)?;
        from_host(v, flat.device())
    }

    fn barrier(&mut self) -> Result<(), CollectiveError> {
        self.exchange(Op::Barrier, Vec::new()).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(v: &[f32]) -> Tensor {
        Tensor::new(v, &Device::Cpu).unwrap()
    }

    #[test]
    fn every_rank_gets_the_rank_order_sum_and_the_roots_values() {
        let members = ThreadGroup::new(3);
        let handles: Vec<_> = members
            .into_iter()
            .map(|mut m| {
                std::thread::spawn(move || {
                    let r = m.rank() as f32;
                    let mut out = Vec::new();
                    // Several rounds back to back: a fast rank must not run into the last one.
                    for round in 0..5 {
                        let s = m
                            .all_reduce_sum(&t(&[r, 1e8 * (1.0 - r), round as f32]))
                            .unwrap();
                        out.push(s.to_vec1::<f32>().unwrap());
                        m.barrier().unwrap();
                    }
                    let b = m.broadcast(&t(&[r, r]), 1).unwrap();
                    out.push(b.to_vec1::<f32>().unwrap());
                    out
                })
            })
            .collect();
        let outs: Vec<Vec<Vec<f32>>> = handles.into_iter().map(|h| h.join().unwrap()).collect();
        for o in &outs {
            assert_eq!(o, &outs[0], "every rank gets the same bits");
        }
        // 1e8 + 0 − 1e8 in rank order.
        assert_eq!(outs[0][0], [3.0, 0.0, 0.0]);
        assert_eq!(outs[0][4], [3.0, 0.0, 12.0]);
        assert_eq!(outs[0][5], [1.0, 1.0]);
    }

    #[test]
    fn a_dropped_member_is_an_error_naming_its_rank_not_a_hang() {
        let mut members = ThreadGroup::with_timeout(2, Duration::from_secs(30));
        let gone = members.pop().unwrap();
        let mut m0 = members.pop().unwrap();
        let h = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(50));
            drop(gone);
        });
        let t0 = Instant::now();
        let err = m0.all_reduce_sum(&t(&[1.0])).unwrap_err();
        h.join().unwrap();
        assert!(
            matches!(err, CollectiveError::PeerGone { rank: 1, .. }),
            "{err}"
        );
        assert!(err
            .to_string()
            .contains("rank 1 left the group during all-reduce"));
        assert!(t0.elapsed() < Duration::from_secs(10));
    }

    #[test]
    fn a_silent_member_times_out_naming_its_rank() {
        let mut members = ThreadGroup::with_timeout(2, Duration::from_millis(100));
        let _silent = members.pop().unwrap();
        let err = members[0].barrier().unwrap_err().to_string();
        assert!(
            err.contains("rank 1 did not answer within 0.1 s during barrier"),
            "{err}"
        );
    }
}
