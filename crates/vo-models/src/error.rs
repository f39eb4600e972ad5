//! Typed errors of the networks and the re-estimation loop.

/// Errors of vo-models.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// A tensor op failed (shape mismatch, device, dtype, ...).
    #[error("tensor op failed: {0}")]
    Candle(#[from] candle_core::Error),
    /// A configuration value that cannot build a network.
    #[error("invalid model config: {0}")]
    Config(String),
    /// Inputs whose number or shapes do not fit the network.
    #[error("invalid model input: {0}")]
    Input(String),
    /// An input size whose activations exceed the size bound or the memory limit.
    #[error("input too large: {0}")]
    InputTooLarge(String),
    /// The geometry (pose vector → matrix, inverse warp) failed.
    #[error("geometry: {0}")]
    Geometry(String),
}

/// Result alias for vo-models.
pub type Result<T> = std::result::Result<T, ModelError>;
