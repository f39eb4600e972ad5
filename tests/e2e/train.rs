//! `vo train` end to end: a tiny synthetic world, three steps, the run directory's files,
//! resume, and clear errors for bad configuration files and flags.

use crate::common::{run_vo, stderr, tiny_world};
use std::path::Path;

fn stdout(o: &std::process::Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn train_three_steps_writes_a_well_formed_run_and_resumes() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let run = tmp.path().join("run");
    let run_s = run.to_str().unwrap();
    let o = run_vo(&[
        "train",
        "--data",
        &world,
        "--preset",
        "tiny",
        "--steps",
        "3",
        "--out",
        run_s,
        "--validate-every",
        "3",
        "--validation-windows",
        "3",
        "--loss-scales",
        "3",
        "--quiet",
    ]);
    assert!(
        o.status.success(),
        "vo train failed: {}\n{}",
        stderr(&o),
        stdout(&o)
    );
    // No false alarm on a fresh network. (The spread check itself starts at step 500 and is
    // tested in vo-train; this run's ELU depth network is outside the dead-layer check.)
    assert!(
        !stderr(&o).contains("collapsed") && !stderr(&o).contains("dead"),
        "{}",
        stderr(&o)
    );
    let out = stdout(&o);
    assert!(out.contains("final loss: total"), "{out}");
    assert!(
        out.contains("checkpoint: ") && out.contains("validation snippet ATE"),
        "{out}"
    );

    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["preset"], "tiny");
    assert_eq!(config["steps"], 3);
    assert_eq!(config["loader"]["height"], 32);
    assert_eq!(config["loss"]["scales"], 3);
    assert_eq!(config["device"], "cpu");
    assert!(
        out.contains(&format!("training run {run_s} on cpu\n")),
        "{out}"
    );

    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let lines: Vec<&str> = metrics.lines().collect();
    assert_eq!(
        lines[0],
        "step,total,photometric,ssim,smoothness,mask,lr,step_time_s,data_wait_s,skipped"
    );
    assert_eq!(lines.len(), 4, "{metrics}");
    for (i, l) in lines[1..].iter().enumerate() {
        let f: Vec<&str> = l.split(',').collect();
        assert_eq!(f.len(), 10, "{l}");
        assert_eq!(f[0], (i + 1).to_string());
        let total: f64 = f[1].parse().unwrap();
        let parts: f64 = f[2..6].iter().map(|x| x.parse::<f64>().unwrap()).sum();
        assert!(total.is_finite() && total > 0.0);
        assert!((total - parts).abs() < 1e-5 * total, "{l}");
    }
    let val = std::fs::read_to_string(run.join("validation.csv")).unwrap();
    assert!(
        val.lines()
            .nth(1)
            .unwrap()
            .starts_with("3,09,3,5,chained-3frame,"),
        "{val}"
    );

    let ck = run.join("checkpoint");
    for f in ["model.safetensors", "optimizer.safetensors", "state.json"] {
        assert!(ck.join(f).is_file(), "missing {f}");
    }
    let state: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ck.join("state.json")).unwrap()).unwrap();
    assert_eq!(state["state"]["step"], 3);

    // Resume to 4 steps: one more row, step 4 (--device may be given with --resume).
    let o = run_vo(&[
        "train", "--resume", run_s, "--steps", "4", "--device", "cpu", "--quiet",
    ]);
    assert!(o.status.success(), "resume failed: {}", stderr(&o));
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 5);
    assert!(metrics.lines().last().unwrap().starts_with("4,"));

    // Overrides other than --steps are refused on resume.
    let o = run_vo(&["train", "--resume", run_s, "--lr", "0.1"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("only --steps"), "{}", stderr(&o));
}

#[test]
fn bad_config_file_and_flags_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("bad.json");
    std::fs::write(
        &cfg,
        "{\n  \"steps\": 3,\n  \"loader\": {\"batch_size\": }\n}\n",
    )
    .unwrap();
    let run = tmp.path().join("run");
    let o = run_vo(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--data",
        tmp.path().to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.starts_with("error: ") && e.contains("bad.json") && e.contains("line 3"),
        "{e}"
    );

    std::fs::write(&cfg, r#"{"optimiser": {"lr": 1e-3}}"#).unwrap();
    let o = run_vo(&[
        "train",
        "--config",
        cfg.to_str().unwrap(),
        "--out",
        run.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown field `optimiser`"),
        "{}",
        stderr(&o)
    );

    let o = run_vo(&["train", "--preset", "huge", "--out", run.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("unknown preset 'huge'"),
        "{}",
        stderr(&o)
    );

    let o = run_vo(&["train", "--data", tmp.path().join("nope").to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no such folder"), "{}", stderr(&o));

    let o = run_vo(&["train", "--resume", tmp.path().to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("no usable checkpoint"),
        "{}",
        stderr(&o)
    );
    assert!(
        !run.exists(),
        "a failed start must not leave a run directory"
    );
}

#[test]
fn lr_schedule_and_warp_padding_reach_the_run_and_bad_values_are_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let run = tmp.path().join("run");
    let o = run_vo(&[
        "train",
        "--data",
        &world,
        "--preset",
        "tiny",
        "--steps",
        "4",
        "--lr",
        "1e-3",
        "--lr-schedule",
        "cosine:0:0.1",
        "--warp-padding",
        "border",
        "--depth-activation",
        "relu",
        "--pose-activation",
        "elu",
        "--principal-point",
        "pixel_centres",
        "--out",
        run.to_str().unwrap(),
        "--validate-every",
        "0",
        "--quiet",
    ]);
    assert!(o.status.success(), "vo train failed: {}", stderr(&o));
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["lr_schedule"]["kind"], "cosine");
    assert_eq!(config["lr_schedule"]["final_factor"], 0.1);
    assert_eq!(config["model"]["warp_padding"], "border");
    assert_eq!(config["model"]["depth"]["activation"], "relu");
    assert_eq!(config["model"]["pose"]["activation"], "elu");
    assert_eq!(config["loader"]["principal_point"], "pixel_centres");
    // `vo report` names both variants against the paper's setup.
    let o = run_vo(&["report", run.to_str().unwrap()]);
    assert!(o.status.success(), "vo report failed: {}", stderr(&o));
    let table = stdout(&o);
    assert!(
        table.contains("differs from the paper's setup:")
            && table.contains("model.warp_padding=\"border\"")
            && table.contains("lr_schedule.kind=\"cosine\"")
            // ReLU is the paper's: not a variant.
            && !table.contains("model.depth.activation")
            && table.contains("model.pose.activation=\"elu\"")
            && table.contains("loader.principal_point=\"pixel_centres\""),
        "{table}"
    );
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let lr: Vec<f64> = metrics
        .lines()
        .skip(1)
        .map(|l| l.split(',').nth(6).unwrap().parse().unwrap())
        .collect();
    // A half cosine from the base rate at the first step to 0.1× at the last.
    let want = [1e-3, 7.75e-4, 3.25e-4, 1e-4];
    assert_eq!(lr.len(), 4, "{metrics}");
    for (got, want) in lr.iter().zip(want) {
        assert!(
            (got - want).abs() < 2e-6,
            "lr {got}, want {want}: {metrics}"
        );
    }

    for (bad, msg) in [
        ("cosine:2:0.1", "0 ≤ start < 1"),
        ("warmup", "expected constant, cosine:START:FINAL_FACTOR"),
    ] {
        let o = run_vo(&[
            "train",
            "--data",
            &world,
            "--lr-schedule",
            bad,
            "--out",
            tmp.path().join("bad").to_str().unwrap(),
        ]);
        assert!(!o.status.success(), "{bad} was accepted");
        assert!(stderr(&o).contains(msg), "{bad}: {}", stderr(&o));
    }
    let o = run_vo(&["train", "--data", &world, "--warp-padding", "reflect"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("'reflect': expected zeros or border"),
        "{}",
        stderr(&o)
    );
    let o = run_vo(&["train", "--data", &world, "--principal-point", "middle"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("principal point 'middle': expected scaled or pixel_centres"),
        "{}",
        stderr(&o)
    );
    let o = run_vo(&["train", "--data", &world, "--depth-activation", "tanh"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("activation 'tanh': expected relu or elu"),
        "{}",
        stderr(&o)
    );
    // ResNet50 has no ELU variant: refused before any training.
    let o = run_vo(&[
        "train",
        "--data",
        &world,
        "--depth-arch",
        "resnet50",
        "--depth-activation",
        "elu",
        "--out",
        tmp.path().join("resnet_elu").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("has only the ReLU activation"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_zero_step_run_resumes_and_a_checkpointed_out_is_refused_with_the_command() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let run = tmp.path().join("run");
    let run_s = run.to_str().unwrap();
    let new_run = |steps: &str| {
        run_vo(&[
            "train",
            "--data",
            &world,
            "--preset",
            "tiny",
            "--steps",
            steps,
            "--out",
            run_s,
            "--validate-every",
            "0",
            "--quiet",
        ])
    };
    let o = new_run("0");
    assert!(o.status.success(), "--steps 0: {}", stderr(&o));
    assert!(run.join("checkpoint/state.json").is_file());
    let o = run_vo(&["train", "--resume", run_s, "--steps", "2", "--quiet"]);
    assert!(o.status.success(), "resume of a 0-step run: {}", stderr(&o));
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 3, "{metrics}");
    let o = new_run("2");
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains(&format!(
            "already holds a run with a checkpoint: continue it with `vo train --resume {run_s}`"
        )),
        "{}",
        stderr(&o)
    );
    // Without its checkpoint (a run that failed before its first one) the folder is reused.
    std::fs::remove_dir_all(run.join("checkpoint")).unwrap();
    let o = new_run("1");
    assert!(o.status.success(), "restart: {}", stderr(&o));
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 2, "{metrics}");
}

#[test]
fn a_run_that_fails_before_its_first_checkpoint_restarts_with_the_same_out() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let run = tmp.path().join("run");
    let frames: Vec<_> = (0..9)
        .map(|s| Path::new(&world).join(format!("odometry/sequences/{s:02}/image_2/000004.png")))
        .collect();
    let good: Vec<Vec<u8>> = frames.iter().map(|f| std::fs::read(f).unwrap()).collect();
    // A truncated frame: its header (and size) still reads, its pixels do not decode.
    for (f, bytes) in frames.iter().zip(&good) {
        std::fs::write(f, &bytes[..60]).unwrap();
    }
    let train = || {
        run_vo(&[
            "train",
            "--data",
            &world,
            "--preset",
            "tiny",
            "--steps",
            "2",
            "--checkpoint-every",
            "100",
            "--validate-every",
            "0",
            "--out",
            run.to_str().unwrap(),
            "--quiet",
        ])
    };
    let o = train();
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("cannot decode image") && stderr(&o).contains("000004.png"),
        "{}",
        stderr(&o)
    );
    assert!(!run.join("checkpoint").exists());
    let o = run_vo(&["train", "--resume", run.to_str().unwrap()]);
    assert!(
        stderr(&o).contains("the run stopped before its first one; start it afresh"),
        "{}",
        stderr(&o)
    );
    for (f, bytes) in frames.iter().zip(&good) {
        std::fs::write(f, bytes).unwrap();
    }
    let o = train();
    assert!(o.status.success(), "restart: {}", stderr(&o));
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 3, "{metrics}");
}
