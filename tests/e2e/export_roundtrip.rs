//! What vo writes, vo reads (issue 21): every trajectory `vo export-trajectory` writes (KITTI and
//! TUM, both pair rules, a high re-estimation count, 3- and 5-frame models) passes `vo
//! eval-pose`'s own validation of its input (rotations within `ORTHONORMAL_TOL`, increasing TUM
//! stamps) and scores against the ground truth.

use std::path::{Path, PathBuf};

use crate::common::{copy_dir, run_vo, stderr, tiny_world};

/// Exports `run` on sequence 09 of `world` with every format and pair rule at r = 6, and scores
/// each file with `vo eval-pose` (KITTI against the GT file; TUM against itself, since the GT
/// has no stamps: that still runs the TUM reader's checks of every line).
fn export_and_read_back(run: &Path, world: &Path, out: &Path, pair_rules: &[&str]) {
    let odom = world.join("odometry");
    let gt = odom.join("poses").join("09.txt");
    for pairs in pair_rules {
        for format in ["kitti", "tum"] {
            let file = out.join(format!("{pairs}.{format}.txt"));
            let o = run_vo(&[
                "export-trajectory",
                "--checkpoint",
                run.to_str().unwrap(),
                "--data",
                odom.to_str().unwrap(),
                "--seq",
                "09",
                "--steps",
                "6",
                "--pairs",
                pairs,
                "--format",
                format,
                "--out",
                file.to_str().unwrap(),
            ]);
            assert!(
                o.status.success(),
                "export {pairs} {format}: {}",
                stderr(&o)
            );
            let gt_for = if format == "kitti" { &gt } else { &file };
            let o = run_vo(&[
                "eval-pose",
                "--gt",
                gt_for.to_str().unwrap(),
                "--pred",
                file.to_str().unwrap(),
            ]);
            assert!(
                o.status.success(),
                "eval-pose {pairs} {format}: {}",
                stderr(&o)
            );
        }
    }
}

#[test]
fn exported_trajectories_pass_vos_own_validation_at_r6() {
    let tmp = tempfile::tempdir().unwrap();
    let world = PathBuf::from(tiny_world(tmp.path()));
    // A 3-frame model: the fixture run.
    let run3 = tmp.path().join("run3");
    copy_dir(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/run_tiny_v0"),
        &run3,
    );
    export_and_read_back(&run3, &world, tmp.path(), &["mean", "nearest"]);
    // A 5-frame model: a one-step tiny run.
    let run5 = tmp.path().join("run5");
    let o = run_vo(&[
        "train",
        "--data",
        world.to_str().unwrap(),
        "--preset",
        "tiny",
        "--frames",
        "5",
        "--steps",
        "1",
        "--width-mult",
        "0.03125",
        "--out",
        run5.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "train 5 frames: {}", stderr(&o));
    let out5 = tmp.path().join("five");
    std::fs::create_dir(&out5).unwrap();
    export_and_read_back(&run5, &world, &out5, &["mean"]);
}
