//! `vo infer --video` end to end (issue 20): a short `testsrc` clip made with ffmpeg, run through
//! the committed tiny model (tests/fixtures/run_tiny_v0) with a stride, a start and a duration;
//! the frame count, the depth maps' size, the frame times in infer.json and the TUM trajectory.
//! Without ffmpeg the clip tests skip (fail under VO_REQUIRE_FFMPEG=1); the missing-ffmpeg error
//! and its install hint are tested with an empty PATH either way.

use std::path::{Path, PathBuf};
use std::process::Command;

use crate::common::{json, stderr, text, vo_bin};

fn fixture_run() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/run_tiny_v0")
}

/// Whether ffmpeg is on the PATH; when it is not, fails under `VO_REQUIRE_FFMPEG` and otherwise
/// says the test is skipped.
fn have_ffmpeg() -> bool {
    let ok = Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success());
    if !ok {
        assert!(
            std::env::var_os("VO_REQUIRE_FFMPEG").is_none(),
            "VO_REQUIRE_FFMPEG is set but ffmpeg is not on PATH"
        );
        println!("skipped: ffmpeg not on PATH (apt-get install ffmpeg)");
    }
    ok
}

/// A 1-second 208×64 clip at 10 frames per second.
fn make_clip(dir: &Path) -> PathBuf {
    let p = dir.join("clip.mp4");
    let o = Command::new("ffmpeg")
        .args(["-hide_banner", "-loglevel", "error", "-y", "-f", "lavfi"])
        .args([
            "-i",
            "testsrc=size=208x64:rate=10",
            "-t",
            "1",
            "-pix_fmt",
            "yuv420p",
        ])
        .arg(&p)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    p
}

#[test]
fn infer_on_a_video_uses_its_frame_times() {
    if !have_ffmpeg() {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let clip = make_clip(tmp.path());
    let out = tmp.path().join("out");
    let run = fixture_run();
    let o = Command::new(vo_bin())
        .args(["infer", "--video", clip.to_str().unwrap()])
        .args(["--stride", "2", "--start", "0.2", "--duration", "0.6"])
        .args(["--checkpoint", run.to_str().unwrap()])
        .args(["--intrinsics", "120,120,103.5,31.5"])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    // Frames at 0.2 … 0.7 s, every second one: 0.2, 0.4, 0.6.
    let summary = json(&out.join("infer.json"));
    let times: Vec<f64> = summary["video"]["frame_times"]
        .as_array()
        .unwrap()
        .iter()
        .map(|t| t.as_f64().unwrap())
        .collect();
    assert_eq!(times.len(), 3, "{times:?}");
    for (t, want) in times.iter().zip([0.2, 0.4, 0.6]) {
        assert!((t - want).abs() < 1e-6, "{times:?}");
    }
    assert_eq!(summary["image_size"], serde_json::json!([208, 64]));
    assert!(summary["video"]["selection"]
        .as_str()
        .unwrap()
        .contains("1 frame in 2, 0.6 s from 0.2 s"));
    assert_eq!(summary["images"].as_array().unwrap().len(), 3);
    let d = vo_data::image_io::read_depth_png(&out.join("depth/000002.png")).unwrap();
    assert_eq!((d.width, d.height), (208, 64));
    // TUM lines carry the video's times; the KITTI trajectory has one pose per frame.
    let tum = std::fs::read_to_string(out.join("trajectory.tum.txt")).unwrap();
    let stamps: Vec<f64> = tum
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(stamps.len(), 3);
    assert!((stamps[2] - 0.6).abs() < 1e-6, "{tum}");
    let kitti = std::fs::read_to_string(out.join("trajectory.txt")).unwrap();
    assert_eq!(kitti.lines().count(), 3);

    // The same frames dumped as PNG and run as --images give the same trajectory: streaming
    // and resizing on the fly changes nothing.
    let frames = tmp.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let o = Command::new("ffmpeg")
        .args([
            "-hide_banner",
            "-loglevel",
            "error",
            "-copyts",
            "-ss",
            "0.2",
            "-i",
        ])
        .arg(&clip)
        .args(["-vf", "select='not(mod(n,2))'", "-fps_mode", "passthrough"])
        .args(["-frames:v", "3"])
        .arg(frames.join("%06d.png"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let out2 = tmp.path().join("out2");
    let o = Command::new(vo_bin())
        .args(["infer", "--images", frames.to_str().unwrap()])
        .args(["--checkpoint", run.to_str().unwrap()])
        .args(["--intrinsics", "120,120,103.5,31.5"])
        .args(["--out", out2.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", text(&o));
    let from_pngs = std::fs::read_to_string(out2.join("trajectory.txt")).unwrap();
    assert_eq!(kitti, from_pngs);
}

#[test]
fn video_errors_name_the_file_or_the_missing_decoder() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("broken.mp4");
    std::fs::write(&bad, b"not a video at all").unwrap();
    let run = fixture_run();
    let infer = |path_env: Option<&Path>, extra: &[&str]| {
        let mut c = Command::new(vo_bin());
        c.args(["infer", "--video", bad.to_str().unwrap()])
            .args(["--checkpoint", run.to_str().unwrap()])
            .args(["--out", tmp.path().join("o").to_str().unwrap()])
            .args(extra);
        if let Some(p) = path_env {
            c.env("PATH", p);
        }
        c.output().unwrap()
    };
    // No ffmpeg on the PATH: the install hint.
    let empty = tmp.path().join("empty-path");
    std::fs::create_dir_all(&empty).unwrap();
    let o = infer(Some(&empty), &[]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("ffmpeg") && e.contains("apt-get install ffmpeg") && e.contains("brew"),
        "{e}"
    );
    // Bad selections are refused before anything runs.
    let o = infer(None, &["--stride", "0"]);
    assert!(
        !o.status.success() && stderr(&o).contains("--stride"),
        "{}",
        text(&o)
    );
    let o = infer(None, &["--duration=-1"]);
    assert!(
        !o.status.success() && stderr(&o).contains("--duration"),
        "{}",
        text(&o)
    );
    // --stride without --video is a usage error.
    let o = Command::new(vo_bin())
        .args(["infer", "--images", ".", "--stride", "2"])
        .output()
        .unwrap();
    assert!(
        !o.status.success() && stderr(&o).contains("--video"),
        "{}",
        text(&o)
    );
    if !have_ffmpeg() {
        return;
    }
    // A file ffmpeg cannot decode: its name and ffmpeg's own words.
    let o = infer(None, &[]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("broken.mp4") && e.contains("cannot decode video") && e.contains("Invalid data"),
        "{e}"
    );
}
