//! Property test of a checkpoint's tensor file (issue 21, "safetensors metadata"): the fixture
//! run's `model.safetensors`, broken the ways of `support/mutations.rs` (whole file, or only its
//! JSON header with a consistent length prefix), never makes `load_model` panic or hang, and
//! every error names the weights file.

#[path = "../../vo-geometry/tests/support/mutations.rs"]
mod mutations;

use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::Device;
use proptest::prelude::*;
use vo_eval::checkpoint::MODEL_FILE;
use vo_eval::{load_model, CONFIG_FILE};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/run_tiny_v0")
}

fn fixture_weights() -> Vec<u8> {
    std::fs::read(fixture().join("checkpoint").join(MODEL_FILE)).unwrap()
}

/// The safetensors layout: u64 LE header length, the JSON header, then the tensor data.
fn split_header(bytes: &[u8]) -> (Vec<u8>, Vec<u8>) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    (bytes[8..8 + n].to_vec(), bytes[8 + n..].to_vec())
}

/// Loads `weights` as `DIR/model.safetensors` with the fixture's `config.json` beside it.
fn load(weights: &[u8]) -> (tempfile::TempDir, String, Result<(), String>) {
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(fixture().join(CONFIG_FILE), dir.path().join(CONFIG_FILE)).unwrap();
    let path = dir.path().join(MODEL_FILE);
    std::fs::write(&path, weights).unwrap();
    let r = load_model(&path, &Device::Cpu)
        .map(|_| ())
        .map_err(|e| e.to_string());
    (dir, path.display().to_string(), r)
}

proptest! {
    #![proptest_config(mutations::config(150))]

    #[test]
    fn corrupt_weights_never_panic_and_errors_name_the_file(
        bytes in mutations::hostile(fixture_weights())
    ) {
        let t0 = Instant::now();
        let (_dir, path, r) = load(&bytes);
        mutations::check(r, &path, t0)?;
    }

    #[test]
    fn corrupt_metadata_never_panics_and_errors_name_the_file(
        header in mutations::hostile(split_header(&fixture_weights()).0)
    ) {
        let (_, data) = split_header(&fixture_weights());
        let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(&header);
        bytes.extend_from_slice(&data);
        let t0 = Instant::now();
        let (_dir, path, r) = load(&bytes);
        mutations::check(r, &path, t0)?;
    }
}
