//! Pictures of a model at work (issue 19): the validation image strip that `vo train` writes at
//! every validation (`RUN/images/val_stepSSSSSSS.png`, docs/protocols.md §9), its colour maps
//! and its panel layout.
//!
//! - `colormap`: magma and grey, value ranges.
//! - `strip`: labelled panels composed into rows, scale bars, text.
//! - `snippet`: one forward pass of the model on a few held-out snippets, turned into panels.

pub mod colormap;
pub mod snippet;
pub mod strip;

pub use colormap::{colourise, ColourMap};
pub use snippet::{strip_rows, validation_strip, StripFrame, StripNet, ERROR_RANGE};
pub use strip::{compose, scale_bar, strip_size, Panel};

/// Errors of drawing a strip.
#[derive(Debug, thiserror::Error)]
pub enum VisError {
    /// Nothing to draw.
    #[error("an image strip needs at least one panel")]
    Empty,
    /// The text renderer failed.
    #[error("drawing text: {0}")]
    Text(String),
    /// The networks failed.
    #[error("model: {0}")]
    Model(#[from] vo_models::ModelError),
    /// A tensor op failed.
    #[error("tensor op: {0}")]
    Candle(#[from] candle_core::Error),
    /// The frames do not fit the model.
    #[error("{0}")]
    Input(String),
}
