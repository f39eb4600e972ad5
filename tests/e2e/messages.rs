//! Messages (issue 21): a full or closed standard output is an error, never a panic; errors are
//! one line with no backtrace whatever `RUST_BACKTRACE` says; negative numbers reach the flag's
//! own validation; a huge input size is refused naming the memory it would need.

use std::fs::File;
use std::path::Path;
use std::process::{Command, Stdio};

use crate::common::{run_vo, stderr, text, tiny_world, vo_bin};

/// A short, smooth KITTI trajectory (a gentle left turn) for commands that need one.
fn write_trajectory(path: &Path) {
    let mut s = String::new();
    for i in 0..30 {
        let a = 0.02 * i as f64;
        let (c, sn) = (a.cos(), a.sin());
        let (x, z) = (5.0 * (1.0 - c), 5.0 * sn);
        s += &format!("{c} 0 {sn} {x} 0 1 0 0 {} 0 {c} {z}\n", -sn);
    }
    std::fs::write(path, s).unwrap();
}

/// Three 64×32 PNG frames in `dir/frames`; returns the folder.
fn write_frames(dir: &Path) -> std::path::PathBuf {
    let frames = dir.join("frames");
    std::fs::create_dir(&frames).unwrap();
    for i in 0..3 {
        image::RgbImage::from_pixel(64, 32, image::Rgb([i * 40, 90, 160]))
            .save(frames.join(format!("{i:06}.png")))
            .unwrap();
    }
    frames
}

fn full_stdout() -> Stdio {
    Stdio::from(File::options().write(true).open("/dev/full").unwrap())
}

#[test]
fn help_and_reports_to_a_full_stdout_are_an_error_with_exit_1() {
    let tmp = tempfile::tempdir().unwrap();
    let traj = tmp.path().join("t.txt");
    write_trajectory(&traj);
    let t = traj.to_str().unwrap();
    for args in [
        vec!["synth", "--help"],
        vec!["--version"],
        vec!["eval-pose", "--gt", t, "--pred", t],
    ] {
        let o = Command::new(vo_bin())
            .args(&args)
            .stdout(full_stdout())
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", text(&o));
        let err = stderr(&o);
        assert!(
            err.starts_with("error: writing to standard output: No space left on device"),
            "{args:?}: {err}"
        );
        assert_eq!(err.lines().count(), 1, "{args:?}: {err}");
    }
}

#[test]
fn a_closed_stdout_pipe_exits_1_quietly() {
    let tmp = tempfile::tempdir().unwrap();
    let traj = tmp.path().join("t.txt");
    write_trajectory(&traj);
    let t = traj.to_str().unwrap();
    // The reader is gone before vo writes: every write is EPIPE (Rust ignores SIGPIPE).
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let o = Command::new(vo_bin())
        .args(["eval-pose", "--gt", t, "--pred", t])
        .stdout(writer)
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert_eq!(stderr(&o), "", "a closed pipe is not worth a message");
}

#[test]
fn errors_are_one_line_without_a_backtrace_even_when_asked_for() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("absent.txt");
    let o = Command::new(vo_bin())
        .args(["eval-pose", "--gt", missing.to_str().unwrap(), "--pred"])
        .arg(&missing)
        .env("RUST_BACKTRACE", "1")
        .env("RUST_LIB_BACKTRACE", "1")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = stderr(&o);
    assert!(err.starts_with("error: "), "{err}");
    assert!(err.contains("absent.txt"), "{err}");
    assert_eq!(err.lines().count(), 1, "{err}");
    for word in ["backtrace", "Backtrace", "panicked", "Caused by"] {
        assert!(!err.contains(word), "{word}: {err}");
    }
}

#[test]
fn negative_numbers_reach_the_flags_own_validation() {
    let tmp = tempfile::tempdir().unwrap();
    let traj = tmp.path().join("t.txt");
    write_trajectory(&traj);
    let t = traj.to_str().unwrap();
    let cases: [(&[&str], &str); 4] = [
        (
            &["--rpe-delta", "-1"],
            "error: an RPE delta in frames must be a positive whole number, got -1",
        ),
        (
            &["--rpe-delta", "-0.5"],
            "error: an RPE delta in frames must be a positive whole number, got -0.5",
        ),
        (
            &["--snippet-len", "-3"],
            "error: invalid value '-3' for '--snippet-len <SNIPPET_LEN>'",
        ),
        (
            &["--snippet-len", "0"],
            "error: snippet length must be at least 2 frames, got 0",
        ),
    ];
    for (flags, want) in cases {
        let mut args = vec!["eval-pose", "--gt", t, "--pred", t];
        args.extend_from_slice(flags);
        let o = run_vo(&args);
        assert!(!o.status.success(), "{flags:?}");
        let err = stderr(&o);
        assert!(err.starts_with(want), "{flags:?}: {err}");
        assert!(!err.contains("unexpected argument"), "{flags:?}: {err}");
    }
    // A negative number list reaches its own check too.
    let frames = write_frames(tmp.path());
    let f = frames.to_str().unwrap();
    let o = run_vo(&["infer", "--images", f, "--intrinsics", "-5,5,5,5"]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        stderr(&o).starts_with("error: --intrinsics '-5,5,5,5': focal lengths must be positive"),
        "{}",
        stderr(&o)
    );
    let o = run_vo(&["infer", "--images", f, "--height", "-64"]);
    assert_eq!(o.status.code(), Some(2), "{}", text(&o));
    assert!(
        stderr(&o).starts_with("error: invalid value '-64' for '--height <H>'"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn a_huge_input_size_names_the_memory_it_would_need() {
    let tmp = tempfile::tempdir().unwrap();
    let frames = write_frames(tmp.path());
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/run_tiny_v0");
    let o = run_vo(&[
        "infer",
        "--images",
        frames.to_str().unwrap(),
        "--checkpoint",
        fixture.to_str().unwrap(),
        "--out",
        tmp.path().join("out").to_str().unwrap(),
        "--height",
        "40000",
        "--width",
        "40000",
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    // Notes about the model and the intrinsics come first; the error is the last line.
    let err = stderr(&o);
    let last = err.lines().last().unwrap_or_default();
    assert!(
        last.starts_with(
            "error: choose another --height/--width: input too large: a 40000×40000 input"
        ),
        "{err}"
    );
    assert!(
        err.contains("GiB") && err.contains("16384 pixels a side"),
        "{err}"
    );
    // Within the side bound but past the memory limit: the estimate and the limit are named.
    let o = Command::new(vo_bin())
        .args([
            "infer",
            "--images",
            frames.to_str().unwrap(),
            "--checkpoint",
        ])
        .arg(&fixture)
        .args(["--out", tmp.path().join("out").to_str().unwrap()])
        .args(["--height", "4096", "--width", "8192"])
        .env("VO_MEMORY_LIMIT_MB", "1024")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    let err = stderr(&o);
    assert!(
        err.contains("a 4096×8192 input needs about ")
            && err.contains("more than the limit of 1.0 GiB")
            && err.contains("VO_MEMORY_LIMIT_MB"),
        "{err}"
    );
    // With --data: the default world would be rendered first (slow, and into data/).
    let world = tiny_world(tmp.path());
    let o = run_vo(&[
        "train",
        "--data",
        &world,
        "--preset",
        "tiny",
        "--height",
        "40000",
        "--width",
        "40000",
        "--out",
        tmp.path().join("run").to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(1), "{}", text(&o));
    assert!(
        stderr(&o).contains("loader.height × loader.width: input too large"),
        "{}",
        stderr(&o)
    );
    assert!(!tmp.path().join("run").join("checkpoint").exists());
}
