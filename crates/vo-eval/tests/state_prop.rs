//! Property test of a run directory's `checkpoint/state.json` (issue 21): the file broken the
//! ways of `support/mutations.rs` never makes `load_checkpoint` panic or hang, every error names
//! the run directory, and a state that loads is one the file really holds.

#[path = "../../vo-geometry/tests/support/mutations.rs"]
mod mutations;

use std::path::Path;
use std::time::Instant;

use proptest::prelude::*;
use serde::{Deserialize, Serialize};
use vo_eval::checkpoint::{load_checkpoint, save_checkpoint, CHECKPOINT_DIR, STATE_FILE};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct State {
    step: u64,
    lr: f64,
    rng: [u64; 2],
    note: String,
}

fn save(run: &Path) {
    let state = State {
        step: 42,
        lr: 2e-4,
        rng: [0x853c_49e6_748f_ea9b, 0xda3e_39cb_94b9_5bdb],
        note: "tiny".into(),
    };
    save_checkpoint(
        run,
        &state,
        |p| std::fs::write(p, b"model").map_err(|e| e.to_string()),
        |p| std::fs::write(p, b"optimizer").map_err(|e| e.to_string()),
    )
    .unwrap();
}

proptest! {
    #![proptest_config(mutations::config(400))]

    #[test]
    fn state_json_never_panics_and_errors_name_the_run(bytes in {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path());
        let valid = std::fs::read(dir.path().join(CHECKPOINT_DIR).join(STATE_FILE)).unwrap();
        mutations::hostile(valid)
    }) {
        let dir = tempfile::tempdir().unwrap();
        save(dir.path());
        std::fs::write(dir.path().join(CHECKPOINT_DIR).join(STATE_FILE), &bytes).unwrap();
        let t0 = Instant::now();
        let r = load_checkpoint::<State>(dir.path());
        let run = dir.path().display().to_string();
        if let Ok(ck) = &r {
            // What loaded must be what the (possibly mutated) file says.
            let v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
            prop_assert_eq!(v["state"]["step"].as_u64(), Some(ck.state.step));
        }
        mutations::check(r, &run, t0)?;
    }
}
