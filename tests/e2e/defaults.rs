//! The README's commands after `make demo`, with no `--checkpoint`: the defaults must find the
//! run the demo nested in `runs/demo_*/train` and the world it trained on.
//!
//! The temporary folder stands in for the repository root: the demo writes its world to
//! `data/synth/demo` and its run to `runs/demo_e2e/` under it, and every command then runs from
//! there exactly as a user types it.

use crate::common::{text, vo_bin};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The user commands, run from the demo's root, each with no `--checkpoint`.
pub const README_COMMANDS: [&[&str]; 4] = [
    &["eval-pose", "--seq", "09"],
    &["eval-depth", "--split", "eigen"],
    &["export-trajectory", "--seq", "09"],
    &[
        "infer",
        "--images",
        "data/synth/demo/odometry/sequences/09/image_2",
    ],
];

/// scripts/demo.sh in miniature (tiny world, two steps) with its world and run under `root`.
fn miniature_demo(root: &Path) -> PathBuf {
    let run = root.join("runs/demo_e2e");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../scripts/demo.sh");
    let o = Command::new("bash")
        .arg(script)
        .env("VO", vo_bin())
        .env("DEMO_WORLD", root.join("data/synth/demo"))
        .env("DEMO_OUT", &run)
        .env("DEMO_SYNTH_PRESET", "tiny")
        .env("DEMO_STEPS", "2")
        .env("DEMO_SEED", "1")
        .env("DEMO_QUIET", "1")
        .env("DEMO_PLOT", "0")
        .env(
            "DEMO_TRAIN_ARGS",
            "--validation-windows 3 --checkpoint-every 0",
        )
        .output()
        .expect("failed to start bash");
    assert!(o.status.success(), "demo.sh failed\n{}", text(&o));
    run.join("train")
}

#[test]
fn readme_commands_find_the_demo_run_without_a_checkpoint() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let train = miniature_demo(root);
    let picked = format!(
        "using the latest run under runs/: {}",
        Path::new("runs").join("demo_e2e/train").display()
    );
    for args in README_COMMANDS {
        let o = Command::new(vo_bin())
            .args(args)
            .current_dir(root)
            .output()
            .expect("failed to start the vo binary");
        let shown = text(&o);
        assert!(o.status.success(), "vo {}\n{shown}", args.join(" "));
        assert!(
            String::from_utf8_lossy(&o.stderr).contains(&picked),
            "vo {} does not name the run it used ({})\n{shown}",
            args.join(" "),
            train.display()
        );
    }
    assert!(root.join("09.txt").is_file(), "export-trajectory output");
    assert!(
        root.join("infer_out/trajectory.txt").is_file(),
        "infer output"
    );
}

#[test]
fn without_any_run_the_defaults_say_so() {
    let tmp = tempfile::tempdir().unwrap();
    let o = Command::new(vo_bin())
        .args(README_COMMANDS[0])
        .current_dir(tmp.path())
        .output()
        .expect("failed to start the vo binary");
    assert!(!o.status.success());
    assert!(text(&o).contains("no trained run found"), "{}", text(&o));
}
