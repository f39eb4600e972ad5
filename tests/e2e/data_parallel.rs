//! `vo train --world-size N` (issue 23, docs/protocols.md §5 "Several workers"): the local
//! launcher of two workers on the tiny preset, two workers started by hand meeting at
//! 127.0.0.1:PORT, and the flag combinations that are refused with a clear `error:`.

use crate::common::{json, run_vo, stderr, tiny_world, vo_bin};
use std::path::Path;
use std::process::{Command, Stdio};

/// The arguments of a two-step tiny run on `world` into `run`, no validation or images.
fn tiny_args<'a>(world: &'a str, run: &'a str) -> Vec<&'a str> {
    vec![
        "train",
        "--data",
        world,
        "--preset",
        "tiny",
        "--steps",
        "2",
        "--out",
        run,
        "--validate-every",
        "0",
        "--quiet",
    ]
}

/// Rank 0's run folder holds a two-worker config.json, two metrics rows and a checkpoint at
/// step 2.
fn assert_two_worker_run(run: &Path) {
    let config = json(&run.join("config.json"));
    assert_eq!(config["world_size"], 2, "{config}");
    assert_eq!(config["device"], "cpu", "{config}");
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    assert_eq!(metrics.lines().count(), 3, "{metrics}");
    let state = json(&run.join("checkpoint").join("state.json"));
    assert_eq!(state["state"]["step"], 2, "{state}");
    assert!(run.join("checkpoint").join("model.safetensors").is_file());
}

#[test]
fn the_launcher_trains_two_workers_into_one_run() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let run = tmp.path().join("run");
    let mut args = tiny_args(&world, run.to_str().unwrap());
    args.extend(["--world-size", "2"]);
    let o = run_vo(&args);
    assert!(o.status.success(), "launcher failed: {}", stderr(&o));
    assert!(stderr(&o).contains("launching 2 workers"), "{}", stderr(&o));
    assert_two_worker_run(&run);
    // The launcher's rendezvous file does not outlive the run.
    assert!(!run.join(".rendezvous").exists());

    // The group resumes it (same world size) for one more step.
    let run_s = run.to_str().unwrap();
    let o = run_vo(&[
        "train",
        "--resume",
        run_s,
        "--steps",
        "3",
        "--world-size",
        "2",
        "--quiet",
    ]);
    assert!(o.status.success(), "resume failed: {}", stderr(&o));
    let state = json(&run.join("checkpoint").join("state.json"));
    assert_eq!(state["state"]["step"], 3, "{state}");
    // A single worker cannot continue a two-worker run.
    let o = run_vo(&["train", "--resume", run_s, "--steps", "4", "--quiet"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.starts_with("error: ") && e.contains("trains with 2 worker(s)"),
        "{e}"
    );
}

#[test]
fn two_workers_started_by_hand_meet_at_host_port() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let run = tmp.path().join("run");
    // A port that was free a moment ago; rank 0 binds it as soon as it starts.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let at = format!("127.0.0.1:{port}");
    let workers: Vec<_> = (0..2)
        .map(|rank| {
            let mut args = tiny_args(&world, run.to_str().unwrap());
            let rank = rank.to_string();
            args.extend(["--world-size", "2", "--rank", &rank, "--rendezvous", &at]);
            Command::new(vo_bin())
                .args(&args)
                .stdout(Stdio::piped())
                .stderr(Stdio::piped())
                .spawn()
                .unwrap()
        })
        .collect();
    for (rank, w) in workers.into_iter().enumerate() {
        let o = w.wait_with_output().unwrap();
        assert!(o.status.success(), "rank {rank} failed: {}", stderr(&o));
    }
    assert_two_worker_run(&run);
}

#[test]
fn bad_worker_flags_are_errors_before_any_run_starts() {
    let tmp = tempfile::tempdir().unwrap();
    let run = tmp.path().join("run");
    let run_s = run.to_str().unwrap();
    let base = ["train", "--data", "/nonexistent/world", "--out", run_s];
    for (extra, why) in [
        (
            &[
                "--world-size",
                "2",
                "--rank",
                "2",
                "--rendezvous",
                "127.0.0.1:1",
            ][..],
            "--rank 2 must be below --world-size 2",
        ),
        (
            &["--world-size", "2", "--rank", "1"][..],
            "--rank needs --rendezvous FILE|HOST:PORT",
        ),
        (
            &["--world-size", "0"][..],
            "--world-size must be at least 1, got 0",
        ),
        (
            &["--world-size", "2", "--peer-timeout", "0"][..],
            "--peer-timeout must be a positive number of seconds",
        ),
    ] {
        let mut args = base.to_vec();
        args.extend(extra);
        let o = run_vo(&args);
        let e = stderr(&o);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {e}");
        assert!(e.starts_with("error: ") && e.contains(why), "{args:?}: {e}");
    }
    // A batch the workers cannot share evenly is refused before any worker starts.
    let world = tiny_world(tmp.path());
    let o = run_vo(&[
        "train",
        "--data",
        &world,
        "--out",
        run_s,
        "--batch-size",
        "3",
        "--world-size",
        "2",
    ]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.starts_with("error: ")
            && e.contains("batch size 3 must be a multiple of the world size 2"),
        "{e}"
    );
    assert!(!run.exists(), "a refused start must not leave a run folder");
}

/// The launcher opens no GPU itself, but a GPU this build cannot open is refused by it, before
/// any data is read or a worker starts, as `vo train` alone refuses it.
#[cfg(not(feature = "cuda"))]
#[test]
fn the_launcher_refuses_a_gpu_this_build_lacks_before_starting_workers() {
    let o = run_vo(&[
        "train",
        "--data",
        "/nonexistent/world",
        "--world-size",
        "2",
        "--device",
        "cuda",
    ]);
    let e = stderr(&o);
    assert_eq!(o.status.code(), Some(1), "{e}");
    assert!(
        e.starts_with("error: --device cuda:0: this vo was built without CUDA"),
        "{e}"
    );
    assert!(!e.contains("launching"), "{e}");
}
