//! The error type of every fallible function in this crate.

/// Errors from reading trajectories or evaluating them.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// A file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// File that failed.
        path: String,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A trajectory file is malformed at a known place (1-based line and character column).
    #[error("{path}:{line}:{column}: {reason}")]
    Parse {
        /// File that failed.
        path: String,
        /// 1-based line number.
        line: usize,
        /// 1-based character column.
        column: usize,
        /// What is wrong there.
        reason: String,
    },
    /// A depth map has no valid ground-truth pixel inside the evaluated area, so it cannot be
    /// scored (callers skip such images).
    #[error(
        "no valid ground-truth pixel ({min_depth} < depth < {max_depth} inside the evaluated area)"
    )]
    NoValidDepth {
        /// Smallest depth counted.
        min_depth: f64,
        /// Largest depth counted.
        max_depth: f64,
    },
    /// The inputs cannot be evaluated together (mismatched lengths, too few poses, degenerate data).
    #[error("{0}")]
    Input(String),
    /// A result came out NaN, infinite, or as a scale that underflowed to 0: the inputs'
    /// magnitudes are beyond what double precision evaluates (callers add the file names).
    #[error("{0}")]
    NonFinite(String),
}

impl MetricsError {
    /// Builds an [`MetricsError::Input`] from anything printable.
    pub(crate) fn input(msg: impl Into<String>) -> Self {
        MetricsError::Input(msg.into())
    }
}

/// Result alias of this crate.
pub type Result<T> = std::result::Result<T, MetricsError>;
