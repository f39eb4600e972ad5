//! Shared helpers for the end-to-end tests.

use std::path::PathBuf;
use std::process::{Command, Output};

/// Path of the built `vo` binary.
pub fn vo_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_vo"))
}

/// Runs `vo` with the given arguments and returns its output.
pub fn run_vo(args: &[&str]) -> Output {
    Command::new(vo_bin())
        .args(args)
        .output()
        .expect("failed to start the vo binary")
}

/// The shared real-data folder (`../shared/data` from the repository root), if present.
pub fn shared_data() -> Option<PathBuf> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data");
    if p.exists() {
        Some(p)
    } else {
        eprintln!("SKIPPED: {} not found (../shared/data absent)", p.display());
        None
    }
}
