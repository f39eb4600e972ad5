use super::*;
use crate::plot::PoseSet;
use nalgebra::{Matrix3, Vector3};
use vo_geometry::Se3;
use vo_metrics::Alignment;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/run_tiny_v0")
}

/// A copy of the tiny fixture run (so the test writes nothing into the repository).
fn run_copy(dir: &Path) -> PathBuf {
    let run = dir.join("run");
    std::fs::create_dir_all(&run).unwrap();
    for f in ["config.json", "metrics.csv", "validation.csv"] {
        std::fs::copy(fixture().join(f), run.join(f)).unwrap();
    }
    run
}

fn report_for(run: &Path, paper: &Value) -> RunReport {
    let mut r = crate::summary::collect(&[("run".into(), run.to_path_buf())], paper).unwrap();
    r.remove(0)
}

fn strip(path: &Path) {
    let img = image::RgbImage::from_fn(48, 16, |x, _| image::Rgb([x as u8 * 5, 80, 160]));
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    img.save(path).unwrap();
}

fn curve(n: usize, scale: f64) -> Vec<Se3> {
    (0..n)
        .map(|k| {
            let a = 0.02 * k as f64;
            Se3::new(
                Matrix3::identity(),
                Vector3::new(a.sin() * 5.0, 0.0, scale * k as f64 * 0.5),
            )
        })
        .collect()
}

fn check_attr_script_and_no_network(html: &str) {
    assert!(html.contains("data-vo-check"), "no self-check script");
    for external in [
        "src=\"http",
        "href=\"http",
        "url(http",
        "<link",
        "@import",
        "src=\"//",
    ] {
        assert!(
            !html.contains(external),
            "page refers to the network: {external}"
        );
    }
}

#[test]
fn page_of_a_bare_run_has_every_section_and_says_what_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_copy(dir.path());
    let cfg = crate::summary::input::read_json(&run.join("config.json")).unwrap();
    let mut paper = cfg.clone();
    paper["optimizer"]["lr"] = serde_json::json!(0.0002);
    let report = report_for(&run, &paper);
    let html = build_page(&PageInput {
        title: "tiny <run>".into(),
        run_dir: &run,
        paper: &paper,
        report: &report,
    })
    .unwrap();
    for id in [
        "config",
        "training",
        "validation",
        "images",
        "trajectories",
        "results",
        "timing",
    ] {
        assert!(html.contains(&format!("<section id=\"{id}\">")), "no {id}");
    }
    assert!(html.contains("<title>tiny &lt;run&gt;</title>"));
    // The one difference, with both values; the loss and lr curves in both scales.
    assert!(
        html.contains("<td>optimizer.lr</td><td>0.0005</td><td>0.0002</td>"),
        "{html}"
    );
    assert!(html.contains("class=\"linear\"") && html.contains("class=\"log\""));
    assert!(html.contains("no image strips") && html.contains("no saved trajectories"));
    assert!(!html.contains("<img"));
    check_attr_script_and_no_network(&html);
}

#[test]
fn page_embeds_the_latest_strips_and_draws_saved_trajectories() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_copy(dir.path());
    for step in [1, 2, 3, 4] {
        strip(&run.join("images").join(data::strip_name(step)));
    }
    std::fs::write(run.join("images/notes.txt"), "not a strip").unwrap();
    let gt = curve(60, 1.0);
    PoseSet {
        what: "sequence 09".into(),
        model: curve(60, 1.1),
        baseline: Some(curve(60, 0.0)),
        gt,
        alignment: Alignment::Sim3,
        frame_dt_s: 0.1,
    }
    .save(&run.join("eval/09"))
    .unwrap();
    let cfg = crate::summary::input::read_json(&run.join("config.json")).unwrap();
    let report = report_for(&run, &cfg);
    let html = build_page(&PageInput {
        title: "t".into(),
        run_dir: &run,
        paper: &cfg,
        report: &report,
    })
    .unwrap();
    // Latest three strips embedded (newest first), the first one only listed.
    let imgs: Vec<&str> = html
        .match_indices("<img alt=\"validation strip")
        .map(|m| m.1)
        .collect();
    assert_eq!(imgs.len(), 3);
    let at = |s: &str| html.find(s).unwrap();
    assert!(at("step 4</h3>") < at("step 3</h3>") && at("step 3</h3>") < at("step 2</h3>"));
    assert!(html.contains("earlier strips: val_step0000001.png"));
    // Trajectories: the views as SVG and both per-frame ATE paths as PNG.
    assert!(html.contains("<h3>sequence 09</h3>"));
    assert!(html.contains("alt=\"sequence 09: per-frame ATE of the model"));
    assert!(html.contains("alt=\"sequence 09: per-frame ATE of the constant-velocity baseline"));
    assert!(html.contains("sequence 09: top-down") && html.contains("sequence 09: side"));
    check_attr_script_and_no_network(&html);
}

#[test]
fn bad_run_files_are_errors_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let run = run_copy(dir.path());
    let cfg = crate::summary::input::read_json(&run.join("config.json")).unwrap();
    let report = report_for(&run, &cfg);
    let page = |run: &Path| {
        build_page(&PageInput {
            title: "t".into(),
            run_dir: run,
            paper: &cfg,
            report: &report,
        })
    };
    std::fs::write(run.join("validation.csv"), "step,nonsense\n1,2\n").unwrap();
    let msg = page(&run).unwrap_err().to_string();
    assert!(msg.contains("validation.csv"), "{msg}");
    std::fs::copy(fixture().join("validation.csv"), run.join("validation.csv")).unwrap();
    std::fs::write(run.join("metrics.csv"), "step,total\n1,abc\n").unwrap();
    let e = page(&run).unwrap_err();
    assert!(matches!(
        e,
        HtmlError::Report(ReportError::NotANumber {
            line: 2,
            column: 2,
            ..
        })
    ));
    assert!(
        e.to_string().contains("metrics.csv line 2, column 2"),
        "{e}"
    );
    std::fs::write(run.join("metrics.csv"), "step,total\n1,0.5\n").unwrap();
    std::fs::create_dir_all(run.join("eval/09")).unwrap();
    std::fs::write(run.join("eval/09/gt.txt"), "1 0 0\n").unwrap();
    std::fs::write(run.join("eval/09/model.txt"), "1 0 0\n").unwrap();
    let e = page(&run).unwrap_err();
    assert!(matches!(e, HtmlError::Trajectories { .. }), "{e}");
    assert!(e.to_string().contains("gt.txt"), "{e}");
}
