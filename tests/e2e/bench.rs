//! `vo bench`: the tiny preset writes every key with positive finite values; bad options are
//! clear errors.

use crate::common::run_vo;

#[test]
fn bench_tiny_writes_positive_finite_keys() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("bench.json");
    let res = run_vo(&[
        "bench",
        "--preset",
        "tiny",
        "--iters",
        "2",
        "--warmup",
        "1",
        "--profile",
        "--json",
        out.to_str().unwrap(),
    ]);
    assert!(
        res.status.success(),
        "stderr: {}",
        String::from_utf8_lossy(&res.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    for key in [
        "train_step_s",
        "infer_snippet_s",
        "infer_snippet_training_forward_s",
        "loader_snippets_per_s",
        "peak_rss_mb",
    ] {
        let x = v[key]
            .as_f64()
            .unwrap_or_else(|| panic!("{key} missing in {v}"));
        assert!(x.is_finite() && x > 0.0, "{key} = {x}");
    }
    assert_eq!(v["preset"], "tiny");
    assert_eq!(v["device"], "cpu");
    assert!(v["threads"].as_u64().unwrap() >= 1);
    // Which vector width the numbers came from (issue 24).
    assert!(["avx512", "avx2", "none"].contains(&v["kernels"]["conv_direct"].as_str().unwrap()));
    assert!(["avx512", "avx2", "scalar"].contains(&v["kernels"]["gemm"].as_str().unwrap()));
    assert!(["avx512", "gemm"].contains(&v["kernels"]["conv_deep_batch1"].as_str().unwrap()));
    assert!(["avx512", "none"].contains(&v["kernels"]["conv_winograd"].as_str().unwrap()));
    assert!(["avx512", "avx2", "baseline"].contains(&v["kernels"]["by_width"].as_str().unwrap()));
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    if cpuinfo.contains("model name") {
        assert!(!v["cpu"].as_str().unwrap().is_empty(), "{v}");
    }
    // candle's spinning elementwise pool stays off unless the user asked for it.
    let pool = std::env::var("CANDLE_NUM_THREADS").unwrap_or_else(|_| "1".into());
    assert_eq!(v["candle_pool_threads"], pool.as_str());
    assert_eq!(v["train_step_times_s"].as_array().unwrap().len(), 2);
    let p = &v["profile"];
    for key in [
        "depth_forward_s",
        "pose_steps_s",
        "loss_s",
        "backward_s",
        "optimizer_s",
        "total_s",
    ] {
        let x = p[key]
            .as_f64()
            .unwrap_or_else(|| panic!("profile.{key} missing in {p}"));
        assert!(x.is_finite() && x > 0.0, "profile.{key} = {x}");
    }
    // The summary on stdout is the same JSON.
    let printed: serde_json::Value = serde_json::from_slice(&res.stdout).unwrap();
    assert_eq!(printed["preset"], "tiny");
}

#[test]
fn bench_bad_options_are_clear_errors() {
    let res = run_vo(&["bench", "--preset", "huge", "--skip-loader"]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains("unknown preset 'huge'") && err.contains("tiny"),
        "{err}"
    );

    let res = run_vo(&["bench", "--preset", "tiny", "--iters", "0"]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(err.contains("--iters must be at least 1"), "{err}");

    let dir = tempfile::tempdir().unwrap();
    let res = run_vo(&[
        "bench",
        "--preset",
        "tiny",
        "--iters",
        "1",
        "--warmup",
        "0",
        "--data",
        dir.path().to_str().unwrap(),
    ]);
    assert!(!res.status.success());
    let err = String::from_utf8_lossy(&res.stderr);
    assert!(
        err.contains("--data") && err.contains("neither a synthetic world"),
        "{err}"
    );
}
