//! TEMPORARY (branch h23cuda only): a local copy of the shape of H23DP's `collective` module — the
//! `Collective` trait and `CollectiveError` — so that `collective/nccl.rs` compiles and its tests
//! run under `--features nccl` before the branches merge (issue 23). At the merge this file and
//! its `#[path]` line in lib.rs go; H23DP's collective/mod.rs gains
//! `#[cfg(feature = "nccl")] pub mod nccl;`.

use candle_core::Tensor;

#[path = "collective/nccl.rs"]
pub mod nccl;

/// Errors of a collective (the variants nccl.rs converts into).
#[derive(Debug, thiserror::Error)]
pub enum CollectiveError {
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

/// A fixed group of ranks that sum tensors together.
pub trait Collective: Send {
    /// This member's rank.
    fn rank(&self) -> usize;
    /// The number of ranks.
    fn world_size(&self) -> usize;
    /// Element-wise sum of `flat` over every rank.
    fn all_reduce_sum(&mut self, flat: &Tensor) -> Result<Tensor, CollectiveError>;
    /// Rank `root`'s `flat` on every rank.
    fn broadcast(&mut self, flat: &Tensor, root: usize) -> Result<Tensor, CollectiveError>;
    /// Returns once every rank has called it.
    fn barrier(&mut self) -> Result<(), CollectiveError>;
}
