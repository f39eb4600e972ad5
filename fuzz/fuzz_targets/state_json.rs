//! Fuzz target `state_json`: arbitrary bytes as a run directory's `checkpoint/state.json`,
//! loaded by `vo_eval::checkpoint::load_checkpoint`; a panic or an error that does not name the
//! run directory is a finding (see fuzz/README.md).

#![no_main]

use libfuzzer_sys::fuzz_target;
use serde::{Deserialize, Serialize};
use vo_eval::checkpoint::{load_checkpoint, save_checkpoint, CHECKPOINT_DIR, STATE_FILE};

#[derive(Serialize, Deserialize)]
struct State {
    step: u64,
    note: String,
}

fuzz_target!(|data: &[u8]| {
    let dir = tempfile::tempdir().expect("temp dir");
    save_checkpoint(
        dir.path(),
        &State {
            step: 1,
            note: String::new(),
        },
        |p| std::fs::write(p, b"m").map_err(|e| e.to_string()),
        |p| std::fs::write(p, b"o").map_err(|e| e.to_string()),
    )
    .expect("seed checkpoint");
    std::fs::write(dir.path().join(CHECKPOINT_DIR).join(STATE_FILE), data).expect("write");
    if let Err(e) = load_checkpoint::<State>(dir.path()) {
        let msg = e.to_string();
        let run = dir.path().display().to_string();
        assert!(msg.contains(&run) && !msg.contains('\n'), "{msg}");
    }
});
