//! The collective a data-parallel run sums its gradients with (docs/protocols.md §5 "Several
//! workers"; issue 23): the [`Collective`] trait, its error, and the one reduction rule every
//! implementation shares ([`combine`]: contributions summed in rank order, so every rank gets
//! bit-identical results whatever order they arrived in).
//!
//! - `threads`: N members of one process (tests, and the reference the others must match).
//! - `tcp`: one member per process over `std::net`, rank 0 the hub (CPU multi-process and
//!   multi-node runs).
//!
//! - `nccl` (feature `nccl`): one member per process and GPU over NCCL (cudarc's bindings), the
//!   NCCL id passed through the same FILE|HOST:PORT rendezvous. The trait keeps to what NCCL
//!   offers (all-reduce, broadcast, barrier on a device tensor) for that reason.

#[cfg(feature = "nccl")]
pub mod nccl;
pub mod tcp;
pub mod threads;

use std::time::Duration;

use candle_core::{DType, Device, Tensor};

pub use tcp::{Rendezvous, TcpGroup};
pub use threads::{ThreadGroup, ThreadMember};

/// How long a member waits for a peer by default before it gives up naming that peer: long
/// enough for rank 0's validation and checkpoint between two steps of the paper preset.
pub const DEFAULT_PEER_TIMEOUT: Duration = Duration::from_secs(600);

/// Errors of a collective; each names the rank it concerns.
#[derive(Debug, thiserror::Error)]
pub enum CollectiveError {
    /// A peer closed its connection (its process ended) or left the group.
    #[error("rank {rank} left the group during {op} (its process ended or failed){detail}")]
    PeerGone {
        /// The rank that left.
        rank: usize,
        /// The operation under way.
        op: &'static str,
        /// More about the failure, e.g. `": connection reset"`; may be empty.
        detail: String,
    },
    /// A peer did not answer within the timeout.
    #[error("rank {rank} did not answer within {secs} s during {op}")]
    Timeout {
        /// The rank that was waited for.
        rank: usize,
        /// The operation under way.
        op: &'static str,
        /// The timeout in seconds.
        secs: f64,
    },
    /// A peer joined a different operation or sent a different length.
    #[error("rank {rank} is out of step: {msg}")]
    Mismatch {
        /// The rank that disagrees with rank 0 (or the first arrival).
        rank: usize,
        /// What differs.
        msg: String,
    },
    /// Joining the group failed.
    #[error("rendezvous {at}: {msg}")]
    Rendezvous {
        /// The rendezvous file or address.
        at: String,
        /// What went wrong.
        msg: String,
    },
    /// The arguments are not what the collective takes.
    #[error("collective: {0}")]
    Invalid(String),
    /// A tensor could not be read or made.
    #[error("collective tensor: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// A fixed group of ranks that sum tensors together (docs/protocols.md §5; issue 23).
pub trait Collective: Send {
    /// This member's rank, `0..world_size()`.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn world_size(&self) -> usize;
    /// Element-wise sum of `flat` (1-D f32, on this rank's device) over every rank; every rank
    /// gets the same sum back.
    fn all_reduce_sum(&mut self, flat: &Tensor) -> Result<Tensor, CollectiveError>;
    /// Rank `root`'s `flat` on every rank (initial weights, BatchNorm statistics).
    fn broadcast(&mut self, flat: &Tensor, root: usize) -> Result<Tensor, CollectiveError>;
    /// Returns once every rank has called it.
    fn barrier(&mut self) -> Result<(), CollectiveError>;
}

/// One collective operation, as the host-side implementations exchange it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Op {
    /// Element-wise sum in rank order.
    Sum,
    /// The contribution of this root rank.
    Broadcast(usize),
    /// No data.
    Barrier,
}

impl Op {
    /// The name errors use.
    pub fn name(self) -> &'static str {
        match self {
            Op::Sum => "all-reduce",
            Op::Broadcast(_) => "broadcast",
            Op::Barrier => "barrier",
        }
    }
}

/// The result of `op` over `contributions[rank]`: the sum is accumulated rank 0 first, then 1, …,
/// so that every implementation (and every rank) computes the same bits.
pub fn combine(op: Op, contributions: &[Vec<f32>]) -> Result<Vec<f32>, CollectiveError> {
    match op {
        Op::Barrier => Ok(Vec::new()),
        Op::Broadcast(root) => contributions.get(root).cloned().ok_or_else(|| {
            CollectiveError::Invalid(format!("broadcast root {root} is not a rank"))
        }),
        Op::Sum => {
            let Some((first, rest)) = contributions.split_first() else {
                return Ok(Vec::new());
            };
            let mut sum = first.clone();
            for (i, c) in rest.iter().enumerate() {
                if c.len() != sum.len() {
                    return Err(CollectiveError::Mismatch {
                        rank: i + 1,
                        msg: format!(
                            "it sent {} values to an all-reduce of {}",
                            c.len(),
                            sum.len()
                        ),
                    });
                }
                for (s, x) in sum.iter_mut().zip(c) {
                    *s += *x;
                }
            }
            Ok(sum)
        }
    }
}

/// The values of a 1-D f32 tensor on the host (a device tensor is copied).
pub fn to_host(flat: &Tensor) -> Result<Vec<f32>, CollectiveError> {
    if flat.rank() != 1 || flat.dtype() != DType::F32 {
        return Err(CollectiveError::Invalid(format!(
            "expected a 1-D f32 tensor, got {:?} {:?}",
            flat.dims(),
            flat.dtype()
        )));
    }
    Ok(flat.to_vec1::<f32>()?)
}

/// `values` as a 1-D tensor on `device`.
pub fn from_host(values: Vec<f32>, device: &Device) -> Result<Tensor, CollectiveError> {
    let n = values.len();
    Ok(Tensor::from_vec(values, n, device)?)
}

/// Checks a broadcast root against the world size.
pub(crate) fn check_root(root: usize, world: usize) -> Result<(), CollectiveError> {
    if root >= world {
        return Err(CollectiveError::Invalid(format!(
            "broadcast root {root} is not a rank of a group of {world}"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sum_is_taken_in_rank_order() {
        // In f32, (1e8 + 1) − 1e8 loses the 1; the rank-order rule fixes which bits come out.
        let c = vec![vec![1e8_f32, 1.0], vec![1.0, 2.0], vec![-1e8, 3.0]];
        assert_eq!(combine(Op::Sum, &c).unwrap(), [0.0, 6.0]);
        assert_eq!(combine(Op::Broadcast(2), &c).unwrap(), c[2]);
        assert!(combine(Op::Barrier, &c).unwrap().is_empty());
        let bad = vec![vec![1.0_f32, 2.0], vec![1.0]];
        let err = combine(Op::Sum, &bad).unwrap_err().to_string();
        assert!(
            err.contains("rank 1 is out of step") && err.contains("1 values"),
            "{err}"
        );
        let err = to_host(&Tensor::zeros((2, 2), DType::F32, &Device::Cpu).unwrap())
            .unwrap_err()
            .to_string();
        assert!(err.contains("expected a 1-D f32 tensor"), "{err}");
        let err = check_root(2, 2).unwrap_err().to_string();
        assert!(
            err.contains("root 2 is not a rank of a group of 2"),
            "{err}"
        );
    }
}
