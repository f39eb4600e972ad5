//! `vo train` image strips (issue 19): at every validation one PNG of a few held-out snippets in
//! `RUN/images/val_stepSSSSSSS.png`, rows × panels as laid out; `--no-images` writes none.

use std::path::Path;

use crate::common::{run_vo, text, tiny_world};

fn train(world: &str, out: &Path, extra: &[&str]) {
    let mut args = vec![
        "train",
        "--data",
        world,
        "--preset",
        "tiny",
        "--steps",
        "2",
        "--validate-every",
        "1",
        "--validation-windows",
        "1",
        "--out",
        out.to_str().unwrap(),
        "--quiet",
    ];
    args.extend_from_slice(extra);
    let o = run_vo(&args);
    assert!(o.status.success(), "{}", text(&o));
}

#[test]
fn training_writes_one_strip_per_validation_and_no_images_writes_none() {
    let tmp = tempfile::tempdir().unwrap();
    let world = tiny_world(tmp.path());
    let run = tmp.path().join("run");
    train(&world, &run, &["--image-strips", "2"]);
    let mut names: Vec<String> = std::fs::read_dir(run.join("images"))
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names, ["val_step0000001.png", "val_step0000002.png"]);
    let img = vo_data::image_io::load_rgb(&run.join("images/val_step0000002.png")).unwrap();
    // The tiny preset's 104×32 input: 8 image panels and the scale bar per row, 2 rows.
    let (title, gap, bar) = (14, 2, 44);
    assert_eq!(
        (img.width, img.height),
        (8 * 104 + bar + 8 * gap, 2 * (title + 32) + gap)
    );
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("config.json")).unwrap()).unwrap();
    assert_eq!(config["validation"]["image_strips"], 2);

    let quiet = tmp.path().join("quiet");
    train(&world, &quiet, &["--no-images"]);
    assert!(!quiet.join("images").exists());
    assert!(quiet.join("validation.csv").is_file());
}
