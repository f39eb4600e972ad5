//! vo-train: the losses and optimiser of docs/protocols.md §5, the trainer, crash-safe checkpoints,
//! resume and run directories, and periodic snippet-ATE validation (§7).
//!
//! - `losses`: masked photometric L1, DSSIM, edge-aware smoothness, mask BCE, multi-scale — §5.
//! - `fused_loss`: the L1 + DSSIM terms as one CPU kernel with its own backward (`losses` keeps
//!   the composite as the oracle) — §5.
//! - `bench`: what `vo bench` times, phase by phase (issue 8).
//! - `amsgrad`: AMSGrad as a `candle_nn::Optimizer` with savable state — §5.
//! - `config`: `TrainConfig` and its presets (`paper`, `paper-resnet`, `paper-5frame`, `tiny`).
//! - `checkpoint`, `rundir`: atomic checkpoints (the format is vo-eval's), `config.json`,
//!   `metrics.csv`, `validation.csv`.
//! - `trainer`: one guarded training step on a `Device`; `run`: the whole loop and resume.
//! - `validation`: snippet ATE on a held-out sequence (native or chained 3-frame poses) — §7.
//! - `collective`, `distributed`: data-parallel training over a group of workers (threads, TCP;
//!   NCCL to come behind the `nccl` feature) — §5 "Several workers", issue 23.

pub mod amsgrad;
pub mod bench;
pub mod checkpoint;
pub mod collective;
pub mod config;
pub mod distributed;
pub mod fused_loss;
#[cfg(test)]
mod inference;
pub mod losses;
pub mod run;
pub mod rundir;
pub mod trainer;
pub mod validation;

pub use amsgrad::{AmsGrad, AmsGradConfig};
pub use config::{LrSchedule, TrainConfig, PRESETS};
pub use losses::{LossTerms, LossValues, LossWeights};
pub use run::{
    resolve_data_root, train_run, train_run_group, train_run_until, RunOptions, RunStart,
    RunSummary,
};
pub use trainer::{TrainError, TrainState, Trainer};
