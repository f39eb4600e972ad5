//! Crash-safe checkpoints in a run directory: the format lives in vo-eval (which loads it
//! without trainer state); the trainer writes it through these same functions.

pub use vo_eval::checkpoint::*;
