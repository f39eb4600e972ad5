//! `vo report RUN --html` opened in a real browser (issue 19): a tiny trained run, evaluated with
//! `--plot RUN/eval/09`, becomes one page that headless Chromium renders with no script or
//! console error, every image decoded and every section present; its screenshot is kept under
//! target/test-artifacts/. Also the drift figures of `vo eval-pose --plot DIR` and its errors.

use crate::common::{json, run_vo, stderr, text, tiny_world};
use std::path::{Path, PathBuf};
use std::process::Command;

/// Runs vo and asserts success.
fn ok(args: &[&str]) -> String {
    let o = run_vo(args);
    assert!(o.status.success(), "vo {args:?} failed: {}", text(&o));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// A tiny run with a validation and an evaluation of sequence 09 saved inside it.
fn evaluated_run(tmp: &Path) -> PathBuf {
    let world = tiny_world(tmp);
    let run = tmp.join("run");
    let r = run.to_str().unwrap();
    ok(&[
        "train",
        "--data",
        &world,
        "--preset",
        "tiny",
        "--steps",
        "4",
        "--validate-every",
        "2",
        "--validation-windows",
        "3",
        "--checkpoint-every",
        "0",
        "--out",
        r,
        "--quiet",
    ]);
    let plot = run.join("eval/09");
    let pose_json = run.join("eval/pose_09.json");
    ok(&[
        "eval-pose",
        "--seq",
        "09",
        "--data",
        &world,
        "--checkpoint",
        r,
        "--plot",
        plot.to_str().unwrap(),
        "--json",
        pose_json.to_str().unwrap(),
    ]);
    run
}

fn png_size(path: &Path) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    assert_eq!(&bytes[1..4], b"PNG", "{} is not a PNG", path.display());
    let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
    (w, h)
}

fn check_plot_dir(run: &Path) {
    let dir = run.join("eval/09");
    for stem in [
        "topdown",
        "side",
        "ate_path_model",
        "ate_path_baseline",
        "drift_t_vs_length",
        "drift_r_vs_length",
    ] {
        assert_eq!(
            png_size(&dir.join(format!("{stem}.png"))),
            (900, 700),
            "{stem}"
        );
    }
    for f in ["gt.txt", "model.txt", "baseline.txt"] {
        assert!(dir.join(f).is_file(), "{f} not saved");
    }
    let drift = json(&dir.join("drift.json"));
    assert_eq!(drift["rotation_unit"], "deg/100 m");
    assert_eq!(drift["alignment"], "sim3");
    let curves = drift["curves"].as_array().unwrap();
    assert_eq!(curves.len(), 2, "model and baseline");
    let report = json(&run.join("eval/pose_09.json"));
    if drift["devkit_lengths"] == true {
        // With the devkit's lengths the figure's numbers are the report's (to JSON precision).
        let (got, want) = (
            curves[0]["per_length"].as_array().unwrap(),
            report["kitti"]["per_length"].as_array().unwrap(),
        );
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(want) {
            assert_eq!(g["segments"], w["segments"]);
            let d = g["t_err_pct"]
                .as_f64()
                .zip(w["t_err_pct"].as_f64())
                .map(|(a, b)| (a - b).abs());
            assert!(d.is_none_or(|d| d < 1e-9), "{g} vs {w}");
        }
    } else {
        // Short world: tenths of the path, each length with at least one model segment.
        let lengths = drift["lengths"].as_array().unwrap();
        assert_eq!(lengths.len(), 8);
        let rows = curves[0]["per_length"].as_array().unwrap();
        assert!(rows.iter().any(|r| r["segments"].as_u64().unwrap() > 0));
    }
}

/// Headless Chromium, or None (skipped) when absent and not required.
fn chromium() -> Option<PathBuf> {
    let p = PathBuf::from("/usr/bin/chromium");
    let found = p.exists() || Command::new("chromium").arg("--version").output().is_ok();
    if found {
        return Some(if p.exists() {
            p
        } else {
            PathBuf::from("chromium")
        });
    }
    if std::env::var("VO_REQUIRE_BROWSER").is_ok_and(|v| v == "1") {
        panic!("chromium not on PATH and VO_REQUIRE_BROWSER=1 (apt-get install chromium)");
    }
    eprintln!("skipped: chromium not on PATH (apt-get install chromium)");
    None
}

fn browser(bin: &Path, profile: &Path, extra: &[&str], page: &Path) -> std::process::Output {
    Command::new(bin)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--virtual-time-budget=5000",
        ])
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(extra)
        .arg(format!("file://{}", page.display()))
        .output()
        .expect("failed to start chromium")
}

/// The self-check JSON the page's script leaves in `body[data-vo-check]`.
fn self_check(dom: &str) -> serde_json::Value {
    let key = "data-vo-check=\"";
    let start = dom
        .find(key)
        .unwrap_or_else(|| panic!("no self-check in the DOM:\n{}", &dom[..dom.len().min(2000)]))
        + key.len();
    let end = start + dom[start..].find('"').unwrap();
    let raw = dom[start..end]
        .replace("&quot;", "\"")
        .replace("&amp;", "&");
    serde_json::from_str(&raw).unwrap_or_else(|e| panic!("self-check {raw}: {e}"))
}

#[test]
fn report_page_renders_in_headless_chromium_with_every_section_and_image() {
    let tmp = tempfile::tempdir().unwrap();
    let run = evaluated_run(tmp.path());
    check_plot_dir(&run);
    let page = tmp.path().join("report.html");
    let out = ok(&[
        "report",
        run.to_str().unwrap(),
        "--html",
        page.to_str().unwrap(),
    ]);
    assert!(out.contains("self-contained HTML report"), "{out}");
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(
        !html.contains("src=\"http") && !html.contains("<link"),
        "page uses the network"
    );
    assert!(
        html.contains("<h3>pose: 09</h3>"),
        "the saved pose report is not in the page"
    );
    let Some(bin) = chromium() else { return };
    let profile = tempfile::tempdir().unwrap();
    let o = browser(&bin, profile.path(), &["--dump-dom"], &page);
    assert!(
        o.status.success(),
        "chromium --dump-dom failed: {}",
        text(&o)
    );
    let check = self_check(&String::from_utf8_lossy(&o.stdout));
    assert_eq!(
        check["errors"],
        serde_json::json!([]),
        "script or console errors: {check}"
    );
    assert_eq!(
        check["undecoded"],
        serde_json::json!([]),
        "images not decoded: {check}"
    );
    assert!(check["images"].as_u64().unwrap() >= 2, "{check}");
    assert!(check["svgs"].as_u64().unwrap() >= 6, "{check}");
    let sections: Vec<&str> = check["sections"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_str().unwrap())
        .collect();
    assert_eq!(
        sections,
        [
            "config",
            "training",
            "validation",
            "images",
            "trajectories",
            "results",
            "timing"
        ]
    );
    let artefacts = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/test-artifacts");
    std::fs::create_dir_all(&artefacts).unwrap();
    let shot = artefacts.join("report_html.png");
    let shot_arg = format!("--screenshot={}", shot.display());
    let o = browser(
        &bin,
        profile.path(),
        &[&shot_arg, "--window-size=1280,2400"],
        &page,
    );
    assert!(
        o.status.success(),
        "chromium --screenshot failed: {}",
        text(&o)
    );
    assert_eq!(png_size(&shot), (1280, 2400));
    std::fs::copy(&page, artefacts.join("report_html.html")).unwrap();
    eprintln!("screenshot of the report page: {}", shot.display());
}

#[test]
fn plot_and_html_refuse_bad_targets_with_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/run_tiny_v0");
    // Two run directories: the page is about one run.
    let o = run_vo(&[
        "report",
        fixture.to_str().unwrap(),
        &format!("b={}", fixture.display()),
        "--html",
        tmp.path().join("r.html").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--html describes one training run: 2 run directories given"),
        "{}",
        stderr(&o)
    );
    // No run directory at all.
    let pose = tmp.path().join("pose.json");
    std::fs::write(&pose, "{}").unwrap();
    let o = run_vo(&["report", pose.to_str().unwrap(), "--html"]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--html needs a training run directory"),
        "{}",
        stderr(&o)
    );
    // The page may not overwrite an input.
    let cfg = fixture.join("config.json");
    let o = run_vo(&[
        "report",
        fixture.to_str().unwrap(),
        "--html",
        cfg.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--html"), "{}", stderr(&o));
    // eval-pose --plot with a bad frame interval, in file mode.
    let gt = tmp.path().join("gt.txt");
    let lines: String = (0..20)
        .map(|k| format!("1 0 0 0 0 1 0 0 0 0 1 {k}\n"))
        .collect();
    std::fs::write(&gt, lines).unwrap();
    let dir = tmp.path().join("plots");
    let args = [
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        gt.to_str().unwrap(),
        "--plot",
        dir.to_str().unwrap(),
        "--frame-dt",
        "0",
    ];
    let o = run_vo(&args);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("--frame-dt must be a positive number"),
        "{}",
        stderr(&o)
    );
    // File mode into a folder: figures without a baseline; a .svg path gets the top-down view.
    ok(&args[..7]);
    assert_eq!(png_size(&dir.join("topdown.png")), (900, 700));
    assert!(!dir.join("ate_path_baseline.png").exists() && !dir.join("baseline.txt").exists());
    let svg = tmp.path().join("top.svg");
    ok(&[
        "eval-pose",
        "--gt",
        gt.to_str().unwrap(),
        "--pred",
        gt.to_str().unwrap(),
        "--plot",
        svg.to_str().unwrap(),
    ]);
    assert!(std::fs::read_to_string(&svg).unwrap().contains("<svg"));
}
