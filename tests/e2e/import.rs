//! `vo import --from sfmlearner-pytorch`, `vo export-weights` and `vo train --init` end to end
//! (issue 20) on the committed PyTorch fixture `tests/fixtures/sfmlearner_tiny`.

use crate::common::{json, run_vo, stderr, text, tiny_world};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

fn fixture(name: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/fixtures/sfmlearner_tiny")
        .join(name)
        .to_str()
        .unwrap()
        .to_string()
}

fn weights(run: &Path) -> HashMap<String, Vec<f32>> {
    let path = run.join("checkpoint").join("model.safetensors");
    candle_core::safetensors::load(&path, &candle_core::Device::Cpu)
        .unwrap()
        .into_iter()
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1::<f32>().unwrap()))
        .collect()
}

#[test]
fn import_evaluate_export_and_fine_tune_from_the_cli() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("imported");
    let r = run.to_str().unwrap();
    let (disp, pose) = (
        fixture("dispnet_model_best.pth.tar"),
        fixture("exp_pose_model_best.pth.tar"),
    );
    let o = run_vo(&[
        "import",
        "--from",
        "sfmlearner-pytorch",
        "--disp",
        &disp,
        "--pose",
        &pose,
        "--out",
        r,
        "--height",
        "64",
        "--width",
        "208",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let summary: serde_json::Value =
        serde_json::from_str(&String::from_utf8_lossy(&o.stdout)).unwrap();
    assert_eq!(summary["format"], "sfmlearner-pytorch");
    assert_eq!(summary["model"]["depth"]["width_mult"], 0.0625);
    assert_eq!(
        json(&run.join("config.json"))["imported_from"]["disp"]["epoch"],
        3
    );

    let world = tiny_world(tmp.path());
    let report = tmp.path().join("ep.json");
    let o = run_vo(&[
        "eval-pose",
        "--checkpoint",
        r,
        "--data",
        &format!("{world}/odometry"),
        "--seq",
        "09",
        "--json",
        report.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(report.is_file());

    let out = tmp.path().join("torch");
    let o = run_vo(&[
        "export-weights",
        r,
        "--to",
        "sfmlearner-pytorch",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(text(&o).contains("reduced-width"), "{}", text(&o));
    for f in ["dispnet_model_best.pth.tar", "exp_pose_model_best.pth.tar"] {
        assert!(out.join(f).is_file(), "{f}");
    }

    // Fine-tune: a 0-step run from the imported weights keeps them exactly, with r = 2.
    let tuned = tmp.path().join("tuned");
    let o = run_vo(&[
        "train",
        "--init",
        r,
        "--data",
        &world,
        "--steps",
        "0",
        "--reest-steps",
        "2",
        "--validate-every",
        "0",
        "--out",
        tuned.to_str().unwrap(),
        "--quiet",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let cfg = json(&tuned.join("config.json"));
    assert_eq!(cfg["init"], r);
    assert_eq!(cfg["model"]["steps"], 2);
    assert_eq!(cfg["loader"]["height"], 64);
    assert_eq!(weights(&tuned), weights(&run));

    // --init of something that is not a run: a clear error, no run created.
    let o = run_vo(&[
        "train",
        "--init",
        &disp,
        "--data",
        &world,
        "--steps",
        "0",
        "--out",
        tmp.path().join("x").to_str().unwrap(),
        "--quiet",
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("--init") && e.contains("dispnet_model_best.pth.tar"),
        "{e}"
    );
}

#[test]
fn a_checkpoint_naming_os_system_is_refused_without_running_it() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    let o = run_vo(&[
        "import",
        "--from",
        "sfmlearner-pytorch",
        "--disp",
        &fixture("hostile_os_system.pth.tar"),
        "--pose",
        &fixture("exp_pose_model_best.pth.tar"),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("hostile_os_system.pth.tar")
            && e.contains("refusing pickle global `posix.system`")
            && !e.contains("panicked"),
        "{e}"
    );
    assert!(!String::from_utf8_lossy(&o.stdout).contains("this checkpoint ran code"));
    assert!(!out.exists());
}
