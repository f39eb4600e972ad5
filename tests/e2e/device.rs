//! `--device` (issue 23): bad names are usage errors that say what is expected; a GPU asked of a
//! build without the `cuda` feature is refused before any data is read, with the rebuild command;
//! `vo train --resume` opens the device the run recorded unless `--device` overrides it. (That
//! `cpu` reaches config.json and the reports is checked where those are written: train.rs,
//! fixture_run.rs, bench.rs, ply.rs.)

use crate::common::{copy_dir, run_vo, stderr};
use std::path::Path;

/// Every command that runs the networks, with arguments that would otherwise fail later, on
/// missing data (so the device check is what answers, and answers first).
const COMMANDS: [&[&str]; 6] = [
    &["train", "--data", "/nonexistent/world", "--steps", "1"],
    &[
        "eval-pose",
        "--seq",
        "09",
        "--checkpoint",
        "/nonexistent/run",
    ],
    &["eval-depth", "--checkpoint", "/nonexistent/run"],
    &["infer", "--images", "/nonexistent/frames"],
    &["bench", "--preset", "tiny", "--skip-loader"],
    &["export-trajectory", "--checkpoint", "/nonexistent/run"],
];

#[test]
fn bad_device_names_are_usage_errors_naming_the_flag() {
    for (value, why) in [
        (
            "gpu",
            "unknown device 'gpu' (expected cpu, cuda or cuda:N, N the GPU's number 0, 1, …)",
        ),
        (
            "cuda:x",
            "device 'cuda:x': 'x' is not a GPU number (expected cuda:N, N = 0, 1, …)",
        ),
        (
            "cuda:-1",
            "device 'cuda:-1': '-1' is not a GPU number (expected cuda:N, N = 0, 1, …)",
        ),
    ] {
        for cmd in COMMANDS {
            let mut args = cmd.to_vec();
            args.extend(["--device", value]);
            let o = run_vo(&args);
            let err = stderr(&o);
            assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
            assert!(
                err.contains(&format!(
                    "invalid value '{value}' for '--device <DEVICE>': {why}"
                )),
                "{args:?}: {err}"
            );
        }
    }
}

#[cfg(not(feature = "cuda"))]
#[test]
fn a_gpu_without_the_cuda_feature_is_refused_first_with_the_rebuild_command() {
    const REBUILD: &str = "this vo was built without CUDA: rebuild with `cargo build --release \
                           --features cuda` (see scripts/cuda-env.sh)";
    for (value, shown) in [("cuda", "cuda:0"), ("cuda:1", "cuda:1")] {
        for cmd in COMMANDS {
            let mut args = cmd.to_vec();
            args.extend(["--device", value]);
            let o = run_vo(&args);
            assert_eq!(o.status.code(), Some(1), "{args:?}: {}", stderr(&o));
            assert_eq!(
                stderr(&o),
                format!("error: --device {shown}: {REBUILD}\n"),
                "{args:?}"
            );
            assert!(o.stdout.is_empty(), "{args:?}");
        }
    }
}

/// The fixture run, copied to `dir/run`, with `device` set in its config.json.
fn run_recording(dir: &Path, device: &str) -> String {
    let run = dir.join("run");
    copy_dir(
        &Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/run_tiny_v0"),
        &run,
    );
    let cfg = run.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&cfg).unwrap()).unwrap();
    v["device"] = device.into();
    std::fs::write(&cfg, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    run.to_str().unwrap().to_string()
}

#[cfg(not(feature = "cuda"))]
#[test]
fn resume_opens_the_recorded_device_unless_device_overrides_it() {
    let tmp = tempfile::tempdir().unwrap();
    let run = run_recording(tmp.path(), "cuda:0");
    let o = run_vo(&["train", "--resume", &run, "--quiet"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stderr(&o).starts_with("error: --device cuda:0: this vo was built without CUDA"),
        "{}",
        stderr(&o)
    );
    // --device cpu overrides the record: the resume gets past the device (and then fails on
    // the fixture's relative data root, which does not exist here).
    let o = run_vo(&["train", "--resume", &run, "--device", "cpu", "--quiet"]);
    assert!(!stderr(&o).contains("CUDA"), "{}", stderr(&o));
    assert!(
        String::from_utf8_lossy(&o.stdout).starts_with(&format!("resuming run {run} on cpu\n")),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
}

#[test]
fn a_bad_recorded_device_names_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let run = run_recording(tmp.path(), "gpu");
    let o = run_vo(&["train", "--resume", &run, "--quiet"]);
    assert_eq!(o.status.code(), Some(1));
    assert_eq!(
        stderr(&o),
        format!(
            "error: config file {run}/config.json: `device`: unknown device 'gpu' (expected cpu, \
             cuda or cuda:N, N the GPU's number 0, 1, …)\n"
        )
    );
}

#[test]
fn help_says_what_a_gpu_needs() {
    for cmd in ["train", "eval-pose", "eval-depth", "infer", "bench"] {
        let o = run_vo(&[cmd, "--help"]);
        let help = String::from_utf8_lossy(&o.stdout)
            .split_whitespace()
            .collect::<Vec<_>>()
            .join(" ");
        assert!(
            help.contains("--device <DEVICE>") && help.contains("`--features cuda`"),
            "{cmd}: {help}"
        );
    }
    let o = run_vo(&["train", "--help"]);
    let help = String::from_utf8_lossy(&o.stdout)
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ");
    assert!(
        help.contains("with --resume: the device the run recorded"),
        "{help}"
    );
}
