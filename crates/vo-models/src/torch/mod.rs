//! PyTorch checkpoints in and out (issue 20, docs/protocols.md §4 "SfmLearner-Pytorch
//! checkpoints"): a restricted unpickler that reads tensors and plain containers only
//! (`unpickle`), the zip and legacy `.pth.tar` containers and torch's zip writer (`pth`), and the
//! name and shape mapping between vo's networks and SfmLearner-Pytorch's `DispNetS` /
//! `PoseExpNet` (`sfmlearner`).
//!
//! A checkpoint is data, not code: no pickle global is ever resolved except the allow-listed
//! tensor-rebuild functions, storage types and `collections.OrderedDict`; anything else is
//! refused when its opcode is read. Every size a file claims is checked against the bytes that
//! are really there before anything of that size is allocated.

pub mod pth;
pub mod sfmlearner;
pub mod unpickle;

use std::path::PathBuf;

pub use pth::{read_pth, write_pth, PthCheckpoint, PthFormat};
pub use unpickle::PickleError;

/// A dense float tensor read from or written to a PyTorch checkpoint (row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct TorchTensor {
    /// Dimensions, outermost first.
    pub shape: Vec<usize>,
    /// The elements in row-major order (float64 and float16 storages are converted).
    pub data: Vec<f32>,
}

/// Errors of reading, writing and mapping PyTorch checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum TorchError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The pickle inside the file is malformed, truncated, over a limit or names code.
    #[error("{path}: {source}")]
    Pickle {
        /// The file.
        path: PathBuf,
        /// What the unpickler refused.
        source: PickleError,
    },
    /// The container (zip archive, legacy stream, storages) does not hold what the pickle says.
    #[error("{path}: {msg}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// The tensors do not fit the architecture: every missing, unexpected and misshapen name.
    #[error("{path}: {msg}")]
    Mapping {
        /// The file.
        path: PathBuf,
        /// All the mismatches, one per clause.
        msg: String,
    },
}

/// Result alias for the PyTorch checkpoint I/O.
pub type Result<T> = std::result::Result<T, TorchError>;
