//! Shared helpers for the end-to-end tests.

use std::path::{Path, PathBuf};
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

/// A process's stdout and stderr, labelled, for assertion messages.
pub fn text(o: &Output) -> String {
    format!(
        "stdout:\n{}\nstderr:\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    )
}

/// A process's stderr as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// A JSON file, parsed; panics naming the file.
pub fn json(path: &Path) -> serde_json::Value {
    let s = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    serde_json::from_str(&s).unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// Renders the tiny synthetic world into `dir/world` and returns its path.
pub fn tiny_world(dir: &Path) -> String {
    let world = dir.join("world");
    let o = run_vo(&[
        "synth",
        "--preset",
        "tiny",
        "--out",
        world.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "vo synth failed: {}", stderr(&o));
    world.to_str().unwrap().to_string()
}

/// Copies the folder `from` into `to`, recursively (a fixture run into a test's temp folder).
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), &dst).unwrap();
        }
    }
}
