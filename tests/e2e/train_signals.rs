//! `vo train` under SIGINT / SIGTERM (issue 21, "Training never loses work"): the run finishes
//! its step, checkpoints, says how to resume and exits 130 / 143; the resumed run is
//! bit-identical to one never interrupted. A second signal exits at once.

use crate::common::{run_vo, tiny_world, vo_bin};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const STEPS: &str = "8";

/// The flags of every run here: validation every 2 steps, checkpoints every 3, so stops land
/// between checkpoints, on validation steps and on checkpoint steps.
fn train_args<'a>(world: &'a str, out: &'a str) -> Vec<&'a str> {
    vec![
        "train",
        "--data",
        world,
        "--preset",
        "tiny",
        "--steps",
        STEPS,
        "--out",
        out,
        "--validate-every",
        "2",
        "--validation-windows",
        "4",
        "--checkpoint-every",
        "3",
        "--loss-scales",
        "2",
        "--quiet",
    ]
}

fn spawn_train(args: &[&str]) -> Child {
    Command::new(vo_bin())
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start vo train")
}

fn send(child: &Child, signal: &str) {
    let ok = Command::new("kill")
        .args(["-s", signal, &child.id().to_string()])
        .status()
        .expect("run kill")
        .success();
    assert!(ok, "kill -s {signal} failed");
}

/// Data rows of `metrics.csv` (0 when it does not exist yet).
fn metric_rows(run: &Path) -> usize {
    std::fs::read_to_string(run.join("metrics.csv"))
        .map(|t| {
            t.lines()
                .skip(1)
                .filter(|l| l.ends_with(['0', '1']))
                .count()
        })
        .unwrap_or(0)
}

fn wait_for(what: &str, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(t0.elapsed() < Duration::from_secs(120), "timed out: {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// What must match between two runs: the step, loss and lr columns of every metrics row (not
/// the timings), every validation row, and the final weights and optimizer state, bytewise.
fn fingerprint(run: &Path) -> (Vec<String>, String, Vec<u8>, Vec<u8>) {
    let metrics = std::fs::read_to_string(run.join("metrics.csv")).unwrap();
    let rows = metrics
        .lines()
        .map(|l| l.split(',').take(7).collect::<Vec<_>>().join(","))
        .collect();
    let val = std::fs::read_to_string(run.join("validation.csv")).unwrap();
    let ck = run.join("checkpoint");
    (
        rows,
        val,
        std::fs::read(ck.join("model.safetensors")).unwrap(),
        std::fs::read(ck.join("optimizer.safetensors")).unwrap(),
    )
}

/// Signals a run once `ready` holds, checks the exit code and message, resumes it and checks it
/// matches `reference`.
fn interrupt_and_resume(
    world: &str,
    run: &Path,
    signal: &str,
    code: i32,
    ready: impl FnMut() -> bool,
    reference: &(Vec<String>, String, Vec<u8>, Vec<u8>),
) {
    let run_s = run.to_str().unwrap();
    let child = spawn_train(&train_args(world, run_s));
    wait_for(&format!("{signal} moment of {run_s}"), ready);
    send(&child, signal);
    let o = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(code), "{signal}: {err}");
    assert!(
        err.contains(&format!("SIG{signal} received: finishing this step"))
            && err.contains(&format!("SIG{signal}: stopped after step "))
            && err.contains(&format!("resume with:\n  vo train --resume {run_s}")),
        "{err}"
    );
    let stopped: u64 = err
        .split("stopped after step ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no step in: {err}"));
    eprintln!("{run_s}: SIG{signal} stopped the run after step {stopped}");
    let state = std::fs::read_to_string(run.join("checkpoint/state.json")).unwrap();
    let state: serde_json::Value = serde_json::from_str(&state).unwrap();
    assert_eq!(state["state"]["step"], stopped, "{err}");
    assert_eq!(
        metric_rows(run) as u64,
        stopped,
        "metrics.csv flushed to the stop"
    );
    let o = run_vo(&["train", "--resume", run_s, "--quiet"]);
    assert!(o.status.success(), "resume: {o:?}");
    let got = fingerprint(run);
    assert_eq!(got.0, reference.0, "{signal}: metrics differ");
    assert_eq!(got.1, reference.1, "{signal}: validation rows differ");
    assert!(got.2 == reference.2, "{signal}: final weights differ");
    assert!(got.3 == reference.3, "{signal}: optimizer state differs");
}

#[test]
fn signals_stop_at_a_checkpoint_and_resume_bit_identically() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let straight = tmp.path().join("straight");
    let o = run_vo(&train_args(&world, straight.to_str().unwrap()));
    assert!(o.status.success(), "reference run: {o:?}");
    let reference = fingerprint(&straight);
    assert_eq!(reference.0.len(), 9);
    assert_eq!(reference.1.lines().count(), 5, "{}", reference.1);

    // Before the first step finishes: the run directory exists, no metrics row yet.
    let early: PathBuf = tmp.path().join("early");
    interrupt_and_resume(
        &world,
        &early,
        "INT",
        130,
        || early.join("config.json").exists(),
        &reference,
    );
    // Mid run, off the checkpoint and validation grid or on it, wherever step 3 ends.
    let mid = tmp.path().join("mid");
    interrupt_and_resume(
        &world,
        &mid,
        "TERM",
        143,
        || metric_rows(&mid) >= 3,
        &reference,
    );
    // As step 4's row lands, its validation is (most likely) running.
    let val = tmp.path().join("val");
    interrupt_and_resume(
        &world,
        &val,
        "INT",
        130,
        || metric_rows(&val) >= 4,
        &reference,
    );
}

#[test]
fn a_second_signal_exits_at_once() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    // Once in a while the stop the first signal asked for may still complete before the second
    // one lands. That attempt is a clean graceful stop (checked), and the next one is tried.
    for attempt in 0..5 {
        let run = tmp.path().join(format!("run{attempt}"));
        match signal_twice(&world, &run) {
            Outcome::ExitedAtOnce => return,
            Outcome::StoppedFirst => eprintln!("attempt {attempt}: the graceful stop won"),
        }
    }
    panic!("in 5 attempts the second signal never arrived before the graceful stop ended");
}

/// What a run did with two SIGTERMs, the second sent once the first was acknowledged.
enum Outcome {
    /// Exit 143 with no resume message: the second signal ended it.
    ExitedAtOnce,
    /// The first signal's stop finished before the second arrived.
    StoppedFirst,
}

fn signal_twice(world: &str, run: &Path) -> Outcome {
    let run_s = run.to_str().unwrap();
    let mut args = train_args(world, run_s);
    args[6] = "1000";
    // Batches of 32 make a step ~0.35 s (against ~0.07 s at the preset's size), so the step the
    // first signal lets finish outlasts reading its acknowledgement and sending the second one
    // even on a loaded machine (CI once saw the graceful stop win with the preset's batches).
    args.extend(["--batch-size", "32"]);
    let mut child = spawn_train(&args);
    wait_for("the first metrics row", || metric_rows(run) >= 1);
    send(&child, "TERM");
    // The second signal goes only once the first was handled: two sent back to back can merge
    // into one pending signal (POSIX signals do not queue), which is a single graceful stop.
    let mut stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut err = String::new();
    loop {
        let mut line = String::new();
        let n = std::io::BufRead::read_line(&mut stderr, &mut line).unwrap();
        assert!(n > 0, "stderr closed before the acknowledgement: {err}");
        err.push_str(&line);
        if line.contains("SIGTERM received: finishing this step") {
            break;
        }
    }
    assert!(err.contains("send it again to exit at once"), "{err}");
    let _ = Command::new("kill")
        .args(["-s", "TERM", &child.id().to_string()])
        .status();
    std::io::Read::read_to_string(&mut stderr, &mut err).unwrap();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(143), "{err}");
    if err.contains("resume with") {
        assert!(err.contains("SIGTERM: stopped after step "), "{err}");
        Outcome::StoppedFirst
    } else {
        Outcome::ExitedAtOnce
    }
}

#[test]
fn a_second_train_on_a_running_directory_is_refused_naming_the_holder() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let run = tmp.path().join("run");
    let run_s = run.to_str().unwrap();
    let mut args = train_args(&world, run_s);
    args[6] = "1000";
    let child = spawn_train(&args);
    wait_for("the first metrics row", || metric_rows(&run) >= 1);
    let o = run_vo(&["train", "--resume", run_s, "--quiet"]);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    send(&child, "INT");
    let first = child.wait_with_output().unwrap();
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains(&format!(
            "{run_s} is in use by another process (PID {})",
            first_pid(&first, &run)
        )),
        "{err}"
    );
    assert_eq!(first.status.code(), Some(130));
    // The holder's lock ends with it.
    let o = run_vo(&["train", "--resume", run_s, "--steps", "2", "--quiet"]);
    assert!(o.status.success(), "{o:?}");
}

/// The PID the first run wrote into its lock file (it is still there after it exits).
fn first_pid(_first: &std::process::Output, run: &Path) -> String {
    std::fs::read_to_string(run.join(".lock"))
        .unwrap()
        .trim()
        .to_string()
}
