//! Fuzz target `safetensors`: arbitrary bytes as a model's `model.safetensors` (header length,
//! JSON metadata, tensor data), loaded by `vo_eval::load_model` with the fixture run's
//! `config.json` beside it; a panic or an error that does not name the file is a finding
//! (see fuzz/README.md). Seed the corpus with tests/fixtures/run_tiny_v0/checkpoint/model.safetensors.

#![no_main]

use libfuzzer_sys::fuzz_target;
use vo_eval::checkpoint::MODEL_FILE;
use vo_eval::{load_model, CONFIG_FILE};

const FIXTURE_CONFIG: &str =
    include_str!("../../tests/fixtures/run_tiny_v0/config.json");

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("temp dir");
    std::fs::write(dir.path().join(CONFIG_FILE), FIXTURE_CONFIG).expect("write config");
    let path = dir.path().join(MODEL_FILE);
    std::fs::write(&path, data).expect("write weights");
    if let Err(e) = load_model(&path, &candle_core::Device::Cpu) {
        let msg = e.to_string();
        assert!(msg.contains(&path.display().to_string()), "{msg}");
    }
});
