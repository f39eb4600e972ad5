//! The errors of vo-eval: loading a model, running it and scoring it.

use std::path::{Path, PathBuf};

/// Errors of loading a model, running it and scoring it.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A checkpoint, weights file or configuration could not be used.
    #[error("{path}: {msg}")]
    Checkpoint {
        /// The file or folder.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// The networks failed.
    #[error("model: {0}")]
    Model(#[from] vo_models::ModelError),
    /// A tensor op failed.
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    /// Images or sequences could not be read.
    #[error(transparent)]
    Data(#[from] vo_data::DataError),
    /// A metric could not be computed.
    #[error(transparent)]
    Metrics(#[from] vo_metrics::MetricsError),
    /// One image or sequence could not be scored.
    #[error("scoring {what}: {cause}")]
    Scoring {
        /// What was being scored.
        what: String,
        /// Why it failed.
        cause: vo_metrics::MetricsError,
    },
    /// No test image has a valid GT pixel in the evaluated area.
    #[error("no test image has valid GT depth in the evaluated area")]
    NoScorableDepth,
    /// A scale mode could not be used or a scale not recovered.
    #[error(transparent)]
    Scale(#[from] crate::scale::ScaleError),
    /// The request does not fit the model or the data.
    #[error("{0}")]
    Input(String),
    /// A figure could not be drawn or written.
    #[error(transparent)]
    Plot(#[from] crate::plot::PlotError),
    /// No run directory with a checkpoint exists under the runs folder.
    #[error(
        "{}: no trained run found (train one with `vo train`, or pass --checkpoint RUN_DIR|FILE)",
        runs_root.display()
    )]
    NoTrainedRun {
        /// The folder that was searched.
        runs_root: PathBuf,
    },
}

/// Result alias for vo-eval.
pub type Result<T> = std::result::Result<T, EvalError>;

/// A `Checkpoint` error naming `path`.
pub(crate) fn ck_err(path: &Path, msg: impl Into<String>) -> EvalError {
    EvalError::Checkpoint {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}
