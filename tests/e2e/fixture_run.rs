//! A run directory written by `vo` before the one-house refactor (issue 22), in
//! `tests/fixtures/run_tiny_v0` (tiny preset at width 1/32, 3 steps, seed 3, on the tiny world of
//! seed 1), must keep loading and keep giving the numbers it gave then: checkpoints outlive
//! refactors. The expected reports were written by that build's `vo eval-pose` / `vo eval-depth`
//! (the pose report rewritten once since, for the padding fix: tests/fixtures/README.md).

use crate::common::{copy_dir, json, run_vo};
use std::path::PathBuf;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures")
}

/// Every number in `want` is in `got` at the same place, within a relative 1e-6; strings that
/// name paths may differ (the run was evaluated elsewhere), others must be equal.
fn same_numbers(want: &serde_json::Value, got: &serde_json::Value, at: &str) {
    use serde_json::Value;
    match (want, got) {
        (Value::Number(w), Value::Number(g)) => {
            let (w, g) = (w.as_f64().unwrap(), g.as_f64().unwrap());
            assert!(
                (w - g).abs() <= 1e-6 * w.abs().max(1e-3),
                "{at}: expected {w}, got {g}"
            );
        }
        (Value::Object(w), Value::Object(g)) => {
            for (k, wv) in w {
                let gv = g.get(k).unwrap_or_else(|| panic!("{at}/{k} missing"));
                same_numbers(wv, gv, &format!("{at}/{k}"));
            }
        }
        (Value::Array(w), Value::Array(g)) => {
            assert_eq!(w.len(), g.len(), "{at}: length");
            for (i, (wv, gv)) in w.iter().zip(g).enumerate() {
                same_numbers(wv, gv, &format!("{at}[{i}]"));
            }
        }
        (Value::String(w), Value::String(g)) => {
            if !w.contains('/') {
                assert_eq!(w, g, "{at}");
            }
        }
        (w, g) => assert_eq!(w, g, "{at}"),
    }
}

#[test]
fn a_run_directory_from_before_the_refactor_loads_and_scores_as_it_did() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    copy_dir(&fixtures().join("run_tiny_v0"), &run);
    let world = tmp.path().join("world");
    let o = run_vo(&[
        "synth",
        "--out",
        world.to_str().unwrap(),
        "--preset",
        "tiny",
        "--seed",
        "1",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    let pose_json = tmp.path().join("ep.json");
    let o = run_vo(&[
        "eval-pose",
        "--checkpoint",
        run.to_str().unwrap(),
        "--data",
        world.join("odometry").to_str().unwrap(),
        "--seq",
        "09",
        "--json",
        pose_json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let printed = String::from_utf8_lossy(&o.stdout);
    assert!(printed.contains("\ndevice:       cpu\n"), "{printed}");
    same_numbers(
        &json(&fixtures().join("run_tiny_v0.eval_pose.json")),
        &json(&pose_json),
        "eval-pose",
    );

    let depth_json = tmp.path().join("ed.json");
    let o = run_vo(&[
        "eval-depth",
        "--checkpoint",
        run.to_str().unwrap(),
        "--data",
        world.join("raw").to_str().unwrap(),
        "--json",
        depth_json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let printed = String::from_utf8_lossy(&o.stdout);
    assert!(printed.contains("\ndevice: cpu\n"), "{printed}");
    same_numbers(
        &json(&fixtures().join("run_tiny_v0.eval_depth.json")),
        &json(&depth_json),
        "eval-depth",
    );
}
