//! `make demo` and `make ablation` in miniature: scripts/demo.sh and scripts/ablation.sh on the
//! tiny world with a couple of training steps; every artefact must exist and be well-formed.

use crate::common::{json, text, vo_bin};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn script(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../scripts")
        .join(name)
}

/// Runs a script with the miniature knobs: the tiny world in `tmp/world`, two steps.
fn run_script(name: &str, tmp: &Path, extra_env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new("bash");
    cmd.arg(script(name))
        .env("VO", vo_bin())
        .env("DEMO_WORLD", tmp.join("world"))
        .env("DEMO_SYNTH_PRESET", "tiny")
        .env("DEMO_STEPS", "2")
        .env("DEMO_SEED", "1")
        .env("DEMO_QUIET", "1")
        .env(
            "DEMO_TRAIN_ARGS",
            "--validation-windows 3 --checkpoint-every 0",
        );
    for (k, v) in extra_env {
        cmd.env(k, v);
    }
    cmd.output().expect("failed to start bash")
}

fn finite(v: &serde_json::Value, what: &str) -> f64 {
    let x = v
        .as_f64()
        .unwrap_or_else(|| panic!("{what} is not a number: {v}"));
    assert!(x.is_finite(), "{what} = {x}");
    x
}

fn frames_of(world: &Path, seq: &str) -> usize {
    std::fs::read_to_string(world.join(format!("odometry/poses/{seq}.txt")))
        .unwrap()
        .lines()
        .count()
}

#[test]
fn miniature_demo_writes_every_artefact() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let o = run_script(
        "demo.sh",
        tmp.path(),
        &[
            ("DEMO_OUT", out.to_str().unwrap()),
            ("DEMO_TRAIN_SEED", "4"),
        ],
    );
    assert!(o.status.success(), "demo.sh failed\n{}", text(&o));
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(stdout.contains("demo finished in"), "{stdout}");
    let world = tmp.path().join("world");
    assert!(world.join("synth.json").is_file());

    for seq in ["09", "10"] {
        let p = json(&out.join(format!("pose_{seq}.json")));
        assert_eq!(p["sequence"], seq);
        finite(&p["snippet_ate"]["mean"], "snippet ATE mean");
        finite(
            &p["baseline"]["snippet_ate"]["mean"],
            "baseline snippet ATE",
        );
        finite(&p["ate"]["rmse"], "ATE rmse");
        assert_eq!(p["per_step"].as_array().unwrap().len(), 2, "r = 2 steps");
    }
    let d = json(&out.join("depth_eigen.json"));
    assert!(d["count"].as_u64().unwrap() > 0, "{d}");
    let abs_rel = finite(&d["abs_rel"], "abs_rel");
    assert!(abs_rel >= 0.0);
    let a1 = finite(&d["a1"], "a1");
    assert!((0.0..=1.0).contains(&a1));

    let traj = std::fs::read_to_string(out.join("traj_09.txt")).unwrap();
    assert_eq!(traj.lines().count(), frames_of(&world, "09"));
    for l in traj.lines() {
        let v: Vec<f64> = l.split(' ').map(|x| x.parse().unwrap()).collect();
        assert_eq!(v.len(), 12, "{l}");
        assert!(v.iter().all(|x| x.is_finite()), "{l}");
    }
    let png = image::open(out.join("traj_09.png")).expect("traj_09.png is a PNG");
    assert!(png.width() >= 100 && png.height() >= 100);
    // Issue 19: the figures of each evaluated sequence and the run report page.
    assert!(out.join("train/eval/09/drift.json").is_file());
    let page = std::fs::read_to_string(out.join("report.html")).expect("report.html written");
    assert!(page.contains("<h3>sequence 10</h3>") && page.contains("<h3>depth: eigen"));
    assert!(stdout.contains("report.html"), "the page's path is printed");

    let r = json(&out.join("results.json"));
    let runs = r.as_array().unwrap();
    assert_eq!(runs.len(), 1);
    assert_eq!(runs[0]["train"]["steps_done"], 2);
    // DEMO_TRAIN_SEED seeds the training alone; the world keeps DEMO_SEED.
    assert_eq!(runs[0]["train"]["seed"], 4);
    assert_eq!(json(&world.join("synth.json"))["seed"], 1);
    assert_eq!(runs[0]["poses"].as_array().unwrap().len(), 2);
    assert_eq!(runs[0]["targets"].as_array().unwrap().len(), 3);
    let table = std::fs::read_to_string(out.join("results.txt")).unwrap();
    for needle in [
        "snippet ATE (5 frames)",
        "constant-velocity baseline",
        "KITTI drift",
        "abs_rel",
    ] {
        assert!(table.contains(needle), "{needle} missing from\n{table}");
    }
    assert!(stdout.contains(&table), "the table is printed");
    for log in [
        "train",
        "eval_pose_09",
        "eval_pose_10",
        "eval_depth",
        "export_09",
    ] {
        assert!(
            out.join(format!("logs/{log}.log")).is_file(),
            "missing log {log}"
        );
    }

    // A second run into the same folder is refused before anything is overwritten.
    let o = run_script(
        "demo.sh",
        tmp.path(),
        &[("DEMO_OUT", out.to_str().unwrap())],
    );
    assert!(!o.status.success());
    assert!(
        text(&o).contains("already holds a demo run"),
        "{}",
        text(&o)
    );
}

#[test]
fn miniature_ablation_prints_one_row_per_arm() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("abl");
    let o = run_script(
        "ablation.sh",
        tmp.path(),
        &[("ABLATION_OUT", out.to_str().unwrap()), ("DEMO_STEPS", "1")],
    );
    assert!(o.status.success(), "ablation.sh failed\n{}", text(&o));
    let runs = json(&out.join("ablation.json"));
    let runs = runs.as_array().unwrap();
    let labels: Vec<&str> = runs.iter().map(|r| r["label"].as_str().unwrap()).collect();
    assert_eq!(labels, ["r1", "r2"]);
    for (r, steps) in runs.iter().zip([1u64, 2]) {
        assert_eq!(r["train"]["reest_steps"], steps);
        assert_eq!(r["train"]["seed"], 1);
        assert_eq!(
            r["poses"][0]["per_step_mean"].as_array().unwrap().len() as u64,
            steps
        );
        assert!(r["depth"]["abs_rel"].as_f64().unwrap().is_finite());
    }
    let table = std::fs::read_to_string(out.join("ablation.txt")).unwrap();
    let rows: Vec<&str> = table
        .lines()
        .filter(|l| l.trim_start().starts_with('r'))
        .collect();
    assert!(
        rows.iter().any(|l| l.trim_start().starts_with("r1 ")),
        "{table}"
    );
    assert!(
        rows.iter().any(|l| l.trim_start().starts_with("r2 ")),
        "{table}"
    );
    assert!(table.contains("const-vel"), "{table}");
    assert!(
        !out.join("r1/traj_09.txt").exists(),
        "the ablation skips the plot"
    );
}

#[test]
fn demo_without_a_binary_is_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("no-vo");
    let o = run_script(
        "demo.sh",
        tmp.path(),
        &[
            ("VO", missing.to_str().unwrap()),
            ("DEMO_OUT", tmp.path().join("o").to_str().unwrap()),
        ],
    );
    assert!(!o.status.success());
    assert!(
        text(&o).contains("not found: build it first"),
        "{}",
        text(&o)
    );
}
